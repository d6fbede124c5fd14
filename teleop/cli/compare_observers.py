"""``palpate compare-observers``: the FTO against its baselines, on the same recorded trials.

The command line of :mod:`teleop.experiments.observers`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from device.models.by_name import MODEL_NAMES, PARAMS_HELP
from teleop.experiments.executor import EXECUTOR_HELP, LOCAL
from teleop.experiments.observers import compare, markdown_table
from teleop.experiments.trials import CASES


def add_compare_observers_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="compare-observers", help="output folder (default ./compare-observers)")
    p.add_argument("--trials", type=int, default=3, help="scored trials per case (default 3)")
    p.add_argument("--tuning-trials", type=int, default=2, help="trials used to tune every observer (default 2)")
    p.add_argument("--cases", nargs="+", choices=list(CASES), help="subset of cases (default: all)")
    p.add_argument("--model", default="rigid", choices=list(MODEL_NAMES), help="model the observers use (default rigid)")
    p.add_argument("--params", metavar="SET|FILE", help=PARAMS_HELP)
    p.add_argument("--duration", type=float, default=3.5, help="trial length, s (default 3.5)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=None, help="local worker processes (default: 2)")
    p.add_argument("--executor", default=LOCAL, metavar="local|dask://HOST:PORT", help=EXECUTOR_HELP)
    p.add_argument("--quiet", action="store_true")


def run_compare_observers(args: argparse.Namespace) -> int:
    if args.trials < 1 or args.tuning_trials < 1:
        raise ValueError("--trials and --tuning-trials must be at least 1")
    doc = compare(
        args.out, args.trials, args.tuning_trials, args.cases, args.model, args.duration, args.seed, args.jobs, not args.quiet,
        params=args.params, executor=args.executor,
    )
    print(markdown_table(doc))
    print(f"written: {Path(args.out) / 'compare_observers.json'}, .md and PNG figures")
    return 0
