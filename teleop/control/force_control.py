"""Force control on the estimated contact force (eq 18) with a lateral position hold.

Along the surface normal n (into the tissue)::

    F_n,cmd = F_d(t) − k_Fi ∫₀ᵗ (nᵀF̂_e − F_d) dϑ − k_Fp (nᵀF̂_e − F_d) − d_n nᵀv̂        (18, + PI, damping)

and in the tangent plane a PD hold of the lateral position,
F_t,cmd = P [K_t (p_ref − p) − D_t v̂] with P = I − n nᵀ.  The joint torque is

    τ = g(q) + Jᵀ(q) (n F_n,cmd + F_t,cmd)

The paper's law is the feed-forward plus integral with k_Fi = 5 s⁻¹ (k_Fp = 0,
d_n = 0); gravity compensation g(q) is our documented addition (the paper
prints no gravity term, the Omni has one).  F̂_e and v̂ come from an
observer; nothing here sees a sensor or the simulator's truth.

Safety clamps that do not depend on the estimate's quality: the commanded
normal force is clipped to [−limit, limit] (default 1.5 N, the palpation
limit), the whole commanded tip force to the device's absolute 3.3 N, and the
integrator is clamped (anti-windup) so it cannot demand more than the limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from device.backends.base import OMNI_FORCE_LIMIT
from device.errors import ConfigError
from device.models.interface import RobotModel


@dataclass(frozen=True)
class ForceControlConfig:
    """Gains and limits of the force controller (SI).

    Attributes
    ----------
    k_fi : integral gain of eq 18, 1/s (paper: 5)
    k_fp : proportional gain on the force error (0 = the paper's law; > 0 = PI)
    normal_damping : d_n, N·s/m on the estimated normal velocity (0 = the paper's law)
    lateral_stiffness, lateral_damping : lateral position hold, N/m and N·s/m
    force_limit : clamp of the commanded normal force, N (palpation limit)
    absolute_limit : clamp of the whole commanded tip force, N (the device's)
    gravity_compensation : add the model's g(q)
    """

    k_fi: float = 5.0
    k_fp: float = 0.0
    normal_damping: float = 0.0
    lateral_stiffness: float = 200.0
    lateral_damping: float = 3.0
    force_limit: float = 1.5
    absolute_limit: float = OMNI_FORCE_LIMIT
    gravity_compensation: bool = True

    def __post_init__(self):
        for name in ("k_fi", "k_fp", "normal_damping", "lateral_stiffness", "lateral_damping"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"ForceControlConfig.{name} must be finite and ≥ 0, got {v!r}")
        if not 0 < self.force_limit <= self.absolute_limit <= OMNI_FORCE_LIMIT:
            raise ConfigError(
                f"need 0 < force_limit ({self.force_limit}) ≤ absolute_limit ({self.absolute_limit}) ≤ {OMNI_FORCE_LIMIT} N"
            )


def clamp_force(f: np.ndarray, n: np.ndarray, normal_limit: float, absolute_limit: float) -> np.ndarray:
    """Clip the normal component to ±normal_limit and the norm to absolute_limit (N); f, n: (3,)."""
    f, _ = clamp_force_floats(np.asarray(f, dtype=float).tolist(), np.asarray(n, dtype=float).tolist(), normal_limit, absolute_limit)
    return np.array(f)


def clamp_force_floats(f, n, normal_limit: float, absolute_limit: float) -> tuple[tuple[float, float, float], bool]:
    """:func:`clamp_force` on three floats (the control loops' form): (clamped f, whether it changed)."""
    f0, f1, f2 = f
    n0, n1, n2 = n
    fn = n0 * f0 + n1 * f1 + n2 * f2                       # normal component nᵀf
    clamped = False
    if abs(fn) > normal_limit:
        d = math.copysign(normal_limit, fn) - fn           # f ← f + n (±limit − nᵀf)
        f0, f1, f2 = f0 + n0 * d, f1 + n1 * d, f2 + n2 * d
        clamped = True
    norm = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
    if norm > absolute_limit:
        s = absolute_limit / norm                          # f ← f · limit / ‖f‖
        f0, f1, f2 = f0 * s, f1 * s, f2 * s
        clamped = True
    return (f0, f1, f2), clamped


def jacobian_transpose_torque(J, f, g=None) -> np.ndarray:
    """τ = Jᵀ f (+ g), N·m, (3,).

    ``J``: three row sequences (as :meth:`device.models.kinematics.OmniKinematics.fk_and_J_floats`
    returns), m/rad; ``f``: three floats, N; ``g``: gravity torque, three floats or None.
    """
    (j00, j01, j02), (j10, j11, j12), (j20, j21, j22) = J
    f0, f1, f2 = f
    g0, g1, g2 = (0.0, 0.0, 0.0) if g is None else g
    return np.array([g0 + j00 * f0 + j10 * f1 + j20 * f2,
                     g1 + j01 * f0 + j11 * f1 + j21 * f2,
                     g2 + j02 * f0 + j12 * f1 + j22 * f2])


class ForceController:
    """Eq 18 with the lateral hold; one call per control period.

    Parameters
    ----------
    model : RobotModel
        For J(q), p(q) and g(q).
    n : array_like (3,)
        Unit surface normal into the tissue, base frame.
    dt : float
        Control period, s.
    config : ForceControlConfig
    """

    def __init__(self, model: RobotModel, n, dt: float, config: ForceControlConfig | None = None) -> None:
        self.model = model
        n = np.asarray(n, dtype=float)
        if n.shape != (3,) or not math.isfinite(float(n @ n)) or np.linalg.norm(n) < 1e-9:
            raise ConfigError(f"surface normal must be a non-zero 3-vector, got {n!r}")
        self.n = n / np.linalg.norm(n)
        self._n = tuple(self.n.tolist())
        self.dt = float(dt)
        self.config = config or ForceControlConfig()
        self.integral = 0.0
        self.p_ref: np.ndarray | None = None

    def reset(self, p_ref) -> None:
        """Zero the integrator and hold the lateral position p_ref (m)."""
        self.integral = 0.0
        self.p_ref = np.asarray(p_ref, dtype=float).copy()
        self._p_ref = tuple(self.p_ref.tolist())

    def torque(self, q: np.ndarray, f_hat: np.ndarray, v_hat: np.ndarray, f_desired: float) -> tuple[np.ndarray, np.ndarray]:
        """(τ, F_cmd): joint torque N·m and the commanded tip force N after clamping.

        ``f_hat``, ``v_hat``: the observer's F̂_e and v̂ (base frame, (3,)); ``f_desired``: F_d(t), N.
        The arithmetic is on floats (three components; see docs/performance.md).
        """
        c = self.config
        n0, n1, n2 = n = self._n
        p, J = self.model.kinematics.fk_and_J_floats(q)
        if self.p_ref is None:
            self.reset(p)
        f0, f1, f2 = f_hat.tolist()
        v0, v1, v2 = v_hat.tolist()
        fd = min(max(f_desired, -c.force_limit), c.force_limit)
        err = n0 * f0 + n1 * f1 + n2 * f2 - fd                       # nᵀF̂_e − F_d
        # anti-windup: the integral term alone may not exceed the force limit
        i_max = c.force_limit / c.k_fi if c.k_fi > 0 else 0.0
        self.integral = min(max(self.integral + err * self.dt, -i_max), i_max)
        fn = fd - c.k_fi * self.integral - c.k_fp * err - c.normal_damping * (n0 * v0 + n1 * v1 + n2 * v2)   # (18)
        K, D = c.lateral_stiffness, c.lateral_damping
        r0, r1, r2 = self._p_ref
        u0, u1, u2 = K * (r0 - p[0]) - D * v0, K * (r1 - p[1]) - D * v1, K * (r2 - p[2]) - D * v2
        un = n0 * u0 + n1 * u1 + n2 * u2                             # F_t = P u = u − n nᵀu
        f_cmd, _ = clamp_force_floats((n0 * (fn - un) + u0, n1 * (fn - un) + u1, n2 * (fn - un) + u2), n,
                                      c.force_limit, c.absolute_limit)
        g = self.model.g(q).tolist() if c.gravity_compensation else None
        return jacobian_transpose_torque(J, f_cmd, g), np.array(f_cmd)


class CartesianPD:
    """τ = g(q) + Jᵀ [K (p_d − p) + D (v_d − v̂)] with the force clamped (approach, retract, tracking)."""

    def __init__(self, model: RobotModel, stiffness: float = 200.0, damping: float = 3.0, absolute_limit: float = OMNI_FORCE_LIMIT):
        if not (stiffness >= 0 and damping >= 0 and 0 < absolute_limit <= OMNI_FORCE_LIMIT):
            raise ConfigError("CartesianPD needs stiffness ≥ 0, damping ≥ 0 and 0 < absolute_limit ≤ 3.3 N")
        self.model = model
        self.k, self.d, self.limit = float(stiffness), float(damping), float(absolute_limit)

    def torque(self, q, v_hat, p_desired, v_desired=None) -> tuple[np.ndarray, np.ndarray]:
        """(τ, F): joint torque N·m and the commanded tip force N (norm clamped).

        ``p_desired``, ``v_desired`` (optional): three floats or (3,) arrays, m and m/s.
        """
        p, J = self.model.kinematics.fk_and_J_floats(q)
        d0, d1, d2 = p_desired.tolist() if isinstance(p_desired, np.ndarray) else p_desired
        w0, w1, w2 = (0.0, 0.0, 0.0) if v_desired is None else (v_desired.tolist() if isinstance(v_desired, np.ndarray) else v_desired)
        v0, v1, v2 = v_hat.tolist()
        k, d = self.k, self.d
        f0, f1, f2 = k * (d0 - p[0]) + d * (w0 - v0), k * (d1 - p[1]) + d * (w1 - v1), k * (d2 - p[2]) + d * (w2 - v2)
        norm = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        if norm > self.limit:
            s = self.limit / norm
            f0, f1, f2 = f0 * s, f1 * s, f2 * s
        return jacobian_transpose_torque(J, (f0, f1, f2), self.model.g(q).tolist()), np.array([f0, f1, f2])
