"""Stalls of a bare real-time loop on this machine: how often, how long, under which load, on one CPU or both.

Two child processes, each a 1 kHz loop at the control loops' real-time
priority (``teleop.transport.timing``: ``RateLoop``, ``realtime_thread``)
that does nothing but sleep to its deadline, pinned to two different CPUs
(0 and 1; or both on ``--same-cpu``).  Each records every cycle that
started more than ``STALL_MS`` late, with its time.  Meanwhile this process
runs, in turn, windows of ``--window`` s of:

* ``quiet``: nothing;
* ``files``: an ordinary program writing a tree of 600 files (9 MB) and
  deleting it, again and again;
* ``starts``: ordinary processes starting and exiting (a Python
  interpreter importing numpy and zenoh, again and again) — what a peer
  joining a session does.

Printed per kind of window: the late starts of 5 ms and more, and of the
watchdog's default timeout (14 ms) and more, per minute, and the longest.
Then whether the two CPUs stall together: of the long stalls on one
loop, the share during which the other loop also started ≥ 5 ms late
(±5 ms).  A control process stalled that long while its peer runs is what
trips the watchdog on a live master; a stall of both together is not (the
slave's confirmation sees its own lateness and waits for the sample).

Run: python bench/bench_stalls.py [--minutes 3] [--window 20] [--same-cpu]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import machine, steal_since

from teleop.nodes.slave import SlaveConfig
from teleop.transport.timing import RateLoop, machine_times, realtime_thread

#: a cycle starting this late (ms) is recorded as a stall
STALL_MS = 2.0
KINDS = ("quiet", "files", "starts")
#: the "files" load: an ordinary program writing a tree of 600 files (9 MB, a checkout's worth) and deleting it
FILES = r"""
import os, shutil, sys
root = sys.argv[1]
for d in range(20):
    os.makedirs(os.path.join(root, str(d)))
    for f in range(30):
        with open(os.path.join(root, str(d), f"{f}.bin"), "wb") as fh:
            fh.write(os.urandom(16384))
shutil.rmtree(root)
"""
#: the watchdog's default timeout, ms: a stall this long of one side trips it
WATCHDOG_MS = SlaveConfig().watchdog_timeout * 1e3


def loop(cpu: int, seconds: float) -> None:
    """A child: the bare loop on ``cpu`` for ``seconds``; prints [(t, late_ms), ...] of its stalls (JSON)."""
    try:
        os.sched_setaffinity(0, {cpu})
    except (AttributeError, OSError):
        pass
    got = realtime_thread()
    rate = RateLoop(1e-3)
    stalls = []
    t_end = time.monotonic() + seconds
    while True:
        deadline = rate.t0 + (rate.k + 1) * rate.dt     # the deadline of the cycle wait() starts
        start = rate.wait()
        late = start - deadline
        if late * 1e3 >= STALL_MS:
            stalls.append((start, late * 1e3))
        if start >= t_end:
            break
    print(json.dumps({"scheduling": got, "cycles": rate.k, "stalls": stalls}), flush=True)


def load(kind: str, until: float, scratch: Path) -> int:
    """Run the load of one window until ``until`` (monotonic s); returns how many times it ran."""
    n = 0
    while time.monotonic() < until:
        if kind == "quiet":
            time.sleep(min(0.2, max(0.0, until - time.monotonic())))
            continue
        if kind == "files":
            subprocess.run([sys.executable, "-c", FILES, str(scratch / f"tree{n}")], capture_output=True, check=False)
        else:
            subprocess.run([sys.executable, "-c", "import numpy, zenoh"], capture_output=True, check=False)
        n += 1
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=3.0, help="length of the run (default 3)")
    ap.add_argument("--window", type=float, default=20.0, help="seconds per load window (default 20)")
    ap.add_argument("--same-cpu", action="store_true", help="both loops on CPU 0")
    ap.add_argument("--loop", nargs=2, metavar=("CPU", "SECONDS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.loop:
        loop(int(args.loop[0]), float(args.loop[1]))
        return
    print(f"machine: {machine()}")
    seconds = args.minutes * 60.0
    cpus = (0, 0) if args.same_cpu or (os.cpu_count() or 1) < 2 else (0, 1)
    t0, m0 = time.monotonic(), machine_times()
    children = [subprocess.Popen([sys.executable, __file__, "--loop", str(c), f"{seconds + 1.0:g}"], stdout=subprocess.PIPE,
                                 text=True) for c in cpus]
    windows = []          # (kind, t_start, t_end)
    with tempfile.TemporaryDirectory() as tmp:
        k = 0
        while time.monotonic() < t0 + seconds:
            kind = KINDS[k % len(KINDS)]
            start = time.monotonic()
            end = min(start + args.window, t0 + seconds)
            runs = load(kind, end, Path(tmp))
            windows.append((kind, start, time.monotonic()))
            print(f"  window {k + 1}: {kind:6s} {windows[-1][2] - start:5.1f} s, load ran {runs} times", flush=True)
            k += 1
    results = []
    for c, p in zip(cpus, children):
        text, _ = p.communicate(timeout=seconds + 60)
        r = json.loads(text.strip().splitlines()[-1])
        results.append(r)
        print(f"loop on CPU {c}: {r['scheduling']}, {r['cycles']} cycles, {len(r['stalls'])} starts ≥ {STALL_MS:g} ms late")
    print(f"{steal_since(m0)}")
    w = f"≥{WATCHDOG_MS:g} ms/min"
    print(f"{'window':8s} {'minutes':>7s}  " + "  ".join(f"CPU {c}: ≥5 ms/min  {w}  max ms" for c in cpus))
    for kind in KINDS:
        spans = [(a, b) for kd, a, b in windows if kd == kind]
        minutes = sum(b - a for a, b in spans) / 60.0
        if minutes <= 0:
            continue
        cols = []
        for r in results:
            inside = [late for t, late in r["stalls"] if any(a <= t < b for a, b in spans)]
            cols.append(f"{sum(x >= 5 for x in inside) / minutes:17.1f} {sum(x >= WATCHDOG_MS for x in inside) / minutes:11.1f} "
                        f"{max(inside, default=0.0):7.1f}")
        print(f"{kind:8s} {minutes:7.2f}  " + "  ".join(cols))
    if len(results) == 2:
        for i, j in ((0, 1), (1, 0)):
            long_ = [(t, late) for t, late in results[i]["stalls"] if late >= WATCHDOG_MS]
            other = results[j]["stalls"]
            # the other loop also stalled: it woke ≥ 5 ms late within ±5 ms of this stall's end
            both = sum(any(abs(t - u) <= 5e-3 and late_o >= 5 for u, late_o in other) for t, _ in long_)
            print(f"≥ {WATCHDOG_MS:g} ms stalls of the loop on CPU {cpus[i]}: {len(long_)}, of which the other loop "
                  f"stalled too: {both}")


if __name__ == "__main__":
    main()
