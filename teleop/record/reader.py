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
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from device.errors import ConfigError, DataFormatError, ProtocolError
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
from teleop.transport import protocol as P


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
        where = P.OFFSETS[self.msg_type].get(name)
        if where is None:
            raise KeyError(f"{self.msg_type.name} has no field {name!r}; fields: {', '.join(P.OFFSETS[self.msg_type])}")
        i, n = where
        block = self.values[:, i : i + n]
        return block[:, 0] if n == 1 else block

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


#: bytes: the largest record, and the largest uncompressed chunk, the reader loads.  A palpate chunk is
#: at most ~1 MiB; a longer length field is corruption, refused before anything that size is allocated.
MAX_RECORD_BYTES = 256 * 2**20
MCAP_MAGIC = b"\x89MCAP0\r\n"


class _BadRecord(Exception):
    """An MCAP record that cannot be read: ``kind`` is "truncated" or "corrupt", ``offset`` where it starts."""

    def __init__(self, kind: str, detail: str, offset: int) -> None:
        super().__init__(detail)
        self.kind, self.detail, self.offset = kind, detail, offset


class _BoundedReads:
    """A read-only view of an open file for mcap's reader that checks each read before it allocates.

    A record's fields carry their own lengths, which a corrupt file can set
    to anything, and the reader allocates what it asks for; here a read past
    the end of the file ends as ``EndOfFile`` (truncated) and a read longer
    than :data:`MAX_RECORD_BYTES` as corrupt, before any buffer is made.
    """

    def __init__(self, fh) -> None:
        self._fh = fh
        self._pos = fh.tell()
        self._size = os.fstat(fh.fileno()).st_size

    def read(self, n: int = -1) -> bytes:
        from mcap.exceptions import EndOfFile, McapError

        left = self._size - self._pos
        if n is None or n < 0:
            n = left
        if n > MAX_RECORD_BYTES:
            raise McapError(f"a field claims {n} bytes, more than the {MAX_RECORD_BYTES >> 20} MiB limit")
        if n > left:
            raise EndOfFile()
        data = self._fh.read(n)
        self._pos += len(data)
        return data

    def tell(self) -> int:
        return self._pos

    @property
    def size(self) -> int:
        return self._size


_strict_reader_class = None


def _strict_stream_reader(fh):
    """mcap's ``StreamReader`` (CRCs validated, records bounded by :data:`MAX_RECORD_BYTES`, chunks emitted whole).

    One addition: opcode 0x00, which no MCAP writer emits, ends the reading
    as corrupt instead of being skipped as an unknown record (a zero-filled
    tail, e.g. after a power loss, would otherwise be walked nine bytes at a
    time).
    """
    global _strict_reader_class
    if _strict_reader_class is None:
        from mcap.exceptions import McapError
        from mcap.stream_reader import StreamReader

        class _StrictStreamReader(StreamReader):
            def _read_record(self, opcode: int, length: int):
                if opcode == 0:
                    raise McapError("invalid record opcode 0x00 (zero-filled data)")
                return super()._read_record(opcode, length)

        _strict_reader_class = _StrictStreamReader
    return _strict_reader_class(fh, emit_chunks=True, validate_crcs=True, record_size_limit=MAX_RECORD_BYTES)


def _iter_records(fh):
    """The records of an open MCAP file in file order, each chunk broken up into its records.

    Yields ``(record, end, in_chunk)``: ``end`` is the file offset after
    the top-level record it came from, ``in_chunk`` whether that was a
    chunk.  A chunk is checked (size bound, CRC of its uncompressed data)
    before any of its records is yielded, so every yielded record comes from
    a complete, intact chunk.  Reads are bounded (:class:`_BoundedReads`).
    Reading stops at the Footer; a record that cannot be read raises
    :class:`_BadRecord`.
    """
    from mcap.exceptions import EndOfFile, McapError, RecordLengthLimitExceeded
    from mcap.records import Chunk
    from mcap.stream_reader import CRCValidationError, breakup_chunk

    fh = _BoundedReads(fh)
    size = fh.size
    start = fh.tell() + len(MCAP_MAGIC)  # the reader checks the magic first
    it = iter(_strict_stream_reader(fh).records)
    while True:
        try:
            rec = next(it)
            if isinstance(rec, Chunk):
                if rec.uncompressed_size > MAX_RECORD_BYTES:
                    raise _BadRecord("corrupt", f"a chunk claims {rec.uncompressed_size} uncompressed bytes, more "
                                     f"than the {MAX_RECORD_BYTES >> 20} MiB limit", start)
                inner, in_chunk = breakup_chunk(rec, validate_crc=True), True
            else:
                inner, in_chunk = [rec], False
        except StopIteration:
            return
        except _BadRecord:
            raise
        except EndOfFile:
            detail = ("the file ends inside a record" if fh.tell() > start
                      else "the file ends after a complete record, without the data end and footer")
            raise _BadRecord("truncated", detail, start) from None
        except RecordLengthLimitExceeded as exc:
            raise _BadRecord("corrupt", str(exc), start) from None
        except MemoryError:
            raise _BadRecord("corrupt", "a record too large to load", start) from None
        except Exception as exc:  # CRC (ValueError), struct, UTF-8, zstd/lz4 errors: library-specific types
            if fh.tell() >= size and not isinstance(exc, CRCValidationError):  # a record ran past the end
                raise _BadRecord("truncated", "the file ends inside a record", start) from None
            if isinstance(exc, (McapError, CRCValidationError)):
                detail = str(exc)
            elif isinstance(exc, struct.error):
                detail = f"unreadable record fields ({exc})"
            elif isinstance(exc, UnicodeDecodeError):
                detail = "a text field is not UTF-8"
            else:
                detail = f"{type(exc).__name__}: {exc}"
            raise _BadRecord("corrupt", detail[:200], start) from None
        end = fh.tell()
        for r in inner:
            yield r, end, in_chunk
        start = end


def _open_mcap(path: Path):
    """Open ``path`` for reading after checking its magic; raises DataFormatError naming the problem."""
    try:
        fh = open(path, "rb")
    except FileNotFoundError:
        part = path.with_name(path.name + ".part")
        hint = (f" ({part} exists: the recorder did not finish; recover it with "
                f"'palpate recover {part} -o {path}')") if part.exists() else ""
        raise DataFormatError(f"{path}: no such file{hint}") from None
    except IsADirectoryError:
        raise DataFormatError(f"{path}: is a directory, not a recording") from None
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read ({exc.strerror or exc})") from None
    magic = fh.read(8)
    if magic != MCAP_MAGIC:
        fh.close()
        what = "an empty file" if not magic else "not an MCAP file (bad magic)"
        raise DataFormatError(f"{path}: {what}; expected a recording written by 'palpate record'")
    fh.seek(0)
    return fh


def _read_records(path: Path):
    """All records of an MCAP file in one validating pass; raises DataFormatError naming the problem.

    The messages of decoded channels (metadata ``decoded_from``: derived for
    Foxglove by :mod:`teleop.record.decoded`) are validated and skipped.
    Memory: the messages themselves (grouped by channel) plus one record at
    a time, each bounded by :data:`MAX_RECORD_BYTES`.
    """
    from mcap.records import Attachment, Channel, DataEnd, Footer, Header, Message, Metadata, Schema

    header = None
    schemas, channels, attachments, metadata = {}, {}, [], []
    by_channel: dict[int, list] = {}
    derived: set[int] = set()
    n = 0
    ended = footer = False
    with _open_mcap(path) as fh:
        try:
            for rec, _, _ in _iter_records(fh):
                if isinstance(rec, Message):
                    if rec.channel_id in derived:
                        continue
                    msgs = by_channel.get(rec.channel_id)
                    if msgs is None:
                        if rec.channel_id not in channels:
                            raise DataFormatError(f"{path}: corrupt MCAP file (a message refers to unknown channel "
                                                  f"{rec.channel_id})")
                        msgs = by_channel[rec.channel_id] = []
                    msgs.append(rec)
                    n += 1
                elif isinstance(rec, Header):
                    header = rec
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    if "decoded_from" in rec.metadata:
                        derived.add(rec.id)
                    else:
                        channels[rec.id] = rec
                elif isinstance(rec, Attachment):
                    attachments.append(rec)
                elif isinstance(rec, Metadata):
                    metadata.append(rec)
                elif isinstance(rec, DataEnd):
                    ended = True
                elif isinstance(rec, Footer):
                    footer = True
        except _BadRecord as bad:
            raise DataFormatError(f"{path}: {bad.kind} MCAP file at byte {bad.offset} ({bad.detail}) after {n} "
                                  f"messages; 'palpate recover {path} -o OUT.mcap' keeps what precedes it") from None
    if not (ended and footer):
        raise DataFormatError(f"{path}: truncated MCAP file (no {'data end' if not ended else 'footer'} record "
                              f"after {n} messages): the writer did not finish it; "
                              f"'palpate recover {path} -o OUT.mcap' keeps every complete chunk")
    return header, schemas, channels, by_channel, attachments, metadata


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
    header, schemas, channels, by_channel, attachments, metadata = _read_records(path)
    meta = {m.name: dict(m.metadata) for m in metadata}
    ours = header is not None and header.profile == PROFILE
    palpate_channels = [c for c in channels.values() if c.message_encoding == BINARY_ENCODING
                        or c.topic.startswith("palpate/")]
    if not ours and not palpate_channels:
        prof = header.profile if header is not None else ""
        raise DataFormatError(f"{path}: not a palpate recording (MCAP profile {prof!r}, channels "
                              f"{sorted(c.topic for c in channels.values())[:5]}); record one with 'palpate record'")
    session = meta.get("palpate", {}).get("session")
    recorded = meta.get("palpate", {}).get("protocol_version")
    if recorded is not None and recorded != str(P.VERSION):
        raise DataFormatError(f"{path}: recorded with palpate's protocol version {recorded}, and this palpate reads "
                              f"version {P.VERSION} (docs/protocol.md, 'Versions'): open it with the palpate that "
                              "recorded it")
    for msgs in by_channel.values():
        msgs.sort(key=lambda m: m.log_time)  # stable: arrival order within equal times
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
            s = _binary_stream(ch.topic, name, enc, mtype, by_channel.get(cid, []))
        else:
            s = _other_stream(ch.topic, name, enc, by_channel.get(cid, []))
        streams[name] = s
    atts = {a.name: bytes(a.data) for a in attachments}
    scene = None
    if SCENE_ATTACHMENT in atts:
        try:
            scene = json.loads(atts[SCENE_ATTACHMENT])
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DataFormatError(f"{path}: attachment {SCENE_ATTACHMENT} is not valid JSON ({exc})") from None
    return SessionRecording(path, session, streams, meta, atts, scene)


# ---------------------------------------------------------------- salvaging an unfinished recording
@dataclass
class RecoverSummary:
    """What :func:`recover_recording` kept.

    Attributes
    ----------
    source, output : Path
    messages : int
        Messages written to ``output`` (every message of every intact chunk of ``source``).
    chunks : int
        Intact chunks read.
    channels : dict of str to int
        Messages per topic.
    attachments, metadata : int
        Records of each kind copied.
    bytes_used, size : int
        Bytes of ``source`` that were read intact, and its size (bytes).
    complete : bool
        ``source`` had its data-end record: nothing was lost.
    stopped : str or None
        Why reading stopped before the end (e.g. ``truncated at byte 123: the
        file ends inside a record``), None when complete.
    orphans : int
        Messages dropped because their channel record was not in the intact part.
    """

    source: Path
    output: Path
    messages: int
    chunks: int
    channels: dict[str, int]
    attachments: int
    metadata: int
    bytes_used: int
    size: int
    complete: bool
    stopped: str | None
    orphans: int = 0


@contextmanager
def atomic_output(output: Path, suffix: str):
    """Write ``output`` through ``output + suffix``: fsynced and renamed to ``output`` when the block ends
    normally, removed when it raises (so ``output`` is never a half-written file)."""
    tmp = output.with_name(output.name + suffix)
    try:
        with open(tmp, "wb") as out:
            yield out
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, output)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def check_output(source: Path, output: Path, overwrite: bool, same_file: str) -> None:
    """Refuse an output that is the source (``same_file``: the message), a folder, an existing file (without
    ``overwrite``) or in a folder that does not exist; ConfigError naming the problem."""
    if output.exists() and source.exists() and output.resolve() == source.resolve():
        raise ConfigError(same_file)
    if output.is_dir():
        raise ConfigError(f"{output} is a directory; give a file name such as session.mcap")
    if output.exists() and not overwrite:
        raise ConfigError(f"{output} exists: choose another output or allow overwriting (--force)")
    if not output.parent.exists():
        raise ConfigError(f"{output.parent} does not exist: create the folder or choose another output")


def recover_recording(source, output, *, overwrite: bool = False, compression: str = "zstd") -> RecoverSummary:
    """Write every intact record of a damaged or unfinished MCAP file (e.g. a ``.part``) to a complete one.

    The source is read with mcap's own stream reader (:func:`_iter_records`:
    chunk CRCs validated, records bounded by :data:`MAX_RECORD_BYTES`) up to
    its data-end record or the first record that cannot be read (the open
    chunk of a killed recorder, a zero-filled or garbage tail); everything
    before it — schemas, channels, the messages of every intact chunk,
    attachments, metadata — is written with mcap's ``Writer`` to ``output``,
    which gets a summary and indexes, so any MCAP reader opens it.  A
    metadata record ``palpate.recovered`` says what was kept.  The output is
    written beside its final name and renamed when complete.

    Parameters
    ----------
    source, output : str or Path
    overwrite : bool
        Replace an existing ``output``.
    compression : "zstd" | "lz4" | "none"
        Chunk compression of ``output``.

    Raises
    ------
    DataFormatError
        ``source`` is missing or not an MCAP file, or holds not even a header.
    ConfigError
        ``output`` is ``source``, exists (without ``overwrite``), or its folder does not exist.
    """
    from mcap.records import Attachment, Channel, DataEnd, Footer, Header, Message, Metadata, Schema
    from mcap.writer import Writer

    from teleop.record.writer import compression_type

    source, output = Path(source), Path(output)
    comp = compression_type(compression)
    check_output(source, output, overwrite, f"the output {output} is the file to recover: give another name, e.g. "
                                            f"{source.name.removesuffix('.part')}")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    per_topic: dict[int, int] = {}
    topics: dict[int, str] = {}
    chunk_ends: set[int] = set()
    n = atts = metas = orphans = used = 0
    stopped, complete = None, False
    with _open_mcap(source) as fh:
        size = os.fstat(fh.fileno()).st_size
        with atomic_output(output, ".recovering") as out:
            w = None
            try:
                for rec, end, in_chunk in _iter_records(fh):
                    if isinstance(rec, (DataEnd, Footer)):
                        complete, used = True, end
                        break
                    if isinstance(rec, Header):
                        if w is None:
                            w = Writer(out, compression=comp)
                            w.start(profile=rec.profile, library=rec.library)
                    elif w is None:
                        raise _BadRecord("corrupt", f"the first record is a {type(rec).__name__}, not a header", 8)
                    elif isinstance(rec, Schema):
                        if rec.id not in schema_ids:
                            schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                    elif isinstance(rec, Channel):
                        if rec.id not in channel_ids:
                            cid = w.register_channel(rec.topic, rec.message_encoding,
                                                     schema_ids.get(rec.schema_id, 0), dict(rec.metadata))
                            channel_ids[rec.id], topics[cid], per_topic[cid] = cid, rec.topic, 0
                    elif isinstance(rec, Message):
                        cid = channel_ids.get(rec.channel_id)
                        if cid is None:
                            orphans += 1
                        else:
                            w.add_message(cid, log_time=rec.log_time, data=rec.data,
                                          publish_time=rec.publish_time, sequence=rec.sequence)
                            per_topic[cid] += 1
                            n += 1
                    elif isinstance(rec, Attachment):
                        w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
                        atts += 1
                    elif isinstance(rec, Metadata):
                        w.add_metadata(rec.name, dict(rec.metadata))
                        metas += 1
                    if in_chunk:
                        chunk_ends.add(end)
                    used = end
            except _BadRecord as bad:
                stopped = f"{bad.kind} at byte {bad.offset}: {bad.detail}"
            if w is None:
                raise DataFormatError(f"{source}: nothing to recover: {stopped or 'no header record'}")
            w.add_metadata("palpate.recovered", {"source": str(source), "source_bytes": str(size),
                                                 "bytes_used": str(used), "messages": str(n),
                                                 "complete": str(complete).lower(), "stopped": stopped or ""})
            w.finish()
    return RecoverSummary(source, output, n, len(chunk_ends), {topics[c]: k for c, k in per_topic.items()}, atts,
                          metas, used, size, complete, stopped, orphans)
