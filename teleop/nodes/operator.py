"""A virtual operator for headless sessions.

The operator's hand is an impedance on the master's stylus (device.backends.hand, in
the master's simulator); this process is the operator's brain: it moves the
hand's goal along smooth (minimum-jerk) paths, over a phantom's zones in a
scripted order.  At each zone it hovers 3 mm above the surface, touches down
to feel the tissue (the master reflects the slave's estimated force back
against the hand spring), lifts back to hover and asks the slave to identify
the zone (``slave/identify?label=...``), then moves on.  It publishes HAND
goals at 200 Hz and logs what it felt and what the slave answered.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from device.errors import PalpateError
from device.settings import Settings, setting
from teleop.transport import protocol as P
from teleop.transport.query import ask
from teleop.transport.session import ZenohOptions, undeclare_all

log = logging.getLogger("palpate.operator")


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
        self._goal = None
        self._stop = threading.Event()
        self.rearms = []

    def declare(self):
        s, k = self.session, self.keys
        self._subs = [s.declare_subscriber(k.master_state, self.master_in.on_sample),
                      s.declare_subscriber(k.status, self.status_in.on_sample)]
        self.pub = P.Outbox(s.declare_publisher(k.hand), P.MsgType.HAND)
        self._token = s.liveliness().declare_token(k.alive("operator"))
        self._thread = threading.Thread(target=self._publish_loop, name="hand", daemon=True)
        self._thread.start()

    def close(self):
        self._stop.set()
        self._thread.join(timeout=1.0)
        undeclare_all(*self._subs, self._token)

    def _publish_loop(self):
        while not self._stop.is_set():
            g = self._goal
            if g is not None:
                self.pub.send([*g.tolist(), self.stiffness, self.damping, 1.0])
            time.sleep(0.005)

    # ------------------------------------------------------------ perception
    def master_tip(self, model) -> np.ndarray | None:
        msg, _ = self.master_in.latest()
        return None if msg is None else model.fk(msg.field("q"))

    def reflected(self) -> float:
        msg, _ = self.master_in.latest()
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
        while not self._stop.is_set():
            s = (time.monotonic() - t0) / duration
            self._goal = start + (target - start) * min_jerk(s)
            if s >= 1.0:
                return
            time.sleep(0.005)

    def dwell(self, seconds: float, record_force: bool = False) -> float:
        peak = 0.0
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end and not self._stop.is_set():
            if record_force:
                peak = max(peak, self.reflected())
            time.sleep(0.005)
        return peak

    def wait_for(self, predicate, timeout: float, what: str) -> None:
        t_end = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > t_end:
                raise TimeoutError(f"operator: waited {timeout:.0f} s for {what}")
            time.sleep(0.02)

    def ensure_teleop(self, timeout: float) -> None:
        """Wait for TELEOP; a slave in safe-hold is re-armed explicitly (what a person would do)."""
        t_end = time.monotonic() + timeout
        while self.slave_mode() != P.Mode.TELEOP:
            if self.slave_mode() == P.Mode.SAFE_HOLD:
                reply = self.query(self.keys.rearm, timeout=5.0)
                self.rearms.append(reply)
                log.warning("slave in safe-hold: re-armed (%s)", reply.get("message"))
            if time.monotonic() > t_end:
                raise TimeoutError(f"operator: the slave did not return to TELEOP within {timeout:.0f} s "
                                   f"(mode {self.slave_mode()})")
            time.sleep(0.05)

    def query(self, key_expr: str, params: str = "", timeout: float = 30.0) -> dict:
        return ask(self.session, f"{key_expr}?{params}" if params else key_expr, timeout)


def run_script(op: Operator, visits: list[str] | None, duration: float, hover: float = 3e-3, touch: float = 2.5e-3) -> dict:
    """Visit the zones (from the slave's scene) and identify each; returns the operator's log."""
    from device.models.by_name import make_model

    model = make_model("rigid")
    t_start = time.monotonic()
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
    n = np.asarray(scene["surface"]["normal"])
    offset = np.asarray(scene["master_to_slave"]["offset"])
    scale = float(scene["master_to_slave"]["scale"])
    to_master = lambda p_slave: (np.asarray(p_slave) - offset) / scale
    zones = {z["name"]: z for z in scene["zones"]}
    order = visits or scene.get("visits") or list(zones)
    log_ = {"visits": [], "scene": scene}
    for label in order:
        if time.monotonic() - t_start > duration:
            log.warning("duration reached: skipping the remaining zones")
            break
        if label not in zones:
            raise PalpateError(f"the phantom has no zone {label!r}; zones: {sorted(zones)}")
        z = zones[label]
        center = np.asarray(z["center"])
        above = to_master(center - n * hover)
        below = to_master(center + n * touch)
        t0 = time.monotonic()
        op.move(above, 1.2)
        op.dwell(0.4)
        op.move(below, 0.6)                     # touch: feel the tissue through the master
        felt = op.dwell(0.6, record_force=True)
        op.move(above, 0.6)
        op.dwell(0.5)
        op.ensure_teleop(10.0)
        t_q = time.monotonic()
        reply = op.query(op.keys.identify, f"label={label}", timeout=30.0)
        entry = {"label": label, "material_truth": z["material"], "felt_peak_reflected_N": felt,
                 "identify_seconds": time.monotonic() - t_q, "visit_seconds": time.monotonic() - t0, "reply": reply}
        zone = reply.get("zone") if reply.get("ok") else None
        if zone:
            d = zone.get("differs_from_previous")
            log.info("zone %s: %s (P = %.2f), truth %s%s", label, zone["class"], zone["probabilities"].get(zone["most_likely"], float("nan")),
                     z["material"],
                     "" if d is None else f"; differs from {d['label']}: {d['differs']} (P = {d.get('probability')})")
        else:
            log.warning("zone %s: identification failed: %s", label, reply.get("error"))
        log_["visits"].append(entry)
        op.ensure_teleop(15.0)   # wait for the re-sync (and re-arm a safe-hold) before moving on
    op.move(to_master(np.asarray(scene["surface"]["point"]) - n * 0.02), 1.0)
    log_["seconds"] = time.monotonic() - t_start
    log_["rearms"] = op.rearms
    return log_


@dataclass(frozen=True)
class OperatorConfig(Settings):
    """The scripted operator's plan."""

    visits: tuple[str, ...] | None = setting(None, "zone labels in order (default: the phantom's zones)", metavar="LABEL")
    duration: float = setting(120.0, "stop visiting new zones after this many seconds", unit="s", bounds=(0.0, None),
                              open_low=True)
    report: str | None = setting(None, "write the operator's log (JSON) here", metavar="FILE")


@dataclass(frozen=True)
class OperatorProcess(Settings):
    """Everything ``palpate operator`` runs with: the script and the Zenoh options."""

    operator: OperatorConfig = field(default_factory=OperatorConfig)
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    session: str = "default"


def main(process: OperatorProcess) -> int:
    """Run the operator's script; returns 0 when every identification succeeded, 3 otherwise."""
    config = process.operator
    keys = P.Keys(process.session)
    with zenoh.open(process.zenoh.config()) as session:
        op = Operator(session, keys)

        def on_signal(signum, frame):
            op._stop.set()

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
        op.declare()
        try:
            result = run_script(op, list(config.visits) if config.visits else None, config.duration)
            ok = all(v["reply"].get("ok") for v in result["visits"])
        finally:
            op.close()
    if config.report:
        with open(config.report, "w") as fh:
            json.dump(result, fh, indent=2)
    return 0 if ok else 3
