"""The Foxglove WebSocket test client (tests/foxglove_client.py) against a real foxglove-sdk server.

Each test starts ``foxglove.start_server`` on a free loopback port with its own ``foxglove.Context``
and checks what a user's Foxglove app would see: the advertised channels and schemas, and the
decoded messages with their exact values and log times.  The protocol has no acknowledgement of a
subscribe, and the SDK drops what is logged before the subscription is in place, so the tests either
log after the server's ``on_subscribe`` callback or log continuously from a thread.
"""

from __future__ import annotations

import base64
import json
import threading
import time
from contextlib import contextmanager

import foxglove
import numpy as np
import pytest
from foxglove import messages as fm
from foxglove.channels import FrameTransformsChannel
from foxglove_client import FoxgloveClient
from google.protobuf.timestamp_pb2 import Timestamp
from websockets.sync.server import serve

from teleop.transport.session import free_port

HANG = 10.0  # s, hang guard only
CONTACT_SCHEMA = {
    "type": "object",
    "properties": {"force": {"type": "array", "items": {"type": "number"}}, "zone": {"type": "string"}, "n": {"type": "integer"}},
}


class Subscriptions(foxglove.websocket.ServerListener):
    """A foxglove ServerListener counting the subscriptions the server has put in place (other callbacks:
    the protocol's no-op defaults; the SDK logs an error for a listener missing one it calls)."""

    def __init__(self):
        self.cond = threading.Condition()
        self.topics: list[str] = []

    def on_subscribe(self, client, channel):
        with self.cond:
            self.topics.append(channel.topic)
            self.cond.notify_all()

    def wait(self, n: int) -> None:
        with self.cond:
            assert self.cond.wait_for(lambda: len(self.topics) >= n, HANG), (
                f"server saw {self.topics}, expected {n} subscriptions"
            )


@contextmanager
def sdk_server(**kw):
    """A foxglove-sdk server on a free loopback port: yields (context, server, url, subscriptions)."""
    ctx, subs, port = foxglove.Context(), Subscriptions(), free_port()
    server = foxglove.start_server(host="127.0.0.1", port=port, context=ctx, server_listener=subs, **kw)
    try:
        yield ctx, server, f"ws://127.0.0.1:{port}", subs
    finally:
        server.stop()


def contact_channel(ctx):
    schema = foxglove.Schema(name="palpate.Contact", encoding="jsonschema", data=json.dumps(CONTACT_SCHEMA).encode())
    return foxglove.Channel("/contact", schema=schema, message_encoding="json", context=ctx)


def test_json_and_protobuf_channels_arrive_decoded_with_exact_values():
    rng = np.random.default_rng(16)
    with sdk_server() as (ctx, _, url, subs):
        contact, tf = contact_channel(ctx), FrameTransformsChannel("/tf", context=ctx)
        contact.log({"force": [9.0], "zone": "before", "n": 0}, log_time=1)  # nobody subscribed: not kept
        with FoxgloveClient(url, timeout=HANG) as client:
            assert client.server_info["op"] == "serverInfo"
            chans = client.wait_for_channels(["/contact", "/tf"], HANG)
            assert (chans["/contact"].encoding, chans["/contact"].schema_encoding) == ("json", "jsonschema")
            assert chans["/contact"].schema_name == "palpate.Contact"
            assert json.loads(chans["/contact"].schema) == CONTACT_SCHEMA
            assert (chans["/tf"].encoding, chans["/tf"].schema_encoding) == ("protobuf", "protobuf")
            assert chans["/tf"].schema_name == "foxglove.FrameTransforms"
            assert base64.b64decode(chans["/tf"].schema) == fm.FrameTransforms.get_schema().data

            ids = client.subscribe(["/contact", "/tf"])
            assert len(set(ids.values())) == 2
            subs.wait(2)
            force = rng.normal(0.0, 2.0, 3).tolist()
            contact.log({"force": force, "zone": "gel", "n": 7}, log_time=1_700_000_000_123_456_789)
            trans, quats = rng.normal(0.0, 0.1, (2, 3)), rng.normal(0.0, 1.0, (2, 4))
            tf.log(
                fm.FrameTransforms(
                    transforms=[
                        fm.FrameTransform(
                            timestamp=fm.Timestamp(sec=12, nsec=345),
                            parent_frame_id="world",
                            child_frame_id=f"link{i}",
                            translation=fm.Vector3(x=t[0], y=t[1], z=t[2]),
                            rotation=fm.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
                        )
                        for i, (t, q) in enumerate(zip(trans.tolist(), quats.tolist()))
                    ]
                ),
                log_time=42,
            )
            before = time.time_ns()
            contact.log({"force": [], "zone": "", "n": 1})  # no log_time: the server's clock
            after = time.time_ns()
            got = client.receive(HANG, until=lambda ms: len(ms) >= 3)

    contacts, tfs = [m for m in got if m.topic == "/contact"], [m for m in got if m.topic == "/tf"]
    assert len(contacts) == 2 and len(tfs) == 1
    assert (contacts[0].log_time_ns, tfs[0].log_time_ns) == (1_700_000_000_123_456_789, 42)
    assert contacts[0].data == {"force": force, "zone": "gel", "n": 7}  # floats bit-equal
    transforms = tfs[0].data["transforms"]
    assert len(transforms) == 2
    for i, (tr, t, q) in enumerate(zip(transforms, trans.tolist(), quats.tolist())):
        assert (tr["parent_frame_id"], tr["child_frame_id"]) == ("world", f"link{i}")
        assert tr["translation"] == dict(zip("xyz", t))
        assert tr["rotation"] == dict(zip("xyzw", q))
        stamp = Timestamp()
        stamp.FromJsonString(tr["timestamp"])  # well-known type: an RFC 3339 string
        assert (stamp.seconds, stamp.nanos) == (12, 345)
    assert contacts[1].data == {"force": [], "zone": "", "n": 1}
    assert before <= contacts[1].log_time_ns <= after


def test_client_subscribed_to_one_topic_receives_nothing_of_the_other():
    with sdk_server() as (ctx, _, url, subs):
        a = foxglove.Channel("/a", message_encoding="json", context=ctx)
        b = foxglove.Channel("/b", message_encoding="json", context=ctx)
        stop = threading.Event()

        def publish():  # interleaved, log time = sequence number
            for i in range(10**9):
                if stop.wait(0.002):
                    return
                (a if i % 2 == 0 else b).log({"i": i}, log_time=i)

        with FoxgloveClient(url, timeout=HANG) as only_a, FoxgloveClient(url, timeout=HANG) as both:
            only_a.wait_for_channels(["/a", "/b"], HANG)
            both.wait_for_channels(["/a", "/b"], HANG)
            only_a.subscribe(["/a"])
            both.subscribe(["/a", "/b"])
            subs.wait(3)
            publisher = threading.Thread(target=publish)
            publisher.start()
            try:
                got_a = only_a.receive(HANG, until=lambda ms: len(ms) >= 30)
                got_both = both.receive(HANG, until=lambda ms: sum(m.topic == "/b" for m in ms) >= 30)
            finally:
                stop.set()
                publisher.join(HANG)

    assert {m.topic for m in got_a} == {"/a"}
    assert all(m.data == {"i": m.log_time_ns} and m.log_time_ns % 2 == 0 for m in got_a)
    # /b was live and deliverable while only_a received: both saw /b messages logged inside only_a's window
    lo, hi = got_a[0].log_time_ns, got_a[-1].log_time_ns
    assert any(m.topic == "/b" and lo < m.log_time_ns < hi for m in got_both)
    assert all(m.data == {"i": m.log_time_ns} for m in got_both)


def test_unadvertise_status_time_and_unknown_encoding():
    with sdk_server(capabilities=[foxglove.Capability.Time]) as (ctx, server, url, subs):
        keep = contact_channel(ctx)
        blob = foxglove.Schema(name="palpate.Blob", encoding="", data=b"")
        raw = foxglove.Channel("/raw", schema=blob, message_encoding="palpate-raw", context=ctx)
        with FoxgloveClient(url, timeout=HANG) as client:
            client.wait_for_channels(["/contact", "/raw"], HANG)
            client.subscribe(["/raw"])
            subs.wait(1)
            raw.log(b"\x00\x01\xfe\xff", log_time=5)
            server.publish_status("phantom calibrated", foxglove.websocket.StatusLevel.Warning)
            server.broadcast_time(123_456_789_012)
            keep.close()
            got = client.receive(
                HANG,
                until=lambda ms: (
                    len(ms) >= 1 and "/contact" not in client.channels and client.statuses and client.server_time_ns is not None
                ),
            )
    assert got == [("/raw", 5, b"\x00\x01\xfe\xff")]
    assert "/raw" in client.channels
    assert [(s["message"], s["level"]) for s in client.statuses] == [("phantom calibrated", 1)]
    assert client.server_time_ns == 123_456_789_012


def test_server_stop_ends_receive_with_a_clear_error():
    with sdk_server() as (_, server, url, _), FoxgloveClient(url, timeout=HANG) as client:
        server.stop()
        with pytest.raises(RuntimeError, match="server closed the connection"):
            client.receive(HANG)


def test_a_server_that_selects_no_foxglove_subprotocol_is_refused():
    port = free_port()
    with serve(lambda ws: list(ws), "127.0.0.1", port) as plain:  # a WebSocket server without subprotocols
        thread = threading.Thread(target=plain.serve_forever)
        thread.start()
        try:
            client = FoxgloveClient(f"ws://127.0.0.1:{port}", timeout=HANG)
            with pytest.raises(RuntimeError, match="selected subprotocol None, expected one of"), client:
                pass
        finally:
            plain.shutdown()
            thread.join(HANG)
