"""Running a control-loop node (master, slave) as an OS process.

The common lifecycle: real-time scheduling before Zenoh creates its threads,
``with zenoh.open(conf) as session``, SIGINT/SIGTERM stop the loop cleanly,
the device is connected for the loop's lifetime (torques zeroed and drives
disabled on the way out, whatever happens), the node's declarations are
undone and its statistics written.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
from typing import Callable

import zenoh

from device.backends.base import Device

from teleop.transport.session import ZenohOptions
from teleop.transport.timing import prepare_realtime_process


def add_loop_arguments(p: argparse.ArgumentParser, role: str) -> None:
    """Options every control-loop process takes (device, rate, duration, statistics, scheduling, logging)."""
    p.add_argument("--device", default="sim",
                   help="sim, can (real drives: give --device-config)" + (" or can-emulated (CAN backend on emulated drives)"
                                                                          if role == "slave" else "") + " (default sim)")
    p.add_argument("--device-config", help="backend configuration file (CAN: docs/can.md)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulation's tissue and noise")
    p.add_argument("--rate", type=float, default=1000.0, help="control rate, Hz (default 1000)")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--stats", help=f"write the {role}'s statistics (JSON) here on exit")
    p.add_argument("--no-realtime", action="store_true", help="do not ask for SCHED_FIFO priority for the control loop")
    p.add_argument("--log-level", default="INFO")


def start_loop_process(args: argparse.Namespace) -> float:
    """Configure logging and validate the common options; returns the control period, s."""
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if not 100.0 <= args.rate <= 5000.0:
        raise ValueError(f"--rate must be within 100-5000 Hz, got {args.rate}")
    return 1.0 / args.rate


def serve(options: ZenohOptions, make_node: Callable[[zenoh.Session], object], device: Device,
          duration: float | None = None, stats_path: str | None = None, realtime: bool = True):
    """Run ``make_node(session)``'s loop until a signal or ``duration``; returns the node.

    The node provides ``declare()``, ``run(duration)``, ``stop()``,
    ``undeclare()``, ``report()`` and a ``stats`` dict.
    """
    scheduling = prepare_realtime_process() if realtime else "default"
    with zenoh.open(options.config()) as session:
        node = make_node(session)
        node.stats["scheduling"] = scheduling
        signal.signal(signal.SIGINT, lambda *_: node.stop())
        signal.signal(signal.SIGTERM, lambda *_: node.stop())
        node.declare()
        try:
            with device:
                node.run(duration)
        finally:
            node.undeclare()
            if stats_path:
                with open(stats_path, "w") as fh:
                    json.dump(node.report(), fh, indent=2)
    return node
