"""Non-causal estimates of velocity and contact force from a joint log, for identification after the fact.

The observers run causally in the control loop and lag the true force and
velocity by several milliseconds; least squares on lagged signals turns the
lag into damping (docs/identification.md, "Where the damping bias comes
from").  Identification runs after a palpation, so it may look ahead.  This
module solves eq 1 for the contact force with every signal taken from a
zero-phase Savitzky–Golay smoother of the same log (docs/method.md, eq 1–2)::

    q_s, q̇_s, q̈_s = SG(q; 0, 1, 2)             polynomial of ``order`` over ``window`` s, centred
    τ_s           = SG(τ_c),  τ_c,k = (τ_{k−1} + τ_k) / 2
    τ_e           = τ_s − (H(q_s) q̈_s + C(q_s, q̇_s) q̇_s + τ_f(q̇_s) + g(q_s))
    F_e           = J(q_s)⁻ᵀ τ_e,   v = J(q_s) q̇_s,   p = fk(q_s)

τ_k is applied over [t_k, t_k+1] (the convention of :class:`estimation.offline.JointLog`),
so the torque acting *at* t_k is the mean of the two held values around it:
without that half-sample shift the force would lead the position by dt/2,
which at a tangent stiffness of 1000 N/m is a 1 N·s/m damping error at 2 ms.

The smoother has no phase: a signal at 0.5 Hz (eq 22) comes out neither
delayed nor attenuated (gain 1 − 3·10⁻⁶ at the default 0.1 s window), while
encoder-quantisation noise above ~25 Hz is removed.  Every output is smoothed
by the same filter, so a linear-in-parameters law holds between them
exactly as between the true signals.  Near the ends of the log the
smoother fits its polynomial to the first / last window (``mode="interp"``).

Only the model the observers use (H, C, τ_f, g) enters; nothing here knows
the simulator's truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from device.errors import ConfigError, IdentificationError
from device.models.interface import RobotModel
from estimation.observers.interface import Flags, cartesian_maps
from estimation.offline import JointLog

__all__ = ["DEFAULT_ORDER", "DEFAULT_WINDOW", "ZeroPhaseEstimates", "zero_phase_estimates"]

#: Savitzky–Golay window, s: long enough to average encoder quantisation, short against eq 22's 2 s period
DEFAULT_WINDOW = 0.1
#: Savitzky–Golay polynomial order (≥ 2: q̈ comes from the same polynomial)
DEFAULT_ORDER = 3


@dataclass(frozen=True)
class ZeroPhaseEstimates:
    """Zero-phase estimates over a log of N samples (base frame, SI units).

    Attributes
    ----------
    t : (N,) s
    q, qd, qdd : (N, 3) rad, rad/s, rad/s²
    p, v : (N, 3) tip position m, tip velocity m/s
    f : (N, 3) F_e, the force the tip exerts on the environment, N
    window : float, s (the smoother's span actually used: an odd number of samples)
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    p: np.ndarray
    v: np.ndarray
    f: np.ndarray
    window: float

    def along(self, n) -> dict[str, np.ndarray]:
        """x = nᵀp, v = nᵀv, f = nᵀF_e along a unit direction n (e.g. the tissue normal), each (N,)."""
        n = np.asarray(n, dtype=float)
        n = n / np.linalg.norm(n)
        return {"t": self.t, "x": self.p @ n, "v": self.v @ n, "f": self.f @ n}


def zero_phase_estimates(log: JointLog, model: RobotModel, window: float = DEFAULT_WINDOW,
                         order: int = DEFAULT_ORDER) -> ZeroPhaseEstimates:
    """Velocity and contact force of a joint log by a zero-phase smoother and eq 1 (module docstring).

    Parameters
    ----------
    log : JointLog
        t (N,) s, uniformly sampled; q (N, 3) rad as measured; tau (N, 3) N·m,
        tau[k] applied over [t_k, t_k+1].
    model : RobotModel
        The robot model of the observers (H, C, τ_f, g, kinematics).
    window : float
        Smoother span, s (rounded to an odd number of samples, longer than the polynomial's order).
    order : int
        Polynomial order, 2 or more.

    Returns
    -------
    ZeroPhaseEstimates

    Raises
    ------
    ConfigError
        window or order out of range.
    IdentificationError
        A log too short for the window, non-uniform or non-finite samples, or
        a sample near a singular configuration (where the observers flag SINGULAR_J).
    """
    if not (isinstance(order, int) and order >= 2):
        raise ConfigError(f"order must be an integer ≥ 2 (q̈ comes from the polynomial), got {order!r}")
    if not (math.isfinite(window) and window > 0):
        raise ConfigError(f"window must be a positive number of seconds, got {window!r}")
    t = np.asarray(log.t, dtype=float)
    q = np.asarray(log.q, dtype=float)
    tau = np.asarray(log.tau, dtype=float)
    if q.shape != (t.size, 3) or tau.shape != (t.size, 3):
        raise IdentificationError(f"mismatched log: t {t.shape}, q {q.shape}, tau {tau.shape} (need (N,), (N, 3), (N, 3))")
    for name, a in (("t", t), ("q", q), ("tau", tau)):
        bad = ~np.isfinite(a)
        if bad.any():
            raise IdentificationError(f"NaN/inf in {name}: first at sample {int(np.flatnonzero(bad.reshape(t.size, -1).any(axis=1))[0])}")
    if t.size < 3:
        raise IdentificationError(f"too few samples for a zero-phase estimate: {t.size}")
    steps = np.diff(t)
    dt = float(np.median(steps))
    if not dt > 0 or np.max(np.abs(steps - dt)) > 0.01 * dt:
        raise IdentificationError(f"the log is not uniformly sampled (steps {np.min(steps):.6g}–{np.max(steps):.6g} s):"
                                  " the smoother needs a constant period")
    w = max(round(window / dt) | 1, (order + 1) | 1)                  # odd, longer than the polynomial
    if w > t.size:
        raise IdentificationError(f"the log ({t.size} samples, {t[-1] - t[0]:.3g} s) is shorter than the"
                                  f" smoother's window ({w} samples, {w * dt:.3g} s)")
    tau_c = np.vstack([tau[:1], 0.5 * (tau[:-1] + tau[1:])])   # torque acting at t_k: mean of the two held values

    def sg(a: np.ndarray, deriv: int) -> np.ndarray:
        return savgol_filter(a, w, order, deriv=deriv, delta=dt, axis=0, mode="interp")

    q_s, qd_s, qdd_s, tau_s = sg(q, 0), sg(q, 1), sg(q, 2), sg(tau_c, 0)
    N = t.size
    p = np.empty((N, 3))
    v = np.empty((N, 3))
    f = np.empty((N, 3))
    kin = model.kinematics
    for k in range(N):
        tau_e = tau_s[k] - model.inverse_dynamics(q_s[k], qd_s[k], qdd_s[k])   # τ_e = τ − (H q̈ + C q̇ + τ_f + g)
        v[k], f[k], flags = cartesian_maps(model, q_s[k], qd_s[k], tau_e)     # v = J q̇, F_e = J⁻ᵀ τ_e (the observers' map)
        if flags & Flags.SINGULAR_J:
            raise IdentificationError(f"the arm is near a singular configuration at sample {k}"
                                      f" (q = {q_s[k].round(4).tolist()} rad): the force is not observable there")
        p[k] = kin.fk_floats(q_s[k])
    return ZeroPhaseEstimates(t=t, q=q_s, qd=qd_s, qdd=qdd_s, p=p, v=v, f=f, window=w * dt)
