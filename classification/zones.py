"""Do two palpated zones differ mechanically?

:func:`compare_zones` takes the identification results of the current zone
and of a previously explored one (one or several trials each) and decides
whether their mechanical parameters differ.  The rule (docs/classification.md):

With a library (or a fitted classifier) — method ``"library"``
    Each zone's class posterior combines its trials as independent draws,
    ``P(c | A) ∝ π_c Π_t p(a_t | c)^(1/T)`` (T the classifier's posterior
    temperature, 1 unless calibrated); the zones differ with probability
    ``P(differ) = 1 − Σ_c P(c | A) P(c | B)`` (the chance that two
    independent class draws from the two posteriors disagree), and
    ``differs = P(differ) > threshold`` (default 0.5).  Drivers are the
    differences of the zone means in units of the library's pooled
    within-class standard deviation.
Without a library — a test at level ``alpha`` (default 0.05)
    * one trial each (``"wald"``): ``χ² = dᵀ (Σ_A + Σ_B)⁻¹ d`` with d the
      parameter difference and Σ the least-squares covariances, p degrees of
      freedom; drivers are the per-parameter ``z = d_i / √(Σ_A + Σ_B)_ii``.
      Least-squares covariances ignore trial-to-trial variability and
      time-correlated residuals, so on real tissue this test is liberal
      (it flags differences more often than alpha): prefer several trials.
    * several trials each: one parameter → Welch's t-test (``"welch"``);
      several → Hotelling's two-sample T² for unequal covariances with the
      Krishnamoorthy–Yu (2004) modified Nel–Van der Merwe degrees of freedom
      (``"hotelling"``).  Drivers are per-parameter Welch t statistics.
    * one trial against several (``"prediction"``): is the single trial a
      plausible new draw from the other zone's trial distribution?
      ``T² = n/(n + 1) dᵀ S⁻¹ d``, ``T² (n − p)/((n − 1) p) ~ F(p, n − p)``
      (one parameter: Student t with n − 1 dof).
    ``differs = p_value < alpha``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats

from classification.bayes import tempered_log_posterior
from classification.library import TissueLibrary, unit_factor
from device.errors import ConfigError, DataFormatError

__all__ = ["Driver", "ZoneComparison", "ZoneEstimates", "compare_zones"]


@dataclass(frozen=True, eq=False)
class ZoneEstimates:
    """Parameter estimates of one zone, one row per trial.

    Attributes
    ----------
    theta : ndarray, shape (n_trials, p)
    parameter_names : tuple of str, length p
    units : tuple of str, length p (``""`` when unknown)
    covariance : ndarray, shape (n_trials, p, p), or None
        Per-trial least-squares covariance (None when unknown).
    """

    theta: np.ndarray
    parameter_names: tuple[str, ...]
    units: tuple[str, ...]
    covariance: np.ndarray | None = None

    @property
    def n_trials(self) -> int:
        return self.theta.shape[0]

    @classmethod
    def from_results(cls, results) -> ZoneEstimates:
        """From IdentificationResult objects.

        Parameters
        ----------
        results : IdentificationResult, or a list of trials where each trial
            is an IdentificationResult or a tuple of them (e.g. the linear and
            the cubic fit of the same record, merged by parameter name;
            their cross-covariance is taken as zero).
        """
        if hasattr(results, "theta"):
            results = [results]
        trials = []
        for trial in results:
            parts = [trial] if hasattr(trial, "theta") else list(trial)
            names, units, theta, blocks = [], [], [], []
            for r in parts:
                names += list(r.parameter_names)
                units += list(r.units)
                theta += list(np.asarray(r.theta, float))
                blocks.append(np.asarray(r.covariance, float))
            if len(set(names)) != len(names):
                raise ConfigError(f"a trial repeats parameter names {names}")
            p = len(names)
            cov = np.zeros((p, p))
            i = 0
            for b in blocks:
                cov[i:i + b.shape[0], i:i + b.shape[0]] = b
                i += b.shape[0]
            trials.append((tuple(names), tuple(units), np.array(theta), cov))
        if not trials:
            raise DataFormatError("no trials given")
        names0 = trials[0][0]
        for t in trials[1:]:
            if t[0] != names0:
                raise ConfigError(f"trials have different parameters: {names0} vs {t[0]}"
                                  " (wrap the models of one trial in a tuple)")
        return cls(np.array([t[2] for t in trials]), names0, trials[0][1],
                   np.array([t[3] for t in trials]))

    @classmethod
    def from_arrays(cls, theta, stderr=None, covariance=None, parameter_names=None,
                    units=None) -> ZoneEstimates:
        """From plain arrays.

        Parameters
        ----------
        theta : array_like, shape (n_trials, p) or (p,)
        stderr : array_like, same shape as theta, optional
            Standard errors (diagonal covariance).
        covariance : array_like, shape (n_trials, p, p) or (p, p), optional
        parameter_names : sequence of str, optional
            Default ``("p0", "p1", …)``.
        units : sequence of str, optional
        """
        th = np.atleast_2d(np.asarray(theta, float))
        if th.ndim != 2 or th.size == 0:
            raise DataFormatError(f"theta must have shape (n_trials, p), got {np.shape(theta)}")
        if not np.all(np.isfinite(th)):
            raise DataFormatError("theta contains NaN/inf")
        n, p = th.shape
        cov = None
        if covariance is not None:
            cov = np.asarray(covariance, float)
            if cov.ndim == 2:
                cov = cov[None]
            if cov.shape != (n, p, p):
                raise DataFormatError(f"covariance must have shape ({n}, {p}, {p}), got {cov.shape}")
        elif stderr is not None:
            se = np.atleast_2d(np.asarray(stderr, float))
            if se.shape != (n, p) or np.any(~np.isfinite(se)) or np.any(se < 0):
                raise DataFormatError(f"stderr must be finite, >= 0, with shape ({n}, {p})")
            cov = np.array([np.diag(s**2) for s in se])
        names = tuple(parameter_names) if parameter_names is not None else tuple(f"p{i}" for i in range(p))
        if len(names) != p:
            raise DataFormatError(f"{len(names)} parameter names for {p} parameters")
        u = tuple(units) if units is not None else ("",) * p
        return cls(th, names, u, cov)

    def select(self, names: Sequence[str]) -> ZoneEstimates:
        """Estimates restricted to ``names`` (in that order)."""
        missing = [n for n in names if n not in self.parameter_names]
        if missing:
            raise ConfigError(f"parameters {missing} not estimated (have {list(self.parameter_names)})")
        idx = [self.parameter_names.index(n) for n in names]
        cov = None if self.covariance is None else self.covariance[:, idx][:, :, idx]
        return ZoneEstimates(self.theta[:, idx], tuple(names), tuple(self.units[i] for i in idx), cov)


@dataclass(frozen=True)
class Driver:
    """One parameter's contribution to a zone difference.

    Attributes
    ----------
    parameter : str
    difference : float
        Current minus previous zone (mean over trials), in the compared units.
    statistic : float
        z (Wald), t (Welch / prediction) or standardised difference (library).
    kind : str
        ``"z"``, ``"t"`` or ``"d"``.
    p_value : float or None
        Two-sided per-parameter p-value (None in library mode).
    """

    parameter: str
    difference: float
    statistic: float
    kind: str
    p_value: float | None = None


@dataclass(frozen=True, eq=False)
class ZoneComparison:
    """Outcome of :func:`compare_zones`.

    Attributes
    ----------
    differs : bool
    method : str
        ``"library"``, ``"wald"``, ``"welch"``, ``"hotelling"`` or ``"prediction"``.
    probability : float or None
        P(differ) (library mode).
    p_value : float or None
        Test p-value (statistical modes).
    statistic : float or None
        χ², T² or t (statistical modes).
    drivers : tuple of Driver
        Ranked by |statistic|, largest first.
    classes : tuple of (str, str) or None
        Predicted class of the current and of the previous zone (library mode).
    parameters : tuple of str
    alpha, threshold : float
    details : dict
        Method-specific numbers (degrees of freedom, posteriors, …).
    """

    differs: bool
    method: str
    probability: float | None
    p_value: float | None
    statistic: float | None
    drivers: tuple[Driver, ...]
    classes: tuple[str, str] | None
    parameters: tuple[str, ...]
    alpha: float
    threshold: float
    details: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary."""
        def clean(v):
            if isinstance(v, dict):
                return {str(k): clean(x) for k, x in v.items()}
            if isinstance(v, (list, tuple)):
                return [clean(x) for x in v]
            if isinstance(v, np.ndarray):
                return v.tolist()
            if isinstance(v, np.generic):
                return v.item()
            return v

        return clean({
            "differs": bool(self.differs), "method": self.method, "probability": self.probability,
            "p_value": self.p_value, "statistic": self.statistic,
            "drivers": [vars(d) for d in self.drivers],
            "classes": list(self.classes) if self.classes is not None else None,
            "parameters": list(self.parameters), "alpha": self.alpha, "threshold": self.threshold,
            "details": self.details,
        })


def _is_result(obj) -> bool:
    return hasattr(obj, "theta") and hasattr(obj, "parameter_names")


def _as_estimates(z) -> ZoneEstimates:
    if isinstance(z, ZoneEstimates):
        return z
    if _is_result(z):
        return ZoneEstimates.from_results(z)
    if isinstance(z, (list, tuple)) and z:
        first = z[0]
        if _is_result(first) or (isinstance(first, (list, tuple)) and first and _is_result(first[0])):
            return ZoneEstimates.from_results(z)
    return ZoneEstimates.from_arrays(z)


def _quad(d: np.ndarray, S: np.ndarray) -> float:
    """dᵀ S⁻¹ d, computed on the scale-free (correlation) form of S.

    SI parameters differ by up to 10¹² in variance (k_l vs k_nl), which
    would make a direct inverse lose precision; the quadratic form is
    invariant to this diagonal scaling.
    """
    D = np.sqrt(np.diag(S))
    if np.any(D <= 0) or not np.all(np.isfinite(D)):
        raise ConfigError("a compared parameter has zero or non-finite variance")
    try:
        return float((d / D) @ np.linalg.solve(S / np.outer(D, D), d / D))
    except np.linalg.LinAlgError:
        raise ConfigError("the covariance is singular; compare fewer parameters") from None


def _rank(drivers):
    return tuple(sorted(drivers, key=lambda d: -abs(d.statistic)))


def compare_zones(current, previous, *, library: TissueLibrary | None = None, classifier=None,
                  parameters: Sequence[str] | None = None, alpha: float = 0.05,
                  threshold: float = 0.5) -> ZoneComparison:
    """Decide whether two zones' mechanical parameters differ.

    Parameters
    ----------
    current, previous : IdentificationResult, list of trials, ZoneEstimates or array
        Each zone's estimates (see :meth:`ZoneEstimates.from_results`); a
        plain array of shape (n_trials, p) has no standard errors.
    library : TissueLibrary, optional
        Enables the library rule; its full-covariance classifier is used
        when it has covariances, the naive one otherwise.
    classifier : fitted classifier, optional
        Used instead of one built from ``library`` (its ``feature_names_in_``
        name the parameters unless ``parameters`` is given).
    parameters : sequence of str, optional
        Parameters to compare (default: library/classifier features, else
        every parameter).
    alpha : float
        Significance level of the statistical tests.
    threshold : float
        P(differ) above which the library rule says "differs".

    Returns
    -------
    ZoneComparison
    """
    if not 0.0 < alpha < 1.0:
        raise ConfigError(f"alpha must be in (0, 1), got {alpha!r}")
    if not 0.0 < threshold < 1.0:
        raise ConfigError(f"threshold must be in (0, 1), got {threshold!r}")
    A, B = _as_estimates(current), _as_estimates(previous)
    if library is not None or classifier is not None:
        return _compare_library(A, B, library, classifier, parameters, alpha, threshold)
    names = list(parameters) if parameters is not None else list(A.parameter_names)
    A, B = A.select(names), B.select(names)
    if A.units != B.units and all(A.units) and all(B.units):
        scale = np.array([unit_factor(ub, ua) for ua, ub in zip(A.units, B.units)])
        B = ZoneEstimates(B.theta * scale, A.parameter_names, A.units,
                          None if B.covariance is None else B.covariance * np.outer(scale, scale)[None])
    nA, nB = A.n_trials, B.n_trials
    if nA == 1 and nB == 1:
        return _wald(A, B, alpha, threshold)
    if nA >= 2 and nB >= 2:
        return _two_sample(A, B, alpha, threshold)
    return _prediction(A, B, alpha, threshold)


def _wald(A, B, alpha, threshold):
    if A.covariance is None or B.covariance is None:
        raise ConfigError("one trial per zone needs standard errors or covariances for a Wald test")
    d = A.theta[0] - B.theta[0]
    V = A.covariance[0] + B.covariance[0]  # Σ_A + Σ_B
    chi2 = _quad(d, V)  # χ² = dᵀ (Σ_A + Σ_B)⁻¹ d
    p = d.size
    pv = float(stats.chi2.sf(chi2, p))
    z = d / np.sqrt(np.diag(V))
    drivers = [Driver(n, float(di), float(zi), "z", float(2 * stats.norm.sf(abs(zi))))
               for n, di, zi in zip(A.parameter_names, d, z)]
    return ZoneComparison(pv < alpha, "wald", None, pv, chi2, _rank(drivers), None, A.parameter_names,
                          alpha, threshold, {"dof": p})


def _welch_drivers(A, B):
    """Per-parameter Welch t-tests: (drivers, degrees of freedom)."""
    out, dofs = [], []
    for j, n in enumerate(A.parameter_names):
        a, b = A.theta[:, j], B.theta[:, j]
        res = stats.ttest_ind(a, b, equal_var=False)
        t = float(res.statistic) if np.isfinite(res.statistic) else 0.0
        out.append(Driver(n, float(a.mean() - b.mean()), t, "t",
                          float(res.pvalue) if np.isfinite(res.pvalue) else 1.0))
        dofs.append(float(getattr(res, "df", np.nan)))
    return out, dofs


def _two_sample(A, B, alpha, threshold):
    drivers, dofs = _welch_drivers(A, B)
    p = len(A.parameter_names)
    if p == 1:
        dr = drivers[0]
        return ZoneComparison(dr.p_value < alpha, "welch", None, dr.p_value, dr.statistic, tuple(drivers),
                              None, A.parameter_names, alpha, threshold,
                              {"dof": dofs[0], "n_trials": [A.n_trials, B.n_trials]})
    n1, n2 = A.n_trials, B.n_trials
    if n1 + n2 - 2 < p:
        raise ConfigError(f"{n1} + {n2} trials are too few for a {p}-parameter Hotelling test")
    d = A.theta.mean(0) - B.theta.mean(0)
    V1 = np.cov(A.theta, rowvar=False, ddof=1) / n1
    V2 = np.cov(B.theta, rowvar=False, ddof=1) / n2
    S = V1 + V2  # S̃ = S₁/n₁ + S₂/n₂
    T2 = _quad(d, S)  # T² = dᵀ S̃⁻¹ d
    D = np.sqrt(np.diag(S))  # traces below are invariant to this scaling
    V1, V2, S = V1 / np.outer(D, D), V2 / np.outer(D, D), S / np.outer(D, D)
    Si = np.linalg.inv(S)
    # Krishnamoorthy & Yu (2004): ν = (p + p²) / Σ_i [tr((V_i S̃⁻¹)²) + tr(V_i S̃⁻¹)²] / (n_i − 1)
    den = sum((np.trace(Vi @ Si @ Vi @ Si) + np.trace(Vi @ Si) ** 2) / (ni - 1)
              for Vi, ni in ((V1, n1), (V2, n2)))
    nu = (p + p * p) / den
    dfd = nu - p + 1
    if dfd <= 0:
        raise ConfigError(f"too few trials for a {p}-parameter Hotelling test (ν = {nu:.3g})")
    F = T2 * dfd / (nu * p)  # T² ~ ν p/(ν − p + 1) F(p, ν − p + 1)
    pv = float(stats.f.sf(F, p, dfd))
    return ZoneComparison(pv < alpha, "hotelling", None, pv, T2, _rank(drivers), None, A.parameter_names,
                          alpha, threshold, {"nu": float(nu), "F": float(F), "dof": [p, float(dfd)],
                                             "n_trials": [n1, n2]})


def _prediction(A, B, alpha, threshold):
    single, multi, sign = (A, B, 1.0) if A.n_trials == 1 else (B, A, -1.0)
    n, p = multi.n_trials, len(A.parameter_names)
    if n <= p:
        raise ConfigError(f"{n} trials are too few to test one trial against them in {p} parameters")
    mu = multi.theta.mean(0)
    S = np.atleast_2d(np.cov(multi.theta, rowvar=False, ddof=1))
    d = single.theta[0] - mu
    T2 = n / (n + 1.0) * _quad(d, S)  # T² = n/(n+1) dᵀ S⁻¹ d
    F = T2 * (n - p) / ((n - 1.0) * p)
    pv = float(stats.f.sf(F, p, n - p))
    se = np.sqrt(np.diag(S) * (1.0 + 1.0 / n))
    tvals = d / se
    drivers = [Driver(nm, float(sign * di), float(sign * ti), "t", float(2 * stats.t.sf(abs(ti), n - 1)))
               for nm, di, ti in zip(A.parameter_names, d, tvals)]
    return ZoneComparison(pv < alpha, "prediction", None, pv, T2, _rank(drivers), None, A.parameter_names,
                          alpha, threshold, {"dof": [p, n - p], "n_trials": [A.n_trials, B.n_trials]})


def _compare_library(A, B, library, classifier, parameters, alpha, threshold):
    if classifier is None:
        kind = "full" if all(c.covariance is not None for c in library.classes) else "naive"
        classifier = library.to_classifier(kind, features=parameters)
    feats = list(parameters) if parameters is not None else (
        list(classifier.feature_names_in_) if hasattr(classifier, "feature_names_in_") else None)
    if feats is None:
        raise ConfigError("the classifier has no feature names: pass parameters=[...]")
    A, B = A.select(feats), B.select(feats)
    if library is not None:
        lib = library.subset(feats)
        units = lib.feature_units
        conv = []
        for Z in (A, B):
            a = np.array([unit_factor(u, lu) if (u and lu) else 1.0 for u, lu in zip(Z.units, units)])
            conv.append(Z.theta * a)
        XA, XB = conv
        pooled = np.sqrt(np.mean([c.std**2 for c in lib.classes], axis=0))
    else:
        XA, XB = A.theta, B.theta
        pooled = np.sqrt(np.mean(classifier.var_, axis=0))
    logprior = np.log(classifier.class_prior_)

    def zone_posterior(X):
        # log π_c + Σ_t log p(a_t|c) / T: each trial's evidence tempered as the classifier tempers one sample's
        ll = classifier.log_likelihood(X).sum(axis=0)
        return np.exp(tempered_log_posterior(ll[None, :], logprior, classifier.temperature)[0])

    PA, PB = zone_posterior(XA), zone_posterior(XB)
    p_differ = float(np.clip(1.0 - PA @ PB, 0.0, 1.0))  # P(differ) = 1 − Σ_c P(c|A) P(c|B)
    labels = []
    for X, P in ((XA, PA), (XB, PB)):
        lab = classifier.classes_[int(np.argmax(P))]
        if getattr(classifier, "unknown_threshold", None) is not None:
            unk = np.mean(classifier.novelty_pvalue(X) < float(classifier.unknown_threshold))
            if unk > 0.5:
                lab = classifier.unknown_label
        labels.append(lab.item() if isinstance(lab, np.generic) else lab)
    dmean = XA.mean(0) - XB.mean(0)
    drivers = [Driver(n, float(di), float(di / s) if s > 0 else 0.0, "d")
               for n, di, s in zip(feats, dmean, pooled)]
    classes = [c.item() if isinstance(c, np.generic) else c for c in classifier.classes_]
    details = {"posterior_current": dict(zip(map(str, classes), PA.tolist())),
               "posterior_previous": dict(zip(map(str, classes), PB.tolist())),
               "n_trials": [A.n_trials, B.n_trials], "classifier": type(classifier).__name__}
    if classifier.unknown_label in labels:
        details["warning"] = "a zone looks unlike every library class; P(differ) is over known classes only"
    return ZoneComparison(p_differ > threshold, "library", p_differ, None, None, _rank(drivers),
                          (labels[0], labels[1]), tuple(feats), alpha, threshold, details)
