"""The outcome of one identification: :class:`IdentificationResult`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from estimation.identification.models import get_model

__all__ = ["MAX_RELATIVE_STDERR", "IdentificationResult"]

#: A parameter counts as identified when its standard error is at most this
#: fraction of its value (|θ| ≥ 4σ): at 2σ a reported damping is then known
#: to ±50 % or better, and a parameter whose true value is 0 is reported by
#: chance in about 1 of 32 000 records (one-sided: it must also be positive),
#: so for a parameter the data cannot resolve, what is passed on is not a
#: selection of lucky draws (docs/identification.md, "Honest uncertainty").
MAX_RELATIVE_STDERR = 0.25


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
        Standard errors ``sqrt(diag(covariance))`` (optimistic: :mod:`estimation.identification.batch`).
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
    corrections : tuple of str
        Corrections applied after the fit, in order (e.g. the closed-loop
        bias removed by re-simulation, estimation.identification.twin); empty for a plain fit.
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
    corrections: tuple[str, ...] = ()

    @property
    def identifiable(self) -> tuple[bool, ...]:
        """Per parameter: resolved by the data and physical, length p.

        True when ``θ > 0`` (every parameter of these models, a stiffness or a
        damping, is positive for a passive tissue: a significantly negative
        one says the model does not describe the data) and
        ``stderr ≤ MAX_RELATIVE_STDERR · θ``.  A damping whose ``b v`` stays
        below the force noise fails the second test.  The standard errors
        are only as honest as the covariance: use ``correlation_time``
        (:func:`~estimation.identification.identify`) for correlated residuals.
        """
        return tuple(bool(th > 0 and se <= MAX_RELATIVE_STDERR * th) for th, se in zip(self.theta, self.stderr))

    def reported(self) -> dict[str, float | None]:
        """``{name: value}`` in SI with None for each parameter that is not :attr:`identifiable`."""
        return {n: (float(th) if ok else None) for n, th, ok in zip(self.parameter_names, self.theta, self.identifiable)}

    @property
    def params(self) -> dict[str, float]:
        """``{name: value}`` in SI."""
        return dict(zip(self.parameter_names, map(float, self.theta)))

    def as_table_units(self) -> dict[str, float]:
        """Parameters per millimetre (N/mm, N·s/mm, N/mm³), like the paper's tables."""
        f = get_model(self.model).table_factors
        return dict(zip(self.parameter_names, map(float, self.theta * f)))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (SI values plus a ``table_units`` block; a non-finite value, e.g. the infinite
        variance of a damping the twin cannot resolve, is None)."""
        m = get_model(self.model)
        f = m.table_factors
        return {
            "model": self.model,
            "formula": m.formula,
            "parameter_names": list(self.parameter_names),
            "units": list(self.units),
            "theta": self.theta.tolist(),
            "stderr": _finite(self.stderr),
            "covariance": [_finite(row) for row in self.covariance],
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
            "identifiable": list(self.identifiable),
            "corrections": list(self.corrections),
            "table_units": {
                "units": list(m.table_units),
                "theta": (self.theta * f).tolist(),
                "stderr": _finite(self.stderr * f),
            },
        }


def _finite(a) -> list:
    """``a`` as a list with None for every non-finite value (JSON has no infinity)."""
    return [float(v) if np.isfinite(v) else None for v in np.asarray(a, dtype=float)]
