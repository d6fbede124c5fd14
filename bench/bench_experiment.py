"""The default experiment protocol: 4 materials × 64 trials (32 train + 32 test), 500 Hz, 10 sub-steps, 2 × 4 twin runs per trial.

Prints the wall time of the whole protocol on all cores (target ≤ 60 s on
this 2-core machine) and, as the baseline in the same run, the single-core
time of 8 trials scaled to the protocol and divided by the core count — the
ideal parallel time; the ratio shows the parallel efficiency.

Run: python bench/bench_experiment.py [--trials 32]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from common import machine
from device.tissue.materials import PAPER_SILICONES
from teleop.experiments.paper import DEFAULT_TWIN_RUNS, TrialSpec, experiment, run_trial


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=32, help="training trials per material (as many test trials)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count())
    args = ap.parse_args()
    print(f"machine: {machine()}")
    c = time.perf_counter()
    for i in range(8):
        run_trial(TrialSpec(PAPER_SILICONES[i % 4], 777 + i, "train", twin=DEFAULT_TWIN_RUNS))
    per_trial = (time.perf_counter() - c) / 8
    n = 4 * 2 * args.trials
    ideal = per_trial * n / args.jobs
    print(f"baseline: one trial (3 s pressing + approach/retract, ~4.2 s simulated, with its {2 * DEFAULT_TWIN_RUNS} twin runs) takes {per_trial * 1e3:.0f} ms on one core; "
          f"{n} trials on {args.jobs} cores ideally {ideal:.1f} s")
    with tempfile.TemporaryDirectory() as out:
        c = time.perf_counter()
        doc = experiment(out, trials=args.trials, jobs=args.jobs, progress=False)
        wall = time.perf_counter() - c
    a = doc["analysis"]
    print(f"protocol: {a['n_ok']}/{a['n_trials']} trials, palpations {doc['wall_time_s']:.1f} s, everything incl. analysis, "
          f"figures and report {wall:.1f} s (ratio to ideal {doc['wall_time_s'] / ideal:.2f})")


if __name__ == "__main__":
    main()
