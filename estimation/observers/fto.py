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
the FTO's default gains, the paper's K1 = 60, K2 = 1200, K3 = 8000, are the
coefficients of (s + 20)³, a triple pole at −20 rad/s in the linear case.
The ESO's default is its own tuned pole, :data:`ESO_DEFAULT_POLE`: with the
paper's gains and α = 1 it lags a contact by ~0.15 s (docs/observers.md).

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
from estimation.observers.interface import (
    DIVERGENCE_VELOCITY,
    DLS_DAMPING,
    SINGULARITY_THRESHOLD,
    Estimate,
    Flags,
    Observer,
)

#: The ESO's default pole λ of (s + λ)³, rad/s: the value ``palpate compare-observers`` tunes with its
#: defaults (2 tuning trials of the quantised case, rigid model, 1 kHz; the grid point 226.3 rounded),
#: 10–15 times lower error than the paper's λ = 20 with α = 1 (docs/observers.md, tests/test_compare.py).
ESO_DEFAULT_POLE = 226.0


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
    def from_pole(cls, lam: float, alpha: float = 0.75) -> FTOGains:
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


#: Flags by value, for the compiled path (indexing is cheaper than Flags(bits))
_FLAGS = tuple(Flags(i) for i in range(32))
_HELD = 4 | 32       # NONFINITE_INPUT | BAD_SHAPE: return the previous estimate
_DIVERGED = 8


class FiniteTimeObserver(Observer):
    """Stateful wrapper of :func:`fto_step` behind the :class:`Observer` interface.

    Two paths compute the same estimates (to ~1e-12, tests/test_observers.py):

    * compiled (default when the model has compiled terms, i.e. the rigid and
      paper Omni models): one call per sample of
      :func:`estimation.observers.fto_kernel.fto_update` (eqs 8–11 and 13–14 fused);
    * reference: :func:`fto_step` ``substeps`` times and
      :func:`~estimation.observers.interface.cartesian_maps`, in Python with
      the model's own methods (Pinocchio for the rigid model).

    Parameters
    ----------
    model : RobotModel
    dt : float
        Sample period, s.
    gains : FTOGains, optional
        Default: the paper's K1 = 60, K2 = 1200, K3 = 8000, α = 3/4.
    substeps : int
        Euler steps per sample (1 = the paper's loop-rate Euler).
    compiled : bool, optional
        None (default): the compiled path if the model provides it; False:
        the reference path; True: the compiled path or ValueError.
    """

    name = "fto"

    def __init__(self, model: RobotModel, dt: float, gains: FTOGains | None = None, substeps: int = 1, *,
                 compiled: bool | None = None, **kw) -> None:
        super().__init__(model, dt)
        if kw:
            gains = self._gains_from_kwargs(gains, **kw)
        self.gains = gains or FTOGains()
        if not (isinstance(substeps, int) and substeps >= 1):
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        self.substeps = substeps
        self._state: FTOState | None = None   # reference path
        self._buf: np.ndarray | None = None    # compiled path: the last (6, 3) output, rows 0, 1, 5 = q̂1, q̂2, ζ̂
        self._cfg = None
        if compiled is not False:
            from estimation.observers import fto_kernel  # imports numba and compiles or loads the kernel

            # None when the model has no compiled terms (its compiled_terms() is asked once, here)
            self._cfg = fto_kernel.make_config(model, self.gains, self.dt, substeps, SINGULARITY_THRESHOLD,
                                               DLS_DAMPING, DIVERGENCE_VELOCITY)
            if self._cfg is not None:
                self._kernel = fto_kernel.fto_update
                self.warm_up()
            elif compiled:
                raise ValueError(f"the {model.name!r} model has no compiled terms; use compiled=None or False")

    @property
    def compiled(self) -> bool:
        """Whether updates run the compiled kernel (else the reference Python path)."""
        return self._cfg is not None

    def warm_up(self) -> None:
        """Load (or compile) the kernel and run each of its branches once; the constructor calls it.

        Nothing to do on the reference path.  Compiling happens when
        :mod:`estimation.observers.fto_kernel` is first imported (seconds with a
        cold numba cache, docs/observers.md), never in :meth:`update`.
        """
        if self._cfg is not None:
            from estimation.observers import fto_kernel

            fto_kernel.warm_up(self._cfg)

    @classmethod
    def parameter_names(cls) -> tuple[str, ...]:
        """The constructor's parameters and the gains' keywords (pole, alpha, K1, K2, K3)."""
        return (*super().parameter_names(), "pole", "alpha", "K1", "K2", "K3")

    @staticmethod
    def _gains_from_kwargs(gains, *, pole: float | None = None, alpha: float | None = None, K1=None, K2=None, K3=None):
        base = gains or FTOGains()
        a = base.alpha if alpha is None else alpha
        if pole is not None:
            return FTOGains.from_pole(pole, a)
        return FTOGains(K1 or base.K1, K2 or base.K2, K3 or base.K3, a)

    @property
    def state(self) -> FTOState | None:
        """(q̂1, q̂2, ζ̂), or None before the first sample."""
        if self._cfg is None:
            return self._state
        b = self._buf
        return None if b is None else FTOState(b[0], b[1], b[5])

    @state.setter
    def state(self, x: FTOState | None) -> None:
        if self._cfg is None:
            self._state = x
        elif x is None:
            self._buf = None
        else:
            b = np.zeros((6, 3))
            b[0], b[1], b[5] = x.q1, x.q2, x.zeta
            self._buf = b

    def _init_state(self, q):
        z = np.zeros(3)
        self.state = FTOState(q.copy(), z, z)

    def update(self, q, tau, t: float | None = None) -> Estimate:
        """As :meth:`Observer.update`; on the compiled path one kernel call (the rest is the same)."""
        cfg = self._cfg
        if cfg is None or not self.initialised:
            return super().update(q, tau, t)
        self.t = self.t + self.dt if t is None else float(t)
        out = np.empty((6, 3))
        try:
            bits = self._kernel(q, tau, self._buf, cfg, out)
        except TypeError:   # not writable float64 C-contiguous arrays: copy (never compiles: one fixed signature)
            q = np.array(q, dtype=float)
            tau = np.array(tau, dtype=float)
            if q.ndim != 1 or tau.ndim != 1:
                return self._held_estimate()
            bits = self._kernel(q, tau, self._buf, cfg, out)
        if bits & _HELD:
            return self._held_estimate()
        if bits & _DIVERGED:
            return self._restart_estimate(np.array(q, dtype=float), _FLAGS[bits & ~_DIVERGED])
        if bits & 2:   # H_NOT_PD: the model's one-time warning, as its H_and_inv would issue
            self.model.report_not_positive_definite(q)
        self._buf = out
        # rows as views, indexed one by one (twice as fast as unpacking the array by iteration)
        est = Estimate(self.t, out[0], out[1], out[2], out[3], out[4], _FLAGS[bits], out[5])
        self._last = est
        return est

    def _step(self, q, tau):
        """Reference path: :func:`fto_step` ``substeps`` times."""
        h = self.dt / self.substeps
        pd_all = True
        for _ in range(self.substeps):
            self._state, tau_e, pd = fto_step(self._state, q, tau, self.model, self.gains, h)
            pd_all = pd_all and pd
        return self._state.q1, self._state.q2, tau_e, Flags.OK if pd_all else Flags.H_NOT_PD

    def _zeta(self):
        x = self.state
        return None if x is None else x.zeta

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
    """The linear ESO: the FTO with α = 1 (all exponents one).

    Parameters as :class:`FiniteTimeObserver`, but ``gains`` defaults to
    ``FTOGains.from_pole(ESO_DEFAULT_POLE, 1.0)``, the ESO's tuned pole (226 rad/s:
    K1 = 678, K2 ≈ 1.53e5, K3 ≈ 1.15e7), not the paper's FTO gains; ``pole=λ``
    or ``K1``/``K2``/``K3`` keywords override it.
    """

    name = "eso"

    def __init__(self, model: RobotModel, dt: float, gains: FTOGains | None = None, substeps: int = 1, *,
                 compiled: bool | None = None, **kw) -> None:
        kw["alpha"] = 1.0
        super().__init__(model, dt, gains or FTOGains.from_pole(ESO_DEFAULT_POLE, 1.0), substeps, compiled=compiled, **kw)

    @classmethod
    def parameter_names(cls) -> tuple[str, ...]:
        """As the FTO's, without ``alpha`` (the ESO's is 1)."""
        return tuple(n for n in super().parameter_names() if n != "alpha")
