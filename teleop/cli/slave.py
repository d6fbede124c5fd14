"""``palpate slave``: the slave process (robot side, FTO, palpation), docs/teleoperation.md.

The options come from the settings dataclasses (teleop.control.modes.SlaveConfig,
teleop.nodes.slave.SlaveProcess, teleop.nodes.process.LoopOptions), so each
default, unit and range is written once, there.
"""

from __future__ import annotations

import argparse

from teleop.cli.options import add_loop_arguments, add_settings, loop_options, settings_from_args
from teleop.nodes.slave import SlaveConfig, SlaveProcess, main
from teleop.transport.session import add_zenoh_arguments, options_from_args


def add_slave_arguments(p: argparse.ArgumentParser) -> None:
    """``--phantom``, ``--model``, ``--observer``, ``--mapping``, ``--scale``, ``--offset X Y Z``,
    ``--force-limit``, ``--watchdog-ms``, ``--library``, with the Zenoh and loop options."""
    add_zenoh_arguments(p, role="slave")
    add_loop_arguments(p, "slave")
    add_settings(p, SlaveProcess)
    add_settings(p, SlaveConfig)


def run_slave(args: argparse.Namespace) -> int:
    loop = loop_options(args)
    config = SlaveProcess(phantom=args.phantom, slave=settings_from_args(SlaveConfig, args, dt=loop.dt), loop=loop,
                          zenoh=options_from_args(args), session=args.session)
    return main(config)
