"""``palpate foxglove``: serve a live session, or replay a recording, to Foxglove (docs/foxglove.md).

The server is :mod:`teleop.viewer.foxglove` (the official foxglove-sdk
WebSocket server, fed by the decoder the recorder uses too).  Open the
printed ``ws://`` URL in Foxglove ("Open connection" → "Foxglove
WebSocket"), and load the shipped layout (``--write-layout FILE`` writes it).
"""

from __future__ import annotations

import argparse
import math
import shutil
import threading
from importlib import resources
from pathlib import Path

from device.errors import ConfigError
from teleop.transport.session import add_zenoh_arguments, options_from_args

LAYOUT = "foxglove_layout.json"


def layout_path():
    """The shipped Foxglove layout (teleop/viewer/foxglove_layout.json)."""
    return resources.files("teleop.viewer").joinpath(LAYOUT)


def add_foxglove_arguments(p: argparse.ArgumentParser) -> None:
    from teleop.record.decoded import DEFAULT_RATE, DEFAULT_SCENE_RATE
    from teleop.viewer.foxglove import DEFAULT_PORT

    p.add_argument("--host", default="127.0.0.1",
                   help="address the WebSocket server listens on (default 127.0.0.1; 0.0.0.0 for other machines)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"its port (default {DEFAULT_PORT}, Foxglove's default; 0: any free port, printed)")
    p.add_argument("--rate", type=float, default=DEFAULT_RATE, metavar="HZ",
                   help=f"most messages per second per channel to the browser (default {DEFAULT_RATE:g}; "
                        "0: every sample)")
    p.add_argument("--scene-rate", type=float, default=DEFAULT_SCENE_RATE, metavar="HZ",
                   help=f"rate of the 3-D channels /tf and /scene/arms (default {DEFAULT_SCENE_RATE:g})")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    p.add_argument("--replay", metavar="FILE.mcap",
                   help="serve this recording instead of a live session, at the pace it was recorded")
    p.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="replay speed (default 1; 'inf': as fast as possible)")
    p.add_argument("--wait-for-client", type=float, default=0.0, metavar="S",
                   help="replay: wait up to S seconds for a client to subscribe before playing (default 0)")
    p.add_argument("--write-layout", metavar="FILE.json",
                   help="write the shipped Foxglove layout to FILE.json and exit (import it in Foxglove)")
    add_zenoh_arguments(p, role="bridge")


def run_foxglove(args: argparse.Namespace) -> int:
    from teleop.viewer.foxglove import main, replay

    if args.write_layout:
        out = Path(args.write_layout)
        if out.exists():
            raise ConfigError(f"{out} exists: choose another file name")
        if not out.parent.exists():
            raise ConfigError(f"{out.parent} does not exist: create the folder or choose another file name")
        with resources.as_file(layout_path()) as src:
            shutil.copyfile(src, out)
        print(f"wrote the Foxglove layout to {out}: in Foxglove, Layouts → Import from file…")
        return 0
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        raise ConfigError(f"--duration must be a positive number of seconds, got {args.duration}")
    if not (args.wait_for_client >= 0 and math.isfinite(args.wait_for_client)):
        raise ConfigError(f"--wait-for-client must be ≥ 0 s, got {args.wait_for_client}")
    stop = threading.Event()

    def url(ws: str, app: str | None) -> None:
        what = f"recording {args.replay}" if args.replay else f"session {args.session!r}"
        print(f"Foxglove: {what} served on {ws} (in Foxglove: Open connection → Foxglove WebSocket → {ws}"
              f"{'; or ' + app if app else ''}; Ctrl-C to stop)", flush=True)

    from teleop.nodes.stop_signals import StopOnSignals

    with StopOnSignals(stop):
        if args.replay:
            timer = None
            if args.duration is not None:
                timer = threading.Timer(args.duration, stop.set)
                timer.daemon = True
                timer.start()
            def done(s) -> None:
                print(f"played {s.received} samples of {args.replay}; still serving"
                      f"{' until --duration' if args.duration else ' (Ctrl-C to stop)'}", flush=True)

            s = replay(args.replay, host=args.host, port=args.port, rate=args.rate, scene_rate=args.scene_rate,
                       speed=args.speed, stop=stop, on_url=url, wait_for_client=args.wait_for_client,
                       linger=float("inf"), on_done=done)
            if timer is not None:
                timer.cancel()
        else:
            conf = options_from_args(args).config()
            s = main(conf, args.session, host=args.host, port=args.port, rate=args.rate, scene_rate=args.scene_rate,
                     stop=stop, duration=args.duration, on_url=url)
    n = sum(s.published.values())
    print(f"Foxglove server stopped after {s.duration:.1f} s: {s.received} samples in, {n} messages on "
          f"{len(s.published)} channels out" + (f", {sum(s.rejected.values())} refused" if s.rejected else ""))
    return 0
