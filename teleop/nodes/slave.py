"""The slave process: track the master, estimate the contact force, palpate on demand.

Every control period (1 kHz by default, absolute deadlines)::

    q, t   = device.read()
    est    = observer.update(q, τ_applied(previous cycle))       FTO on positions and torques only
    master = newest accepted MASTER_STATE (watchdog on age and gaps)
    τ      = mode law (below), clamped; device.write(τ) → τ_applied
    publish SLAVE_STATE (q, τ_applied, F_d), ESTIMATE (F̂_e, v̂, τ̂_e, q̂̇, echo of the master sample used)

Modes (published in STATUS):

* TELEOP — Cartesian (or joint) tracking of the mapped master position,
  τ = g(q) + Jᵀ [K (p_d − p) − D v̂], with the commanded force clamped to
  the palpation limit along the tissue normal and to 3.3 N in total.
* PALPATING — the identify query's palpation routine at the current place
  (teleop.control.palpation); the master is not followed.
* RESYNC — the setpoint ramps from where the slave is to the mapped master
  position at ``resync_speed``, then TELEOP: no jump after a palpation or a
  re-arm.
* SAFE_HOLD — latched when the watchdog trips (master silent for
  ``watchdog_timeout``: killed, frozen or cut off; or too many samples lost):
  hold the position where it tripped, same clamps.  Leaves only on an
  explicit ``rearm`` query, and only through RESYNC with a live master.

The clamps act on the command the slave computes; they do not depend on
the network.  A non-finite torque is replaced by gravity compensation and
reported (fault BAD_COMMAND).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import queue
import threading
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import zenoh

from device.backends.base import OMNI_FORCE_LIMIT, Device
from device.errors import DeviceError, PalpateError
from device.models.by_name import make_model
from estimation.observers.interface import Flags, make_observer

from teleop.transport import protocol as P
from teleop.control.force_control import clamp_force_floats, jacobian_transpose_torque
from teleop.control.palpation import Palpation, PalpationConfig
from teleop.transport.session import ZenohOptions, add_zenoh_arguments, options_from_args, undeclare_all
from teleop.nodes.process import add_loop_arguments, serve, start_loop_process
from teleop.transport.timing import RateLoop, Samples
from teleop.control.watchdog import Watchdog
from teleop.nodes.zone_worker import ZoneWorker

log = logging.getLogger("palpate.slave")

#: master samples Zenoh keeps for the loop (64 ms at 1 kHz; the watchdog trips on far less silence)
MASTER_RING = 64
#: observer flags that make the slave report an ESTIMATE fault
ESTIMATE_FAULTS = Flags.DIVERGED | Flags.NONFINITE_INPUT
#: the simulator's truth is published (and scored) every this many cycles (100 Hz at 1 kHz)
TRUTH_DECIMATION = 10


@dataclass(frozen=True)
class SlaveConfig:
    """Slave parameters (SI)."""

    dt: float = 1e-3
    model: str = "rigid"
    observer: str = "fto"
    mapping: str = "cartesian"          # or "joint"
    scale: float = 1.0                  # p_slave = offset + scale · p_master
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    stiffness: float = 300.0            # N/m, tracking
    damping: float = 5.0                # N·s/m
    normal: tuple[float, float, float] = (0.0, 0.0, -1.0)   # tissue normal, into the tissue
    force_limit: float = 1.5            # N along the normal
    resync_speed: float = 0.02          # m/s
    watchdog_timeout: float = 0.014     # s; + 2 ms confirmation + two periods: safe-hold by 18 ms of silence
    max_gap: int = 20                   # samples
    status_period: float = 0.05         # s
    library: str | None = None          # tissue library JSON (default: the shipped one)
    palpation: PalpationConfig = field(default_factory=PalpationConfig)


class Slave:
    """The slave's loop and its Zenoh interface (see module docstring)."""

    def __init__(self, session: zenoh.Session, keys: P.Keys, device: Device, config: SlaveConfig,
                 sim=None, scene: dict | None = None) -> None:
        self.session, self.keys, self.device, self.config = session, keys, device, config
        self.sim = sim                      # the simulator, for TRUTH only (scoring); never read by the control law
        self.scene = scene
        self.model = make_model(config.model, for_simulator=sim is not None)
        self.observer = make_observer(config.observer, self.model, config.dt)
        n = np.asarray(config.normal, dtype=float)
        self.n = n / np.linalg.norm(n)
        self._n = tuple(self.n.tolist())
        self.pal_config = replace(config.palpation, normal=tuple(self.n), force_limit=config.force_limit)
        self.zones = ZoneWorker(config.library)   # identification and classification, in a child process
        self.zone_entries: list[dict] = []        # the registry's entries, as its replies brought them
        self.master_in = P.Inbox(P.MsgType.MASTER_STATE, "master state")
        self.master_source = None    # the master-state subscriber; polled (and decoded) by the loop each cycle
        self.watchdog = Watchdog(config.watchdog_timeout, config.max_gap)
        self.mode = P.Mode.STARTING
        self.faults = P.Fault.NONE
        self.requests: queue.Queue = queue.Queue()
        self.results: queue.Queue = queue.Queue()
        self.routine: Palpation | None = None
        self.pending_query = None
        self.pending_label = None
        self.hold_point = None
        self.resync_from = None
        self.f_desired = 0.0
        self.stats = {"cycles": 0, "watchdog_trips": 0, "safe_hold_reasons": [], "bad_commands": 0,
                      "force_clamped_cycles": 0, "identifications": 0, "aborted_palpations": 0, "mode_changes": []}
        self.compute = Samples()     # decode, observer, control law, encode, per cycle
        self.compute_by_mode = {m: Samples(20_000) for m in P.Mode}
        self.publish = Samples()     # zenoh put of the two stream messages
        self.master_in.decode_timer = Samples()
        self.truth_err = [0, 0.0]  # count and Σ ((F̂_e − F_true)·n)², scoring only
        self.master_used: P.Message | None = None   # the master sample the last cycle's law used
        self._stop = threading.Event()

    # ---------------------------------------------------------------- zenoh interface
    def declare(self):
        s, k = self.session, self.keys
        # a ring channel, not a callback: the samples wait in Zenoh's queue and the loop takes them, so no
        # Python thread competes with the loop for the GIL; a stall longer than the ring drops the oldest
        # samples, which the inbox counts as lost (sequence gaps)
        self.master_source = s.declare_subscriber(k.master_state, zenoh.handlers.RingChannel(MASTER_RING))
        self._subs = [self.master_source]
        self.pub_state = P.Outbox(s.declare_publisher(k.slave_state, congestion_control=zenoh.CongestionControl.DROP), P.MsgType.SLAVE_STATE)
        self.pub_est = P.Outbox(s.declare_publisher(k.estimate, congestion_control=zenoh.CongestionControl.DROP), P.MsgType.ESTIMATE)
        self.pub_status = P.Outbox(s.declare_publisher(k.status), P.MsgType.STATUS)
        self.pub_events = s.declare_publisher(k.events)
        self.pub_truth = P.Outbox(s.declare_publisher(k.truth, congestion_control=zenoh.CongestionControl.DROP), P.MsgType.TRUTH) if self.sim else None
        self._qs = [
            s.declare_queryable(k.identify, self._on_identify),
            s.declare_queryable(k.zones, self._on_zones),
            s.declare_queryable(k.rearm, self._on_rearm),
        ]
        if self.scene is not None:
            self._qs.append(s.declare_queryable(k.scene, self._on_scene))
        self._token = s.liveliness().declare_token(k.alive("slave"))

    def announce(self) -> None:
        """A config event: what an offline re-run needs to reproduce this slave's estimates."""
        self.event("config", dt=self.config.dt, model=self.model.name, model_params=self.model.params.tolist(),
                   observer=self.observer.name, observer_params=self.observer.params(), normal=self.n.tolist(),
                   force_limit=self.config.force_limit, library=self.zones.library_path)

    def undeclare(self):
        """Undeclare the Zenoh entities and stop the zone worker process."""
        undeclare_all(*getattr(self, "_subs", []), *getattr(self, "_qs", []), getattr(self, "_token", None))
        self.zones.close()

    def _on_identify(self, query) -> None:
        params = dict(query.parameters) if query.parameters else {}
        self.requests.put(("identify", query, params))

    def _on_rearm(self, query) -> None:
        self.requests.put(("rearm", query, {}))

    def _on_zones(self, query) -> None:
        params = dict(query.parameters) if query.parameters else {}
        try:
            if "a" in params and "b" in params:
                doc = self.zones.compare(params["a"], params["b"])
            else:
                doc = self.zone_listing()
            query.reply(query.key_expr, json.dumps(doc).encode())
        except (KeyError, PalpateError, ValueError) as exc:
            query.reply_err(json.dumps({"schema_version": 1, "error": str(exc)}).encode())
        query.drop()

    def _on_scene(self, query) -> None:
        query.reply(query.key_expr, json.dumps(self.scene).encode())
        query.drop()

    def event(self, kind: str, **payload) -> None:
        doc = {"schema_version": 1, "type": kind, "t": P.now(), **payload}
        try:
            self.pub_events.put(json.dumps(doc).encode())
        except Exception as exc:  # events are for observers; never break the loop
            log.warning("could not publish an event: %s", exc)

    # ---------------------------------------------------------------- modes
    def set_mode(self, mode: P.Mode, why: str = "", **details) -> None:
        """Change mode; the ``mode`` event carries ``why`` and any ``details``."""
        if mode != self.mode:
            log.info("mode %s -> %s %s", self.mode.name, mode.name, f"({why})" if why else "")
            self.stats["mode_changes"].append({"t": P.now(), "from": self.mode.name, "to": mode.name, "why": why})
            self.mode = mode
            self.event("mode", mode=mode.name, why=why, **details)

    def mapped_master(self, msg: P.Message) -> tuple[float, float, float]:
        """The slave's target for a master state: p_d = offset + scale · fk(q_m) (cartesian) or fk(q_m) (joint), m."""
        c = self.config
        p = self.model.kinematics.fk_floats(msg.values[:3])
        if c.mapping == "joint":
            return p
        (o0, o1, o2), s = c.offset, c.scale
        return (o0 + s * p[0], o1 + s * p[1], o2 + s * p[2])

    def track(self, q, est, p_d) -> np.ndarray:
        """Cartesian PD + gravity with the network-independent clamps:
        τ = g(q) + Jᵀ clamp(K (p_d − p) − D v̂), p_d: 3 floats or (3,), m."""
        c = self.config
        p, J = self.model.kinematics.fk_and_J_floats(q)
        K, D = c.stiffness, c.damping
        pd0, pd1, pd2 = p_d.tolist() if isinstance(p_d, np.ndarray) else p_d
        v0, v1, v2 = est.v.tolist()
        f = (K * (pd0 - p[0]) - D * v0, K * (pd1 - p[1]) - D * v1, K * (pd2 - p[2]) - D * v2)
        f, clamped = clamp_force_floats(f, self._n, c.force_limit, OMNI_FORCE_LIMIT)
        if clamped:
            self.stats["force_clamped_cycles"] += 1
        return jacobian_transpose_torque(J, f, self.model.g(q).tolist())     # g + Jᵀ f

    # ---------------------------------------------------------------- loop
    def handle_requests(self, t: float, q: np.ndarray) -> None:
        while True:
            try:
                kind, query, params = self.requests.get_nowait()
            except queue.Empty:
                return
            if kind == "rearm":
                msg, rx = self.master_in.latest()
                if self.mode != P.Mode.SAFE_HOLD:
                    reply = {"schema_version": 1, "ok": True, "message": f"not in safe-hold (mode {self.mode.name})"}
                elif msg is None or time.monotonic() - rx > self.config.watchdog_timeout:
                    reply = {"schema_version": 1, "ok": False, "message": "the master is not publishing: cannot re-sync"}
                else:
                    self.watchdog.rearm(time.monotonic(), self.master_in.stats.gaps)
                    self.faults &= ~(P.Fault.MASTER_SILENT | P.Fault.SEQUENCE_GAP)
                    self.start_resync(q)
                    reply = {"schema_version": 1, "ok": True, "message": "re-armed: re-syncing to the master"}
                query.reply(query.key_expr, json.dumps(reply).encode())
                query.drop()
            elif kind == "identify":
                if self.mode != P.Mode.TELEOP or self.pending_query is not None:
                    err = {"schema_version": 1, "ok": False,
                           "error": f"cannot identify now: mode {self.mode.name}" + (" (an identification is running)" if self.pending_query else "")}
                    query.reply(query.key_expr, json.dumps(err).encode())
                    query.drop()
                    continue
                self.pending_query = query
                self.pending_label = params.get("label")
                self.routine = Palpation(self.model, self.config.dt, self.pal_config)
                self.routine.start(t, q)
                self.set_mode(P.Mode.PALPATING, f"identify {self.pending_label or ''}".strip())

    def start_resync(self, q) -> None:
        self.resync_from = (time.monotonic(), self.model.kinematics.fk_floats(q))
        self.set_mode(P.Mode.RESYNC, "towards the master")

    def trip(self, reason: str, fault: P.Fault) -> None:
        self.faults |= fault
        self.stats["watchdog_trips"] += 1
        self.stats["safe_hold_reasons"].append(reason)
        if self.routine is not None:  # the palpation stops where it is; safe-hold holds there
            self.routine = None
            if self.pending_query is not None:
                self.results.put((self.pending_query, {"schema_version": 1, "ok": False, "error": f"safe-hold: {reason}"}))
                self.stats["aborted_palpations"] += 1
        last = self.master_used   # its sender time: the silence on the master's clock (one machine: the same clock)
        self.set_mode(P.Mode.SAFE_HOLD, reason, last_master_sample_t=None if last is None else last.t)

    def cycle(self, st, est) -> np.ndarray:
        """The control law of the current mode; returns τ (not yet applied)."""
        t, q = st.t, st.q
        now = time.monotonic()
        if self.master_source is not None:
            self.master_in.poll(self.master_source)
        msg, rx = self.master_in.latest()
        self.master_used = msg
        healthy = self.watchdog.check(now, rx, self.master_in.stats.gaps)
        if not healthy and self.mode not in (P.Mode.SAFE_HOLD, P.Mode.STOPPED):
            fault = P.Fault.SEQUENCE_GAP if "lost" in self.watchdog.reason else P.Fault.MASTER_SILENT
            self.hold_point = self.model.fk(q)
            self.trip(self.watchdog.reason, fault)
        if self.mode == P.Mode.STARTING:
            if msg is not None and self.watchdog.armed:
                self.start_resync(q)
            else:
                self.f_desired = 0.0
                return self.track(q, est, self.model.kinematics.fk_floats(q))   # hold until the master's stream is established
        self.f_desired = 0.0
        if self.mode == P.Mode.SAFE_HOLD:
            if self.hold_point is None:
                self.hold_point = self.model.fk(q)
            return self.track(q, est, self.hold_point)
        if self.mode == P.Mode.PALPATING:
            tau = self.routine.step(t, q, est)
            if self.routine.phase.value == "press" and self.routine.record.f_desired:
                self.f_desired = self.routine.record.f_desired[-1]
            if self.routine.finished:
                self.finish_palpation(t, q)
                self.start_resync(q)
            return tau
        target = self.mapped_master(msg) if msg is not None else self.model.kinematics.fk_floats(q)
        if self.mode == P.Mode.RESYNC:
            t0, (a0, a1, a2) = self.resync_from
            d0, d1, d2 = target[0] - a0, target[1] - a1, target[2] - a2
            dist = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            s = min(1.0, self.config.resync_speed * (now - t0) / dist) if dist > 1e-9 else 1.0
            if s >= 1.0:
                self.set_mode(P.Mode.TELEOP, "re-synced")
            return self.track(q, est, (a0 + d0 * s, a1 + d1 * s, a2 + d2 * s))   # ramp from p0 towards the master
        return self.track(q, est, target)  # TELEOP

    def zone_listing(self) -> dict:
        """The zones query's reply: every zone identified so far."""
        return {"schema_version": 1, "library": self.zones.library_path, "zones": list(self.zone_entries)}

    def finish_palpation(self, t: float, q: np.ndarray) -> None:
        """Hand the record to the zone worker process (identification is off the control loop and its GIL).

        A thread waits for the answer (blocked on the pipe, without the GIL),
        publishes the event and queues the reply for :meth:`deliver_results`.
        """
        result = self.routine.result()
        query, label = self.pending_query, self.pending_label
        position = result.contact_point if result.contact_point is not None else self.model.fk(q)
        self.routine = None

        def work():
            try:
                reply, data, event = self.zones.identify(result, label, position, t, self.n.tolist())
            except PalpateError as exc:   # the worker process died
                log.error("identification failed: %s", exc)
                reply = {"schema_version": 1, "ok": False, "error": str(exc), "palpation": result.summary()}
                data, event = json.dumps(reply).encode(), None
            if reply["ok"]:
                self.zone_entries.append(reply["zone"])
                self.stats["identifications"] += 1
            else:
                self.stats["aborted_palpations"] += 1
            if event is not None:
                try:
                    self.pub_events.put(event)
                except Exception as exc:  # events are for observers; never break the identification
                    log.warning("could not publish an event: %s", exc)
            self.results.put((query, data))

        threading.Thread(target=work, name="identify", daemon=True).start()

    def deliver_results(self) -> None:
        while True:
            try:
                query, reply = self.results.get_nowait()
            except queue.Empty:
                return
            try:
                query.reply(query.key_expr, reply if isinstance(reply, bytes) else json.dumps(reply).encode())
            except Exception as exc:  # the asker may have gone
                log.warning("could not reply to identify: %s", exc)
            finally:
                query.drop()
            self.pending_query = None

    def run(self, duration: float | None = None) -> None:
        import gc

        c = self.config
        # warm up the cycle's code paths (lazy imports, first calls) before the first deadline
        st = self.device.read()
        est = self.observer.update(st.q, np.zeros(3), st.t)
        self.track(st.q, est, self.model.fk(st.q))
        self.observer.reset()
        self.announce()
        gc.collect()
        gc.freeze()   # everything allocated so far is permanent: collections in the loop stay short
        loop = RateLoop(c.dt)
        tau_prev = np.zeros(3)
        next_status = 0.0
        t_end = None if duration is None else time.monotonic() + duration
        last_echo = (0, 0.0)
        while not self._stop.is_set() and (t_end is None or time.monotonic() < t_end):
            loop.wait()
            try:
                st = self.device.read()
            except DeviceError as exc:
                self.faults |= P.Fault.DEVICE
                self.event("fault", error=str(exc))
                log.error("device fault: %s", exc)
                break
            c0 = time.perf_counter()
            est = self.observer.update(st.q, tau_prev, st.t)
            if est.flags and est.flags & ESTIMATE_FAULTS:
                self.faults |= P.Fault.ESTIMATE
            if not self.requests.empty():
                self.handle_requests(st.t, st.q)
            tau = self.cycle(st, est)          # takes and decodes the master samples that arrived
            if not math.isfinite(sum(tau.tolist())):
                self.faults |= P.Fault.BAD_COMMAND
                self.stats["bad_commands"] += 1
                tau = self.model.g(st.q)
            msg = self.master_used
            if msg is not None:
                last_echo = (msg.seq, msg.t)
            compute = time.perf_counter() - c0
            try:
                tau_prev = self.device.write(tau)
            except DeviceError as exc:
                self.faults |= P.Fault.DEVICE
                log.error("device fault: %s", exc)
                break
            c1 = time.perf_counter()
            zeta = est.zeta.tolist() if est.zeta is not None else [0.0, 0.0, 0.0]
            data_state, _, _ = self.pub_state.prepare([*st.q.tolist(), *tau_prev.tolist(), self.f_desired])
            data_est, _, _ = self.pub_est.prepare([*est.f.tolist(), *est.v.tolist(), *est.tau_e.tolist(), *est.qd.tolist(),
                                                   last_echo[0], last_echo[1], *est.q.tolist(), *zeta], flags=int(est.flags) & 0xFFFF)
            c2 = time.perf_counter()
            compute += c2 - c1                       # decode, FTO, control, encode (decode also timed alone in the inbox)
            self.compute.add(compute)
            self.compute_by_mode[self.mode].add(compute)
            self.pub_state.put(data_state)
            self.pub_est.put(data_est)
            self.publish.add(time.perf_counter() - c2)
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
                self.pub_status.send([float(self.mode), float(self.faults), self.stats["watchdog_trips"],
                                      self.master_in.stats.rejected, loop.overruns, len(self.zone_entries)], flags=int(self.mode))
            self.stats["cycles"] += 1
        self.stats["overruns"] = loop.overruns
        self.stats["rebases"] = loop.rebases
        self.stats["cycle_start_lateness_us"] = loop.lateness.summary()
        self.set_mode(P.Mode.STOPPED, "loop ended")

    def stop(self) -> None:
        self._stop.set()

    def report(self) -> dict:
        n_err, sq_err = self.truth_err
        return {
            "role": "slave",
            **self.stats,
            "final_mode": self.mode.name,
            "faults": P.Fault(self.faults).name if self.faults else "NONE",
            "master_inbox": asdict(self.master_in.stats),
            "sent": {"state": self.pub_state.sent, "estimate": self.pub_est.sent, "status": self.pub_status.sent},
            "cycle_compute_us": self.compute.summary(),
            "cycle_compute_by_mode_us": {m.name: smp.summary() for m, smp in self.compute_by_mode.items() if smp.n},
            "master_decode_us": self.master_in.decode_timer.summary(),
            "publish_us": self.publish.summary(),
            "estimate_vs_truth_in_contact_N": None if n_err == 0 else {"rms": math.sqrt(sq_err / n_err), "n": n_err},
            "zones": list(self.zone_entries),
        }


# ---------------------------------------------------------------- process entry
def main(options: ZenohOptions, session_name: str, config: SlaveConfig, device_name: str = "sim", phantom: str = "three-zones",
         seed: int = 0, duration: float | None = None, stats_path: str | None = None, device_config: str | None = None,
         realtime: bool = True) -> int:
    """Run the slave until SIGINT/SIGTERM or ``duration`` (s); returns an exit status."""
    from device.backends.registry import open_device
    from device.backends.sim import SimConfig

    from device.tissue.phantoms import get_phantom

    keys = P.Keys(session_name)
    sim = None
    scene = None
    if device_name in ("sim", "can-emulated"):
        ph = get_phantom(phantom)
        surface = ph.surface(seed)
        q0 = tuple(make_model(config.model).kinematics.ik(surface.point_at(0.0, 0.0, -0.02)))
        if device_name == "sim":
            device = open_device("sim", SimConfig(dt=config.dt, mode="realtime", seed=seed, q0=q0), environments=[surface])
            sim = device
        else:
            # the CAN backend against emulated MIT-mode drives on a python-can virtual bus; the drives'
            # physics is the simulated Omni, advanced one period per command cycle (docs/can.md)
            from device.backends.can.emulator import emulated_omni
            from device.backends.sim import SimulatedOmni

            sim = SimulatedOmni(SimConfig(dt=config.dt, seed=seed, q0=q0, dac_bits=None, encoder_resolution=(0.0, 0.0, 0.0)),
                                environments=[surface])
            device, _emulator = emulated_omni(sim=sim, threaded=False)
        scene = ph.scene(surface, config.offset, config.scale)
        config = replace(config, normal=tuple(surface.n))
    else:
        device = open_device(device_name, device_config) if device_config else open_device(device_name)
    slave = serve(options, lambda session: Slave(session, keys, device, config, sim=sim, scene=scene),
                  device, duration, stats_path, realtime)
    return 0 if not (slave.faults & P.Fault.DEVICE) else 1


def add_slave_arguments(p: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(p)
    add_loop_arguments(p, "slave")
    p.add_argument("--phantom", default="three-zones", help="simulated phantom (sim device only)")
    p.add_argument("--model", default="rigid", choices=["rigid", "paper"])
    p.add_argument("--observer", default="fto", choices=["fto", "eso", "kalman", "ekf", "momentum"])
    p.add_argument("--mapping", default="cartesian", choices=["cartesian", "joint"])
    p.add_argument("--scale", type=float, default=1.0, help="motion scaling master -> slave (cartesian)")
    p.add_argument("--offset", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("X", "Y", "Z"), help="m")
    p.add_argument("--force-limit", type=float, default=1.5, help="N along the tissue normal (≤ 3.3)")
    p.add_argument("--watchdog-ms", type=float, default=14.0,
                   help="master silence that triggers safe-hold, ms (≤ 16: with the 2 ms confirmation and up to two periods, within 20 ms)")
    p.add_argument("--library", help="tissue library JSON (default: the one shipped with palpate)")


def run_slave(args: argparse.Namespace) -> int:
    dt = start_loop_process(args)
    if not 1.0 <= args.watchdog_ms <= 16.0:
        raise ValueError("--watchdog-ms must be within 1-16 ms (safe-hold within 20 ms of master silence)")
    if not 0 < args.force_limit <= OMNI_FORCE_LIMIT:
        raise ValueError(f"--force-limit must be in (0, {OMNI_FORCE_LIMIT}] N")
    config = SlaveConfig(
        dt=dt, model=args.model, observer=args.observer, mapping=args.mapping, scale=args.scale,
        offset=tuple(args.offset), force_limit=args.force_limit, watchdog_timeout=args.watchdog_ms / 1e3, library=args.library,
    )
    return main(options_from_args(args), args.session, config, args.device, args.phantom, args.seed, args.duration, args.stats,
                args.device_config, not args.no_realtime)
