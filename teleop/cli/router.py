"""``palpate router``: a Zenoh router run from Python, for multi-machine sessions.

The command line of :mod:`teleop.nodes.router`.
"""

from __future__ import annotations

import argparse
import logging

from teleop.nodes.router import main
from teleop.transport.session import add_zenoh_arguments, options_from_args
from teleop.transport.timing import SERVICE_PRIORITY


def add_router_arguments(p: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(p, role="router")
    p.add_argument("--no-realtime", action="store_true",
                   help="run Zenoh's threads under the normal scheduler (by default they ask for SCHED_FIFO priority "
                        f"{SERVICE_PRIORITY}, as in the control processes, where allowed: the router carries the samples "
                        "the slave's watchdog waits for, and at normal priority any ordinary load delays them)")
    p.add_argument("--cpus", type=int, nargs="+", metavar="CPU",
                   help="pin the router (all its threads) to these CPUs, e.g. beside the slave it serves "
                        "(docs/teleoperation.md, \"Scheduling\"); default: wherever the kernel puts it")


def run_router(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return main(options_from_args(args, mode="router"), realtime=not args.no_realtime,
                cpus=None if args.cpus is None else tuple(args.cpus))
