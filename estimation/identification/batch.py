"""Batch least squares (eq 17), its standard errors, and the excitation checks.

Stack one regressor row per fitted sample (docs/method.md, eq 17):

    Y θ = f,        θ̂ = (Yᵀ Y)⁻¹ Yᵀ f                                    (17)

computed by SVD of Y with its columns scaled to unit norm (the raw columns
differ by 10⁶ in SI: δ ~ 1e-3 m, δ³ ~ 1e-9 m³).

Standard errors
---------------
``σ² = RSS / (N − p)``, ``cov θ̂ = σ² (YᵀY)⁻¹``.  They assume white,
homoscedastic residuals.  Residuals of observer-estimated forces are
correlated in time, so these standard errors are optimistic (too small) by
roughly the square root of the residual correlation length in samples;
trial-to-trial spread is the honest uncertainty.

:func:`newey_west_covariance` is the correlation-robust alternative
(``identify(..., correlation_time=…)``): the sandwich
``(JᵀJ)⁻¹ S (JᵀJ)⁻¹`` with ``S = Σ_|l|≤L w_l Σ_k r_k r_{k−l} j_k j_{k−l}ᵀ``
and Bartlett weights ``w_l = 1 − |l| / (L + 1)`` (Newey & West 1987).  On
zero-phase signals (estimation.zero_phase, 0.1 s smoother) with L = 0.2 s
its standard errors match the trial-to-trial spread of k3 and b within
−30 … +45 % in simulation, where the white-residual ones are 3–7 times too
small (docs/identification.md, "Honest uncertainty").

Excitation
----------
:func:`check_excitation` refuses data that cannot separate the parameters:
an all-zero regressor column (``v ≡ 0`` leaves a damping term
unidentifiable), a column-scaled condition number above ``MAX_CONDITION`` =
1e3 (relative force noise amplified more than a thousandfold), or a
velocity term at nearly constant velocity (``std(v)/|mean(v)| <
MIN_VELOCITY_VARIATION`` = 5 %) that would be collinear if v were exactly
constant: then the only "excitation" is differentiation noise.  A constant v
with nothing to be collinear with (the linear model with a given x0) is
accepted, with a warning that ``b v`` is then a constant force offset, not
damping.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from device.errors import IdentificationError
from estimation.identification.models import LinearInParametersModel

__all__ = [
    "MAX_CONDITION",
    "MIN_VELOCITY_VARIATION",
    "check_excitation",
    "least_squares",
    "newey_west_covariance",
    "parameter_covariance",
    "standard_errors",
    "symmetrised",
]

#: Largest accepted condition number of the column-scaled regressor (or of the
#: column-scaled Jacobian when x0 is fitted).  Beyond it the columns are
#: collinear in practice: relative force noise is amplified more than a
#: thousandfold into the parameters (1 % force noise -> 10x parameter errors).
MAX_CONDITION = 1e3
#: Smallest coefficient of variation std(v)/|mean(v)| for which a velocity
#: term counts as excited.  Below it (constant-speed compression, whose v is
#: constant up to differentiation noise) the velocity column is checked as if
#: v were exactly constant.
MIN_VELOCITY_VARIATION = 0.05


def least_squares(Y: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Solve ``Y θ = f`` in the least-squares sense (eq 17), column-scaled.

    Parameters
    ----------
    Y : ndarray, shape (N, p)
        Regressor, no all-zero column.
    f : ndarray, shape (N,)
        Force, N.

    Returns
    -------
    theta : ndarray, shape (p,)
        ``(YᵀY)⁻¹ Yᵀ f`` computed by SVD of the column-scaled Y.
    inv_gram : ndarray, shape (p, p)
        ``(YᵀY)⁻¹`` (multiply by σ² for the covariance).
    rss : float
        Residual sum of squares, N².
    condition_number : float
        Condition number of Y with unit-norm columns (inf if singular).
    """
    scale = np.linalg.norm(Y, axis=0)
    if np.any(scale == 0):
        raise IdentificationError("regressor has an all-zero column")
    Ys = Y / scale
    U, s, Vt = np.linalg.svd(Ys, full_matrices=False)
    cond = float(s[0] / s[-1]) if s[-1] > 0 else math.inf
    if not math.isfinite(cond):
        raise IdentificationError("regressor is rank-deficient")
    theta_s = Vt.T @ ((U.T @ f) / s)  # θ_s = V S⁻¹ Uᵀ f                         (17)
    theta = theta_s / scale
    inv_gram = (Vt.T / s**2) @ Vt / np.outer(scale, scale)  # (YᵀY)⁻¹ = D⁻¹ V S⁻² Vᵀ D⁻¹
    r = f - Y @ theta
    return theta, inv_gram, float(r @ r), cond


def symmetrised(cov: np.ndarray) -> np.ndarray:
    """``(C + Cᵀ) / 2``: removes the rounding asymmetry of a computed covariance, shape (p, p)."""
    return 0.5 * (cov + cov.T)


def parameter_covariance(rss: float, dof: int, inv_gram: np.ndarray) -> np.ndarray:
    """``cov θ̂ = σ² (YᵀY)⁻¹`` with ``σ² = RSS / dof``, symmetrised, shape (p, p).

    Parameters
    ----------
    rss : float
        Residual sum of squares, N².
    dof : int
        Residual degrees of freedom ``N − p``.
    inv_gram : ndarray, shape (p, p)
        ``(YᵀY)⁻¹`` from :func:`least_squares`.
    """
    sigma2 = rss / dof  # σ² = RSS / (N − p)
    return symmetrised(sigma2 * inv_gram)  # cov θ̂ = σ² (YᵀY)⁻¹


def newey_west_covariance(J: np.ndarray, r: np.ndarray, lags: int, index: np.ndarray | None = None) -> np.ndarray:
    """Correlation-robust covariance of a least-squares fit (Bartlett kernel), shape (p, p).

    Parameters
    ----------
    J : ndarray, shape (N, p)
        The fit's Jacobian (the regressor Y, or ``[Y, −(∂Y/∂δ) θ]`` when x0 is fitted), rows in time order.
    r : ndarray, shape (N,)
        Residuals f − Y θ̂, N.
    lags : int
        Bandwidth L ≥ 0 in samples (0: White's heteroscedasticity-robust covariance).
    index : ndarray of int, shape (N,), optional
        Each row's sample number in the original record, increasing.  Given, the weight of a pair is
        that of its distance in samples, so rows on either side of a gap in the selection are not
        treated as neighbours; None: consecutive rows are one sample apart.

    Notes
    -----
    Columns are scaled to unit norm first, as in :func:`least_squares`.  A
    hand-written sandwich rather than statsmodels' ``cov_hac``: ten lines
    against a dependency (and pandas) for the identification layer.
    """
    sc = np.linalg.norm(J, axis=0)
    sc[sc == 0] = 1.0
    U = (J / sc) * r[:, None]                  # u_k = r_k j_k
    S = U.T @ U                                 # l = 0
    idx = None if index is None else np.asarray(index)
    for m in range(1, min(int(lags), len(r) - 1) + 1):   # rows m apart (≥ m samples apart)
        if idx is None:
            G = U[m:].T @ U[:-m]                # Σ_k u_k u_{k−l}ᵀ
            S += (1.0 - m / (lags + 1.0)) * (G + G.T)   # Bartlett weight w_l = 1 − l / (L + 1)
        else:
            w = np.clip(1.0 - (idx[m:] - idx[:-m]) / (lags + 1.0), 0.0, None)   # w of the pair's distance in samples
            G = (U[m:] * w[:, None]).T @ U[:-m]
            S += G + G.T
    bread = np.linalg.pinv((J / sc).T @ (J / sc))       # (JᵀJ)⁻¹ of the scaled columns
    return symmetrised((bread @ S @ bread) / np.outer(sc, sc))   # (JᵀJ)⁻¹ S (JᵀJ)⁻¹


def standard_errors(cov: np.ndarray) -> np.ndarray:
    """``sqrt(diag(cov))`` (negative rounding residue clipped to 0), shape (p,)."""
    return np.sqrt(np.clip(np.diag(cov), 0, None))


def _scaled_cond(M: np.ndarray) -> float:
    """2-norm condition number of M with unit-norm columns (inf if a column is zero)."""
    sc = np.linalg.norm(M, axis=0)
    if np.any(sc == 0) or not np.all(np.isfinite(sc)):
        return math.inf
    s = np.linalg.svd(M / sc, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else math.inf


def _collinear_names(M: np.ndarray, names: Sequence[str]) -> list[str]:
    """Names carrying the smallest right singular vector of the column-scaled M."""
    w = np.abs(np.linalg.svd(M / np.linalg.norm(M, axis=0), full_matrices=False)[2][-1])
    return [n for n, wi in zip(names, w) if wi > 0.2]


def _velocity_variation(v: np.ndarray) -> float:
    """Coefficient of variation std(v)/|mean(v)| (inf when the mean is 0)."""
    mean = abs(float(np.mean(v)))
    return float(np.std(v)) / mean if mean > 0 else math.inf


def check_excitation(m: LinearInParametersModel, delta: np.ndarray, v: np.ndarray,
                      theta: np.ndarray | None = None) -> tuple[float, list[str]]:
    """Raise IdentificationError when the data cannot separate the parameters.

    With ``theta`` the check is on the x0-fit Jacobian ``[Y, −(∂Y/∂δ) θ]``.
    Returns the column-scaled condition number and warnings.
    """
    names = list(m.parameter_names)
    Y = m.regressor(delta, v)
    scale = np.linalg.norm(Y, axis=0)
    for j, (name, s) in enumerate(zip(names, scale)):
        if s == 0 or not np.isfinite(s):
            hint = "the indentation term"
            if m.unit_bases[j] == "N·s":
                hint = ("v; v ≡ 0 (static data) cannot identify damping: use an elastic-only"
                        " model such as 'linear-elastic' or 'cubic-elastic'")
            raise IdentificationError(
                f"no excitation: the regressor column of {name} is identically zero in the fitted"
                f" samples ({hint})")

    def build(vv):
        Yv = m.regressor(delta, vv)
        if theta is None:
            return Yv, names
        return np.column_stack([Yv, -(m.regressor_derivative(delta, vv) @ theta)]), names + ["x0"]

    warnings: list[str] = []
    cv = _velocity_variation(v)
    if "N·s" in m.unit_bases and cv < MIN_VELOCITY_VARIATION:
        Mc, labels = build(np.full_like(v, np.mean(v)))
        if _scaled_cond(Mc) > MAX_CONDITION:
            raise IdentificationError(
                f"no excitation: v is nearly constant (variation {100 * cv:.2g} % <"
                f" {100 * MIN_VELOCITY_VARIATION:g} %), and at constant velocity"
                f" {', '.join(_collinear_names(Mc, labels))} cannot be separated ("
                + ("b·v is then a constant force offset that absorbs k·x0"
                   if theta is not None else "use an elastic-only model") + ")")
        warnings.append(
            f"v is nearly constant (variation {100 * cv:.2g} %): the damping term acts as a constant"
            " force offset and is not a damping estimate")
    M, labels = build(v)
    cond = _scaled_cond(M)
    what = "the x0-fit Jacobian" if theta is not None else "the regressor"
    if cond > MAX_CONDITION:
        raise IdentificationError(
            f"no excitation: {what} is rank-deficient (condition number {cond:.3g} >"
            f" MAX_CONDITION={MAX_CONDITION:g}); {', '.join(_collinear_names(M, labels))} are not"
            " separately identifiable from these data")
    return cond, warnings

