"""Per-update compute time of every observer (with the model and the Cartesian maps).

Each observer replays the same recorded 3.5 s trial (quantised encoders,
rigid model) and every update() is timed with perf_counter.  Baseline in the
same run: the model terms every model-based observer needs each sample
(H(q) and H⁻¹, C q̂̇ + g, J(q)), evaluated alone — the floor of the cost.

Run: python bench/bench_observers.py [--model rigid|paper]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from common import machine, percentiles
from device.models.by_name import make_model
from teleop.experiments.observers import KNOBS
from estimation.observers.interface import make_observer
from teleop.experiments.trials import CASES, simulate_trial

TUNED = {"fto": {}, "eso": {"pole": 226.0}, "kalman": {"bandwidth": 27.0}, "ekf": {"bandwidth": 27.0}, "momentum": {"gain": 113.0}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="rigid", choices=["rigid", "paper"])
    ap.add_argument("--repeats", type=int, default=3, help="passes over the trial per observer")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    model = make_model(args.model, for_simulator=True)
    trial = simulate_trial(CASES["quantised"], seed=5, duration=3.5)
    clock = time.perf_counter
    base = []
    for _ in range(args.repeats):
        for k in range(trial.t.size):
            q = trial.q[k]
            c = clock()
            model.H_and_inv(q)
            model.nle(q, q)
            model.kinematics.J(q)
            base.append(clock() - c)
    b = percentiles(base)
    print(f"baseline (model terms only, {args.model}): median {b['p50']:.1f} µs, p99 {b['p99']:.1f} µs")
    for name in KNOBS:
        times = []
        for _ in range(args.repeats):
            obs = make_observer(name, model, trial.dt, **TUNED[name])
            tau_prev = np.zeros(3)
            for k in range(trial.t.size):
                c = clock()
                obs.update(trial.q[k], tau_prev)
                times.append(clock() - c)
                tau_prev = trial.tau[k]
        p = percentiles(times)
        print(f"{name:9s}: median {p['p50']:6.1f} µs  p90 {p['p90']:6.1f}  p99 {p['p99']:6.1f}  "
              f"(median / baseline median = {p['p50'] / b['p50']:.1f})")


if __name__ == "__main__":
    main()
