"""The wire protocol: exact layout, round trips, and hostile input (hypothesis)."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from device.errors import ProtocolError
from teleop.transport.protocol import (
    COUNTS,
    ENERGY_AT,
    HEADER,
    HEADER_SIZE,
    LAYOUT,
    MAGIC,
    VERSION,
    Inbox,
    Keys,
    MsgType,
    decode,
    encode,
)


def _values(msg_type):
    """Valid values for a type: each block within its range."""
    blocks = [st.lists(st.floats(-0.99 * lim, 0.99 * lim, allow_nan=False), min_size=n, max_size=n)
              for _, n, lim in LAYOUT[msg_type]]
    return st.tuples(*blocks).map(lambda bs: [x for b in bs for x in b])


@st.composite
def messages(draw):
    t = draw(st.sampled_from(list(MsgType)))
    return t, draw(st.integers(0, 2**32 - 1)), draw(st.floats(-1e9, 1e9, allow_nan=False)), draw(_values(t)), draw(st.integers(0, 2**16 - 1))


@given(messages())
@settings(max_examples=300, deadline=None)
def test_encode_decode_round_trip(m):
    t, seq, ts, vals, flags = m
    data = encode(t, seq, ts, vals, flags)
    assert len(data) == HEADER_SIZE + 8 * COUNTS[t]
    msg = decode(data, t)
    assert (msg.type, msg.seq, msg.t, msg.flags) == (t, seq, ts, flags)
    assert np.array_equal(msg.values, np.array(vals, dtype=float))


def test_exact_byte_layout():
    data = encode(MsgType.SLAVE_STATE, 7, 1.5, [0.1, 0.2, -0.3, 0.01, 0.02, 0.03, 0.9], flags=3)
    assert data[:2] == b"PL" and data[2] == 2 and data[3] == 2
    assert struct.unpack_from("<IdHH", data, 4) == (7, 1.5, 7, 3)
    assert struct.unpack_from("<7d", data, 20) == (0.1, 0.2, -0.3, 0.01, 0.02, 0.03, 0.9)
    assert decode(data).field("f_desired")[0] == 0.9


@given(st.binary(max_size=200))
@settings(max_examples=500, deadline=None)
def test_arbitrary_bytes_never_raise_anything_but_protocol_errors(data):
    try:
        decode(data)
    except ProtocolError:
        pass


@given(messages(), st.data())
@settings(max_examples=300, deadline=None)
def test_corrupted_messages_are_rejected_with_a_reason(m, data):
    t, seq, ts, vals, flags = m
    raw = bytearray(encode(t, seq, ts, vals, flags))
    how = data.draw(st.sampled_from(["truncate", "extend", "magic", "version", "type", "count", "nan", "range",
                                     "timestamp"]))
    if how == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    elif how == "extend":
        raw += b"\x00" * data.draw(st.integers(1, 16))
    elif how == "magic":
        raw[0] ^= 0xFF
    elif how == "version":
        raw[2] = data.draw(st.integers(0, 255).filter(lambda v: v != VERSION))
    elif how == "type":
        raw[3] = data.draw(st.integers(7, 255))
    elif how == "count":
        struct.pack_into("<H", raw, 16, COUNTS[t] + data.draw(st.integers(1, 5)))
    elif how == "nan":
        struct.pack_into("<d", raw, HEADER_SIZE + 8 * data.draw(st.integers(0, COUNTS[t] - 1)), float("nan"))
    elif how == "range":
        struct.pack_into("<d", raw, HEADER_SIZE, 1e300)
    elif how == "timestamp":   # finite but beyond what a recording's nanosecond times can hold
        struct.pack_into("<d", raw, 8, data.draw(st.sampled_from([1.8e10 * 1.0001, -1e300, 1e300, float("inf")])))
    with pytest.raises(ProtocolError):
        decode(bytes(raw), t)


def test_inbox_counts_rejections_and_drops_stale_samples():
    box = Inbox(MsgType.MASTER_STATE)
    ok = lambda seq: encode(MsgType.MASTER_STATE, seq, 1.0, np.zeros(12))
    box.on_bytes(ok(10))
    box.on_bytes(ok(9))           # reordered: dropped
    box.on_bytes(ok(10))          # duplicate: dropped
    box.on_bytes(b"garbage")      # rejected
    box.on_bytes(encode(MsgType.ESTIMATE, 11, 1.0, np.zeros(23)))  # wrong type for this key
    box.on_bytes(ok(13))          # accepted, two lost
    msg, _ = box.latest()
    s = box.stats
    assert msg.seq == 13 and s.accepted == 2 and s.stale == 2 and s.rejected == 2 and s.gaps == 2
    assert set(s.reasons) and all(isinstance(k, str) for k in s.reasons)


@given(st.lists(st.binary(max_size=120), max_size=30))
@settings(max_examples=100, deadline=None)
def test_inbox_never_raises_on_hostile_streams(chunks):
    box = Inbox(MsgType.ESTIMATE)
    for c in chunks:
        box.on_bytes(c)
    assert box.stats.received == len(chunks)


def test_session_names_are_validated():
    assert Keys("lab-1").estimate == "palpate/lab-1/slave/estimate"
    for bad in ("", "a/b", "x*", "has space"):
        with pytest.raises(ProtocolError):
            Keys(bad).estimate


class _Ring:
    """A subscriber with a bounded channel that keeps the newest samples (like zenoh.handlers.RingChannel)."""

    def __init__(self, capacity):
        self.capacity, self.samples = capacity, []

    def put(self, data):
        self.samples = (self.samples + [type("S", (), {"payload": type("P", (), {"to_bytes": lambda s, d=data: d})()})()])[-self.capacity:]

    def try_recv(self):
        return self.samples.pop(0) if self.samples else None


def test_inbox_polls_a_channel_subscriber_and_counts_what_the_ring_dropped():
    box = Inbox(MsgType.MASTER_STATE)
    ring = _Ring(capacity=4)
    ok = lambda seq: encode(MsgType.MASTER_STATE, seq, 1.0, np.full(12, 0.01 * seq))
    ring.put(ok(1))
    assert box.poll(ring) == 1 and box.latest()[0].seq == 1
    assert box.poll(ring) == 0                       # nothing waiting: nothing decoded, nothing raised
    for seq in range(2, 12):                         # a stalled reader: the ring keeps the newest 4
        ring.put(ok(seq))
    ring.put(b"\x00" * 7)                            # and a malformed sample pushes 8 out: 9, 10, 11, junk
    assert box.poll(ring) == 4
    msg, _ = box.latest()
    s = box.stats
    assert msg.seq == 11 and np.allclose(msg.field("q"), 0.11)
    assert s.accepted == 4 and s.rejected == 1 and s.gaps == 7   # 2..8 never decoded: counted as lost


def test_rejection_reasons_stay_bounded_under_varied_garbage():
    """Malformed samples whose error text carries the bad value are all counted, under at most MAX_REASONS keys."""
    rng = np.random.default_rng(5)
    from teleop.transport.protocol import MAX_REASONS

    box = Inbox(MsgType.MASTER_STATE)
    for _ in range(500):
        box.on_bytes(bytes(rng.integers(0, 256, int(rng.integers(0, 200)), dtype=np.uint8)))
    assert box.stats.rejected == 500 and sum(box.stats.reasons.values()) == 500
    assert len(box.stats.reasons) <= MAX_REASONS + 1                     # + "other"


# ---------------------------------------------------------------- versions
def _load_v1_reader():
    """tests/decode_stream_v1.py: the third-party reader example as it shipped with protocol version 1."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("decode_stream_v1", Path(__file__).with_name("decode_stream_v1.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_version_2_carries_the_port_energies_and_a_version_1_reader_refuses_it_by_name():
    assert VERSION == 2
    values = [0.1, 0.2, -0.3, 0.0, 0.0, 0.0, 0.5, 0.0, -1.0, 1.25, 0.75, 0.125]
    data = encode(MsgType.MASTER_STATE, 3, 2.0, values)
    assert data[2] == 2 and len(data) == HEADER_SIZE + 8 * 12
    msg = decode(data, MsgType.MASTER_STATE)
    assert msg.field("energy").tolist() == [1.25, 0.75, 0.125] and ENERGY_AT[MsgType.MASTER_STATE] == 9
    est = np.zeros(COUNTS[MsgType.ESTIMATE])
    est[ENERGY_AT[MsgType.ESTIMATE]:] = (2.0, 1.0, 0.5)
    assert decode(encode(MsgType.ESTIMATE, 1, 1.0, est)).field("energy").tolist() == [2.0, 1.0, 0.5]
    v1 = _load_v1_reader()
    with pytest.raises(ValueError, match=r"not a palpate v1 message \(magic b'PL', version 2\)"):
        v1.decode(data)


def test_a_version_1_message_is_refused_naming_both_versions_and_the_upgrade():
    v1_master_state = HEADER.pack(MAGIC, 1, int(MsgType.MASTER_STATE), 0, 1.0, 9, 0) + b"\x00" * 72
    with pytest.raises(ProtocolError, match=r"protocol version 1 is not supported \(this build speaks 2; upgrade the "
                                            r"sender"):
        decode(v1_master_state)
    newer = bytearray(encode(MsgType.MASTER_STATE, 0, 1.0, np.zeros(12)))
    newer[2] = 3
    with pytest.raises(ProtocolError, match="version 3 is not supported .*upgrade this reader"):
        decode(bytes(newer))
    box = Inbox(MsgType.MASTER_STATE)
    box.on_bytes(v1_master_state)   # counted under its reason, never raised
    assert box.stats.rejected == 1 and any("version 1" in r for r in box.stats.reasons)


def test_the_example_reader_speaks_the_current_version():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "decode_stream.py"
    spec = importlib.util.spec_from_file_location("decode_stream", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rng = np.random.default_rng(2)
    for t in MsgType:
        vals = rng.uniform(-0.5, 0.5, COUNTS[t])
        out = mod.decode(encode(t, 5, 1.0, vals))
        assert out["type"] == t.name and [f for f, _, _ in LAYOUT[t]] == [k for k in out if k not in ("type", "seq", "t", "flags")]
