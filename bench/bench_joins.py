"""Peers joining and leaving a live session: do the 1 kHz loops notice?

Starts a master and a slave (simulated Omnis, the slave in TELEOP above the
phantom, the master's hand at rest), watches both streams from this process,
and every few seconds lets a peer join the session for a while and leave:
``palpate query zones``, ``palpate record`` (2 s), a plain zenoh peer that
subscribes to every key of the session, ``palpate query rearm``.  Each one
is a new process connecting over TCP on loopback, as a lab's tools would.

The loops' lateness is read from the streams themselves: every message
carries its sender's timestamp, so the gap between two consecutive
messages' sender times is how late the loop published, whatever delays
this observer.  Baseline in the same run: the same figures over the quiet
windows between joins.  Also printed: how long each query took to answer,
the slave's watchdog trips and each loop's overruns.

Run: python bench/bench_joins.py [--rounds 3] [--quiet 3]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from common import machine

from teleop.nodes.launcher import LaunchFile, ProcessSpec, Supervisor
from teleop.transport import protocol as P
from teleop.transport.session import ZenohOptions, free_port

JOINS = ("query zones", "record 2 s", "zenoh peer on **", "query rearm")


class Streams:
    """Sender timestamps of the master's and the slave's state streams, as they arrive."""

    def __init__(self) -> None:
        self.t = {"master": [], "slave": []}
        self.lock = threading.Lock()

    def callback(self, role: str):
        def on_sample(sample) -> None:
            try:
                m = P.decode(sample.payload.to_bytes())
            except Exception:
                return
            with self.lock:
                self.t[role].append(m.t)
        return on_sample

    def gaps(self, role: str, t0: float, t1: float) -> np.ndarray:
        """Gaps (s) between consecutive sender times inside [t0, t1)."""
        with self.lock:
            t = np.asarray(self.t[role])
        t = t[(t >= t0) & (t < t1)]
        return np.diff(t) if t.size > 1 else np.zeros(0)


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "teleop.cli", *args]


def join(kind: str, session: str, endpoints: list[str], tmp: Path) -> float:
    """Run one joining peer to completion; returns how long it took (s)."""
    conn = [a for ep in endpoints for a in ("--connect", ep)]
    t0 = time.monotonic()
    if kind == "query zones":
        subprocess.run(cli("query", "zones", "--session", session, *conn, "--timeout", "10"), check=False,
                       capture_output=True)
    elif kind == "query rearm":
        subprocess.run(cli("query", "rearm", "--session", session, *conn, "--timeout", "10"), check=False,
                       capture_output=True)
    elif kind == "record 2 s":
        subprocess.run(cli("record", "-o", str(tmp / f"join-{time.monotonic_ns()}.mcap"), "--duration", "2",
                           "--session", session, *conn), check=False, capture_output=True)
    else:
        conf = ZenohOptions("peer", (f"tcp/127.0.0.1:{free_port()}",), tuple(endpoints)).config()
        n = [0]
        with zenoh.open(conf) as z:
            sub = z.declare_subscriber(P.Keys(session).all, lambda s: n.__setitem__(0, n[0] + 1))
            time.sleep(2.0)
            sub.undeclare()
    return time.monotonic() - t0


def describe(g: np.ndarray) -> str:
    if g.size == 0:
        return "no samples"
    ms = g * 1e3
    return (f"max gap {ms.max():6.2f} ms, p99.9 {np.percentile(ms, 99.9):5.2f} ms, "
            f"gaps > 2 ms: {int((ms > 2).sum()):3d}, > 5 ms: {int((ms > 5).sum()):2d} (n {g.size})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3, help="times each kind of peer joins")
    ap.add_argument("--quiet", type=float, default=3.0, help="seconds of quiet before each join (the baseline)")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    name = f"joins-{os.getpid()}"
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        lf = LaunchFile("bench-joins", name, "127.0.0.1", False, [
            ProcessSpec("master", ["master", "--device", "sim", "--stats", "{run_dir}/master.json"]),
            ProcessSpec("slave", ["slave", "--device", "sim", "--phantom", "three-zones", "--stats",
                                  "{run_dir}/slave.json"]),
        ])
        log = open(tmp / "session.log", "w")
        sup = Supervisor(lf, run_dir=tmp, session=name, stream=log)
        streams = Streams()
        keys = P.Keys(name)
        quiet, joined, took = [], {k: [] for k in JOINS}, {k: [] for k in JOINS}
        sup.start()
        try:
            eps = list(sup.endpoints().values())
            conf = ZenohOptions("peer", (f"tcp/127.0.0.1:{free_port()}",), tuple(eps)).config()
            with zenoh.open(conf) as z:
                subs = [z.declare_subscriber(keys.master_state, streams.callback("master")),
                        z.declare_subscriber(keys.slave_state, streams.callback("slave"))]
                t_wait = time.monotonic() + 60.0     # both streams flowing (start-up loads the compiled kernels)
                while time.monotonic() < t_wait and not (streams.t["master"] and streams.t["slave"]):
                    time.sleep(0.1)
                time.sleep(2.0)   # the slave arms and re-syncs
                total = args.rounds * len(JOINS)
                for i in range(total):
                    kind = JOINS[i % len(JOINS)]
                    t0 = time.monotonic()
                    time.sleep(args.quiet)
                    t1 = time.monotonic()
                    quiet.append((t0, t1))
                    dt = join(kind, name, eps, tmp)
                    took[kind].append(dt)
                    joined[kind].append((t1, time.monotonic() + 0.5))
                    print(f"[{i + 1}/{total}] {kind}: {dt:.2f} s", flush=True)
                time.sleep(0.5)
                for s in subs:
                    s.undeclare()
        finally:
            sup.stop()
            log.close()
        stats = {r: json.loads((tmp / f"{r}.json").read_text()) for r in ("master", "slave")
                 if (tmp / f"{r}.json").is_file()}
    for role in ("master", "slave"):
        print(f"\n{role} stream, sender-time gaps between consecutive messages (1 ms nominal):")
        base = np.concatenate([streams.gaps(role, a, b) for a, b in quiet])
        print(f"  {'quiet (baseline)':18s} {describe(base)}")
        for kind in JOINS:
            g = np.concatenate([streams.gaps(role, a, b) for a, b in joined[kind]])
            print(f"  {kind:18s} {describe(g)}")
    print("\ntime for the joining peer to finish (process start, connect, answer, exit):")
    for kind in JOINS:
        print(f"  {kind:18s} " + ", ".join(f"{x:.2f}" for x in took[kind]) + " s")
    for role, st in stats.items():
        cpu = st.get("cpu", {})
        print(f"{role}: overruns {st.get('overruns')} of {st.get('cycles')} cycles, cycle start lateness max "
              f"{st.get('cycle_start_lateness_us', {}).get('max', float('nan')) / 1e3:.2f} ms, CPU {cpu.get('cores', float('nan')):.2f} cores"
              + (f", watchdog trips {st.get('watchdog_trips')}" if role == "slave" else ""))


if __name__ == "__main__":
    main()
