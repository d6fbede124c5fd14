"""Least-squares identification of tissue models linear in their parameters.

The paper's eqs 15–17: stack one regressor row per sample,

    Y θ = f,        θ̂ = (Yᵀ Y)⁻¹ Yᵀ f                                    (17)

with ``Y = [δ, v]`` for the linear (Kelvin–Voigt) model (15) and
``Y = [δ³, v]`` for the cubic model (16), where ``δ = x − x0`` is the
indentation (m), ``v`` the tip velocity (m/s) and ``f`` the normal force the
tip exerts on the tissue (N).  Any model linear in its parameters works the
same way; this module ships

========================  ==========================  =====================
name                      force law                   parameters (SI)
========================  ==========================  =====================
``"linear"``              k_l δ + b_l v               k_l N/m, b_l N·s/m
``"cubic"``               k_nl δ³ + b_nl v            k_nl N/m³, b_nl N·s/m
``"linear+cubic"``        k δ + k3 δ³ + b v           k, k3, b
``"linear-elastic"``      k_l δ                       k_l
``"cubic-elastic"``       k_nl δ³                     k_nl
``"hunt-crossley:<n>"``   k δⁿ + λ δⁿ v   (n ≥ 1)     k N/mⁿ, λ N·s/mⁿ⁺¹
========================  ==========================  =====================

The elastic-only variants exist for data without velocity excitation
(quasi-static indentation, constant-speed compression), where a damping
coefficient cannot be identified honestly.

Contact point x0 (keyword ``x0``)
---------------------------------
* a float: *given*; used as is.
* ``"detect"``: the position at the first sample where ``f`` first exceeds
  ``contact_threshold``, linearly interpolated between that sample and the
  one before it.  It is biased *late* by roughly ``contact_threshold / k``
  (0.2 mm for 0.05 N on a 0.23 N/mm gel) and is meaningless when the record
  starts in contact (then it returns the first position and warns).
* ``"fit"``: variable projection.  For each candidate x0 the model
  parameters are the linear LS solution, so the residual norm is a scalar
  function of x0; it is minimised with a 41-point grid followed by
  :func:`scipy.optimize.minimize_scalar` (bounded) on the bracket
  ``[x_c − 3 R, x_c]`` where ``x_c`` is the shallowest position among the
  contact samples (at or just after the detected contact: no sample in
  contact may have δ < 0) and ``R`` the range of the fitted positions
  (override with ``x0_bounds``; its upper end is still capped at ``x_c``).  Standard errors then come from the full
  Jacobian ``[Y, ∂(Yθ)/∂x0]`` so they include the uncertainty of x0.  x0 is
  not identifiable when ``∂(Yθ)/∂x0`` is collinear with the regressors —
  e.g. the linear model at constant velocity, where ``b v`` is a constant
  that absorbs ``k x0`` — and ``"fit"`` then raises.
* ``None`` (default): ``"fit"``, falling back to ``"detect"`` (with a
  warning in :attr:`IdentificationResult.warnings`) when x0 is not jointly
  identifiable.  Fitting is the default because detection is biased by the
  threshold and by force-estimate noise, and because force-controlled
  palpation records (like the paper's) usually start already in contact.

Sample selection
----------------
Only *contact samples* are fitted: ``f > contact_threshold`` (``None``: all
samples), and, for a given or detected x0, ``δ ≥ 0``.  Then, in this order:
``time_window=(t_start, t_end)`` keeps ``t_start ≤ t ≤ t_end`` (needs ``t``);
``discard`` seconds are removed from the start of that (the closed-loop and
observer transient; the paper discards about 1 s); ``window=(δ_min, δ_max)``
keeps indentations in that range (metres, relative to the given or detected
x0; for ``"fit"`` the selection is frozen at the detected contact so the
objective stays a smooth function of x0).  Contact detection uses the record
after ``time_window`` but *before* ``discard``, because the contact event
usually happens during the transient that ``discard`` removes.

Standard errors
---------------
``σ² = RSS / (N − p)``, ``cov θ̂ = σ² (YᵀY)⁻¹``.  They assume white,
homoscedastic residuals.  Residuals of observer-estimated forces are
correlated in time, so these standard errors are optimistic (too small) by
roughly the square root of the residual correlation length in samples;
trial-to-trial spread is the honest uncertainty.

Failure modes
-------------
:class:`~device.errors.IdentificationError` names the reason: empty input,
mismatched lengths, NaN/inf, no contact, too few samples
(fewer than ``max(MIN_SAMPLES, MIN_SAMPLES_PER_PARAMETER · p)`` = max(10, 5p),
x0 counting as a parameter when fitted), constant force, no excitation, and
x0 not identifiable jointly with the parameters.  "No excitation" means an
all-zero regressor column (``v ≡ 0`` leaves a damping term unidentifiable),
a column-scaled condition number above ``MAX_CONDITION`` = 1e3 (relative
force noise amplified more than a thousandfold), or a velocity term at
nearly constant velocity (``std(v)/|mean(v)| < MIN_VELOCITY_VARIATION`` =
5 %) that would be collinear if v were exactly constant: then the only
"excitation" is differentiation noise.  A constant v with nothing to be
collinear with (the linear model with a given x0) is accepted, with a
warning that ``b v`` is then a constant force offset, not damping.
Invalid arguments (unknown model, bad window) raise
:class:`~device.errors.ConfigError`.

Recursive least squares
-----------------------
:class:`RecursiveLeastSquares` and the pure :func:`rls_update` implement the
textbook recursion with exponential forgetting λ; with λ = 1 and a diffuse
prior it converges to the batch solution (17).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
from scipy.optimize import minimize_scalar

from device.errors import ConfigError, IdentificationError

__all__ = [
    "CUBIC",
    "CUBIC_ELASTIC",
    "LINEAR",
    "LINEAR_CUBIC",
    "LINEAR_ELASTIC",
    "MAX_CONDITION",
    "MIN_SAMPLES",
    "MIN_SAMPLES_PER_PARAMETER",
    "MIN_VELOCITY_VARIATION",
    "IdentificationResult",
    "LinearInParametersModel",
    "RecursiveLeastSquares",
    "available_models",
    "detect_contact",
    "get_model",
    "hunt_crossley",
    "identify",
    "least_squares",
    "rls_update",
]

#: Minimum number of fitted samples, whatever the model.
MIN_SAMPLES = 10
#: Minimum number of fitted samples per estimated parameter (x0 counts when fitted).
MIN_SAMPLES_PER_PARAMETER = 5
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
#: Half-width multiplier of the x0 bracket (in units of the position range).
X0_BRACKET_SPAN = 3.0
_X0_GRID = 41


# --------------------------------------------------------------------------
# models
# --------------------------------------------------------------------------


def _unit(base: str, exponent: float, length: str) -> str:
    if exponent == 0:
        return base
    if exponent == 1:
        return f"{base}/{length}"
    return f"{base}/{length}^{exponent:g}"


@dataclass(frozen=True)
class LinearInParametersModel:
    """A force law ``f = Y(δ, v) θ`` linear in its parameters θ.

    Parameters
    ----------
    name : str
        Registry name (see :func:`get_model`).
    parameter_names : tuple of str
        One name per column of the regressor.
    unit_bases : tuple of str
        Force part of each parameter's unit (``"N"`` or ``"N·s"``).
    length_exponents : tuple of float
        Each parameter's unit is ``base / m^e``; per millimetre it is
        ``base / mm^e`` and the value is multiplied by ``1e-3 ** e``.
    regressor : callable
        ``regressor(delta, v) -> Y`` with ``delta``, ``v`` of shape (N,)
        (m, m/s) and ``Y`` of shape (N, p).
    regressor_derivative : callable
        ``∂Y/∂δ`` with the same signature and shape (used to fit x0).
    formula : str
        Human-readable force law.
    """

    name: str
    parameter_names: tuple[str, ...]
    unit_bases: tuple[str, ...]
    length_exponents: tuple[float, ...]
    regressor: Callable[[np.ndarray, np.ndarray], np.ndarray] = field(repr=False)
    regressor_derivative: Callable[[np.ndarray, np.ndarray], np.ndarray] = field(repr=False)
    formula: str = ""

    @property
    def n_params(self) -> int:
        """Number of parameters p."""
        return len(self.parameter_names)

    @property
    def units(self) -> tuple[str, ...]:
        """SI unit of each parameter (e.g. ``"N/m"``)."""
        return tuple(_unit(b, e, "m") for b, e in zip(self.unit_bases, self.length_exponents))

    @property
    def table_units(self) -> tuple[str, ...]:
        """Per-millimetre unit of each parameter, as in the paper's tables."""
        return tuple(_unit(b, e, "mm") for b, e in zip(self.unit_bases, self.length_exponents))

    @property
    def table_factors(self) -> np.ndarray:
        """Multipliers from SI to per-millimetre values, shape (p,)."""
        return np.array([1e-3**e for e in self.length_exponents])

    def predict(self, theta: np.ndarray, delta: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Model force ``Y(δ, v) θ`` in N, shape (N,)."""
        return self.regressor(np.asarray(delta, float), np.asarray(v, float)) @ np.asarray(theta, float)


def _y_linear(d, v):
    return np.column_stack([d, v])


def _dy_linear(d, v):
    return np.column_stack([np.ones_like(d), np.zeros_like(v)])


def _y_cubic(d, v):
    return np.column_stack([d**3, v])


def _dy_cubic(d, v):
    return np.column_stack([3.0 * d**2, np.zeros_like(v)])


def _y_linear_cubic(d, v):
    return np.column_stack([d, d**3, v])


def _dy_linear_cubic(d, v):
    return np.column_stack([np.ones_like(d), 3.0 * d**2, np.zeros_like(v)])


def _y_linear_elastic(d, v):
    return d[:, None].copy()


def _dy_linear_elastic(d, v):
    return np.ones((d.size, 1))


def _y_cubic_elastic(d, v):
    return (d**3)[:, None]


def _dy_cubic_elastic(d, v):
    return (3.0 * d**2)[:, None]


class _HuntCrossleyRegressor:
    """``[δⁿ, δⁿ v]`` (a class rather than a closure so models compare equal)."""

    def __init__(self, n: float, derivative: bool):
        self.n, self.derivative = n, derivative

    def __call__(self, d, v):
        dp = np.clip(d, 0.0, None)
        if self.derivative:
            g = self.n * dp ** (self.n - 1.0)
            return np.column_stack([g, g * v])
        g = dp**self.n
        return np.column_stack([g, g * v])

    def __eq__(self, other):
        return type(other) is type(self) and (other.n, other.derivative) == (self.n, self.derivative)

    def __hash__(self):
        return hash((self.n, self.derivative))


LINEAR = LinearInParametersModel(
    "linear", ("k_l", "b_l"), ("N", "N·s"), (1, 1), _y_linear, _dy_linear,
    "f = k_l (x - x0) + b_l v  (eq 3)")
CUBIC = LinearInParametersModel(
    "cubic", ("k_nl", "b_nl"), ("N", "N·s"), (3, 1), _y_cubic, _dy_cubic,
    "f = k_nl (x - x0)^3 + b_nl v  (eq 4)")
LINEAR_CUBIC = LinearInParametersModel(
    "linear+cubic", ("k", "k3", "b"), ("N", "N", "N·s"), (1, 3, 1),
    _y_linear_cubic, _dy_linear_cubic, "f = k (x - x0) + k3 (x - x0)^3 + b v")
LINEAR_ELASTIC = LinearInParametersModel(
    "linear-elastic", ("k_l",), ("N",), (1,), _y_linear_elastic, _dy_linear_elastic,
    "f = k_l (x - x0)")
CUBIC_ELASTIC = LinearInParametersModel(
    "cubic-elastic", ("k_nl",), ("N",), (3,), _y_cubic_elastic, _dy_cubic_elastic,
    "f = k_nl (x - x0)^3")

_REGISTRY = {m.name: m for m in (LINEAR, CUBIC, LINEAR_CUBIC, LINEAR_ELASTIC, CUBIC_ELASTIC)}


def hunt_crossley(exponent: float) -> LinearInParametersModel:
    """Hunt–Crossley model ``f = k δⁿ + λ δⁿ v``, linear in (k, λ) for fixed n.

    Parameters
    ----------
    exponent : float
        n ≥ 1 (typically 1–2).  n < 1 would give an infinite stiffness at
        contact and is rejected.

    Returns
    -------
    LinearInParametersModel
        Named ``"hunt-crossley:<n>"``, parameters ``("k", "lambda")`` in
        N/mⁿ and N·s/mⁿ⁺¹.
    """
    try:
        n = float(exponent)
    except (TypeError, ValueError):
        raise ConfigError(f"hunt-crossley exponent must be a number, got {exponent!r}") from None
    if not math.isfinite(n) or n < 1.0:
        raise ConfigError(f"hunt-crossley exponent must be finite and >= 1, got {exponent!r}")
    return LinearInParametersModel(
        f"hunt-crossley:{n:g}", ("k", "lambda"), ("N", "N·s"), (n, n + 1.0),
        _HuntCrossleyRegressor(n, False), _HuntCrossleyRegressor(n, True),
        f"f = k (x - x0)^{n:g} + lambda (x - x0)^{n:g} v")


def available_models() -> tuple[str, ...]:
    """Names accepted by :func:`get_model` (``hunt-crossley:<n>`` for any n ≥ 1)."""
    return tuple(_REGISTRY) + ("hunt-crossley:<n>",)


def get_model(name: str | LinearInParametersModel) -> LinearInParametersModel:
    """Look a model up by name (case-insensitive); a model passes through.

    Raises
    ------
    ConfigError
        Unknown name (the message lists the known ones).
    """
    if isinstance(name, LinearInParametersModel):
        return name
    if not isinstance(name, str):
        raise ConfigError(f"model must be a name or a LinearInParametersModel, got {name!r}")
    key = name.strip().lower()
    if key in _REGISTRY:
        return _REGISTRY[key]
    m = re.fullmatch(r"hunt[-_]?crossley:(.+)", key)
    if m:
        return hunt_crossley(m.group(1))
    raise ConfigError(f"unknown model {name!r}; known: {', '.join(available_models())}")


# --------------------------------------------------------------------------
# result
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class IdentificationResult:
    """Outcome of :func:`identify` (all values SI unless stated).

    Attributes
    ----------
    model : str
        Model name (:func:`get_model` rebuilds it).
    theta : ndarray, shape (p,)
        Estimated parameters θ̂ (eq 17).
    parameter_names, units : tuple of str, length p
    stderr : ndarray, shape (p,)
        Standard errors ``sqrt(diag(covariance))`` (optimistic, see module doc).
    covariance : ndarray, shape (p, p)
        ``σ² (YᵀY)⁻¹`` (the θ block of the full-Jacobian covariance when x0 is fitted).
    r2 : float
        Coefficient of determination ``1 − RSS / Σ(f − f̄)²``.
    residual_rms : float
        ``sqrt(RSS / N)`` in N.
    condition_number : float
        2-norm condition number of Y with columns scaled to unit norm
        (the raw one only reflects the units).
    n_samples : int
        Number of fitted samples N.
    x0 : float
        Contact point in m.
    x0_method : {"given", "detected", "fitted"}
    x0_stderr : float or None
        Standard error of x0 (only when fitted).
    dof : int
        Residual degrees of freedom ``N − p`` (− 1 when x0 is fitted).
    delta_range : tuple of float
        Smallest and largest fitted indentation, m.
    warnings : tuple of str
        Caveats found while fitting (x0 at a bracket bound, fallbacks, …).
    """

    model: str
    theta: np.ndarray
    parameter_names: tuple[str, ...]
    units: tuple[str, ...]
    stderr: np.ndarray
    covariance: np.ndarray
    r2: float
    residual_rms: float
    condition_number: float
    n_samples: int
    x0: float
    x0_method: str
    x0_stderr: float | None
    dof: int
    delta_range: tuple[float, float]
    warnings: tuple[str, ...] = ()

    @property
    def params(self) -> dict[str, float]:
        """``{name: value}`` in SI."""
        return dict(zip(self.parameter_names, map(float, self.theta)))

    def as_table_units(self) -> dict[str, float]:
        """Parameters per millimetre (N/mm, N·s/mm, N/mm³), like the paper's tables."""
        f = get_model(self.model).table_factors
        return dict(zip(self.parameter_names, map(float, self.theta * f)))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (SI values plus a ``table_units`` block)."""
        m = get_model(self.model)
        f = m.table_factors
        return {
            "model": self.model,
            "formula": m.formula,
            "parameter_names": list(self.parameter_names),
            "units": list(self.units),
            "theta": self.theta.tolist(),
            "stderr": self.stderr.tolist(),
            "covariance": self.covariance.tolist(),
            "r2": self.r2,
            "residual_rms": self.residual_rms,
            "condition_number": self.condition_number,
            "n_samples": self.n_samples,
            "dof": self.dof,
            "x0": self.x0,
            "x0_method": self.x0_method,
            "x0_stderr": self.x0_stderr,
            "delta_range": list(self.delta_range),
            "warnings": list(self.warnings),
            "table_units": {
                "units": list(m.table_units),
                "theta": (self.theta * f).tolist(),
                "stderr": (self.stderr * f).tolist(),
            },
        }


# --------------------------------------------------------------------------
# batch least squares
# --------------------------------------------------------------------------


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


def _check_excitation(m: LinearInParametersModel, delta: np.ndarray, v: np.ndarray,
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


# --------------------------------------------------------------------------
# identify
# --------------------------------------------------------------------------


def _as_1d(name: str, a) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError):
        raise IdentificationError(f"{name} is not numeric") from None
    if arr.ndim != 1:
        raise IdentificationError(f"{name} must have shape (N,), got shape {arr.shape}")
    return arr


def _interval(name: str, w) -> tuple[float, float]:
    try:
        lo, hi = (float(w[0]), float(w[1]))
        if len(w) != 2:
            raise ValueError
    except (TypeError, ValueError, IndexError):
        raise ConfigError(f"{name} must be a pair (lo, hi), got {w!r}") from None
    if math.isnan(lo) or math.isnan(hi) or not lo < hi:
        raise ConfigError(f"{name} must satisfy lo < hi, got {w!r}")
    return lo, hi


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


def _parse_x0(x0):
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


def identify(
    x,
    v,
    f,
    model: str | LinearInParametersModel = "linear",
    *,
    x0: float | str | None = None,
    t=None,
    discard: float = 0.0,
    window: tuple[float, float] | None = None,
    time_window: tuple[float, float] | None = None,
    contact_threshold: float | None = 0.05,
    x0_bounds: tuple[float, float] | None = None,
) -> IdentificationResult:
    """Identify a tissue model from position, velocity and force (eqs 15–17).

    Parameters
    ----------
    x : array_like, shape (N,)
        Tip position along the surface normal (into the tissue), m.
    v : array_like, shape (N,)
        Tip velocity ẋ, m/s.
    f : array_like, shape (N,)
        Normal force the tip exerts on the tissue, N (positive pressing).
    model : str or LinearInParametersModel
        See :func:`get_model`.  Default ``"linear"`` (eq 15).
    x0 : float, "detect", "fit" or None
        Contact point rule (module docstring).  Default None = fit, falling
        back to detect when x0 is not identifiable.
    t : array_like, shape (N,), optional
        Time, s, non-decreasing; needed by ``discard`` and ``time_window``.
    discard : float
        Seconds removed from the start of the (time-windowed) record.
    window : (float, float), optional
        Indentation window ``(δ_min, δ_max)`` in m, relative to the given or
        detected x0.
    time_window : (float, float), optional
        ``(t_start, t_end)`` in s.
    contact_threshold : float or None
        Force above which a sample is in contact, N (default 0.05).  None:
        every sample is in contact (then ``"detect"`` is unavailable).
    x0_bounds : (float, float), optional
        Bracket for ``"fit"`` in m (default: see module docstring).

    Returns
    -------
    IdentificationResult

    Raises
    ------
    IdentificationError
        The data cannot identify the parameters (the message names why).
    ConfigError
        An argument is invalid.
    """
    m = get_model(model)
    p = m.n_params
    names = m.parameter_names
    x, v, f = _as_1d("x", x), _as_1d("v", v), _as_1d("f", f)
    arrays = {"x": x, "v": v, "f": f}
    if t is not None:
        t = _as_1d("t", t)
        arrays["t"] = t
    lengths = {k: a.size for k, a in arrays.items()}
    if len(set(lengths.values())) != 1:
        raise IdentificationError(f"mismatched lengths: {lengths}")
    if x.size == 0:
        raise IdentificationError("empty input: no samples")
    for k, a in arrays.items():
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise IdentificationError(
                f"NaN/inf in {k}: {bad.size} non-finite value(s), first at index {bad[0]}")
    mode, x0_val = _parse_x0(x0)
    if contact_threshold is not None:
        contact_threshold = float(contact_threshold)
        if not math.isfinite(contact_threshold):
            raise ConfigError(f"contact_threshold must be finite or None, got {contact_threshold!r}")
    if mode == "detect" and contact_threshold is None:
        raise ConfigError("x0='detect' needs a contact_threshold")
    discard = float(discard)
    if not discard >= 0:
        raise ConfigError(f"discard must be >= 0 s, got {discard!r}")
    if (discard > 0 or time_window is not None) and t is None:
        raise ConfigError("discard and time_window need the time vector t")
    if t is not None and np.any(np.diff(t) < 0):
        raise IdentificationError("t is not non-decreasing")
    if window is not None:
        window = _interval("window", window)
    if x0_bounds is not None:
        x0_bounds = _interval("x0_bounds", x0_bounds)
    warnings: list[str] = []

    # time selection -------------------------------------------------------
    keep = np.ones(x.size, bool)
    if time_window is not None:
        t_lo, t_hi = _interval("time_window", time_window)
        keep &= (t >= t_lo) & (t <= t_hi)
        if not keep.any():
            raise IdentificationError(f"no samples in time_window {time_window!r} s")
    idx = np.flatnonzero(keep)
    x_rec, f_rec = x[idx], f[idx]

    # contact ----------------------------------------------------------------
    x_detect, starts_in_contact = None, False
    if contact_threshold is not None:
        x_detect, i_c = detect_contact(x_rec, f_rec, contact_threshold)
        starts_in_contact = i_c == 0
        contact = f > contact_threshold
    else:
        contact = np.ones(x.size, bool)
    if discard > 0:
        t_start = t[idx[0]]
        keep &= t >= t_start + discard
        if not keep.any():
            raise IdentificationError(f"no samples left after discarding {discard:g} s")
    sel = keep & contact
    if not sel.any():
        raise IdentificationError(
            "no contact: no selected sample has f above the contact threshold"
            f" ({contact_threshold} N)")

    # provisional contact point --------------------------------------------
    if mode == "given":
        x_ref = x0_val
    elif x_detect is not None:
        x_ref = x_detect
    else:
        x_ref = float(np.min(x[sel]))
    if mode in ("given", "detect"):
        sel &= x - x_ref >= 0
        if not sel.any():
            raise IdentificationError(
                f"no contact: all selected positions are at or above x0={x_ref:.6g} m (δ ≤ 0)")
    x_shallowest = float(np.min(x[sel]))  # no contact sample may have δ < 0
    if window is not None:
        d = x - x_ref
        sel &= (d >= window[0]) & (d <= window[1])
        if not sel.any():
            raise IdentificationError(
                f"no samples in the indentation window [{window[0]:.4g}, {window[1]:.4g}] m"
                f" (δ range of contact samples relative to x0={x_ref:.6g} m is"
                f" [{np.min(x[keep & contact] - x_ref):.4g}, {np.max(x[keep & contact] - x_ref):.4g}] m)")

    xs, vs, fs = x[sel], v[sel], f[sel]

    def too_few(n_have: int, k: int) -> IdentificationError | None:
        need = max(MIN_SAMPLES, MIN_SAMPLES_PER_PARAMETER * k)
        if n_have >= need:
            return None
        return IdentificationError(f"too few samples: {n_have} contact samples selected, need at least"
                                   f" {need} for {k} parameter(s)")

    err = too_few(xs.size, p + (1 if mode in ("fit", "auto") else 0))
    if err is not None and (mode != "auto" or x_detect is None or too_few(xs.size, p) is not None):
        raise err
    if np.ptp(fs) <= 1e-12 * max(float(np.max(np.abs(fs))), 1e-300):
        raise IdentificationError(
            f"constant force: f = {fs[0]:.6g} N at every fitted sample carries no"
            " information about the tissue")

    # fit ---------------------------------------------------------------------
    x0_stderr = None
    if mode in ("given", "detect"):
        x0_hat = x_ref
        method = "given" if mode == "given" else "detected"
    else:
        fallback = None
        if err is not None:
            fallback = f"{err} with x0 fitted"
        else:
            try:
                x0_hat, x0_stderr, cov_full, warn = _fit_x0(m, xs, vs, fs, x0_bounds, x_shallowest)
                warnings.extend(warn)
                method = "fitted"
            except IdentificationError as exc:
                if mode == "fit" or x_detect is None:
                    raise
                fallback = f"x0 fit impossible ({exc})"
        if fallback is not None:  # mode "auto": use the detected contact instead
            warnings.append(f"{fallback}; fell back to the detected contact")
            x0_hat, method = x_detect, "detected"
            keep_pos = xs - x0_hat >= 0
            xs, vs, fs = xs[keep_pos], vs[keep_pos], fs[keep_pos]
            err = too_few(xs.size, p)
            if err is not None:
                raise err
    n = xs.size

    if method == "detected" and starts_in_contact:
        warnings.append("record starts in contact: the detected contact is only an upper bound")
    delta = xs - x0_hat
    cond, warn = _check_excitation(m, delta, vs)
    warnings.extend(warn)
    Y = m.regressor(delta, vs)  # Y = [δ, v] (15), [δ³, v] (16), …
    theta, inv_gram, rss, _ = least_squares(Y, fs)  # θ̂ = (YᵀY)⁻¹ Yᵀ f      (17)
    if method == "fitted":
        dof = n - p - 1
        cov = cov_full[:p, :p]
    else:
        dof = n - p
        sigma2 = rss / dof  # σ² = RSS / (N − p)
        cov = sigma2 * inv_gram  # cov θ̂ = σ² (YᵀY)⁻¹
    cov = 0.5 * (cov + cov.T)
    tss = float(np.sum((fs - fs.mean()) ** 2))
    r2 = 1.0 - rss / tss
    return IdentificationResult(
        model=m.name,
        theta=theta,
        parameter_names=names,
        units=m.units,
        stderr=np.sqrt(np.clip(np.diag(cov), 0, None)),
        covariance=cov,
        r2=float(r2),
        residual_rms=math.sqrt(rss / n),
        condition_number=cond,
        n_samples=int(n),
        x0=float(x0_hat),
        x0_method=method,
        x0_stderr=None if x0_stderr is None else float(x0_stderr),
        dof=int(dof),
        delta_range=(float(delta.min()), float(delta.max())),
        warnings=tuple(warnings),
    )


def _fit_x0(m: LinearInParametersModel, xs, vs, fs, bounds, x_c):
    """Variable projection over x0; returns (x0, stderr, full covariance, warnings).

    ``x_c`` is the shallowest contact position (before any indentation window).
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

    grid = np.linspace(lo, hi, _X0_GRID)
    vals = np.array([rss(c) for c in grid])
    if not np.isfinite(vals).any():
        raise IdentificationError("no excitation: the regressor vanishes over the whole x0 bracket")
    j = int(np.nanargmin(vals))
    a, b = grid[max(j - 1, 0)], grid[min(j + 1, _X0_GRID - 1)]
    res = minimize_scalar(rss, bounds=(a, b), method="bounded",
                          options={"xatol": max(1e-9 * span, 1e-15)})
    x0_hat = float(res.x) if res.fun <= vals[j] else float(grid[j])

    # joint Jacobian J = [Y, ∂(Yθ)/∂x0] for identifiability and covariance
    d = xs - x0_hat
    _check_excitation(m, d, vs)
    Y = m.regressor(d, vs)
    theta, _, rss_hat, _ = least_squares(Y, fs)
    try:
        _check_excitation(m, d, vs, theta)
    except IdentificationError as exc:
        raise IdentificationError(
            f"x0 is not identifiable jointly with {', '.join(m.parameter_names)}: {exc}"
            " — give x0 or use x0='detect'") from None
    J = np.column_stack([Y, -(m.regressor_derivative(d, vs) @ theta)])
    sc = np.linalg.norm(J, axis=0)
    U, s, Vt = np.linalg.svd(J / sc, full_matrices=False)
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


# --------------------------------------------------------------------------
# recursive least squares
# --------------------------------------------------------------------------


def rls_update(theta: np.ndarray, P: np.ndarray, y: np.ndarray, f: float, lam: float = 1.0):
    """One recursive-least-squares step with forgetting factor λ.

    Parameters
    ----------
    theta : ndarray, shape (p,)
        Current estimate θ.
    P : ndarray, shape (p, p)
        Current covariance-like matrix P (symmetric positive definite).
    y : ndarray, shape (p,)
        Regressor row (one row of Y).
    f : float
        Measured force, N.
    lam : float
        Forgetting factor, 0 < λ ≤ 1 (1 = no forgetting).

    Returns
    -------
    theta, P : ndarray
        Updated (new arrays; the inputs are not modified).
    """
    y = np.asarray(y, float)
    Py = P @ y
    K = Py / (lam + y @ Py)  # gain K = P y / (λ + yᵀ P y)
    theta = theta + K * (f - y @ theta)  # θ ← θ + K (f − yᵀ θ)
    P = (P - np.outer(K, Py)) / lam  # P ← (P − K yᵀ P) / λ
    return theta, 0.5 * (P + P.T)


class RecursiveLeastSquares:
    """Recursive least squares for ``f = yᵀ θ``.

    Parameters
    ----------
    n_params : int
        Number of parameters p.
    forgetting : float
        Forgetting factor λ in (0, 1]; the effective memory is about
        ``1 / (1 − λ)`` samples.
    P0 : float or array_like
        Initial P: a scalar (times the identity), a (p,) diagonal or a
        (p, p) matrix.  It is the prior covariance of θ, in the parameters'
        squared units: make it large compared with the expected θ² (with SI
        units a cubic stiffness is ~1e8 N/m³, so P0 = 1e6 would be a strong
        prior there).
    theta0 : array_like, optional
        Initial estimate (default zeros).

    Notes
    -----
    With λ = 1 the estimate after N samples equals the regularised batch
    solution ``(YᵀY + P0⁻¹)⁻¹ (Yᵀ f + P0⁻¹ θ0)``, hence batch LS (17) as
    ``P0 → ∞``.
    """

    def __init__(self, n_params: int, forgetting: float = 1.0, P0=1e6, theta0=None):
        if int(n_params) != n_params or n_params < 1:
            raise ConfigError(f"n_params must be a positive integer, got {n_params!r}")
        n_params = int(n_params)
        if not 0.0 < float(forgetting) <= 1.0:
            raise ConfigError(f"forgetting must be in (0, 1], got {forgetting!r}")
        P0 = np.asarray(P0, float)
        if P0.ndim == 0:
            P0 = float(P0) * np.eye(n_params)
        elif P0.shape == (n_params,):
            P0 = np.diag(P0)
        if P0.shape != (n_params, n_params) or not np.all(np.isfinite(P0)):
            raise ConfigError(f"P0 must be a scalar, ({n_params},) or ({n_params}, {n_params}) finite array")
        try:
            np.linalg.cholesky(P0)
        except np.linalg.LinAlgError:
            raise ConfigError("P0 must be symmetric positive definite") from None
        self.n_params = n_params
        self.forgetting = float(forgetting)
        self._theta = np.zeros(n_params) if theta0 is None else np.asarray(theta0, float).copy()
        if self._theta.shape != (n_params,):
            raise ConfigError(f"theta0 must have shape ({n_params},)")
        self._P = P0.copy()
        self.n_updates = 0

    @property
    def theta(self) -> np.ndarray:
        """Current estimate θ, shape (p,) (a copy)."""
        return self._theta.copy()

    @property
    def P(self) -> np.ndarray:
        """Current P, shape (p, p) (a copy)."""
        return self._P.copy()

    def update(self, y_row, f: float) -> np.ndarray:
        """Feed one sample; returns the new θ (shape (p,)).

        Raises
        ------
        IdentificationError
            Non-finite or wrongly shaped sample.
        """
        y = np.asarray(y_row, float).reshape(-1)
        if y.shape != (self.n_params,):
            raise IdentificationError(f"regressor row must have shape ({self.n_params},), got {np.shape(y_row)}")
        if not (np.all(np.isfinite(y)) and math.isfinite(float(f))):
            raise IdentificationError("NaN/inf in the RLS sample")
        self._theta, self._P = rls_update(self._theta, self._P, y, float(f), self.forgetting)
        self.n_updates += 1
        return self.theta
