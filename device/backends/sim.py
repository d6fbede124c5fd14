"""The simulated Omni: rigid-body physics by Pinocchio, contact with tissue phantoms.

Each control period ``dt`` is integrated in ``substeps`` fixed sub-steps of
semi-implicit (symplectic) Euler, h = dt / substeps::

    F = Σ environment forces on the tip at (t, p(q), J(q) q̇)
    q̈ = H(q)⁻¹ (τ − C(q, q̇) q̇ − g(q) − D q̇ − τ_c(q̇) + τ_stop(q, q̇) + Jᵀ F)
    q̇ ← q̇ + h q̈,   q ← q + h q̇

Three integrators share this scheme (docs/simulator.md).  ``"aba"`` (the
reference) evaluates the rigid-body terms with Pinocchio's ABA and the exact
kinematics at every sub-step.  ``"frozen"`` takes H(q)⁻¹ and C q̇ + g from
Pinocchio once per control period and linearises p(q) about the period's
start, while the contact, damping, friction and end stops, the stiff and
discontinuous parts, are evaluated at every sub-step; it is pure Python and
the reference of ``"compiled"`` (the default), the same scheme in one numba
call (:mod:`device.backends.sim_kernel`, rigid-body terms by a closed-form
Newton–Euler pass checked against Pinocchio).  Over a 1 ms period the frozen
terms move the tip by far less than one encoder count; the integrators are
compared in the tests and in docs/simulator.md.  The compiled integrator
knows tissue surfaces (:class:`TissueSurface` with the laws of
:mod:`device.tissue.laws`, fixed or moving) and virtual hands
(:class:`HandImpedance`); with any other environment, or a law it cannot
encode, the simulator runs the ``"frozen"`` Python path instead.

with τ the applied (saturated, DAC-quantised, optionally noisy) motor torque,
held over the period; D the URDF's viscous damping, τ_c an optional Coulomb
friction the models do not know, τ_stop stiff joint end stops.  The
measurement is the joint position plus optional Gaussian noise, quantised to
the encoder resolution.  Everything random comes from one seeded generator,
so a run is reproducible.

Modes: ``lockstep`` advances exactly one period per :meth:`write` (as fast as
the CPU allows); ``realtime`` advances, at each :meth:`read`, by however
many sub-steps the wall clock has moved since the first :meth:`write` after
:meth:`connect`, with the last torque held (a stalled controller leaves the
arm to its last command, as on hardware).  Until that first command the arm
is held where it is, like drives that are not yet enabled: a control process
reads the device while it warms up, for a second or more on a slow machine,
and the unactuated arm falling onto a phantom for that long is more than
this integrator resolves (it gains energy in repeated contact and blew up
after 0.9 s).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import pinocchio as pin

from device.backends import sim_kernel
from device.backends.base import Device, default_torque_limit
from device.backends.hand import HandImpedance
from device.errors import ConfigError
from device.models import omni_terms
from device.models.kinematics import as_joint_vector
from device.models.rigid import RigidOmniModel
from device.tissue.laws import ContactState, TissueSurface


class Environment(Protocol):
    """Anything that pushes on the tip: tissue surfaces, a virtual hand."""

    def force_on_tip(self, t: float, p, v) -> tuple[float, float, float]:
        """Force on the tip at time t, tip position p (m) and velocity v (m/s), base frame, N."""


#: the integrators of SimConfig.integrator (module docstring)
INTEGRATORS = ("compiled", "frozen", "aba")


@dataclass(frozen=True)
class SimConfig:
    """Configuration of the simulated Omni (SI units).

    Attributes
    ----------
    dt : control period, s (1 kHz by default)
    substeps : physics sub-steps per period
    mode : "lockstep" or "realtime"
    q0 : initial joint positions, rad
    urdf : plant URDF (default: the shipped one)
    encoder_resolution : rad per count per joint; None → 0.055 mm at the tip
        (:meth:`OmniKinematics.default_resolution`); 0 → no quantisation
    dac_bits : torque DAC resolution over ±limit; None → none
    torque_limit : N·m per joint; None → 3.3 N at full reach
    position_noise : std of Gaussian noise added before quantisation, rad
    torque_noise : std of actuator torque noise, N·m
    coulomb_friction : Coulomb friction per joint unknown to the models, N·m
    stop_stiffness, stop_damping : joint end stops, N·m/rad and N·m·s/rad
    integrator : "compiled" (default: the frozen scheme in one numba call,
        :mod:`device.backends.sim_kernel`), "frozen" (its pure-Python
        reference: H⁻¹ and C q̇ + g from Pinocchio once per control period,
        contact/damping/stops every sub-step) or "aba" (Pinocchio's ABA and
        exact kinematics every sub-step, the reference of both)
    seed : seeds every random draw
    """

    dt: float = 1e-3
    substeps: int = 10
    mode: str = "lockstep"
    q0: tuple[float, float, float] = (0.0, 0.45, -1.55)
    urdf: str | None = None
    encoder_resolution: tuple[float, float, float] | None = None
    dac_bits: int | None = 12
    torque_limit: tuple[float, float, float] | None = None
    position_noise: float = 0.0
    torque_noise: float = 0.0
    coulomb_friction: tuple[float, float, float] = (0.0, 0.0, 0.0)
    stop_stiffness: float = 20.0
    stop_damping: float = 0.2
    integrator: str = "compiled"
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt) and 0 < self.dt <= 0.1):
            raise ConfigError(f"SimConfig.dt must be in (0, 0.1] s, got {self.dt!r}")
        if not (isinstance(self.substeps, int) and 1 <= self.substeps <= 1000):
            raise ConfigError(f"SimConfig.substeps must be an integer in [1, 1000], got {self.substeps!r}")
        if self.mode not in ("lockstep", "realtime"):
            raise ConfigError(f"SimConfig.mode must be 'lockstep' or 'realtime', got {self.mode!r}")
        if self.integrator not in INTEGRATORS:
            raise ConfigError(f"SimConfig.integrator must be one of {', '.join(INTEGRATORS)}, got {self.integrator!r}")
        if self.dac_bits is not None and not (isinstance(self.dac_bits, int) and 2 <= self.dac_bits <= 32):
            raise ConfigError(f"SimConfig.dac_bits must be None or an integer in [2, 32], got {self.dac_bits!r}")
        for name in ("position_noise", "torque_noise", "stop_stiffness", "stop_damping"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"SimConfig.{name} must be finite and ≥ 0, got {value!r}")


@dataclass(frozen=True)
class SimTruth:
    """Simulated ground truth at one instant — for scoring and plots only."""

    t: float
    q: np.ndarray            # rad, exact (unquantised)
    qd: np.ndarray           # rad/s
    p: np.ndarray            # tip position, m
    v: np.ndarray            # tip velocity, m/s
    force_on_env: np.ndarray  # F_e: force the tip exerts on its environment, N
    tau_e: np.ndarray        # Jᵀ F_e, N·m
    tau_applied: np.ndarray  # motor torque after saturation/quantisation/noise, N·m
    contact: ContactState | None = None


class _MatrixDamping:
    """Joint-space viscous torque −D q̇ with a full matrix D (tangential tissue drag)."""

    __slots__ = ("d",)

    def __init__(self, D: np.ndarray) -> None:
        self.d = tuple(float(x) for x in D.ravel())

    def torque(self, v0: float, v1: float, v2: float) -> tuple[float, float, float]:
        d = self.d
        return (
            -(d[0] * v0 + d[1] * v1 + d[2] * v2),
            -(d[3] * v0 + d[4] * v1 + d[5] * v2),
            -(d[6] * v0 + d[7] * v1 + d[8] * v2),
        )


class _KernelPlan:
    """The environments of a compiled run: tissue surfaces as arrays, hands read at each call.

    ``supported`` is False when an environment is neither a :class:`TissueSurface`
    nor a :class:`HandImpedance` (exact types), or a law has no kernel form.
    """

    def __init__(self, envs: tuple) -> None:
        self.envs = envs
        self.surfaces = [e for e in envs if type(e) is TissueSurface]
        self.hands = [e for e in envs if type(e) is HandImpedance]
        self.supported = len(self.surfaces) + len(self.hands) == len(envs)
        self._key = self._surface_key()
        self.tissue = sim_kernel.KernelTissue(self.surfaces)
        self.supported = self.supported and self.tissue.supported
        self._moving = [i for i, s in enumerate(self.surfaces) if s.motion is not None]
        self._hands = np.zeros((len(self.hands), 5))
        self._no_motion = np.zeros((len(self.surfaces), 1, 2))

    def _surface_key(self) -> list:
        return [(s.laws, s.base_law, s.tangential_damping, s.motion) for s in self.surfaces]

    def current(self) -> bool:
        """True while no surface has new laws (``resample``), drag or motion since the plan was built."""
        for (laws, base, bt, motion), s in zip(self._key, self.surfaces):
            if s.laws is not laws or s.base_law is not base or s.tangential_damping != bt or s.motion is not motion:
                return False
        return True

    def hand_table(self) -> np.ndarray:
        """(nh, 5): goal (m), K (N/m), B (N·s/m) of each hand now; K = B = 0 when it lets go."""
        table = self._hands
        for i, hand in enumerate(self.hands):
            gx, gy, gz, k, b, grip = hand.state   # one consistent snapshot
            if grip:
                table[i] = gx, gy, gz, k, b
            else:
                table[i] = 0.0
        return table

    def motion_table(self, steps: int, n: int, per: int, h: float) -> np.ndarray:
        """(ns, n, 2): s(t), ṡ(t) of each moving surface at the n sub-step times from sub-step ``steps``.

        The times are those of the Python integrator: t = steps·h at each
        period start, then t += h.
        """
        if not self._moving:
            return self._no_motion
        table = np.zeros((len(self.surfaces), n, 2))
        times = []
        t = steps * h
        for i in range(n):
            if i == 0 or (steps + i) % per == 0:
                t = (steps + i) * h
            times.append(t)
            t += h
        for si in self._moving:
            offset = self.surfaces[si].offset
            table[si] = [offset(t) for t in times]
        return table


class SimulatedOmni(Device):
    """A simulated 3-joint Omni; a real backend of the device registry ("sim").

    Parameters
    ----------
    config : SimConfig
    environments : sequence of Environment
        Tissue surfaces, a virtual hand, … (forces add up).
    plant : RigidOmniModel, optional
        The physics model (default: from ``config.urdf``).
    """

    backend = "sim"

    def __init__(
        self,
        config: SimConfig | None = None,
        environments: Sequence[Environment] = (),
        plant: RigidOmniModel | None = None,
    ) -> None:
        self.config = config = config or SimConfig()
        self.plant = plant or RigidOmniModel(config.urdf)
        kin = self.plant.kinematics
        limit = default_torque_limit(kin) if config.torque_limit is None else np.asarray(config.torque_limit, float)
        super().__init__(kin, limit, config.dt)
        self.environments = list(environments)
        res = kin.default_resolution() if config.encoder_resolution is None else np.asarray(config.encoder_resolution, float)
        if res.shape == ():
            res = np.full(3, float(res))
        if res.shape != (3,) or np.any(res < 0) or not np.all(np.isfinite(res)):
            raise ConfigError(f"encoder_resolution must be ≥ 0 rad per joint, got {config.encoder_resolution!r}")
        self.encoder_resolution = res
        self.dac_step = None if config.dac_bits is None else self.torque_limit / 2 ** (config.dac_bits - 1)
        self._dac = None if self.dac_step is None else tuple(self.dac_step.tolist())
        self._res = tuple(float(x) for x in res)
        self._h = config.dt / config.substeps
        self._pm = self.plant.pin_model
        self._pd = self._pm.createData()
        self._damp = tuple(float(x) for x in self._pm.damping)
        self._coul = tuple(float(x) for x in config.coulomb_friction)
        g = kin.geometry
        self._geo = (g.l1, g.l2, g.h)
        self._lo = tuple(float(x) for x in kin.limits.lower)   # Python floats: numpy scalars would slow
        self._hi = tuple(float(x) for x in kin.limits.upper)   # the Python integrators' arithmetic
        if config.integrator == "compiled":
            # the model's parameter vector for the compiled terms; None (a plant the compiled chain cannot
            # represent, e.g. with armature) keeps the Python "frozen" path
            self._P = omni_terms.rigid_params(self._pm)
            self._jp = sim_kernel.joint_parameters(
                self._damp, self._coul, self._lo, self._hi, config.stop_stiffness, config.stop_damping, self._geo)
            self._xs = np.zeros(9)
            self._plan: _KernelPlan | None = None
            if self._P is not None:
                sim_kernel.warm_up(self._P)  # compile or load before any deadline (docs/simulator.md)
        self.reset(config.q0)

    # ------------------------------------------------------------ state
    def reset(self, q0=None, qd0=(0.0, 0.0, 0.0), seed: int | None = None) -> None:
        """Put the arm at rest (or at (q0, q̇0)) at t = 0 with zero torque; reseeds the noise."""
        q0 = self.config.q0 if q0 is None else q0
        q0 = as_joint_vector(q0, "q0")
        self.kinematics.limits.check(q0, what="q0")
        self._q = [float(x) for x in q0]
        self._qd = [float(x) for x in as_joint_vector(qd0, "qd0")]
        self._t = 0.0
        self._steps = 0
        self._tau = [0.0, 0.0, 0.0]
        self._rng = np.random.default_rng(self.config.seed if seed is None else seed)
        self._t0_wall = None

    @property
    def t(self) -> float:
        """Simulation time, s."""
        return self._t

    # ------------------------------------------------------------ backend hooks
    def _connect(self) -> None:
        self._t0_wall = None   # realtime: the clock starts at the first command (module docstring)

    def _disconnect(self) -> None:
        self._tau = [0.0, 0.0, 0.0]

    def _read(self):
        if self.config.mode == "realtime" and self._t0_wall is not None:
            target = int((time.monotonic() - self._t0_wall) / self._h)
            if target > self._steps:
                self._advance(target - self._steps)
        q = self._q
        if self.config.position_noise > 0:
            q = (np.array(q) + self._rng.normal(0.0, self.config.position_noise, 3)).tolist()
        r0, r1, r2 = self._res
        q0, q1, q2 = q
        if not (math.isfinite(q0) and math.isfinite(q1) and math.isfinite(q2)):
            # the physics blew up: hand the non-finite reading to Device.read, which zeroes the torques and
            # raises DeviceFaultError naming the joint (round() would raise a bare ValueError here)
            return self._t, np.array([q0, q1, q2])
        # encoder quantisation to the nearest count (a resolution of 0 disables it)
        return self._t, np.array(
            [
                round(q0 / r0) * r0 if r0 else q0,
                round(q1 / r1) * r1 if r1 else q1,
                round(q2 / r2) * r2 if r2 else q2,
            ]
        )

    def _write(self, tau):
        if self._dac is not None:
            d0, d1, d2 = self._dac
            t0, t1, t2 = tau.tolist()
            applied = np.array([round(t0 / d0) * d0, round(t1 / d1) * d1, round(t2 / d2) * d2])
        else:
            applied = np.array(tau, dtype=float)
        if self.config.torque_noise > 0:
            self._tau = (applied + self._rng.normal(0.0, self.config.torque_noise, 3)).tolist()
        else:
            self._tau = applied.tolist()
        if self.config.mode == "lockstep" and self._connected:
            self._advance(self.config.substeps)
        elif self._t0_wall is None:   # realtime: the first command starts the clock
            self._t0_wall = time.monotonic() - self._t
        return applied

    def step(self, n_periods: int = 1) -> None:
        """Advance ``n_periods`` control periods with the current torque held (lockstep helper)."""
        self._advance(n_periods * self.config.substeps)

    # ------------------------------------------------------------ physics
    def _advance(self, n: int) -> None:
        """Integrate n sub-steps with the configured integrator (module docstring)."""
        integrator = self.config.integrator
        if integrator == "aba":
            self._advance_aba(n)
            return
        if integrator == "compiled" and self._advance_compiled(n):
            return
        per = self.config.substeps
        while n > 0:
            k = per - self._steps % per  # sub-steps left in the current period
            k = min(k, n)
            self._advance_frozen(k)
            n -= k

    def _stops(self, q0, q1, q2, v0, v1, v2):
        """Joint end-stop torques (unilateral spring-dampers), N·m."""
        lo, hi = self._lo, self._hi
        ks, kd = self.config.stop_stiffness, self.config.stop_damping
        s0 = s1 = s2 = 0.0
        if q0 < lo[0]:
            s0 = ks * (lo[0] - q0) - kd * min(v0, 0.0)
        elif q0 > hi[0]:
            s0 = ks * (hi[0] - q0) - kd * max(v0, 0.0)
        if q1 < lo[1]:
            s1 = ks * (lo[1] - q1) - kd * min(v1, 0.0)
        elif q1 > hi[1]:
            s1 = ks * (hi[1] - q1) - kd * max(v1, 0.0)
        if q2 < lo[2]:
            s2 = ks * (lo[2] - q2) - kd * min(v2, 0.0)
        elif q2 > hi[2]:
            s2 = ks * (hi[2] - q2) - kd * max(v2, 0.0)
        return s0, s1, s2

    def _advance_frozen(self, n: int) -> None:
        """n sub-steps within one control period; hot path in Python floats.

        At the start of the period Pinocchio gives W = H⁻¹(q) and the bias
        b = C(q, q̇) q̇ + g(q); the kinematics are linearised, p ≈ p_k + J_k Δq.
        A tissue (an environment with ``normal_contact``) then reduces to its
        normal: δ = δ_k + aᵀΔq, δ̇ = aᵀq̇ with a = J_kᵀ n, and its force enters
        as τ = −a F_n(δ, δ̇) (tangential drag as the damping matrix
        b_t (J_kᵀJ_k − a aᵀ)).  Other environments are evaluated at the
        linearised p, v.  Every sub-step evaluates the contact law, the
        damping, friction and end stops at the current state and integrates
        q̈ = W (τ − b − D q̇ − τ_c + τ_stop + τ_env).
        """
        q0, q1, q2 = self._q
        v0, v1, v2 = self._qd
        qv = np.array(self._q)
        vv = np.array(self._qd)
        W = pin.computeMinverse(self._pm, self._pd, qv)
        b0, b1, b2 = pin.nonLinearEffects(self._pm, self._pd, qv, vv).tolist()
        (w00, w01, w02), (_, w11, w12), (_, _, w22) = W.tolist()
        w10, w20, w21 = w01, w02, w12  # symmetric; older Pinocchio fills only the upper triangle
        t0 = self._tau[0] - b0
        t1 = self._tau[1] - b1
        t2 = self._tau[2] - b2
        d0, d1, d2 = self._damp
        fc0, fc1, fc2 = self._coul
        lo, hi = self._lo, self._hi
        h = self._h
        t = self._t
        contacts = []   # (a0, a1, a2, δ_k, law, moving env or None, s(t_k))
        others = []
        if self.environments:
            p, J = self.kinematics.fk_and_J(qv)
            vtip = J @ vv
            for env in self.environments:
                nc = getattr(env, "normal_contact", None)
                if nc is None:
                    others.append(env)
                    continue
                c = nc(t, p, vtip, n * h)
                if c is None:
                    continue
                nvec, ps, law, bt = c
                nn = np.asarray(nvec)
                a = J.T @ nn
                delta_k = float(nn @ (p - np.asarray(ps)))
                s_k = env.offset(t)[0] if env.motion is not None else 0.0
                contacts.append(
                    (float(a[0]), float(a[1]), float(a[2]), delta_k + s_k, law, env if env.motion else None, s_k)
                )
                if bt > 0.0:
                    others.append(_MatrixDamping(bt * (J.T @ J - np.outer(a, a))))
            if others:
                px, py, pz = p.tolist()
                (j00, j01, j02), (j10, j11, j12), (j20, j21, j22) = J.tolist()
        qk0, qk1, qk2 = q0, q1, q2
        stops = self._stops
        tanh = math.tanh
        for _ in range(n):
            u0 = t0 - d0 * v0
            u1 = t1 - d1 * v1
            u2 = t2 - d2 * v2
            if fc0 or fc1 or fc2:
                u0 -= fc0 * tanh(v0 / 0.01)
                u1 -= fc1 * tanh(v1 / 0.01)
                u2 -= fc2 * tanh(v2 / 0.01)
            for a0, a1, a2, delta_k, law, menv, s_k in contacts:
                delta = delta_k + a0 * (q0 - qk0) + a1 * (q1 - qk1) + a2 * (q2 - qk2)
                ddot = a0 * v0 + a1 * v1 + a2 * v2
                if menv is not None:  # moving surface: s(t) − s(t_k)
                    s, sd = menv.offset(t)
                    delta += s - s_k
                    ddot += sd
                if delta > 0.0:
                    fn = law.raw_force(delta, ddot)
                    if fn > 0.0:  # unilateral
                        u0 -= a0 * fn
                        u1 -= a1 * fn
                        u2 -= a2 * fn
            for env in others:
                if isinstance(env, _MatrixDamping):
                    e0, e1, e2 = env.torque(v0, v1, v2)
                    u0 += e0
                    u1 += e1
                    u2 += e2
                    continue
                e0, e1, e2 = q0 - qk0, q1 - qk1, q2 - qk2
                pos = (px + j00 * e0 + j01 * e1 + j02 * e2,
                       py + j10 * e0 + j11 * e1 + j12 * e2,
                       pz + j20 * e0 + j21 * e1 + j22 * e2)
                vel = (j00 * v0 + j01 * v1 + j02 * v2,
                       j10 * v0 + j11 * v1 + j12 * v2,
                       j20 * v0 + j21 * v1 + j22 * v2)
                fx, fy, fz = env.force_on_tip(t, pos, vel)
                u0 += j00 * fx + j10 * fy + j20 * fz   # τ += Jᵀ F
                u1 += j01 * fx + j11 * fy + j21 * fz
                u2 += j02 * fx + j12 * fy + j22 * fz
            if not (lo[0] <= q0 <= hi[0] and lo[1] <= q1 <= hi[1] and lo[2] <= q2 <= hi[2]):
                s0_, s1_, s2_ = stops(q0, q1, q2, v0, v1, v2)
                u0 += s0_
                u1 += s1_
                u2 += s2_
            v0 += h * (w00 * u0 + w01 * u1 + w02 * u2)
            v1 += h * (w10 * u0 + w11 * u1 + w12 * u2)
            v2 += h * (w20 * u0 + w21 * u1 + w22 * u2)
            q0 += h * v0
            q1 += h * v1
            q2 += h * v2
            t += h
        self._q = [q0, q1, q2]
        self._qd = [v0, v1, v2]
        self._steps += n
        self._t = self._steps * h

    def _kernel_plan(self) -> _KernelPlan:
        """The environments in the kernel's array form, rebuilt when they (or a surface's laws) change."""
        plan = self._plan
        envs = tuple(self.environments)
        if plan is None or plan.envs != envs or not plan.current():
            plan = self._plan = _KernelPlan(envs)
        return plan

    def _advance_compiled(self, n: int) -> bool:
        """n sub-steps by the compiled kernel; False (nothing done) if an environment needs the Python path."""
        if self._P is None:
            return False
        plan = self._kernel_plan()
        if not plan.supported:
            return False
        xs = self._xs   # q, q̇, τ
        xs[0], xs[1], xs[2] = self._q
        xs[3], xs[4], xs[5] = self._qd
        xs[6], xs[7], xs[8] = self._tau
        h = self._h
        per = self.config.substeps
        tissue = plan.tissue
        sim_kernel.advance(xs, n, self._steps, per, h, self._P, self._jp, tissue.surf, tissue.zone, tissue.law,
                           tissue.tab, plan.motion_table(self._steps, n, per, h), plan.hand_table())
        x = xs.tolist()
        self._q = x[:3]
        self._qd = x[3:6]
        self._steps += n
        self._t = self._steps * h
        return True

    def _advance_aba(self, n: int) -> None:
        """Reference integrator: Pinocchio's ABA and exact kinematics at every sub-step."""
        l1, l2, h0 = self._geo
        q0, q1, q2 = self._q
        v0, v1, v2 = self._qd
        t0, t1, t2 = self._tau
        d0, d1, d2 = self._damp
        fc0, fc1, fc2 = self._coul
        lo, hi = self._lo, self._hi
        stops = self._stops
        h = self._h
        envs = self.environments
        pm, pd = self._pm, self._pd
        aba = pin.aba
        cos, sin, tanh = math.cos, math.sin, math.tanh
        t = self._t
        tau = np.empty(3)
        qv = np.empty(3)
        vv = np.empty(3)
        fx = fy = fz = 0.0
        for _ in range(n):
            u0 = t0 - d0 * v0
            u1 = t1 - d1 * v1
            u2 = t2 - d2 * v2
            if fc0 or fc1 or fc2:
                u0 -= fc0 * tanh(v0 / 0.01)
                u1 -= fc1 * tanh(v1 / 0.01)
                u2 -= fc2 * tanh(v2 / 0.01)
            if envs:
                c1, s1 = cos(q0), sin(q0)
                c2, s2 = cos(q1), sin(q1)
                c23, s23 = cos(q1 + q2), sin(q1 + q2)
                r = l1 * c2 + l2 * c23
                dr2 = -l1 * s2 - l2 * s23
                dr3 = -l2 * s23
                dz2 = l1 * c2 + l2 * c23
                dz3 = l2 * c23
                p = (c1 * r, s1 * r, h0 + l1 * s2 + l2 * s23)
                rd = dr2 * v1 + dr3 * v2
                vel = (-s1 * r * v0 + c1 * rd, c1 * r * v0 + s1 * rd, dz2 * v1 + dz3 * v2)
                fx = fy = fz = 0.0
                for env in envs:
                    ex, ey, ez = env.force_on_tip(t, p, vel)
                    fx += ex
                    fy += ey
                    fz += ez
                if fx or fy or fz:  # τ += Jᵀ F
                    u0 += -s1 * r * fx + c1 * r * fy
                    u1 += c1 * dr2 * fx + s1 * dr2 * fy + dz2 * fz
                    u2 += c1 * dr3 * fx + s1 * dr3 * fy + dz3 * fz
            if not (lo[0] <= q0 <= hi[0] and lo[1] <= q1 <= hi[1] and lo[2] <= q2 <= hi[2]):
                s0, s1, s2 = stops(q0, q1, q2, v0, v1, v2)
                u0 += s0
                u1 += s1
                u2 += s2
            qv[0] = q0; qv[1] = q1; qv[2] = q2
            vv[0] = v0; vv[1] = v1; vv[2] = v2
            tau[0] = u0; tau[1] = u1; tau[2] = u2
            a0, a1, a2 = aba(pm, pd, qv, vv, tau).tolist()
            v0 += h * a0
            v1 += h * a1
            v2 += h * a2
            q0 += h * v0
            q1 += h * v1
            q2 += h * v2
            t += h
        self._q = [q0, q1, q2]
        self._qd = [v0, v1, v2]
        self._steps += n
        self._t = self._steps * h

    # ------------------------------------------------------------ ground truth
    def ground_truth(self) -> SimTruth:
        """Exact state and contact (scoring only: never feed this to an estimator or controller)."""
        q = np.array(self._q)
        qd = np.array(self._qd)
        p, J = self.kinematics.fk_and_J(q)
        v = J @ qd
        f_on_tip = np.zeros(3)
        contact = None
        for env in self.environments:
            f_on_tip += np.asarray(env.force_on_tip(self._t, p, v))
            if contact is None and isinstance(env, TissueSurface):
                contact = env.contact_state(self._t, p, v)
        force_on_env = -f_on_tip
        return SimTruth(
            t=self._t,
            q=q,
            qd=qd,
            p=p,
            v=v,
            force_on_env=force_on_env,
            tau_e=J.T @ force_on_env,
            tau_applied=np.array(self._tau),
            contact=contact,
        )
