"""Gaussian Bayes classifiers of tissue parameters (the paper's eqs 19–21, docs/method.md, eq 19–21).

Each class c_j gets a Gaussian class-conditional density from repeated
trials (mean μ_j, standard deviation σ_j of each feature a_i),

    P(a_i | c_j) = exp(−(a_i − μ_ij)² / (2 σ_ij²)) / (√(2π) σ_ij)          (19)

and a sample is assigned to the class of largest posterior,
``P(c_j | a) ∝ π_j Π_i P(a_i | c_j)``.  With equal priors (the paper's and
the default here) and one feature this is the BC of eq 20; with several
features it is the SBC (naive Bayes) of eq 21.

:class:`GaussianBayesClassifier` implements eqs 19–21.
:class:`FullCovarianceGaussianClassifier` replaces the product of 1-D
Gaussians by one d-dimensional Gaussian per class (quadratic discriminant
analysis).  It is the principled variant when features are correlated —
k_l and k_nl are fitted to the same force record and are strongly
correlated within a class — and it uses the direction *across* that
correlation, which the naive product ignores.

Both follow the scikit-learn estimator conventions (``fit(X, y)`` returns
self; learned attributes end in ``_``) without depending on it.

Statistics
    Means and *unbiased* (ddof = 1) variances/covariances per class, so
    every class needs at least 2 samples (the full variant: at least d + 1
    unless ``shrinkage > 0``).
Regularisation
    Naive: ``var_ = s² + var_smoothing · max_c s²_c`` per feature (relative
    to that feature's own scale; features in SI differ by 10⁶ in magnitude,
    so a global epsilon as in scikit-learn would swamp the small ones).
    Full: ``Σ = (1 − shrinkage) S + shrinkage · diag(S) + reg_covar · D``
    with ``D = diag(max_c S_c,ii)``; ``shrinkage`` moves continuously from
    the full model (0) to the naive one (1).  Computations are done on
    features standardised by D so that their scales do not matter.
Unknown tissue
    With ``unknown_threshold = α`` a sample whose best (maximum-posterior)
    class gives it a *predictive p-value* below α is labelled
    ``unknown_label`` instead of a forced class.  The p-value is the
    tail probability of the squared Mahalanobis distance D² under the
    distribution of a new draw from that class given that the class
    statistics were estimated from n trials,
    ``n D² / (n + 1) ~ (n − 1) d / (n − d) · F(d, n − d)`` (Hotelling), which
    reduces to χ²_d when n is unknown or large.  An in-distribution sample is
    therefore flagged with probability ≈ α (exactly α for the full variant
    when the Gaussian model holds and the best class is the true one).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
import math
from typing import Any, Mapping, Sequence

import numpy as np
from scipy import stats
from scipy.special import logsumexp

from device.errors import ConfigError, DataFormatError, NotFittedError

__all__ = ["FullCovarianceGaussianClassifier", "GaussianBayesClassifier", "check_features"]

_LOG_2PI = math.log(2.0 * math.pi)


def check_features(X, *, n_features: int | None = None, what: str = "X") -> np.ndarray:
    """Validate a feature matrix.

    Parameters
    ----------
    X : array_like, shape (n, d) or (n,)
        Samples by features; a 1-D array is one feature (shape (n, 1)).
        A single sample of d features must be passed as shape (1, d).
    n_features : int, optional
        Required number of features d.

    Returns
    -------
    ndarray, shape (n, d), float

    Raises
    ------
    DataFormatError
        Not numeric, empty, not finite, wrong number of features.
    """
    try:
        A = np.asarray(X, dtype=float)
    except (TypeError, ValueError):
        raise DataFormatError(f"{what} is not numeric") from None
    if A.ndim == 1:
        A = A[:, None]
    if A.ndim != 2:
        raise DataFormatError(f"{what} must be 2-D (samples, features), got shape {A.shape}")
    if A.shape[0] == 0 or A.shape[1] == 0:
        raise DataFormatError(f"{what} is empty (shape {A.shape})")
    bad = np.argwhere(~np.isfinite(A))
    if bad.size:
        r, c = bad[0]
        raise DataFormatError(f"{what} contains NaN/inf ({len(bad)} value(s), first at row {r}, feature {c})")
    if n_features is not None and A.shape[1] != n_features:
        raise DataFormatError(
            f"{what} has {A.shape[1]} feature(s), but the classifier was fitted with {n_features}")
    return A


class _GaussianClassifierBase(ABC):
    """Shared machinery: statistics → log-likelihood → posterior → label."""

    _kind = "base"

    def __init__(self, *, priors=None, unknown_threshold: float | None = None,
                 unknown_label: Any = "unknown"):
        self.priors = priors
        self.unknown_threshold = unknown_threshold
        self.unknown_label = unknown_label

    # -- fitting ------------------------------------------------------------
    def fit(self, X, y, feature_names: Sequence[str] | None = None):
        """Estimate per-class means and (co)variances.

        Parameters
        ----------
        X : array_like, shape (n, d) or (n,)
            Training features (e.g. identified k_l, k_nl), any consistent units.
        y : array_like, shape (n,)
            Class labels (strings or integers).
        feature_names : sequence of str, optional
            Stored as ``feature_names_in_``.

        Returns
        -------
        self
        """
        X = check_features(X)
        y = np.asarray(y)
        if y.ndim != 1 or y.shape[0] != X.shape[0]:
            raise DataFormatError(
                f"labels and rows differ: X has {X.shape[0]} row(s), y has shape {y.shape}")
        if y.dtype.kind == "f" and not np.all(np.isfinite(y)):
            raise DataFormatError("y contains NaN/inf labels")
        classes, inverse = np.unique(y, return_inverse=True)
        if classes.size < 2:
            raise DataFormatError(
                f"a single class ({classes[0]!r}) in y: at least 2 classes are needed to classify")
        d = X.shape[1]
        means, covs, counts = [], [], []
        for j, c in enumerate(classes):
            Xc = X[inverse == j]
            if Xc.shape[0] < 2:
                raise DataFormatError(
                    f"class {c!r} has {Xc.shape[0]} sample; at least 2 are needed to estimate its spread")
            means.append(Xc.mean(axis=0))
            covs.append(np.atleast_2d(np.cov(Xc, rowvar=False, ddof=1)).reshape(d, d))
            counts.append(Xc.shape[0])
        return self._set_statistics(classes, np.array(means), np.array(covs), np.array(counts),
                                    feature_names)

    @classmethod
    def from_statistics(cls, classes, means, covariances, counts=None, *,
                        feature_names: Sequence[str] | None = None, **params):
        """Build a fitted classifier from per-class statistics (no samples).

        Parameters
        ----------
        classes : sequence, length k
            Class labels.
        means : array_like, shape (k, d)
        covariances : array_like, shape (k, d, d) or (k, d)
            Unbiased covariances, or variances only (shape (k, d): the full
            variant then has nothing but the diagonal and says so).
        counts : array_like of int, shape (k,), optional
            Trials per class (used by the unknown-tissue p-value).
        feature_names : sequence of str, optional
        **params
            Constructor parameters (priors, unknown_threshold, …).
        """
        self = cls(**params)
        means = np.asarray(means, float)
        if means.ndim != 2:
            raise DataFormatError(f"means must have shape (k, d), got {means.shape}")
        k, d = means.shape
        cov = np.asarray(covariances, float)
        if cov.shape == (k, d):
            if isinstance(self, FullCovarianceGaussianClassifier) and d > 1:
                raise ConfigError(
                    "the full-covariance classifier needs covariances, only variances were given"
                    " (e.g. a library built from a table of means and stds): use the naive one")
            cov = np.array([np.diag(r) for r in cov])
        if cov.shape != (k, d, d):
            raise DataFormatError(f"covariances must have shape ({k}, {d}, {d}) or ({k}, {d}), got {cov.shape}")
        if counts is None:
            counts = np.zeros(k, int)
        classes_arr = np.asarray(list(classes))
        if classes_arr.shape != (k,):
            raise DataFormatError(f"{classes_arr.size} class labels for {k} rows of means")
        order = np.argsort(classes_arr, kind="stable")
        if np.unique(classes_arr).size != k:
            raise DataFormatError("duplicate class labels")
        if k < 2:
            raise DataFormatError("a single class: at least 2 classes are needed to classify")
        return self._set_statistics(classes_arr[order], means[order], cov[order],
                                    np.asarray(counts, int)[order], feature_names)

    def _set_statistics(self, classes, means, covs, counts, feature_names):
        k, d = means.shape
        if not (np.all(np.isfinite(means)) and np.all(np.isfinite(covs))):
            raise DataFormatError("class statistics contain NaN/inf")
        variances = np.einsum("kii->ki", covs)
        if np.any(variances < 0):
            raise DataFormatError("negative variance in the class statistics")
        if self.unknown_threshold is not None:
            a = float(self.unknown_threshold)
            if not 0.0 < a < 1.0:
                raise ConfigError(f"unknown_threshold must be in (0, 1), got {self.unknown_threshold!r}")
            if any(c == self.unknown_label for c in classes.tolist()):
                raise ConfigError(f"a training class is named {self.unknown_label!r}, the unknown label")
        self.classes_ = classes
        self.theta_ = means
        self.class_count_ = counts
        self.n_features_in_ = d
        if feature_names is not None:
            names = np.asarray(list(feature_names), dtype=object)
            if names.shape != (d,):
                raise DataFormatError(f"{names.size} feature names for {d} features")
            self.feature_names_in_ = names
        self.class_prior_ = self._resolve_priors(classes, counts)
        self._fit_densities(covs)
        return self

    def _resolve_priors(self, classes, counts):
        k = classes.size
        pr = self.priors
        if pr is None or (isinstance(pr, str) and pr == "uniform"):
            return np.full(k, 1.0 / k)
        if isinstance(pr, str) and pr == "empirical":
            if counts.sum() <= 0:
                raise ConfigError("priors='empirical' needs class counts")
            return counts / counts.sum()
        if isinstance(pr, Mapping):
            missing = [c for c in classes.tolist() if c not in pr]
            if missing or len(pr) != k:
                raise ConfigError(f"priors mapping must name exactly the classes {classes.tolist()}")
            pr = [pr[c] for c in classes.tolist()]
        p = np.asarray(pr, float)
        if p.shape != (k,) or np.any(~np.isfinite(p)) or np.any(p < 0) or not math.isclose(p.sum(), 1.0, abs_tol=1e-6):
            raise ConfigError(
                f"priors must be None, 'uniform', 'empirical', a mapping or {k} non-negative numbers"
                f" summing to 1, got {self.priors!r}")
        return p / p.sum()

    # -- densities (per variant) ------------------------------------------------
    @abstractmethod
    def _fit_densities(self, covs):
        """Store the per-class density parameters from the class covariances."""

    @abstractmethod
    def _mahalanobis_and_logdet(self, X):
        """Squared Mahalanobis distances (n, k) and per-class log-determinants (k,)."""

    # -- inference ----------------------------------------------------------------
    def _check_fitted(self):
        if not hasattr(self, "classes_"):
            raise NotFittedError(f"this {type(self).__name__} is not fitted: call fit() first")

    def _X(self, X):
        self._check_fitted()
        return check_features(X, n_features=self.n_features_in_)

    def mahalanobis(self, X) -> np.ndarray:
        """Squared Mahalanobis distance of each sample to each class, shape (n, k)."""
        return self._mahalanobis_and_logdet(self._X(X))[0]

    def log_likelihood(self, X) -> np.ndarray:
        """Class-conditional log density ``log p(x | c)``, shape (n, k) (eq 19, 21)."""
        X = self._X(X)
        D2, logdet = self._mahalanobis_and_logdet(X)
        return -0.5 * (D2 + logdet[None, :] + self.n_features_in_ * _LOG_2PI)

    def predict_log_proba(self, X) -> np.ndarray:
        """Log posterior ``log P(c | x)``, shape (n, k), columns in ``classes_`` order."""
        jll = self.log_likelihood(X) + np.log(self.class_prior_)[None, :]
        return jll - logsumexp(jll, axis=1, keepdims=True)

    def predict_proba(self, X) -> np.ndarray:
        """Posterior ``P(c | x)``, shape (n, k)."""
        return np.exp(self.predict_log_proba(X))

    def novelty_pvalue(self, X) -> np.ndarray:
        """Predictive p-value of each sample under its best class, shape (n,).

        Small values mean the sample is far from every known class (see the
        module docstring for the distribution used).
        """
        X = self._X(X)
        D2, logdet = self._mahalanobis_and_logdet(X)
        jll = -0.5 * (D2 + logdet[None, :]) + np.log(self.class_prior_)[None, :]
        best = np.argmax(jll, axis=1)
        d2 = D2[np.arange(X.shape[0]), best]
        n = self.class_count_[best].astype(float)
        d = self.n_features_in_
        out = np.empty(X.shape[0])
        hot = n > d + 1
        # Hotelling predictive: n D²/(n+1) · (n−d)/((n−1) d) ~ F(d, n−d)
        if np.any(hot):
            nh = n[hot]
            fstat = d2[hot] * nh / (nh + 1.0) * (nh - d) / ((nh - 1.0) * d)
            out[hot] = stats.f.sf(fstat, d, nh - d)
        out[~hot] = stats.chi2.sf(d2[~hot], d)
        return out

    def predict(self, X) -> np.ndarray:
        """Most probable class of each sample, shape (n,).

        With ``unknown_threshold`` set, samples whose novelty p-value is below
        it get ``unknown_label`` and the array has dtype object.
        """
        X = self._X(X)
        labels = self.classes_[np.argmax(self.predict_log_proba(X), axis=1)]
        if self.unknown_threshold is None:
            return labels
        out = np.asarray(labels, dtype=object)
        out[self.novelty_pvalue(X) < float(self.unknown_threshold)] = self.unknown_label
        return out

    def score(self, X, y) -> float:
        """Fraction of correctly classified samples (``unknown`` counts as wrong)."""
        pred = self.predict(X)
        y = np.asarray(y)
        if y.shape != pred.shape:
            raise DataFormatError(f"labels and rows differ: {pred.shape[0]} row(s), y has shape {y.shape}")
        return float(np.mean([a == b for a, b in zip(pred.tolist(), y.tolist())]))

    def __repr__(self) -> str:
        fitted = f", classes={len(self.classes_)}" if hasattr(self, "classes_") else ""
        return f"{type(self).__name__}(priors={self.priors!r}, unknown_threshold={self.unknown_threshold!r}{fitted})"


class GaussianBayesClassifier(_GaussianClassifierBase):
    """Gaussian naive Bayes: BC with one feature (eq 20), SBC with several (eq 21).

    Parameters
    ----------
    priors : None, "uniform", "empirical", mapping or array_like, optional
        Class priors; default uniform, as in the paper.
    var_smoothing : float
        Relative variance floor (module docstring).
    unknown_threshold : float in (0, 1), optional
        Novelty p-value below which :meth:`predict` returns ``unknown_label``.
    unknown_label : object
        Label for unknown tissue (default ``"unknown"``).

    Attributes
    ----------
    classes_ : ndarray, shape (k,)
    theta_ : ndarray, shape (k, d)
        Class means μ.
    var_ : ndarray, shape (k, d)
        Class variances σ² (smoothed).
    class_prior_ : ndarray, shape (k,)
    class_count_ : ndarray, shape (k,)
    n_features_in_ : int
    feature_names_in_ : ndarray of str, shape (d,)
        Only when names were given.
    """

    _kind = "naive"

    def __init__(self, *, priors=None, var_smoothing: float = 1e-9,
                 unknown_threshold: float | None = None, unknown_label: Any = "unknown"):
        super().__init__(priors=priors, unknown_threshold=unknown_threshold, unknown_label=unknown_label)
        self.var_smoothing = var_smoothing

    def _fit_densities(self, covs):
        if not float(self.var_smoothing) >= 0:
            raise ConfigError(f"var_smoothing must be >= 0, got {self.var_smoothing!r}")
        var = np.einsum("kii->ki", covs).copy()
        eps = float(self.var_smoothing) * var.max(axis=0)
        var = var + eps[None, :]
        if np.any(var <= 0):
            j = int(np.argwhere(var <= 0)[0][1])
            raise DataFormatError(f"feature {j} has zero variance in every class; it cannot be modelled")
        self.var_ = var

    def _mahalanobis_and_logdet(self, X):
        diff = X[:, None, :] - self.theta_[None, :, :]
        D2 = np.sum(diff**2 / self.var_[None, :, :], axis=2)  # Σ_i (a_i − μ_ij)²/σ_ij²  (19, 21)
        return D2, np.sum(np.log(self.var_), axis=1)


class FullCovarianceGaussianClassifier(_GaussianClassifierBase):
    """One full-covariance Gaussian per class (QDA).

    Parameters
    ----------
    priors, unknown_threshold, unknown_label
        As for :class:`GaussianBayesClassifier`.
    shrinkage : float in [0, 1]
        Weight moved from the sample covariance to its diagonal (0 = full
        covariance, 1 = the naive classifier).  Needed (> 0) when a class has
        ≤ d trials.
    reg_covar : float
        Ridge added to the diagonal, relative to each feature's largest class
        variance (numerical floor).

    Attributes
    ----------
    classes_, theta_, class_prior_, class_count_, n_features_in_
        As for :class:`GaussianBayesClassifier`.
    covariance_ : ndarray, shape (k, d, d)
        Regularised class covariances.
    var_ : ndarray, shape (k, d)
        Their diagonals.
    """

    _kind = "full"

    def __init__(self, *, priors=None, shrinkage: float = 0.0, reg_covar: float = 1e-9,
                 unknown_threshold: float | None = None, unknown_label: Any = "unknown"):
        super().__init__(priors=priors, unknown_threshold=unknown_threshold, unknown_label=unknown_label)
        self.shrinkage = shrinkage
        self.reg_covar = reg_covar

    def _fit_densities(self, covs):
        s = float(self.shrinkage)
        if not 0.0 <= s <= 1.0:
            raise ConfigError(f"shrinkage must be in [0, 1], got {self.shrinkage!r}")
        if not float(self.reg_covar) >= 0:
            raise ConfigError(f"reg_covar must be >= 0, got {self.reg_covar!r}")
        k, d, _ = covs.shape
        if s == 0.0 and d > 1:
            few = [(c, n) for c, n in zip(self.classes_.tolist(), self.class_count_.tolist()) if 0 < n <= d]
            if few:
                raise DataFormatError(
                    f"class {few[0][0]!r} has {few[0][1]} sample(s); a full covariance in {d} features"
                    f" needs at least {d + 1} (set shrinkage > 0)")
        scale = np.sqrt(np.einsum("kii->ki", covs).max(axis=0))
        if np.any(scale <= 0):
            j = int(np.flatnonzero(scale <= 0)[0])
            raise DataFormatError(f"feature {j} has zero variance in every class; it cannot be modelled")
        self._scale = scale
        R = covs / np.outer(scale, scale)[None]  # standardised covariances
        eye = np.eye(d)
        R = (1.0 - s) * R + s * R * eye[None] + float(self.reg_covar) * eye[None]
        chol = []
        for j in range(k):
            try:
                chol.append(np.linalg.cholesky(R[j]))
            except np.linalg.LinAlgError:
                raise DataFormatError(
                    f"covariance of class {self.classes_[j]!r} is singular (collinear features);"
                    " set shrinkage > 0") from None
        self._chol = np.array(chol)
        self.covariance_ = R * np.outer(scale, scale)[None]
        self.var_ = np.einsum("kii->ki", self.covariance_)

    def _mahalanobis_and_logdet(self, X):
        Z = X / self._scale
        M = self.theta_ / self._scale
        k = self.classes_.size
        D2 = np.empty((X.shape[0], k))
        logdet = np.empty(k)
        for j in range(k):
            L = self._chol[j]
            w = np.linalg.solve(L, (Z - M[j]).T)  # L⁻¹ (z − μ)
            D2[:, j] = np.sum(w**2, axis=0)  # (x − μ)ᵀ Σ⁻¹ (x − μ)
            logdet[j] = 2.0 * np.sum(np.log(np.diag(L))) + 2.0 * np.sum(np.log(self._scale))
        return D2, logdet
