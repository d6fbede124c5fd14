"""Recording and replay of palpate sessions as MCAP files (docs/recording.md).

``palpate record`` subscribes to ``palpate/<session>/**`` and writes every
sample it receives, raw, to an MCAP file: one channel per key expression.

* Binary streams (``master/state``, ``slave/state``, ``slave/estimate``,
  ``slave/status``, ``sim/truth``, ``operator/hand``, and any other key whose
  payload is a palpate binary message) use the message encoding
  ``palpate-binary-v1``; their schema (encoding ``jsonschema``) describes the
  decoded message, with the byte layout of :mod:`teleop.transport.protocol` under
  ``x-palpate-layout`` (offsets, sizes, units, ranges, flag meanings).
* ``slave/events`` uses the message encoding ``json`` with a JSON schema of
  the event envelope.
* Two channels are not samples of the session but are written by the
  recorder: ``slave/zones`` (the reply of the zones queryable, polled at
  ``--poll-zones`` Hz, ``json``) and ``alive`` (liveliness changes of
  ``palpate/<session>/alive/*``: ``{"role": ..., "alive": true|false}``, ``json``).
* Any other payload is kept as ``application/octet-stream`` without schema.

Times: the MCAP ``log_time`` is the receive time on the recorder's
CLOCK_MONOTONIC, ns; ``publish_time`` is the sender timestamp of the binary
message header (the sender's CLOCK_MONOTONIC, the same clock on one
machine), ns, or the receive time for JSON and raw payloads; ``sequence`` is
the sender's sequence number (binary) or a per-channel counter.  Gaps in
``sequence`` are samples lost between sender and recorder: ``palpate
record`` reports them, writes them to the ``palpate.stats`` metadata record,
and :func:`read_recording` counts them again (:attr:`Stream.lost`).

The ``sim/scene`` reply (simulation) is stored as the attachment
``sim/scene.json``; the metadata record ``palpate`` holds the session name,
clocks and versions.  The file is written as ``FILE.part`` and renamed to
``FILE`` only once it is complete: Ctrl-C and SIGTERM finish it cleanly, and
a killed recorder leaves a ``.part`` file (``mcap recover`` can salvage it)
but never a truncated ``FILE``.

Reading: :func:`read_recording` (every stream decoded to numpy arrays),
:func:`joint_log_from_recording` (the slave's q and applied τ as an
:class:`estimation.offline.JointLog`, for ``palpate observe``) and
:func:`palpation_records_from_recording` (the palpation records carried by
identification events, for ``palpate identify``).  ``palpate replay``
republishes a recording over Zenoh with its original timing.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import signal
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from device.errors import ConfigError, DataFormatError, ProtocolError

from teleop.transport import protocol as P
BINARY_ENCODING = "palpate-binary-v1"
JSON_ENCODING = "json"
RAW_ENCODING = "application/octet-stream"
SCHEMA_ENCODING = "jsonschema"
PROFILE = "palpate"
SCENE_ATTACHMENT = "sim/scene.json"
ZONES_ATTACHMENT = "slave/zones.json"
#: pseudo-streams written by the recorder itself (relative names)
ZONES_STREAM = "slave/zones"
ALIVE_STREAM = "alive"

#: relative stream name -> message type of the binary streams of a session
STREAM_TYPES: dict[str, P.MsgType] = {
    "master/state": P.MsgType.MASTER_STATE,
    "slave/state": P.MsgType.SLAVE_STATE,
    "slave/estimate": P.MsgType.ESTIMATE,
    "slave/status": P.MsgType.STATUS,
    "sim/truth": P.MsgType.TRUTH,
    "operator/hand": P.MsgType.HAND,
}
JSON_STREAMS = ("slave/events", ZONES_STREAM, ALIVE_STREAM)

#: (unit, meaning) of each value block, per message type (SI)
FIELD_DOCS: dict[P.MsgType, dict[str, tuple[str, str]]] = {
    P.MsgType.MASTER_STATE: {
        "q": ("rad", "master joint positions"),
        "qd": ("rad/s", "master joint velocities (filtered difference)"),
        "f_reflected": ("N", "force the master applies to the operator's hand, base frame"),
    },
    P.MsgType.SLAVE_STATE: {
        "q": ("rad", "slave joint positions q_k read at this cycle"),
        "tau": ("N·m", "joint torque applied over this cycle [t_k, t_k+1] (after saturation)"),
        "f_desired": ("N", "desired normal force during palpation, 0 otherwise"),
    },
    P.MsgType.ESTIMATE: {
        "f": ("N", "estimated force the tip exerts on the tissue F̂_e, base frame"),
        "v": ("m/s", "estimated tip velocity v̂, base frame"),
        "tau_e": ("N·m", "estimated external joint torque τ̂_e"),
        "qd": ("rad/s", "estimated joint velocities q̂̇"),
        "echo_seq": ("1", "sequence number of the newest master state the slave had"),
        "echo_t": ("s", "sender timestamp of that master state"),
        "q_hat": ("rad", "the observer's joint-position state q̂"),
        "zeta": ("rad/s²", "the observer's disturbance state ζ̂ (q̂, q̂̇, ζ̂: its whole state, to resume it offline)"),
    },
    P.MsgType.STATUS: {
        "mode": ("1", "slave mode (teleop.transport.protocol.Mode)"),
        "faults": ("1", "fault bitmask (teleop.transport.protocol.Fault)"),
        "watchdog_trips": ("1", "watchdog trips so far"),
        "rejected": ("1", "master samples rejected so far"),
        "overruns": ("1", "control-loop deadline overruns so far"),
        "zones": ("1", "zones identified so far"),
    },
    P.MsgType.TRUTH: {
        "f_true": ("N", "true force the tip exerts on the tissue (simulation only), base frame"),
        "p_tip": ("m", "true tip position, base frame"),
    },
    P.MsgType.HAND: {
        "p_goal": ("m", "goal of the virtual operator's hand, master frame"),
        "stiffness": ("N/m", "hand stiffness"),
        "damping": ("N·s/m", "hand damping"),
        "grip": ("1", "1 while the operator holds the stylus"),
    },
}


def _flag_bits(msg_type: P.MsgType) -> dict | None:
    if msg_type == P.MsgType.ESTIMATE:
        from estimation.observers.interface import Flags

        return {"meaning": "estimation.observers.interface.Flags bitmask", "bits": {f.name: int(f) for f in Flags if f}}
    if msg_type == P.MsgType.STATUS:
        return {"meaning": "slave mode (teleop.transport.protocol.Mode)", "values": {m.name: int(m) for m in P.Mode}}
    return None


# ---------------------------------------------------------------- schemas
def binary_schema(msg_type: P.MsgType) -> dict:
    """JSON schema of one binary message type: the decoded form plus its byte layout.

    ``properties`` describe the message as :func:`read_recording` decodes it
    (header fields and one array per value block, with units under
    ``x-unit``); ``x-palpate-layout`` gives the wire layout of
    :mod:`teleop.transport.protocol` (little-endian, offsets in bytes).
    """
    msg_type = P.MsgType(msg_type)
    props: dict = {
        "seq": {"type": "integer", "minimum": 0, "maximum": 2**32 - 1,
                "description": "sender sequence number, +1 per message (MCAP sequence)"},
        "t": {"type": "number", "x-unit": "s", "description": "sender timestamp, CLOCK_MONOTONIC (MCAP publish_time)"},
        "flags": {"type": "integer", "minimum": 0, "maximum": 2**16 - 1, "description": "flags (0 if unused)"},
    }
    bits = _flag_bits(msg_type)
    if bits:
        props["flags"]["x-flags"] = bits
    blocks = []
    offset = P.HEADER_SIZE
    for name, n, limit in P.LAYOUT[msg_type]:
        unit, meaning = FIELD_DOCS[msg_type][name]
        props[name] = {"type": "array", "items": {"type": "number", "minimum": -limit, "maximum": limit},
                       "minItems": n, "maxItems": n, "description": meaning, "x-unit": unit,
                       "x-offset": offset}
        blocks.append({"name": name, "offset": offset, "count": n, "type": "float64", "unit": unit,
                       "max_abs": limit})
        offset += 8 * n
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": f"palpate:protocol/v{P.VERSION}/{msg_type.name}",
        "title": f"palpate {msg_type.name}",
        "description": f"palpate wire message {msg_type.name} (teleop/protocol.py, docs/recording.md); "
                       f"the MCAP message data is the raw binary payload described by x-palpate-layout",
        "type": "object",
        "required": ["seq", "t", "flags"] + [b["name"] for b in blocks],
        "properties": props,
        "x-palpate-layout": {
            "message_encoding": BINARY_ENCODING,
            "byte_order": "little",
            "length": offset,
            "header": [
                {"name": "magic", "offset": 0, "size": 2, "type": "bytes", "value": P.MAGIC.decode()},
                {"name": "version", "offset": 2, "size": 1, "type": "uint8", "value": P.VERSION},
                {"name": "type", "offset": 3, "size": 1, "type": "uint8", "value": int(msg_type)},
                {"name": "seq", "offset": 4, "size": 4, "type": "uint32"},
                {"name": "t", "offset": 8, "size": 8, "type": "float64", "unit": "s"},
                {"name": "count", "offset": 16, "size": 2, "type": "uint16", "value": P.COUNTS[msg_type]},
                {"name": "flags", "offset": 18, "size": 2, "type": "uint16"},
            ],
            "values": blocks,
        },
    }


EVENT_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "palpate:events/v1",
    "title": "palpate slave event",
    "description": "UTF-8 JSON event of palpate/<session>/slave/events (docs/recording.md)",
    "type": "object",
    "required": ["schema_version", "type", "t"],
    "properties": {
        "schema_version": {"const": 1},
        "type": {"enum": ["identification", "mode", "fault"], "description": "kind of event (others may follow)"},
        "t": {"type": "number", "x-unit": "s", "description": "sender timestamp, CLOCK_MONOTONIC"},
        "mode": {"type": "string", "description": "mode events: the new mode (teleop.transport.protocol.Mode name)"},
        "why": {"type": "string"},
        "error": {"type": "string", "description": "fault events: what happened"},
        "zone": {"type": "object", "description": "identification events: the zone entry (id, label, position, class, "
                                                   "probabilities, linear, cubic, ...)"},
        "record": {"type": "object", "description": "identification events: the palpation record, arrays t (s since "
                                                     "contact), x (m, nᵀp), v (m/s), f (N, nᵀF̂_e), f_desired (N)"},
        "x0": {"type": ["number", "null"], "x-unit": "m", "description": "contact point along n"},
        "normal": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
    },
    "additionalProperties": True,
}
ZONES_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "palpate:zones/v1",
    "title": "palpate zones listing",
    "description": "reply of the palpate/<session>/slave/zones queryable, polled by the recorder",
    "type": "object",
    "required": ["schema_version", "zones"],
    "properties": {"schema_version": {"const": 1}, "zones": {"type": "array", "items": {"type": "object"}}},
    "additionalProperties": True,
}
ALIVE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "palpate:alive/v1",
    "title": "palpate liveliness change",
    "description": "a liveliness token palpate/<session>/alive/<role> appeared (alive) or vanished",
    "type": "object",
    "required": ["role", "alive", "key"],
    "properties": {"role": {"type": "string"}, "alive": {"type": "boolean"}, "key": {"type": "string"}},
}
_JSON_SCHEMAS = {"slave/events": EVENT_SCHEMA, ZONES_STREAM: ZONES_SCHEMA, ALIVE_STREAM: ALIVE_SCHEMA}


def _palpate_version() -> str:
    try:
        from importlib.metadata import version

        return version("palpate")
    except Exception:  # not installed (source tree)
        return "unknown"


def relative_name(topic: str, session: str | None = None) -> str:
    """``palpate/<session>/slave/state`` -> ``slave/state`` (other topics unchanged)."""
    parts = topic.split("/")
    if len(parts) >= 3 and parts[0] == "palpate" and (session is None or parts[1] == session):
        return "/".join(parts[2:])
    return topic


def _peek_header(data: bytes):
    """(type, seq, t) of a palpate binary payload, or None."""
    if len(data) < P.HEADER_SIZE:
        return None
    magic, version, mtype, seq, t, n, _flags = P.HEADER.unpack_from(data)
    if magic != P.MAGIC or version != P.VERSION or mtype not in P.COUNTS.keys() or not math.isfinite(t):
        return None
    return P.MsgType(mtype), seq, t


# ---------------------------------------------------------------- writing
@dataclass
class ChannelStats:
    """What the writer saw on one channel."""

    topic: str
    encoding: str
    messages: int = 0
    lost: int = 0          # sender sequence gaps
    stale: int = 0         # sequence not increasing (reordered or duplicated)
    malformed: int = 0     # binary channel payloads without a valid palpate header (kept raw)
    _last_seq: int | None = None

    def to_dict(self) -> dict:
        return {"topic": self.topic, "encoding": self.encoding, "messages": self.messages, "lost": self.lost,
                "stale": self.stale, "malformed": self.malformed}


class RecordingWriter:
    """Writes session samples to an MCAP file with palpate's channels and schemas.

    Not thread-safe: one thread writes (the recorder's main loop).  The file
    is written as ``path + ".part"`` and renamed to ``path`` by
    :meth:`close`.

    Parameters
    ----------
    path : str or Path
        Output file (``.mcap``).
    session : str
        Session name; topics are ``palpate/<session>/...``.
    compression : "zstd" | "lz4" | "none"
    metadata : dict of str, optional
        Extra entries of the ``palpate`` metadata record.
    """

    def __init__(self, path, session: str, compression: str = "zstd", metadata: dict | None = None) -> None:
        from mcap.writer import CompressionType, Writer

        self.keys = P.Keys(session)  # validates the name
        self.session = session
        self.path = Path(path)
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise ConfigError(f"compression must be one of {', '.join(comp)}, got {compression!r}")
        if self.path.is_dir():
            raise ConfigError(f"{self.path} is a directory; give a file name such as session.mcap")
        if not self.path.parent.exists():
            raise ConfigError(f"{self.path.parent} does not exist: create the folder or choose another output")
        self.part = self.path.with_name(self.path.name + ".part")
        self._fh = open(self.part, "wb")
        self._writer = Writer(self._fh, compression=comp[compression])
        self._writer.start(profile=PROFILE, library=f"palpate {_palpate_version()}")
        self._schemas: dict[object, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self.stats: dict[str, ChannelStats] = {}
        self.closed = False
        self.started_monotonic_ns = time.monotonic_ns()
        self.started_unix_ns = time.time_ns()
        meta = {
            "session": session,
            "key_prefix": f"palpate/{session}/",
            "protocol_version": str(P.VERSION),
            "palpate_version": _palpate_version(),
            "host": socket.gethostname(),
            "log_time": "receive time, recorder's CLOCK_MONOTONIC, ns",
            "publish_time": "binary: sender timestamp (sender's CLOCK_MONOTONIC), ns; json/raw: receive time",
            "started_monotonic_ns": str(self.started_monotonic_ns),
            "started_unix_ns": str(self.started_unix_ns),
        }
        meta.update({str(k): str(v) for k, v in (metadata or {}).items()})
        self._writer.add_metadata("palpate", meta)

    # ------------------------------------------------------------ channels
    def _schema_id(self, key) -> int:
        if key in self._schemas:
            return self._schemas[key]
        if isinstance(key, P.MsgType):
            name, doc = f"palpate.{key.name}", binary_schema(key)
        else:
            name, doc = f"palpate.{key.replace('/', '.')}", _JSON_SCHEMAS[key]
        sid = self._writer.register_schema(name, SCHEMA_ENCODING, json.dumps(doc, indent=1).encode())
        self._schemas[key] = sid
        return sid

    def _channel(self, topic: str, data: bytes) -> tuple[int, str]:
        ch = self._channels.get(topic)
        if ch is not None:
            return ch
        rel = relative_name(topic, self.session)
        mtype = STREAM_TYPES.get(rel)
        if mtype is None and rel not in JSON_STREAMS:
            head = _peek_header(data)
            mtype = head[0] if head else None
        if mtype is not None:
            encoding, sid = BINARY_ENCODING, self._schema_id(mtype)
            meta = {"stream": rel, "message_type": mtype.name}
        elif rel in JSON_STREAMS:
            encoding, sid, meta = JSON_ENCODING, self._schema_id(rel), {"stream": rel}
        else:
            encoding, sid, meta = RAW_ENCODING, 0, {"stream": rel}
        if rel in (ZONES_STREAM, ALIVE_STREAM):
            meta["origin"] = "recorder"
        cid = self._writer.register_channel(topic, encoding, sid, meta)
        self._channels[topic] = (cid, encoding)
        self.stats[topic] = ChannelStats(topic, encoding)
        return cid, encoding

    # ------------------------------------------------------------ writing
    def add(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Write one received sample (raw payload) on the channel of ``topic``."""
        cid, encoding = self._channel(topic, data)
        st = self.stats[topic]
        publish, seq = log_time_ns, st.messages % 2**32
        if encoding == BINARY_ENCODING:
            head = _peek_header(data)
            if head is None:
                st.malformed += 1
            else:
                _, seq, t = head
                publish = max(0, int(round(t * 1e9)))
                if st._last_seq is not None:
                    ahead = (seq - st._last_seq) % 2**32
                    if ahead == 0 or ahead > 2**31:
                        st.stale += 1
                    else:
                        st.lost += ahead - 1
                if st._last_seq is None or 0 < (seq - st._last_seq) % 2**32 <= 2**31:
                    st._last_seq = seq
        self._writer.add_message(cid, log_time=int(log_time_ns), data=bytes(data), publish_time=publish, sequence=seq)
        st.messages += 1

    def add_json(self, stream: str, doc, log_time_ns: int) -> None:
        """Write a JSON document on the recorder's pseudo-stream ``stream`` (e.g. ``slave/zones``)."""
        self.add(f"palpate/{self.session}/{stream}", json.dumps(doc).encode(), log_time_ns)

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/json",
                       log_time_ns: int | None = None) -> None:
        t = time.monotonic_ns() if log_time_ns is None else int(log_time_ns)
        self._writer.add_attachment(create_time=time.time_ns(), log_time=t, name=name, media_type=media_type,
                                    data=bytes(data))

    def add_metadata(self, name: str, data: dict) -> None:
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def close(self) -> Path:
        """Write the statistics and the summary, close the file and rename it to its final name."""
        if self.closed:
            return self.path
        self.closed = True
        try:
            self._writer.add_metadata("palpate.stats", {
                "stopped_monotonic_ns": str(time.monotonic_ns()),
                "channels": json.dumps({t: s.to_dict() for t, s in self.stats.items()}),
            })
            self._writer.finish()
            self._fh.flush()
            os.fsync(self._fh.fileno())
        finally:
            self._fh.close()
        os.replace(self.part, self.path)
        return self.path

    def abort(self) -> None:
        """Close without renaming (the ``.part`` file stays for inspection)."""
        if not self.closed:
            self.closed = True
            self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *_):
        if exc_type is None or exc_type is KeyboardInterrupt:
            self.close()
        else:
            self.abort()


# ---------------------------------------------------------------- recorder (Zenoh)
@dataclass
class RecordSummary:
    path: Path
    duration: float
    channels: dict[str, dict]
    scene: bool

    @property
    def messages(self) -> int:
        return sum(c["messages"] for c in self.channels.values())

    @property
    def lost(self) -> int:
        return sum(c["lost"] for c in self.channels.values())


def _reply_payload(reply) -> bytes | None:
    ok = reply.ok
    return None if ok is None else ok.payload.to_bytes()


def _query_json(session, key: str, timeout: float) -> dict | None:
    """The first OK reply of a query, parsed as JSON; None without a (valid) reply."""
    try:
        for reply in session.get(key, timeout=timeout):
            data = _reply_payload(reply)
            if data is None:
                continue
            try:
                return json.loads(data)
            except (UnicodeDecodeError, json.JSONDecodeError):
                continue
    except Exception:  # the session is closing
        return None
    return None


def record(conf, session: str, path, *, duration: float | None = None, stop: threading.Event | None = None,
           poll_zones: float = 1.0, compression: str = "zstd", on_ready=None) -> RecordSummary:
    """Record ``palpate/<session>/**`` to an MCAP file until ``stop`` is set or ``duration`` s have passed.

    Parameters
    ----------
    conf : zenoh.Config
    session : str
    path : output file
    duration : s, optional
    stop : threading.Event, optional
        Set it (e.g. from a signal handler) to finish the file and return.
    poll_zones : Hz
        Rate of ``slave/zones`` queries recorded on the ``slave/zones`` channel (0: only once at the end).
    on_ready : callable, optional
        Called with the writer once the subscriptions are declared.
    """
    import zenoh

    keys = P.Keys(session)
    stop = stop or threading.Event()
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    writer = RecordingWriter(path, session, compression=compression)
    got_scene = threading.Event()

    def on_sample(sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            inbox.put(("msg", str(sample.key_expr), sample.payload.to_bytes(), time.monotonic_ns()))

    def on_alive(sample) -> None:
        key = str(sample.key_expr)
        inbox.put(("json", ALIVE_STREAM, {"role": key.rsplit("/", 1)[-1], "key": key,
                                          "alive": sample.kind == zenoh.SampleKind.PUT}, time.monotonic_ns()))

    def poller(z) -> None:
        next_scene = next_zones = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            if not got_scene.is_set() and now >= next_scene:  # the scene: asked every second until it answers
                next_scene = now + 1.0
                scene = _query_json(z, keys.scene, 0.5)
                if scene is not None:
                    inbox.put(("scene", scene, time.monotonic_ns()))
                    got_scene.set()
            if poll_zones > 0 and now >= next_zones:
                next_zones = now + 1.0 / poll_zones
                zones = _query_json(z, keys.zones, 0.5)
                if zones is not None:
                    inbox.put(("json", ZONES_STREAM, zones, time.monotonic_ns()))
            stop.wait(0.05)

    def write(item) -> None:
        kind = item[0]
        if kind == "msg":
            writer.add(item[1], item[2], item[3])
        elif kind == "json":
            writer.add_json(item[1], item[2], item[3])
        elif kind == "scene":
            writer.add_attachment(SCENE_ATTACHMENT, json.dumps(item[1], indent=1).encode(), log_time_ns=item[2])

    t0 = time.monotonic()
    try:
        with zenoh.open(conf) as z:
            sub = z.declare_subscriber(keys.all, on_sample)
            alive = z.liveliness().declare_subscriber(keys.alive_all, on_alive, history=True)
            token = z.liveliness().declare_token(keys.alive("recorder"))
            poll = threading.Thread(target=poller, args=(z,), name="record-poll", daemon=True)
            poll.start()
            if on_ready is not None:
                on_ready(writer)
            t_end = None if duration is None else t0 + duration
            while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
                try:
                    item = inbox.get(timeout=0.05)
                except queue.Empty:
                    continue
                write(item)
            stop.set()
            sub.undeclare()
            alive.undeclare()
            poll.join(timeout=2.0)
            final = _query_json(z, keys.zones, 0.3)
            token.undeclare()
        while True:  # drain what arrived before the subscriptions ended
            try:
                write(inbox.get_nowait())
            except queue.Empty:
                break
        if final is not None:
            writer.add_attachment(ZONES_ATTACHMENT, json.dumps(final, indent=1).encode())
        writer.close()
    except BaseException:
        if not writer.closed:
            if any(st.messages for st in writer.stats.values()):
                # keep what was recorded: finish the file rather than leave a .part behind
                try:
                    writer.close()
                except Exception:
                    writer.abort()
            else:  # nothing recorded (e.g. the session could not open): leave no file
                writer.abort()
                writer.part.unlink(missing_ok=True)
        raise
    return RecordSummary(writer.path, time.monotonic() - t0, {t: s.to_dict() for t, s in writer.stats.items()},
                         got_scene.is_set())


class _StopOnSignals:
    """Set an event on SIGINT/SIGTERM while active (restores the previous handlers)."""

    def __init__(self, stop: threading.Event) -> None:
        self.stop = stop
        self.saved = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.saved[sig] = signal.signal(sig, lambda *_: self.stop.set())
        return self

    def __exit__(self, *_):
        for sig, handler in self.saved.items():
            signal.signal(sig, handler)


def add_record_arguments(p: argparse.ArgumentParser) -> None:
    from teleop.transport.session import add_zenoh_arguments

    p.add_argument("-o", "--output", required=True, metavar="FILE.mcap", help="MCAP file to write")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C/SIGTERM)")
    p.add_argument("--poll-zones", type=float, default=1.0, metavar="HZ",
                   help="rate of slave/zones queries recorded (default 1 Hz; 0: once at the end)")
    p.add_argument("--compression", default="zstd", choices=["zstd", "lz4", "none"], help="chunk compression (default zstd)")
    add_zenoh_arguments(p)


def run_record(args: argparse.Namespace) -> int:
    from teleop.transport.session import options_from_args

    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        raise ConfigError(f"--duration must be a positive number of seconds, got {args.duration}")
    if not (args.poll_zones >= 0 and math.isfinite(args.poll_zones)):
        raise ConfigError(f"--poll-zones must be ≥ 0 Hz, got {args.poll_zones}")
    conf = options_from_args(args).config()
    stop = threading.Event()

    def ready(writer) -> None:
        print(f"recording palpate/{args.session}/** to {writer.path} (Ctrl-C to stop)", flush=True)

    with _StopOnSignals(stop):
        summary = record(conf, args.session, args.output, duration=args.duration, stop=stop,
                         poll_zones=args.poll_zones, compression=args.compression, on_ready=ready)
    print(f"wrote {summary.path}: {summary.messages} messages in {summary.duration:.1f} s"
          f"{', scene attached' if summary.scene else ''}")
    for topic, c in sorted(summary.channels.items()):
        extra = f", {c['lost']} lost" if c["lost"] else ""
        extra += f", {c['stale']} stale" if c["stale"] else ""
        extra += f", {c['malformed']} malformed" if c["malformed"] else ""
        print(f"  {topic}: {c['messages']} ({c['encoding']}{extra})")
    if summary.lost:
        print(f"palpate record: warning: {summary.lost} samples were lost between the senders and the recorder "
              f"(sequence gaps)", file=sys.stderr)
    return 0


# ---------------------------------------------------------------- reading
@dataclass
class Stream:
    """One recorded channel, decoded.

    Attributes
    ----------
    topic : str
        Full key expression, e.g. ``palpate/default/slave/state``.
    name : str
        Relative name, e.g. ``slave/state``.
    encoding : str
        MCAP message encoding.
    msg_type : MsgType or None
        Binary streams: the message type.
    log_time : (N,) s
        Receive time at the recorder (CLOCK_MONOTONIC).
    publish_time : (N,) s
    seq : (N,) int
        Sender sequence numbers (binary) or the channel counter.
    t : (N,) s
        Binary: sender timestamps (= publish_time); JSON: receive time.
    flags : (N,) int
    values : (N, n) float
        Binary: all values of each message (layout :data:`teleop.transport.protocol.LAYOUT`).
    messages : list
        JSON streams: the decoded documents; raw streams: the payload bytes.
    lost : int
        Samples missing between accepted ones (sender sequence gaps).
    stale : int
        Samples dropped because their sequence did not increase (duplicates, reordering).
    rejected : int
        Binary payloads that failed :func:`teleop.transport.protocol.decode` (dropped), by reason in ``reasons``.
    """

    topic: str
    name: str
    encoding: str
    msg_type: P.MsgType | None
    log_time: np.ndarray
    publish_time: np.ndarray
    seq: np.ndarray
    t: np.ndarray
    flags: np.ndarray
    values: np.ndarray
    messages: list = field(default_factory=list)
    lost: int = 0
    stale: int = 0
    rejected: int = 0
    reasons: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.log_time.size)

    def field(self, name: str) -> np.ndarray:
        """A value block of a binary stream, shape (N, n) (n = 1 blocks as (N,))."""
        if self.msg_type is None:
            raise KeyError(f"{self.topic} is not a binary stream (encoding {self.encoding})")
        i = 0
        for fname, n, _ in P.LAYOUT[self.msg_type]:
            if fname == name:
                block = self.values[:, i : i + n]
                return block[:, 0] if n == 1 else block
            i += n
        names = [f for f, _, _ in P.LAYOUT[self.msg_type]]
        raise KeyError(f"{self.msg_type.name} has no field {name!r}; fields: {', '.join(names)}")

    @property
    def fields(self) -> dict[str, np.ndarray]:
        if self.msg_type is None:
            return {}
        return {name: self.field(name) for name, _, _ in P.LAYOUT[self.msg_type]}


@dataclass
class SessionRecording:
    """A decoded palpate recording (:func:`read_recording`).

    Attributes
    ----------
    path : Path
    session : str or None
        From the ``palpate`` metadata record (None for a foreign MCAP file).
    streams : dict of str to Stream
        By relative name (``slave/state``, ``slave/events``, ...).
    metadata : dict of str to dict
        MCAP metadata records by name.
    attachments : dict of str to bytes
    scene : dict or None
        The ``sim/scene`` reply, when it was recorded.
    """

    path: Path
    session: str | None
    streams: dict[str, Stream]
    metadata: dict[str, dict]
    attachments: dict[str, bytes]
    scene: dict | None = None

    def has(self, name: str) -> bool:
        return name in self.streams and len(self.streams[name]) > 0

    def stream(self, name: str) -> Stream:
        """The stream ``name``; raises DataFormatError naming what the file holds."""
        s = self.streams.get(name)
        if s is None or len(s) == 0:
            held = ", ".join(f"{n} ({len(v)})" for n, v in sorted(self.streams.items())) or "no streams"
            raise DataFormatError(f"{self.path}: the recording has no {name} messages (it holds: {held})")
        return s

    def events(self, kind: str | None = None) -> list[dict]:
        """The slave's JSON events (dicts, in arrival order), optionally of one ``type``."""
        s = self.streams.get("slave/events")
        if s is None:
            return []
        return [e for e in s.messages if isinstance(e, dict) and (kind is None or e.get("type") == kind)]

    @property
    def zones(self) -> dict | None:
        """The last zones listing recorded (polled channel, else the final attachment)."""
        s = self.streams.get(ZONES_STREAM)
        if s is not None and s.messages:
            return s.messages[-1]
        raw = self.attachments.get(ZONES_ATTACHMENT)
        return json.loads(raw) if raw else None

    @property
    def normal(self) -> np.ndarray | None:
        """The tissue's surface normal (into the tissue): from the scene, else an identification event."""
        if self.scene and isinstance(self.scene.get("surface"), dict) and "normal" in self.scene["surface"]:
            return _unit(self.scene["surface"]["normal"])
        for e in self.events("identification"):
            if e.get("normal") is not None:
                return _unit(e["normal"])
        return None


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _read_records(path: Path):
    """All records of an MCAP file in one validating pass; raises DataFormatError naming the problem."""
    from mcap.exceptions import McapError
    from mcap.records import Attachment, Channel, DataEnd, Footer, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    try:
        fh = open(path, "rb")
    except FileNotFoundError:
        part = path.with_name(path.name + ".part")
        hint = f" ({part} exists: the recorder did not finish; try 'mcap recover')" if part.exists() else ""
        raise DataFormatError(f"{path}: no such file{hint}") from None
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read ({exc.strerror or exc})") from None
    header = None
    schemas, channels, messages, attachments, metadata = {}, {}, [], [], []
    ended = footer = False
    with fh:
        if fh.read(8) != b"\x89MCAP0\r\n":
            size = os.path.getsize(path)
            what = "an empty file" if size == 0 else "not an MCAP file (bad magic)"
            raise DataFormatError(f"{path}: {what}; expected a recording written by 'palpate record'")
        fh.seek(0)
        try:
            for rec in StreamReader(fh, validate_crcs=True).records:
                if isinstance(rec, Header):
                    header = rec
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    messages.append(rec)
                elif isinstance(rec, Attachment):
                    attachments.append(rec)
                elif isinstance(rec, Metadata):
                    metadata.append(rec)
                elif isinstance(rec, DataEnd):
                    ended = True
                elif isinstance(rec, Footer):
                    footer = True
        except (McapError, ValueError, struct.error, EOFError, MemoryError) as exc:
            msg = str(exc) or type(exc).__name__
            raise DataFormatError(f"{path}: corrupt or truncated MCAP file ({msg}) after {len(messages)} messages; "
                                  f"'mcap recover' may salvage it") from None
        except Exception as exc:  # zstd/lz4 decompression errors have library-specific types
            raise DataFormatError(f"{path}: corrupt MCAP file ({type(exc).__name__}: {exc})") from None
    if not (ended and footer):
        raise DataFormatError(f"{path}: truncated MCAP file (no {'data end' if not ended else 'footer'} record "
                              f"after {len(messages)} messages): the writer did not finish it; "
                              f"'mcap recover' may salvage it")
    for m in messages:
        if m.channel_id not in channels:
            raise DataFormatError(f"{path}: corrupt MCAP file (a message refers to unknown channel {m.channel_id})")
    return header, schemas, channels, messages, attachments, metadata


def _binary_stream(topic, name, enc, mtype, msgs) -> Stream:
    rows, lt, pt, seqs, ts, flags = [], [], [], [], [], []
    lost = stale = rejected = 0
    reasons: dict[str, int] = {}
    last_seq = None
    last_rx = -math.inf
    for m in msgs:
        try:
            msg = P.decode(m.data, mtype)
        except ProtocolError as exc:
            rejected += 1
            reason = str(exc).split(":")[0][:80]
            reasons[reason] = reasons.get(reason, 0) + 1
            continue
        rx = m.log_time * 1e-9
        if last_seq is not None:
            ahead = (msg.seq - last_seq) % 2**32
            if ahead == 0 or ahead > 2**31:
                if rx - last_rx < P.RESTART_SILENCE:
                    stale += 1
                    continue
            else:
                lost += ahead - 1
        last_seq, last_rx = msg.seq, rx
        rows.append(msg.values)
        lt.append(m.log_time)
        pt.append(m.publish_time)
        seqs.append(msg.seq)
        ts.append(msg.t)
        flags.append(msg.flags)
    n = P.COUNTS[mtype]
    return Stream(topic, name, enc, mtype, np.asarray(lt, dtype=np.int64) * 1e-9, np.asarray(pt, dtype=np.int64) * 1e-9,
                  np.asarray(seqs, dtype=np.int64), np.asarray(ts, dtype=float), np.asarray(flags, dtype=np.int64),
                  np.asarray(rows, dtype=float).reshape(-1, n), [], lost, stale, rejected, reasons)


def _other_stream(topic, name, enc, msgs) -> Stream:
    docs, lt, pt, seqs = [], [], [], []
    rejected = 0
    reasons: dict[str, int] = {}
    for m in msgs:
        if enc == JSON_ENCODING:
            try:
                doc = json.loads(m.data)
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                rejected += 1
                reason = f"invalid JSON ({type(exc).__name__})"
                reasons[reason] = reasons.get(reason, 0) + 1
                continue
        else:
            doc = bytes(m.data)
        docs.append(doc)
        lt.append(m.log_time)
        pt.append(m.publish_time)
        seqs.append(m.sequence)
    lt_s = np.asarray(lt, dtype=np.int64) * 1e-9
    return Stream(topic, name, enc, None, lt_s, np.asarray(pt, dtype=np.int64) * 1e-9, np.asarray(seqs, dtype=np.int64),
                  lt_s.copy(), np.zeros(len(docs), dtype=np.int64), np.empty((len(docs), 0)), docs, 0, 0, rejected, reasons)


def read_recording(path) -> SessionRecording:
    """Read and decode a palpate MCAP recording.

    Every message is validated: binary payloads by :func:`teleop.transport.protocol.decode`
    (a rejected one is dropped and counted in :attr:`Stream.rejected`),
    stale ones (sequence not increasing) dropped and counted, sequence gaps
    counted in :attr:`Stream.lost`.

    Raises
    ------
    DataFormatError
        The file is missing, not MCAP, truncated or corrupt, or not a palpate
        recording (names the file and the problem).
    """
    path = Path(path)
    header, schemas, channels, messages, attachments, metadata = _read_records(path)
    meta = {m.name: dict(m.metadata) for m in metadata}
    ours = header is not None and header.profile == PROFILE
    palpate_channels = [c for c in channels.values() if c.message_encoding == BINARY_ENCODING
                        or c.topic.startswith("palpate/")]
    if not ours and not palpate_channels:
        prof = header.profile if header is not None else ""
        raise DataFormatError(f"{path}: not a palpate recording (MCAP profile {prof!r}, channels "
                              f"{sorted(c.topic for c in channels.values())[:5]}); record one with 'palpate record'")
    session = meta.get("palpate", {}).get("session")
    by_channel: dict[int, list] = {cid: [] for cid in channels}
    for m in sorted(messages, key=lambda m: m.log_time):  # stable: arrival order within equal times
        by_channel[m.channel_id].append(m)
    streams: dict[str, Stream] = {}
    for cid, ch in channels.items():
        name = relative_name(ch.topic, session)
        enc = ch.message_encoding
        if enc == BINARY_ENCODING:
            mt = ch.metadata.get("message_type")
            try:
                mtype = P.MsgType[mt] if mt else STREAM_TYPES[name]
            except KeyError:
                raise DataFormatError(f"{path}: channel {ch.topic} has unknown message type {mt!r}") from None
            s = _binary_stream(ch.topic, name, enc, mtype, by_channel[cid])
        else:
            s = _other_stream(ch.topic, name, enc, by_channel[cid])
        streams[name] = s
    atts = {a.name: bytes(a.data) for a in attachments}
    scene = None
    if SCENE_ATTACHMENT in atts:
        try:
            scene = json.loads(atts[SCENE_ATTACHMENT])
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DataFormatError(f"{path}: attachment {SCENE_ATTACHMENT} is not valid JSON ({exc})") from None
    return SessionRecording(path, session, streams, meta, atts, scene)


def joint_log_from_recording(path):
    """The slave's joint log (q_k and the torque applied at cycle k) from ``slave/state``.

    Returns an :class:`estimation.offline.JointLog` with ``t`` the slave's
    timestamps (s, its CLOCK_MONOTONIC), ``q`` (rad) and ``tau`` (N·m):
    exactly the JointLog convention "tau[k] applied over [t_k, t_k+1]", so
    :func:`estimation.offline.run_offline` feeds ``update(q_k, tau_{k-1})``
    like the slave's loop.  Samples lost on the way (sequence gaps,
    ``read_recording(path).stream("slave/state").lost``) leave holes in the
    time base; ``palpate observe`` warns about irregular sampling then.

    Raises DataFormatError when the file holds fewer than 2 slave states.
    """
    from estimation.offline import JointLog

    rec = path if isinstance(path, SessionRecording) else read_recording(path)
    s = rec.stream("slave/state")
    t = s.t
    # JointLog needs increasing time: drop a sample not later than every one before it (a restarted sender)
    keep = np.r_[True, t[1:] > np.maximum.accumulate(t)[:-1]] if t.size else np.zeros(0, dtype=bool)
    if int(keep.sum()) < 2:
        raise DataFormatError(f"{rec.path}: needs at least 2 slave states with increasing time, found {int(keep.sum())}")
    return JointLog(t[keep].copy(), s.field("q")[keep].copy(), s.field("tau")[keep].copy())


@dataclass
class RecordedPalpation:
    """One palpation, from an identification event of a recording.

    Attributes
    ----------
    index : int
        Position among the recording's identification events (0-based).
    t_event : float
        Event timestamp, s (sender clock).
    zone : dict
        The zone entry (id, label, position, class, probabilities, ...).
    x0 : float or None
        Contact point along n, m.
    normal : (3,) or None
        Surface normal (into the tissue).
    record : dict of str to ndarray
        ``t`` (s since contact), ``x`` (m, nᵀp), ``v`` (m/s), ``f`` (N, nᵀF̂_e), ``f_desired`` (N).
    fits : dict
        ``{"linear": {"parameter_names", "theta", "stderr"}, "cubic": ...}`` as identified online.
    transient : float
        Seconds at the start of the press excluded from the online fit: the event's ``transient``,
        else the default of :class:`teleop.control.palpation.PalpationConfig` (``transient_source`` says which).
    transient_source : "event" | "default"
    t_contact : float or None
        Absolute contact time (sender clock), when the event says.
    """

    index: int
    t_event: float
    zone: dict
    x0: float | None
    normal: np.ndarray | None
    record: dict[str, np.ndarray]
    fits: dict[str, dict]
    transient: float = 0.0
    transient_source: str = "event"
    t_contact: float | None = None

    @property
    def name(self) -> str:
        z = self.zone or {}
        return str(z.get("label") or z.get("id") or f"palpation-{self.index}")


def _fit_from_event(name: str, *blocks) -> dict | None:
    """Fitted parameters of model ``name`` from an event block ({"theta": [...]} or {"params": {...}})."""
    from estimation.identification import get_model

    names = list(get_model(name).parameter_names)
    for b in blocks:
        if not isinstance(b, dict):
            continue
        if "theta" in b:
            theta = np.asarray(b["theta"], dtype=float)
            se = np.asarray(b.get("stderr", [np.nan] * theta.size), dtype=float)
            return {"parameter_names": list(b.get("parameter_names", names)), "theta": theta, "stderr": se}
        if isinstance(b.get("params"), dict):
            p, s = b["params"], b.get("stderr") or {}
            keys = [k for k in names if k in p] or list(p)
            return {"parameter_names": keys, "theta": np.array([float(p[k]) for k in keys]),
                    "stderr": np.array([float(s.get(k, np.nan)) for k in keys])}
    return None


def palpation_records_from_recording(path) -> list[RecordedPalpation]:
    """The palpations of a recording: every identification event with its record.

    Raises DataFormatError naming the event when a record is malformed; an
    empty list when the recording has no identification event.
    """
    rec = path if isinstance(path, SessionRecording) else read_recording(path)
    out = []
    for i, e in enumerate(rec.events("identification")):
        r = e.get("record")
        if not isinstance(r, dict):
            raise DataFormatError(f"{rec.path}: identification event {i} carries no palpation record")
        try:
            arrays = {k: np.asarray(r[k], dtype=float) for k in ("t", "x", "f")}
            n = arrays["t"].size
            for k in ("v", "f_desired"):
                arrays[k] = np.asarray(r[k], dtype=float) if k in r else (
                    np.gradient(arrays["x"], arrays["t"]) if k == "v" and n > 1 else np.full(n, np.nan))
        except (KeyError, TypeError, ValueError) as exc:
            raise DataFormatError(f"{rec.path}: identification event {i}: record lacks or mangles {exc}") from None
        if any(a.shape != (n,) for a in arrays.values()):
            raise DataFormatError(f"{rec.path}: identification event {i}: record arrays differ in length "
                                  f"({ {k: a.size for k, a in arrays.items()} })")
        zone = e.get("zone") if isinstance(e.get("zone"), dict) else {}
        fits = {}
        for m in ("linear", "cubic"):
            fit = _fit_from_event(m, e.get(m), zone.get(m))
            if fit is not None:
                fits[m] = fit
        x0 = e.get("x0")
        if x0 is None:
            x0 = (zone.get("palpation") or {}).get("x0_m")
        pal = zone.get("palpation") or {}
        transient = e.get("transient", pal.get("transient"))
        transient_source = "event"
        if transient is None:  # older slaves do not say: their routine's default
            from teleop.control.palpation import PalpationConfig

            transient, transient_source = PalpationConfig().transient, "default"
        out.append(RecordedPalpation(
            index=i, t_event=float(e.get("t", math.nan)), zone=zone, x0=None if x0 is None else float(x0),
            normal=_unit(e["normal"]) if e.get("normal") is not None else rec.normal,
            record=arrays, fits=fits, transient=float(transient), transient_source=transient_source,
            t_contact=None if e.get("t_contact") is None else float(e["t_contact"])))
    return out


# ---------------------------------------------------------------- replay
@dataclass
class ReplaySummary:
    messages: int
    duration: float
    late: int          # messages published more than 5 ms after their due time


def _latest_before(times: list[int], docs: list, t_ns: int):
    import bisect

    i = bisect.bisect_right(times, t_ns) - 1
    return docs[i] if i >= 0 else None


def replay(conf, path, *, session: str | None = None, speed: float = 1.0, stop: threading.Event | None = None,
           wait: float = 0.0, on_ready=None) -> ReplaySummary:
    """Republish a recording over Zenoh with its original timing (log times), ``speed`` × faster.

    Binary and event payloads are published unchanged (original sequence
    numbers and sender timestamps) on ``palpate/<session>/<stream>``; the
    recorded scene answers ``sim/scene`` queries and the newest recorded
    zones listing (up to the replay time) answers ``slave/zones``.  The
    recorder's pseudo-streams are not republished.

    Parameters
    ----------
    session : str, optional
        Session to publish in (default: the recorded one).
    speed : float
        Time scale (> 0): 2 plays twice as fast.
    wait : float
        Wait up to this many seconds for a subscriber before starting.
    """
    import zenoh
    from mcap.reader import make_reader

    from teleop.transport.session import undeclare_all

    if not (speed > 0 and math.isfinite(speed)):
        raise ConfigError(f"speed must be a positive number, got {speed}")
    rec = read_recording(path)  # validates the whole file first: a corrupt one fails before publishing
    session = session or rec.session or "default"
    keys = P.Keys(session)
    stop = stop or threading.Event()
    zones_stream = rec.streams.get(ZONES_STREAM)
    zone_times = [int(round(x * 1e9)) for x in zones_stream.log_time] if zones_stream else []
    zone_docs = zones_stream.messages if zones_stream else []
    final_zones = rec.zones
    clock = {"now_ns": None}
    topics = {s.topic: f"palpate/{session}/{s.name}" for s in rec.streams.values()
              if s.name not in (ZONES_STREAM, ALIVE_STREAM)}

    def on_scene(query) -> None:
        if rec.scene is not None:
            query.reply(query.key_expr, json.dumps(rec.scene).encode())
        query.drop()

    def on_zones(query) -> None:
        doc = None
        if clock["now_ns"] is not None and zone_times:
            doc = _latest_before(zone_times, zone_docs, clock["now_ns"])
        elif not zone_times:
            doc = final_zones
        query.reply(query.key_expr, json.dumps(doc or {"schema_version": 1, "zones": []}).encode())
        query.drop()

    sent = late = 0
    t_start = time.monotonic()
    with zenoh.open(conf) as z:
        pubs = {src: z.declare_publisher(dst) for src, dst in topics.items()}
        qs = [z.declare_queryable(keys.scene, on_scene)] if rec.scene is not None else []
        if zones_stream is not None or final_zones is not None:
            qs.append(z.declare_queryable(keys.zones, on_zones))
        token = z.liveliness().declare_token(keys.alive("replay"))
        deadline = time.monotonic() + wait
        while wait > 0 and not stop.is_set() and time.monotonic() < deadline:
            if any(p.matching_status.matching for p in pubs.values()):
                break
            time.sleep(0.02)
        if on_ready is not None:
            on_ready(rec)
        t_wall0 = time.monotonic()
        t_start = t_wall0
        log0 = None
        with open(rec.path, "rb") as fh:
            for _schema, channel, msg in make_reader(fh).iter_messages(topics=list(topics), log_time_order=True):
                if stop.is_set():
                    break
                if log0 is None:
                    log0 = msg.log_time
                due = t_wall0 + (msg.log_time - log0) * 1e-9 / speed
                ahead = due - time.monotonic()
                if ahead > 2e-4:
                    if stop.wait(ahead):
                        break
                elif ahead < -5e-3:
                    late += 1
                clock["now_ns"] = msg.log_time
                pubs[channel.topic].put(msg.data)
                sent += 1
        undeclare_all(*qs, token)
    return ReplaySummary(sent, time.monotonic() - t_start, late)


def add_replay_arguments(p: argparse.ArgumentParser) -> None:
    from teleop.transport.session import add_zenoh_arguments

    p.add_argument("recording", metavar="FILE.mcap", help="recording written by 'palpate record'")
    p.add_argument("--speed", type=float, default=1.0, metavar="X", help="time scale: 2 replays twice as fast (default 1)")
    p.add_argument("--wait", type=float, default=0.0, metavar="S",
                   help="wait up to S seconds for a subscriber (e.g. 'palpate view') before starting (default 0)")
    add_zenoh_arguments(p)
    # --session defaults to the recorded session; add_zenoh_arguments' default 'default' is overridden here
    p.set_defaults(session=None)


def run_replay(args: argparse.Namespace) -> int:
    from teleop.transport.session import options_from_args

    if not (args.speed > 0 and math.isfinite(args.speed)):
        raise ConfigError(f"--speed must be a positive number, got {args.speed}")
    conf = options_from_args(args).config()
    stop = threading.Event()

    def ready(rec) -> None:
        n = sum(len(s) for s in rec.streams.values())
        print(f"replaying {rec.path} ({n} messages) as session {args.session or rec.session or 'default'} "
              f"at {args.speed:g}x (Ctrl-C to stop)", flush=True)

    with _StopOnSignals(stop):
        summary = replay(conf, args.recording, session=args.session, speed=args.speed, stop=stop,
                         wait=args.wait, on_ready=ready)
    print(f"published {summary.messages} messages in {summary.duration:.1f} s"
          f"{f' ({summary.late} more than 5 ms late)' if summary.late else ''}")
    return 0
