"""MCAP recording, reading, replay and plots (teleop/record/, teleop/cli/record.py, teleop/cli/plot.py).

The live round trip records a session from an emulated slave (the simulated
Omni on a tissue phantom with the online FTO, publishing SLAVE_STATE with
q_k and the torque applied at cycle k, ESTIMATE with the online estimates,
TRUTH, events and a ``sim/scene`` queryable) through ``palpate record`` in a
child process stopped by SIGTERM, then re-runs the FTO offline on
``joint_log_from_recording`` and compares.  Zenoh: loopback TCP, peer mode,
multicast scouting off, ports from ``teleop.transport.session.free_port()``.
"""

from __future__ import annotations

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

from device.errors import DataFormatError
from teleop.transport import protocol as P
from teleop.transport.query import try_ask
from teleop.transport.session import ZenohOptions, free_port
from teleop.record.adapters import joint_log_from_recording, palpation_records_from_recording
from teleop.record.reader import read_recording
from teleop.record.recorder import record
from teleop.record.replay import replay
from teleop.record.schema import ALIVE_STREAM, BINARY_ENCODING, RAW_ENCODING, SCENE_ATTACHMENT, ZONES_STREAM, binary_schema
from teleop.record.writer import RecordingWriter

ROOT = Path(__file__).resolve().parents[1]
DT = 1e-3
N_SAMPLES = 1500
#: online vs offline estimates: the same float64 inputs through the same code, so they agree to rounding
TOL = 1e-9


def _conf(listen=(), connect=()):
    return ZenohOptions(listen=tuple(listen), connect=tuple(connect)).config()


# ---------------------------------------------------------------- the emulated slave
def emulate_slave(conf, session: str, n: int, ready: threading.Event, result: dict, match_timeout: float = 20.0,
                  seed: int = 0) -> None:
    """The simulated Omni presses a phantom under a Cartesian PD while the FTO runs, publishing like the slave.

    Waits (up to ``match_timeout``) until every stream has a subscriber, so
    nothing is published into the void; stores what it sent in ``result``.
    """
    from device.tissue.materials import get_material
    from device.models.by_name import make_model
    from device.backends.sim import SimConfig, SimulatedOmni
    from device.tissue.laws import TissueSurface, Zone
    from estimation.observers.interface import make_observer

    surface = TissueSurface(point=(0.18, 0.0, 0.03), normal=(0, 0, -1),
                            zones=[Zone("B", get_material("dragon-skin-30"), (0.0, 0.0), 0.02)], seed=seed)
    sim = SimulatedOmni(SimConfig(seed=seed, dt=DT), environments=[surface])
    model = make_model("rigid", for_simulator=True)
    obs = make_observer("fto", model, DT)
    kin = sim.kinematics
    keys = P.Keys(session)
    scene = {"schema_version": 1, "surface": {"point": [0.18, 0.0, 0.03], "normal": [0.0, 0.0, -1.0]},
             "tangents": [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0]],
             "zones": [{"name": "B", "material": "dragon-skin-30", "center_uv": [0.0, 0.0], "center": [0.18, 0.0, 0.03],
                        "radius": 0.02, "color": [0.35, 0.45, 0.85]}],
             "master_to_slave": {"offset": [0.0, 0.0, 0.0], "scale": 1.0}}
    dd = zenoh.CongestionControl.DROP  # as the slave publishes its 1 kHz streams
    with zenoh.open(conf) as z:
        pubs = {"state": z.declare_publisher(keys.slave_state, congestion_control=dd),
                "estimate": z.declare_publisher(keys.estimate, congestion_control=dd),
                "truth": z.declare_publisher(keys.truth, congestion_control=dd),
                "events": z.declare_publisher(keys.events)}
        out_state = P.Outbox(pubs["state"], P.MsgType.SLAVE_STATE)
        out_est = P.Outbox(pubs["estimate"], P.MsgType.ESTIMATE)
        out_truth = P.Outbox(pubs["truth"], P.MsgType.TRUTH)

        def on_scene(query):
            query.reply(query.key_expr, json.dumps(scene).encode())
            query.drop()

        qscene = z.declare_queryable(keys.scene, on_scene)
        ready.set()
        deadline = time.monotonic() + match_timeout
        while not all(p.matching_status.matching for p in pubs.values()):
            if time.monotonic() > deadline:
                result["error"] = "no subscriber matched the emulated slave's publishers"
                return
            time.sleep(0.01)
        above = np.array([0.18, 0.0, 0.03 + 0.004])
        bottom = np.array([0.18, 0.0, 0.03 - 0.003])
        f_online, tau_sent, q_sent = [], [], []
        with sim:
            tau_prev = np.zeros(3)
            p0 = kin.fk(sim.read().q)
            t0 = time.monotonic()
            for k in range(n):
                st = sim.read()
                est = obs.update(st.q, tau_prev, st.t)
                s = min(1.0, k / (0.6 * n))
                p_d = p0 + (above - p0) * min(1.0, 4 * s) if s < 0.25 else above + (bottom - above) * (s - 0.25) / 0.75
                p, J = kin.fk_and_J(st.q)
                tau = model.g(st.q) + J.T @ (300.0 * (p_d - p) - 3.0 * est.v)
                applied = sim.write(tau)
                fd = 0.5 if k > n // 2 else 0.0
                out_state.send(np.r_[st.q, applied, fd])
                out_est.send(np.r_[est.f, est.v, est.tau_e, est.qd, 0.0, 0.0, est.q, est.zeta if est.zeta is not None else np.zeros(3), np.zeros(3)],
                             flags=int(est.flags) & 0xFFFF)
                truth = sim.ground_truth()
                out_truth.send(np.r_[truth.force_on_env, truth.p])
                f_online.append(np.r_[est.f, est.v, est.tau_e, est.qd])
                tau_sent.append(applied)
                q_sent.append(st.q)
                tau_prev = applied
                delay = t0 + (k + 1) * DT - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
        rec = {"t": [0.001 * i for i in range(50)], "x": [-0.03 + 1e-4 * i for i in range(50)],
               "v": [-0.1] * 50, "f": [0.02 * i for i in range(50)], "f_desired": [0.5] * 50}
        pubs["events"].put(json.dumps({"schema_version": 1, "type": "mode", "t": P.now(), "mode": "PALPATING"}).encode())
        pubs["events"].put(json.dumps({"schema_version": 1, "type": "identification", "t": P.now(),
                                       "zone": {"id": "zone-1", "label": "B", "position": [0.18, 0.0, 0.03],
                                                "class": "dragon-skin-30", "probabilities": {"dragon-skin-30": 0.9}},
                                       "normal": [0.0, 0.0, -1.0], "x0": -0.03, "record": rec}).encode())
        time.sleep(0.3)  # let the last samples leave before the session closes
        qscene.undeclare()
    result.update(sent={"slave/state": out_state.sent, "slave/estimate": out_est.sent, "sim/truth": out_truth.sent,
                        "slave/events": 2},
                  online=np.array(f_online), tau=np.array(tau_sent), q=np.array(q_sent))


def _wait_line(proc, prefix: str, timeout: float) -> str:
    """Read the child's stdout until a line starting with ``prefix`` (raises after ``timeout`` s)."""
    out: list[str] = []
    found = threading.Event()

    def pump():
        for line in proc.stdout:
            out.append(line)
            if line.startswith(prefix):
                found.set()
                return

    th = threading.Thread(target=pump, daemon=True)
    th.start()
    if not found.wait(timeout):
        raise AssertionError(f"the child did not print {prefix!r} within {timeout} s; output so far: {''.join(out)!r}")
    return out[-1]


@pytest.fixture(scope="module")
def live_recording(tmp_path_factory):
    """A recording of the emulated slave made by `palpate record` in a child process, stopped by SIGTERM."""
    path = tmp_path_factory.mktemp("rec") / "session.mcap"
    port = free_port()
    session = f"rec{os.getpid()}"
    ready, result = threading.Event(), {}
    emu = threading.Thread(target=emulate_slave, args=(_conf(listen=[f"tcp/127.0.0.1:{port}"]), session, N_SAMPLES,
                                                       ready, result), daemon=True)
    emu.start()
    assert ready.wait(20), "the emulated slave's session did not open"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "teleop.cli", "record", "--session", session,
                             "--connect", f"tcp/127.0.0.1:{port}", "-o", str(path), "--poll-zones", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    try:
        _wait_line(proc, "recording ", 30)
        emu.join(60)
        assert not emu.is_alive(), "the emulated slave did not finish"
        assert "error" not in result, result.get("error")
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 0, f"palpate record exited with {proc.returncode}: {err}"
    return path, result, out


def test_recording_round_trip_reproduces_the_online_estimates(live_recording):
    """No sample is lost, and the offline FTO on the recorded joint log reproduces the online FTO to ≤ 1e-9."""
    from estimation.offline import run_offline

    path, sent, out = live_recording
    assert path.exists() and not path.with_name(path.name + ".part").exists()
    rec = read_recording(path)
    for name, n in sent["sent"].items():
        s = rec.stream(name)
        assert len(s) == n, f"{name}: recorded {len(s)} of {n} sent"
        assert s.lost == 0 and s.stale == 0 and s.rejected == 0, name
    # losses are visible as sequence gaps: the recorded MCAP sequence is the sender's
    st = rec.stream("slave/state")
    assert np.array_equal(st.seq, np.arange(len(st)))
    # log time (receive) is after the sender's publish time, same clock on one machine, within a second
    lat = st.log_time - st.publish_time
    assert np.all(lat > 0) and np.all(lat < 1.0)
    log = joint_log_from_recording(path)
    assert np.array_equal(log.q, sent["q"]) and np.array_equal(log.tau, sent["tau"])
    offline = run_offline(log, "fto", "rigid", dt=DT)
    est = rec.stream("slave/estimate")
    online = np.column_stack([est.field("f"), est.field("v"), est.field("tau_e"), est.field("qd")])
    assert np.array_equal(online, sent["online"])  # the recorded estimates are bit-exact
    off = np.column_stack([offline[:, 9:12], offline[:, 6:9], offline[:, 3:6], offline[:, 0:3]])
    assert np.max(np.abs(off - online)) <= TOL
    assert np.max(np.abs(est.field("f"))) > 0.1, "the emulated press should produce a contact force"
    assert rec.scene is not None and rec.scene["zones"][0]["name"] == "B"
    assert [e["type"] for e in rec.events()] == ["mode", "identification"]
    (pal,) = palpation_records_from_recording(rec)
    from teleop.control.palpation import PalpationConfig

    assert pal.transient == PalpationConfig().transient  # from the event, or the default when it has none
    alive = rec.streams.get(ALIVE_STREAM)
    assert alive is not None and any(m["role"] == "recorder" for m in alive.messages)
    stats = json.loads(rec.metadata["palpate.stats"]["channels"])
    assert stats[st.topic]["lost"] == 0 and stats[st.topic]["messages"] == len(st)
    assert "slave/state" in out and "lost" not in out


def test_observe_cli_accepts_the_recording(live_recording, tmp_path):
    from teleop.cli import main

    path, _, _ = live_recording
    out = tmp_path / "est.csv"
    assert main(["observe", str(path), "--dt", "0.001", "-o", str(out)]) == 0
    rows = out.read_text().splitlines()
    assert len(rows) == N_SAMPLES + 1 and rows[0].startswith("t,q1,q2,q3")


def test_replay_republishes_with_the_original_timing(live_recording):
    """Replayed at 3x: every message arrives once, in order per stream, in a third of the recorded time (±35 %)."""
    path, sent, _ = live_recording
    rec = read_recording(path)
    port = free_port()
    session = f"replay{os.getpid()}"
    got: dict[str, list] = {}
    lock = threading.Lock()

    def on_sample(sample):
        with lock:
            got.setdefault(str(sample.key_expr), []).append((time.monotonic(), sample.payload.to_bytes()))

    stop = threading.Event()
    with zenoh.open(_conf(listen=[f"tcp/127.0.0.1:{port}"])) as z:
        sub = z.declare_subscriber(f"palpate/{session}/**", on_sample)
        res = {}
        t_started = time.monotonic()
        th = threading.Thread(target=lambda: res.update(s=replay(
            _conf(connect=[f"tcp/127.0.0.1:{port}"]), path, session=session, speed=3.0, stop=stop, wait=10.0)))
        th.start()
        th.join(60)
        stop.set()
        time.sleep(0.3)
        sub.undeclare()
    assert not th.is_alive()
    summary = res["s"]
    st = rec.stream("slave/state")
    key = f"palpate/{session}/slave/state"
    assert len(got[key]) == len(st)
    assert summary.messages == sum(len(s) for n, s in rec.streams.items() if n not in (ZONES_STREAM, ALIVE_STREAM))
    seqs = [P.decode(d).seq for _, d in got[key]]
    assert seqs == sorted(seqs) == list(st.seq)
    # the pacing: a sample is never sent before its log time / speed after the first one (a replay that
    # ignored the timing would send all of them within a few ms), and the whole replay does not lag by
    # more than a generous 5 s.  Measured one-sidedly on purpose: the receiving callbacks share this
    # process's GIL, so arrivals can be late and bunched on a loaded machine, never early.
    rec_span = st.log_time[-1] - st.log_time[0]
    rx = [t for t, _ in got[key]]
    assert rx[-1] - t_started >= rec_span / 3.0 - 1e-3
    assert rx[-1] - t_started <= rec_span / 3.0 + 5.0
    events = [json.loads(d) for _, d in got[f"palpate/{session}/slave/events"]]
    assert [e["type"] for e in events] == ["mode", "identification"]


def test_replay_serves_the_recorded_scene(live_recording):
    path, _, _ = live_recording
    port = free_port()
    session = f"scene{os.getpid()}"
    stop = threading.Event()
    with zenoh.open(_conf(listen=[f"tcp/127.0.0.1:{port}"])) as z:
        th = threading.Thread(target=replay, args=(_conf(connect=[f"tcp/127.0.0.1:{port}"]), path),
                              kwargs=dict(session=session, speed=0.2, stop=stop), daemon=True)
        th.start()
        doc = None
        deadline = time.monotonic() + 15
        while doc is None and time.monotonic() < deadline:
            doc = try_ask(z, P.Keys(session).scene, 0.5)
        stop.set()
        th.join(15)
    assert not th.is_alive()
    assert doc is not None and doc["zones"][0]["material"] == "dragon-skin-30"


def test_plot_writes_the_figures_of_the_recording(live_recording, tmp_path):
    from teleop.cli import main

    path, _, _ = live_recording
    assert main(["plot", str(path), "-o", str(tmp_path / "figs")]) == 0
    names = sorted(p.name for p in (tmp_path / "figs").glob("*.png"))
    assert names == ["force.png", "identification_00_B.png", "indentation_00_B.png"]
    assert all((tmp_path / "figs" / n).stat().st_size > 10_000 for n in names)


# ---------------------------------------------------------------- recordings written directly
def _synthetic(path: Path, session: str = "synth", *, k_l: float = 400.0, b_l: float = 2.0, rng=None,
               events: bool = True, slave: bool = True) -> Path:
    """A recording with slave/master/estimate/truth streams and one identification event (known linear law)."""
    rng = rng or np.random.default_rng(0)
    t0 = 1_000_000_000
    with RecordingWriter(path, session) as w:
        for k in range(300):
            tk = 10.0 + k * DT
            q = np.array([0.0, 0.45, -1.55]) + 1e-3 * np.sin(k / 50.0)
            f = np.array([0.0, 0.0, -min(1.0, k / 200.0)])
            if slave:
                w.add(f"palpate/{session}/slave/state", P.encode(P.MsgType.SLAVE_STATE, k, tk, np.r_[q, 0.1, 0.2, 0.3, 0.5]),
                      t0 + k * 1_000_000 + 50_000)
            w.add(f"palpate/{session}/slave/estimate",
                  P.encode(P.MsgType.ESTIMATE, k, tk, np.r_[f + rng.normal(0, 0.01, 3), np.zeros(9), 0, 0, np.zeros(9)]),
                  t0 + k * 1_000_000 + 60_000)
            w.add(f"palpate/{session}/sim/truth", P.encode(P.MsgType.TRUTH, k, tk, np.r_[f, 0.18, 0.0, 0.03]),
                  t0 + k * 1_000_000 + 70_000)
            w.add(f"palpate/{session}/master/state", P.encode(P.MsgType.MASTER_STATE, k, tk, np.r_[q, np.zeros(3), -f, np.zeros(3)]),
                  t0 + k * 1_000_000 + 80_000)
        if events:
            t = np.arange(0.0, 2.0, DT)
            delta = 3e-3 * (1 - np.exp(-t / 0.4))
            v = np.gradient(delta, t)
            x0 = 0.012
            f = k_l * delta + b_l * v + rng.normal(0.0, 0.005, t.size)
            ev = {"schema_version": 1, "type": "identification", "t": 12.0, "normal": [0, 0, -1], "x0": x0,
                  "transient": 0.2,
                  "zone": {"id": "zone-1", "label": "left", "position": [0.18, 0.0, 0.03], "class": "dragon-skin-30",
                           "probabilities": {"dragon-skin-30": 0.8, "ecoflex-gel": 0.2},
                           "linear": {"params": {"k_l": k_l, "b_l": b_l}, "stderr": {"k_l": 1.0, "b_l": 0.1}}},
                  "record": {"t": t.tolist(), "x": (x0 + delta).tolist(), "v": v.tolist(), "f": f.tolist(),
                             "f_desired": np.full(t.size, 0.8).tolist()}}
            w.add(f"palpate/{session}/slave/events", json.dumps(ev).encode(), t0 + 400_000_000)
        w.add_attachment(SCENE_ATTACHMENT, json.dumps({"schema_version": 1, "surface": {"point": [0.18, 0, 0.03],
                                                                                           "normal": [0, 0, -1]}}).encode())
    return path


def test_binary_schema_describes_the_wire_layout():
    rng = np.random.default_rng(1)
    for mtype in P.MsgType:
        schema = binary_schema(mtype)
        lay = schema["x-palpate-layout"]
        values = rng.uniform(-1, 1, P.COUNTS[mtype])
        data = P.encode(mtype, 7, 1.5, values, flags=3)
        assert lay["length"] == len(data)
        head = {h["name"]: h for h in lay["header"]}
        assert data[head["type"]["offset"]] == int(mtype)
        assert int.from_bytes(data[4:8], "little") == 7
        i = 0
        for block in lay["values"]:
            got = np.frombuffer(data, "<f8", count=block["count"], offset=block["offset"])
            assert np.array_equal(got, values[i : i + block["count"]])
            assert schema["properties"][block["name"]]["x-unit"] == block["unit"]
            i += block["count"]
        json.dumps(schema)  # serialisable


def test_writer_channels_encodings_and_loss_detection(tmp_path):
    path = tmp_path / "a.mcap"
    with RecordingWriter(path, "s") as w:
        for seq in (0, 1, 2, 5, 5, 6):  # 3, 4 lost; 5 repeated
            w.add("palpate/s/slave/state", P.encode(P.MsgType.SLAVE_STATE, seq, 1.0 + seq * DT, np.zeros(7)),
                  2_000_000_000 + seq * 1_000_000)
        w.add("palpate/s/slave/state", b"garbage", 2_100_000_000)
        w.add("palpate/s/slave/events", b'{"schema_version": 1, "type": "fault", "t": 1.0, "error": "x"}', 2_000_000_000)
        w.add("palpate/s/custom/thing", b"\x00\x01", 2_000_000_000)
        assert w.stats["palpate/s/slave/state"].lost == 2 and w.stats["palpate/s/slave/state"].stale == 1
    assert not (tmp_path / "a.mcap.part").exists()
    rec = read_recording(path)
    s = rec.stream("slave/state")
    assert (len(s), s.lost, s.stale, s.rejected) == (5, 2, 1, 1)
    assert s.encoding == BINARY_ENCODING and list(s.seq) == [0, 1, 2, 5, 6]
    assert np.allclose(s.publish_time, s.t) and s.field("q").shape == (5, 3) and s.field("f_desired").shape == (5,)
    assert rec.streams["slave/events"].encoding == "json" and rec.events("fault")[0]["error"] == "x"
    assert rec.streams["custom/thing"].encoding == RAW_ENCODING
    assert rec.session == "s" and rec.metadata["palpate"]["key_prefix"] == "palpate/s/"


def test_joint_log_follows_the_jointlog_convention(tmp_path):
    path = _synthetic(tmp_path / "s.mcap")
    log = joint_log_from_recording(path)
    assert log.t.size == 300 and np.allclose(np.diff(log.t), DT)
    assert np.allclose(log.tau, [0.1, 0.2, 0.3])


def test_palpation_records_feed_identify(tmp_path, capsys):
    """`palpate identify REC.mcap` refits the recorded palpation: k_l within 2 % of the law that made it."""
    from teleop.cli import main

    path = _synthetic(tmp_path / "s.mcap", k_l=400.0, rng=np.random.default_rng(3))
    pals = palpation_records_from_recording(path)
    assert len(pals) == 1
    p = pals[0]
    assert p.name == "left" and p.x0 == pytest.approx(0.012) and p.transient == pytest.approx(0.2)
    assert p.fits["linear"]["parameter_names"] == ["k_l", "b_l"] and p.fits["linear"]["theta"][0] == 400.0
    out = tmp_path / "ident.json"
    assert main(["identify", str(path), "--model", "linear", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    res = doc["results"][0]
    assert res["x0_method"] == "given" and res["x0"] == pytest.approx(0.012)
    assert res["theta"][0] == pytest.approx(400.0, rel=0.02)
    assert main(["identify", str(path), "--palpation", "3"]) == 2
    assert "holds palpations 0..0" in capsys.readouterr().err


def test_plot_of_a_synthetic_recording(tmp_path):
    from teleop.record.plots import plot_recording

    written = plot_recording(_synthetic(tmp_path / "s.mcap"), tmp_path / "figs")
    assert sorted(p.name for p in written) == ["force.png", "identification_00_left.png", "indentation_00_left.png"]


def test_reading_loads_no_session_control_or_zenoh_code():
    """Importing the reading API (teleop.record: schema, writer, reader, adapters) loads none of the live parts.

    The import-linter contract checks the static imports of the schema, writer and reader; this checks what a
    fresh interpreter actually loads, package __init__ included: zero modules of Zenoh, sessions, queries,
    processes, control, the command line or classification.
    """
    live = ("zenoh", "classification", "teleop.control", "teleop.nodes", "teleop.cli", "teleop.transport.session",
            "teleop.transport.query")
    code = ("import sys, teleop.record, teleop.record.reader, teleop.record.adapters; "
            f"print(' '.join(m for m in sys.modules if any(m == p or m.startswith(p + '.') for p in {live!r})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == []


@pytest.mark.parametrize("kind", ["missing", "part", "empty", "text", "truncated", "corrupt", "foreign"])
def test_wrong_files_are_clear_errors(tmp_path, kind):
    from mcap.writer import Writer

    good = _synthetic(tmp_path / "good.mcap")
    path = tmp_path / f"{kind}.mcap"
    expect = {"missing": "no such file", "part": ".part exists", "empty": "empty file", "text": "not an MCAP file",
              "truncated": "truncated", "corrupt": "corrupt", "foreign": "not a palpate recording"}[kind]
    data = good.read_bytes()
    if kind == "part":
        (tmp_path / f"{kind}.mcap.part").write_bytes(data[:100])
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "text":
        path.write_text("t,q1,q2,q3\n0,0,0,0\n")
    elif kind == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif kind == "corrupt":
        b = bytearray(data)
        mid = len(b) // 3
        b[mid : mid + 64] = bytes(64)
        path.write_bytes(bytes(b))
    elif kind == "foreign":
        with open(path, "wb") as fh:
            w = Writer(fh)
            w.start(profile="ros2", library="test")
            sid = w.register_schema("x", "jsonschema", b"{}")
            cid = w.register_channel("/camera", "json", sid)
            w.add_message(cid, log_time=1, data=b"{}", publish_time=1)
            w.finish()
    with pytest.raises(DataFormatError) as err:
        read_recording(path)
    msg = str(err.value)
    assert str(path) in msg and expect in msg, msg


def test_missing_streams_and_cli_errors(tmp_path, capsys):
    from teleop.cli import main

    path = _synthetic(tmp_path / "noslave.mcap", slave=False)
    with pytest.raises(DataFormatError, match=r"no slave/state messages \(it holds: .*slave/estimate"):
        joint_log_from_recording(path)
    assert main(["plot", str(tmp_path / "nope.mcap")]) == 2
    err = capsys.readouterr().err
    assert "palpate plot: error:" in err and "nope.mcap: no such file" in err
    assert main(["observe", str(path), "-o", str(tmp_path / "x.csv")]) == 2
    assert "no slave/state messages" in capsys.readouterr().err


def test_record_in_process_stops_on_event(tmp_path):
    """record() returns when its stop event is set and leaves a complete file, with the scene attached."""
    port = free_port()
    session = f"inproc{os.getpid()}"
    scene = {"schema_version": 1, "surface": {"point": [0, 0, 0], "normal": [0, 0, -1]}, "zones": []}
    stop = threading.Event()
    path = tmp_path / "r.mcap"
    with zenoh.open(_conf(listen=[f"tcp/127.0.0.1:{port}"])) as z:
        keys = P.Keys(session)

        def on_scene(q):
            q.reply(q.key_expr, json.dumps(scene).encode())
            q.drop()

        qs = z.declare_queryable(keys.scene, on_scene)
        pub = z.declare_publisher(keys.status)
        out = P.Outbox(pub, P.MsgType.STATUS)
        res = {}
        th = threading.Thread(target=lambda: res.update(s=record(_conf(connect=[f"tcp/127.0.0.1:{port}"]), session,
                                                                   path, stop=stop, poll_zones=0)))
        th.start()
        deadline = time.monotonic() + 15
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        for _ in range(20):
            out.send([1.0, 0, 0, 0, 0, 2], flags=1)
            time.sleep(0.01)
        time.sleep(1.2)  # the scene query runs within the first second
        stop.set()
        th.join(20)
        qs.undeclare()
    assert not th.is_alive()
    rec = read_recording(path)
    assert len(rec.stream("slave/status")) == 20 and rec.scene == scene
    assert res["s"].scene and res["s"].lost == 0


#: every decoded channel a loopback session's Foxglove view carries
FOXGLOVE_TOPICS = {"/slave/estimate", "/sim/truth", "/master/state", "/slave/state", "/slave/status", "/operator/hand",
                   "/slave/palpation", "/slave/identification", "/master/joint_states", "/slave/joint_states", "/tf",
                   "/scene/arms", "/scene/tissue", "/log"}


def test_a_recorded_loopback_session_round_trips(tmp_path):
    """Record a short loopback session with a Foxglove client watching it (``--foxglove``); read the recording back,
    re-run the FTO offline: the online estimates, to float tolerance; and the force the client was served is the
    recorded one.

    The recorder may join after the slave's first cycles, so the offline FTO is resumed from the first recorded
    estimate (its q̂, q̂̇, ζ̂ are the observer's whole state) and then fed the recorded (q_k, τ_{k−1}).
    """
    from device.models.by_name import make_model
    from estimation.observers.fto import FiniteTimeObserver
    from foxglove_client import FoxgloveClient, UrlWatcher
    from teleop.nodes.loopback import loopback

    lf = tmp_path / "one.toml"
    lf.write_text((ROOT / "launch" / "loopback.toml").read_text().replace(
        'command = ["operator", "--report"', 'command = ["operator", "--visits", "B", "--report"'))
    rec_path = tmp_path / "loopback.mcap"
    log = UrlWatcher(tmp_path / "log.txt")
    seen: dict = {}

    def watch() -> None:   # a Foxglove client, as a user's app would connect to the printed URL
        if not log.got_url.wait(120):
            seen["error"] = "no ws:// URL printed"
            return
        try:
            with FoxgloveClient(log.url, timeout=30) as client:
                seen["channels"] = client.wait_for_channels(["/slave/estimate", "/master/state", "/sim/truth", "/tf",
                                                             "/scene/arms", "/scene/tissue", "/slave/palpation"], 30)
                client.subscribe(sorted(client.channels))
                # until every channel has come, and a palpation has been identified (the operator visits zone B
                # again and again for 40 s; the phantom is sent again every 2 s)
                msgs, t_end = [], time.monotonic() + 90
                seen["msgs"] = msgs
                while not FOXGLOVE_TOPICS <= {m.topic for m in msgs} and time.monotonic() < t_end:
                    try:
                        msgs += client.receive(1.0)
                    except RuntimeError:   # the session ended and its server with it: the check below says what is missing
                        break
        except Exception as exc:   # reported below
            seen["error"] = repr(exc)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    report = loopback(duration=40, seed=2, record=str(rec_path), launch_file=str(lf), stream=log, foxglove=0)
    watcher.join(30)
    assert report["status"] == 0 and report["zones"][0]["ok"], (tmp_path / "log.txt").read_text()[-2000:]
    rec = read_recording(rec_path)
    st, est = rec.stream("slave/state"), rec.stream("slave/estimate")
    assert st.lost == 0 and est.lost == 0 and len(st) > 5000
    config = next((e for e in rec.events() if e["type"] == "config"), None)   # missed if the recorder joined late
    dt = config["dt"] if config else 1e-3
    # both streams are numbered per cycle from the slave's start: align them by sequence number
    common = np.intersect1d(st.seq, est.seq)
    i_st = {int(s): i for i, s in enumerate(st.seq)}
    i_est = {int(s): i for i, s in enumerate(est.seq)}
    seqs = [int(s) for s in common]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))   # contiguous: nothing missing in between
    q = st.field("q")
    tau = st.field("tau")
    obs = FiniteTimeObserver(make_model("rigid"), dt)
    k0 = seqs[0]
    e0 = i_est[k0]
    obs.resume(est.field("q_hat")[e0], est.field("qd")[e0], est.field("zeta")[e0])
    worst = 0.0
    for s in seqs[1:]:
        out = obs.update(q[i_st[s]], tau[i_st[s - 1]])
        worst = max(worst, float(np.max(np.abs(out.f - est.field("f")[i_est[s]]))))
    assert worst <= 1e-12   # N: the same arithmetic on the same numbers (float tolerance; measured 0.0)
    assert np.max(np.abs(est.field("f"))) > 0.3   # the session pressed tissue (it identified zone B)
    # Foxglove: schemas advertised, and the force served live is the session's (the recorded raw stream)
    assert "error" not in seen, seen.get("error")
    assert seen["channels"]["/tf"].schema_name == "foxglove.FrameTransforms"
    assert seen["channels"]["/slave/estimate"].schema_encoding == "jsonschema"
    got = {m.topic for m in seen["msgs"]}
    assert got >= FOXGLOVE_TOPICS, f"never received {sorted(FOXGLOVE_TOPICS - got)}"
    for topic, stream, key, field in (("/slave/estimate", est, "f", "f"), ("/sim/truth", rec.stream("sim/truth"),
                                      "f_true", "f_true"), ("/master/state", rec.stream("master/state"), "f_reflected",
                                                            "f_reflected")):
        by_seq = {int(s): v for s, v in zip(stream.seq, stream.field(field))}
        served = [m.data for m in seen["msgs"] if m.topic == topic and m.data["seq"] in by_seq]
        # 100 Hz (truth: as sent, 100 Hz) for the 10 s and more the client watched, ~1000 on two cores; the server
        # drops what a slow client has not taken (73 of them reached it on one loaded core): enough to compare
        assert len(served) > 20, topic
        # the forces served live are the session's (the recorded raw stream), within 1e-9 N (measured 0.0)
        assert max(float(np.max(np.abs([d[key][c] for c in "xyz"] - by_seq[d["seq"]]))) for d in served) <= 1e-9
    status = rec.stream("slave/status")
    modes = {int(s): P.Mode(int(v)).name for s, v in zip(status.seq, status.field("mode"))}
    served = [m.data for m in seen["msgs"] if m.topic == "/slave/status" and m.data["seq"] in modes]
    assert served and all(d["mode_name"] == modes[d["seq"]] for d in served)
    assert "PALPATING" in {d["mode_name"] for d in served}
    # the palpation channel: nᵀF̂_e of the estimate it was made from, and x − x0 with the slave's own x0 (its event)
    presses = sorted((e["t"], e["x0"]) for e in rec.events("palpation") if e.get("phase") == "press")
    assert presses, "the slave announced no contact point"
    est_f = {round(float(t), 6): f for t, f in zip(est.t, est.field("f"))}
    n = np.array(next(e["normal"] for e in rec.events("config"))) if rec.events("config") else np.array([0.0, 0.0, -1.0])
    checked = 0
    took_slaves_x0: set[float] = set()   # presses whose x0 (the slave's) the translator has taken
    for m in seen["msgs"]:
        if m.topic != "/slave/palpation":
            continue
        d = m.data
        t = d["timestamp"]["sec"] + 1e-9 * d["timestamp"]["nsec"]
        if round(t, 6) in est_f:
            assert abs(d["f_normal"] - float(n @ est_f[round(t, 6)])) <= 1e-9
            checked += 1
        earlier = [x0 for t_press, x0 in presses if t_press <= t]
        if d["indentation"] is not None and earlier:
            # the slave's press event and its estimates travel on different keys: until the event reaches the
            # translator, it serves the indentation from its own mirror of the contact rule; from then on,
            # x − x0 with the slave's x0, for the rest of that press
            x0 = earlier[-1]
            if d["indentation"] == pytest.approx(d["x"] - x0, abs=1e-9):
                took_slaves_x0.add(x0)
            else:
                assert x0 not in took_slaves_x0, (d, x0)
    assert checked > 0
    assert took_slaves_x0, "the indentation never used the slave's contact point"


def test_a_recording_of_another_protocol_version_is_refused_by_name(tmp_path, monkeypatch):
    import teleop.record.writer as writer

    path = tmp_path / "v1.mcap"
    monkeypatch.setattr(writer.P, "VERSION", 1)     # as a version-1 palpate wrote it
    with RecordingWriter(path, "old") as w:
        w.add("palpate/old/slave/status", b"PL\x01\x04" + bytes(16 + 48), 1_000_000_000)
    monkeypatch.undo()
    with pytest.raises(DataFormatError, match=r"recorded with palpate's protocol version 1, and this palpate reads "
                                              r"version 2"):
        read_recording(path)
    _synthetic(tmp_path / "v2.mcap")                 # this version's own recordings read as before
    assert read_recording(tmp_path / "v2.mcap").stream("slave/estimate").values.shape[1] == P.COUNTS[P.MsgType.ESTIMATE]
