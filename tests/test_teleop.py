"""Master and slave as separate processes over Zenoh on loopback (multicast scouting off).

Every test starts its own processes on free ports under a unique session
name, and stops them (and its own Zenoh session) whatever happens.
"""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from device.errors import ProtocolError
from teleop.transport import protocol as P
from teleop.nodes.launcher import LaunchFile, ProcessSpec, Supervisor
from teleop.nodes.loopback import build_report, loopback, print_summary
from teleop.transport.session import ZenohOptions, free_port

ROOT = Path(__file__).resolve().parent.parent
SURFACE = np.array([0.18, 0.0, 0.03])
ZONE_B = SURFACE.copy()            # dragon-skin-30 at (u, v) = (0, 0) in the three-zones phantom
N = np.array([0.0, 0.0, -1.0])


class Harness:
    """master + slave processes, and a Zenoh session for the test (operator and observer)."""

    def __init__(self, tmp_path: Path, name: str):
        self.lf = LaunchFile("test", name, "127.0.0.1", False, [
            ProcessSpec("master", ["master", "--device", "sim", "--stats", "{run_dir}/master.json"]),
            ProcessSpec("slave", ["slave", "--device", "sim", "--phantom", "three-zones", "--stats", "{run_dir}/slave.json"]),
        ])
        self.log = open(tmp_path / f"{name}.log", "w")
        self.sup = Supervisor(self.lf, run_dir=tmp_path, session=name, stream=self.log)
        self.keys = P.Keys(name)
        self.events = []
        self.truth = []      # (receive time, sender t, normal force)
        self.master = []     # (sender t, |f_reflected|)
        self.estimates = []  # sender t
        self.status = P.Inbox(P.MsgType.STATUS)
        self.startup_rearms = 0
        self._lock = threading.Lock()

    def __enter__(self):
        self.sup.start()
        self.eps = list(self.sup.endpoints().values())
        self.z = zenoh.open(ZenohOptions("peer", (f"tcp/127.0.0.1:{free_port()}",), tuple(self.eps)).config())
        k = self.keys
        self._subs = [
            self.z.declare_subscriber(k.events, lambda s: self.events.append(json.loads(s.payload.to_bytes()))),
            self.z.declare_subscriber(k.truth, self._on_truth),
            self.z.declare_subscriber(k.master_state, self._on_master),
            self.z.declare_subscriber(k.estimate, self._on_estimate),
            self.z.declare_subscriber(k.status, self.status.on_sample),
        ]
        self.hand = P.Outbox(self.z.declare_publisher(k.hand), P.MsgType.HAND)
        self.goal = None
        self._stop = threading.Event()
        self._pub = threading.Thread(target=self._publish_hand, daemon=True)
        self._pub.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._pub.join(timeout=1)
        for s in self._subs:
            s.undeclare()
        self.z.close()
        self.sup.stop()
        self.log.close()

    def _on_truth(self, s):
        m = P.decode(s.payload.to_bytes())
        with self._lock:
            self.truth.append((time.monotonic(), m.t, float(N @ m.field("f_true"))))

    def _on_master(self, s):
        try:
            m = P.decode(s.payload.to_bytes(), P.MsgType.MASTER_STATE)
        except ProtocolError:   # the hostile-message test publishes garbage on this key
            return
        with self._lock:
            self.master.append((m.t, float(np.linalg.norm(m.field("f_reflected")))))

    def _on_estimate(self, s):
        m = P.decode(s.payload.to_bytes())
        with self._lock:
            self.estimates.append(m.t)

    def _publish_hand(self):
        while not self._stop.is_set():
            if self.goal is not None:
                self.hand.send([*self.goal, 300.0, 5.0, 1.0])
            time.sleep(0.005)

    def mode(self):
        msg, _ = self.status.latest()
        return None if msg is None else P.Mode(int(msg.field("mode")[0]))

    def wait_mode(self, mode, timeout=20.0):
        t_end = time.monotonic() + timeout
        while self.mode() != mode:
            assert time.monotonic() < t_end, f"slave mode {self.mode()} never became {mode.name}; log: {self.log.name}"
            time.sleep(0.02)

    def ensure_teleop(self, timeout=20.0):
        """TELEOP, re-arming a safe-hold that a start-up scheduling hiccup may have caused (counted)."""
        t_end = time.monotonic() + timeout
        while self.mode() != P.Mode.TELEOP:
            if self.mode() == P.Mode.SAFE_HOLD:
                self.startup_rearms += 1
                self.ask(self.keys.rearm)
            assert time.monotonic() < t_end, f"slave mode {self.mode()} never became TELEOP; log: {self.log.name}"
            time.sleep(0.05)
        self.events.clear()

    def press(self, depth: float = 8e-3, timeout: float = 15.0) -> float:
        """Move the master's hand so the slave presses zone B; returns the true normal force reached.

        The hand (300 N/m), the slave's tracking (300 N/m) and the tissue are springs in series, so
        the hand goal goes well below the surface for a fraction of a newton.  A safe-hold before contact (a
        loaded machine's stall, not what the tests look at) takes the hand back up, re-arms and presses again,
        counted in ``startup_rearms`` (at most 3 times)."""
        presses = 0
        while True:
            self.goal = ZONE_B - N * 0.01
            self.ensure_teleop()
            time.sleep(1.0)
            for s in np.linspace(0, 1, 60):
                self.goal = ZONE_B - N * 0.01 + N * (0.01 + depth) * s
                time.sleep(0.02)
            presses += 1
            t_end = time.monotonic() + timeout
            while self.mode() != P.Mode.SAFE_HOLD:
                with self._lock:
                    f = self.truth[-1][2] if self.truth else 0.0
                if f > 0.3:
                    return f
                assert time.monotonic() < t_end, f"no contact force (last {f:.3f} N); log: {self.log.name}"
                time.sleep(0.05)
            assert presses < 4, f"a safe-hold before contact in each of 4 presses; log: {self.log.name}"
            self.startup_rearms += 1

    def ask(self, key_expr, timeout=10.0):
        for r in self.z.get(key_expr, timeout=timeout):
            return json.loads((r.ok or r.err).payload.to_bytes())
        raise TimeoutError(key_expr)

    def safe_hold_event(self, timeout=3.0):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            for e in list(self.events):
                if e["type"] == "mode" and e["mode"] == "SAFE_HOLD":
                    return e
            time.sleep(0.02)
        raise AssertionError(f"no SAFE_HOLD event; events: {self.events[-5:]}")


def _silence_ms(event) -> float:
    # from the master's last published sample (its send time) to the slave's trip, both on this machine's
    # CLOCK_MONOTONIC: the whole silence, including the delivery of that last sample
    return 1e3 * (event["t"] - event["last_master_sample_t"])


def test_loopback_session_identifies_classifies_and_reflects(tmp_path):
    lf = tmp_path / "short.toml"
    src = (ROOT / "launch" / "loopback.toml").read_text()
    lf.write_text(src.replace('command = ["operator", "--report"', 'command = ["operator", "--visits", "A", "B", "--report"'))
    report = loopback(report_path=str(tmp_path / "r.json"), seed=4, launch_file=str(lf),
                      stream=open(tmp_path / "loopback.log", "w"))
    assert report["status"] == 0, (tmp_path / "loopback.log").read_text()[-3000:]
    zones = {z["label"]: z for z in report["zones"]}
    assert zones["A"]["ok"] and zones["B"]["ok"]
    assert zones["A"]["class"] == "ecoflex-gel" and zones["B"]["class"] == "dragon-skin-30"  # far apart: always right
    assert zones["B"]["differs_from_previous"]["differs"] is True
    assert zones["B"]["k_l_N_per_mm"] > 2 * zones["A"]["k_l_N_per_mm"]
    t = report["teleop"]
    assert t["max_reflected_force_N"] > 0.3          # the operator felt the tissue through the master
    assert t["reflected_vs_true_force_rms_N"] < 0.3  # N: reflected force follows the true contact force
    assert t["messages"]["slave_rejected"] == 0 and t["messages"]["master_rejected"] == 0
    rtt = t["round_trip_master_publish_to_estimate_arrival_us"]
    assert rtt["n"] > 1000 and rtt["p50"] < 20_000   # µs: a sanity bound on a loaded 2-core machine, not a benchmark


def test_loopback_duration_ends_the_session_when_it_says(tmp_path):
    # --duration S: the zones again and again, and the operator's script ends by S (no visit is started that
    # would not end by then); each visit it completed identified its zone
    duration = 22.0
    report = loopback(duration=duration, report_path=str(tmp_path / "r.json"), seed=5,
                      stream=open(tmp_path / "loopback.log", "w"))
    log = (tmp_path / "loopback.log").read_text()
    assert report["status"] == 0, log[-3000:]
    assert report["ended_by"] == "duration", log[-3000:]
    op = report["processes"]["operator"]
    # s: the script ends at the deadline (checked every 20 ms), counted from the operator's process start; the 3 s
    # allow a loaded machine to be late in stopping, far less than a visit (about 7 s) that should not have started
    assert duration - 0.1 <= op["seconds"] <= duration + 3.0, op["seconds"]
    # s: the session, from the supervisor's start to its end: the deadline, then the stop (at most 2 + 4 + 4 s)
    assert duration - 0.5 <= report["wall_time_s"] <= duration + 10.5, report["wall_time_s"]
    # every visit identified its zone, unless a safe-hold stopped it (a loaded machine's late cycles, after the
    # operator's one retry): that is the session's business, tested in test_shutdown, not the duration's
    zones = report["zones"]
    assert any(z["ok"] for z in zones), zones
    assert all(z["ok"] or z["stopped_by"] == "safe-hold" for z in zones), zones
    summary = io.StringIO()
    print_summary(report, summary)
    assert "(--duration reached" in summary.getvalue()


def test_operator_time_up_is_a_stop_not_an_error():
    from teleop.nodes.operator import Operator, Stopped, TimeUp

    op = Operator(None, P.Keys("t"))
    op.check("nothing")                       # no deadline: nothing happens
    op.deadline = time.monotonic() - 1e-3
    with pytest.raises(TimeUp):
        op.check("a reply")
    assert issubclass(TimeUp, Stopped)        # every wait and query ends on it, as on a stop request
    op.deadline = time.monotonic() + 60.0
    op.check("a reply")


def test_a_trip_is_reported_with_the_loops_stalls_around_it():
    from teleop.nodes.loopback import trip_context

    why = "no sample for 16.6 ms (timeout 14 ms, confirmed after 2 ms)"
    slave = {"recent_mode_changes": [{"t": 100.0, "from": "TELEOP", "to": "PALPATING", "why": ""},
                                     {"t": 100.5, "from": "PALPATING", "to": "SAFE_HOLD", "why": why},
                                     {"t": 200.0, "from": "TELEOP", "to": "SAFE_HOLD", "why": why}],
             "worst_late_starts": [{"late_ms": 6.0, "t": 50.0}]}
    # the master's loop woke 16.6 ms late 1 ms after the trip (its stall overlaps the silence), another stall
    # ended 40 ms before it (outside the 30 ms window), one began after it, one long before
    master = {"worst_late_starts": [{"late_ms": 16.6, "t": 100.501}, {"late_ms": 5.0, "t": 100.46},
                                    {"late_ms": 2.0, "t": 100.503}, {"late_ms": 9.0, "t": 10.0}],
              # the newest stalls: the worst one again (counted once), and one before the second trip that is not
              # among the session's five worst
              "recent_stalls": [{"late_ms": 16.6, "t": 100.501}, {"late_ms": 3.1, "t": 199.99}]}
    ctx = trip_context(master, slave)
    assert [c["t"] for c in ctx] == [100.5, 200.0] and ctx[0]["why"] == why
    assert ctx[0]["master_stalls_ms"] == [16.6] and ctx[0]["slave_stalls_ms"] == []
    assert ctx[1]["master_stalls_ms"] == [3.1] and ctx[1]["slave_stalls_ms"] == []
    assert trip_context({}, {}) == []   # a report without the slave's statistics (it crashed): nothing to say
    summary = io.StringIO()
    print_summary(build_report({"master": master, "slave": slave}, 0, 1.0, 0), summary)
    lines = [ln for ln in summary.getvalue().splitlines() if ln.startswith("  trip: ")]
    assert lines == [f"  trip: {why}; the master's loop stalled 16.6 ms then",
                     f"  trip: {why}; the master's loop stalled 3.1 ms then"], summary.getvalue()
    master.pop("recent_stalls")
    summary = io.StringIO()
    print_summary(build_report({"master": master, "slave": slave}, 0, 1.0, 0), summary)
    assert (f"  trip: {why}; the master's loop did not stall then (it stopped or died, or its samples were held up "
            "on the way)") in summary.getvalue()


@pytest.mark.parametrize("how", ["kill", "stop"])
def test_master_silence_during_contact_gives_latched_safe_hold(tmp_path, how):
    with Harness(tmp_path, f"wd-{how}-{os.getpid()}") as h:
        f_contact = h.press()
        assert f_contact < 1.5 + 0.1
        pid = h.sup.procs["master"].pid
        t_signal = time.monotonic()
        os.kill(pid, signal.SIGKILL if how == "kill" else signal.SIGSTOP)
        try:
            event = h.safe_hold_event()
            silence = _silence_ms(event)
            print(f"safe-hold after {silence:.1f} ms of master silence ({how})")
            assert silence <= 20.0                                 # safe-hold within 20 ms of master silence
            time.sleep(1.0)
            with h._lock:
                after = [f for rx, _, f in h.truth if rx > t_signal]
            assert after and max(after) <= 1.5 + 0.05              # the force never exceeds its limit (N)
            assert h.mode() == P.Mode.SAFE_HOLD
            if how == "stop":
                os.kill(pid, signal.SIGCONT)
                time.sleep(1.0)
                assert h.mode() == P.Mode.SAFE_HOLD                # latched: a returning master does not re-arm
                reply = h.ask(h.keys.rearm)
                assert reply["ok"], reply
                h.wait_mode(P.Mode.TELEOP, timeout=10.0)           # explicit re-arm, through re-sync
        finally:
            if how == "stop":
                try:
                    os.kill(pid, signal.SIGCONT)
                except ProcessLookupError:
                    pass


def test_master_fades_the_force_when_the_slave_dies(tmp_path):
    with Harness(tmp_path, f"fade-{os.getpid()}") as h:
        h.press()
        time.sleep(0.3)
        with h._lock:
            assert max(f for _, f in h.master[-100:]) > 0.2        # force is being reflected
        os.kill(h.sup.procs["slave"].pid, signal.SIGKILL)
        time.sleep(0.5)
        with h._lock:
            last_est = max(h.estimates)
            later = [(t, f) for t, f in h.master if t > last_est]
        zero = next(t for t, f in later if f == 0.0)
        assert zero - last_est <= 0.020                            # s, sender clocks of one machine


def test_hostile_messages_are_rejected_and_the_decoder_example_reads_the_stream(tmp_path):
    with Harness(tmp_path, f"hostile-{os.getpid()}") as h:
        h.ensure_teleop()
        rng = np.random.default_rng(7)
        bad = h.z.declare_publisher(h.keys.master_state, congestion_control=zenoh.CongestionControl.BLOCK)
        for i in range(200):
            kind = i % 4
            if kind == 0:
                payload = rng.bytes(int(rng.integers(0, 120)))
            elif kind == 1:
                payload = P.encode(P.MsgType.ESTIMATE, i, 0.0, np.zeros(23))      # wrong type for the key
            elif kind == 2:
                raw = bytearray(P.encode(P.MsgType.MASTER_STATE, 2**31, 0.0, np.zeros(12)))
                raw[20:28] = b"\x00\x00\x00\x00\x00\x00\xf8\x7f"                   # NaN
                payload = bytes(raw)
            else:
                payload = P.encode(P.MsgType.MASTER_STATE, 3, 0.0, np.zeros(12))   # stale sequence number
            bad.put(payload)
            time.sleep(0.002)
        time.sleep(0.5)
        status, _ = h.status.latest()
        assert status.field("rejected")[0] == 150                  # every malformed sample counted; the 50 stale ones dropped
        assert h.mode() == P.Mode.TELEOP                           # the control loop did not notice
        n0 = len(h.estimates)
        time.sleep(0.3)
        assert len(h.estimates) - n0 > 150                          # and keeps publishing at ~1 kHz
        bad.undeclare()
        # the third-party decoder: plain zenoh + struct, no palpate import
        cmd = [sys.executable, str(ROOT / "examples" / "decode_stream.py"), "--session", h.keys.session, "--count", "60", "--json"]
        for ep in h.eps:
            cmd += ["--connect", ep]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=30, env={**os.environ, "PYTHONPATH": ""},
                             cwd=tmp_path)
        assert out.returncode == 0, out.stderr
        lines = [json.loads(x) for x in out.stdout.splitlines()]
        types = {x["type"] for x in lines}
        assert {"MASTER_STATE", "SLAVE_STATE", "ESTIMATE"} <= types
        est = next(x for x in lines if x["type"] == "ESTIMATE")
        assert len(est["f"]) == 3 and all(np.isfinite(est["f"]))


def test_the_zones_listing_is_the_kept_json_joined():
    """The slave keeps its zone entries as compact JSON (bounded memory) and the zones reply joins them: it
    parses back to the entries, in order, under the reply document's fields."""
    from device.backends.sim import SimConfig, SimulatedOmni
    from teleop.nodes.slave import Slave, SlaveConfig

    rng = np.random.default_rng(2)
    sim = SimulatedOmni(SimConfig())
    slave = Slave(None, P.Keys("listing"), sim, SlaveConfig(), sim=sim)
    try:
        zones = [{"id": f"zone-{i}", "label": "A", "k": float(rng.uniform(100, 900)), "note": "ü \" ,]}"}
                 for i in range(1, 4)]
        for z in zones:
            slave.zone_json.append(json.dumps(z, separators=(",", ":")).encode())
        doc = json.loads(slave.zone_listing())
        assert doc["schema_version"] == 1 and doc["library"] == slave.zones.library_path
        assert doc["zones"] == zones and slave.zone_entries == zones
    finally:
        slave.zones.close()


def test_a_palpation_stopped_by_safe_hold_is_answered_with_a_structured_reason():
    """The identify reply of a palpation that safe-hold stopped says so in a field (the operator re-asks on it)."""
    from device.backends.sim import SimConfig, SimulatedOmni
    from teleop.nodes.slave import Slave, SlaveConfig

    sim = SimulatedOmni(SimConfig())
    slave = Slave(None, P.Keys("aborted"), sim, SlaveConfig(), sim=sim)
    try:
        slave.machine.on_palpation_aborted("token", "safe-hold: no sample for 17.0 ms")
        token, reply = slave.results.get_nowait()
        assert token == "token"
        assert reply["ok"] is False and reply["stopped_by"] == "safe-hold" and reply["error"].startswith("safe-hold")
    finally:
        slave.zones.close()
