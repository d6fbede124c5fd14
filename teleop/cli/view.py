"""``palpate view``: the live meshcat view of a session (docs/viewer.md; the viewer is teleop/viewer/)."""

from __future__ import annotations

import argparse
import threading

from device.errors import ConfigError
from teleop.nodes.stop_signals import StopOnSignals
from teleop.transport.session import add_zenoh_arguments, options_from_args


def add_view_arguments(p: argparse.ArgumentParser) -> None:
    from teleop.viewer.app import MAX_RATE

    p.add_argument("--rate", type=float, default=MAX_RATE, metavar="HZ",
                   help=f"drawing rate, ≤ {MAX_RATE:g} Hz (default {MAX_RATE:g})")
    p.add_argument("--no-browser-hint", action="store_true", help="print only the meshcat URL")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    add_zenoh_arguments(p, role="viewer")


def run_view(args: argparse.Namespace) -> int:
    from teleop.viewer.app import MAX_RATE, main

    if not (0 < args.rate <= MAX_RATE):
        raise ConfigError(f"--rate must be in (0, {MAX_RATE:g}] Hz, got {args.rate}")
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration must be a positive number of seconds, got {args.duration}")
    conf = options_from_args(args).config()
    stop = threading.Event()

    def url(u: str) -> None:
        if args.no_browser_hint:
            print(u, flush=True)
        else:
            print(f"meshcat viewer of session {args.session!r}: open {u} in a browser (Ctrl-C to stop)", flush=True)

    with StopOnSignals(stop):
        state = main(conf, args.session, rate=args.rate, stop=stop, duration=args.duration, on_url=url)
    if not args.no_browser_hint:
        print(f"viewer stopped after {state.frames} frames ({'with' if state.scene else 'without'} a scene)")
    return 0
