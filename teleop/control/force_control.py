"""Force control on the estimated contact force (eq 18, docs/method.md) with a lateral position hold.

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
limit), the whole commanded tip force to the device's absolute 3.3 N
(teleop.control.tracking.clamp_force_floats), and the integrator is clamped
(anti-windup) so it cannot demand more than the limit.

The Cartesian PD of the approach and retract is the one tracking law,
teleop.control.tracking.CartesianPD.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from device.backends.base import OMNI_FORCE_LIMIT
from device.errors import ConfigError
from device.models.interface import RobotModel

# the clamps and the Jᵀ map are shared with the tracking law; CartesianPD is re-exported for its users
from teleop.control.tracking import CartesianPD, clamp_force, clamp_force_floats, jacobian_transpose_torque  # noqa: F401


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

    def __init__(self, model: RobotModel, n, dt: float, config: ForceControlConfig | None = None,
                 compiled: bool = True) -> None:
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
        # eq 18 compiled (teleop.control.law_kernels) when the model has compiled terms; None: Python only
        self._cfg = None
        if compiled:
            from teleop.control import law_kernels

            self._cfg = law_kernels.make_force_config(model, self.config, self._n, self.dt)
            self._kernel = law_kernels.force_torque
            self._out = np.zeros(6)

    @property
    def compiled(self) -> bool:
        """Eq 18 runs compiled (:mod:`teleop.control.law_kernels`)."""
        return self._cfg is not None

    def reset(self, p_ref) -> None:
        """Zero the integrator and hold the lateral position p_ref (m)."""
        self.integral = 0.0
        self.p_ref = np.asarray(p_ref, dtype=float).copy()
        self._p_ref = tuple(self.p_ref.tolist())

    def torque(self, q: np.ndarray, f_hat: np.ndarray, v_hat: np.ndarray, f_desired: float) -> tuple[np.ndarray, np.ndarray]:
        """(τ, F_cmd): joint torque N·m and the commanded tip force N after clamping.

        ``f_hat``, ``v_hat``: the observer's F̂_e and v̂ (base frame, (3,)); ``f_desired``: F_d(t), N.
        The arithmetic is on floats (three components; see docs/performance.md), compiled when the model has
        compiled terms (:meth:`torque_python` is the reference).
        """
        cfg = self._cfg
        if cfg is None:
            return self.torque_python(q, f_hat, v_hat, f_desired)
        q0, q1, q2 = q.tolist()
        if self.p_ref is None:
            self.reset(self.model.kinematics.fk_floats(q))
        f0, f1, f2 = f_hat.tolist()
        v0, v1, v2 = v_hat.tolist()
        r0, r1, r2 = self._p_ref
        out = self._out
        self.integral = self._kernel(cfg, q0, q1, q2, f0, f1, f2, v0, v1, v2, float(f_desired), r0, r1, r2,
                                     self.integral, out)
        r = out.tolist()
        return np.array(r[:3]), np.array(r[3:])

    def torque_python(self, q: np.ndarray, f_hat: np.ndarray, v_hat: np.ndarray,
                      f_desired: float) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`torque` in Python (the model's own p, J, g): the compiled law's reference."""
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
