"""The observer interface: joint positions and commanded torques in, velocity and force out.

Every observer (FTO, ESO, Kalman, momentum) has the same call::

    obs = make_observer("fto", model, dt)
    est = obs.update(q, tau)        # q: measured at this sample, tau: applied over the last period

and returns an :class:`Estimate` with q̂, q̂̇, τ̂_e, the tip velocity
v̂ = J(q) q̂̇ and the contact force F̂_e = J(q)⁻ᵀ τ̂_e (eqs 13–14, docs/method.md; the force
the tip exerts on the environment, base frame), plus :class:`Flags` saying
when the numbers must not be trusted (singular Jacobian, inertia matrix not
positive definite, non-finite input, divergence).  Inputs are joint
positions and commanded torques only; nothing else reaches an observer.

Timing: ``update(q_k, τ_{k−1})`` — q_k is the sample just read and τ_{k−1}
the torque applied during the period that ended with it (the torque written
at the previous cycle).  The first call initialises the state from q_k
(q̂ = q_k, q̂̇ = 0, disturbance 0) and returns an estimate flagged
INITIALISING with zero velocity and force.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from enum import IntFlag
from typing import NamedTuple

import numpy as np

from device.models.interface import RobotModel

#: Below this value of |det J| / (l1 l2 (l1 + l2)) the Jacobian counts as singular.
SINGULARITY_THRESHOLD = 0.05
#: Damping of the least-squares force map near a singularity, (N·m)² scale.
DLS_DAMPING = 1e-4
#: Joint velocity estimate beyond which an observer is declared diverged, rad/s.
DIVERGENCE_VELOCITY = 100.0


class Flags(IntFlag):
    """Why an estimate may be unreliable (0 = fine)."""

    OK = 0
    SINGULAR_J = 1        # F̂_e from a damped least-squares inverse; direction and size unreliable
    H_NOT_PD = 2          # the model's H(q) is not positive definite here (paper model); regularised
    NONFINITE_INPUT = 4   # this sample's q or τ was not finite; the observer held its state
    DIVERGED = 8          # the state blew up; the observer re-initialised from the measurement
    INITIALISING = 16     # first sample: state just initialised

    def describe(self) -> str:
        return "|".join(f.name for f in Flags if f and f in self) or "OK"


class Estimate(NamedTuple):
    """One observer output (SI units; arrays of shape (3,)).

    A named tuple: immutable, and cheap to build once per control period.
    """

    t: float
    q: np.ndarray       # q̂, rad
    qd: np.ndarray      # q̂̇, rad/s
    tau_e: np.ndarray   # τ̂_e, N·m
    v: np.ndarray       # v̂ = J q̂̇, m/s, base frame
    f: np.ndarray       # F̂_e = J⁻ᵀ τ̂_e, N, force the tip exerts on the environment
    flags: Flags = Flags.OK
    zeta: np.ndarray | None = None   # FTO/ESO disturbance state ζ̂ (rad/s²), for resuming; None for other observers

    @property
    def ok(self) -> bool:
        return self.flags == Flags.OK


def solve3(A, b) -> tuple[np.ndarray, float]:
    """x = A⁻¹ b for a 3×3 A by the adjugate (fast in Python), and det A.

    ``A``: (3, 3) array or three row sequences; ``b``: (3,) array or sequence.
    """
    (a, b_, c), (d, e, f), (g, h, i) = A.tolist() if isinstance(A, np.ndarray) else A
    x0, x1, x2 = b.tolist() if isinstance(b, np.ndarray) else b
    co00, co01, co02 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * co00 + b_ * co01 + c * co02
    if det == 0.0:
        return np.full(3, np.nan), 0.0
    inv = 1.0 / det
    return (
        np.array(
            [
                (co00 * x0 + (c * h - b_ * i) * x1 + (b_ * f - c * e) * x2) * inv,
                (co01 * x0 + (a * i - c * g) * x1 + (c * d - a * f) * x2) * inv,
                (co02 * x0 + (b_ * g - a * h) * x1 + (a * e - b_ * d) * x2) * inv,
            ]
        ),
        det,
    )


def cartesian_maps(model: RobotModel, q: np.ndarray, qd_hat: np.ndarray, tau_e_hat: np.ndarray):
    """v̂ = J(q) q̂̇ and F̂_e = J(q)⁻ᵀ τ̂_e with a singularity flag (eqs 13–14).

    Near a singularity (|det J| / (l1 l2 (l1 + l2)) below
    SINGULARITY_THRESHOLD) F̂_e is the damped least-squares solution
    (J Jᵀ + λ I)⁻¹ J τ̂_e and the flag SINGULAR_J is set.
    """
    kin = model.kinematics
    _, J = kin.fk_and_J_floats(q)
    (j00, j01, j02), (j10, j11, j12), (j20, j21, j22) = J
    w0, w1, w2 = qd_hat.tolist()
    v = np.array([j00 * w0 + j01 * w1 + j02 * w2,                  # v̂ = J q̂̇        (13)
                  j10 * w0 + j11 * w1 + j12 * w2,
                  j20 * w0 + j21 * w1 + j22 * w2])
    f, det = solve3(((j00, j10, j20), (j01, j11, j21), (j02, j12, j22)), tau_e_hat)   # Jᵀ F̂_e = τ̂_e  (14)
    g = kin.geometry
    if abs(det) >= SINGULARITY_THRESHOLD * g.l1 * g.l2 * (g.l1 + g.l2):
        return v, f, Flags.OK
    Ja = np.array(J)
    f = np.linalg.solve(Ja @ Ja.T + DLS_DAMPING * np.eye(3), Ja @ tau_e_hat)
    return v, f, Flags.SINGULAR_J


class Observer(ABC):
    """Base class: validation, first-sample initialisation, divergence guard, Cartesian maps.

    Subclasses implement :meth:`_init_state` and :meth:`_step`, which returns
    (q̂, q̂̇, τ̂_e, flags) after one sample.

    Parameters
    ----------
    model : RobotModel
        The dynamic model the observer believes in (may differ from the plant).
    dt : float
        Sample period, s.
    """

    name: str = ""

    def __init__(self, model: RobotModel, dt: float) -> None:
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"observer period dt must be positive (s), got {dt!r}")
        self.model = model
        self.dt = float(dt)
        self.initialised = False
        self.t = 0.0
        self._last = None

    def reset(self) -> None:
        """Forget the state; the next update re-initialises from its measurement."""
        self.initialised = False
        self._last = None

    @abstractmethod
    def _init_state(self, q: np.ndarray) -> None:
        """Initialise from the first measurement (q̂ = q, q̂̇ = 0, no disturbance)."""

    @abstractmethod
    def _step(self, q: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, Flags]:
        """Advance one sample; return (q̂, q̂̇, τ̂_e, flags)."""

    def update(self, q, tau, t: float | None = None) -> Estimate:
        """Feed one sample (see module docstring); never raises on bad numbers.

        A non-finite q or τ leaves the state untouched and returns the
        previous estimate with NONFINITE_INPUT; a state that blows up is
        re-initialised from q with DIVERGED.
        """
        self.t = self.t + self.dt if t is None else float(t)
        q = np.asarray(q, dtype=float)
        tau = np.asarray(tau, dtype=float)
        # a NaN or inf anywhere makes the sum non-finite (one cheap test)
        if q.shape != (3,) or tau.shape != (3,) or not math.isfinite(sum(q.tolist() + tau.tolist())):
            return self._held_estimate()
        if not self.initialised:
            self._init_state(q)
            self.initialised = True
            z = np.zeros(3)
            est = Estimate(self.t, q.copy(), z, z, z, z, Flags.INITIALISING, self._zeta())
            self._last = est
            return est
        q_hat, qd_hat, tau_e, flags = self._step(q, tau)
        w0, w1, w2 = qd_hat.tolist()
        if not (w0 * w0 + w1 * w1 + w2 * w2 <= DIVERGENCE_VELOCITY**2 and math.isfinite(sum(tau_e.tolist()))):
            return self._restart_estimate(q, flags)
        v, f, cflags = cartesian_maps(self.model, q, qd_hat, tau_e)
        est = Estimate(self.t, q_hat, qd_hat, tau_e, v, f, flags | cflags if cflags else flags, self._zeta())
        self._last = est
        return est

    def _held_estimate(self) -> Estimate:
        """A non-finite or misshapen sample: the previous estimate with NONFINITE_INPUT, state untouched."""
        if self._last is None:
            z = np.zeros(3)
            return Estimate(self.t, z, z, z, z, z, Flags.NONFINITE_INPUT | Flags.INITIALISING)
        last = self._last
        return Estimate(self.t, last.q, last.qd, last.tau_e, last.v, last.f, last.flags | Flags.NONFINITE_INPUT, last.zeta)

    def _restart_estimate(self, q: np.ndarray, flags: Flags) -> Estimate:
        """The state blew up: re-initialise from q and return the DIVERGED estimate."""
        self._init_state(q)
        z = np.zeros(3)
        est = Estimate(self.t, q.copy(), z, z, z, z, flags | Flags.DIVERGED, self._zeta())
        self._last = est
        return est

    def _zeta(self) -> np.ndarray | None:
        """The disturbance state ζ̂ carried in estimates for resuming (FTO/ESO); None by default."""
        return None

    @property
    def last(self) -> Estimate | None:
        return self._last

    def params(self) -> dict:
        """Tuning parameters, JSON-ready."""
        return {}

    @classmethod
    def parameter_names(cls) -> tuple[str, ...]:
        """The keyword parameters the constructor takes after ``(model, dt)`` (what ``--set`` may set)."""
        import inspect

        sig = inspect.signature(cls.__init__)
        return tuple(n for n, p in sig.parameters.items()
                     if n not in ("self", "model", "dt") and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL))


OBSERVERS = {
    "fto": "estimation.observers.fto:FiniteTimeObserver",
    "eso": "estimation.observers.fto:ExtendedStateObserver",
    "kalman": "estimation.observers.kalman:KalmanObserver",
    "ekf": "estimation.observers.kalman:ExtendedKalmanObserver",
    "momentum": "estimation.observers.momentum:MomentumObserver",
}


def make_observer(name: str, model: RobotModel, dt: float, **params) -> Observer:
    """Observer by name: fto, eso, kalman, ekf, momentum."""
    import importlib

    try:
        module, _, cls = OBSERVERS[name].partition(":")
    except KeyError:
        raise ValueError(f"unknown observer {name!r}; choose one of {', '.join(OBSERVERS)}") from None
    kind = getattr(importlib.import_module(module), cls)
    unknown = sorted(set(params) - set(kind.parameter_names()))
    if unknown:
        raise ValueError(f"the {name} observer has no parameter {', '.join(map(repr, unknown))}; "
                         f"its parameters: {', '.join(kind.parameter_names())}")
    return kind(model, dt, **params)
