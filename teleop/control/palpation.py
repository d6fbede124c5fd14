"""The palpation routine: approach, force-controlled pressing, retract — then identification.

The press tracks eq 22 with eq 18 on the estimated force (docs/method.md, eq 18 and eq 22).

A state machine stepped once per control period by whoever owns the loop
(the experiment runner in lockstep, the slave process in real time)::

    routine = Palpation(model, dt, PalpationConfig())
    routine.start(t, q)
    while not routine.finished:
        est = observer.update(q, tau_prev)
        tau = routine.step(t, q, est)          # write tau to the device
    result = routine.result()                  # data + abort reason, if any
    ident = identify_palpation(result)         # both models, off the control loop

Phases (defaults of :class:`PalpationConfig` in brackets):

1. APPROACH — a Cartesian PD setpoint moves from the start along n at
   ``approach_speed`` (5 mm/s).  Contact is detected when the *estimated*
   normal force nᵀF̂_e exceeds ``contact_threshold`` (0.05 N; the FTO's
   free-motion noise with quantised encoders is about 15 mN RMS, so the
   threshold is about 3σ above it) on ``contact_debounce`` (5) consecutive
   samples; x0 is the normal position at the first of them.  No contact
   within ``approach_max`` (20 mm) of travel → abort.
2. PRESS — eq 18 tracks F_d(t − t_contact) (eq 22 by default) for
   ``duration`` (3 s), holding the lateral position where contact happened.
   The first ``transient`` (1 s) is kept in the record but not identified.
3. RETRACT — a PD setpoint moves at ``retract_speed`` (10 mm/s) to
   ``retract_distance`` (5 mm) beyond the start point, away from the
   tissue; the routine is finished when the tip is within 0.5 mm of it.

Safety, checked every cycle during APPROACH and PRESS; any breach aborts
and retracts, and the reason is reported:

* estimated normal force above ``force_limit`` (1.5 N),
* estimated force magnitude above the device's 3.3 N,
* indentation x − x0 beyond ``max_indentation`` (8 mm: the tissue gave way or moved off),
* a surface stiffer than ``max_stiffness`` (2.5 N/mm, over three times the
  stiffest phantom in the library, 0.74 N/mm): more than half the force
  limit (0.75 N) at an indentation below F / max_stiffness.  On such a
  surface the estimate, smooth at the observer's bandwidth, hides
  contact-force chatter that the encoders cannot resolve (tens of newtons
  in simulation on a 1e6 N/m fixture),
* an unreliable estimate (flags DIVERGED, NONFINITE_INPUT, SINGULAR_J).

Independently of any estimate, the commanded normal force is clamped to
``force_limit`` and the commanded tip force to 3.3 N (teleop.control.force_control).
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, field
from enum import Enum
from typing import Callable

import numpy as np

from device.backends.base import OMNI_FORCE_LIMIT
from device.errors import ConfigError, IdentificationError
from device.models.interface import RobotModel
from estimation.observers.interface import Estimate, Flags
from estimation.profiles import paper_profile

from teleop.control.force_control import CartesianPD, ForceControlConfig, ForceController

UNRELIABLE = Flags.DIVERGED | Flags.NONFINITE_INPUT | Flags.SINGULAR_J


class Phase(str, Enum):
    IDLE = "idle"
    APPROACH = "approach"
    PRESS = "press"
    RETRACT = "retract"
    DONE = "done"
    ABORTED = "aborted"


@dataclass(frozen=True)
class PalpationConfig:
    """Parameters of the routine (SI units; module docstring)."""

    normal: tuple[float, float, float] = (0.0, 0.0, -1.0)
    approach_speed: float = 5e-3
    approach_max: float = 0.02
    contact_threshold: float = 0.05
    contact_debounce: int = 5
    duration: float = 3.0
    transient: float = 1.0
    force_limit: float = 1.5
    max_indentation: float = 8e-3
    max_stiffness: float = 2500.0
    retract_speed: float = 10e-3
    retract_distance: float = 5e-3
    control: ForceControlConfig = field(default_factory=ForceControlConfig)
    pd_stiffness: float = 200.0
    pd_damping: float = 3.0

    def __post_init__(self):
        if not 0 < self.force_limit <= OMNI_FORCE_LIMIT:
            raise ConfigError(f"force_limit must be in (0, {OMNI_FORCE_LIMIT}] N, got {self.force_limit}")
        if not 0 <= self.transient < self.duration:
            raise ConfigError(f"need 0 ≤ transient ({self.transient} s) < duration ({self.duration} s)")
        for name in ("approach_speed", "approach_max", "contact_threshold", "max_indentation", "retract_speed", "max_stiffness"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"PalpationConfig.{name} must be positive, got {v!r}")
        if self.contact_threshold >= self.force_limit:
            raise ConfigError("contact_threshold must be below force_limit")
        if not (isinstance(self.contact_debounce, int) and self.contact_debounce >= 1):
            raise ConfigError("contact_debounce must be a positive integer (samples)")


def _column() -> array:
    return array("d")


@dataclass
class PalpationRecord:
    """What the routine measured while pressing (arrays over the PRESS samples).

    t (s, since contact), x (m, normal position nᵀp from the encoders),
    v (m/s, nᵀv̂), f (N, nᵀF̂_e), f_desired (N); and the joint log they came
    from, for identification after the fact (estimation.zero_phase):
    q (N, 3) rad as measured, tau (N, 3) N·m commanded at t_k for [t_k, t_k+1]
    (3 values a sample; the routine's force clamps keep it below the device's
    torque limit, so it is the applied torque up to the DAC's quantisation).  Each column is an ``array("d")``, appended to once a
    cycle and turned into numpy by :meth:`arrays` with one buffer copy: that
    runs on the control loop's thread when a palpation ends, and takes about
    10 µs for a 3 s press at 1 kHz (converting Python lists took 0.4–1.4 ms).
    """

    t: array = field(default_factory=_column)
    x: array = field(default_factory=_column)
    v: array = field(default_factory=_column)
    f: array = field(default_factory=_column)
    f_desired: array = field(default_factory=_column)
    q: array = field(default_factory=_column)
    tau: array = field(default_factory=_column)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {k: np.frombuffer(getattr(self, k), dtype=float).copy() for k in ("t", "x", "v", "f", "f_desired")}
        out["q"] = np.frombuffer(self.q, dtype=float).copy().reshape(-1, 3)
        out["tau"] = np.frombuffer(self.tau, dtype=float).copy().reshape(-1, 3)
        return out


@dataclass
class PalpationResult:
    """Outcome of one palpation."""

    ok: bool
    phase: Phase
    abort_reason: str | None
    x0: float | None             # detected contact point along n, m
    t_contact: float | None      # absolute time of contact, s
    record: dict                 # PalpationRecord.arrays()
    transient: float
    max_force: float             # largest estimated normal force, N
    max_indentation: float       # largest x − x0, m
    contact_point: np.ndarray | None = None   # base-frame tip position at contact, m
    normal: tuple[float, float, float] | None = None   # the pressing direction n (unit, into the tissue)

    def summary(self) -> dict:
        return {
            "ok": self.ok,
            "phase": self.phase.value,
            "abort_reason": self.abort_reason,
            "x0_m": self.x0,
            "max_estimated_force_N": self.max_force,
            "max_indentation_m": self.max_indentation,
            "samples": int(len(self.record.get("t", []))),
        }


class Palpation:
    """Approach → press under force control → retract (module docstring).

    Parameters
    ----------
    model : RobotModel
        For kinematics and gravity.
    dt : float
        Control period, s.
    config : PalpationConfig
    profile : callable, optional
        F_d(t) in N for t ≥ 0 s after contact (default eq 22).
    """

    def __init__(self, model: RobotModel, dt: float, config: PalpationConfig | None = None,
                 profile: Callable[[float], float] | None = None) -> None:
        self.model = model
        self.dt = float(dt)
        self.config = config or PalpationConfig()
        self.profile = profile or paper_profile
        n = np.asarray(self.config.normal, dtype=float)
        self.n = n / np.linalg.norm(n)
        self._n = tuple(self.n.tolist())
        ctrl = self.config.control
        if ctrl.force_limit != self.config.force_limit:
            from dataclasses import replace

            ctrl = replace(ctrl, force_limit=self.config.force_limit)
        self.force = ForceController(model, self.n, dt, ctrl)
        self.pd = CartesianPD(model, self.config.pd_stiffness, self.config.pd_damping)
        self.phase = Phase.IDLE
        self.abort_reason: str | None = None

    # ------------------------------------------------------------ lifecycle
    @property
    def finished(self) -> bool:
        return self.phase in (Phase.DONE, Phase.ABORTED)

    def start(self, t: float, q: np.ndarray) -> None:
        """Begin at time t from joint position q (the tip should be above the tissue)."""
        self.p_start = self.model.fk(q)
        self._p_start = tuple(self.p_start.tolist())
        self.t_phase = t
        self.phase = Phase.APPROACH
        self.abort_reason = None
        self.x0 = None
        self.t_contact = None
        self.contact_point = None
        self._above = 0
        self._candidate = None
        self.record = PalpationRecord()
        self.max_force = 0.0
        self.max_indentation = 0.0
        self._retract_from = None
        self._aborted = False

    def abort(self, reason: str) -> None:
        """Stop pressing now and retract; the result reports ``reason``."""
        if self.finished or self._aborted:
            return
        self._aborted = True
        self.abort_reason = reason
        self.phase = Phase.RETRACT
        self._retract_from = None

    # ------------------------------------------------------------ the step
    def step(self, t: float, q: np.ndarray, est: Estimate) -> np.ndarray:
        """One control period: returns the joint torque to apply (N·m)."""
        c = self.config
        n0, n1, n2 = self._n
        p = self.model.kinematics.fk_floats(q)
        x = n0 * p[0] + n1 * p[1] + n2 * p[2]                  # nᵀp
        f0, f1, f2 = est.f.tolist()
        fn = n0 * f0 + n1 * f1 + n2 * f2                       # nᵀF̂_e
        phase = self.phase
        if phase is Phase.APPROACH or phase is Phase.PRESS:
            self._check_safety(x, fn, math.sqrt(f0 * f0 + f1 * f1 + f2 * f2), est.flags)
            phase = self.phase
        if phase is Phase.APPROACH:
            travel = c.approach_speed * (t - self.t_phase)
            if fn > c.contact_threshold:
                if self._above == 0:
                    self._candidate = (t, x, np.array(p))
                self._above += 1
            else:
                self._above = 0
            if self._above >= c.contact_debounce:
                self.t_contact, self.x0, self.contact_point = self._candidate
                self.force.reset(self.contact_point)
                self.phase = phase = Phase.PRESS
                self.t_phase = self.t_contact
            elif travel > c.approach_max:
                self.abort(f"no contact within {c.approach_max * 1e3:.1f} mm of approach "
                           f"(estimated normal force stayed below {c.contact_threshold} N)")
                phase = self.phase
            else:
                s0, s1, s2 = self._p_start
                v = c.approach_speed
                tau, _ = self.pd.torque(q, est.v, (s0 + n0 * travel, s1 + n1 * travel, s2 + n2 * travel), (n0 * v, n1 * v, n2 * v))
                return tau
        if phase is Phase.PRESS:
            tp = t - self.t_contact
            if tp >= c.duration:
                self.phase = phase = Phase.RETRACT
                self._retract_from = None
            else:
                fd = self.profile(tp)
                v0, v1, v2 = est.v.tolist()
                rec = self.record
                rec.t.append(tp)
                rec.x.append(x)
                rec.v.append(n0 * v0 + n1 * v1 + n2 * v2)      # nᵀv̂
                rec.f.append(fn)
                rec.f_desired.append(fd)
                tau, _ = self.force.torque(q, est.f, est.v, fd)
                rec.q.extend(q.tolist())        # the joint log, 3 values a sample
                rec.tau.extend(tau.tolist())
                return tau
        if phase is Phase.RETRACT:
            if self._retract_from is None:
                self._retract_from = (t, p)
            t0, (a0, a1, a2) = self._retract_from
            r = c.retract_distance
            s0, s1, s2 = self._p_start
            b0, b1, b2 = s0 - n0 * r, s1 - n1 * r, s2 - n2 * r  # target: above the start point
            dist = math.sqrt((b0 - a0) ** 2 + (b1 - a1) ** 2 + (b2 - a2) ** 2)
            s = min(1.0, c.retract_speed * (t - t0) / dist) if dist > 1e-9 else 1.0
            if s >= 1.0 and math.sqrt((b0 - p[0]) ** 2 + (b1 - p[1]) ** 2 + (b2 - p[2]) ** 2) < 0.5e-3:
                self.phase = Phase.ABORTED if self._aborted else Phase.DONE
            tau, _ = self.pd.torque(q, est.v, (a0 + (b0 - a0) * s, a1 + (b1 - a1) * s, a2 + (b2 - a2) * s))
            return tau
        # DONE / ABORTED / IDLE: hold where we are
        tau, _ = self.pd.torque(q, est.v, p)
        return tau

    def _check_safety(self, x: float, fn: float, f_norm: float, flags: Flags) -> None:
        c = self.config
        if fn > self.max_force:
            self.max_force = fn
        if self.x0 is not None and x - self.x0 > self.max_indentation:
            self.max_indentation = x - self.x0
        if flags and flags & UNRELIABLE:
            self.abort(f"force estimate unreliable ({Flags(flags & UNRELIABLE).describe()})")
        elif fn > c.force_limit:
            self.abort(f"estimated normal force {fn:.3f} N exceeded the {c.force_limit} N limit")
        elif f_norm > OMNI_FORCE_LIMIT:
            self.abort(f"estimated force {f_norm:.3f} N exceeded the device's {OMNI_FORCE_LIMIT} N")
        elif self.x0 is not None and x - self.x0 > c.max_indentation:
            self.abort(f"indentation {(x - self.x0) * 1e3:.2f} mm exceeded the {c.max_indentation * 1e3:.1f} mm limit")
        elif self.x0 is not None and fn > 0.5 * c.force_limit and x - self.x0 < fn / c.max_stiffness:
            self.abort(f"surface stiffer than {c.max_stiffness / 1e3:.1f} N/mm ({fn:.2f} N at "
                       f"{max(x - self.x0, 0.0) * 1e3:.3f} mm indentation): not soft tissue (bone, instrument, fixture?)")

    def result(self) -> PalpationResult:
        return PalpationResult(
            ok=self.phase == Phase.DONE,
            phase=self.phase,
            abort_reason=self.abort_reason,
            x0=self.x0,
            t_contact=self.t_contact,
            record=self.record.arrays(),
            transient=self.config.transient,
            max_force=self.max_force,
            max_indentation=self.max_indentation,
            contact_point=self.contact_point,
            normal=self._n,
        )


def identify_palpation(result: PalpationResult, x0: str | float = "contact", force: np.ndarray | None = None,
                       signals: str = "estimated", model: RobotModel | None = None,
                       correlation_time: float | str | None = "auto") -> dict:
    """Identify the linear and cubic models (eqs 15–17) from a palpation record.

    The record's arrays go to :func:`estimation.identification.identify_press`,
    with the detected contact point and the transient to discard.

    Parameters
    ----------
    result : PalpationResult
        A completed palpation (``ok``).
    x0 : "contact" | "linear-fit" | "cubic-fit" | "fit" | float
        The contact point rule, shared by both models
        (:func:`estimation.identification.identify_press` says what each
        means).  ``"contact"`` (default) is the point the approach detected.
    force : (N,) array, optional
        Use this normal force instead of the estimate (e.g. the simulator's
        true force, for the paper's validation).
    signals : "estimated" | "zero-phase"
        ``"estimated"`` (default): the observer's causal v̂ and F̂_e as the
        loop saw them.  ``"zero-phase"``: v and F_e recomputed from the
        record's joint log by :func:`estimation.zero_phase.zero_phase_estimates`
        with ``model``, free of the observer's lag (docs/identification.md).
    model : RobotModel
        The observer's robot model; needed for ``signals="zero-phase"``.
    correlation_time : float, None or "auto"
        Residual correlation time for Newey–West standard errors, s.
        ``"auto"`` (default): twice the smoother's window for
        ``"zero-phase"`` (its residuals are correlated over about that
        long, docs/identification.md), None (white residuals) for ``"estimated"``.

    Returns
    -------
    dict with "linear" and "cubic" :class:`estimation.identification.IdentificationResult`.
    Raises IdentificationError when the data cannot identify them.
    """
    from estimation.identification import identify_press   # here: scipy.optimize is not for the control processes

    if not result.ok:
        raise IdentificationError(f"the palpation did not complete: {result.abort_reason}")
    r = result.record
    if signals == "zero-phase":
        if model is None:
            raise ConfigError("signals='zero-phase' needs the robot model (model=...)")
        from estimation.offline import JointLog
        from estimation.zero_phase import zero_phase_estimates

        est = zero_phase_estimates(JointLog(r["t"], r["q"], r["tau"]), model)
        zp = est.along(result.normal)
        t, x, v, f = zp["t"], zp["x"], zp["v"], zp["f"]
        if correlation_time == "auto":
            correlation_time = 2.0 * est.window
    elif signals == "estimated":
        t, x, v, f = r["t"], r["x"], r["v"], r["f"]
    else:
        raise ConfigError(f"signals must be 'estimated' or 'zero-phase', got {signals!r}")
    if correlation_time == "auto":
        correlation_time = None
    if force is not None:
        f = np.asarray(force, dtype=float)
    return identify_press(t, x, v, f, contact_x0=result.x0, discard=result.transient, x0=x0,
                          correlation_time=correlation_time)
