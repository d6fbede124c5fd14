"""``palpate experiment``: the paper's protocol on the simulated Omni.

The command line of :mod:`teleop.experiments.paper`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from device.models.by_name import MODEL_NAMES, PARAMS_HELP
from device.tissue.materials import PAPER_SILICONES, PAPER_TABLE1
from teleop.experiments.executor import EXECUTOR_HELP, LOCAL
from teleop.experiments.paper import DEFAULT_TWIN_RUNS, calibrate_silicones, experiment, format_value


def add_experiment_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trials", type=int, default=32, help="training trials per material; as many test trials (default 32)")
    p.add_argument("--materials", nargs="+", help=f"materials (default: the paper's four: {', '.join(PAPER_SILICONES)})")
    p.add_argument("--out", default="experiment", help="output folder (default ./experiment)")
    p.add_argument("--jobs", type=int, help="local worker processes (default: all cores)")
    p.add_argument("--executor", default=LOCAL, metavar="local|dask://HOST:PORT", help=EXECUTOR_HELP)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--separate-test-sets", action="store_true", help="fresh test trials for each classifier input (the paper's protocol)")
    p.add_argument("--model", default="rigid", choices=list(MODEL_NAMES), help="model of the FTO and controller (default rigid)")
    p.add_argument("--params", metavar="SET|FILE", help=PARAMS_HELP)
    p.add_argument("--rate", type=float, default=500.0, help="control and observer rate, Hz (the paper: 500; the teleoperation slave: 1000)")
    p.add_argument("--twin-runs", type=int, default=DEFAULT_TWIN_RUNS, metavar="B",
                   help=f"twin runs per law that invert the damping's closed-loop bias (default {DEFAULT_TWIN_RUNS}: each trial then "
                        f"costs {2 * DEFAULT_TWIN_RUNS + 1} palpations; 0: no correction, the damping stays biased; docs/identification.md)")
    p.add_argument("--library-out", help="also write the tissue library here; the one shipped for the 1 kHz slave is made by "
                   "'palpate experiment --rate 1000 --twin-runs 0 --library-out classification/data/tissue_library.json' (the library holds the observer's identification, as the live zone worker makes it)")
    p.add_argument("--calibrate", metavar="FILE",
                   help="instead: calibrate the four silicones' laws and write them to FILE (device/data/silicones.json in a checkout)")
    p.add_argument("--quiet", action="store_true")


def run_experiment(args: argparse.Namespace) -> int:
    if args.calibrate:
        doc = calibrate_silicones(args.calibrate, jobs=args.jobs, progress=not args.quiet, executor=args.executor)
        for m, v in doc["materials"].items():
            c = v["calibration"]
            print(f"{m:15s} k3 = {v['law']['k3']:.4g} N/m^3, b = {v['law']['b']:.3g} N.s/m, sd(log k3) = "
                  f"{v['variability']['k3']:.3f}; last iteration k_l {c['k_l_mm_last_iteration']:.4f} N/mm, "
                  f"k_nl {c['k_nl_mm_last_iteration']:.4f} N/mm^3 (Table 1: {PAPER_TABLE1[m]['k_l']}, {PAPER_TABLE1[m]['k_nl']})")
        print(f"written: {args.calibrate}")
        return 0
    doc = experiment(args.out, args.materials, args.trials, args.seed, args.jobs, args.separate_test_sets, args.model,
                     not args.quiet, args.library_out, args.rate, args.params, executor=args.executor, twin=args.twin_runs)
    a = doc["analysis"]
    print(f"{a['n_ok']}/{a['n_trials']} trials completed in {doc['wall_time_s']:.1f} s ({doc['executor']}); report: {Path(args.out) / 'report.md'}")
    print("Table 1 (means, per mm)      " + "  ".join(f"{m}: k_l {format_value(a['table1'][m]['k_l'])} k_nl {format_value(a['table1'][m]['k_nl'])} "
                                                   f"b_nl {format_value(a['table1'][m]['b_nl'])}" for m in doc["materials"]))
    for cname, vals in a["tables345"].items():
        print(f"{cname:14s} % correct: " + "  ".join(f"{m} {format_value(v, 4)}" for m, v in vals.items()))
    if a["aborted"]:
        print(f"{len(a['aborted'])} trial(s) aborted; reasons in the report")
    return 0
