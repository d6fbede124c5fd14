"""Messaging path vs raw eclipse-zenoh: a two-process ping-pong, measured in the same run.

Raw: the pinger puts a 132-byte payload (the size of an ESTIMATE message) on
``bench/<id>/ping``; the ponger's subscriber callback puts it back on
``.../pong``; the pinger's callback wakes it; round trip measured.
Project: the same, but through palpate's path: the pinger sends a
MASTER_STATE with ``protocol.Outbox`` (encode + put), the ponger's ``Inbox``
decodes and validates it and answers an ESTIMATE through an Outbox, the
pinger's Inbox decodes that — the path a master sample and its estimate take.
Phases alternate raw / project three times; percentiles over all rounds.

Run: python bench/bench_messaging.py [--rounds 3000]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time

import zenoh

from common import machine, percentiles
from teleop.transport import protocol as P
from teleop.transport.session import ZenohOptions, free_port

PAYLOAD = 20 + 8 * 20


def pong(listen: str, connect: str, ident: str) -> None:
    opts = ZenohOptions("peer", (listen,), (connect,))
    with zenoh.open(opts.config()) as s:
        raw_pub = s.declare_publisher(f"bench/{ident}/raw/pong", congestion_control=zenoh.CongestionControl.BLOCK)
        s.declare_subscriber(f"bench/{ident}/raw/ping", lambda smp: raw_pub.put(smp.payload.to_bytes()))
        out = P.Outbox(s.declare_publisher(f"bench/{ident}/pal/pong", congestion_control=zenoh.CongestionControl.BLOCK),
                       P.MsgType.ESTIMATE)
        box = P.Inbox(P.MsgType.MASTER_STATE)
        box.subscribe(lambda m: out.send([0.0] * 12 + [float(m.seq), m.t] + [0.0] * 9))
        s.declare_subscriber(f"bench/{ident}/pal/ping", box.on_sample)
        s.declare_subscriber(f"bench/{ident}/quit", lambda smp: os._exit(0))
        time.sleep(3600)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3000, help="ping-pongs per phase")
    ap.add_argument("--pong", nargs=3, metavar=("LISTEN", "CONNECT", "ID"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.pong:
        pong(*args.pong)
        return
    print(f"machine: {machine()}")
    ident = f"b{os.getpid()}"
    a, b = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    child = subprocess.Popen([sys.executable, __file__, "--pong", b, a, ident])
    try:
        with zenoh.open(ZenohOptions("peer", (a,), (b,)).config()) as s:
            got = threading.Event()
            s.declare_subscriber(f"bench/{ident}/raw/pong", lambda smp: got.set())
            inbox = P.Inbox(P.MsgType.ESTIMATE)
            inbox.subscribe(lambda m: got.set())
            s.declare_subscriber(f"bench/{ident}/pal/pong", inbox.on_sample)
            raw_pub = s.declare_publisher(f"bench/{ident}/raw/ping", congestion_control=zenoh.CongestionControl.BLOCK)
            out = P.Outbox(s.declare_publisher(f"bench/{ident}/pal/ping", congestion_control=zenoh.CongestionControl.BLOCK),
                           P.MsgType.MASTER_STATE)
            payload = bytes(PAYLOAD)
            state = [0.1, 0.4, -1.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
            # wait for the link
            t_end = time.monotonic() + 20
            while not got.is_set():
                raw_pub.put(payload)
                got.wait(0.1)
                if time.monotonic() > t_end:
                    raise SystemExit("ponger never answered")
            raw, pal = [], []
            for phase in range(6):
                samples = raw if phase % 2 == 0 else pal
                for _ in range(args.rounds):
                    got.clear()
                    c = time.perf_counter()
                    if phase % 2 == 0:
                        raw_pub.put(payload)
                    else:
                        out.send(state)
                    if not got.wait(1.0):
                        continue
                    samples.append(time.perf_counter() - c)
                    time.sleep(0.0002)
            s.put(f"bench/{ident}/quit", b"")
    finally:
        try:
            child.wait(timeout=5)
        except subprocess.TimeoutExpired:
            child.kill()
    r, p = percentiles(raw), percentiles(pal)
    print(f"raw zenoh ping-pong ({PAYLOAD} B):      p50 {r['p50']:7.1f} µs  p90 {r['p90']:7.1f}  p99 {r['p99']:7.1f}  (n {r['n']})")
    print(f"palpate messaging ping-pong:        p50 {p['p50']:7.1f} µs  p90 {p['p90']:7.1f}  p99 {p['p99']:7.1f}  (n {p['n']})")
    print(f"ratio palpate / raw: p50 {p['p50'] / r['p50']:.2f}, p99 {p['p99'] / r['p99']:.2f} (target at p50: ≤ 1.5)")


if __name__ == "__main__":
    main()
