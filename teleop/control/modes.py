"""The slave's mode machine and control law, without Zenoh, threads or a clock of its own.

The slave process (teleop.nodes.slave) calls, every control period::

    tau = machine.step(now, t, q, est, q_master, rx, gaps, energy_in)

with ``now`` the receive clock (s, the clock of ``rx``), ``t`` the device's
sample time (s), q the measured joint positions (rad), ``est`` the observer's
estimate, ``q_master`` the newest accepted master joint positions (rad, or
None before the first), ``rx`` its receive time (s, −inf before the first)
``gaps`` the inbox's running count of lost master samples and ``energy_in``
the master port's energy-in carried by that sample (J, protocol v2; None:
none received).  Queries
arrive as :meth:`ModeMachine.identify` and :meth:`ModeMachine.rearm`.  Every
time is an argument, so the tests step the machine in lockstep with a fake
clock (tests/test_modes.py).

Modes::

    STARTING ──master stream established──▶ RESYNC ──ramp done──▶ TELEOP ──identify──▶ PALPATING
                                              ▲  ▲                                        │
                                              │  └───────────────finished─────────────────┘
                                        rearm, master live
                                              │
    any mode but STOPPED ──watchdog trips──▶ SAFE_HOLD (latched)

* STARTING — hold where the slave is until the watchdog has seen the
  master's stream healthy for ``arm_after`` (0.5 s), then RESYNC.
* TELEOP — track the mapped master position, p_d = offset + scale · p(q_m)
  (``mapping="cartesian"``) or p(q_m) (``"joint"``), with the tracking law
  τ = g(q) + Jᵀ clamp(K (p_d − p) − D v̂) (teleop.control.tracking), where
  p_d is first passed through the slave port's passivity controller
  (teleop.control.passivity.SlavePassivity: the commanded motion slowed
  when the delayed channel would create energy; ``passivity=False`` keeps
  the observer and turns the controller off).
* PALPATING — the palpation routine (teleop.control.palpation) at the
  current place; the master is not followed.  When it finishes, its result
  goes to ``on_palpation`` and the machine re-syncs.
* RESYNC — the setpoint ramps from where the slave was to the mapped master
  at ``resync_speed``, then TELEOP: no jump after start-up, a palpation or a
  re-arm.
* SAFE_HOLD — latched when the watchdog trips (the master silent for
  ``watchdog_timeout`` + confirmation, or more than ``max_gap`` samples
  lost): hold the position where it tripped.  A palpation under way is
  stopped and its request answered with the reason (``on_palpation_aborted``).
  Left only by :meth:`ModeMachine.rearm` with a live master, through RESYNC.
* STOPPED — the loop ended (:meth:`ModeMachine.stop`).

The clamps (normal force ≤ ``force_limit``, total ≤ 3.3 N) act on the
command in every mode but PALPATING, whose routine applies the same clamps
itself; they do not depend on the network or the estimate.  A non-finite
torque, whatever produced it, is replaced by gravity compensation g(q) and
reported (fault BAD_COMMAND).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from device.backends.base import OMNI_FORCE_LIMIT
from device.models.by_name import MODEL_NAMES, PARAMS_HELP
from device.models.interface import RobotModel
from device.settings import Settings, setting
from estimation.observers.interface import OBSERVERS, Estimate, Flags
from teleop.control.palpation import Palpation, PalpationConfig, PalpationResult
from teleop.control.passivity import PassivityConfig, SlavePassivity
from teleop.control.tracking import CartesianPD
from teleop.control.watchdog import TripKind, Watchdog
from teleop.transport.protocol import Fault, Mode  # the wire values STATUS carries: one definition

#: the fault each kind of watchdog trip raises
TRIP_FAULT = {TripKind.SILENT: Fault.MASTER_SILENT, TripKind.SAMPLES_LOST: Fault.SEQUENCE_GAP}
#: observer flags that raise the ESTIMATE fault
ESTIMATE_FAULTS = Flags.DIVERGED | Flags.NONFINITE_INPUT


@dataclass(frozen=True)
class SlaveConfig(Settings):
    """The slave's settings (SI inside; the command line's units in ``unit``).

    The ones with an option are ``palpate slave``'s (teleop.cli.slave);
    the others are fixed here, checked and documented the same way.
    """

    dt: float = setting(1e-3, "control period (from --rate)", unit="s", bounds=(0.0, None), open_low=True, cli_hidden=True)
    model: str = setting("rigid", "robot model of the slave", choices=MODEL_NAMES)
    observer: str = setting("fto", "force observer", choices=tuple(OBSERVERS))
    mapping: str = setting("cartesian", "master -> slave mapping: cartesian (offset + scale · p_master) or joint",
                           choices=("cartesian", "joint"))
    scale: float = setting(1.0, "motion scaling master -> slave (cartesian)", bounds=(0.0, None), open_low=True)
    offset: tuple[float, float, float] = setting((0.0, 0.0, 0.0), "offset of the mapped master position (cartesian)",
                                                 unit="m", metavar=("X", "Y", "Z"))
    stiffness: float = setting(300.0, "tracking stiffness K", unit="N/m", bounds=(0.0, None), cli_hidden=True)
    damping: float = setting(5.0, "tracking damping D", unit="N·s/m", bounds=(0.0, None), cli_hidden=True)
    normal: tuple[float, float, float] = setting((0.0, 0.0, -1.0), "tissue normal, into the tissue (the phantom's, "
                                                 "in simulation)", cli_hidden=True)
    force_limit: float = setting(1.5, "commanded force limit along the tissue normal", unit="N",
                                 bounds=(0.0, OMNI_FORCE_LIMIT), open_low=True)
    resync_speed: float = setting(0.02, "speed of the re-sync ramp", unit="m/s", bounds=(0.0, None), open_low=True,
                                  cli_hidden=True)
    watchdog_timeout: float = setting(0.014, "master silence that triggers safe-hold: the default 14 ms acts within 20 ms "
                                      "(+ 2 ms confirmation + up to two periods); over a network whose jitter spreads "
                                      "the samples by up to J ms, give at least 14 + 2 J (docs/network.md)", unit="ms",
                                      scale=1e-3, bounds=(1e-3, 0.5), cli="--watchdog-ms")
    passivity: bool = setting(True, "time-domain passivity control of the delayed channel (docs/passivity.md); "
                              "off: the energies are still observed and reported", cli="--passivity")
    max_gap: int = setting(20, "master samples lost at once that trigger safe-hold", bounds=(0, None), cli_hidden=True)
    status_period: float = setting(0.05, "period of the STATUS message", unit="s", bounds=(0.0, None), open_low=True,
                                   cli_hidden=True)
    params: str | None = setting(None, PARAMS_HELP, metavar="SET|FILE")
    library: str | None = setting(None, "tissue library JSON; none: the one shipped with palpate", metavar="FILE")
    palpation: PalpationConfig = field(default_factory=PalpationConfig)


def no_op(*_args, **_kwargs) -> None:
    """The default listener: ignore."""


class ModeMachine:
    """The slave's modes and control law (module docstring); one :meth:`step` per control period.

    Parameters
    ----------
    model : RobotModel
        The slave's model: p(q), J(q), g(q).
    config : SlaveConfig
    on_mode : callable(old: Mode, new: Mode, why: str, details: dict), optional
        Called on every mode change (the slave publishes it as a ``mode`` event).
    on_palpation : callable(token, label, result: PalpationResult, position (3,) m, t s), optional
        A palpation finished (completed or aborted by its own safety checks): identify it.
    on_palpation_aborted : callable(token, error: str), optional
        Safe-hold stopped a palpation: answer its request with ``error``.
    on_phase : callable(phase: str, details: dict), optional
        The running palpation entered ``phase``: "press" (details ``x0``, the contact point along n, m, and
        ``t_contact``, s, device time) or "retract" (``aborted``: the abort reason, None after a full press).
        The slave publishes them as ``palpation`` events (a live view's indentation is x − x0).

    Attributes
    ----------
    mode : Mode
    faults : Fault
    hold_point : three floats, m, or None — where SAFE_HOLD holds
    f_desired : float, N — F_d of the palpation's press (0 otherwise)
    stats : dict — watchdog_trips, safe_hold_reasons, bad_commands, force_clamped_cycles,
        aborted_palpations (by safe-hold)
    """

    def __init__(self, model: RobotModel, config: SlaveConfig, *, on_mode: Callable = no_op,
                 on_palpation: Callable = no_op, on_palpation_aborted: Callable = no_op,
                 on_phase: Callable = no_op) -> None:
        self.model, self.config = model, config
        self.on_mode, self.on_palpation, self.on_palpation_aborted = on_mode, on_palpation, on_palpation_aborted
        self.on_phase = on_phase
        n = np.asarray(config.normal, dtype=float)
        self.n = n / np.linalg.norm(n)
        self.law = CartesianPD(model, config.stiffness, config.damping, OMNI_FORCE_LIMIT,
                               normal=self.n, normal_limit=config.force_limit)
        self.pal_config = replace(config.palpation, normal=tuple(self.n.tolist()), force_limit=config.force_limit)
        self.watchdog = Watchdog(config.watchdog_timeout, config.max_gap)
        self.mode = Mode.STARTING
        self.faults = Fault.NONE
        self.routine: Palpation | None = None
        self.pending: tuple[Any, str | None] | None = None   # (token, label) of the identify request being served
        self.hold_point: tuple[float, float, float] | None = None
        self.resync_from: tuple[float, tuple[float, float, float]] | None = None
        self.f_desired = 0.0
        self.stats: dict = {"watchdog_trips": 0, "safe_hold_reasons": [], "bad_commands": 0,
                            "force_clamped_cycles": 0, "aborted_palpations": 0}
        cart = config.mapping != "joint"
        (self._o0, self._o1, self._o2), self._s = (config.offset if cart else (0.0, 0.0, 0.0)), (config.scale if cart else 1.0)
        self._cartesian = cart
        self.passivity = SlavePassivity(PassivityConfig(enabled=config.passivity), config.dt, self._s)
        self._followed = False   # this period's command came from the master (the slave port carried flow)

    # ------------------------------------------------------------ the cycle
    def step(self, now: float, t: float, q: np.ndarray, est: Estimate, q_master, rx: float, gaps: int,
             energy_in: float | None = None) -> np.ndarray:
        """One control period: the torque to apply, N·m (3,), always finite (module docstring for the arguments)."""
        if est.flags and est.flags & ESTIMATE_FAULTS:
            self.faults |= Fault.ESTIMATE
        if not self.watchdog.check(now, rx, gaps) and self.mode is not Mode.SAFE_HOLD and self.mode is not Mode.STOPPED:
            self.trip(q)
        if energy_in is not None:
            self.passivity.receive(energy_in)
        self._followed = False
        tau = self._law(now, t, q, est, q_master)
        if not self._followed:
            self.passivity.idle()
        if not math.isfinite(sum(tau.tolist())):
            self.faults |= Fault.BAD_COMMAND
            self.stats["bad_commands"] += 1
            tau = self.model.g(q)                                             # gravity compensation only
        return tau

    def _law(self, now: float, t: float, q: np.ndarray, est: Estimate, q_master) -> np.ndarray:
        mode = self.mode
        self.f_desired = 0.0
        if mode is Mode.STARTING:
            if q_master is not None and self.watchdog.armed:
                self.start_resync(now, q)
                mode = Mode.RESYNC
            else:                                   # hold until the master's stream is established
                return self.track(q, est, self.model.kinematics.fk_floats(q))
        if mode is Mode.SAFE_HOLD or mode is Mode.STOPPED:
            if self.hold_point is None:
                self.hold_point = self.model.kinematics.fk_floats(q)
            return self.track(q, est, self.hold_point)
        if mode is Mode.PALPATING:
            routine = self.routine
            before = routine.phase
            tau = routine.step(t, q, est)
            if routine.phase is not before and routine.phase.value in ("press", "retract"):
                self.on_phase(routine.phase.value, {"x0": routine.x0, "t_contact": routine.t_contact}
                              if routine.phase.value == "press" else {"aborted": routine.abort_reason})
            if routine.phase.value == "press" and routine.record.f_desired:
                self.f_desired = routine.record.f_desired[-1]
            if routine.finished:
                self._finish_palpation(t, q)
                self.start_resync(now, q)
            return tau
        target = self.target(q_master) if q_master is not None else self.model.kinematics.fk_floats(q)
        if mode is Mode.RESYNC:
            t0, (a0, a1, a2) = self.resync_from
            d0, d1, d2 = target[0] - a0, target[1] - a1, target[2] - a2
            dist = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            s = min(1.0, self.config.resync_speed * (now - t0) / dist) if dist > 1e-9 else 1.0
            if s >= 1.0:
                self.set_mode(Mode.TELEOP, "re-synced")
            return self.track(q, est, (a0 + d0 * s, a1 + d1 * s, a2 + d2 * s))   # p_d = p₀ + s (p_master − p₀)
        self._followed = True                      # TELEOP: p_d through the slave port's passivity controller
        return self.track(q, est, self.passivity.step(target, est.f.tolist()))

    @property
    def following(self) -> bool:
        """The last period's command followed the master (TELEOP): the loop through the channel was closed."""
        return self._followed

    def target(self, q_master) -> tuple[float, float, float]:
        """The slave's setpoint for master joint positions q_m (rad): offset + scale · p(q_m), or p(q_m), m."""
        p = self.model.kinematics.fk_floats(q_master)
        if not self._cartesian:
            return p
        s = self._s
        return (self._o0 + s * p[0], self._o1 + s * p[1], self._o2 + s * p[2])

    def track(self, q, est: Estimate, p_d) -> np.ndarray:
        """τ = g(q) + Jᵀ clamp(K (p_d − p) − D v̂), N·m (3,); p_d: three floats or (3,), m."""
        tau, _, clamped = self.law.step(q, est.v, p_d)
        if clamped:
            self.stats["force_clamped_cycles"] += 1
        return tau

    # ------------------------------------------------------------ transitions
    def set_mode(self, mode: Mode, why: str = "", **details) -> None:
        """Change mode and tell ``on_mode`` (with ``why`` and any ``details``)."""
        if mode != self.mode:
            old, self.mode = self.mode, mode
            self.on_mode(old, mode, why, details)

    def start_resync(self, now: float, q) -> None:
        """Ramp from where the slave is (p(q)) towards the master, from time ``now``."""
        self.resync_from = (now, self.model.kinematics.fk_floats(q))
        self.set_mode(Mode.RESYNC, "towards the master")

    def trip(self, q) -> None:
        """The watchdog tripped: stop a palpation, hold p(q), SAFE_HOLD with the reason."""
        wd = self.watchdog
        reason = wd.reason
        self.faults |= TRIP_FAULT.get(wd.kind, Fault.MASTER_SILENT)
        self.stats["watchdog_trips"] += 1
        if len(self.stats["safe_hold_reasons"]) < 100:   # bounded: every trip is counted and published anyway
            self.stats["safe_hold_reasons"].append(reason)
        self.hold_point = self.model.kinematics.fk_floats(q)
        if self.routine is not None:   # the palpation stops where it is; safe-hold holds there
            self.routine = None
            if self.pending is not None:
                self.stats["aborted_palpations"] += 1
                self.on_palpation_aborted(self.pending[0], f"safe-hold: {reason}")
        self.set_mode(Mode.SAFE_HOLD, reason, trip=wd.kind.value)

    def stop(self, why: str = "loop ended") -> None:
        """The loop ended: STOPPED (holds where it is if stepped again)."""
        self.set_mode(Mode.STOPPED, why)

    # ------------------------------------------------------------ requests
    def identify(self, t: float, q, token: Any = None, label: str | None = None) -> str | None:
        """Start a palpation here (TELEOP only, one at a time); None if started, else why not.

        ``token`` identifies the request (the slave's query) in the callbacks;
        the request counts as running until :meth:`answered`.
        """
        if self.mode is not Mode.TELEOP or self.pending is not None:
            return f"cannot identify now: mode {self.mode.name}" + (" (an identification is running)" if self.pending else "")
        self.pending = (token, label)
        self.routine = Palpation(self.model, self.config.dt, self.pal_config)
        self.routine.start(t, q)
        self.set_mode(Mode.PALPATING, f"identify {label or ''}".strip())
        return None

    def answered(self) -> None:
        """The identify request has had its reply: another may start."""
        self.pending = None

    def rearm(self, now: float, q, rx: float, gaps: int) -> tuple[bool, str]:
        """Leave SAFE_HOLD through RESYNC if the master is live (its newest sample received at ``rx``).

        Returns (ok, message); outside SAFE_HOLD there is nothing to do (ok).
        """
        if self.mode is not Mode.SAFE_HOLD:
            return True, f"not in safe-hold (mode {self.mode.name})"
        if not now - rx <= self.config.watchdog_timeout:
            return False, "the master is not publishing: cannot re-sync"
        self.watchdog.rearm(now, gaps)
        self.faults &= ~(Fault.MASTER_SILENT | Fault.SEQUENCE_GAP)
        self.start_resync(now, q)
        return True, "re-armed: re-syncing to the master"

    def _finish_palpation(self, t: float, q) -> None:
        routine, (token, label) = self.routine, self.pending
        self.routine = None
        result: PalpationResult = routine.result()
        position = result.contact_point if result.contact_point is not None else self.model.fk(q)
        self.on_palpation(token, label, result, position, t)
