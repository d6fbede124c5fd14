"""A virtual operator for headless sessions.

The operator's hand is an impedance on the master's stylus (device.backends.hand, in
the master's simulator); this process is the operator's brain: it moves the
hand's goal along smooth (minimum-jerk) paths, over a phantom's zones in a
scripted order.  At each zone it hovers 3 mm above the surface, touches down
to feel the tissue (the master reflects the slave's estimated force back
against the hand spring), lifts back to hover and asks the slave to identify
the zone (``slave/identify?label=...``), then moves on.  It publishes HAND
goals at 200 Hz and logs what it felt and what the slave answered.

It reads the master's state (published at 1 kHz) only when it needs it —
at the start (where the stylus is) and while touching a zone (the force it
feels) — from a subscriber declared for that time alone
(:meth:`Operator.feeling_master`) that keeps the newest sample in a Zenoh
ring of one, taken on demand: no Python callback runs a thousand times a
second, and between touches the master does not send its stream here at all.

Stopping: SIGINT or SIGTERM stops the script at once — every motion, wait
and query checks the stop request every few tens of milliseconds; a query
in flight is cancelled — and the log of the visits done so far is still
written (``"stopped": true``).  The operator also follows the master's and
the slave's liveliness tokens: once a peer that was there has gone, a
waiting query or wait ends with :class:`PeerGoneError` instead of running
into its timeout.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from device.errors import PalpateError
from device.settings import Settings, setting
from teleop.nodes.stop_signals import StopOnSignals
from teleop.transport import protocol as P
from teleop.transport.query import ask
from teleop.transport.session import ZenohOptions, open_session, undeclare_all
from teleop.transport.timing import process_age

log = logging.getLogger("palpate.operator")

#: how often a wait or a query in flight checks for a stop request or a peer that has gone, s
CHECK_PERIOD = 0.02
#: the peers whose liveliness tokens the operator follows
PEERS = ("master", "slave")
#: with --repeat, the newest visits that keep the slave's full identification reply in the log
KEEP_REPLIES = 10


class PeerGoneError(PalpateError, ConnectionError):
    """A peer (master or slave) the operator was working with has left the session."""


class Stopped(Exception):
    """The operator was asked to stop (SIGINT, SIGTERM or :meth:`Operator.stop`); not an error."""


class TimeUp(Stopped):
    """The script's time (``--duration``) ran out during a visit; not an error."""


#: the length of a visit assumed before the first one has been timed, s (hover, touch, palpation, identification)
FIRST_VISIT_ESTIMATE = 12.0


def process_start() -> float:
    """``time.monotonic()`` at this process's start (Linux: :func:`teleop.transport.timing.process_age`), else now.

    A launcher starts its processes together, so ``--duration`` counted from
    here ends the session that long after it started, whatever time the
    operator's imports and connections took.  An age above 60 s is taken as 60 s.
    """
    age = process_age()
    return time.monotonic() - (0.0 if age is None else min(age, 60.0))


def min_jerk(s: float) -> float:
    """Minimum-jerk profile 10s³ − 15s⁴ + 6s⁵ on s ∈ [0, 1]."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


class Operator:
    def __init__(self, session: zenoh.Session, keys: P.Keys, stiffness: float = 300.0, damping: float = 5.0) -> None:
        self.session, self.keys = session, keys
        self.stiffness, self.damping = stiffness, damping
        self.master_in = P.Inbox(P.MsgType.MASTER_STATE, "master state")
        self.status_in = P.Inbox(P.MsgType.STATUS, "slave status")
        self._master_source = None   # the master-state subscriber while feeling_master() is on: a ring of one
        self._goal = None
        self._stop = threading.Event()
        self._closed = threading.Event()
        self.alive: dict[str, bool] = {}   # role -> its liveliness token is there (a role never seen is absent)
        self.rearms = []
        self.deadline: float | None = None   # time.monotonic() at which the script's time runs out (None: never)

    def declare(self):
        s, k = self.session, self.keys
        self._subs = [s.declare_subscriber(k.status, self.status_in.on_sample),
                      s.liveliness().declare_subscriber(k.alive_all, self._on_liveliness, history=True)]
        self.pub = P.Outbox(s.declare_publisher(k.hand), P.MsgType.HAND)
        self._token = s.liveliness().declare_token(k.alive("operator"))
        self._thread = threading.Thread(target=self._publish_loop, name="hand", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Ask the script to stop, from any thread (never from a signal handler: it takes a lock; see
        :mod:`teleop.nodes.stop_signals`): its current wait or query ends with :class:`Stopped`."""
        self._stop.set()

    def close(self):
        self._stop.set()
        self._closed.set()
        self._thread.join(timeout=1.0)
        undeclare_all(*self._subs, self._token)

    def _on_liveliness(self, sample) -> None:
        role = str(sample.key_expr).rsplit("/", 1)[-1]
        self.alive[role] = sample.kind == zenoh.SampleKind.PUT

    def check(self, what: str = "") -> None:
        """Raise :class:`Stopped` after a stop request, :class:`TimeUp` once the script's time has run out,
        :class:`PeerGoneError` once the master or the slave has gone."""
        if self._stop.is_set():
            raise Stopped(what)
        if self.deadline is not None and time.monotonic() >= self.deadline:
            raise TimeUp(what)
        for role in PEERS:
            if self.alive.get(role) is False:
                raise PeerGoneError(f"operator: the {role} left the session{f' while waiting for {what}' if what else ''} "
                                    f"(its liveliness token {self.keys.alive(role)} disappeared)")

    def _publish_loop(self):
        # goes on after a stop request (the hand holds its goal while the script unwinds), ends at close()
        while not self._closed.wait(0.005):
            g = self._goal
            if g is not None:
                self.pub.send([*g.tolist(), self.stiffness, self.damping, 1.0])

    # ------------------------------------------------------------ perception
    @contextlib.contextmanager
    def feeling_master(self):
        """Follow the master's state during the block (module docstring): a subscriber with a ring of one.

        The newest sample is forgotten on entry, so :meth:`master_tip` and
        :meth:`reflected` never report one from an earlier block.
        """
        self.master_in = P.Inbox(P.MsgType.MASTER_STATE, "master state")
        sub = self.session.declare_subscriber(self.keys.master_state, zenoh.handlers.RingChannel(1))
        self._master_source = sub
        try:
            yield
        finally:
            self._master_source = None
            undeclare_all(sub)

    def master_state(self) -> P.Message | None:
        """The newest master state (taken from the subscriber's ring of one, inside :meth:`feeling_master`), or None."""
        if self._master_source is not None:
            self.master_in.poll(self._master_source)
        msg, _ = self.master_in.latest()
        return msg

    def master_tip(self, model) -> np.ndarray | None:
        msg = self.master_state()
        return None if msg is None else model.fk(msg.field("q"))

    def reflected(self) -> float:
        msg = self.master_state()
        return 0.0 if msg is None else float(np.linalg.norm(msg.field("f_reflected")))

    def slave_mode(self) -> P.Mode | None:
        msg, rx = self.status_in.latest()
        if msg is None or time.monotonic() - rx > 0.5:
            return None
        return P.Mode(int(msg.field("mode")[0]))

    # ------------------------------------------------------------ motion
    def move(self, target, duration: float) -> None:
        start = self._goal.copy()
        target = np.asarray(target, dtype=float)
        t0 = time.monotonic()
        while True:
            self.check("a motion")
            s = (time.monotonic() - t0) / duration
            self._goal = start + (target - start) * min_jerk(s)
            if s >= 1.0:
                return
            time.sleep(0.005)

    def dwell(self, seconds: float, record_force: bool = False) -> float:
        peak = 0.0
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self.check("a dwell")
            if record_force:
                peak = max(peak, self.reflected())
            time.sleep(0.005)
        return peak

    def wait_for(self, predicate, timeout: float, what: str) -> None:
        t_end = time.monotonic() + timeout
        while not predicate():
            self.check(what)
            if time.monotonic() > t_end:
                raise TimeoutError(f"operator: waited {timeout:.0f} s for {what}")
            time.sleep(CHECK_PERIOD)

    def ensure_teleop(self, timeout: float) -> None:
        """Wait for TELEOP; a slave in safe-hold is re-armed explicitly (what a person would do)."""
        t_end = time.monotonic() + timeout
        while self.slave_mode() != P.Mode.TELEOP:
            self.check("TELEOP")
            if self.slave_mode() == P.Mode.SAFE_HOLD:
                reply = self.query(self.keys.rearm, timeout=5.0)
                self.rearms.append(reply)
                log.warning("slave in safe-hold: re-armed (%s)", reply.get("message"))
            if time.monotonic() > t_end:
                raise TimeoutError(f"operator: the slave did not return to TELEOP within {timeout:.0f} s "
                                   f"(mode {self.slave_mode()})")
            time.sleep(0.05)

    def query(self, key_expr: str, params: str = "", timeout: float = 30.0) -> dict:
        """The first reply (ok or error) to ``key_expr?params``, parsed as a JSON object.

        :func:`teleop.transport.query.ask` with :meth:`check` run every
        ``CHECK_PERIOD`` while waiting: a stop request or a peer that has
        gone ends the wait and cancels the query.  TimeoutError when no
        reply came within ``timeout`` s (or the query ended without one: no
        queryable); ValueError when the reply is not JSON.
        """
        sel = f"{key_expr}?{params}" if params else key_expr
        return ask(self.session, sel, timeout, check=lambda: self.check(sel), period=CHECK_PERIOD)


def run_script(op: Operator, visits: list[str] | None, duration: float | None = None, hover: float = 3e-3,
               touch: float = 2.5e-3, repeat: bool = False, log_: dict | None = None, keep_replies: int | None = None,
               retries: int = 1, t_start: float | None = None, touch_hold: float = 0.6) -> dict:
    """Visit the zones (from the slave's scene) and identify each; returns the operator's log.

    Parameters
    ----------
    visits : the zone labels in order (None: the scene's visiting order, else its zones)
    duration : the script ends this many seconds after ``t_start``, s (None: when the visits are done): no visit
        starts that would not end by then (judged by the longest visit so far), and one still running then
        is abandoned (:class:`TimeUp`; its palpation, if any, is the slave's to finish or to stop)
    hover, touch : height above and depth below the surface at each zone, m (slave frame)
    repeat : go through ``visits`` again and again (until ``duration``, or until stopped)
    log_ : the log to fill in (so that a caller still has the visits done when a stop or an error ends the script)
    keep_replies : keep the slave's full identification reply in only the newest this many visits (the
        others keep the class and the stiffnesses: the log of an hours-long session stays small); None: all
    touch_hold : how long the stylus stays touched down at each zone (feeling the tissue through the master), s
    retries : palpate a zone again (after re-arming) this many times when a safe-hold stopped its palpation

    Raises
    ------
    Stopped, TimeUp, PeerGoneError, TimeoutError : see :meth:`Operator.check`, :meth:`Operator.query`
    """
    from device.models.by_name import make_model

    log_ = {} if log_ is None else log_
    log_.setdefault("visits", [])
    log_["rearms"] = op.rearms
    t_start = time.monotonic() if t_start is None else t_start
    if duration is not None:
        op.deadline = t_start + duration
    model = make_model("rigid")
    with op.feeling_master():
        op.wait_for(lambda: op.master_tip(model) is not None, 20.0, "the master's state")
        op._goal = op.master_tip(model)
    scene = None

    def get_scene():
        nonlocal scene
        try:
            scene = op.query(op.keys.scene, timeout=1.0)
        except TimeoutError:
            return False
        return "zones" in scene

    op.wait_for(get_scene, 20.0, "the slave's scene (sim/scene)")
    op.ensure_teleop(20.0)
    log_["scene"] = scene
    n = np.asarray(scene["surface"]["normal"])
    offset = np.asarray(scene["master_to_slave"]["offset"])
    scale = float(scene["master_to_slave"]["scale"])
    to_master = lambda p_slave: (np.asarray(p_slave) - offset) / scale
    zones = {z["name"]: z for z in scene["zones"]}
    order = visits or scene.get("visits") or list(zones)
    for label in order:
        if label not in zones:
            raise PalpateError(f"the phantom has no zone {label!r}; zones: {sorted(zones)}")
    plan = itertools.cycle(order) if repeat else iter(order)
    longest = FIRST_VISIT_ESTIMATE
    for label in plan:
        if op.deadline is not None and time.monotonic() + longest > op.deadline:
            left = op.deadline - time.monotonic()
            log.info("%.1f s of the %g s left, less than a visit takes (%.1f s): holding the stylus above the "
                     "phantom until the end", max(left, 0.0), duration, longest)
            log_["ended_by"] = "duration"
            break
        log_["in_progress"] = label
        z = zones[label]
        center = np.asarray(z["center"])
        above = to_master(center - n * hover)
        below = to_master(center + n * touch)
        t0 = time.monotonic()
        op.move(above, 1.2)
        op.dwell(0.4)
        with op.feeling_master():                # subscribed during the descent: in time for the dwell
            op.move(below, 0.6)                 # touch: feel the tissue through the master
            felt = op.dwell(touch_hold, record_force=True)
        op.move(above, 0.6)
        op.dwell(0.5)
        op.ensure_teleop(10.0)
        t_q = time.monotonic()
        reply = op.query(op.keys.identify, f"label={label}", timeout=30.0)
        retried = 0
        while not reply.get("ok") and reply.get("stopped_by") == "safe-hold" and retried < retries:
            # a safe-hold stopped the palpation (the slave saw the master silent): re-arm and palpate again,
            # as a person would; the retry is logged and counted
            retried += 1
            log.warning("zone %s: palpation stopped (%s): re-arming and palpating again", label, reply.get("error"))
            op.ensure_teleop(15.0)
            reply = op.query(op.keys.identify, f"label={label}", timeout=30.0)
        entry = {"label": label, "material_truth": z["material"], "felt_peak_reflected_N": felt,
                 "identify_seconds": time.monotonic() - t_q, "visit_seconds": time.monotonic() - t0, "reply": reply,
                 "retries": retried}
        zone = reply.get("zone") if reply.get("ok") else None
        if zone:
            d = zone.get("differs_from_previous")
            log.info("zone %s: %s (P = %.2f), truth %s%s", label, zone["class"], zone["probabilities"].get(zone["most_likely"], float("nan")),
                     z["material"],
                     "" if d is None else f"; differs from {d['label']}: {d['differs']} (P = {d.get('probability')})")
        else:
            log.warning("zone %s: identification failed: %s", label, reply.get("error"))
        log_["visits"].append(entry)
        del log_["in_progress"]
        longest = max(longest, entry["visit_seconds"]) if len(log_["visits"]) > 1 else entry["visit_seconds"]
        if keep_replies is not None and len(log_["visits"]) > keep_replies:
            old = log_["visits"][-keep_replies - 1]
            old["reply"] = compact_reply(old["reply"])
        op.ensure_teleop(15.0)   # wait for the re-sync (and re-arm a safe-hold) before moving on
    log_.setdefault("ended_by", "visits done")
    if op.deadline is None or time.monotonic() + 1.0 < op.deadline:
        op.move(to_master(np.asarray(scene["surface"]["point"]) - n * 0.02), 1.0)   # lift the stylus off
    if log_["ended_by"] == "duration":   # the session lasts what --duration says
        try:
            while True:
                op.check("the end of --duration")
                time.sleep(CHECK_PERIOD)
        except TimeUp:
            pass
    log_["seconds"] = time.monotonic() - t_start
    return log_


def compact_reply(reply: dict) -> dict:
    """An identification reply without its comparisons and palpation summary: the fields loopback's report reads."""
    zone = reply.get("zone") if reply.get("ok") else None
    if not zone:
        return {k: reply[k] for k in ("schema_version", "ok", "error") if k in reply}
    keep = ("id", "label", "t", "class", "most_likely", "novelty_p_value", "probabilities", "linear", "cubic")
    z = {k: zone[k] for k in keep if k in zone}
    d = zone.get("differs_from_previous")
    z["differs_from_previous"] = None if d is None else {k: d.get(k) for k in ("zone", "label", "differs", "probability")}
    named = zone.get("compared_with_named") or {}
    z["compared_with_named"] = {lab: [{k: c[-1].get(k) for k in ("zone", "differs", "probability")}]
                                for lab, c in named.items() if c}   # the newest earlier visit of each label
    z["compacted"] = True
    return {"schema_version": reply.get("schema_version"), "ok": True, "zone": z}


@dataclass(frozen=True)
class OperatorConfig(Settings):
    """The scripted operator's plan."""

    visits: tuple[str, ...] | None = setting(None, "zone labels in order (default: the phantom's zones)", metavar="LABEL")
    duration: float | None = setting(None, "end the script this many seconds after the operator's process started: no "
                                     "visit starts that would not end by then (the stylus waits above the phantom), "
                                     "one still running is abandoned (default: when every zone has been visited)",
                                     unit="s", bounds=(0.0, None), open_low=True)
    report: str | None = setting(None, "write the operator's log (JSON) here", metavar="FILE")
    repeat: bool = setting(False, "visit the zones again and again, in order, until --duration or until stopped "
                           "(long sessions)")
    touch_depth: float = setting(2.5e-3, "how deep below the surface the operator's hand aims at each zone", unit="mm",
                                 scale=1e-3, bounds=(0.0, 8e-3))
    touch_hold: float = setting(0.6, "how long the stylus stays touched down at each zone, feeling the tissue "
                                "(a longer hold shows a delayed session's stability: docs/passivity.md)", unit="s",
                                bounds=(0.0, 60.0))
    hand_stiffness: float = setting(300.0, "the virtual hand's grip stiffness on the stylus (a relaxed grip is a few "
                                    "hundred N/m)", unit="N/m", bounds=(0.0, 5000.0))
    hand_damping: float = setting(5.0, "the virtual hand's damping", unit="N·s/m", bounds=(0.0, 200.0))


@dataclass(frozen=True)
class OperatorProcess(Settings):
    """Everything ``palpate operator`` runs with: the script and the Zenoh options."""

    operator: OperatorConfig = field(default_factory=OperatorConfig)
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    session: str = "default"


def main(process: OperatorProcess) -> int:
    """Run the operator's script; returns 0 when every identification succeeded, 3 otherwise, 130 when stopped.

    SIGINT and SIGTERM stop the script (module docstring); the log of the
    visits done so far is written either way, also when an error ends the
    script (the error then propagates: a one-line message from the CLI).
    """
    t_start = process_start()   # --duration counts from here
    config = process.operator
    keys = P.Keys(process.session)
    result: dict = {"visits": []}
    status = 3
    with open_session(process.zenoh.config()) as session:
        op = Operator(session, keys, config.hand_stiffness, config.hand_damping)
        with StopOnSignals(op.stop):   # never Python code in a signal handler (teleop.nodes.stop_signals)
            op.declare()
            try:
                run_script(op, list(config.visits) if config.visits else None, config.duration, repeat=config.repeat,
                           log_=result, keep_replies=KEEP_REPLIES if config.repeat else None, t_start=t_start,
                           touch=config.touch_depth, touch_hold=config.touch_hold)
                status = 0 if all(v["reply"].get("ok") for v in result["visits"]) else 3
            except TimeUp:
                label = result.pop("in_progress", None)
                log.info("time up (--duration %g s) after %d visit(s)%s", config.duration, len(result["visits"]),
                         f"; the visit of zone {label} was cut short" if label else "")
                result["ended_by"] = "duration"
                result["cut_short"] = label
                result["seconds"] = time.monotonic() - t_start
                status = 0 if all(v["reply"].get("ok") for v in result["visits"]) else 3
            except Stopped:
                log.info("stopped after %d visit(s)", len(result["visits"]))
                result["stopped"] = True
                status = 130
            finally:
                op.close()
                if config.report:
                    with open(config.report, "w") as fh:
                        json.dump(result, fh, indent=2)
    return status
