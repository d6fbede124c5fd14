"""A virtual operator for headless sessions.

The command line of :mod:`teleop.nodes.operator`.
"""

from __future__ import annotations

import argparse
import logging

from teleop.nodes.operator import main
from teleop.transport.session import add_zenoh_arguments, options_from_args


def add_operator_arguments(p: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(p)
    p.add_argument("--visits", nargs="+", help="zone labels in order (default: the phantom's zones)")
    p.add_argument("--duration", type=float, default=120.0, help="stop visiting new zones after this many seconds")
    p.add_argument("--report", help="write the operator's log (JSON) here")
    p.add_argument("--log-level", default="INFO")


def run_operator(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return main(options_from_args(args), args.session, args.visits, args.duration, args.report)
