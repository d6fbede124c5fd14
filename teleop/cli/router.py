"""``palpate router``: a Zenoh router run from Python, for multi-machine sessions.

The command line of :mod:`teleop.nodes.router`.
"""

from __future__ import annotations

import argparse
import logging

from teleop.nodes.router import main
from teleop.transport.session import add_zenoh_arguments, options_from_args


def add_router_arguments(p: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(p, role="router")


def run_router(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return main(options_from_args(args, mode="router"))
