"""What a secure session costs: plain TCP vs mutual TLS with the session's access rules, in the same run.

1. Ping-pong, raw eclipse-zenoh, two processes: the pinger (a master
   certificate) puts a MASTER_STATE-sized payload on ``palpate/<S>/master/state``,
   the ponger (a slave certificate) answers the same bytes on
   ``palpate/<S>/slave/estimate`` from its subscriber callback.  One ponger
   process per transport: plain TCP, and TLS with mutual authentication and
   the access rules every secure palpate process carries; the pinger holds
   one session to each and alternates the phases (tcp, tls) three times.
2. The loopback's round trip (master publish -> estimate arrival, the
   report's figure), plain and ``--secure`` alternated, each a session of
   ``--seconds`` s.

Prints p50/p90/p99 and the TLS/plain ratios (the target: ≤ 1.3 at p50).

Run: python bench/bench_security.py [--rounds 3000] [--seconds 20] [--sessions 2]
"""

from __future__ import annotations

import argparse
import io
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh
from common import machine, percentiles, steal_since

from teleop.security.keys import init_keys
from teleop.transport import protocol as P
from teleop.transport.session import ZenohOptions, free_port

#: bytes: a MASTER_STATE message (20-byte header + 9 float64)
PAYLOAD = 20 + 8 * 9


def options(listen: str, connect: str, session: str, keys: str | None, cert: str) -> ZenohOptions:
    return ZenohOptions("peer", (listen,), (connect,), session=session, keys=keys, cert=cert if keys else None)


def pong(listen: str, connect: str, session: str, keys: str) -> None:
    """The ponger: answers every ping with the same bytes until told to quit."""
    keys = None if keys == "-" else keys
    k = P.Keys(session)
    with zenoh.open(options(listen, connect, session, keys, "slave").config()) as s:
        pub = s.declare_publisher(k.estimate, congestion_control=zenoh.CongestionControl.BLOCK)
        s.declare_subscriber(k.master_state, lambda smp: pub.put(smp.payload.to_bytes()))
        threading.Event().wait(3600)   # until the pinger terminates it


def ping_pong(rounds: int, keys: Path) -> dict[str, list[float]]:
    session = f"b{os.getpid()}"
    k = P.Keys(session)
    kinds = {"tcp": None, "tls": str(keys)}
    children, sessions, pubs, got = [], {}, {}, {}
    try:
        for kind, kdir in kinds.items():
            a, b = f"{kind}/127.0.0.1:{free_port()}", f"{kind}/127.0.0.1:{free_port()}"
            children.append(subprocess.Popen([sys.executable, __file__, "--pong", b, a, session, kdir or "-"]))
            s = zenoh.open(options(a, b, session, kdir, "master").config())
            sessions[kind] = s
            got[kind] = threading.Event()
            s.declare_subscriber(k.estimate, lambda smp, e=got[kind]: e.set())
            pubs[kind] = s.declare_publisher(k.master_state, congestion_control=zenoh.CongestionControl.BLOCK)
        payload = bytes(PAYLOAD)
        for kind in kinds:   # wait for each link
            t_end = time.monotonic() + 30
            while not got[kind].is_set():
                pubs[kind].put(payload)
                got[kind].wait(0.1)
                if time.monotonic() > t_end:
                    raise SystemExit(f"the {kind} ponger never answered")
        out = {kind: [] for kind in kinds}
        for phase in range(6):
            kind = "tcp" if phase % 2 == 0 else "tls"
            for _ in range(rounds):
                got[kind].clear()
                c = time.perf_counter()
                pubs[kind].put(payload)
                if got[kind].wait(1.0):
                    out[kind].append(time.perf_counter() - c)
                time.sleep(0.0002)
        return out
    finally:
        for s in sessions.values():
            s.close()
        for c in children:
            c.terminate()
            try:
                c.wait(timeout=5)
            except subprocess.TimeoutExpired:
                c.kill()
                c.wait()


def loopback_round_trips(seconds: float, sessions: int) -> dict[str, list[dict]]:
    from teleop.nodes.loopback import loopback

    out = {"tcp": [], "tls": []}
    for i in range(sessions):
        for secure in (False, True):
            kind = "tls" if secure else "tcp"
            with tempfile.TemporaryDirectory() as tmp:
                rep = loopback(duration=seconds, seed=i, stream=io.StringIO(), run_dir=Path(tmp) / "run",
                               secure=secure)
            t = rep["teleop"]
            rtt = t["round_trip_master_publish_to_estimate_arrival_us"] or {}
            out[kind].append({"p50": rtt.get("p50"), "p99": rtt.get("p99"), "trips": t["watchdog_trips"],
                              "zones_ok": sum(1 for z in rep["zones"] if z["ok"]), "zones": len(rep["zones"])})
            print(f"  loopback {kind} #{i + 1}: round trip p50 {rtt.get('p50', float('nan')):.0f} µs, p99 "
                  f"{rtt.get('p99', float('nan')):.0f} µs; watchdog trips {t['watchdog_trips']}; zones "
                  f"{out[kind][-1]['zones_ok']}/{out[kind][-1]['zones']}", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3000, help="ping-pongs per phase (3 phases per transport)")
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each loopback session, s (0: none)")
    ap.add_argument("--sessions", type=int, default=2, help="loopback sessions per transport")
    ap.add_argument("--pong", nargs=4, metavar=("LISTEN", "CONNECT", "SESSION", "KEYS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.pong:
        pong(*args.pong)
        return
    from teleop.transport.timing import machine_times

    print(f"machine: {machine()}")
    before = machine_times()
    with tempfile.TemporaryDirectory() as tmp:
        keys = Path(tmp) / "keys"
        init_keys(keys)
        rtt = ping_pong(args.rounds, keys)
    r = {kind: percentiles(v) for kind, v in rtt.items()}
    print(f"ping-pong, raw eclipse-zenoh, {PAYLOAD} B, {steal_since(before)}:")
    for kind, label in (("tcp", "plain TCP"), ("tls", "mutual TLS + access rules")):
        x = r[kind]
        print(f"  {label:27s} p50 {x['p50']:7.1f} µs  p90 {x['p90']:7.1f}  p99 {x['p99']:7.1f}  (n {x['n']})")
    print(f"  ratio TLS / plain: p50 {r['tls']['p50'] / r['tcp']['p50']:.2f}, p90 {r['tls']['p90'] / r['tcp']['p90']:.2f}"
          f", p99 {r['tls']['p99'] / r['tcp']['p99']:.2f} (target at p50: ≤ 1.3)")
    if args.seconds > 0 and args.sessions > 0:
        print(f"loopback round trip (master publish -> estimate arrival), {args.seconds:g} s sessions:", flush=True)
        lb = loopback_round_trips(args.seconds, args.sessions)
        # a session's round trip is about one or two control periods, by the phase between the two loops (which
        # one polls just after the other published): per-session p50s are bimodal, so the median is over sessions
        med = {k: statistics.median(x["p50"] for x in v) for k, v in lb.items()}
        p99 = {k: statistics.median(x["p99"] for x in v) for k, v in lb.items()}
        print(f"  median over sessions: plain p50 {med['tcp']:.0f} / p99 {p99['tcp']:.0f} µs; secure p50 "
              f"{med['tls']:.0f} / p99 {p99['tls']:.0f} µs; ratio TLS / plain p50 {med['tls'] / med['tcp']:.2f}, "
              f"p99 {p99['tls'] / p99['tcp']:.2f} (each session's p50 is about 1 or 2 periods: see the lines above)")


if __name__ == "__main__":
    main()
