"""The contact point x0: the rules that give it, detection, and the variable-projection fit.

Contact point x0 (keyword ``x0`` of :func:`~estimation.identification.identify`)
-------------------------------------------------------------------------------
* a float: *given*; used as is.
* ``"detect"``: the position at the first sample where ``f`` first exceeds
  ``contact_threshold``, linearly interpolated between that sample and the
  one before it (:func:`detect_contact`).  It is biased *late* by roughly
  ``contact_threshold / k`` (0.2 mm for 0.05 N on a 0.23 N/mm gel) and is
  meaningless when the record starts in contact (then it returns the first
  position and warns).
* ``"fit"``: variable projection (:func:`fit_x0`).  For each candidate x0
  the model parameters are the linear LS solution, so the residual norm is a
  scalar function of x0; it is minimised with a 41-point grid followed by
  :func:`scipy.optimize.minimize_scalar` (bounded) on the bracket
  ``[x_c − 3 R, x_c]`` where ``x_c`` is the shallowest position among the
  contact samples (at or just after the detected contact: no sample in
  contact may have δ < 0) and ``R`` the range of the fitted positions
  (override with ``x0_bounds``; its upper end is still capped at ``x_c``).
  When the fit ends at the lower end of that default bracket, the bracket
  is widened ``X0_WIDEN_FACTOR``-fold, up to ``X0_WIDEN`` times: a
  stiffening tissue pressed over a narrow force range has its contact point
  several position ranges above the data (a cubic law pressed by eq 22
  after its first second, 0.79–1.36 N, spans δ 1 → 1.20, so x0 lies 5
  ranges above the shallowest sample).
  Standard errors then come from the full Jacobian ``[Y, ∂(Yθ)/∂x0]`` so
  they include the uncertainty of x0.  x0 is not identifiable when
  ``∂(Yθ)/∂x0`` is collinear with the regressors — e.g. the linear model at
  constant velocity, where ``b v`` is a constant that absorbs ``k x0`` — and
  ``"fit"`` then raises.
* ``None`` (default): ``"fit"``, falling back to ``"detect"`` (with a
  warning in :attr:`IdentificationResult.warnings`) when x0 is not jointly
  identifiable.  Fitting is the default because detection is biased by the
  threshold and by force-estimate noise, and because force-controlled
  palpation records (like the paper's) usually start already in contact.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import minimize_scalar

from device.errors import ConfigError, IdentificationError
from estimation.identification.batch import check_excitation, least_squares
from estimation.identification.models import LinearInParametersModel

__all__ = ["X0_BRACKET_SPAN", "X0_GRID", "X0_WIDEN", "X0_WIDEN_FACTOR", "detect_contact", "fit_x0", "parse_x0"]

#: Half-width multiplier of the x0 bracket (in units of the position range).
X0_BRACKET_SPAN = 3.0
#: Number of grid points of the x0 search before the bounded refinement.
X0_GRID = 41
#: How many times the default bracket is widened when the fit ends at its lower bound, and by what factor.
X0_WIDEN = 3
X0_WIDEN_FACTOR = 3.0


def detect_contact(x: np.ndarray, f: np.ndarray, threshold: float = 0.05) -> tuple[float, int]:
    """Contact position: where ``f`` first exceeds ``threshold`` (interpolated).

    Parameters
    ----------
    x : ndarray, shape (N,)
        Position along n, m.
    f : ndarray, shape (N,)
        Force, N.
    threshold : float
        Contact threshold, N.

    Returns
    -------
    x_contact : float
        Interpolated position, m (``x[0]`` if the record starts above the threshold).
    index : int
        First sample with ``f > threshold``.

    Raises
    ------
    IdentificationError
        ``f`` never exceeds the threshold (no contact).
    """
    above = np.flatnonzero(f > threshold)
    if above.size == 0:
        raise IdentificationError(
            f"no contact: force never exceeds contact_threshold={threshold:g} N"
            f" (max f = {np.max(f):.4g} N)")
    i = int(above[0])
    if i == 0:
        return float(x[0]), 0
    f0, f1 = f[i - 1], f[i]
    a = (threshold - f0) / (f1 - f0) if f1 != f0 else 1.0
    return float(x[i - 1] + a * (x[i] - x[i - 1])), i


def parse_x0(x0) -> tuple[str, float | None]:
    """The x0 rule: ("auto" | "detect" | "fit", None) or ("given", x0 in m); ConfigError otherwise."""
    if x0 is None:
        return "auto", None
    if isinstance(x0, str):
        key = x0.strip().lower()
        if key in ("detect", "fit", "auto"):
            return key, None
        try:
            x0 = float(key)
        except ValueError:
            raise ConfigError(f"x0 must be a float, 'detect', 'fit' or None, got {x0!r}") from None
    try:
        val = float(x0)
    except (TypeError, ValueError):
        raise ConfigError(f"x0 must be a float, 'detect', 'fit' or None, got {x0!r}") from None
    if not math.isfinite(val):
        raise ConfigError(f"x0 must be finite, got {x0!r}")
    return "given", val


def fit_x0(m: LinearInParametersModel, xs: np.ndarray, vs: np.ndarray, fs: np.ndarray,
           bounds: tuple[float, float] | None, x_c: float) -> tuple[float, float, np.ndarray, list[str]]:
    """Fit x0 by variable projection: minimise RSS(x0) with θ(x0) the LS solution.

    Parameters
    ----------
    m : LinearInParametersModel
    xs, vs, fs : ndarray, shape (N,)
        Fitted samples: position m, velocity m/s, force N.
    bounds : (float, float) or None
        Bracket for x0 in m (None: ``[x_c − X0_BRACKET_SPAN · ptp(xs), x_c]``,
        widened ``X0_WIDEN_FACTOR``-fold up to ``X0_WIDEN`` times while the fit
        ends at its lower end); its upper end is capped at ``x_c``.
    x_c : float
        Shallowest contact position, m (before any indentation window).

    Returns
    -------
    x0 : float
        Fitted contact point, m.
    x0_stderr : float
        Its standard error, m.
    cov_full : ndarray, shape (p + 1, p + 1)
        Covariance of (θ, x0) from the Jacobian ``J = [Y, −(∂Y/∂δ) θ]``,
        ``σ² (JᵀJ)⁻¹`` with ``σ² = RSS / (N − p − 1)``.
    warnings : list of str
        x0 at a bracket bound.

    Raises
    ------
    IdentificationError
        Constant position, vanishing regressor, or x0 not identifiable jointly with θ.
    ConfigError
        ``bounds`` lie above ``x_c``.
    """
    x_c = min(x_c, float(np.min(xs)))
    span = float(np.ptp(xs))
    if span <= 0:
        raise IdentificationError("no excitation: the position is constant, x0 cannot be fitted")
    lo, hi = bounds if bounds is not None else (x_c - X0_BRACKET_SPAN * span, x_c)
    if hi > x_c:
        hi = x_c  # no contact sample may have δ < 0
        if lo >= hi:
            raise ConfigError(f"x0_bounds {bounds!r} lie above the shallowest contact sample {x_c:.6g} m")

    def rss(c: float) -> float:
        Y = m.regressor(xs - c, vs)
        sc = np.linalg.norm(Y, axis=0)
        if np.any(sc == 0):
            return math.inf
        th, *_ = np.linalg.lstsq(Y / sc, fs, rcond=None)
        r = fs - (Y / sc) @ th
        return float(r @ r)

    for widen in range(X0_WIDEN + 1):
        grid = np.linspace(lo, hi, X0_GRID)
        vals = np.array([rss(c) for c in grid])
        if not np.isfinite(vals).any():
            raise IdentificationError("no excitation: the regressor vanishes over the whole x0 bracket")
        j = int(np.nanargmin(vals))
        a, b = grid[max(j - 1, 0)], grid[min(j + 1, X0_GRID - 1)]
        res = minimize_scalar(rss, bounds=(a, b), method="bounded",
                              options={"xatol": max(1e-9 * span, 1e-15)})
        x0_hat = float(res.x) if res.fun <= vals[j] else float(grid[j])
        if bounds is not None or x0_hat - lo >= 1e-3 * (hi - lo) or widen == X0_WIDEN:
            break
        # the default bracket was too short: a stiffening tissue pressed over a narrow force range
        # has its contact point several ranges above the data (δ³: F 0.79 → 1.36 N is δ 1 → 1.20)
        lo = hi - X0_WIDEN_FACTOR * (hi - lo)

    # joint Jacobian J = [Y, ∂(Yθ)/∂x0] for identifiability and covariance
    d = xs - x0_hat
    check_excitation(m, d, vs)
    Y = m.regressor(d, vs)
    theta, _, rss_hat, _ = least_squares(Y, fs)
    try:
        check_excitation(m, d, vs, theta)
    except IdentificationError as exc:
        raise IdentificationError(
            f"x0 is not identifiable jointly with {', '.join(m.parameter_names)}: {exc}"
            " — give x0 or use x0='detect'") from None
    J = np.column_stack([Y, -(m.regressor_derivative(d, vs) @ theta)])
    sc = np.linalg.norm(J, axis=0)
    _, s, Vt = np.linalg.svd(J / sc, full_matrices=False)
    dof = xs.size - m.n_params - 1
    cov_full = (rss_hat / dof) * ((Vt.T / s**2) @ Vt) / np.outer(sc, sc)
    warn = []
    tol = 1e-3 * (hi - lo)
    if x0_hat - lo < tol:
        warn.append(f"x0 fit reached the lower bracket bound {lo:.6g} m; widen x0_bounds")
    elif hi - x0_hat < tol:
        warn.append("x0 fit reached the upper bound (the shallowest contact sample):"
                    " contact may lie at or before the first fitted sample")
    return x0_hat, math.sqrt(max(cov_full[-1, -1], 0.0)), cov_full, warn

