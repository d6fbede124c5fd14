"""The master process: read the haptic device, publish its state, reflect the slave's force.

Every control period (1 kHz, absolute deadlines)::

    q, t   = device.read();  q̇̂ from a filtered difference
    est    = newest accepted ESTIMATE from the slave
    fade   = 1 while the estimate is fresh, → 0 linearly between ``fade_start``
             and ``fade_end`` of age (default 5 → 15 ms), 0 beyond
    F_m    = clamp(−k_f F̂_e · fade, 3.3 N)                  force on the operator's hand
    F_m    ← passivity controller (F_m − α v_m, then the clamp again; v_m = J_m q̇̂)
    τ_m    = g_m(q) + J_mᵀ F_m                               (τ_m = J_mᵀ(−k_f F̂_e), plus gravity)
    publish MASTER_STATE (q, q̇̂, F_m, energy), attachment: this master's source id (its Zenoh session id)

The master port's passivity observer books F_m · v_m every period and sends
its energy-in to the slave; the slave's energy-in comes back in each
ESTIMATE (teleop.control.passivity; docs/passivity.md).  ``--no-passivity``
keeps the books and turns the controller off.

F̂_e is the force the slave's tip exerts on the tissue, so −F̂_e pushes the
operator's hand back the way the tissue pushes the slave (for the identity
mapping; with a mapping scale s the reflected force is not rescaled).  The
clamp and the fade run in this process, independent of the network: a
killed, frozen or cut-off slave fades the force to zero within
``fade_end``.  Round trip and end-to-end latency are measured with the
master sample the slave echoes in each estimate.

With the simulated device, the operator's hand is a spring–damper
(device.backends.hand) whose goal the virtual operator publishes on
``operator/hand``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import zenoh

from device.backends.base import OMNI_FORCE_LIMIT, Device
from device.errors import ConfigError, DeviceError
from device.models.by_name import make_model
from device.settings import Settings, setting
from estimation.observers.differentiator import FilteredDifferentiator
from teleop.control.passivity import MasterPassivity, PassivityConfig
from teleop.control.tracking import clamp_force_floats, jacobian_transpose_torque
from teleop.nodes.process import LoopOptions, open_loop_device, serve, uses_standin
from teleop.transport import protocol as P
from teleop.transport.session import ZenohOptions, undeclare_all
from teleop.transport.timing import RateLoop, Samples, StageTimes

log = logging.getLogger("palpate.master")

#: estimates Zenoh keeps for the loop between two polls (it takes them every period; over a jittery link they
#: arrive in bunches)
ESTIMATE_RING = 64
#: where the slave's energy-in is in an ESTIMATE's values
ESTIMATE_ENERGY = P.ENERGY_AT[P.MsgType.ESTIMATE]
#: the report's cycle compute: a sum of the loop's stages (over the stage timer's newest cycles)
STAGE_SUMS = {"cycle_compute_us": ("poll", "control", "encode")}


@dataclass(frozen=True)
class MasterConfig(Settings):
    """Master parameters (SI)."""

    dt: float = setting(1e-3, "control period (set from --rate)", unit="s", bounds=(2e-4, 1e-2), cli_hidden=True)
    force_gain: float = setting(1.0, "k_f: reflected force per estimated force", bounds=(0.0, 5.0))
    fade: tuple[float, float] = setting((0.005, 0.015), "estimate age where the force fade starts and reaches zero",
                                        unit="ms", scale=1e-3, bounds=(0.0, 0.5), cli="--fade-ms", metavar=("START", "END"))
    force_limit: float = setting(OMNI_FORCE_LIMIT, "largest force reflected to the hand", unit="N",
                                 bounds=(0.0, OMNI_FORCE_LIMIT), open_low=True, cli_hidden=True)
    model: str = setting("rigid", "the master's dynamic model (gravity compensation)", choices=("rigid", "paper"),
                         cli_hidden=True)
    passivity: bool = setting(True, "time-domain passivity control of the delayed channel (docs/passivity.md); "
                              "off: the energies are still observed and reported", cli="--passivity")
    params: str | None = setting(None, "the master model's parameters π: a file from `palpate calibrate` on this "
                                 "device (default: the model's own; docs/hardware.md, 'Calibration')",
                                 metavar="SET|FILE")

    def __post_init__(self):
        super().__post_init__()
        if self.force_gain == 0.0 and self.passivity:
            raise ConfigError("--force-gain 0 reflects no force, so there is no loop through the network for passivity "
                              "control to keep stable, and the slave's controller would get no energy to move with: "
                              "give --no-passivity here and to the slave")
        if not self.fade[0] < self.fade[1]:
            raise ConfigError(f"--fade-ms: the fade must start before it ends, got {self.fade[0] * 1e3:g} "
                              f"and {self.fade[1] * 1e3:g} ms")

    @property
    def fade_start(self) -> float:
        """Estimate age where the fade begins, s."""
        return self.fade[0]

    @property
    def fade_end(self) -> float:
        """Estimate age beyond which no force is reflected, s."""
        return self.fade[1]


def fade_factor(age: float, start: float, end: float) -> float:
    """1 for a fresh estimate, linear to 0 between ``start`` and ``end`` seconds of age."""
    if age <= start:
        return 1.0
    if age >= end:
        return 0.0
    return (end - age) / (end - start)


class Master:
    def __init__(self, session: zenoh.Session, keys: P.Keys, device: Device, config: MasterConfig, hand=None) -> None:
        self.session, self.keys, self.device, self.config = session, keys, device, config
        self.hand = hand
        # a simulated arm (sim, or the Touch stand-in's) takes the simulator's parameter set by default
        simulated = device.backend == "sim" or getattr(device, "physics", None) is not None
        self.model = make_model(config.model, params=config.params, for_simulator=simulated)
        self.est_in = P.Inbox(P.MsgType.ESTIMATE, "slave estimate")
        self.status_in = P.Inbox(P.MsgType.STATUS, "slave status")
        self.hand_in = P.Inbox(P.MsgType.HAND, "operator hand")
        self.truth_in = P.Inbox(P.MsgType.TRUTH, "simulator truth")
        self.diff = FilteredDifferentiator(config.dt, 150.0)
        self.rtt = Samples()
        self.e2e = Samples()
        #: where each period goes (newest cycles): device read (with the simulator's physics), poll and decode of
        #: the streams, control (velocity, fade, clamp, g + Jᵀ F), device write, encode, publish, bookkeeping
        #: (latencies, statistics, scoring); the report's cycle compute is a sum of these (STAGE_SUMS)
        self.stages = StageTimes(("read", "poll", "control", "write", "encode", "publish", "bookkeeping"))
        self.refl_err = [0, 0.0]  # count and Σ |F_m − (−k_f F_true)|² (scoring, simulation): constant memory
        self.stats = {"cycles": 0, "fade_cycles": 0, "zero_force_cycles": 0, "clamped_cycles": 0, "max_reflected_N": 0.0}
        self._stop = threading.Event()
        self._warm = False   # warm_up() done
        self.source_id: str | None = None   # this master's source id on master/state (its Zenoh session id), once declared
        self._last_est_seq = None
        self._sources = []
        self._max_f2 = 0.0   # largest ‖F_m‖² reflected so far
        self.passivity = MasterPassivity(PassivityConfig(enabled=config.passivity), config.dt, config.force_gain)
        self._est_restarts = 0

    def declare(self):
        s, k = self.session, self.keys
        # ring channels, not callbacks: the samples wait in Zenoh's (Rust) queue and the loop takes them
        # each cycle, so no Python code runs on Zenoh's threads and no other thread of this process ever
        # holds the GIL the real-time loop needs (docs/performance.md, "Who ran instead")
        ring = zenoh.handlers.RingChannel
        self._sources = [
            (self.est_in, s.declare_subscriber(k.estimate, ring(ESTIMATE_RING))),
            (self.status_in, s.declare_subscriber(k.status, ring(4))),
            (self.truth_in, s.declare_subscriber(k.truth, ring(4))),
        ]
        if self.hand is not None:
            self.hand_in.subscribe(self._on_hand)
            self._sources.append((self.hand_in, s.declare_subscriber(k.hand, ring(4))))
        self._subs = [sub for _, sub in self._sources]
        # every sample carries this master's source id, its Zenoh session id (ASCII), as the sample's attachment:
        # the slave follows one master and refuses another's samples (docs/protocol.md, "Source id")
        self.source_id = str(s.zid())
        # best effort: a 1 kHz stream where only the newest sample matters; on a session with a UDP link beside the
        # TCP one (a lossy network, docs/network.md) Zenoh sends it over UDP, never retransmitted
        self.pub = P.Outbox(s.declare_publisher(k.master_state, congestion_control=zenoh.CongestionControl.DROP,
                                                reliability=zenoh.Reliability.BEST_EFFORT),
                            P.MsgType.MASTER_STATE, attachment=zenoh.ZBytes(self.source_id.encode("ascii")))
        self._token = s.liveliness().declare_token(k.alive("master"))

    def poll(self, every: int = 10) -> None:
        """Take the samples that arrived (in the loop): the slave's estimate every cycle, the slower streams
        (status, truth, the hand goal, which is applied here) every ``every``-th cycle."""
        self.est_in.poll(self._sources[0][1])
        if self.stats["cycles"] % every == 0:
            for inbox, sub in self._sources[1:]:
                inbox.poll(sub)

    def undeclare(self):
        undeclare_all(*getattr(self, "_subs", []), getattr(self, "_token", None))
        self._sources = []

    def _on_hand(self, msg: P.Message) -> None:
        """A new hand goal (called by the loop's poll): a goal the hand refuses is counted, never raised."""
        try:
            self.hand.set(msg.field("p_goal"), float(msg.field("stiffness")[0]), float(msg.field("damping")[0]),
                          bool(msg.field("grip")[0] > 0.5))
        except ConfigError as exc:
            self.stats["rejected_hand_goals"] = self.stats.get("rejected_hand_goals", 0) + 1
            log.warning("ignored a hand goal: %s", exc)

    def clamp(self, f) -> tuple[float, float, float]:
        """‖F‖ ≤ force_limit (three floats, N): the clamp again after the passivity controller (not counted)."""
        return clamp_force_floats(f, (0.0, 0.0, 0.0), math.inf, self.config.force_limit)[0]

    def reflected_force(self, now: float) -> tuple[tuple[float, float, float], P.Message | None]:
        """F_m = clamp(−k_f F̂_e · fade(age), force_limit), three floats (N), and the estimate it came from
        (before the passivity controller)."""
        c = self.config
        est, rx = self.est_in.latest()
        if est is None:
            self.stats["zero_force_cycles"] += 1
            return (0.0, 0.0, 0.0), None
        a = fade_factor(now - rx, c.fade_start, c.fade_end)
        if a < 1.0:
            self.stats["fade_cycles"] += 1
            if a == 0.0:
                self.stats["zero_force_cycles"] += 1
        e0, e1, e2 = est.values[0:3].tolist()                 # F̂_e, the ESTIMATE's first field
        s = -c.force_gain * a
        f = (s * e0, s * e1, s * e2)                           # −k_f F̂_e · fade
        f, clamped = clamp_force_floats(f, (0.0, 0.0, 0.0), math.inf, c.force_limit)   # ‖F_m‖ ≤ limit
        if clamped:
            self.stats["clamped_cycles"] += 1
        return f, est

    def passivated_force(self, q: np.ndarray, qd: np.ndarray, f, est: P.Message | None, dt: float | None = None):
        """The force to apply (N, after the passivity controller and the clamp) and J_m(q) (rows), from F_m and
        the estimate it came from (its energy-in and whether the slave follows); ``dt``: the time it acts, s."""
        _, J = self.model.kinematics.fk_and_J_floats(q)
        (j00, j01, j02), (j10, j11, j12), (j20, j21, j22) = J
        w0, w1, w2 = qd.tolist()
        v = (j00 * w0 + j01 * w1 + j02 * w2, j10 * w0 + j11 * w1 + j12 * w2, j20 * w0 + j21 * w1 + j22 * w2)  # v_m = J q̇
        closed = False
        if est is not None:
            restarts = self.est_in.stats.restarts
            if restarts != self._est_restarts:            # a restarted slave: its energy counts from zero
                self._est_restarts = restarts
                self.passivity.new_remote()
            self.passivity.receive(float(est.values[ESTIMATE_ENERGY]))       # the slave's E_in
            closed = bool(est.flags & P.SLAVE_FOLLOWS)     # the slave follows: the loop through the network is closed
        return self.passivity.step(f, v, self.clamp, closed, dt), J

    def torque(self, q: np.ndarray, f, J) -> np.ndarray:
        """τ_m = g_m(q) + J_m(q)ᵀ F_m, N·m (3,), on floats (teleop.control.tracking); ``J``: J_m(q) as rows."""
        return jacobian_transpose_torque(J, f, self.model.g(q).tolist())

    def warm_up(self) -> None:
        """Run every code path of the cycle once (lazy imports, first calls) and freeze the garbage collector's
        objects: before the first deadline, and before the loop thread takes its real-time priority (``serve``
        calls it first), so that this work does not hold up another real-time loop on the same CPU.
        :meth:`run` calls it if nobody has."""
        import gc

        st = self.device.read()
        self.torque(st.q, *self.passivated_force(st.q, np.zeros(3), *self.reflected_force(time.monotonic())))
        self.diff.update(st.q)
        self.diff.reset(st.q)
        self.pub.seq = 0
        gc.collect()
        gc.freeze()   # everything allocated so far is permanent: collections in the loop stay short
        self._warm = True

    def run(self, duration: float | None = None) -> None:
        c = self.config
        if not self._warm:
            self.warm_up()
        loop = RateLoop(c.dt)
        t_end = None if duration is None else time.monotonic() + duration
        t_prev = time.monotonic()
        stages = self.stages
        perf = time.perf_counter
        while not self._stop.is_set() and (t_end is None or time.monotonic() < t_end):
            loop.wait()
            m0 = perf()
            try:
                st = self.device.read()
            except DeviceError as exc:
                log.error("device fault: %s", exc)
                break
            m1 = perf()
            self.poll()
            m2 = perf()
            qd = self.diff.update(st.q)
            now = time.monotonic()
            f, est = self.reflected_force(now)
            # booked over the time since the last cycle (more than a period after a late one; at most 50 ms)
            f, J = self.passivated_force(st.q, qd, f, est, min(max(now - t_prev, c.dt), 0.05))
            t_prev = now
            tau = self.torque(st.q, f, J)
            m3 = perf()
            try:
                self.device.write(tau)
            except DeviceError as exc:
                log.error("device fault: %s", exc)
                break
            t_apply = time.monotonic()
            m4 = perf()
            data, _, _ = self.pub.prepare([*st.q.tolist(), *qd.tolist(), *f, *self.passivity.energies()])
            m5 = perf()
            self.pub.put(data)
            m6 = perf()
            if est is not None and est.seq != self._last_est_seq:
                self._last_est_seq = est.seq
                echo_t = float(est.field("echo_t")[0])
                if echo_t > 0:
                    self.e2e.add(t_apply - echo_t)     # master publish -> reflected force applied
                    _, rx = self.est_in.latest()
                    self.rtt.add(rx - echo_t)          # master publish -> estimate arrival
            f0, f1, f2 = f
            norm2 = f0 * f0 + f1 * f1 + f2 * f2
            if norm2 > self._max_f2:
                self._max_f2 = norm2
                self.stats["max_reflected_N"] = math.sqrt(norm2)
            truth, rx_t = self.truth_in.latest()
            if truth is not None and now - rx_t < 0.02:   # truth comes at 100 Hz, polled every 10 cycles
                t0, t1, t2 = truth.values[0:3].tolist()    # the true force on the tissue, f_true
                if t0 * t0 + t1 * t1 + t2 * t2 > 0.05**2:
                    k = c.force_gain                       # error of F_m against −k_f F_true
                    e0, e1, e2 = f0 + k * t0, f1 + k * t1, f2 + k * t2
                    self.refl_err[0] += 1
                    self.refl_err[1] += e0 * e0 + e1 * e1 + e2 * e2
            self.stats["cycles"] += 1
            stages.add(m0, m1, m2, m3, m4, m5, m6, perf())
        self.stats.update(loop.summary())

    def stop(self) -> None:
        self._stop.set()

    def report(self) -> dict:
        n_err, sq_err = self.refl_err
        stages = self.stages.summary(sums=STAGE_SUMS)
        return {
            "role": "master",
            "source_id": self.source_id,
            **self.stats,
            "sent": {"state": self.pub.sent},
            "estimate_inbox": asdict(self.est_in.stats),
            "hand_inbox": asdict(self.hand_in.stats),
            "round_trip_us": self.rtt.summary(),
            "publish_to_applied_us": self.e2e.summary(),
            "cycle_compute_us": stages.pop("cycle_compute_us"),
            "stages_us": stages,
            "reflected_vs_true_force_rms_N": None if n_err == 0 else float(np.sqrt(sq_err / n_err)),
            "reflected_vs_true_samples": n_err,
            "passivity": {"controller": self.config.passivity, **self.passivity.summary()},
        }


@dataclass(frozen=True)
class MasterProcess(Settings):
    """Everything ``palpate master`` runs with: the master's settings and the process's options."""

    master: MasterConfig = field(default_factory=MasterConfig)
    loop: LoopOptions = field(default_factory=LoopOptions)
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    session: str = "default"


def main(config: MasterProcess) -> int:
    """Run the master until SIGINT/SIGTERM or ``config.loop.duration`` (s); returns an exit status."""
    from device.backends.hand import HandImpedance
    from device.backends.registry import open_device
    from device.backends.sim import SimConfig
    from device.tissue.phantoms import SURFACE_POINT

    master, loop = config.master, config.loop
    keys = P.Keys(config.session)
    hand = None
    if loop.device == "sim":
        start = np.array(SURFACE_POINT) + np.array([0.0, 0.0, 0.02])
        hand = HandImpedance(goal=start)
        q0 = make_model(master.model).kinematics.ik(start)
        device = open_device("sim", SimConfig(dt=master.dt, mode="realtime", seed=loop.seed + 1, q0=tuple(q0)),
                             environments=[hand])
    elif uses_standin(loop):
        # a Touch on palpate's stand-in libHD, nobody's hand on it: the simulated Omni in free space
        from device.backends.sim import SimulatedOmni
        from device.backends.touch.standin import StandinPhysics

        q0 = tuple(make_model(master.model).kinematics.ik(np.array(SURFACE_POINT) + np.array([0.0, 0.0, 0.02])))
        physics = StandinPhysics(SimulatedOmni(SimConfig(dt=1e-3, seed=loop.seed + 1, q0=q0)))
        device = open_loop_device(loop, master.dt, physics=physics)
    else:
        device = open_loop_device(loop, master.dt)
    serve(config.zenoh, lambda session: Master(session, keys, device, master, hand=hand), device, loop.duration,
          loop.stats, loop.realtime, loop.cpus)
    return 0
