"""Memory of a long loopback session: the resident size of each process over time and its growth per hour.

Runs launch/loopback.toml (master, slave, operator; the slave's zone
worker) with the operator visiting the zones again and again
(``operator --repeat``) for ``--minutes``, samples each process's resident
set size (VmRSS, /proc/<pid>/status) and CPU time every ``--interval``
seconds, prints a table over time and, per process, the least-squares
growth per hour over the second half of the run (after warm-up), and
writes every sample to a CSV (and optionally a PNG).  A session must run
for hours with at most ``BUDGET_MB_PER_H`` of growth per process.

``--tracemalloc DIR``: every process also dumps tracemalloc snapshots to
DIR (bench/memtrace/sitecustomize.py; slows the processes down a lot), and
the end of the run prints what grew most between the first snapshot after
warm-up and the last, per process (also: ``--compare DIR`` on an old run).

Run: python bench/bench_memory.py [--minutes 10] [--interval 5] [--csv memory.csv] [--png memory.png]
     [--cpus 0] [--tracemalloc DIR]
"""

from __future__ import annotations

import argparse
import csv
import glob
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from common import machine

from teleop.nodes.launcher import Supervisor, load_launch_file

ROLES = ("master", "slave", "operator", "zone_worker")
#: MB/h: the most a process may grow in an hours-long session
BUDGET_MB_PER_H = 5.0
HERE = Path(__file__).resolve().parent


def rss_kB(pid: int) -> int | None:
    """VmRSS of ``pid`` in kB, None when it has gone."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def cpu_seconds(pid: int) -> float | None:
    """utime + stime of ``pid`` (every thread), s."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def zone_worker_of(slave_pid: int) -> int | None:
    """The slave's zone worker: its child started by multiprocessing's spawn."""
    try:
        kids = Path(f"/proc/{slave_pid}/task/{slave_pid}/children").read_text().split()
    except OSError:
        return None
    for k in kids:
        try:
            if b"spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes():
                return int(k)
        except OSError:
            continue
    return None


class CountingLog:
    """The session's output to a file; counts the operator's identifications and the slave's safe-holds."""

    def __init__(self, path: Path):
        self.fh = open(path, "w")
        self.visits = 0
        self.failed = 0
        self.safe_holds = 0

    def write(self, line: str) -> None:
        if "palpate.operator" in line and " zone " in line:
            self.visits += 1
            self.failed += "identification failed" in line
        if "-> SAFE_HOLD" in line:
            self.safe_holds += 1
        self.fh.write(line)

    def flush(self) -> None:
        self.fh.flush()


def slope_per_hour(t_s: np.ndarray, rss_MB: np.ndarray) -> tuple[float, float]:
    """Least-squares slope of RSS against time and its standard error, MB/h."""
    t_h = t_s / 3600.0
    A = np.vstack([t_h, np.ones_like(t_h)]).T
    coef, *_ = np.linalg.lstsq(A, rss_MB, rcond=None)
    n = t_h.size
    if n <= 2:
        return float(coef[0]), float("nan")
    sigma2 = float(np.sum((rss_MB - A @ coef) ** 2)) / (n - 2)
    se = np.sqrt(sigma2 / np.sum((t_h - t_h.mean()) ** 2))
    return float(coef[0]), float(se)


def compare_snapshots(folder: str, top: int = 12, warmup_index: int = 1) -> None:
    """Per process: the allocation sites that grew most between an early snapshot and the last one."""
    import tracemalloc

    files = sorted(glob.glob(os.path.join(folder, "*.snap")))
    by_proc: dict[str, list[str]] = {}
    for f in files:
        role, pid, _ = Path(f).stem.rsplit("-", 2)
        by_proc.setdefault(f"{role}-{pid}", []).append(f)
    for proc, snaps in sorted(by_proc.items()):
        if len(snaps) < 2:
            print(f"\n{proc}: only {len(snaps)} snapshot(s)")
            continue
        first = snaps[min(warmup_index, len(snaps) - 2)]
        a, b = tracemalloc.Snapshot.load(first), tracemalloc.Snapshot.load(snaps[-1])
        filt = [tracemalloc.Filter(False, tracemalloc.__file__), tracemalloc.Filter(False, "<frozen importlib._bootstrap*>")]
        a, b = a.filter_traces(filt), b.filter_traces(filt)
        total = sum(s.size for s in b.statistics("filename")) - sum(s.size for s in a.statistics("filename"))
        print(f"\n{proc}: traced Python memory {total / 1e6:+.3f} MB from {Path(first).name} to {Path(snaps[-1]).name}")
        for st in b.compare_to(a, "lineno")[:top]:
            if st.size_diff <= 0:
                continue
            fr = st.traceback[0]
            print(f"  {st.size_diff / 1e3:+10.1f} kB {st.count_diff:+8d} blocks  {fr.filename}:{fr.lineno}")
        print("  largest growth by traceback (innermost last):")
        for st in b.compare_to(a, "traceback")[:3]:
            if st.size_diff <= 0:
                continue
            print(f"  {st.size_diff / 1e3:+10.1f} kB:")
            for fr in list(st.traceback)[-6:]:
                print(f"      {fr.filename}:{fr.lineno}")


def report_sizes(run_dir: Path) -> None:
    """What the processes hold per identification, as their statistics files show it (JSON bytes)."""
    import json

    op_path, sl_path = run_dir / "operator.json", run_dir / "slave.json"
    if op_path.is_file():
        visits = json.loads(op_path.read_text()).get("visits", [])
        full = [(i, len(json.dumps(v["reply"]))) for i, v in enumerate(visits)
                if v["reply"].get("ok") and not v["reply"]["zone"].get("compacted")]
        if full:
            (i0, b0), (i1, b1) = full[0], full[-1]
            print(f"operator log: {len(visits)} visits, {len(op_path.read_bytes()) / 1e3:.0f} kB; an identification reply "
                  f"is {b0 / 1e3:.1f} kB at visit {i0 + 1} and {b1 / 1e3:.1f} kB at visit {i1 + 1}")
    if sl_path.is_file():
        zones = json.loads(sl_path.read_text()).get("zones", [])
        if zones:
            sizes = [len(json.dumps(z)) for z in zones]
            print(f"slave: {len(zones)} zone entries held, {sum(sizes) / 1e3:.0f} kB as JSON; entry 1 {sizes[0] / 1e3:.1f} kB, "
                  f"entry {len(zones)} {sizes[-1] / 1e3:.1f} kB")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="length of the session (default 10)")
    ap.add_argument("--interval", type=float, default=5.0, help="seconds between samples (default 5)")
    ap.add_argument("--print-every", type=float, default=30.0, help="seconds between table rows (default 30)")
    ap.add_argument("--warmup", type=float, default=240.0,
                    help="seconds the fit always leaves out, besides the first half (default 240: the 200 000-sample "
                         "timing reservoirs, teleop.transport.timing.Samples, fill in the first 200 s of 1 kHz cycles)")
    ap.add_argument("--visits", nargs="+", default=["A", "B", "C"], help="zones visited in turn (default A B C)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--csv", default="memory.csv", help="every sample (default memory.csv)")
    ap.add_argument("--png", help="also plot RSS over time to this PNG")
    ap.add_argument("--log", help="the session's output (default: a temporary file, path printed)")
    ap.add_argument("--cpus", help="run the session under taskset -c CPUS (a handicap, e.g. 0)")
    ap.add_argument("--tracemalloc", metavar="DIR", help="also dump tracemalloc snapshots of every process to DIR")
    ap.add_argument("--tracemalloc-period", type=float, default=60.0, help="seconds between snapshots (default 60)")
    ap.add_argument("--trace-roles", default="master,slave,operator,zone_worker",
                    help="the processes traced (comma-separated; tracing slows a 1 kHz loop down: trace one at a time)")
    ap.add_argument("--trace-frames", type=int, default=1, help="frames per traced allocation (default 1)")
    ap.add_argument("--compare", metavar="DIR", help="only compare the tracemalloc snapshots of an earlier run")
    args = ap.parse_args()
    if args.compare:
        compare_snapshots(args.compare)
        return 0

    duration = 60.0 * args.minutes
    print(f"machine: {machine()}")
    if args.tracemalloc:
        Path(args.tracemalloc).mkdir(parents=True, exist_ok=True)
        os.environ["PALPATE_TRACEMALLOC"] = str(Path(args.tracemalloc).resolve())
        os.environ["PALPATE_TRACEMALLOC_PERIOD"] = str(args.tracemalloc_period)
        os.environ["PALPATE_TRACEMALLOC_ROLES"] = args.trace_roles
        os.environ["PALPATE_TRACEMALLOC_FRAMES"] = str(args.trace_frames)
        os.environ["PYTHONPATH"] = os.pathsep.join([str(HERE / "memtrace"), *filter(None, [os.environ.get("PYTHONPATH")])])
        print(f"tracemalloc snapshots of {args.trace_roles} every {args.tracemalloc_period:g} s in {args.tracemalloc} "
              "(traced processes slowed down)")
    lf = load_launch_file("loopback")
    tmp = tempfile.TemporaryDirectory(prefix="palpate-memory-")
    log_path = Path(args.log) if args.log else Path(tmp.name) / "session.log"
    log = CountingLog(log_path)
    extra = {"operator": ["--repeat", "--visits", *args.visits, "--duration", f"{duration:g}"]}
    sup = Supervisor(lf, seed=args.seed, run_dir=tmp.name, extra=extra, stream=log)
    if args.cpus:
        cmds = sup.commands()
        sup.commands = lambda: {r: ["taskset", "-c", args.cpus, *c] for r, c in cmds.items()}
    print(f"session {sup.session!r}: {args.minutes:g} min, operator visiting {' '.join(args.visits)} in turn; "
          f"RSS every {args.interval:g} s; output in {log_path}")

    samples: list[dict] = []
    done = threading.Event()
    header = f"{'t s':>7s} " + " ".join(f"{r + ' MB':>15s}" for r in ROLES) + f" {'visits':>7s} {'safe-holds':>10s}"

    def sampler():
        t0 = time.monotonic()
        pids = {r: sup.procs[r].pid for r in ("master", "slave", "operator")}
        last_cpu: dict[str, tuple[float, float]] = {}
        next_print = 0.0
        print(header)
        while not done.is_set():
            now = time.monotonic() - t0
            if "zone_worker" not in pids:
                zw = zone_worker_of(pids["slave"])
                if zw is not None:
                    pids["zone_worker"] = zw
            row = {"t_s": now, "visits": log.visits, "failed": log.failed, "safe_holds": log.safe_holds}
            for r in ROLES:
                pid = pids.get(r)
                kb = rss_kB(pid) if pid else None
                cpu = cpu_seconds(pid) if pid else None
                row[f"{r}_rss_kB"] = kb
                if cpu is not None and r in last_cpu:
                    t_prev, c_prev = last_cpu[r]
                    row[f"{r}_cpu_cores"] = (cpu - c_prev) / max(now - t_prev, 1e-9)
                else:
                    row[f"{r}_cpu_cores"] = None
                if cpu is not None:
                    last_cpu[r] = (now, cpu)
            samples.append(row)
            if now >= next_print:
                next_print += args.print_every
                mb = [row[f"{r}_rss_kB"] for r in ROLES]
                cells = " ".join(f"{'–' if v is None else format(v / 1e3, '.2f'):>15s}" for v in mb)
                print(f"{now:7.0f} {cells} {log.visits:7d} {log.safe_holds:10d}", flush=True)
            done.wait(args.interval)

    sup.start()
    th = threading.Thread(target=sampler, daemon=True)
    th.start()
    try:
        status = sup.wait(timeout=duration + 120.0)
    finally:
        done.set()
        th.join(timeout=args.interval + 1)
        log.fh.close()
    print(f"session ended with status {status}: {log.visits} identifications ({log.failed} failed), "
          f"{log.safe_holds} safe-holds")

    with open(args.csv, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(samples[0]))
        w.writeheader()
        w.writerows(samples)
    print(f"samples written to {args.csv}")

    t = np.array([s["t_s"] for s in samples])
    t_fit = max(args.warmup, t[-1] / 2) if len(t) else 0.0
    print(f"\ngrowth per process, least-squares slope over t >= {t_fit:.0f} s (budget {BUDGET_MB_PER_H:g} MB/h):")
    print(f"{'process':12s} {'RSS start MB':>12s} {'RSS end MB':>11s} {'slope MB/h':>11s} {'± s.e.':>7s} "
          f"{'fit window kB':>13s} {'CPU cores':>9s}  verdict")
    worst = 0.0
    for r in ROLES:
        v = np.array([np.nan if s[f"{r}_rss_kB"] is None else s[f"{r}_rss_kB"] / 1e3 for s in samples])
        c = np.array([np.nan if s[f"{r}_cpu_cores"] is None else s[f"{r}_cpu_cores"] for s in samples])
        ok = np.isfinite(v) & (t >= t_fit)
        if ok.sum() < 3:
            print(f"{r:12s} not enough samples")
            continue
        slope, se = slope_per_hour(t[ok], v[ok])
        worst = max(worst, slope)
        first = v[np.isfinite(v)][0]
        cpu = np.nanmean(c[np.isfinite(c) & (t >= t_fit)])
        verdict = "ok" if slope <= BUDGET_MB_PER_H else "GROWS"
        print(f"{r:12s} {first:12.2f} {v[ok][-1]:11.2f} {slope:11.2f} {se:7.2f} {1e3 * (v[ok][-1] - v[ok][0]):+13.0f} "
              f"{cpu:9.3f}  {verdict}")
    report_sizes(Path(tmp.name))
    if args.png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 4.5))
        for r in ROLES:
            v = [np.nan if s[f"{r}_rss_kB"] is None else s[f"{r}_rss_kB"] / 1e3 for s in samples]
            ax.plot(t / 60.0, v, label=r)
        ax.axvline(t_fit / 60.0, color="0.6", ls=":", lw=1)
        ax.set_xlabel("time, min")
        ax.set_ylabel("resident set size, MB")
        ax.set_title(f"loopback session memory ({log.visits} identifications)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.png, dpi=100)
        print(f"plot written to {args.png}")
    if args.tracemalloc:
        compare_snapshots(args.tracemalloc)
    tmp.cleanup()
    return 0 if status == 0 and worst <= BUDGET_MB_PER_H else 1


if __name__ == "__main__":
    sys.exit(main())
