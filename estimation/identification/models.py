"""Tissue models linear in their parameters, ``f = Y(δ, v) θ``, and their regressors.

The paper's eqs 15 and 16 (docs/method.md, eq 15–16): the linear
(Kelvin–Voigt) model has the regressor row ``[δ, v]``, the cubic one
``[δ³, v]``, where ``δ = x − x0`` is the indentation (m) and ``v`` the tip
velocity (m/s).  Any model linear in its parameters is identified the same
way; this module ships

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
coefficient cannot be identified honestly.  Each model also carries
``∂Y/∂δ``, which the contact-point fit (:mod:`.contact`) needs.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from device.errors import ConfigError

__all__ = [
    "CUBIC",
    "CUBIC_ELASTIC",
    "LINEAR",
    "LINEAR_CUBIC",
    "LINEAR_ELASTIC",
    "LinearInParametersModel",
    "available_models",
    "get_model",
    "hunt_crossley",
]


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

