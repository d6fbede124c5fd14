"""``palpate operator``: the scripted virtual operator of headless sessions (docs/teleoperation.md)."""

from __future__ import annotations

import argparse
import logging

from teleop.cli.options import add_settings, settings_from_args
from teleop.nodes.operator import OperatorConfig, OperatorProcess, main
from teleop.transport.session import add_zenoh_arguments, options_from_args


def add_operator_arguments(p: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(p, role="operator")
    add_settings(p.add_argument_group("script"), OperatorConfig)
    p.add_argument("--log-level", default="INFO", help="logging level: DEBUG, INFO, WARNING or ERROR (default INFO)")


def run_operator(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return main(OperatorProcess(settings_from_args(OperatorConfig, args), options_from_args(args), args.session))
