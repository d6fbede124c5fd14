"""``palpate link``: a link impairment proxy between two Zenoh endpoints (delay, jitter, loss, reordering, rate).

The command line of :class:`teleop.transport.link.LinkProxy` (docs/network.md).
"""

from __future__ import annotations

import argparse
import json
import threading
from pathlib import Path

from device.errors import ConfigError
from teleop.nodes.stop_signals import StopOnSignals
from teleop.transport.link import OPTIONS, Impairment, LinkProxy, check_value, parse_endpoint
from teleop.transport.timing import SERVICE_PRIORITY

#: s between two progress lines
PROGRESS_EVERY = 10.0

HELP = {
    "--delay-ms": "one-way delay, ms (default 0)",
    "--jitter-ms": "± ms: each chunk/datagram is delayed by the delay + a uniform draw in [-V, +V], never below 0 "
                   "(TCP keeps the byte order, so jitter bunches the stream; on UDP it reorders datagrams)",
    "--loss": "percent of datagrams dropped, each independently (udp/ links only)",
    "--reorder": "percent of datagrams held an extra --reorder-hold-ms, so later ones overtake them (udp/ only)",
    "--reorder-hold-ms": "how long a reordered datagram is held back, ms (default 5)",
    "--rate-kbps": "rate limit, kbit/s (1000 bits), through a token bucket of --burst-bytes (default, or 'none': "
                   "unlimited)",
    "--burst-bytes": "the rate limit's bucket depth, bytes (default 16384)",
    "--stall-ms": "hold the direction (deliver nothing) for V ms every --stall-every-s seconds: what a lost TCP "
                  "segment does to a stream while it is retransmitted",
    "--stall-every-s": "how often a stall comes, s (the first one that long after --after-s)",
    "--after-s": "loss, reordering and stalls only after the first V seconds (default 0), so that a session's "
                 "handshake over UDP is not lost (a lost one costs Zenoh about 10 s); delay, jitter and the rate "
                 "apply from the start",
}


def add_link_arguments(p: argparse.ArgumentParser) -> None:
    p.description = ("Forward one Zenoh endpoint to another through an impaired link: connect a peer to --listen "
                     "instead of its partner's --to endpoint. 'Forward' is from the peer that connects to --listen "
                     "towards --to, 'backward' the replies. Each impairment takes one value (both directions) or "
                     "two (forward, backward). TCP links delay, jitter, rate-limit and stall; UDP links also lose "
                     "and reorder datagrams. Runs until Ctrl-C or SIGTERM (docs/network.md).")
    p.add_argument("--listen", required=True, metavar="ENDPOINT",
                   help="where the link listens: tcp/HOST:PORT or udp/HOST:PORT (port 0: a free one, printed)")
    p.add_argument("--to", required=True, metavar="ENDPOINT",
                   help="where it forwards: the partner's listen endpoint, same scheme as --listen")
    g = p.add_argument_group("impairments (one value: both directions; two: forward, backward)")
    for option, text in HELP.items():
        g.add_argument(option, nargs="+", metavar="V", help=text)
    p.add_argument("--seed", type=int, default=0, help="seeds every random draw (default 0)")
    p.add_argument("--no-realtime", action="store_true",
                   help="run under the normal scheduler (by default the link asks for SCHED_FIFO priority "
                        f"{SERVICE_PRIORITY}, as the control processes' Zenoh threads have, where allowed: on a "
                        "busy machine a link at normal priority waits behind them and adds delay of its own)")
    p.add_argument("--stats", metavar="FILE", help="write the link's statistics (JSON) here when it stops")


def _pair(option: str, words: list[str] | None) -> tuple[float | None, float | None] | None:
    """The (forward, backward) SI values of ``option`` (None: not given); ConfigError naming the option."""
    if words is None:
        return None
    field, scale, unit = OPTIONS[option]
    if len(words) > 2:
        raise ConfigError(f"{option} {' '.join(words)}: give one value (both directions) or two (forward, "
                          "backward)")
    values = []
    for w in words:
        if w.lower() == "none" and field in ("rate", "stall_every"):
            values.append(None)   # unlimited; never
            continue
        try:
            x = float(w)
        except ValueError:
            raise ConfigError(f"{option} {w!r}: not a number") from None
        values.append(check_value(x, field, option, scale, unit))
    return (values[0], values[-1])


def impairments_from_args(args: argparse.Namespace) -> tuple[Impairment, Impairment]:
    """The forward and backward :class:`Impairment` of the options; ConfigError naming the option at fault."""
    fwd, bwd = {}, {}
    for option, (field, _, _) in OPTIONS.items():
        pair = _pair(option, getattr(args, option[2:].replace("-", "_")))
        if pair is not None:
            fwd[field], bwd[field] = pair
    for kw in (fwd, bwd):
        if kw.get("stall") and kw.get("stall_every") is None:
            raise ConfigError(f"--stall-ms {kw['stall'] * 1e3:g}: give --stall-every-s too (how often it stalls)")
        if kw.get("stall_every") is not None and not kw.get("stall", 0.0) < kw["stall_every"]:
            raise ConfigError(f"--stall-ms {kw.get('stall', 0.0) * 1e3:g}: must be shorter than --stall-every-s "
                              f"{kw['stall_every']:g} s")
    return Impairment(**fwd), Impairment(**bwd)


def _describe(imp: Impairment) -> str:
    parts = [f"delay {imp.delay * 1e3:g} ms"]
    if imp.jitter:
        parts.append(f"jitter ±{imp.jitter * 1e3:g} ms")
    if imp.loss:
        parts.append(f"loss {imp.loss * 100:g} %")
    if imp.reorder:
        parts.append(f"reorder {imp.reorder * 100:g} % by {imp.reorder_hold * 1e3:g} ms")
    if imp.rate is not None:
        parts.append(f"rate {imp.rate * 8 / 1e3:g} kbit/s (burst {imp.burst:g} B)")
    if imp.stall:
        parts.append(f"stall {imp.stall * 1e3:g} ms every {imp.stall_every:g} s")
    if imp.after and (imp.loss or imp.reorder or imp.stall):
        parts.append(f"losses and stalls from {imp.after:g} s on")
    return ", ".join(parts)


def _progress(stats: dict) -> str:
    f, b = stats["forward"], stats["backward"]
    unit = f["unit"]
    return (f"link: forward {f['out']} {unit} forwarded ({f['bytes_out']} B), {f['dropped']} dropped; backward "
            f"{b['out']} forwarded ({b['bytes_out']} B), {b['dropped']} dropped")


def run_link(args: argparse.Namespace) -> int:
    listen, to = parse_endpoint(args.listen, "--listen")[0], parse_endpoint(args.to, "--to")[0]
    if listen != to:
        raise ConfigError(f"--listen {args.listen} and --to {args.to}: give both the same scheme (tcp/ or udp/); a "
                          "link forwards one transport, it does not translate")
    forward, backward = impairments_from_args(args)
    for option, field in (("--loss", "loss"), ("--reorder", "reorder")):
        given = [getattr(imp, field) for imp in (forward, backward)]
        if listen == "tcp" and any(given):
            raise ConfigError(f"{option} {' '.join(getattr(args, field))}: loss and reordering need a udp/ link "
                              "(TCP retransmits; emulate a lost TCP segment with --stall-ms and --stall-every-s)")
    proxy = LinkProxy(args.listen, args.to, forward, backward, seed=args.seed,
                      priority=None if args.no_realtime else SERVICE_PRIORITY)
    if args.stats:
        Path(args.stats).parent.mkdir(parents=True, exist_ok=True)
    stop = threading.Event()
    with StopOnSignals(stop):
        endpoint = proxy.start()
        try:
            print(f"link: listening on {endpoint}, forwarding to {args.to}; forward: {_describe(forward)}; backward: "
                  f"{_describe(backward)}; scheduling {proxy.scheduling}", flush=True)
            while not stop.wait(PROGRESS_EVERY):
                print(_progress(proxy.stats()), flush=True)
        finally:
            proxy.stop()
    stats = proxy.stats()
    print(_progress(stats), flush=True)
    if args.stats:
        Path(args.stats).write_text(json.dumps(stats, indent=2) + "\n")
    return 0
