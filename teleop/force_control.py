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

from device.base import OMNI_FORCE_LIMIT
from device.errors import ConfigError
from device.model import RobotModel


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
    """Clip the normal component to ±normal_limit and the norm to absolute_limit (N)."""
    return clamp_force_flag(f, n, normal_limit, absolute_limit)[0]


def clamp_force_flag(f: np.ndarray, n: np.ndarray, normal_limit: float, absolute_limit: float) -> tuple[np.ndarray, bool]:
    """:func:`clamp_force` and whether it changed anything."""
    fn = float(n @ f)
    clamped = False
    if abs(fn) > normal_limit:
        f = f + n * (math.copysign(normal_limit, fn) - fn)
        clamped = True
    norm = math.sqrt(float(f @ f))
    if norm > absolute_limit:
        f = f * (absolute_limit / norm)
        clamped = True
    return f, clamped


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
        self.P = np.eye(3) - np.outer(self.n, self.n)
        self.dt = float(dt)
        self.config = config or ForceControlConfig()
        self.integral = 0.0
        self.p_ref: np.ndarray | None = None

    def reset(self, p_ref) -> None:
        """Zero the integrator and hold the lateral position p_ref (m)."""
        self.integral = 0.0
        self.p_ref = np.asarray(p_ref, dtype=float).copy()

    def torque(self, q: np.ndarray, f_hat: np.ndarray, v_hat: np.ndarray, f_desired: float) -> tuple[np.ndarray, np.ndarray]:
        """(τ, F_cmd): joint torque N·m and the commanded tip force N after clamping.

        ``f_hat``, ``v_hat``: the observer's F̂_e and v̂ (base frame); ``f_desired``: F_d(t), N.
        """
        c = self.config
        n = self.n
        p, J = self.model.kinematics.fk_and_J(q)
        if self.p_ref is None:
            self.reset(p)
        fd = min(max(f_desired, -c.force_limit), c.force_limit)
        err = float(n @ f_hat) - fd                                   # nᵀF̂_e − F_d
        # anti-windup: the integral term alone may not exceed the force limit
        i_max = c.force_limit / c.k_fi if c.k_fi > 0 else 0.0
        self.integral = min(max(self.integral + err * self.dt, -i_max), i_max)
        fn = fd - c.k_fi * self.integral - c.k_fp * err - c.normal_damping * float(n @ v_hat)   # (18)
        ft = self.P @ (c.lateral_stiffness * (self.p_ref - p) - c.lateral_damping * v_hat)
        f_cmd = clamp_force(n * fn + ft, n, c.force_limit, c.absolute_limit)
        tau = J.T @ f_cmd
        if c.gravity_compensation:
            tau = tau + self.model.g(q)
        return tau, f_cmd


class CartesianPD:
    """τ = g(q) + Jᵀ [K (p_d − p) + D (v_d − v̂)] with the force clamped (approach, retract, tracking)."""

    def __init__(self, model: RobotModel, stiffness: float = 200.0, damping: float = 3.0, absolute_limit: float = OMNI_FORCE_LIMIT):
        if not (stiffness >= 0 and damping >= 0 and 0 < absolute_limit <= OMNI_FORCE_LIMIT):
            raise ConfigError("CartesianPD needs stiffness ≥ 0, damping ≥ 0 and 0 < absolute_limit ≤ 3.3 N")
        self.model = model
        self.k, self.d, self.limit = float(stiffness), float(damping), float(absolute_limit)

    def torque(self, q, v_hat, p_desired, v_desired=None) -> tuple[np.ndarray, np.ndarray]:
        p, J = self.model.kinematics.fk_and_J(q)
        vd = 0.0 if v_desired is None else np.asarray(v_desired)
        f = self.k * (np.asarray(p_desired) - p) + self.d * (vd - v_hat)
        norm = float(np.linalg.norm(f))
        if norm > self.limit:
            f = f * (self.limit / norm)
        return self.model.g(q) + J.T @ f, f
