"""``palpate master``: the master process (haptic device side), docs/teleoperation.md."""

from __future__ import annotations

import argparse

from teleop.cli.options import add_loop_arguments, add_settings, loop_options, settings_from_args
from teleop.nodes.master import MasterConfig, MasterProcess, main
from teleop.transport.session import add_zenoh_arguments, options_from_args


def add_master_arguments(p: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(p, role="master")
    add_loop_arguments(p, "master")
    add_settings(p.add_argument_group("force reflection"), MasterConfig)


def run_master(args: argparse.Namespace) -> int:
    loop = loop_options(args)
    master = settings_from_args(MasterConfig, args, dt=loop.dt)
    return main(MasterProcess(master=master, loop=loop, zenoh=options_from_args(args), session=args.session))
