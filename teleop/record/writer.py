"""Writing session samples to an MCAP file with palpate's channels and schemas (docs/recording.md).

Times: the MCAP ``log_time`` is the receive time on the recorder's
CLOCK_MONOTONIC, ns; ``publish_time`` is the sender timestamp of the binary
message header (the sender's CLOCK_MONOTONIC, the same clock on one
machine), ns, or the receive time for JSON and raw payloads; ``sequence`` is
the sender's sequence number (binary) or a per-channel counter.  Gaps in
``sequence`` are samples lost between sender and recorder: the writer counts
them per channel (:class:`ChannelStats`) and stores them in the
``palpate.stats`` metadata record.

The file is written as ``FILE.part`` and renamed to ``FILE`` only once it is
complete (:meth:`RecordingWriter.close`), so a ``FILE`` is never truncated.

Crash safety: chunks are closed by time as well as by size.  The open chunk
is finished, written and (by default) fsynced at most ``chunk_seconds``
after the previous flush (:meth:`RecordingWriter.tick`, called on every
sample and by the recorder's idle loop), so a writer killed at any moment
(SIGKILL, power loss with ``fsync``) leaves a ``.part`` whose every complete
chunk holds what was written up to the last flush;
:func:`teleop.record.reader.recover_recording` (``palpate recover``) turns
it into a complete file.  No Zenoh here: :mod:`teleop.record.recorder`
feeds the writer.
"""

from __future__ import annotations

import json
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path

from device.errors import ConfigError

from teleop.transport import protocol as P
from teleop.record.decoded import McapSink, raw_channel_metadata
from teleop.record.schema import (
    ALIVE_STREAM,
    BINARY_ENCODING,
    JSON_ENCODING,
    JSON_SCHEMAS,
    JSON_STREAMS,
    PROFILE,
    RAW_ENCODING,
    SCENE_ATTACHMENT,
    SCHEMA_ENCODING,
    STREAM_TYPES,
    ZONES_STREAM,
    binary_schema,
    peek_header,
    relative_name,
)


def _palpate_version() -> str:
    try:
        from importlib.metadata import version

        return version("palpate")
    except Exception:  # not installed (source tree)
        return "unknown"


#: s: default longest wait of a sample in the open chunk (the most a crash can lose)
DEFAULT_CHUNK_SECONDS = 0.5
MAX_CHUNK_SECONDS = 60.0
#: bytes (uncompressed): a chunk is finished when it grows past this, whatever its age
DEFAULT_CHUNK_BYTES = 1024 * 1024
#: chunk compressions by name (the command lines' choices): the name of the ``mcap.writer.CompressionType``
#: member (named rather than imported, so importing this module does not import mcap's writer)
COMPRESSION = {"zstd": "ZSTD", "lz4": "LZ4", "none": "NONE"}


def compression_type(name: str):
    """The ``mcap.writer.CompressionType`` of the compression ``name`` (a key of :data:`COMPRESSION`).

    Raises
    ------
    ConfigError
        ``name`` is not one of them.
    """
    from mcap.writer import CompressionType

    if name not in COMPRESSION:
        raise ConfigError(f"compression must be one of {', '.join(COMPRESSION)}, got {name!r}")
    return CompressionType[COMPRESSION[name]]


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
    chunk_seconds : s
        Longest time a written sample waits in the open chunk: the chunk is
        finished and flushed to the file at most this long after the
        previous flush (given :meth:`tick` runs, as :meth:`add` does), so a
        crash loses at most the samples of the last ``chunk_seconds``.
    chunk_bytes : bytes
        A chunk is also finished when its uncompressed size exceeds this.
    fsync : bool
        ``os.fsync`` after every flush, so that a power loss too keeps every
        flushed chunk (a killed process needs only the flush).
    decoder : teleop.record.decoded.SessionDecoder, optional
        Also write the decoded channels Foxglove plots (docs/foxglove.md),
        beside the raw ones: every sample given to :meth:`add` and every
        scene given to :meth:`add_scene` goes through it.
    """

    def __init__(self, path, session: str, compression: str = "zstd", metadata: dict | None = None, *,
                 chunk_seconds: float = DEFAULT_CHUNK_SECONDS, chunk_bytes: int = DEFAULT_CHUNK_BYTES,
                 fsync: bool = True, decoder=None) -> None:
        from mcap.writer import Writer

        self.keys = P.Keys(session)  # validates the name
        self.session = session
        self.path = Path(path)
        comp = compression_type(compression)
        if not (isinstance(chunk_seconds, (int, float)) and 0 < chunk_seconds <= MAX_CHUNK_SECONDS):
            raise ConfigError(f"chunk_seconds (--chunk-seconds) must be in (0, {MAX_CHUNK_SECONDS:g}] s, "
                              f"got {chunk_seconds!r}")
        if not (isinstance(chunk_bytes, int) and 1024 <= chunk_bytes <= 64 * 2**20):
            raise ConfigError(f"chunk_bytes must be an integer in [1024, {64 * 2**20}], got {chunk_bytes!r}")
        if not hasattr(Writer, "flush"):
            from mcap.writer import __version__ as mcap_version

            raise ConfigError(f"mcap {mcap_version} has no Writer.flush(), which crash-safe recording needs; "
                              f"upgrade it (pip install -U mcap; 1.6.0 has it)")
        if self.path.is_dir():
            raise ConfigError(f"{self.path} is a directory; give a file name such as session.mcap")
        if not self.path.parent.exists():
            raise ConfigError(f"{self.path.parent} does not exist: create the folder or choose another output")
        self.part = self.path.with_name(self.path.name + ".part")
        self.chunk_seconds = float(chunk_seconds)
        self.fsync = bool(fsync)
        #: flushes so far (each finishes the open chunk, if it holds a sample)
        self.flushes = 0
        #: time.monotonic() of the last flush, s
        self.last_flush = time.monotonic()
        self._unflushed = 0
        try:
            self._fh = open(self.part, "xb")
        except FileExistsError:
            raise ConfigError(f"{self.part} exists (an unfinished recording): salvage it with 'palpate recover "
                              f"{self.part} -o OTHER.mcap' or delete it, then record again") from None
        self._writer = Writer(self._fh, chunk_size=chunk_bytes, compression=comp)
        self._writer.start(profile=PROFILE, library=f"palpate {_palpate_version()}")
        self.decoder = decoder
        self._decoded = None
        if decoder is not None:
            self._decoded = McapSink(self._writer)
        self._schemas: dict[object, int] = {}
        self._channels: dict[str, tuple[int, str, str]] = {}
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
            "chunk_seconds": repr(self.chunk_seconds),
        }
        if decoder is not None:   # what 'palpate export' needs to decode this file again the same way
            meta.update(decoded_rate=repr(decoder.rate), decoded_scene_rate=repr(decoder.scene_rate))
        meta.update({str(k): str(v) for k, v in (metadata or {}).items()})
        self._writer.add_metadata("palpate", meta)
        self.flush()  # header and metadata are in the file before the first sample

    # ------------------------------------------------------------ channels
    def _schema_id(self, key) -> int:
        if key in self._schemas:
            return self._schemas[key]
        if isinstance(key, P.MsgType):
            name, doc = f"palpate.{key.name}", binary_schema(key)
        else:
            name, doc = f"palpate.{key.replace('/', '.')}", JSON_SCHEMAS[key]
        sid = self._writer.register_schema(name, SCHEMA_ENCODING, json.dumps(doc, indent=1).encode())
        self._schemas[key] = sid
        return sid

    def _channel(self, topic: str, data: bytes) -> tuple[int, str, str]:
        ch = self._channels.get(topic)
        if ch is not None:
            return ch
        rel = relative_name(topic, self.session)
        mtype = STREAM_TYPES.get(rel)
        if mtype is None and rel not in JSON_STREAMS:
            head = peek_header(data)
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
        meta = raw_channel_metadata(meta, encoding, rel, decoded=self.decoder is not None)
        cid = self._writer.register_channel(topic, encoding, sid, meta)
        self._channels[topic] = (cid, encoding, rel)
        self.stats[topic] = ChannelStats(topic, encoding)
        return cid, encoding, rel

    # ------------------------------------------------------------ writing
    def add(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Write one received sample (raw payload) on the channel of ``topic``."""
        cid, encoding, rel = self._channel(topic, data)
        st = self.stats[topic]
        publish, seq = log_time_ns, st.messages % 2**32
        if encoding == BINARY_ENCODING:
            head = peek_header(data)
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
        if self.decoder is not None:
            self._decoded.write(self.decoder.decode(rel, data, int(log_time_ns)))
        self._unflushed += 1
        self.tick()

    def add_json(self, stream: str, doc, log_time_ns: int) -> None:
        """Write a JSON document on the recorder's pseudo-stream ``stream`` (e.g. ``slave/zones``)."""
        self.add(f"palpate/{self.session}/{stream}", json.dumps(doc).encode(), log_time_ns)

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/json",
                       log_time_ns: int | None = None) -> None:
        """Write an attachment (outside the chunks) and flush it to the file."""
        t = time.monotonic_ns() if log_time_ns is None else int(log_time_ns)
        self._writer.add_attachment(create_time=time.time_ns(), log_time=t, name=name, media_type=media_type,
                                    data=bytes(data))
        self.flush()

    @property
    def decoded_messages(self) -> dict[str, int]:
        """Decoded messages written so far, per decoded channel (empty without a decoder)."""
        return {} if self._decoded is None else dict(self._decoded.messages)

    def add_scene(self, doc: dict, log_time_ns: int) -> None:
        """Write a ``sim/scene`` reply as the attachment :data:`~teleop.record.schema.SCENE_ATTACHMENT` (and decoded).

        The open chunk is flushed first, so the attachment follows in the file every sample that arrived before
        it (``palpate export`` decodes in file order, as this writer did).
        """
        self.flush()
        self.add_attachment(SCENE_ATTACHMENT, json.dumps(doc, indent=1).encode(), log_time_ns=log_time_ns)
        if self.decoder is not None:
            self._decoded.write(self.decoder.scene(doc, int(log_time_ns)))

    def add_metadata(self, name: str, data: dict) -> None:
        """Write a metadata record (outside the chunks) and flush it to the file."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})
        self.flush()

    # ------------------------------------------------------------ crash safety
    def flush(self) -> None:
        """Finish the open chunk (if it holds a sample), write everything to the file and fsync it."""
        if self.closed:
            return
        self._writer.flush()
        if self.fsync:
            os.fsync(self._fh.fileno())
        self.flushes += 1
        self._unflushed = 0
        self.last_flush = time.monotonic()

    def tick(self, now: float | None = None) -> bool:
        """Flush if samples have waited since a flush ``chunk_seconds`` ago or longer; True if it flushed.

        ``now`` is ``time.monotonic()`` (s) when not given.  Call it at least
        every few tens of ms when no sample arrives (the recorder does).
        """
        if self._unflushed and (time.monotonic() if now is None else now) - self.last_flush >= self.chunk_seconds:
            self.flush()
            return True
        return False

    def close(self) -> Path:
        """Write the statistics and the summary, close the file and rename it to its final name."""
        if self.closed:
            return self.path
        self.closed = True
        try:
            self._writer.add_metadata("palpate.stats", {
                "stopped_monotonic_ns": str(time.monotonic_ns()),
                "channels": json.dumps({t: s.to_dict() for t, s in self.stats.items()}),
                **({} if self._decoded is None else {
                    "decoded": json.dumps(self._decoded.messages),
                    "decoder_rejected": json.dumps(self.decoder.reasons)}),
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

