"""``palpate record``, ``palpate replay`` and ``palpate recover``: the command lines of :mod:`teleop.record`.

``palpate record -o FILE.mcap`` runs :func:`teleop.record.recorder.record`
until Ctrl-C, SIGTERM or ``--duration``; ``palpate replay FILE.mcap`` runs
:func:`teleop.record.replay.replay`.  Both stop cleanly on SIGINT/SIGTERM:
the recorder finishes and renames its file.  ``palpate recover FILE.part
-o FILE.mcap`` completes the file of a recorder that was killed
(:func:`teleop.record.reader.recover_recording`).  Each command imports its
module only when it runs, so ``palpate record`` subscribes as early as it
can (docs/recording.md, "Start-up").
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time

from device.errors import ConfigError
from teleop.nodes.stop_signals import StopOnSignals
from teleop.transport.session import add_zenoh_arguments, options_from_args


def add_record_arguments(p: argparse.ArgumentParser) -> None:
    from teleop.record.writer import COMPRESSION, DEFAULT_CHUNK_SECONDS, MAX_CHUNK_SECONDS

    p.add_argument("-o", "--output", required=True, metavar="FILE.mcap", help="MCAP file to write")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C/SIGTERM)")
    p.add_argument("--poll-zones", type=float, default=1.0, metavar="HZ",
                   help="rate of slave/zones queries recorded (default 1 Hz; 0: once at the end)")
    p.add_argument("--compression", default="zstd", choices=list(COMPRESSION), help="chunk compression (default zstd)")
    p.add_argument("--chunk-seconds", type=float, default=DEFAULT_CHUNK_SECONDS, metavar="S",
                   help=f"flush the open chunk to the file at least every S seconds: the most a crash of the "
                        f"recorder loses (default {DEFAULT_CHUNK_SECONDS:g}; up to {MAX_CHUNK_SECONDS:g})")
    _add_decoded_rate(p)
    p.add_argument("--no-decoded", action="store_true",
                   help="write only the raw channels (no decoded channels for Foxglove; 'palpate export' adds them)")
    add_zenoh_arguments(p, role="recorder")


def _add_decoded_rate(p: argparse.ArgumentParser) -> None:
    from teleop.record.decoded import DEFAULT_RATE

    p.add_argument("--decoded-rate", type=float, default=DEFAULT_RATE, metavar="HZ",
                   help=f"most messages per second on each decoded channel (default {DEFAULT_RATE:g}, as the live "
                        f"Foxglove view; 0: every sample); the raw channels keep every sample")


def _decoded_rate(args) -> float:
    if not (args.decoded_rate >= 0 and math.isfinite(args.decoded_rate)):
        raise ConfigError(f"--decoded-rate must be ≥ 0 Hz (0: every sample), got {args.decoded_rate}")
    return args.decoded_rate


def run_record(args: argparse.Namespace) -> int:
    from teleop.record.recorder import record
    from teleop.transport.timing import process_age

    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        raise ConfigError(f"--duration must be a positive number of seconds, got {args.duration}")
    if not (args.poll_zones >= 0 and math.isfinite(args.poll_zones)):
        raise ConfigError(f"--poll-zones must be ≥ 0 Hz, got {args.poll_zones}")
    rate = _decoded_rate(args)
    # --chunk-seconds and --compression are checked by the writer, before anything is opened
    conf = options_from_args(args).config()
    if not args.zenoh_config:
        # peer mode waits 500 ms in zenoh.open for peers that do not answer yet (a session still starting);
        # the recorder keeps connecting in the background instead, and they connect to its listen endpoint
        conf.insert_json5("scouting/delay", "0")
    stop = threading.Event()
    t_main = time.monotonic()

    def ready(writer) -> None:
        age = process_age()
        since = age if age is not None else time.monotonic() - t_main
        print(f"recording palpate/{args.session}/** to {writer.path} (subscribed {since:.2f} s after start; "
              f"flushed every {writer.chunk_seconds:g} s; Ctrl-C to stop)", flush=True)

    with StopOnSignals(stop):
        summary = record(conf, args.session, args.output, duration=args.duration, stop=stop,
                         poll_zones=args.poll_zones, compression=args.compression, on_ready=ready,
                         chunk_seconds=args.chunk_seconds, decoded=not args.no_decoded, decoded_rate=rate)
    print(f"wrote {summary.path}: {summary.messages} messages in {summary.duration:.1f} s"
          f"{', scene attached' if summary.scene else ''}")
    for topic, c in sorted(summary.channels.items()):
        extra = f", {c['lost']} lost" if c["lost"] else ""
        extra += f", {c['stale']} stale" if c["stale"] else ""
        extra += f", {c['malformed']} malformed" if c["malformed"] else ""
        print(f"  {topic}: {c['messages']} ({c['encoding']}{extra})")
    if summary.decoded:
        print(f"  decoded for Foxglove: {sum(summary.decoded.values())} messages on {len(summary.decoded)} channels")
    if summary.lost:
        print(f"palpate record: warning: {summary.lost} samples were lost between the senders and the recorder "
              f"(sequence gaps)", file=sys.stderr)
    return 0



def add_replay_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", metavar="FILE.mcap", help="recording written by 'palpate record'")
    p.add_argument("--speed", type=float, default=1.0, metavar="X", help="time scale: 2 replays twice as fast (default 1)")
    p.add_argument("--wait", type=float, default=0.0, metavar="S",
                   help="wait up to S seconds for a subscriber (e.g. 'palpate view') before starting (default 0)")
    add_zenoh_arguments(p)
    # --session defaults to the recorded session; add_zenoh_arguments' default 'default' is overridden here
    p.set_defaults(session=None)


def run_replay(args: argparse.Namespace) -> int:
    from teleop.record.replay import replay

    if not (args.speed > 0 and math.isfinite(args.speed)):
        raise ConfigError(f"--speed must be a positive number, got {args.speed}")
    conf = options_from_args(args).config()
    stop = threading.Event()

    def ready(rec) -> None:
        n = sum(len(s) for s in rec.streams.values())
        print(f"replaying {rec.path} ({n} messages) as session {args.session or rec.session or 'default'} "
              f"at {args.speed:g}x (Ctrl-C to stop)", flush=True)

    with StopOnSignals(stop):
        summary = replay(conf, args.recording, session=args.session, speed=args.speed, stop=stop,
                         wait=args.wait, on_ready=ready)
    print(f"published {summary.messages} messages in {summary.duration:.1f} s"
          f"{f' ({summary.late} more than 5 ms late)' if summary.late else ''}")
    return 0


def add_export_arguments(p: argparse.ArgumentParser) -> None:
    from teleop.record.writer import COMPRESSION

    p.add_argument("recording", metavar="FILE.mcap", help="recording written by 'palpate record' (any version)")
    p.add_argument("-o", "--output", required=True, metavar="OUT.mcap",
                   help="file to write: every record of FILE.mcap plus the decoded channels")
    p.add_argument("--force", action="store_true", help="overwrite the output if it exists")
    p.add_argument("--compression", default="zstd", choices=list(COMPRESSION),
                   help="chunk compression of the output (default zstd)")
    p.add_argument("--decoded-rate", type=float, metavar="HZ",
                   help="most messages per second on each decoded channel (0: every sample; default: the rate the "
                        "recording's decoded channels were written with, else 100 as the live Foxglove view)")


def run_export(args: argparse.Namespace) -> int:
    from teleop.record.export import export_recording

    s = export_recording(args.recording, args.output, overwrite=args.force, compression=args.compression,
                         rate=None if args.decoded_rate is None else _decoded_rate(args))
    print(f"wrote {s.output}: {s.raw_messages} raw messages of {s.source} and {s.decoded_messages} decoded messages "
          f"on {len(s.decoded)} channels" + (f" (replacing {s.replaced} decoded earlier)" if s.replaced else ""))
    for topic, n in sorted(s.decoded.items()):
        print(f"  {topic}: {n}")
    if s.rejected:
        print(f"palpate export: warning: {sum(s.rejected.values())} samples could not be decoded: "
              f"{', '.join(f'{k} ({v})' for k, v in list(s.rejected.items())[:5])}", file=sys.stderr)
    return 0


def add_recover_arguments(p: argparse.ArgumentParser) -> None:
    from teleop.record.writer import COMPRESSION

    p.add_argument("recording", metavar="FILE.part",
                   help="unfinished or damaged MCAP file, e.g. the .part left by a recorder that was killed")
    p.add_argument("-o", "--output", metavar="FILE.mcap",
                   help="complete MCAP file to write (default: FILE.part without '.part')")
    p.add_argument("--force", action="store_true", help="overwrite the output if it exists")
    p.add_argument("--compression", default="zstd", choices=list(COMPRESSION),
                   help="chunk compression of the output (default zstd)")


def run_recover(args: argparse.Namespace) -> int:
    from teleop.record.reader import recover_recording

    output = args.output
    if output is None:
        if not args.recording.endswith(".part"):
            raise ConfigError(f"give the output with -o FILE.mcap ({args.recording} does not end in .part)")
        output = args.recording[: -len(".part")]
    s = recover_recording(args.recording, output, overwrite=args.force, compression=args.compression)
    where = "the whole file" if s.complete else f"{s.bytes_used} of {s.size} bytes"
    print(f"wrote {s.output}: {s.messages} messages from {s.chunks} intact chunks of {s.source} ({where}), "
          f"{s.attachments} attachments, {s.metadata} metadata records")
    for topic, n in sorted(s.channels.items()):
        print(f"  {topic}: {n}")
    if s.stopped:
        print(f"palpate recover: dropped the tail of {s.source} ({s.size - s.bytes_used} bytes): {s.stopped}",
              file=sys.stderr)
    if s.orphans:
        print(f"palpate recover: warning: {s.orphans} messages had no channel record and were dropped",
              file=sys.stderr)
    return 0
