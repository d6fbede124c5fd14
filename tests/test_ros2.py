"""The ROS 2 bridge (teleop.ros2) against an implementation nobody here wrote: ``zenoh-ros2-sdk``.

The SDK is given the message definitions explicitly (tests/ros2_interfaces; it would fetch them from GitHub),
computes the type hashes itself, subscribes, decodes, discovers topics through the liveliness tokens and calls
the service.  The published reference values (hashes, keys, tokens) are those of rmw_zenoh's docs/design.md
and of ``ros2 topic info -v`` on Jazzy.  No test needs a ROS installation.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from device.errors import ConfigError
from teleop.ros2 import messages as M
from teleop.ros2.bridge import DEFAULT_RATE, SERVICE, TOPICS, Ros2Config, _Translator, main
from teleop.ros2.rmw import (
    DEFAULT_QOS,
    NO_TYPE_HASH,
    Kind,
    Node,
    attachment,
    check_name,
    data_key,
    dds_type_name,
    join_name,
    mangle,
    parse_attachment,
)
from teleop.transport import protocol as P
from teleop.transport.session import ZenohOptions, free_port

ROOT = Path(__file__).resolve().parents[1]
INTERFACES = Path(__file__).resolve().parent / "ros2_interfaces"
#: published type hashes (Jazzy): rmw_zenoh's docs/design.md (String, AddTwoInts), `ros2 topic info -v`
#: (JointState), std_srvs' Trigger as rmw_zenoh peers advertise it
PUBLISHED = {
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "sensor_msgs/msg/JointState": "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    "std_srvs/srv/Trigger": "RIHS01_eeff2cd6fa5ad9d27cdf4dec64818317839b62f212a91e6b5304b634b2062c5f",
    "example_interfaces/srv/AddTwoInts": "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a",
}
NS = "/palpate"
IDENTIFY = "/palpate/bridge/identify"   # the service ~/identify of the node /palpate/bridge


def _msg_text(ros_type: str) -> str:
    pkg, _, name = ros_type.split("/")
    return (INTERFACES / pkg / "msg" / f"{name}.msg").read_text()


@pytest.fixture
def sdk():
    """zenoh-ros2-sdk with this folder's interface definitions; its process-wide session is closed afterwards."""
    import zenoh_ros2_sdk.message_registry as registry
    from zenoh_ros2_sdk.session import ZenohSession

    registry._registry = None   # the SDK keeps one registry per process: point it at the definitions given here
    registry.get_registry(str(INTERFACES))
    yield
    if ZenohSession._instance is not None:
        ZenohSession._instance.close()
    registry._registry = None


# ---------------------------------------------------------------- types and hashes
@pytest.mark.parametrize("distro", ["jazzy", "kilted", "lyrical", "rolling"])
def test_type_hashes_are_the_published_ones(distro):
    i = M.Interfaces(distro)
    i.add_service("example_interfaces/srv/AddTwoInts", "int64 a\nint64 b\n", "int64 sum\n")
    for name, want in PUBLISHED.items():
        assert i.type(name).hash == want, name


def test_humble_has_no_type_hashes():
    i = M.Interfaces("humble")
    assert {i.type(t).hash for t in set(TOPICS.values()) | {M.TRIGGER}} == {NO_TYPE_HASH}
    assert data_key(0, "/palpate/slave/joint_states", M.JOINT_STATE, NO_TYPE_HASH) == \
        "0/palpate/slave/joint_states/sensor_msgs::msg::dds_::JointState_/TypeHashNotSupported"


def test_the_sdk_computes_the_same_hashes_from_the_definitions(sdk):
    """zenoh-ros2-sdk's own REP-2011 implementation, fed the .msg texts, agrees with rosbags' for every type."""
    from zenoh_ros2_sdk.message_registry import get_registry
    from zenoh_ros2_sdk.utils import compute_service_type_hash, get_type_hash, load_dependencies_recursive

    i = M.Interfaces("jazzy")
    for ros_type in set(TOPICS.values()):
        text = _msg_text(ros_type)
        deps = load_dependencies_recursive(ros_type, text, get_registry())
        assert get_type_hash(ros_type, msg_definition=text, dependencies=deps) == i.type(ros_type).hash, ros_type
    trigger = (INTERFACES / "std_srvs" / "srv" / "Trigger.srv").read_text().split("---")
    assert trigger[0].strip() == ""   # an empty request: rosidl gives it one uint8 member, which the SDK wants spelt
    assert compute_service_type_hash(M.TRIGGER, "uint8 structure_needs_at_least_one_member\n",
                                     trigger[1]) == i.type(M.TRIGGER).hash


def test_cdr_round_trips_through_an_independent_type_store():
    """Messages encoded here decode with a rosbags store built only from the .msg texts given to the SDK."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    other = get_typestore(Stores.EMPTY)
    for path in INTERFACES.glob("*/msg/*.msg"):
        other.register(get_types_from_msg(path.read_text(), f"{path.parent.parent.name}/msg/{path.stem}"))
    i = M.Interfaces("jazzy")
    rng = np.random.default_rng(7)
    q, qd, f = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
    js = other.deserialize_cdr(i.encode(i.joint_state(1_700_000_000_123_456_789, ["a", "b", "c"], q, qd),
                                        M.JOINT_STATE), M.JOINT_STATE)
    assert (js.header.stamp.sec, js.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    assert js.name == ["a", "b", "c"] and np.array_equal(js.position, q) and np.array_equal(js.velocity, qd)
    assert js.effort.size == 0
    w = other.deserialize_cdr(i.encode(i.wrench(5, "slave_base", f), M.WRENCH_STAMPED), M.WRENCH_STAMPED)
    assert w.header.frame_id == "slave_base" and [w.wrench.force.x, w.wrench.force.y, w.wrench.force.z] == list(f)
    d = other.deserialize_cdr(i.encode(i.diagnostics(5, [(M.ERROR, "n", "m", "hw", {"k": 3})]), M.DIAGNOSTIC_ARRAY),
                              M.DIAGNOSTIC_ARRAY)
    assert d.status[0].level == M.ERROR and (d.status[0].values[0].key, d.status[0].values[0].value) == ("k", "3")


# ---------------------------------------------------------------- keys, tokens, attachments
def test_keys_and_tokens_are_rmw_zenohs():
    """The examples of rmw_zenoh's docs/design.md, rebuilt; and the SDK's own parser reads the bridge's tokens."""
    from zenoh_ros2_sdk.discovery import _parse_liveliness_keyexpr
    from zenoh_ros2_sdk.keyexpr import topic_keyexpr
    from zenoh_ros2_sdk.qos import QosProfile

    h = PUBLISHED["std_msgs/msg/String"]
    assert data_key(0, "/robot1/chatter", M.STRING, h) == f"0/robot1/chatter/std_msgs::msg::dds_::String_/{h}"
    assert data_key(2, "/add_two_ints", "example_interfaces/srv/AddTwoInts", PUBLISHED[
        "example_interfaces/srv/AddTwoInts"]) == ("2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/"
                                                  + PUBLISHED["example_interfaces/srv/AddTwoInts"])
    listener = Node(0, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "/", "listener")
    assert listener.token() == "@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    assert listener.endpoint_token(10, Kind.SUBSCRIPTION, "/chatter", M.STRING, h) == (
        f"@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/{h}/"
        "::,10:,:,:,,")
    assert QosProfile().encode() == DEFAULT_QOS
    node = Node(3, "742f161b28be117f33e9f7a63084ad51", 0, NS, "bridge")
    for name, ros_type in TOPICS.items():
        full = name if name.startswith("/") else f"{NS}/{name}"
        th = M.Interfaces().type(ros_type).hash
        assert data_key(3, full, ros_type, th) == topic_keyexpr(3, full, dds_type_name(ros_type), th)
        parsed = _parse_liveliness_keyexpr(node.endpoint_token(4, Kind.PUBLISHER, full, ros_type, th))
        assert parsed["kind"] == "MP" and parsed["qualified_name"] == full and parsed["namespace"] == NS
        assert parsed["node_name"] == "bridge" and parsed["type_hash"] == th and parsed["domain_id"] == 3
        assert parsed["dds_type"] == dds_type_name(ros_type) and parsed["qos"] == DEFAULT_QOS
    assert mangle("/") == "%" and mangle("/a/b") == "%a%b"
    assert [Ros2Config().name(n) for n in ("slave/mode", "/diagnostics", SERVICE)] == [
        "/palpate/slave/mode", "/diagnostics", IDENTIFY]
    assert join_name("/", "x") == "/x" and join_name("/", "~/x", "n") == "/n/x"
    with pytest.raises(ValueError, match="needs a node name"):
        join_name("/a", "~/x")


def test_attachments_read_both_ways():
    from zenoh_ros2_sdk.attachment import Attachment

    gid = bytes(range(16))
    ours = attachment(41, 1_700_000_000_000_000_001, gid)
    assert len(ours) == 33   # int64, int64, a one-byte length, 16 bytes (rmw_zenoh's attachment_helpers)
    theirs = Attachment.from_bytes(ours)
    assert (theirs.sequence_id, theirs.timestamp_ns, theirs.gid) == (41, 1_700_000_000_000_000_001, gid)
    assert parse_attachment(Attachment(7, 9, gid[::-1]).to_bytes()) == (7, 9, gid[::-1])
    for bad, why in ((ours[:16], "at least 17 bytes"), (ours[:-1], "says its GID has 16 bytes but 15")):
        with pytest.raises(ValueError, match=why):
            parse_attachment(bad)
    with pytest.raises(ValueError, match="16 bytes"):
        attachment(1, 2, b"short")


def test_bad_names_and_settings_are_refused():
    for name, why in (("palpate", "must start with '/'"), ("/a//b", "must start with '/'"), ("/a/", "not end"),
                      ("/a-b", "not a ROS name token"), ("/1a", "not a ROS name token")):
        with pytest.raises(ValueError, match=why):
            check_name(name)
    for kwargs, why in (({"domain": 233}, "domain id"), ({"distro": "foxy"}, "unknown ROS 2 distribution"),
                        ({"namespace": "/my-lab"}, "not a ROS name token"), ({"node": "a/b"}, "not a ROS name token"),
                        ({"rate": 0.0}, "--rate"), ({"status_rate": float("nan")}, "--status-rate"),
                        ({"connect": ("tcp/localhost",)}, "--ros-connect")):
        with pytest.raises(ConfigError, match=why):
            Ros2Config(**kwargs)


def test_the_command_line_says_what_to_do(monkeypatch, capsys):
    from teleop.cli import main as cli

    assert cli(["ros2-bridge", "--ros-connect", "none"]) == 2
    assert "give --ros-listen" in capsys.readouterr().err
    monkeypatch.setenv("ROS_DOMAIN_ID", "lab")
    assert cli(["ros2-bridge", "--ros-listen", "tcp/127.0.0.1:0"]) == 2
    assert "ROS_DOMAIN_ID='lab' is not an integer" in capsys.readouterr().err
    with pytest.raises(SystemExit):   # argparse's own error exit
        cli(["loopback", "--ros2", "tcp/nowhere"])
    assert "HOST:PORT" in capsys.readouterr().err


# ---------------------------------------------------------------- the translation, without Zenoh
def test_malformed_samples_and_events_are_counted_never_raised():
    t = _Translator(M.Interfaces(), "s")
    good = P.encode(P.MsgType.SLAVE_STATE, 1, 1.0, [0.1, 0.2, 0.3, 0.01, 0.02, 0.03, 0.0])
    assert [topic for topic, _ in t.sample("slave/state", good, 5)] == ["slave/joint_states", "slave/tip_pose"]
    nan = P.encode(P.MsgType.SLAVE_STATE, 2, 1.0, [np.nan, 0, 0, 0, 0, 0, 0])
    wrong = P.encode(P.MsgType.ESTIMATE, 3, 1.0, np.zeros(23))
    for data in (b"junk", nan, wrong, good[:-8]):
        assert t.sample("slave/state", data, 5) == []
    assert t.event(b"{not json", 5) == [] and t.event(b'{"no": "type"}', 5) == []
    assert t.event(b'{"type": "config", "t": 1}', 5) == []   # known, but nothing for ROS
    assert sum(t.rejected.values()) == 6 and all(k.startswith(("slave/state: ", "slave/events: ")) for k in t.rejected)
    assert any("non-finite" in k for k in t.rejected) and any("expected a SLAVE_STATE" in k for k in t.rejected)
    for k in range(2 * P.MAX_REASONS):   # hostile traffic that varies the reason cannot grow the table
        t.sample("slave/status", P.HEADER.pack(b"PL", P.VERSION, 4, 1, float(10 ** 11 + k), 6, 0) + bytes(48), 5)
    assert len(t.rejected) <= P.MAX_REASONS + 1 and t.rejected.get("other", 0) > 0


def test_mode_faults_and_identifications_become_topics():
    i = M.Interfaces()
    t = _Translator(i, "s")
    assert t.diagnostics(5).status[0].level == M.STALE   # nothing from the slave yet
    status = P.encode(P.MsgType.STATUS, 1, 1.0, [int(P.Mode.SAFE_HOLD), int(P.Fault.MASTER_SILENT), 1, 0, 0, 2],
                      flags=int(P.Mode.SAFE_HOLD))
    out = dict(t.sample("slave/status", status, 5))
    assert out["slave/mode"].data == "SAFE_HOLD"
    d = out["/diagnostics"].status[0]   # a mode change is reported at once
    assert d.level == M.ERROR and d.name == "palpate/s/slave" and "MASTER_SILENT" in d.message
    assert {kv.key: kv.value for kv in d.values}["watchdog_trips"] == "1"
    assert "/diagnostics" not in dict(t.sample("slave/status", status, 6))   # the same mode: the periodic one only
    t.status_at -= 3.0   # a slave silent for 3 s: its last status is stale
    d = t.diagnostics(6).status[0]
    assert d.level == M.STALE and d.message.startswith("no status from the slave for 3 s (last: SAFE_HOLD)")
    [(topic, msg)] = t.event(json.dumps({"type": "fault", "t": 1, "error": "master silent for 0.1 s"}).encode(), 7)
    assert topic == "/diagnostics" and msg.status[0].message == "master silent for 0.1 s"
    [(topic, msg)] = t.event(json.dumps({"type": "mode", "t": 5.0, "mode": "RESYNC"}).encode(), 8)
    assert (topic, msg.data) == ("slave/mode", "RESYNC")
    # a STATUS sent before that mode change, taken after it (same tick): its old mode is not shown again
    older = P.encode(P.MsgType.STATUS, 2, 4.99, [int(P.Mode.SAFE_HOLD), 0, 1, 0, 0, 2], flags=int(P.Mode.SAFE_HOLD))
    assert t.sample("slave/status", older, 8) == []
    newer = P.encode(P.MsgType.STATUS, 3, 5.01, [int(P.Mode.RESYNC), 0, 1, 0, 0, 2], flags=int(P.Mode.RESYNC))
    assert dict(t.sample("slave/status", newer, 8))["slave/mode"].data == "RESYNC"
    zone = {"id": "zone-1", "label": "A", "class": "gel"}
    [(topic, msg)] = t.event(json.dumps({"type": "identification", "t": 1, "zone": zone,
                                         "record": {"t": [0.0] * 1000}}).encode(), 9)
    assert topic == "identification" and json.loads(msg.data) == {"session": "s", "zone": zone}


# ---------------------------------------------------------------- a live bridge
class _Session:
    """A stand-in for a palpate session: publishers of its streams, and a slave/identify that answers when
    ``release`` is set (at once by default)."""

    def __init__(self, port: int, name: str) -> None:
        import zenoh

        self.z = zenoh.open(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)).config())
        keys = P.Keys(name)
        self.pub = {k: self.z.declare_publisher(getattr(keys, k)) for k in ("master_state", "slave_state", "estimate")}
        self.asked = 0
        self.release = threading.Event()
        self.release.set()

        def identify(query) -> None:
            self.asked += 1

            def answer() -> None:   # off Zenoh's thread: the query is kept until the test releases it
                self.release.wait(30)
                query.reply(query.key_expr, json.dumps({"schema_version": 1, "ok": True, "zone": {"id": "zone-1"}}))
                query.drop()

            threading.Thread(target=answer, daemon=True).start()

        self.qa = self.z.declare_queryable(keys.identify, identify)

    def close(self) -> None:
        self.qa.undeclare()
        self.z.close()


def _discover(list_names, port: int, want: dict, deadline: float = 20.0, ended=None) -> dict:
    """``list_names`` (the SDK's get_topic_names_and_types or get_service_names_and_types) asked again until every
    name in ``want`` is listed with its type, or ``deadline`` s have passed, or ``ended`` (an Event: the session
    has gone) is set; the last answer.  Discovery is a liveliness query whose replies are taken for a fixed time:
    on a loaded machine (all on one core) some come after it, and the next query sees them."""
    t_end = time.monotonic() + deadline
    while True:
        found = dict(list_names(router_port=port, timeout=2.0))
        if (all(found.get(n) == [t] for n, t in want.items()) or time.monotonic() > t_end
                or (ended is not None and ended.is_set())):
            return found
        time.sleep(0.2)


def _start_bridge(session: str, rate: float):
    pa, pb = free_port(), free_port()
    stop, out = threading.Event(), {}
    ros = Ros2Config(connect=(), listen=(f"tcp/127.0.0.1:{pb}",), rate=rate, namespace=NS)
    ready = threading.Event()

    def run() -> None:
        try:
            out["summary"] = main(ZenohOptions(listen=(f"tcp/127.0.0.1:{pa}",)).config(), session, ros, stop=stop,
                                  on_ready=lambda s: ready.set(), identify_timeout=10.0)
        except Exception as exc:   # reported by the test
            out["error"] = exc
            ready.set()

    th = threading.Thread(target=run, daemon=True)
    th.start()
    assert ready.wait(30) and "error" not in out, out
    return pa, pb, stop, th, out


def test_a_live_bridge_is_seen_and_decoded_by_the_sdk(sdk):
    """Topics with the right types and values, at most ``rate`` per second; discovery; the identify service, one
    request at a time; malformed samples and requests refused."""
    import zenoh
    from zenoh_ros2_sdk import ROS2ServiceClient, ROS2Subscriber
    from zenoh_ros2_sdk.discovery import get_service_names_and_types, get_topic_names_and_types

    rate = 50.0
    pa, pb, stop, th, out = _start_bridge("ros2test", rate)
    fake = _Session(pa, "ros2test")
    got: dict[str, list] = {"master": [], "slave": [], "wrench": []}
    subs = [ROS2Subscriber(f"{NS}/master/joint_states", M.JOINT_STATE, got["master"].append, router_port=pb),
            ROS2Subscriber(f"{NS}/slave/joint_states", M.JOINT_STATE, got["slave"].append, router_port=pb),
            ROS2Subscriber(f"{NS}/slave/estimated_wrench", M.WRENCH_STAMPED, got["wrench"].append, router_port=pb)]
    i = M.Interfaces()
    key = data_key(0, IDENTIFY, M.TRIGGER, i.type(M.TRIGGER).hash)
    request = i.encode(i.store.types[f"{M.TRIGGER}_Request"](structure_needs_at_least_one_member=0),
                       f"{M.TRIGGER}_Request")
    gid = bytes(range(100, 116))
    z = zenoh.open(ZenohOptions(connect=(f"tcp/127.0.0.1:{pb}",)).config())

    def call(seq: int, payload=request, with_attachment: bool = True):
        """A raw request, to see the reply's attachment: (response, (sequence number, GID) or None)."""
        [r] = list(z.get(key, payload=payload, timeout=20.0,
                         attachment=attachment(seq, time.time_ns(), gid) if with_attachment else None))
        att = r.ok.attachment
        got_back = None if att is None else parse_attachment(att.to_bytes())
        return i.decode(r.ok.payload.to_bytes(), f"{M.TRIGGER}_Response"), got_back and got_back[::2]

    try:
        sent = {"master": set(), "slave": set(), "wrench": set()}
        rng = np.random.default_rng(11)
        deadline, seq = time.monotonic() + 60.0, 0
        # ~1 kHz, every sample different, until each subscriber has had 100 messages (and at least 2 s)
        t_min = time.monotonic() + 2.0
        while (time.monotonic() < t_min or min(map(len, got.values())) < 100) and time.monotonic() < deadline:
            seq += 1
            q, qd, tau, f = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3), rng.uniform(-0.1, 0.1, 3), rng.normal(size=3)
            fake.pub["master_state"].put(P.encode(P.MsgType.MASTER_STATE, seq, P.now(), [*q, *qd, 0, 0, 0, 0, 0, 0]))
            fake.pub["slave_state"].put(P.encode(P.MsgType.SLAVE_STATE, seq, P.now(), [*q, *tau, 0]))
            est = np.zeros(P.COUNTS[P.MsgType.ESTIMATE])
            est[:3] = f
            fake.pub["estimate"].put(P.encode(P.MsgType.ESTIMATE, seq, P.now(), est))
            sent["master"].add((*q, *qd))
            sent["slave"].add((*q, *tau))
            sent["wrench"].add(tuple(f))
            time.sleep(0.001)
        # malformed samples last, one per stream: each ring keeps it until the bridge takes it
        fake.pub["slave_state"].put(b"junk")
        fake.pub["master_state"].put(P.encode(P.MsgType.MASTER_STATE, seq + 1, P.now(), [np.inf] + [0.0] * 11))
        topics = _discover(get_topic_names_and_types, pb, {Ros2Config().name(n): t for n, t in TOPICS.items()})
        services = _discover(get_service_names_and_types, pb, {IDENTIFY: M.TRIGGER})
        # the SDK cannot read an empty request from a .srv file: give it the request as rosidl has it, one uint8
        response = (INTERFACES / "std_srvs" / "srv" / "Trigger.srv").read_text().split("---")[1]
        client = ROS2ServiceClient(IDENTIFY, M.TRIGGER, router_port=pb, timeout=20.0,
                                   request_definition="uint8 structure_needs_at_least_one_member\n",
                                   response_definition=response)
        reply = client.call()
        raw = call(7)
        # one at a time: while a request waits for the slave, another is refused at once, without asking it
        fake.release.clear()
        pending: dict = {}
        first = threading.Thread(target=lambda: pending.setdefault("reply", call(9)), daemon=True)
        first.start()
        while fake.asked < 3 and first.is_alive():
            time.sleep(0.01)
        busy = call(10)
        fake.release.set()
        first.join(20)
        bad = call(8, payload=b"\x00\x01")
        none = call(11, with_attachment=False)
    finally:
        fake.release.set()
        z.close()
        for s in subs:
            s.close()
        stop.set()
        th.join(10)
        fake.close()
    summary = out["summary"]
    # types and discovery
    for name, ros_type in TOPICS.items():
        full = Ros2Config().name(name)
        assert topics.get(full) == [ros_type], (full, topics)
    assert services.get(IDENTIFY) == [M.TRIGGER], services
    # values: every message is one sample's, exactly
    for what, key_of in (("master", lambda m: (*m.position, *m.velocity)),
                         ("slave", lambda m: (*m.position, *m.effort)),
                         ("wrench", lambda m: (m.wrench.force.x, m.wrench.force.y, m.wrench.force.z))):
        assert len(got[what]) >= 100, (what, len(got[what]))
        assert all(key_of(m) in sent[what] for m in got[what]), what
    assert got["master"][0].name == ["master_waist", "master_shoulder", "master_elbow"]
    assert got["wrench"][0].header.frame_id == "slave_base"
    # the rate: at most one message per period on each topic (header stamps: the bridge's clock when it took it)
    for what, msgs in got.items():
        stamps = [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in msgs]
        assert len(stamps) <= rate * (stamps[-1] - stamps[0]) + 2, (what, len(stamps), stamps[-1] - stamps[0])
    # refusals: counted, and the bridge went on (it answered the service after them)
    assert any(k.startswith("slave/state: message of 4 bytes") for k in summary.rejected), summary.rejected
    assert any(k.startswith("master/state: MASTER_STATE has non-finite") for k in summary.rejected), summary.rejected
    # the service: the slave's answer, forwarded, with the request's sequence number and GID
    assert reply is not None and reply.success is True and json.loads(reply.message)["zone"]["id"] == "zone-1"
    assert raw[0].success is True and raw[1] == (7, gid)
    ok9, busy10 = pending["reply"], busy
    assert ok9[0].success is True and ok9[1] == (9, gid)
    assert busy10[0].success is False and "already running" in busy10[0].message and busy10[1] == (10, gid)
    # malformed requests: refused without asking the slave
    assert bad[0].success is False and "not a std_srvs/srv/Trigger request" in bad[0].message and bad[1] == (8, gid)
    assert none[0].success is False and "refused" in none[0].message and none[1] is None
    assert fake.asked == 3 and summary.calls == 6


def test_loopback_with_ros2_publishes_the_sessions_streams(tmp_path, sdk):
    """``palpate loopback --ros2``: a zenoh-ros2-sdk subscriber gets both arms' joint states and the estimated
    wrench, each equal to a sample the session recorded; discovery lists the topics."""
    from foxglove_client import UrlWatcher
    from zenoh_ros2_sdk import ROS2Subscriber
    from zenoh_ros2_sdk.discovery import get_topic_names_and_types

    from teleop.nodes.loopback import loopback
    from teleop.record.reader import read_recording

    rec_path = tmp_path / "loopback.mcap"
    log = UrlWatcher(tmp_path / "log.txt", pattern=r"(?<=ROS peers: connect to )tcp/127\.0\.0\.1:[0-9]+")
    got: dict[str, list] = {"master": [], "slave": [], "wrench": []}
    seen: dict = {}
    ended = threading.Event()

    def watch() -> None:   # a ROS 2 peer, as a ROS user's node would connect to the printed endpoint
        while not (log.got_url.wait(0.2) or ended.is_set()):
            pass
        if log.url is None:
            seen["error"] = "the bridge printed no ROS endpoint"
            return
        port = int(log.url.rsplit(":", 1)[1])
        subs = [ROS2Subscriber(f"{NS}/master/joint_states", M.JOINT_STATE, got["master"].append, router_port=port),
                ROS2Subscriber(f"{NS}/slave/joint_states", M.JOINT_STATE, got["slave"].append, router_port=port),
                ROS2Subscriber(f"{NS}/slave/estimated_wrench", M.WRENCH_STAMPED, got["wrench"].append,
                               router_port=port)]
        while min(len(v) for v in got.values()) < 1 and not ended.is_set():   # the bridge is publishing
            time.sleep(0.05)
        # discovery while the session runs (after its end only this listener's own subscriptions would be listed)
        seen["topics"] = _discover(get_topic_names_and_types, port,
                                   {n if n.startswith("/") else f"{NS}/{n}": t for n, t in TOPICS.items()},
                                   ended=ended)
        while min(len(v) for v in got.values()) < 1000 and not ended.is_set():   # until enough, or the end
            time.sleep(0.2)
        for s in subs:
            s.close()

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        report = loopback(duration=20, seed=4, record=str(rec_path), stream=log, ros2="none")
    finally:
        ended.set()
    watcher.join(30)
    assert not watcher.is_alive() and "error" not in seen, seen
    assert report["status"] == 0, (tmp_path / "log.txt").read_text()[-2000:]
    for name, ros_type in TOPICS.items():
        full = name if name.startswith("/") else f"{NS}/{name}"
        assert seen["topics"].get(full) == [ros_type], (full, seen["topics"])
    rec = read_recording(rec_path)
    ms, ss, est = rec.stream("master/state"), rec.stream("slave/state"), rec.stream("slave/estimate")
    recorded = {"master": {tuple(r) for r in np.hstack([ms.field("q"), ms.field("qd")])},
                "slave": {tuple(r) for r in np.hstack([ss.field("q"), ss.field("tau")])},
                "wrench": {tuple(r) for r in est.field("f")}}
    key = {"master": lambda m: (*m.position, *m.velocity), "slave": lambda m: (*m.position, *m.effort),
           "wrench": lambda m: (m.wrench.force.x, m.wrench.force.y, m.wrench.force.z)}
    for what, msgs in got.items():
        # (at least 1 s of the default 100 Hz: the session streams from the slave's start to the end of --duration)
        assert len(msgs) >= 100, (what, len(msgs), (tmp_path / "log.txt").read_text()[-2000:])
        match = [key[what](m) in recorded[what] for m in msgs]
        # the recorder may join after the bridge: only a first few may be from before the recording began
        first = match.index(True)
        assert first < 100 and all(match[first:]), (what, first, match.count(False))
        # never above the configured rate (the default)
        span = msgs[-1].header.stamp.sec - msgs[0].header.stamp.sec + 1e-9 * (
            msgs[-1].header.stamp.nanosec - msgs[0].header.stamp.nanosec)
        assert len(msgs) <= DEFAULT_RATE * span + 2, (what, len(msgs), span)
