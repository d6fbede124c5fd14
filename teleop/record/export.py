"""``palpate export``: add the decoded channels Foxglove plots to an existing recording (docs/foxglove.md).

:func:`export_recording` copies every record of a raw recording (schemas,
channels, messages, attachments, metadata) and feeds its session samples,
in the order they were recorded, through
:class:`teleop.record.decoded.SessionDecoder` — the decoder of the live
view and of ``palpate record`` — so the exported file holds exactly the
decoded channels a recording made today would.  Decoded channels already
in the source are replaced (decoded again), not duplicated.  No Zenoh here.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from device.errors import DataFormatError
from teleop.record.decoded import DEFAULT_RATE, DEFAULT_SCENE_RATE, McapSink, SessionDecoder, raw_channel_metadata
from teleop.record.reader import _BadRecord, _iter_records, _open_mcap, atomic_output, check_output
from teleop.record.schema import SCENE_ATTACHMENT, relative_name


@dataclass
class ExportSummary:
    """What :func:`export_recording` wrote: raw messages copied and decoded messages written per topic."""

    source: Path
    output: Path
    raw_messages: int
    decoded: dict[str, int]
    replaced: int          # decoded messages of the source dropped (decoded again)
    rejected: dict[str, int]

    @property
    def decoded_messages(self) -> int:
        return sum(self.decoded.values())


def _recorded_rates(source: Path) -> tuple[float | None, float | None]:
    """The decoder rates a recording was written with (its ``palpate`` metadata record), or None."""
    from mcap.records import Chunk, Message, Metadata

    with _open_mcap(source) as fh:
        try:
            for rec, _, in_chunk in _iter_records(fh):
                if isinstance(rec, Metadata) and rec.name == "palpate":
                    md = rec.metadata
                    try:
                        return (float(md["decoded_rate"]) if "decoded_rate" in md else None,
                                float(md["decoded_scene_rate"]) if "decoded_scene_rate" in md else None)
                    except ValueError:
                        return None, None
                if in_chunk or isinstance(rec, (Chunk, Message)):
                    break
        except _BadRecord:
            pass
    return None, None


def export_recording(source, output, *, overwrite: bool = False, compression: str = "zstd",
                     rate: float | None = None, scene_rate: float | None = None) -> ExportSummary:
    """Write ``source`` (a complete recording) to ``output`` with its decoded channels.

    Parameters
    ----------
    source, output : str or Path
    overwrite : bool
        Replace an existing ``output``.
    compression : "zstd" | "lz4" | "none"
    rate, scene_rate : Hz, optional
        Most messages per second on each decoded stream channel (0: every sample) and on the 3-D channels;
        by default the rates the recording's decoded channels were written with, else the live view's
        (:data:`~teleop.record.decoded.DEFAULT_RATE`, :data:`~teleop.record.decoded.DEFAULT_SCENE_RATE`).

    Raises
    ------
    DataFormatError
        ``source`` is missing, not MCAP, truncated or corrupt (``palpate recover`` first).
    ConfigError
        ``output`` is ``source``, exists (without ``overwrite``), or its folder does not exist.
    """
    from mcap.records import Attachment, Channel, DataEnd, Footer, Header, Message, Metadata, Schema
    from mcap.writer import Writer

    from teleop.record.writer import compression_type

    source, output = Path(source), Path(output)
    comp = compression_type(compression)
    check_output(source, output, overwrite, f"the output {output} is the recording to export: give another name")
    recorded = _recorded_rates(source) if rate is None or scene_rate is None else (None, None)
    rate = rate if rate is not None else recorded[0] if recorded[0] is not None else DEFAULT_RATE
    scene_rate = scene_rate if scene_rate is not None else recorded[1] if recorded[1] else DEFAULT_SCENE_RATE
    decoder = SessionDecoder(rate=rate, scene_rate=scene_rate)
    schemas: dict[int, Schema] = {}
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, tuple[int, str]] = {}   # source channel -> (output channel, relative stream name)
    dropped: set[int] = set()
    raw = replaced = 0
    complete = False
    session = None
    with _open_mcap(source) as fh:
        with atomic_output(output, ".exporting") as out:
            w = sink = None
            try:
                for rec, _, _ in _iter_records(fh):
                    if isinstance(rec, (DataEnd, Footer)):
                        complete = True
                        break
                    if isinstance(rec, Header):
                        w = Writer(out, compression=comp)
                        w.start(profile=rec.profile, library=rec.library)
                        sink = McapSink(w)
                    elif w is None:
                        raise _BadRecord("corrupt", f"the first record is a {type(rec).__name__}, not a header", 8)
                    elif isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        if rec.id in channel_ids or rec.id in dropped:
                            continue
                        if "decoded_from" in rec.metadata:
                            dropped.add(rec.id)
                            continue
                        sid = 0
                        if rec.schema_id:
                            if rec.schema_id not in schema_ids:
                                s = schemas[rec.schema_id]
                                schema_ids[rec.schema_id] = w.register_schema(s.name, s.encoding, s.data)
                            sid = schema_ids[rec.schema_id]
                        rel = relative_name(rec.topic, session)
                        meta = raw_channel_metadata(dict(rec.metadata), rec.message_encoding, rel)
                        channel_ids[rec.id] = (w.register_channel(rec.topic, rec.message_encoding, sid, meta), rel)
                    elif isinstance(rec, Message):
                        if rec.channel_id in dropped:
                            replaced += 1
                            continue
                        if rec.channel_id not in channel_ids:
                            raise _BadRecord("corrupt", f"a message refers to unknown channel {rec.channel_id}", 0)
                        cid, rel = channel_ids[rec.channel_id]
                        w.add_message(cid, log_time=rec.log_time, data=rec.data, publish_time=rec.publish_time,
                                      sequence=rec.sequence)
                        raw += 1
                        sink.write(decoder.decode(rel, rec.data, rec.log_time))
                    elif isinstance(rec, Attachment):
                        w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
                        if rec.name == SCENE_ATTACHMENT:
                            try:
                                doc = json.loads(rec.data)
                            except (UnicodeDecodeError, ValueError):
                                raise DataFormatError(f"{source}: attachment {SCENE_ATTACHMENT} is not valid "
                                                      f"JSON") from None
                            sink.write(decoder.scene(doc, rec.log_time))   # a bad scene: counted, not drawn
                    elif isinstance(rec, Metadata):
                        w.add_metadata(rec.name, dict(rec.metadata))
                        if rec.name == "palpate":
                            session = rec.metadata.get("session", session)
            except _BadRecord as bad:
                raise DataFormatError(f"{source}: {bad.kind} MCAP file ({bad.detail}); complete it with "
                                      f"'palpate recover {source} -o FIXED.mcap', then export that") from None
            if w is None:
                raise DataFormatError(f"{source}: no MCAP header record: not a recording")
            if not complete:
                raise DataFormatError(f"{source}: truncated MCAP file (no data end record); complete it with "
                                      f"'palpate recover {source} -o FIXED.mcap', then export that")
            w.add_metadata("palpate.exported", {"source": str(source), "raw_messages": str(raw),
                                                "decoded": json.dumps(sink.messages),
                                                "decoder_rejected": json.dumps(decoder.reasons)})
            w.finish()
    return ExportSummary(source, output, raw, dict(sink.messages), replaced, dict(decoder.reasons))
