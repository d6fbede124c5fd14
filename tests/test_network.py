"""Sessions across an impaired link (palpate link between master and slave): the main job with delay and jitter,
the report's network and passivity sections, and a cut link still giving safe-hold within the configured bound."""

from __future__ import annotations

import json
import os
import signal
import time

import zenoh

from teleop.nodes.launch_file import LaunchFile, LinkSpec, ProcessSpec, with_link
from teleop.nodes.launcher import Supervisor
from teleop.nodes.loopback import loopback
from teleop.transport import protocol as P
from teleop.transport.session import ZenohOptions, free_port


def test_the_main_job_through_a_delayed_jittery_link_identifies_and_reports_the_network(tmp_path):
    log = tmp_path / "loopback.log"
    report = loopback(seed=4, stream=open(log, "w"), run_dir=tmp_path / "run", delay=0.020, jitter=0.002,
                      operator=["--visits", "A", "B"])
    assert report["status"] == 0, log.read_text()[-3000:]
    zones = {z["label"]: z for z in report["zones"]}
    assert zones["A"]["class"] == "ecoflex-gel" and zones["B"]["class"] == "dragon-skin-30"   # far apart: always right
    net = report["network"]
    assert net["configured"] == {"delay_ms": 20.0, "jitter_ms": 2.0, "loss_percent": 0.0, "link": "tcp",
                                 "impairments_after_s": 0.0, "watchdog_ms": 18.0, "fade_ms": [9.0, 19.0]}
    rtt = net["round_trip_ms"]
    assert rtt["n"] > 500 and rtt["p50"] >= 40.0 - 2.0       # two 20 ms hops (less at most the ±2 ms jitter)
    fwd = net["link"]["link"]["forward"]
    assert fwd["out"] > 5000 and fwd["dropped"] == 0          # the master's 1 kHz stream crossed the link, all of it
    assert fwd["delay_ms"]["p50"] >= 20.0
    pas = report["passivity"]
    for side in ("master", "slave"):
        assert pas[side]["controller"] is True
        assert pas[side]["min_observed_energy_J"] >= -1e-3 - 1e-9   # W ≥ −(the jump tolerance): passive
    assert pas["master"]["energy_in_J"] > 0 and pas["slave"]["energy_out_J"] > 0   # energy did cross the network
    assert pas["contact_oscillation"]["samples"] > 0


def test_a_cut_link_gives_safe_hold_within_the_configured_bound(tmp_path):
    """A 10 ± 2 ms link and the watchdog set for it (14 + 2 × 2 = 18 ms): freezing the link (SIGSTOP: nothing
    crosses it any more, as when a cable is pulled) gives safe-hold within 18 + 2 ms of confirmation + two
    periods + 2 ms of scheduling margin of the last master sample's arrival (the slave's own clock)."""
    name = f"cut{os.getpid()}"
    lf = LaunchFile("test", name, "127.0.0.1", False, [
        ProcessSpec("master", ["master", "--device", "sim", "--fade-ms", "9", "19", "--stats", "{run_dir}/master.json"]),
        ProcessSpec("slave", ["slave", "--device", "sim", "--phantom", "three-zones", "--watchdog-ms", "18",
                              "--stats", "{run_dir}/slave.json"]),
    ])
    lf = with_link(lf, LinkSpec(between=("master", "slave"), delay=(0.010, 0.010), jitter=(0.002, 0.002)))
    log = open(tmp_path / "session.log", "w")
    sup = Supervisor(lf, run_dir=tmp_path, session=name, stream=log)
    keys = P.Keys(name)
    events: list[dict] = []
    status = P.Inbox(P.MsgType.STATUS)
    link_pid = None
    z = None
    sup.start()
    try:
        # the test's own session joins the slave only (through the master it could carry the stream round the link)
        conf = ZenohOptions("peer", (f"tcp/127.0.0.1:{free_port()}",), (sup.endpoints()["slave"],)).config()
        z = zenoh.open(conf)
        subs = [z.declare_subscriber(keys.events, lambda s: events.append(json.loads(s.payload.to_bytes()))),
                z.declare_subscriber(keys.status, status.on_sample)]
        t_end = time.monotonic() + 60.0
        while True:   # TELEOP (a start-up hiccup's safe-hold is re-armed, as an operator would)
            msg, _ = status.latest()
            mode = None if msg is None else P.Mode(int(msg.field("mode")[0]))
            if mode is P.Mode.TELEOP:
                break
            if mode is P.Mode.SAFE_HOLD:
                list(z.get(keys.rearm, timeout=10.0))
            assert time.monotonic() < t_end, f"the slave never reached TELEOP (mode {mode}); log: {log.name}"
            time.sleep(0.05)
        time.sleep(1.0)   # a second of healthy streaming through the link: no trip from its jitter
        assert not [e for e in events if e.get("type") == "mode" and e.get("mode") == "SAFE_HOLD"], events[-3:]
        link_pid = sup.procs["link"].pid
        os.kill(link_pid, signal.SIGSTOP)
        t_end = time.monotonic() + 5.0
        hold = None
        while hold is None and time.monotonic() < t_end:
            hold = next((e for e in list(events) if e.get("type") == "mode" and e.get("mode") == "SAFE_HOLD"), None)
            time.sleep(0.02)
        assert hold is not None, f"no safe-hold after the link was cut; events: {events[-5:]}"
        assert hold["trip"] == "silent"
        assert hold["silence_s"] <= 0.018 + 0.002 + 0.002 + 0.002, hold   # s, on the slave's clock
        for s in subs:
            s.undeclare()
    finally:
        if link_pid is not None:
            os.kill(link_pid, signal.SIGCONT)
        if z is not None:
            z.close()
        sup.stop()
        log.close()
