"""Where to pin the control processes: the loopback session unpinned, split over two CPUs, together on one.

Three placements, each a whole `palpate loopback` session (the shipped launch
file, seed 0, zones A B C A), taken in turn so that the machine's drift
spreads over all three, ``--rounds`` times:

- ``none``: the kernel places every thread (the default);
- ``split``: master on CPU 0, slave on CPU 1 (``--cpus 0`` / ``--cpus 1``);
- ``together``: master and slave on CPU 1, everything else free to use both.

The unpinned session is the baseline of the same run.  Printed per session:
the slave's cycle compute (decode, FTO, control, encode; live, µs), the
master's, deadline misses of both loops, the worst late cycle start, watchdog
trips, zones identified, master + slave CPU (cores, from /proc) and the
hypervisor's steal; then the medians per placement and their ratio to the
unpinned one.

Run: python bench/bench_affinity.py [--rounds 2] [--placements none split together]
"""

from __future__ import annotations

import argparse
import io
import os
import statistics
import tempfile
from pathlib import Path

from common import machine, steal_since

from teleop.nodes.launcher import find_launch_file
from teleop.nodes.loopback import loopback
from teleop.transport.timing import machine_times

#: placement -> (master's CPUs, slave's CPUs); None: not pinned
PLACEMENTS = {"none": (None, None), "split": ("0", "1"), "together": ("1", "1")}


def launch_file(tmp: Path, placement: str) -> Path:
    """The shipped loopback launch file with ``--cpus`` added to master and slave as ``placement`` says."""
    text = find_launch_file("loopback").read_text()
    for role, cpus in zip(("master", "slave"), PLACEMENTS[placement]):
        if cpus is None:
            continue
        old = f'"--stats", "{{run_dir}}/{role}.json"]'
        if old not in text:
            raise SystemExit(f"the shipped launch file changed: no {old} in the {role}'s command")
        text = text.replace(old, f'"--stats", "{{run_dir}}/{role}.json", "--cpus", "{cpus}"]')
    path = tmp / f"{placement}.toml"
    path.write_text(text)
    return path


def session(lf: Path, seed: int) -> dict:
    t0 = machine_times()
    report = loopback(seed=seed, launch_file=str(lf), stream=io.StringIO())
    t = report["teleop"]
    procs = report["processes"]
    cpu = t.get("cpu_cores") or {}
    sl, ms = procs.get("slave", {}), procs.get("master", {})
    worst = max([w["late_ms"] for p in (sl, ms) for w in p.get("worst_late_starts") or []] or [0.0])
    return {"slave_p50": (t["slave_cycle_compute_us"] or {}).get("p50"),
            "slave_p99": (t["slave_cycle_compute_us"] or {}).get("p99"),
            "master_p99": (t["master_cycle_compute_us"] or {}).get("p99"),
            "overruns_pct": [100 * p.get("overruns", 0) / max(p.get("cycles", 1), 1) for p in (ms, sl)],
            "worst_late_ms": worst, "trips": t["watchdog_trips"],
            "zones": f"{sum(z['ok'] for z in report['zones'])}/{len(report['zones'])}",
            "cpu": cpu.get("master_plus_slave"), "cpus": (ms.get("cpus"), sl.get("cpus")),
            "steal": steal_since(t0), "trip_context": t.get("watchdog_trip_context") or []}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=2, help="sessions per placement (default 2)")
    ap.add_argument("--placements", nargs="+", default=list(PLACEMENTS), choices=list(PLACEMENTS))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if len(os.sched_getaffinity(0)) < 2 or not {0, 1} <= os.sched_getaffinity(0):
        raise SystemExit("bench_affinity needs CPUs 0 and 1 (run it unpinned on a machine with two or more)")
    print(f"machine: {machine()}")
    got: dict[str, list[dict]] = {p: [] for p in args.placements}
    with tempfile.TemporaryDirectory() as tmp:
        files = {p: launch_file(Path(tmp), p) for p in args.placements}
        for r in range(args.rounds):
            for p in args.placements:
                s = session(files[p], args.seed)
                got[p].append(s)
                print(f"round {r + 1} {p:8s}: slave compute p50 {s['slave_p50']:.0f} / p99 {s['slave_p99']:.0f} µs, "
                      f"master p99 {s['master_p99']:.0f} µs, overruns master {s['overruns_pct'][0]:.2f} % / slave "
                      f"{s['overruns_pct'][1]:.2f} %, worst late start {s['worst_late_ms']:.1f} ms, trips {s['trips']}, "
                      f"zones {s['zones']}, master + slave CPU {s['cpu']:.2f} cores (pinned {s['cpus']}); {s['steal']}",
                      flush=True)
                for c in s["trip_context"]:
                    print(f"    trip: {c['why']}; stalls just before: master {c['master_stalls_ms']} ms, slave "
                          f"{c['slave_stalls_ms']} ms", flush=True)
    base = got.get("none")
    print("\nmedians per placement" + (" (ratio to unpinned)" if base else ""))
    for p, runs in got.items():
        med = {k: statistics.median(s[k] for s in runs) for k in ("slave_p50", "slave_p99", "master_p99", "cpu")}
        ratio = ""
        if base and p != "none":
            b = {k: statistics.median(s[k] for s in base) for k in med}
            ratio = "  (" + ", ".join(f"{k} {med[k] / b[k]:.2f}" for k in med) + ")"
        print(f"  {p:8s}: slave compute p50 {med['slave_p50']:.0f} / p99 {med['slave_p99']:.0f} µs, master p99 "
              f"{med['master_p99']:.0f} µs, master + slave CPU {med['cpu']:.2f} cores, trips "
              f"{sum(s['trips'] for s in runs)}{ratio}")


if __name__ == "__main__":
    main()
