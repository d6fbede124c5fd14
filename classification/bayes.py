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
Calibration
    ``temperature = T`` tempers the likelihood, ``P(c | x) ∝ π_c p(x | c)^(1/T)``.
    The naive product of eq 21 multiplies the evidence of correlated
    features as if it were independent (k_l and k_nl of one record have a
    within-class correlation above 0.99), so its posteriors are too
    confident; :func:`fit_temperature` picks T ≥ 1 by minimising the
    negative log-likelihood of out-of-fold posteriors
    (:func:`cross_validated_log_likelihood`), and :func:`calibration_summary`
    measures a posterior's calibration on labelled held-out samples:
    reliability bins (:func:`calibration_curve`), the expected calibration
    error (:func:`expected_calibration_error`), log loss and Brier score.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
import math
from typing import Any, Mapping, Sequence

import numpy as np
from scipy import optimize, stats
from scipy.special import logsumexp

from device.errors import ConfigError, DataFormatError, NotFittedError

__all__ = [
    "CalibrationCurve",
    "FullCovarianceGaussianClassifier",
    "GaussianBayesClassifier",
    "calibration_curve",
    "calibration_summary",
    "check_features",
    "check_temperature",
    "cross_validated_log_likelihood",
    "expected_calibration_error",
    "fit_temperature",
    "stratified_folds",
    "tempered_log_posterior",
]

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


def check_temperature(temperature) -> float:
    """A posterior temperature as a float; ConfigError unless finite and > 0."""
    try:
        T = float(temperature)
    except (TypeError, ValueError):
        raise ConfigError(f"temperature must be a number > 0, got {temperature!r}") from None
    if not (math.isfinite(T) and T > 0.0):
        raise ConfigError(f"temperature must be a finite number > 0, got {temperature!r}")
    return T


def tempered_log_posterior(log_likelihood, log_prior, temperature: float = 1.0) -> np.ndarray:
    """``log P(c | x)`` with ``P(c | x) ∝ π_c p(x | c)^(1/T)``.

    Parameters
    ----------
    log_likelihood : array_like, shape (n, k)
        ``log p(x | c)`` per sample and class.
    log_prior : array_like, shape (k,)
        ``log π_c``.
    temperature : float > 0

    Returns
    -------
    ndarray, shape (n, k)
        Normalised log posteriors.
    """
    T = check_temperature(temperature)
    jll = np.asarray(log_likelihood, float) / T + np.asarray(log_prior, float)[None, :]
    return jll - logsumexp(jll, axis=1, keepdims=True)


def stratified_folds(y, k: int, seed: int = 0) -> np.ndarray:
    """Fold index (0..k−1) of each sample, stratified by class and seeded.

    Each class's samples are shuffled (``default_rng(seed)``) and dealt
    round-robin, so every fold holds ⌊n_c/k⌋ or ⌈n_c/k⌉ of each class.

    Raises
    ------
    ConfigError
        ``k`` not an integer ≥ 2.
    """
    y = np.asarray(y)
    if int(k) != k or k < 2:
        raise ConfigError(f"folds must be an integer >= 2, got {k!r}")
    rng = np.random.default_rng(seed)
    out = np.empty(y.size, int)
    offset = 0
    for c in np.unique(y):
        idx = rng.permutation(np.flatnonzero(y == c))
        out[idx] = (np.arange(idx.size) + offset) % int(k)
        offset += idx.size
    return out


def cross_validated_log_likelihood(make, X, y, fold_of) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Out-of-fold class log-likelihoods: for each fold, fit ``make()`` on the others.

    Parameters
    ----------
    make : callable
        Returns a fresh unfitted classifier (its temperature is ignored here).
    X : array_like, shape (n, d)
    y : array_like, shape (n,)
    fold_of : array_like of int, shape (n,)
        Fold of each sample (``arange(n)``: leave-one-out).

    Returns
    -------
    log_likelihood : ndarray, shape (n, k)
        ``log p(x_i | c)`` from the classifier that did not see sample i.
    log_prior : ndarray, shape (k,)
        The classifiers' log priors (those of the last fold; equal by default).
    classes : ndarray, shape (k,)
        Column order (sorted labels).

    Raises
    ------
    DataFormatError
        A fold leaves a class with too few samples to fit (from ``fit``) or
        with none at all.
    """
    X = check_features(X)
    y = np.asarray(y)
    fold_of = np.asarray(fold_of)
    classes = np.unique(y)
    ll = np.empty((y.size, classes.size))
    log_prior = np.zeros(classes.size)
    for f in np.unique(fold_of):
        te = fold_of == f
        clf = make().fit(X[~te], y[~te])
        if clf.classes_.size != classes.size:
            raise DataFormatError(f"fold {f} leaves no training sample of some class")
        ll[te] = clf.log_likelihood(X[te])
        log_prior = np.log(clf.class_prior_)
    return ll, log_prior, classes


def _class_index(y_true, classes) -> np.ndarray:
    index = {c: i for i, c in enumerate(np.asarray(classes).tolist())}
    try:
        return np.array([index[c] for c in np.asarray(y_true).tolist()], int)
    except KeyError as exc:
        raise DataFormatError(f"label {exc.args[0]!r} is not one of the classes {list(index)}") from None


def fit_temperature(log_likelihood, y_true, classes, log_prior=None, *,
                    bounds: tuple[float, float] = (1.0, 100.0)) -> float:
    """Posterior temperature minimising the negative log-likelihood of held-out labels.

    Minimises ``−Σ_i log P_T(y_i | x_i)`` over T in ``bounds``, with
    ``P_T(c | x) ∝ π_c p(x | c)^(1/T)`` (temperature scaling, Guo et al.
    2017, applied to a generative classifier's likelihoods).  The loss is
    convex in 1/T, so the bounded scalar search finds the global minimum.

    Parameters
    ----------
    log_likelihood : array_like, shape (n, k)
        Out-of-sample ``log p(x_i | c)`` (e.g. :func:`cross_validated_log_likelihood`).
    y_true : array_like, shape (n,)
        True labels.
    classes : array_like, shape (k,)
        Labels of the columns.
    log_prior : array_like, shape (k,), optional
        Default: equal priors.
    bounds : (float, float)
        Range of T.  The lower bound 1 (default) only ever softens: on
        separable held-out samples the loss keeps falling as T → 0, and a
        sharpened posterior would be over-confident on the next sample.

    Returns
    -------
    float
    """
    ll = np.asarray(log_likelihood, float)
    if ll.ndim != 2 or ll.shape[0] == 0 or not np.all(np.isfinite(ll)):
        raise DataFormatError(f"log_likelihood must be a finite (n, k) array, got shape {ll.shape}")
    idx = _class_index(y_true, classes)
    if idx.size != ll.shape[0]:
        raise DataFormatError(f"{idx.size} labels for {ll.shape[0]} rows of log-likelihoods")
    lp = np.full(ll.shape[1], -math.log(ll.shape[1])) if log_prior is None else np.asarray(log_prior, float)
    lo, hi = (check_temperature(b) for b in bounds)
    if not lo <= hi:
        raise ConfigError(f"temperature bounds must be increasing, got {bounds!r}")
    if lo == hi:
        return lo
    rows = np.arange(idx.size)

    def nll(beta):  # β = 1/T
        jll = beta * ll + lp[None, :]
        return float(np.mean(logsumexp(jll, axis=1) - jll[rows, idx]))

    res = optimize.minimize_scalar(nll, bounds=(1.0 / hi, 1.0 / lo), method="bounded",
                                   options={"xatol": 1e-6})
    # the bounded search never evaluates the ends exactly: keep an end when it is no worse
    best = min((1.0 / hi, 1.0 / lo, float(res.x)), key=nll)
    return float(1.0 / best)


@dataclass(frozen=True)
class CalibrationCurve:
    """Reliability diagram data: top-class confidence against accuracy, per bin.

    Attributes
    ----------
    edges : ndarray, shape (b + 1,)
        Bin edges on [0, 1] (equal width).
    count : ndarray of int, shape (b,)
        Samples per bin.
    confidence : ndarray, shape (b,)
        Mean top-class probability in each bin (NaN for an empty bin).
    accuracy : ndarray, shape (b,)
        Fraction of those samples whose top class is right (NaN when empty).
    """

    edges: np.ndarray
    count: np.ndarray
    confidence: np.ndarray
    accuracy: np.ndarray

    @property
    def ece(self) -> float:
        """Expected calibration error ``Σ_b (n_b/n) |acc_b − conf_b|``."""
        n = self.count.sum()
        used = self.count > 0
        return float(np.sum(self.count[used] / n * np.abs(self.accuracy[used] - self.confidence[used])))


def _proba_and_index(y_true, proba, classes):
    P = np.asarray(proba, float)
    if P.ndim != 2 or P.shape[0] == 0 or P.shape[1] != len(classes):
        raise DataFormatError(f"proba must have shape (n, {len(classes)}), got {P.shape}")
    if not np.all(np.isfinite(P)) or np.any(P < 0):
        raise DataFormatError("proba contains negative or non-finite values")
    idx = _class_index(y_true, classes)
    if idx.size != P.shape[0]:
        raise DataFormatError(f"{idx.size} labels for {P.shape[0]} rows of probabilities")
    return P, idx


def calibration_curve(y_true, proba, classes, *, n_bins: int = 10) -> CalibrationCurve:
    """Top-label reliability bins of posterior probabilities.

    Parameters
    ----------
    y_true : array_like, shape (n,)
        True labels.
    proba : array_like, shape (n, k)
        Posteriors, columns in ``classes`` order.
    classes : array_like, shape (k,)
    n_bins : int
        Equal-width bins on [0, 1]; a confidence of exactly 1 falls in the last.

    Returns
    -------
    CalibrationCurve
    """
    if int(n_bins) != n_bins or n_bins < 1:
        raise ConfigError(f"n_bins must be an integer >= 1, got {n_bins!r}")
    P, idx = _proba_and_index(y_true, proba, classes)
    conf = P.max(axis=1)
    correct = (np.argmax(P, axis=1) == idx).astype(float)
    edges = np.linspace(0.0, 1.0, int(n_bins) + 1)
    b = np.minimum(np.floor(conf * int(n_bins)).astype(int), int(n_bins) - 1)  # bin i holds [i/b, (i+1)/b)
    count = np.bincount(b, minlength=int(n_bins))
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_conf = np.bincount(b, conf, int(n_bins)) / count
        acc = np.bincount(b, correct, int(n_bins)) / count
    return CalibrationCurve(edges, count, np.where(count > 0, mean_conf, np.nan), np.where(count > 0, acc, np.nan))


def expected_calibration_error(y_true, proba, classes, *, n_bins: int = 10) -> float:
    """Top-label expected calibration error, ``Σ_b (n_b/n) |acc_b − conf_b|`` (0 = calibrated).

    Parameters as for :func:`calibration_curve`.
    """
    return calibration_curve(y_true, proba, classes, n_bins=n_bins).ece


def calibration_summary(y_true, proba, classes, *, n_bins: int = 10) -> dict[str, Any]:
    """Calibration and accuracy of posteriors on labelled samples (JSON-ready).

    Returns
    -------
    dict
        ``n``, ``accuracy`` (top class right), ``mean_confidence`` (mean top
        probability), ``ece`` (:func:`expected_calibration_error`),
        ``log_loss`` (mean −ln P(true class), probabilities floored at 1e-300),
        ``brier`` (mean Σ_c (P_c − 1[c = true])²) and ``bins``
        (``edges``, ``count``, ``confidence``, ``accuracy``; None for empty bins).
    """
    P, idx = _proba_and_index(y_true, proba, classes)
    curve = calibration_curve(y_true, P, classes, n_bins=n_bins)
    rows = np.arange(idx.size)
    onehot = np.zeros_like(P)
    onehot[rows, idx] = 1.0
    nan_none = lambda a: [None if not np.isfinite(v) else float(v) for v in a]  # noqa: E731
    return {
        "n": int(idx.size),
        "accuracy": float(np.mean(np.argmax(P, axis=1) == idx)),
        "mean_confidence": float(np.mean(P.max(axis=1))),
        "ece": curve.ece,
        "log_loss": float(np.mean(-np.log(np.maximum(P[rows, idx], 1e-300)))),
        "brier": float(np.mean(np.sum((P - onehot) ** 2, axis=1))),
        "bins": {"edges": curve.edges.tolist(), "count": curve.count.tolist(),
                 "confidence": nan_none(curve.confidence), "accuracy": nan_none(curve.accuracy)},
    }


class _GaussianClassifierBase(ABC):
    """Shared machinery: statistics → log-likelihood → posterior → label."""

    _kind = "base"

    def __init__(self, *, priors=None, unknown_threshold: float | None = None,
                 unknown_label: Any = "unknown", temperature: float = 1.0):
        self.priors = priors
        self.unknown_threshold = unknown_threshold
        self.unknown_label = unknown_label
        self.temperature = temperature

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
        check_temperature(self.temperature)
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
        """Log posterior ``log P(c | x)``, shape (n, k), columns in ``classes_`` order.

        With ``temperature`` T the likelihood is tempered,
        ``P(c | x) ∝ π_c p(x | c)^(1/T)`` (T = 1: eqs 19–21 as they stand).
        """
        return tempered_log_posterior(self.log_likelihood(X), np.log(self.class_prior_), self.temperature)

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
        temp = f", temperature={self.temperature!r}" if self.temperature != 1.0 else ""
        return (f"{type(self).__name__}(priors={self.priors!r}, unknown_threshold={self.unknown_threshold!r}"
                f"{temp}{fitted})")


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
    temperature : float > 0
        Posterior temperature T, ``P(c | x) ∝ π_c p(x | c)^(1/T)`` (default 1:
        eq 21 as it stands).  T > 1 softens an over-confident posterior (see
        :func:`fit_temperature`); the predicted class, with equal priors, and
        the novelty p-value do not depend on it.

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
                 unknown_threshold: float | None = None, unknown_label: Any = "unknown",
                 temperature: float = 1.0):
        super().__init__(priors=priors, unknown_threshold=unknown_threshold, unknown_label=unknown_label,
                         temperature=temperature)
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
    priors, unknown_threshold, unknown_label, temperature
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
                 unknown_threshold: float | None = None, unknown_label: Any = "unknown",
                 temperature: float = 1.0):
        super().__init__(priors=priors, unknown_threshold=unknown_threshold, unknown_label=unknown_label,
                         temperature=temperature)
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
