"""Velocity from quantised positions without a model: a filtered difference.

A second-order, critically damped state-variable filter tracks q and gives
its derivative (the standard "dirty derivative" with a 2nd-order roll-off)::

    ẋ1 = x2,   ẋ2 = ω² (q − x1) − 2 ω x2,      q̇̂ = x2

discretised exactly for a sample-and-hold input (zero-order hold).  It
needs no robot model; its lag is about 2/ω seconds.  Used by the momentum
observer (which needs a velocity from somewhere) and by simple controllers.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg


def state_variable_filter(omega: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """ZOH discretisation (Φ, Γ) of the critically damped filter with bandwidth ω (rad/s)."""
    if not (omega > 0 and dt > 0 and math.isfinite(omega) and math.isfinite(dt)):
        raise ValueError(f"filter bandwidth and period must be positive, got ω = {omega}, dt = {dt}")
    A = np.array([[0.0, 1.0], [-omega * omega, -2.0 * omega]])
    B = np.array([[0.0], [omega * omega]])
    M = scipy.linalg.expm(np.block([[A, B], [np.zeros((1, 3))]]) * dt)
    return M[:2, :2], M[:2, 2]


class FilteredDifferentiator:
    """Per-joint velocity estimate from positions; ``update(q) -> q̇̂`` (rad/s).

    Parameters
    ----------
    dt : float
        Sample period, s.
    omega : float
        Filter bandwidth, rad/s (default 60 rad/s: lag ≈ 33 ms).
    n : int
        Number of channels.
    """

    def __init__(self, dt: float, omega: float = 60.0, n: int = 3) -> None:
        self.dt, self.omega = float(dt), float(omega)
        self.Phi, self.Gamma = state_variable_filter(omega, dt)
        self._phi = tuple(tuple(r) for r in self.Phi.tolist())
        self._gamma = tuple(self.Gamma.tolist())
        self._x1 = None
        self._x2 = None
        self.n = n

    def reset(self, q) -> None:
        """Start at rest at position q."""
        self._x1 = [float(v) for v in np.asarray(q, float).reshape(-1)]
        self._x2 = [0.0] * len(self._x1)

    def update(self, q) -> np.ndarray:
        """Feed one position sample; returns the velocity estimate (n,).

        On floats per channel (the master runs this every millisecond; 2×2
        numpy products cost several times more for three channels).
        """
        qs = q.tolist() if isinstance(q, np.ndarray) else [float(v) for v in q]
        if self._x1 is None:
            self.reset(qs)
            return np.zeros(self.n)
        (p00, p01), (p10, p11) = self._phi
        g0, g1 = self._gamma
        x1, x2 = self._x1, self._x2
        # x_{k+1} = Φ x_k + Γ q_k   per channel (x: position, velocity)
        self._x1 = [p00 * a + p01 * b + g0 * u for a, b, u in zip(x1, x2, qs)]
        self._x2 = v = [p10 * a + p11 * b + g1 * u for a, b, u in zip(x1, x2, qs)]
        return np.array(v)

    @property
    def x(self) -> np.ndarray | None:
        """The filter state, (2, n): rows position and velocity (None before the first sample)."""
        return None if self._x1 is None else np.array([self._x1, self._x2])

    @property
    def position(self) -> np.ndarray:
        return np.array(self._x1)
