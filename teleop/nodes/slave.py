"""The slave process: the Zenoh wiring around the slave's mode machine.

Every control period (1 kHz by default, absolute deadlines)::

    q, t   = device.read()
    est    = observer.update(q, τ_applied(previous cycle))       FTO on positions and torques only
    master = newest accepted MASTER_STATE (taken from Zenoh's ring, decoded here)
    τ      = machine.step(now, t, q, est, q_master, rx, gaps)     teleop.control.modes
    device.write(τ) → τ_applied
    publish SLAVE_STATE (q, τ_applied, F_d), ESTIMATE (F̂_e, v̂, τ̂_e, q̂̇, echo of the master sample used,
                                                       the slave port's energies)

The modes (STARTING, TELEOP, PALPATING, RESYNC, SAFE_HOLD, STOPPED), the
tracking law, the clamps and the watchdog live in
:class:`teleop.control.modes.ModeMachine`, which has no Zenoh and no clock
of its own; this module declares the subscriber, publishers and queryables
(identify, zones, rearm, scene), turns queries into the machine's requests
and its transitions into ``slave/events``, hands finished palpations to the
zone worker process (a thread waits on it, off the loop), publishes STATUS
and keeps the statistics.

One master per session: the master-state inbox runs in single-source mode
(teleop.transport.protocol.Inbox) on the source id each MASTER_STATE sample
carries as its attachment.  The first master heard is followed; another
publisher's samples are refused before they reach the law or the watchdog,
counted, and raised as ``fault`` events (at most one a second per source;
STATUS fault FOREIGN_MASTER while they keep coming).  Only a re-arm in
SAFE_HOLD (or STARTING) while the followed master has been silent longer
than the watchdog timeout switches to another one that is streaming; the
reply and a ``master_source`` event say so.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import queue
import threading
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import zenoh

from device.backends.base import Device
from device.errors import DeviceError, PalpateError
from device.models.by_name import describe, make_model
from device.settings import Settings, setting
from estimation.observers.interface import make_observer
from teleop.control.modes import ESTIMATE_FAULTS, Fault, Mode, ModeMachine, SlaveConfig  # noqa: F401 (re-exported)
from teleop.nodes.process import LoopOptions, open_loop_device, serve, uses_standin
from teleop.nodes.zone_worker import ZoneWorker
from teleop.transport import protocol as P
from teleop.transport.query import QueryService, answer, error_doc, reply_doc
from teleop.transport.session import ZenohOptions, undeclare_all
from teleop.transport.timing import SERVICE_PRIORITY, RateLoop, Samples, StageTimes, realtime_thread

log = logging.getLogger("palpate.slave")

#: where the master's energy-in is in a MASTER_STATE's values
MASTER_ENERGY = P.ENERGY_AT[P.MsgType.MASTER_STATE]
#: master samples Zenoh keeps for the loop (64 ms at 1 kHz; the watchdog trips on far less silence)
MASTER_RING = 64
#: mode changes kept for the report (the newest; all are counted and published as events)
MODE_HISTORY = 200
#: the simulator's truth is published (and scored) every this many cycles (100 Hz at 1 kHz)
TRUTH_DECIMATION = 10
#: s: STATUS keeps fault FOREIGN_MASTER this long after the newest refused master sample
FOREIGN_HOLD = 1.0
#: the report's timings that are sums of the loop's stages (over the stage timer's newest cycles)
STAGE_SUMS = {"cycle_compute_us": ("observer", "control", "encode"), "publish_us": ("publish",)}


@dataclass(frozen=True)
class SlaveProcess(Settings):
    """Everything ``palpate slave`` runs with: the slave's settings and the process's options.

    ``phantom`` is the only option of its own (the simulated tissue); the
    others are the shared ones (teleop.nodes.process.LoopOptions, Zenoh).
    """

    phantom: str = setting("three-zones", "simulated phantom (sim and can-emulated devices only)",
                           metavar="NAME")
    slave: SlaveConfig = field(default_factory=SlaveConfig)
    loop: LoopOptions = field(default_factory=LoopOptions)
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    session: str = "default"


class ContactOscillation:
    """How much the slave's tip oscillates while teleoperated in contact: the measured tip position along the
    tissue normal, high-passed (2nd-order Butterworth at ``cutoff``, which takes out the operator's slow
    motion, a ramp included), sampled every ``every`` cycles.

    This is the stability figure of a delayed session (docs/passivity.md): a stable one follows the operator's
    slow motion, an unstable one shakes at a few hertz, bouncing on the tissue.  Contact is the estimate's
    normal force above ``threshold`` (no ground truth), held ``hold`` s after it last was (a bounce off the
    surface still counts).  The first ``settle`` s of each contact are skipped (the filter's start).
    """

    def __init__(self, dt: float, every: int = 10, cutoff: float = 1.5, threshold: float = 0.1, settle: float = 0.3,
                 hold: float = 0.5):
        from scipy.signal import butter

        self.every, self.threshold = every, threshold
        (b0, b1, b2, _, a1, a2), = butter(2, cutoff, "highpass", fs=1.0 / (every * dt), output="sos")
        self._coef = (float(b0), float(b1), float(b2), float(a1), float(a2))
        self.settle = int(settle / (every * dt))
        self.hold = int(hold / (every * dt))
        self.since = self.hold + 1                   # samples since the force was last above the threshold
        self.run = 0
        self._z = (0.0, 0.0)
        self._x0 = 0.0
        self.n = 0
        self.sum_sq = 0.0
        self.peak = 0.0

    def add(self, x_n: float, teleop: bool, pressing: bool) -> None:
        """One sample: the tip's position along the normal (m), whether the slave follows the master, and whether
        the estimated normal force is above the threshold."""
        self.since = 0 if pressing else self.since + 1
        if not teleop or self.since > self.hold:
            self.run = 0
            return
        if self.run == 0:                            # a new contact: the filter starts at rest at this position
            self._z, self._x0 = (0.0, 0.0), x_n
        b0, b1, b2, a1, a2 = self._coef
        x = x_n - self._x0
        z1, z2 = self._z
        y = b0 * x + z1                              # direct form II transposed
        self._z = (b1 * x - a1 * y + z2, b2 * x - a2 * y)
        self.run += 1
        if self.run > self.settle:
            self.n += 1
            self.sum_sq += y * y
            if abs(y) > self.peak:
                self.peak = abs(y)

    def summary(self) -> dict:
        return {"samples": self.n, "rms_m": math.sqrt(self.sum_sq / self.n) if self.n else None,
                "peak_m": self.peak if self.n else None}


class Slave:
    """The slave's loop and its Zenoh interface (module docstring).

    ``session`` may be None (no declarations: the bench and in-process tests
    set the publishers and the master source themselves).
    """

    def __init__(self, session: zenoh.Session | None, keys: P.Keys, device: Device, config: SlaveConfig,
                 sim=None, scene: dict | None = None) -> None:
        self.session, self.keys, self.device, self.config = session, keys, device, config
        self.sim = sim                      # the simulator, for TRUTH only (scoring); never read by the control law
        self.scene = scene
        self.model = make_model(config.model, params=config.params, for_simulator=sim is not None)
        log.info("%s, observer %s, dt = %.3f ms", describe(self.model), config.observer, config.dt * 1e3)
        self.observer = make_observer(config.observer, self.model, config.dt)
        self.machine = ModeMachine(self.model, config, on_mode=self._on_mode, on_palpation=self._identify_in_worker,
                                   on_palpation_aborted=lambda query, error: self.results.put(
                                       (query, error_doc(error, stopped_by="safe-hold"))),
                                   on_phase=lambda phase, details: self.event("palpation", phase=phase, **details))
        self.n = self.machine.n
        self.zones = ZoneWorker(config.library)   # identification and classification, in a child process
        #: the registry's entries as compact JSON (a parsed entry took ~5× the memory: ~24 kB a zone)
        self.zone_json: list[bytes] = []
        # one master per session: samples carry their source id (the attachment); without a session (the bench,
        # in-process tests feeding bare samples) the inbox takes every well-formed sample as before
        self.master_in = P.Inbox(P.MsgType.MASTER_STATE, "master state", single_source=session is not None,
                                 sender="master")
        self.master_in.on_foreign(self._on_foreign_master)
        self.master_in.on_source(self._on_master_source)
        self.master_source = None    # the master-state subscriber; polled (and decoded) by the loop each cycle
        self.requests: queue.Queue = queue.Queue()
        self.results: queue.Queue = queue.Queue()
        self.stats = {"cycles": 0, "identifications": 0, "failed_identifications": 0, "mode_changes": 0}
        self.mode_changes: collections.deque = collections.deque(maxlen=MODE_HISTORY)   # the newest ones, for the report
        #: where each period goes (newest cycles): device read (with the simulator's physics), observer, control
        #: (queries, master poll and decode, mode machine, law), device write, encode, publish (the zenoh put of
        #: the two stream messages), bookkeeping (statistics, truth for scoring, replies, status); the report's
        #: cycle compute and publish times are sums of these (STAGE_SUMS), not timed a second time
        self.stages = StageTimes(("read", "observer", "control", "write", "encode", "publish", "bookkeeping"))
        #: cycle compute (observer, control, encode) by mode, over the whole run
        self.compute_by_mode = {m: Samples(20_000) for m in Mode}
        self.master_in.decode_timer = Samples()
        self.truth_err = [0, 0.0]  # count and Σ ((F̂_e − F_true)·n)², scoring only
        self.master_used: P.Message | None = None   # the master sample the last cycle's law used
        self.oscillation = ContactOscillation(config.dt)
        self._master_restarts = self._master_changes = 0
        self._stop = threading.Event()
        self._warm = False   # warm_up() done

    # the machine's state, read by the loop, the bench and the tests
    @property
    def mode(self) -> Mode:
        return self.machine.mode

    @property
    def faults(self) -> Fault:
        return self.machine.faults

    @property
    def watchdog(self):
        return self.machine.watchdog

    @property
    def f_desired(self) -> float:
        return self.machine.f_desired

    # ---------------------------------------------------------------- zenoh interface
    def declare(self):
        s, k = self.session, self.keys
        # a ring channel, not a callback: the samples wait in Zenoh's queue and the loop takes them, so no
        # Python thread competes with the loop for the GIL; a stall longer than the ring drops the oldest
        # samples, which the inbox counts as lost (sequence gaps)
        self.master_source = s.declare_subscriber(k.master_state, zenoh.handlers.RingChannel(MASTER_RING))
        self._subs = [self.master_source]
        # the 1 kHz streams best effort (only the newest sample matters; over a session's UDP link, beside the TCP
        # one, Zenoh sends them there, never retransmitted: docs/network.md); status, events and replies reliable
        stream = {"congestion_control": zenoh.CongestionControl.DROP, "reliability": zenoh.Reliability.BEST_EFFORT}
        self.pub_state = P.Outbox(s.declare_publisher(k.slave_state, **stream), P.MsgType.SLAVE_STATE)
        self.pub_est = P.Outbox(s.declare_publisher(k.estimate, **stream), P.MsgType.ESTIMATE)
        self.pub_status = P.Outbox(s.declare_publisher(k.status), P.MsgType.STATUS)
        self.pub_events = s.declare_publisher(k.events)
        self.pub_truth = P.Outbox(s.declare_publisher(k.truth, **stream), P.MsgType.TRUTH) if self.sim else None
        # queries are served by a thread of ours below the loop's priority, not by callbacks on Zenoh's threads
        self.queries = QueryService(s, name="slave-queries")
        self.queries.declare(k.identify, self._on_identify)
        self.queries.declare(k.zones, self._on_zones)
        self.queries.declare(k.rearm, self._on_rearm)
        if self.scene is not None:
            self.queries.declare(k.scene, self._on_scene)
        self.queries.start()
        self._token = s.liveliness().declare_token(k.alive("slave"))

    def announce(self) -> None:
        """A config event: what an offline re-run needs to reproduce this slave's estimates."""
        self.event("config", dt=self.config.dt, model=self.model.name, model_param_set=self.model.param_set,
                   model_params=self.model.params.tolist(),
                   observer=self.observer.name, observer_params=self.observer.params(), normal=self.n.tolist(),
                   force_limit=self.config.force_limit, library=self.zones.library_path)

    def undeclare(self):
        """Undeclare the Zenoh entities and stop the zone worker process."""
        if getattr(self, "queries", None) is not None:
            self.queries.close()
        undeclare_all(*getattr(self, "_subs", []), getattr(self, "_token", None))
        self.zones.close()

    # queries that touch the mode machine are queued for the loop; the others are answered here
    def _on_identify(self, query) -> None:
        params = dict(query.parameters) if query.parameters else {}
        self.requests.put(("identify", query, params))

    def _on_rearm(self, query) -> None:
        self.requests.put(("rearm", query, {}))

    def _on_zones(self, query) -> None:
        params = dict(query.parameters) if query.parameters else {}
        try:
            doc = self.zones.compare(params["a"], params["b"]) if "a" in params and "b" in params else self.zone_listing()
        except (KeyError, PalpateError, ValueError) as exc:
            answer(query, error_doc(str(exc)), error=True)
            return
        answer(query, doc)

    def _on_scene(self, query) -> None:
        answer(query, self.scene)

    def event(self, kind: str, **payload) -> None:
        """Publish a ``slave/events`` document of type ``kind``."""
        try:
            self.pub_events.put(json.dumps(reply_doc(type=kind, t=P.now(), **payload)).encode())
        except Exception as exc:  # events are for observers; never break the loop
            log.warning("could not publish an event: %s", exc)

    def _on_mode(self, old: Mode, new: Mode, why: str, details: dict) -> None:
        """The machine changed mode: log it, count it, publish the ``mode`` event."""
        log.info("mode %s -> %s %s", old.name, new.name, f"({why})" if why else "")
        self.stats["mode_changes"] += 1
        self.mode_changes.append({"t": P.now(), "from": old.name, "to": new.name, "why": why})
        if new is Mode.SAFE_HOLD:
            # the silence on this slave's clock (valid across hosts), and the last master sample's sender time (the
            # master's clock: comparable with master times only; docs/network.md, "Timing across hosts")
            last = self.master_used
            _, rx = self.master_in.latest()
            details = {**details, "silence_s": time.monotonic() - rx if math.isfinite(rx) else None,
                       "last_master_sample_t": None if last is None else last.t}
        self.event("mode", mode=new.name, why=why, **details)

    def _on_foreign_master(self, refused: str | None, followed: str | None, reason: str, count: int) -> None:
        """The inbox refused master samples for their source (at most once a second per source): a fault event."""
        self.machine.faults |= Fault.FOREIGN_MASTER
        who = f"master {refused}" if refused is not None else "a publisher with no source id"
        self.event("fault", fault=Fault.FOREIGN_MASTER.name, reason=reason, refused_source=refused,
                   followed_source=followed, foreign_samples=count,
                   error=f"refused master states from {who} ({reason}); following master {followed}")

    def _on_master_source(self, old: str | None, new: str) -> None:
        """The followed master changed (its first sample, or a switch at a re-arm): a ``master_source`` event."""
        log.info("following master %s%s", new, "" if old is None else f" (was {old})")
        self.event("master_source", old=old, new=new, why="first sample" if old is None else "re-arm")

    # ---------------------------------------------------------------- loop
    def handle_requests(self, t: float, q: np.ndarray) -> None:
        """Serve the queued identify and rearm queries (in the loop, between two cycles)."""
        while True:
            try:
                kind, query, params = self.requests.get_nowait()
            except queue.Empty:
                return
            if kind == "rearm":
                now = time.monotonic()
                switched = None
                if self.machine.mode in (Mode.SAFE_HOLD, Mode.STARTING):
                    # the followed master silent beyond the watchdog timeout and another one streaming: follow
                    # that one from its newest sample (a restarted master has a new session id)
                    switched = self.master_in.switch_source(now, self.config.watchdog_timeout)
                _, rx = self.master_in.latest()
                ok, message = self.machine.rearm(now, q, rx, self.master_in.stats.gaps)
                extra = {}
                if switched is not None:
                    self.machine.faults &= ~Fault.FOREIGN_MASTER
                    message = f"{message}; master source changed from {switched[0]} to {switched[1]}"
                    extra = {"master_source": {"old": switched[0], "new": switched[1]}}
                answer(query, reply_doc(ok=True, message=message, **extra) if ok
                       else error_doc(message, message=message, **extra))
            elif kind == "identify":
                refusal = self.machine.identify(t, q, query, params.get("label"))
                if refusal is not None:
                    answer(query, error_doc(refusal))

    def cycle(self, st, est) -> np.ndarray:
        """Take the master samples that arrived and step the mode machine; returns τ (not yet applied)."""
        now = time.monotonic()
        if self.master_source is not None:
            self.master_in.poll(self.master_source)
        msg, rx = self.master_in.latest()
        self.master_used = msg
        if msg is None:
            return self.machine.step(now, st.t, st.q, est, None, rx, self.master_in.stats.gaps)
        stats = self.master_in.stats
        if stats.restarts != self._master_restarts or stats.source_changes != self._master_changes:
            # a restarted master, or another one followed after a re-arm: its energy counts from zero
            self._master_restarts, self._master_changes = stats.restarts, stats.source_changes
            self.machine.passivity.new_remote()
        return self.machine.step(now, st.t, st.q, est, msg.values[:3], rx, stats.gaps,
                                 float(msg.values[MASTER_ENERGY]))   # the master's E_in

    @property
    def zone_entries(self) -> list[dict]:
        """Every zone identified so far (parsed from their JSON)."""
        return [json.loads(z) for z in self.zone_json]

    def zone_listing(self) -> bytes:
        """The zones query's reply, JSON: every zone identified so far (joined from the kept JSON, not re-encoded)."""
        head = json.dumps(reply_doc(library=self.zones.library_path)).encode()[:-1]   # the object without its "}"
        return head + b', "zones": [' + b",".join(self.zone_json) + b"]}"

    def _identify_in_worker(self, query, label, result, position, t: float) -> None:
        """Hand a finished palpation to the zone worker process (identification is off the loop and its GIL).

        A thread waits for the answer (blocked on the pipe, without the GIL),
        publishes the event and queues the reply for :meth:`deliver_results`.
        """

        def work():
            realtime_thread(SERVICE_PRIORITY, "identification waiter")   # never preempted while holding the GIL
            try:
                reply, data, event = self.zones.identify(result, label, position, t)
            except PalpateError as exc:   # the worker process died
                log.error("identification failed: %s", exc)
                reply = error_doc(str(exc), palpation=result.summary())
                data, event = json.dumps(reply).encode(), None
            if reply["ok"]:
                self.zone_json.append(json.dumps(reply["zone"], separators=(",", ":")).encode())
                self.stats["identifications"] += 1
            else:
                self.stats["failed_identifications"] += 1
            if event is not None:
                try:
                    self.pub_events.put(event)
                except Exception as exc:  # events are for observers; never break the identification
                    log.warning("could not publish an event: %s", exc)
            self.results.put((query, data))

        threading.Thread(target=work, name="identify", daemon=True).start()

    def deliver_results(self) -> None:
        """Send the identify replies that are ready (identification done, or a palpation stopped by safe-hold)."""
        while True:
            try:
                query, reply = self.results.get_nowait()
            except queue.Empty:
                return
            try:
                answer(query, reply)
            except Exception as exc:  # the asker may have gone
                log.warning("could not reply to identify: %s", exc)
            self.machine.answered()

    def warm_up(self) -> None:
        """Run the cycle's code paths once (lazy imports, first calls, the model's parameters), announce the
        configuration and freeze the garbage collector's objects: before the first deadline, and before the
        loop thread takes its real-time priority (``serve`` calls it first), so that this work (tens of ms)
        does not hold up another real-time loop on the same CPU.  :meth:`run` calls it if nobody has."""
        import gc

        st = self.device.read()
        est = self.observer.update(st.q, np.zeros(3), st.t)
        self.machine.track(st.q, est, self.model.kinematics.fk_floats(st.q))
        self.observer.reset()
        self.announce()
        gc.collect()
        gc.freeze()   # everything allocated so far is permanent: collections in the loop stay short
        self._warm = True

    def run(self, duration: float | None = None) -> None:
        c = self.config
        if not self._warm:
            self.warm_up()
        if self.master_source is not None:
            # master samples that came while this process started (the ring keeps the newest 64) are stale: taken
            # now, they would only count as lost the ones the ring had already dropped
            while self.master_source.try_recv() is not None:
                pass
        loop = RateLoop(c.dt)
        tau_prev = np.zeros(3)
        next_status = 0.0
        t_end = None if duration is None else time.monotonic() + duration
        last_echo = (0, 0.0)
        machine = self.machine
        stages = self.stages
        perf = time.perf_counter
        while not self._stop.is_set() and (t_end is None or time.monotonic() < t_end):
            loop.wait()
            m0 = perf()
            try:
                st = self.device.read()
            except DeviceError as exc:
                machine.faults |= Fault.DEVICE
                self.event("fault", error=str(exc))
                log.error("device fault: %s", exc)
                break
            m1 = perf()
            est = self.observer.update(st.q, tau_prev, st.t)
            m2 = perf()
            if not self.requests.empty():
                self.handle_requests(st.t, st.q)
            tau = self.cycle(st, est)          # takes and decodes the master samples that arrived; always finite
            msg = self.master_used
            if msg is not None:
                last_echo = (msg.seq, msg.t)
            m3 = perf()
            try:
                tau_prev = self.device.write(tau)
            except DeviceError as exc:
                machine.faults |= Fault.DEVICE
                log.error("device fault: %s", exc)
                break
            m4 = perf()
            zeta = est.zeta.tolist() if est.zeta is not None else [0.0, 0.0, 0.0]
            data_state, _, _ = self.pub_state.prepare([*st.q.tolist(), *tau_prev.tolist(), machine.f_desired])
            data_est, _, _ = self.pub_est.prepare([*est.f.tolist(), *est.v.tolist(), *est.tau_e.tolist(), *est.qd.tolist(),
                                                   last_echo[0], last_echo[1], *est.q.tolist(), *zeta,
                                                   *machine.passivity.energies()],
                                                  flags=(int(est.flags) & 0x7FFF)
                                                  | (P.SLAVE_FOLLOWS if machine.following else 0))
            m5 = perf()
            self.pub_state.put(data_state)
            self.pub_est.put(data_est)
            m6 = perf()
            # FTO, control (with the decode, also timed alone in the inbox), encode: STAGE_SUMS["cycle_compute_us"]
            self.compute_by_mode[machine.mode].add((m3 - m1) + (m5 - m4))
            if self.stats["cycles"] % self.oscillation.every == 0:
                f0, f1, f2 = est.f.tolist()
                n0, n1, n2 = self.n.tolist()
                p0, p1, p2 = self.model.kinematics.fk_floats(st.q)
                self.oscillation.add(n0 * p0 + n1 * p1 + n2 * p2, machine.mode is Mode.TELEOP,
                                     n0 * f0 + n1 * f1 + n2 * f2 > self.oscillation.threshold)
            if self.sim is not None and self.stats["cycles"] % TRUTH_DECIMATION == 0:
                truth = self.sim.ground_truth()   # scoring and viewers only; never reaches the control law
                self.pub_truth.send([*truth.force_on_env.tolist(), *truth.p.tolist()])
                if truth.contact is not None and truth.contact.in_contact:
                    err = float(self.n @ (est.f - truth.force_on_env))
                    self.truth_err[0] += 1
                    self.truth_err[1] += err * err
            if not self.results.empty():
                self.deliver_results()
            now = time.monotonic()
            if now >= next_status:
                next_status = now + c.status_period
                if machine.faults & Fault.FOREIGN_MASTER and now - self.master_in.last_foreign > FOREIGN_HOLD:
                    machine.faults &= ~Fault.FOREIGN_MASTER
                self.pub_status.send([float(machine.mode), float(machine.faults), machine.stats["watchdog_trips"],
                                      self.master_in.stats.rejected, loop.overruns, len(self.zone_json)],
                                     flags=int(machine.mode))
            self.stats["cycles"] += 1
            stages.add(m0, m1, m2, m3, m4, m5, m6, perf())
        self.stats.update(loop.summary())
        machine.stop("loop ended")

    def stop(self) -> None:
        self._stop.set()

    def report(self) -> dict:
        """The statistics written with ``--stats`` (JSON)."""
        n_err, sq_err = self.truth_err
        stats = {**self.stats, **self.machine.stats}
        # a palpation stopped by safe-hold, or one whose identification failed
        stats["aborted_palpations"] = self.machine.stats["aborted_palpations"] + stats.pop("failed_identifications")
        stages = self.stages.summary(sums=STAGE_SUMS)
        return {
            "role": "slave",
            **stats,
            "final_mode": self.mode.name,
            "recent_mode_changes": list(self.mode_changes),
            "faults": Fault(self.faults).name if self.faults else "NONE",
            "master_inbox": asdict(self.master_in.stats),
            "sent": {"state": self.pub_state.sent, "estimate": self.pub_est.sent, "status": self.pub_status.sent},
            "cycle_compute_us": stages.pop("cycle_compute_us"),
            "cycle_compute_by_mode_us": {m.name: smp.summary() for m, smp in self.compute_by_mode.items() if smp.n},
            "master_decode_us": self.master_in.decode_timer.summary(),
            "publish_us": stages.pop("publish_us"),
            "stages_us": stages,
            "estimate_vs_truth_in_contact_N": None if n_err == 0 else {"rms": math.sqrt(sq_err / n_err), "n": n_err},
            "zones": list(self.zone_entries),
            "passivity": {"controller": self.config.passivity, **self.machine.passivity.summary()},
            "contact_oscillation": self.oscillation.summary(),
        }


# ---------------------------------------------------------------- process entry
def main(config: SlaveProcess) -> int:
    """Run the slave until SIGINT/SIGTERM or ``config.loop.duration`` (s); returns an exit status."""
    from device.backends.registry import open_device
    from device.backends.sim import SimConfig
    from device.tissue.phantoms import get_phantom

    slave_config, loop = config.slave, config.loop
    keys = P.Keys(config.session)
    sim = None
    scene = None
    standin = uses_standin(loop)
    if loop.device in ("sim", "can-emulated") or standin:
        ph = get_phantom(config.phantom)
        surface = ph.surface(loop.seed)
        q0 = tuple(make_model(slave_config.model).kinematics.ik(surface.point_at(0.0, 0.0, -0.02)))
        if loop.device == "sim":
            device = open_device("sim", SimConfig(dt=slave_config.dt, mode="realtime", seed=loop.seed, q0=q0),
                                 environments=[surface])
            sim = device
        elif standin:
            # a Touch on palpate's stand-in libHD: its servo thread moves the simulated Omni pressing the phantom
            # (device/backends/touch/standin.py; docs/hardware.md)
            from device.backends.sim import SimulatedOmni
            from device.backends.touch.standin import StandinPhysics

            sim = StandinPhysics(SimulatedOmni(SimConfig(dt=1e-3, seed=loop.seed, q0=q0), environments=[surface]))
            device = open_loop_device(loop, slave_config.dt, physics=sim)
        else:
            # the CAN backend against emulated MIT-mode drives on a python-can virtual bus; the drives'
            # physics is the simulated Omni, advanced one period per command cycle (docs/can.md)
            from device.backends.can.emulator import emulated_omni
            from device.backends.sim import SimulatedOmni

            sim = SimulatedOmni(SimConfig(dt=slave_config.dt, seed=loop.seed, q0=q0, dac_bits=None,
                                          encoder_resolution=(0.0, 0.0, 0.0)), environments=[surface])
            device, _emulator = emulated_omni(sim=sim, threaded=False)
        scene = ph.scene(surface, slave_config.offset, slave_config.scale)
        slave_config = replace(slave_config, normal=tuple(surface.n))
    else:
        device = open_loop_device(loop, slave_config.dt)
    slave = serve(config.zenoh, lambda session: Slave(session, keys, device, slave_config, sim=sim, scene=scene),
                  device, loop.duration, loop.stats, loop.realtime, loop.cpus)
    return 0 if not (slave.faults & Fault.DEVICE) else 1
