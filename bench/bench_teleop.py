"""Teleoperation timing in the loopback session (master, slave, operator processes at 1 kHz).

Prints, from the processes' own measurements: master publish → estimate
arrival (round trip) and master publish → reflected force applied (end to
end), p50/p99; the slave's cycle compute (decode, FTO, control, encode;
target p99 ≤ 200 µs) and the master's; deadline misses at 1 kHz and how late
cycles started.  Baseline in the same run: the raw zenoh round trip between
two processes is printed by bench_messaging.py; here the reference is the
1 ms control period itself.

Run: python bench/bench_teleop.py [--visits A B C A]
"""

from __future__ import annotations

import argparse
import io
import tempfile
from pathlib import Path

from common import bare_loop_floor, machine, steal_since

from teleop.transport.timing import machine_times
from teleop.nodes.launcher import find_launch_file
from teleop.nodes.loopback import loopback


def fmt(d: dict | None) -> str:
    if not d or not d.get("n"):
        return "–"
    return f"p50 {d['p50']:7.1f} µs  p99 {d['p99']:7.1f} µs  max {d['max']:8.1f} µs  (n {d['n']})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--visits", nargs="+", default=["A", "B", "C", "A"])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print(f"machine: {machine()}")
    t0 = machine_times()
    floor = bare_loop_floor(10.0)
    print(f"baseline, a bare 1 kHz loop ({floor['scheduling']}, no work, 10 s): overruns {floor['overrun_pct']:.2f} %, "
          f"cycle start lateness p99 {floor['late_p99_us']:.0f} µs, max {floor['late_max_us'] / 1e3:.1f} ms; {steal_since(t0)}")
    t0 = machine_times()
    with tempfile.TemporaryDirectory() as tmp:
        lf = Path(tmp) / "bench.toml"
        src = find_launch_file("loopback").read_text()
        lf.write_text(src.replace('command = ["operator", "--report"', f'command = ["operator", "--visits", {", ".join(repr(v).replace(chr(39), chr(34)) for v in args.visits)}, "--report"'))
        report = loopback(seed=args.seed, launch_file=str(lf), stream=io.StringIO())
    t = report["teleop"]
    procs = report["processes"]
    print(f"session: {len(report['zones'])} identifications, status {report['status']}, {report['wall_time_s']:.1f} s")
    print(f"round trip, master publish -> estimate arrival: {fmt(t['round_trip_master_publish_to_estimate_arrival_us'])}")
    print(f"end to end, master publish -> force applied:    {fmt(t['master_publish_to_reflected_force_applied_us'])}")
    print(f"slave cycle compute (decode, FTO, control, encode): {fmt(t['slave_cycle_compute_us'])}  (target p99 ≤ 200 µs)")
    sl = procs.get("slave", {})
    for mode, d in sl.get("cycle_compute_by_mode_us", {}).items():
        print(f"  in {mode:9s}: {fmt(d)}")
    print(f"  of which decode of a master sample (in the cycle): {fmt(sl.get('master_decode_us'))}")
    print(f"slave publish (zenoh put of state + estimate):       {fmt(sl.get('publish_us'))}")
    print(f"master cycle compute:                              {fmt(t['master_cycle_compute_us'])}")
    for role in ("master", "slave"):
        p = procs.get(role, {})
        cyc, over = p.get("cycles", 0), p.get("overruns", 0)
        print(f"{role}: {over} deadline misses in {cyc} cycles at 1 kHz ({100 * over / max(cyc, 1):.2f} %), "
              f"cycle start lateness {fmt(p.get('cycle_start_lateness_us'))}, scheduling {p.get('scheduling')}")
    print(f"watchdog trips {t['watchdog_trips']}; messages {t['messages']}")
    cpu = t.get("cpu_cores") or {}
    for role in ("master", "slave"):
        c = cpu.get(role)
        if c:
            print(f"{role} CPU: {c['total']:.3f} cores (loop thread {c['loop_thread']:.3f}, Zenoh and others {c['other_threads']:.3f})")
    if "master_plus_slave" in cpu:
        print(f"master + slave CPU: {cpu['master_plus_slave']:.3f} cores")
    for role in ("master", "slave"):
        st = procs.get(role, {}).get("stages_us", {})
        if st.get("n"):
            print(f"{role} stages, p50 / p99 µs: " + ", ".join(f"{k} {v['p50']:.1f} / {v['p99']:.1f}" for k, v in st.items()
                                                             if k != "n"))
    print(f"during the session: {steal_since(t0)}")


if __name__ == "__main__":
    main()
