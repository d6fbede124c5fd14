"""Reading a palpate MCAP recording into numpy arrays (docs/recording.md, "Reading").

:func:`read_recording` validates the whole file (magic, CRCs, data-end and
footer records) and decodes every stream: binary payloads with
:func:`teleop.transport.protocol.decode` (a rejected one is dropped and
counted with its reason), stale ones (sequence not increasing) dropped,
sequence gaps counted in :attr:`Stream.lost`.

Layering: the reader depends on nothing above :mod:`estimation` except the
wire format :mod:`teleop.transport.protocol` (struct + numpy, no Zenoh): the
recorded binary payloads *are* protocol messages, and decoding them with the
protocol's one layout table and its validation (reasons for every rejection)
keeps a single definition of the format.  No session, process, control or
Zenoh code (an import-linter ``forbidden`` contract checks this).
"""

from __future__ import annotations

import json
import math
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from device.errors import DataFormatError, ProtocolError

from teleop.transport import protocol as P
from teleop.record.schema import (
    BINARY_ENCODING,
    JSON_ENCODING,
    PROFILE,
    SCENE_ATTACHMENT,
    STREAM_TYPES,
    ZONES_ATTACHMENT,
    ZONES_STREAM,
    relative_name,
)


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
            return unit_vector(self.scene["surface"]["normal"])
        for e in self.events("identification"):
            if e.get("normal") is not None:
                return unit_vector(e["normal"])
        return None


def unit_vector(v) -> np.ndarray:
    """``v / ‖v‖`` as a float array (a surface normal from JSON)."""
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
