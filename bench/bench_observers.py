"""Per-update compute time of every observer (with the model and the Cartesian maps).

Each observer replays the same recorded 3.5 s trial (quantised encoders) and
every update() is timed with perf_counter.  Which path each observer runs is
printed beside it: the FTO and ESO run the compiled kernel
(estimation/observers/fto_kernel.py, numba) by default and are timed on the
pure-Python reference path too (``compiled=False``: fto_step with the
model's Python/Pinocchio terms) in the same run; the Kalman filters
(filterpy) and the momentum observer are Python with the model's
Python/Pinocchio terms, not compiled.  Baselines in the same run: the model
terms every model-based observer needs each sample (H(q) and H⁻¹, C q̂̇ + g,
J(q)) evaluated alone by the model's Python methods (the floor of the Python
observers), and one bare call of the compiled kernel on preallocated arrays
(the floor of the compiled FTO: what remains is the Python around it).

Passes alternate between observers so that a slow spell of the machine hits
all of them; run under ``taskset -c 0`` for the slow-machine handicap.

``--compile-time`` instead measures what the first compiled observer costs
a process: in fresh interpreters, with an empty NUMBA_CACHE_DIR (cold:
compiling) and then with the cache it left (warm: loading).

Run: python bench/bench_observers.py [--model rigid|paper] [--repeats 3] [--compile-time]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from common import machine, percentiles

from device.models.by_name import make_model
from estimation.observers.interface import make_observer
from teleop.experiments.trials import CASES, simulate_trial

#: (label, observer name, extra parameters); each observer otherwise runs with its defaults (the tuned values)
RUNS = (("fto (compiled)", "fto", {}), ("fto (reference Python)", "fto", {"compiled": False}),
        ("eso (compiled)", "eso", {}), ("eso (reference Python)", "eso", {"compiled": False}),
        ("kalman (filterpy)", "kalman", {}), ("ekf (filterpy)", "ekf", {}), ("momentum (Python)", "momentum", {}))

_FIRST_OBSERVER = """
import time
t0 = time.perf_counter()
from device.models.by_name import make_model
from estimation.observers.fto import FiniteTimeObserver
model = make_model("{model}", for_simulator=True)
t1 = time.perf_counter()
import numba
t2 = time.perf_counter()
obs = FiniteTimeObserver(model, 1e-3)     # imports the kernel (compile or cache load) and warms it up
t3 = time.perf_counter()
assert obs.compiled
print(t1 - t0, t2 - t1, t3 - t2)
"""


def compile_time(model: str, runs: int = 3) -> None:
    """Cold (empty cache) and warm (cache present) cost of the first compiled FTO in a fresh process."""
    for i in range(runs):
        with tempfile.TemporaryDirectory(prefix="palpate-numba-") as cache:
            env = dict(os.environ, NUMBA_CACHE_DIR=cache)
            for label in ("cold", "warm"):
                r = subprocess.run([sys.executable, "-c", _FIRST_OBSERVER.format(model=model)], env=env,
                                   capture_output=True, text=True, check=True)
                imports, numba_import, first = (float(x) for x in r.stdout.split())
                print(f"run {i + 1} {label}: first FiniteTimeObserver {first:6.2f} s "
                      f"(numba import {numba_import:.2f} s before it; model and project imports {imports:.2f} s)")


def time_terms(model, trial, repeats: int) -> tuple[dict, dict]:
    """Percentiles of the model terms alone by the model's Python methods, and of one bare kernel call.

    The second is :func:`fto_kernel.fto_update` on preallocated arrays (model terms, eqs 8–11, 13–14 and the
    call's dispatch): the floor of the compiled update, whose remainder is the Python around the call.
    """
    from estimation.observers import fto_kernel as K
    from estimation.observers.fto import FTOGains
    from estimation.observers.interface import DIVERGENCE_VELOCITY, DLS_DAMPING, SINGULARITY_THRESHOLD

    clock = time.perf_counter
    python, kernel = [], []
    cfg = K.make_config(model, FTOGains(), trial.dt, 1, SINGULARITY_THRESHOLD, DLS_DAMPING, DIVERGENCE_VELOCITY)
    prev, out, tau = np.zeros((6, 3)), np.zeros((6, 3)), np.zeros(3)
    for _ in range(repeats):
        for k in range(trial.t.size):
            q = trial.q[k]
            c = clock()
            model.H_and_inv(q)
            model.nle(q, q)
            model.kinematics.J(q)
            python.append(clock() - c)
            if cfg is not None:
                prev[0] = q
                c = clock()
                K.fto_update(q, tau, prev, cfg, out)
                kernel.append(clock() - c)
    return percentiles(python), (percentiles(kernel) if kernel else {})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="rigid", choices=["rigid", "paper"])
    ap.add_argument("--repeats", type=int, default=3, help="passes over the trial per observer")
    ap.add_argument("--compile-time", action="store_true", help="measure the kernel's cold compile and warm load")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    if args.compile_time:
        compile_time(args.model)
        return
    import warnings

    warnings.simplefilter("ignore", RuntimeWarning)   # the paper model's not-positive-definite warning
    model = make_model(args.model, for_simulator=True)
    trial = simulate_trial(CASES["quantised"], seed=5, duration=3.5)
    clock = time.perf_counter
    b, bc = time_terms(model, trial, args.repeats)
    print(f"baseline, model terms only ({args.model}; H, H⁻¹, C q̂̇ + g, J), Python/Pinocchio: "
          f"median {b['p50']:.2f} µs, p99 {b['p99']:.2f} µs")
    if bc:
        print(f"baseline, one bare fto_update kernel call (terms, eqs 8–11, 13–14, dispatch): "
              f"median {bc['p50']:.2f} µs, p99 {bc['p99']:.2f} µs")
    times: dict[str, list] = {label: [] for label, _, _ in RUNS}
    compiled: dict[str, bool] = {}
    for _ in range(args.repeats):
        for label, name, extra in RUNS:
            obs = make_observer(name, model, trial.dt, **extra)
            compiled[label] = bool(getattr(obs, "compiled", False))
            tau_prev = np.zeros(3)
            ts = times[label]
            for k in range(trial.t.size):
                c = clock()
                obs.update(trial.q[k], tau_prev)
                ts.append(clock() - c)
                tau_prev = trial.tau[k]
    for label, name, _ in RUNS:
        p = percentiles(times[label])
        print(f"{label:24s} compiled={compiled[label]!s:5s} median {p['p50']:6.2f} µs  p90 {p['p90']:6.2f}  "
              f"p99 {p['p99']:6.2f}  (median / Python baseline median = {p['p50'] / b['p50']:.2f})")
    for name in ("fto", "eso"):
        fast = percentiles(times[f"{name} (compiled)"])
        slow = percentiles(times[f"{name} (reference Python)"])
        print(f"{name}: reference / compiled = {slow['p50'] / fast['p50']:.1f}× (median), "
              f"{slow['p99'] / fast['p99']:.1f}× (p99)")


if __name__ == "__main__":
    main()
