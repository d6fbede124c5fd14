"""Foxglove: the decoded channels (teleop/record/decoded.py), recordings and ``palpate export`` that Foxglove
plots, and the live WebSocket server (teleop/viewer/foxglove.py) seen through an independent client.

What a user's Foxglove would see is checked with tools nobody here wrote: the ``websockets``-based client of
tests/foxglove_client.py (the Foxglove WebSocket protocol), ``mcap``'s reader with ``mcap-protobuf-support``
for the files, ``google.protobuf`` for the well-known schemas and ``jsonschema`` for the JSON ones.  Zenoh:
loopback TCP, peer mode, multicast scouting off, free ports.
"""

from __future__ import annotations

import base64
import json
import subprocess
import sys
import threading
from collections import Counter
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from foxglove_client import FoxgloveClient
from google.protobuf import descriptor_pool, json_format, message_factory
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from test_recording import _conf, emulate_slave

from device.models.kinematics import OmniKinematics
from estimation.observers.interface import Flags
from teleop.record import decoded as D
from teleop.record.decoded import SessionDecoder, channels
from teleop.record.export import export_recording
from teleop.record.reader import read_recording
from teleop.record.recorder import record
from teleop.transport import protocol as P
from teleop.transport.session import free_port

ROOT = Path(__file__).resolve().parents[1]
MS = 1_000_000   # ns


def _msg(mt: P.MsgType, seq: int, t: float, values, flags: int = 0) -> bytes:
    return P.encode(mt, seq, t, np.asarray(values, dtype=float), flags)


def _random_values(rng, mt: P.MsgType) -> np.ndarray:
    out = []
    for name, n, limit in P.LAYOUT[mt]:
        if name in D.INTEGERS:
            out.append(float(rng.integers(0, min(5 if name == "mode" else 64, int(limit)) + 1)))
        else:
            out += list(rng.uniform(-min(limit, 10.0), min(limit, 10.0), n))
    return np.asarray(out, dtype=float)


def _proto_decoder(spec):
    """A decoder of one protobuf channel built from its schema (a FileDescriptorSet), as Foxglove does."""
    fds = FileDescriptorSet.FromString(spec.schema_data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(spec.schema_name))
    return lambda data: json_format.MessageToDict(cls.FromString(data), preserving_proto_field_name=True)


# ---------------------------------------------------------------- the decoder alone
def test_every_binary_stream_decodes_to_its_json_schema_with_exact_values():
    rng = np.random.default_rng(16)
    dec = SessionDecoder(rate=0)
    for stream, mt in D.STREAM_TYPES.items():
        spec = channels()[f"/{stream}"]
        schema = json.loads(spec.schema_data)
        jsonschema.Draft202012Validator.check_schema(schema)
        for k in range(5):
            values = _random_values(rng, mt)
            t = 1000.0 + 0.001 * k + 1e-7
            out = [d for d in dec.decode(stream, _msg(mt, k, t, values, flags=3), (k + 1) * MS) if d.topic == f"/{stream}"]
            assert len(out) == 1
            doc = json.loads(out[0].data)
            jsonschema.validate(doc, schema)
            assert doc["seq"] == k and doc["flags"] == 3
            assert abs(doc["timestamp"]["sec"] + 1e-9 * doc["timestamp"]["nsec"] - t) < 1e-9
            assert out[0].publish_time == round(t * 1e9) and out[0].log_time == (k + 1) * MS
            i = 0
            for name, n, _ in P.LAYOUT[mt]:   # every value block, by name, exactly (JSON floats round-trip)
                block = values[i : i + n]
                i += n
                if name in D.CARTESIAN:
                    assert [doc[name][c] for c in "xyz"] == block.tolist()
                    assert doc[f"{name}_norm"] == pytest.approx(np.linalg.norm(block), rel=1e-15)
                elif n == 1:
                    assert doc[name] == (int(block[0]) if name in D.INTEGERS else block[0])
                else:
                    assert doc[name] == block.tolist()
            if mt == P.MsgType.STATUS:
                assert doc["mode_name"] == P.Mode(doc["mode"]).name
                assert doc["fault_names"] == [f.name for f in P.Fault if f and doc["faults"] & int(f)]
            if mt == P.MsgType.ESTIMATE:
                assert doc["flag_names"] == [f.name for f in Flags if f and 3 & int(f)] and len(doc["flag_names"]) == 2
    assert dec.rejected == 0


def test_rate_is_decimated_on_log_times_and_keeps_its_average_through_bursts():
    """1 kHz in bursts of 5 samples every 5 ms (as a loop draining a queue sees them) → 100 Hz on average."""
    dec = SessionDecoder(rate=100.0)
    times = []
    for k in range(2000):
        log_time = (k // 5) * 5 * MS        # 5 samples share each receive time
        for d in dec.decode("slave/estimate", _msg(P.MsgType.ESTIMATE, k, 1.0 + 1e-3 * k, np.zeros(P.COUNTS[P.MsgType.ESTIMATE])), log_time):
            times.append(d.log_time)
    assert 198 <= len(times) <= 201          # 2 s at 100 Hz
    counts = Counter(t // (10 * MS) for t in times)
    assert max(counts.values()) <= 2         # a catch-up never sends more than two in one period
    every = SessionDecoder(rate=0)
    n = sum(len(every.decode("slave/estimate", _msg(P.MsgType.ESTIMATE, k, 1.0, np.zeros(P.COUNTS[P.MsgType.ESTIMATE])), k)) for k in range(300))
    assert n == 300


def test_samples_no_channel_needs_wait_undecoded_and_are_caught_up_when_one_does():
    """At 100 Hz most master samples are never decoded; the 3-D frames still show the newest master pose."""
    kin = OmniKinematics()
    dec = SessionDecoder(rate=100.0, scene_rate=30.0)
    calls = Counter()
    real = P.decode

    def counting(data, expect=None):
        calls[expect] += 1
        return real(data, expect)

    tips = []
    P.decode, saved = counting, P.decode
    try:
        for k in range(1000):
            qm = np.array([0.0, 0.3 + 1e-4 * k, -1.2])
            dec.decode("master/state", _msg(P.MsgType.MASTER_STATE, k, 1.0, np.r_[qm, 0, 0, 0, 0, 0, 0, 0, 0, 0]), k * MS)
            for d in dec.decode("slave/state", _msg(P.MsgType.SLAVE_STATE, k, 1.0, [0.0, 0.3, -1.2, 0, 0, 0, 0]),
                                k * MS + 1000):
                if d.topic == "/tf":
                    tf = {t["child_frame_id"]: t for t in _proto_decoder(channels()["/tf"])(d.data)["transforms"]}
                    tips.append((k, [tf["master_tip"]["translation"].get(c, 0.0) for c in "xyz"]))
    finally:
        P.decode = saved
    assert calls[P.MsgType.MASTER_STATE] <= 150 + 35   # 100 Hz of its own channel, 30 Hz caught up for the 3-D
    assert len(tips) >= 29
    for k, tip in tips:   # the master tip of each 3-D frame is the one of the newest master sample
        assert np.allclose(tip, kin.fk(np.array([0.0, 0.3 + 1e-4 * k, -1.2])), atol=1e-15)


def test_palpation_channel_mirrors_the_slaves_contact_rule():
    from teleop.control.palpation import PalpationConfig

    cfg = PalpationConfig()
    assert (D.CONTACT_THRESHOLD, D.CONTACT_DEBOUNCE, D.DEFAULT_NORMAL) == (cfg.contact_threshold, cfg.contact_debounce,
                                                                           cfg.normal)
    kin = OmniKinematics()
    dec = SessionDecoder(rate=0)
    status = _msg(P.MsgType.STATUS, 0, 1.0, [float(P.Mode.TELEOP), 0, 0, 0, 0, 0])
    dec.decode("slave/status", status, 0)
    # the normal force along n = (0, 0, -1): -f_z.  Four samples above the threshold, one below, then five above
    fz = [-0.01, -0.06, -0.07, -0.08, -0.09, -0.02] + [-0.06 - 0.01 * i for i in range(8)]
    x_of = {}
    out = []
    for k, f in enumerate(fz):
        if k == 1:   # palpation starts
            dec.decode("slave/events", json.dumps({"schema_version": 1, "type": "mode", "t": 1.0,
                                                   "mode": "PALPATING"}).encode(), k * MS)
        q = np.array([0.0, 0.3, -1.2 - 0.002 * k])
        x_of[k] = float(np.array(D.DEFAULT_NORMAL) @ kin.fk(q))
        dec.decode("slave/state", _msg(P.MsgType.SLAVE_STATE, k, 1.0 + k * 1e-3, np.r_[q, 0, 0, 0, 0.25]), k * MS)
        est = np.zeros(P.COUNTS[P.MsgType.ESTIMATE])
        est[2] = f
        out += [json.loads(d.data) for d in dec.decode("slave/estimate", _msg(P.MsgType.ESTIMATE, k, 1.0 + k * 1e-3, est),
                                                          k * MS) if d.topic == "/slave/palpation"]
    assert len(out) == len(fz) - 1   # nothing before the palpation started (k = 0)
    first = 6                        # contact: the first of five consecutive samples above 0.05 N
    for k, doc in enumerate(out, start=1):
        assert doc["f_normal"] == -fz[k] and doc["f_desired"] == 0.25 and doc["x"] == pytest.approx(x_of[k], abs=1e-15)
        want = None if k < first + D.CONTACT_DEBOUNCE - 1 else x_of[k] - x_of[first]
        assert doc["indentation"] == (None if want is None else pytest.approx(want, abs=1e-15))
        assert doc["f_normal_true"] is None   # no truth sample
    assert out[-1]["indentation"] > 0        # the tip went along n: into the tissue
    # leaving PALPATING ends the channel and forgets the contact
    dec.decode("slave/status", status, 100 * MS)
    assert not [d for d in dec.decode("slave/estimate", _msg(P.MsgType.ESTIMATE, 99, 2.0, np.zeros(P.COUNTS[P.MsgType.ESTIMATE])), 101 * MS)
                if d.topic == "/slave/palpation"]


def test_well_known_channels_use_the_sdks_schemas_and_decode_with_protobuf():
    import foxglove.messages as fm

    specs = channels()
    want = {"/master/joint_states": fm.JointStates, "/slave/joint_states": fm.JointStates, "/tf": fm.FrameTransforms,
            "/scene/arms": fm.SceneUpdate, "/scene/tissue": fm.SceneUpdate, "/log": fm.Log}
    for topic, cls in want.items():
        s = cls.get_schema()
        assert (specs[topic].schema_name, specs[topic].schema_encoding, specs[topic].schema_data) == (
            s.name, "protobuf", bytes(s.data))
        assert specs[topic].message_encoding == "protobuf" and s.name.startswith("foxglove.")
    kin = OmniKinematics()
    dec = SessionDecoder(rate=0)
    scene = {"schema_version": 1, "surface": {"point": [0.18, 0.0, 0.03], "normal": [0.0, 0.0, -1.0]},
             "zones": [{"name": "B", "material": "dragon-skin-30", "center": [0.18, 0.0, 0.03], "radius": 0.02,
                        "color": [0.35, 0.45, 0.85]}], "master_to_slave": {"offset": [0.01, 0.0, 0.0], "scale": 2.0}}
    got = {d.topic: d for d in dec.scene(scene, 0)}
    q_s, q_m = np.array([0.1, 0.4, -1.3]), np.array([-0.2, 0.5, -1.1])
    got |= {d.topic: d for d in dec.decode("master/state", _msg(P.MsgType.MASTER_STATE, 0, 1.0, np.r_[q_m, 1, 2, 3, 0, 0, 0, 0, 0, 0]), MS)}
    est = np.zeros(P.COUNTS[P.MsgType.ESTIMATE])
    est[:3] = (0.0, 0.1, -0.8)
    dec.decode("slave/estimate", _msg(P.MsgType.ESTIMATE, 0, 1.0, est), MS)
    got |= {d.topic: d for d in dec.decode("slave/state", _msg(P.MsgType.SLAVE_STATE, 0, 1.0, np.r_[q_s, 0.1, 0.2, 0.3, 0]), 2 * MS)}
    doc = {t: _proto_decoder(specs[t])(got[t].data) for t in want if t in got}
    assert [j["name"] for j in doc["/slave/joint_states"]["joints"]] == list(D.JOINT_NAMES)
    assert [j["position"] for j in doc["/slave/joint_states"]["joints"]] == q_s.tolist()
    assert [j["effort"] for j in doc["/slave/joint_states"]["joints"]] == [0.1, 0.2, 0.3]
    assert [j["velocity"] for j in doc["/master/joint_states"]["joints"]] == [1.0, 2.0, 3.0]
    tf = {t["child_frame_id"]: t for t in doc["/tf"]["transforms"]}
    assert {t["parent_frame_id"] for t in tf.values()} == {"slave_base"}
    tip = [tf["slave_tip"]["translation"].get(c, 0.0) for c in "xyz"]
    assert np.allclose(tip, kin.fk(q_s), atol=1e-15)
    mtip = [tf["master_tip"]["translation"].get(c, 0.0) for c in "xyz"]
    assert np.allclose(mtip, np.array([0.01, 0, 0]) + 2.0 * kin.fk(q_m), atol=1e-15)   # the master→slave map
    ents = {e["id"]: e for e in doc["/scene/arms"]["entities"]}
    assert set(ents) == {"arm/slave", "arm/master", "forces"}
    assert len(ents["arm/slave"]["cylinders"]) == 4 and len(ents["arm/slave"]["spheres"]) == 1   # the URDF's visuals
    tip_sphere = ents["arm/slave"]["spheres"][0]["pose"]["position"]
    assert np.allclose([tip_sphere.get(c, 0.0) for c in "xyz"], kin.fk(q_s), atol=1e-12)
    arrow = ents["forces"]["arrows"][0]
    length = arrow["shaft_length"] + arrow["head_length"]
    assert length == pytest.approx(D.FORCE_SCALE * np.linalg.norm(est[:3]), rel=1e-12)
    tissue = {e["id"]: e for e in doc["/scene/tissue"]["entities"]}
    assert len(tissue["tissue"]["cubes"]) == 1 and len(tissue["tissue"]["cylinders"]) == 1
    assert tissue["tissue"]["texts"][0]["text"] == "B: dragon-skin-30"
    zones = dec.zones({"schema_version": 1, "zones": [{"id": "zone-1", "label": "B", "position": [0.18, 0, 0.03],
                                                        "class": "dragon-skin-30",
                                                        "probabilities": {"dragon-skin-30": 0.93}}]}, 3 * MS)
    texts = [t["text"] for e in _proto_decoder(specs["/scene/tissue"])(zones[0].data)["entities"] for t in e.get("texts", [])]
    assert "B: dragon-skin-30 93%" in texts
    log = dec.event({"schema_version": 1, "type": "fault", "t": 1.0, "error": "device: encoder lost"}, 4 * MS)
    line = _proto_decoder(specs["/log"])(log[0].data)
    assert line["message"] == "fault: device: encoder lost" and line["level"] == "ERROR"


@pytest.mark.parametrize("stream,data", [
    ("slave/estimate", b"PL\x01\x03garbage"),
    ("slave/estimate", P.HEADER.pack(P.MAGIC, P.VERSION, 3, 0, 1.0, 23, 0) + b"\x00" * 8 * 22 + b"\x00\x00\x00\x00\x00\x00\xf8\x7f"),
    ("slave/events", b"{not json"),
    ("slave/events", b'{"schema_version": 1}'),
    ("slave/zones", b'{"zones": 3}'),
    ("alive", b'["no role"]'),
])
def test_bad_samples_are_counted_by_stream_and_never_raise(stream, data):
    dec = SessionDecoder()
    assert dec.decode(stream, data, 0) == []
    assert dec.rejected == 1 and list(dec.reasons)[0].startswith(f"{stream}: ")
    assert dec.decode("operator/hand", b"", 0) == [] and dec.rejected == 2   # and it goes on
    assert dec.scene({"schema_version": 2}, 0) == [] and dec.rejected == 3
    with pytest.raises(ValueError, match="rate must be"):
        SessionDecoder(rate=-1.0)


_json_values = st.recursive(st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers() | st.text(max_size=8),
                            lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
                            max_leaves=12)
_scene_like = st.fixed_dictionaries({"schema_version": st.just(1)}, optional={
    "surface": _json_values | st.fixed_dictionaries({}, optional={"point": _json_values, "normal": _json_values}),
    "tangents": _json_values,
    "zones": st.lists(st.fixed_dictionaries({"center": _json_values}, optional={
        "radius": _json_values, "color": _json_values, "name": _json_values, "material": _json_values}), max_size=3)
    | _json_values,
    "master_to_slave": _json_values | st.fixed_dictionaries({}, optional={"offset": _json_values, "scale": _json_values}),
})


@given(doc=_scene_like, listing=_json_values | st.fixed_dictionaries({"zones": st.lists(_json_values, max_size=3)}),
       event=_json_values | st.fixed_dictionaries({"type": st.sampled_from(["identification", "mode", "fault", "config"])},
                                                  optional={"zone": _json_values, "normal": _json_values,
                                                            "mode": _json_values, "why": _json_values}))
@settings(max_examples=300, deadline=None)
def test_malformed_replies_and_events_never_raise_nor_poison_the_decoder(doc, listing, event):
    """Whatever a peer answers to sim/scene or slave/zones, or sends as an event: refused or drawn, never raised,
    and the next samples still decode (nothing half-checked was remembered)."""
    dec = SessionDecoder(rate=0)
    dec.scene(doc, 0)
    dec.zones(listing, MS)
    dec.event(event, 2 * MS)
    dec.decode("slave/events", json.dumps(event).encode(), 3 * MS)
    out = dec.decode("slave/state", _msg(P.MsgType.SLAVE_STATE, 0, 1.0, [0.0, 0.3, -1.2, 0, 0, 0, 0]), 3_000 * MS)
    assert {"/slave/state", "/slave/joint_states", "/tf", "/scene/arms"} <= {d.topic for d in out}
    assert all(r.split(":")[0] in ("sim/scene", "slave/zones", "slave/events") for r in dec.reasons)


def test_a_finite_but_huge_timestamp_is_refused_by_the_protocol():
    dec = SessionDecoder(rate=0)
    huge = P.HEADER.pack(P.MAGIC, P.VERSION, int(P.MsgType.ESTIMATE), 0, 1e300, 23, 0) + b"\x00" * 184
    assert dec.decode("slave/estimate", huge, 0) == [] and "beyond" in next(iter(dec.reasons))


def test_palpation_takes_the_slaves_contact_point_from_its_event_and_ignores_older_status():
    """With the slave's 'palpation' events the indentation is x − (the slave's x0), whatever samples were taken;
    a STATUS sent before the mode event but decoded after it does not undo the mode."""
    kin = OmniKinematics()
    dec = SessionDecoder(rate=100.0)
    ev = lambda **kw: dec.decode("slave/events", json.dumps({"schema_version": 1, **kw}).encode(), 0)   # noqa: E731
    status = lambda mode, t: dec.decode("slave/status", _msg(P.MsgType.STATUS, 0, t, [float(mode), 0, 0, 0, 0, 0]), 0)  # noqa: E731
    status(P.Mode.TELEOP, 9.0)
    ev(type="mode", t=10.0, mode="PALPATING")
    status(P.Mode.TELEOP, 9.99)   # older than the mode event: ignored
    log = [d for d in ev(type="palpation", t=10.5, phase="press", x0=-0.0287, t_contact=3.2) if d.topic == "/log"]
    assert "contact at x0 = -28.70 mm" in _proto_decoder(channels()["/log"])(log[0].data)["message"]
    q = np.array([0.0, 0.3, -1.2])
    dec.decode("slave/state", _msg(P.MsgType.SLAVE_STATE, 0, 10.6, np.r_[q, 0, 0, 0, 0.4]), 0)
    est = np.zeros(P.COUNTS[P.MsgType.ESTIMATE])
    est[2] = -0.02    # below the threshold: the mirror alone would not have found a contact
    out = [json.loads(d.data) for d in dec.decode("slave/estimate", _msg(P.MsgType.ESTIMATE, 0, 10.6, est), 0)
           if d.topic == "/slave/palpation"]
    x = float(np.array(D.DEFAULT_NORMAL) @ kin.fk(q))
    assert out[0]["indentation"] == pytest.approx(x + 0.0287, abs=1e-15)
    ev(type="palpation", t=11.0, phase="retract", aborted="indentation 8.5 mm exceeded the 8.0 mm limit")
    assert dec.s.armed is False and not dec.reasons


def test_palpation_uses_the_slaves_normal_and_no_contact_point_when_joined_halfway():
    kin = OmniKinematics()
    q = np.array([0.0, 0.3, -1.2])
    est = np.zeros(P.COUNTS[P.MsgType.ESTIMATE])
    est[0] = 0.3    # pressing along +x, as a slave with n = (1, 0, 0) would
    for joined_halfway in (False, True):
        dec = SessionDecoder(rate=0)
        dec.event({"schema_version": 1, "type": "config", "t": 0.0, "normal": [2.0, 0.0, 0.0], "model": "rigid"}, 0)
        dec.scene({"schema_version": 1, "surface": {"point": [0.2, 0, 0.03], "normal": [0, 0, -1]}}, 0)   # outranked
        if not joined_halfway:
            dec.decode("slave/status", _msg(P.MsgType.STATUS, 0, 1.0, [float(P.Mode.TELEOP), 0, 0, 0, 0, 0]), 0)
        dec.decode("slave/status", _msg(P.MsgType.STATUS, 1, 1.0, [float(P.Mode.PALPATING), 0, 0, 0, 0, 0]), MS)
        docs = []
        for k in range(8):
            dec.decode("slave/state", _msg(P.MsgType.SLAVE_STATE, k, 1.0, np.r_[q, 0, 0, 0, 0.3]), (2 + k) * MS)
            docs += [json.loads(d.data) for d in dec.decode("slave/estimate", _msg(P.MsgType.ESTIMATE, k, 1.0, est),
                                                               (2 + k) * MS) if d.topic == "/slave/palpation"]
        assert len(docs) == 8 and all(d["normal"] == [1.0, 0.0, 0.0] and d["f_normal"] == 0.3 for d in docs)
        assert docs[0]["x"] == pytest.approx(kin.fk(q)[0], abs=1e-15)
        if joined_halfway:   # the contact may have happened before this decoder started: no indentation is made up
            assert all(d["indentation"] is None for d in docs)
        else:
            assert docs[-1]["indentation"] == 0.0 and docs[3]["indentation"] is None


# ---------------------------------------------------------------- recordings
@pytest.fixture(scope="module")
def decoded_recording(tmp_path_factory):
    """The emulated slave recorded in-process with decoded channels at every sample (rate 0)."""
    path = tmp_path_factory.mktemp("fox") / "session.mcap"
    port = free_port()
    session = "fox"
    ready, result = threading.Event(), {}
    emu = threading.Thread(target=emulate_slave, args=(_conf(listen=[f"tcp/127.0.0.1:{port}"]), session, 1500,
                                                       ready, result), daemon=True)
    emu.start()
    assert ready.wait(20)
    stop = threading.Event()
    box = {}

    def run():
        box["s"] = record(_conf(connect=[f"tcp/127.0.0.1:{port}"]), session, path, stop=stop, poll_zones=0,
                          decoded_rate=0)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    emu.join(60)
    assert not emu.is_alive() and "error" not in result, result.get("error")
    stop.set()
    th.join(30)
    assert not th.is_alive() and box["s"].decoded
    return path, result, box["s"]


def _messages(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in reader.iter_messages(log_time_order=False)]
    return summary, msgs


def test_every_channel_of_a_recording_is_decodable_or_marked_raw(decoded_recording):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    path, result, summ = decoded_recording
    summary, msgs = _messages(path)
    raw, decodable = [], []
    for ch in summary.channels.values():
        schema = summary.schemas.get(ch.schema_id)
        if ch.message_encoding == "json":
            assert schema is not None and schema.encoding == "jsonschema", ch.topic
            decodable.append(ch.topic)
        elif ch.message_encoding == "protobuf":
            assert schema.encoding == "protobuf" and schema.name.startswith("foxglove."), ch.topic
            decodable.append(ch.topic)
        else:   # the lossless raw channels, marked as such, pointing at their decoded form
            assert ch.metadata["raw"] == "true", ch.topic
            raw.append(ch.topic)
    assert sorted(raw) == sorted(f"palpate/fox/{s}" for s in ("slave/state", "slave/estimate", "sim/truth"))
    assert {summary.channels[i].metadata.get("decoded_topic") for i in summary.channels if summary.channels[i].topic in raw} == {
        "/slave/state", "/slave/estimate", "/sim/truth"}
    for t in ("/slave/state", "/slave/estimate", "/sim/truth", "/slave/joint_states", "/tf", "/scene/arms",
              "/scene/tissue", "/log", "/slave/identification"):   # (the emulator never palpates: no /slave/palpation)
        assert t in decodable, t
    # every message of every decodable channel decodes with its schema; JSON ones validate against it
    validators = {ch.topic: jsonschema.Draft202012Validator(json.loads(summary.schemas[ch.schema_id].data))
                  for ch in summary.channels.values() if ch.message_encoding == "json"}
    n = Counter()
    protobuf = [ch.topic for ch in summary.channels.values() if ch.message_encoding == "protobuf"]
    with open(path, "rb") as f:
        for _, ch, _, dec in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=protobuf):
            n[ch.topic] += 1
            assert dec.DESCRIPTOR.full_name == summary.schemas[ch.schema_id].name
    for topic, _, data in msgs:
        if topic in validators:
            n[topic] += 1
            validators[topic].validate(json.loads(data))
    assert n["/scene/tissue"] >= 1 and n["/log"] >= 2   # the scene; two events
    # /tf follows the slave states at ≤ 30 Hz (one per whole period of the schedule, ±2 at the ends), and at least
    # as often as a plain throttle (a state sent whenever 1/30 s has passed since the last one sent) would send:
    # both bounds from the states' own receive times, so a loaded machine's gaps in the input cannot fail it
    t_state = sorted(m[1] for m in msgs if m[0] == "palpate/fox/slave/state")
    period = int(1e9 / 30)
    throttled, due = 0, None
    for t in t_state:
        if due is None or t >= due:
            throttled, due = throttled + 1, t + period
    assert len(t_state) == result["sent"]["slave/state"] and throttled <= n["/tf"] <= (t_state[-1] - t_state[0]) / period + 2, (
        n["/tf"], throttled, (t_state[-1] - t_state[0]) / period)
    assert n["/slave/estimate"] == result["sent"]["slave/estimate"] == len([m for m in msgs if m[0] == "palpate/fox/slave/estimate"])
    # the decoded force is the raw stream's, exactly (within 1e-9 N is the criterion; the JSON floats round-trip)
    est = read_recording(path).stream("slave/estimate")   # the reader skips the decoded channels
    f_raw = {int(s): v for s, v in zip(est.seq, est.field("f"))}
    worst = 0.0
    for topic, _, data in msgs:
        if topic == "/slave/estimate":
            doc = json.loads(data)
            worst = max(worst, float(np.max(np.abs([doc["f"][c] for c in "xyz"] - f_raw[doc["seq"]]))))
    assert worst <= 1e-9   # measured 0.0
    assert len(f_raw) == result["sent"]["slave/estimate"] and set(read_recording(path).streams) >= {"slave/estimate"}
    assert not any(name.startswith("/") for name in read_recording(path).streams)


def test_export_of_a_recording_reproduces_its_decoded_channels(decoded_recording, tmp_path):
    path, _, _ = decoded_recording
    out = tmp_path / "exported.mcap"
    s = export_recording(path, out)   # at the rates the file was decoded at (its palpate metadata: every sample)
    _, original = _messages(path)
    _, exported = _messages(out)
    dec_orig = [m for m in original if m[0].startswith("/")]
    dec_exp = [m for m in exported if m[0].startswith("/")]
    assert s.replaced == len(dec_orig) and s.decoded_messages == len(dec_exp) and not s.rejected
    assert dec_exp == dec_orig   # the same decoder on the same samples in the same order: byte for byte
    assert [m for m in exported if not m[0].startswith("/")] == [m for m in original if not m[0].startswith("/")]
    # at another rate, from the command line
    raw_only = tmp_path / "raw.mcap"
    r = subprocess.run([sys.executable, "-m", "teleop.cli", "export", str(path), "-o", str(raw_only), "--decoded-rate",
                        "100"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    msgs = _messages(raw_only)[1]
    counts = Counter(m[0] for m in msgs)
    # at most 100 Hz over the span the recorder heard the estimates (about 1.5 s; less if it joined late), ±2 at the
    # ends; at least one per 11 ms wherever the input was dense (1 ms apart): ≥ 10/11 of the 10 ms bins that hold a
    # sample (a loaded machine may leave gaps in the input, and no output can come from a gap)
    t = np.array([m[1] for m in msgs if m[0].endswith("/slave/estimate") and not m[0].startswith("/")])
    want = 100 * (t.max() - t.min()) * 1e-9
    occupied = np.unique((t - t.min()) // 10_000_000).size
    got = counts["/slave/estimate"]
    assert t.size > 500 and occupied * 10 / 11 - 2 <= got <= want + 2, (got, occupied, want)
    r = subprocess.run([sys.executable, "-m", "teleop.cli", "export", str(path), "-o", str(raw_only)], capture_output=True,
                       text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and "exists" in r.stderr


def test_export_refuses_a_truncated_recording_and_says_what_to_do(decoded_recording, tmp_path):
    path, _, _ = decoded_recording
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    r = subprocess.run([sys.executable, "-m", "teleop.cli", "export", str(cut), "-o", str(tmp_path / "o.mcap")],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and "palpate recover" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o.mcap").exists() and not list(tmp_path.glob("*.exporting"))


# ---------------------------------------------------------------- the live server
def _serve(target, **kwargs):
    """Run teleop.viewer.foxglove.main/replay in a thread; returns (thread, stop, url, box)."""
    stop, got_url, box = threading.Event(), threading.Event(), {}

    def on_url(ws, _app):
        box["url"] = ws
        got_url.set()

    def run():
        try:
            box["summary"] = target(stop=stop, on_url=on_url, **kwargs)
        except BaseException as exc:   # reported by the test
            box["error"] = exc
            got_url.set()

    th = threading.Thread(target=run, daemon=True)
    th.start()
    assert got_url.wait(30) and "error" not in box, box.get("error")
    return th, stop, box["url"], box


def test_live_server_serves_a_session_to_a_foxglove_client():
    from teleop.viewer.foxglove import main

    port = free_port()
    session = "foxlive"
    th, stop, url, box = _serve(main, conf=_conf(connect=[f"tcp/127.0.0.1:{port}"]), session=session, port=0, rate=0)
    try:
        with FoxgloveClient(url, timeout=20) as client:
            chans = client.wait_for_channels(["/slave/estimate", "/tf", "/scene/arms", "/scene/tissue", "/log"], 20)
            assert chans["/tf"].schema_name == "foxglove.FrameTransforms" and chans["/tf"].encoding == "protobuf"
            assert chans["/slave/estimate"].encoding == "json" and chans["/slave/estimate"].schema_encoding == "jsonschema"
            assert json.loads(chans["/slave/estimate"].schema)["properties"]["f"]["x-unit"] == "N"
            assert base64.b64decode(chans["/log"].schema) == channels()["/log"].schema_data
            client.subscribe(sorted(client.channels))
            ready, result = threading.Event(), {}
            emu = threading.Thread(target=emulate_slave, args=(_conf(listen=[f"tcp/127.0.0.1:{port}"]), session, 2500,
                                                               ready, result), daemon=True)
            emu.start()
            want = {"/slave/estimate", "/slave/state", "/sim/truth", "/slave/joint_states", "/tf", "/scene/arms",
                    "/scene/tissue"}
            msgs = client.receive(60, until=lambda ms: want <= {m.topic for m in ms}
                                  and sum(m.topic == "/slave/estimate" for m in ms) >= 500)
            emu.join(60)
            assert "error" not in result, result.get("error")
            msgs += client.receive(1.0)
    finally:
        stop.set()
        th.join(20)
    assert not th.is_alive() and "error" not in box
    online = result["online"]   # what the emulated slave sent, by sequence number (= cycle)
    worst, n = 0.0, 0
    for m in msgs:
        if m.topic == "/slave/estimate":
            worst = max(worst, float(np.max(np.abs([m.data["f"][c] for c in "xyz"] - online[m.data["seq"], :3]))))
            n += 1
    assert n >= 500 and worst <= 1e-9   # every sample at rate 0; the force to 1e-9 N (measured 0.0)
    tips = [m.data for m in msgs if m.topic == "/tf"]
    assert {t["child_frame_id"] for t in tips[-1]["transforms"]} == {"slave_tip"}   # no master in this session
    assert box["summary"].received >= result["sent"]["slave/estimate"] and not box["summary"].rejected


def test_replay_serves_a_recording_as_it_was_recorded(decoded_recording):
    from teleop.viewer.foxglove import replay

    path, _, _ = decoded_recording
    played = threading.Event()
    th, stop, url, box = _serve(replay, path=path, port=0, rate=100, speed=1.0, wait_for_client=30, linger=30,
                                on_done=lambda _: played.set())
    try:
        with FoxgloveClient(url, timeout=20) as client:
            client.wait_for_channels(["/slave/estimate"], 20)
            client.subscribe(sorted(client.channels))
            msgs = client.receive(60, until=lambda ms: played.is_set())
            msgs += client.receive(0.5)   # the last ones still on their way
    finally:
        stop.set()
        th.join(20)
    recorded = {json.loads(d)["seq"]: json.loads(d) for t, _, d in _messages(path)[1] if t == "/slave/estimate"}
    live = [m.data for m in msgs if m.topic == "/slave/estimate"]
    # 1.5 s at 100 Hz: about 150 (a client too slow for ~1000 messages/s would lose the oldest in the SDK's buffer)
    assert len(live) >= 75
    assert all(doc == recorded[doc["seq"]] for doc in live)   # exactly what the recording's decoded channel holds
    assert box["summary"].received > 0 and "error" not in box


# ---------------------------------------------------------------- the layout and the command line
def _paths(node):
    if isinstance(node, dict):
        for k, v in node.items():
            if k == "value" and isinstance(v, str) and v.startswith("/"):
                yield v
            else:
                yield from _paths(v)
    elif isinstance(node, list):
        for v in node:
            yield from _paths(v)


def test_the_shipped_layout_plots_fields_the_channels_have(tmp_path):
    from teleop.cli.foxglove import layout_path

    layout = json.loads(layout_path().read_text())
    specs = channels()
    paths = sorted(set(_paths(layout["configById"])))
    assert len(paths) >= 10
    for p in paths:   # "/topic.field.sub": the topic is a channel, the fields are in its JSON schema
        topic, *fields = p.split(".")
        assert topic in specs, p
        node = json.loads(specs[topic].schema_data)
        for f in fields:
            assert f in node.get("properties", {}), p
            node = node["properties"][f]
    three_d = next(v for k, v in layout["configById"].items() if k.startswith("3D!"))
    assert set(three_d["topics"]) <= set(specs) and three_d["followTf"] == "slave_base"
    out = tmp_path / "layout.json"
    r = subprocess.run([sys.executable, "-m", "teleop.cli", "foxglove", "--write-layout", str(out)], capture_output=True,
                       text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0 and json.loads(out.read_text()) == layout
    r = subprocess.run([sys.executable, "-m", "teleop.cli", "foxglove", "--write-layout", str(out)], capture_output=True,
                       text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and "exists" in r.stderr


@pytest.mark.parametrize("args,message", [
    (["foxglove", "--port", "70000", "--duration", "1"], "port must be"),
    (["foxglove", "--rate", "-5", "--duration", "1"], "rate must be a non-negative number of Hz"),
    (["foxglove", "--replay", "/nonexistent.mcap"], "no such file"),
    (["record", "-o", "/tmp/x.mcap", "--decoded-rate", "nan"], "--decoded-rate"),
])
def test_command_line_errors_are_one_line(args, message):
    r = subprocess.run([sys.executable, "-m", "teleop.cli", *args], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_a_port_in_use_is_a_clear_error():
    import socket

    from device.errors import ConfigError
    from teleop.viewer.foxglove import main

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(ConfigError, match="choose another --port"):
            main(_conf(), "x", port=s.getsockname()[1], duration=0.1)
