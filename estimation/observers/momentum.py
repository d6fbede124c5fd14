"""Generalized-momentum observer (De Luca & Mattone 2005; Haddadin et al. 2017).

With p = H(q) q̇, the dynamics give ṗ = τ + Cᵀ(q, q̇) q̇ − g(q) − τ_f(q̇) − τ_e, so::

    r = K_O [ H(q) q̇ − p0 − ∫₀ᵗ (τ + Cᵀ(q, q̇) q̇ − g(q) − τ_f(q̇) + r) dϑ ]

obeys ṙ = K_O (−τ_e − r): r → −τ_e with a first-order lag 1/K_O, and
τ̂_e = −r.  It needs no acceleration but does need a velocity: here q̇ is
the model-free filtered difference of :mod:`estimation.observers.differentiator`
(bandwidth ω_v), which is also its velocity estimate.  Discretised with the
integral advanced by forward Euler at the sample period.  The default gain,
:data:`DEFAULT_GAIN` = 113 rad/s, is the value ``palpate compare-observers``
tunes with its defaults (docs/observers.md).
"""

from __future__ import annotations

import numpy as np

from device.models.interface import RobotModel

from estimation.observers.differentiator import FilteredDifferentiator
from estimation.observers.interface import Flags, Observer

#: Default K_O, rad/s: what ``palpate compare-observers`` tunes with its defaults (2 tuning trials of the quantised
#: case, rigid model, 1 kHz: the grid point 113.1 rad/s); about half the error of the earlier 30 rad/s.
DEFAULT_GAIN = 113.0


class MomentumObserver(Observer):
    """Momentum observer fed with a filtered-difference velocity.

    Parameters
    ----------
    model : RobotModel
    dt : float
    gain : float
        K_O, rad/s (per joint, equal); default :data:`DEFAULT_GAIN`, the tuned value.
    velocity_bandwidth : float, optional
        ω_v of the differentiator, rad/s; default 3 K_O (at least 60 rad/s).
    """

    name = "momentum"

    def __init__(self, model: RobotModel, dt: float, gain: float = DEFAULT_GAIN, velocity_bandwidth: float | None = None) -> None:
        super().__init__(model, dt)
        if not gain > 0:
            raise ValueError(f"momentum observer gain must be positive (rad/s), got {gain!r}")
        self.gain = float(gain)
        self.velocity_bandwidth = float(velocity_bandwidth or max(60.0, 3.0 * gain))
        self.diff = FilteredDifferentiator(dt, self.velocity_bandwidth)

    def _init_state(self, q):
        self.diff.reset(q)
        self.p0 = self.model.H(q) @ np.zeros(3)
        self.integral = np.zeros(3)
        self.r = np.zeros(3)

    def _step(self, q, tau):
        m = self.model
        qd = self.diff.update(q)
        H, _, pd = m.H_and_inv(q)
        beta = m.g(q) + m.tau_f(qd) - m.C(q, qd).T @ qd
        self.integral = self.integral + self.dt * (tau - beta + self.r)   # ∫(τ + Cᵀq̇ − g − τ_f + r)
        self.r = self.gain * (H @ qd - self.p0 - self.integral)
        return q.copy(), qd, -self.r, Flags.OK if pd else Flags.H_NOT_PD

    def params(self) -> dict:
        return {"gain": self.gain, "velocity_bandwidth": self.velocity_bandwidth}
