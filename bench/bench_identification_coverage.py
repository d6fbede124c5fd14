"""Coverage of the identification's ±2σ intervals: do they contain the simulator's true k3 and b as often as they say?

Runs ``--trials`` seeded palpations per paper silicone with the experiment's protocol and identification
(``teleop.experiments.paper.run_trial``: zero-phase signals, x0 fitted on the cubic model, Newey–West
standard errors, ``--twin`` twin runs per law that invert the closed-loop bias) on the shipped calibrated
laws, each trial on its own draw of the material.  The truth (the trial's own law) only scores.  Prints, per
material and parameter of the cubic model: the trials that report it (``identifiable``), their mean beside the
law, the spread, the mean standard error, and the share whose ±2σ interval contains the law's value
(nominal 95.4 %).  ``--twin 0`` shows the same without the bias correction.

Run: python bench/bench_identification_coverage.py [--trials 100] [--twin 4] [--rate 500] [--jobs 2] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from common import machine
from tqdm import tqdm

from device.tissue.materials import PAPER_LABELS, PAPER_SILICONES
from teleop.experiments.executor import LOCAL, open_executor
from teleop.experiments.paper import DEFAULT_TWIN_RUNS, TrialSpec, coverage_summary, run_trial


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=100, help="palpations per material (default 100)")
    ap.add_argument("--twin", type=int, default=DEFAULT_TWIN_RUNS, help=f"twin runs per law (default {DEFAULT_TWIN_RUNS}; 0: none)")
    ap.add_argument("--rate", type=float, default=500.0, help="control rate, Hz (default 500, the experiment's)")
    ap.add_argument("--jobs", type=int, default=None, help="processes (default: all cores)")
    ap.add_argument("--seed", type=int, default=31)
    ap.add_argument("--json", help="write every figure here")
    a = ap.parse_args()
    specs = [TrialSpec(m, a.seed * 1_000_000 + mi * 10_000 + i, "train", dt=1.0 / a.rate, twin=a.twin)
             for mi, m in enumerate(PAPER_SILICONES) for i in range(a.trials)]
    t0 = time.perf_counter()
    with open_executor(LOCAL, a.jobs) as ex:
        res = list(tqdm(ex.map(run_trial, specs, chunksize=1), total=len(specs), unit="trial", desc="palpations"))
    wall = time.perf_counter() - t0
    ok = [r for r in res if r["ok"]]
    cov = coverage_summary(ok, list(PAPER_SILICONES))
    print(f"# identification coverage: {len(ok)}/{len(specs)} palpations at {a.rate:g} Hz, {a.twin} twin runs per law, "
          f"{wall:.0f} s; {machine()}")
    for r in res:
        if not r["ok"]:
            print(f"#   failed: {r['material']} seed {r['seed']}: {r['abort_reason']}")
    print("\n| material | parameter | law (mean) | identifiable | mean of those | sd | mean σ | ±2σ coverage |")
    print("|---|---|---|---|---|---|---|---|")
    for m in PAPER_SILICONES:
        c = cov[m]
        for p, unit in (("k_nl", "N/mm³"), ("b_nl", "N·s/mm")):
            e = c[p]
            rows = [r for r in ok if r["material"] == m and r["identifiable"][p]]
            se = np.mean([r["stderr"][p] for r in rows]) / (1e9 if p == "k_nl" else 1e3) if rows else None
            fmt = lambda x: "–" if x is None else f"{x:.4g}"  # noqa: E731
            cv = "–" if e["coverage"] is None else f"{100 * e['coverage']:.1f} %"
            print(f"| {PAPER_LABELS[m]} | {p} ({unit}) | {fmt(c['law'][p])} | {e['identified']}/{c['n']} | {fmt(e['mean'])} | "
                  f"{fmt(e['sd'])} | {fmt(se)} | {cv} |")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"trials": a.trials, "twin": a.twin, "rate_hz": a.rate, "wall_s": wall, "coverage": cov}, fh, indent=1)


if __name__ == "__main__":
    main()
