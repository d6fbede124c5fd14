"""``palpate router``: a Zenoh router run from Python, for multi-machine sessions.

The command line of :mod:`teleop.nodes.router`.
"""

from __future__ import annotations

import argparse

from teleop.nodes.router import main
from teleop.transport.session import ZenohOptions, add_zenoh_arguments


def add_router_arguments(p: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(p)


def run_router(args: argparse.Namespace) -> int:
    options = ZenohOptions("router", tuple(args.listen), tuple(args.connect), args.multicast_scouting, args.zenoh_config)
    return main(options)
