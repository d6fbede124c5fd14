"""The finite-time observer (FTO) of eqs 8–11 and its linear special case, the ESO (docs/method.md, eq 8–11).

With ⌈z⌋^a = |z|^a sign(z) per joint, q̃1 = q1 − q̂1 and exponents
α1 = α, α2 = 2α − 1, α3 = 3α − 2 (α = 3/4 gives 3/4, 1/2, 1/4)::

    q̂̇1 = q̂2 + K1 ⌈q̃1⌋^α1                                             (8)
    q̂̇2 = H(q1)⁻¹ [τ − C(q̂1, q̂2) q̂2 − τ_f(q̂2) − g(q̂1)] + ζ̂ + K2 ⌈q̃1⌋^α2   (9)
    ζ̂̇  = K3 ⌈q̃1⌋^α3                                                   (10)
    τ̂_e = −H(q1) ζ̂                                                    (11)

ζ̂ converges to −H⁻¹ τ_e, so (11) carries a minus sign the printed paper lost
(docs/method.md, eq 8–11 and Readings).
α = 1 is the linear extended-state observer (ESO) the authors tune with;
the default gains K1 = 60, K2 = 1200, K3 = 8000 are the coefficients of
(s + 20)³, a triple pole at −20 rad/s in the linear case.

Discretisation: forward Euler at the loop period, every right-hand side
evaluated at the previous state and the newest measurement (docs/observers.md);
``substeps`` > 1 integrates the same equations with a smaller step over the
period (τ and q held).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from device.models.interface import RobotModel

from estimation.observers.interface import Flags, Observer


@dataclass(frozen=True)
class FTOGains:
    """Per-joint gains (shape (3,)) and the exponent parameter α ∈ (0, 1]."""

    K1: tuple = (60.0, 60.0, 60.0)
    K2: tuple = (1200.0, 1200.0, 1200.0)
    K3: tuple = (8000.0, 8000.0, 8000.0)
    alpha: float = 0.75

    def __post_init__(self):
        for name in ("K1", "K2", "K3"):
            k = np.asarray(getattr(self, name), dtype=float)
            if k.shape == ():
                k = np.full(3, float(k))
            if k.shape != (3,) or not np.all(np.isfinite(k)) or np.any(k <= 0):
                raise ValueError(f"FTO gain {name} must be 3 positive values, got {getattr(self, name)!r}")
            object.__setattr__(self, name, tuple(k.tolist()))   # plain floats: the hot path zips over them
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"FTO exponent parameter alpha must be in (0, 1], got {self.alpha!r}")
        if self.alpha <= 2.0 / 3.0:
            raise ValueError(f"alpha = {self.alpha} gives a non-positive third exponent 3α − 2; use α > 2/3")

    @classmethod
    def from_pole(cls, lam: float, alpha: float = 0.75) -> "FTOGains":
        """Gains of (s + λ)³: K1 = 3λ, K2 = 3λ², K3 = λ³ (λ in rad/s)."""
        return cls((3 * lam,) * 3, (3 * lam * lam,) * 3, (lam**3,) * 3, alpha)

    @property
    def exponents(self) -> tuple[float, float, float]:
        a = self.alpha
        return a, 2 * a - 1, 3 * a - 2


class FTOState(NamedTuple):
    """q̂1 (rad), q̂2 (rad/s), ζ̂ (rad/s²), each (3,)."""

    q1: np.ndarray
    q2: np.ndarray
    zeta: np.ndarray


def fto_step(
    x: FTOState, q: np.ndarray, tau: np.ndarray, model: RobotModel, gains: FTOGains, dt: float
) -> tuple[FTOState, np.ndarray, bool]:
    """One forward-Euler step of eqs 8–11 (pure function).

    Returns the new state, τ̂_e (from the new ζ̂) and whether H(q) was
    positive definite.  The model terms are numpy (Pinocchio); the
    per-joint arithmetic is on Python floats, which for three joints is
    several times faster than numpy temporaries.
    """
    a1, a2, a3 = gains.exponents
    H, Hinv, pd = model.H_and_inv(q)
    r0, r1, r2 = (tau - model.nle(x.q1, x.q2) - model.tau_f(x.q2)).tolist()   # τ − C q̂2 − g − τ_f
    acc = [h0 * r0 + h1 * r1 + h2 * r2 for h0, h1, h2 in Hinv.tolist()]      # H⁻¹[τ − C q̂2 − τ_f − g]
    q1, q2, zeta = [], [], []
    for qi, q1i, q2i, zi, ai, k1, k2, k3 in zip(q.tolist(), x.q1.tolist(), x.q2.tolist(), x.zeta.tolist(), acc,
                                                gains.K1, gains.K2, gains.K3):
        e = qi - q1i                                                  # q̃1 = q1 − q̂1
        m = abs(e)                                                    # ⌈e⌋^a = copysign(|e|^a, e)
        q1.append(q1i + dt * (q2i + k1 * math.copysign(m**a1, e)))           # (8)
        q2.append(q2i + dt * (ai + zi + k2 * math.copysign(m**a2, e)))       # (9)
        zeta.append(zi + dt * (k3 * math.copysign(m**a3, e)))                # (10)
    z0, z1, z2 = zeta
    tau_e = np.array([-(h0 * z0 + h1 * z1 + h2 * z2) for h0, h1, h2 in H.tolist()])   # (11) τ̂_e = −H ζ̂
    return FTOState(np.array(q1), np.array(q2), np.array(zeta)), tau_e, pd


class FiniteTimeObserver(Observer):
    """Stateful wrapper of :func:`fto_step` behind the :class:`Observer` interface.

    Parameters
    ----------
    model : RobotModel
    dt : float
        Sample period, s.
    gains : FTOGains, optional
        Default: the paper's K1 = 60, K2 = 1200, K3 = 8000, α = 3/4.
    substeps : int
        Euler steps per sample (1 = the paper's loop-rate Euler).
    """

    name = "fto"

    def __init__(self, model: RobotModel, dt: float, gains: FTOGains | None = None, substeps: int = 1, **kw) -> None:
        super().__init__(model, dt)
        if kw:
            gains = self._gains_from_kwargs(gains, **kw)
        self.gains = gains or FTOGains()
        if not (isinstance(substeps, int) and substeps >= 1):
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        self.substeps = substeps
        self.state: FTOState | None = None

    @staticmethod
    def _gains_from_kwargs(gains, *, pole: float | None = None, alpha: float | None = None, K1=None, K2=None, K3=None):
        base = gains or FTOGains()
        a = base.alpha if alpha is None else alpha
        if pole is not None:
            return FTOGains.from_pole(pole, a)
        return FTOGains(K1 or base.K1, K2 or base.K2, K3 or base.K3, a)

    def _init_state(self, q):
        z = np.zeros(3)
        self.state = FTOState(q.copy(), z, z)

    def _step(self, q, tau):
        h = self.dt / self.substeps
        pd_all = True
        for _ in range(self.substeps):
            self.state, tau_e, pd = fto_step(self.state, q, tau, self.model, self.gains, h)
            pd_all = pd_all and pd
        return self.state.q1, self.state.q2, tau_e, Flags.OK if pd_all else Flags.H_NOT_PD

    def _zeta(self):
        return None if self.state is None else self.state.zeta

    def resume(self, q_hat, qd_hat, zeta, t: float | None = None) -> None:
        """Continue from a published state (q̂, q̂̇, ζ̂): the next :meth:`update` computes
        bit for bit what the observer that published it computed (tests/test_recording.py)."""
        self.state = FTOState(np.asarray(q_hat, float).copy(), np.asarray(qd_hat, float).copy(), np.asarray(zeta, float).copy())
        self.initialised = True
        if t is not None:
            self.t = float(t)

    def params(self) -> dict:
        g = self.gains
        return {"K1": list(g.K1), "K2": list(g.K2), "K3": list(g.K3), "alpha": g.alpha, "substeps": self.substeps}


class ExtendedStateObserver(FiniteTimeObserver):
    """The linear ESO: the FTO with α = 1 (all exponents one)."""

    name = "eso"

    def __init__(self, model: RobotModel, dt: float, gains: FTOGains | None = None, substeps: int = 1, **kw) -> None:
        kw["alpha"] = 1.0
        super().__init__(model, dt, gains, substeps, **kw)
