"""The ``palpate`` command line.

Each sub-command lives in the module that owns its work, as a pair
``add_<name>_arguments(parser)`` / ``run_<name>(args) -> int``; this file
only lists them and imports a module when its command runs, so ``palpate
--help`` stays fast.  Bad input ends with a one-line error on stderr naming
the problem and exit status 2, never a traceback; ``--debug`` shows the
traceback.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys

from device.errors import PalpateError
from teleop.nodes.supervised import SUPERVISOR_ENV, follow_supervisor

#: command -> (module, function stem, one-line help)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "loopback": ("teleop.cli.loopback", "loopback", "the main job: a headless master-slave palpation session over Zenoh"),
    "launch": ("teleop.cli.launch", "launch", "start and supervise the processes of a launch file (TOML)"),
    "master": ("teleop.cli.master", "master", "run the master process (haptic device side)"),
    "slave": ("teleop.cli.slave", "slave", "run the slave process (robot side, FTO, palpation)"),
    "operator": ("teleop.cli.operator", "operator", "run the scripted virtual operator"),
    "router": ("teleop.cli.router", "router", "run a Zenoh router for multi-machine sessions"),
    "link": ("teleop.cli.link", "link", "a link impairment proxy between two endpoints: delay, jitter, loss, rate"),
    "query": ("teleop.cli.query", "query", "ask a live session to identify the current zone or to list zones"),
    "sim-demo": ("teleop.experiments.demo", "sim_demo", "the simulated Omni presses a tissue zone; prints what happened"),
    "devices": ("teleop.cli.devices", "devices", "list the devices each backend sees (sim, CAN interfaces, Touch)"),
    "calibrate": ("teleop.cli.calibrate", "calibrate", "identify the robot model's parameters (pi) in free motion"),
    "observe": ("teleop.cli.observe", "observe", "re-run an observer offline on a CSV or recording"),
    "compare-observers": ("teleop.cli.compare_observers", "compare_observers", "FTO vs ESO, Kalman and momentum observers"),
    "experiment": ("teleop.cli.experiment", "experiment", "the paper's protocol in simulation: Tables 1-5, figures, report"),
    "identify": ("teleop.cli.classification", "identify", "fit linear and cubic tissue models to a displacement/force CSV"),
    "train": ("teleop.cli.classification", "train", "build a tissue library from labelled parameter estimates"),
    "classify": ("teleop.cli.classification", "classify", "classify parameter estimates with a tissue library"),
    "phantoms": ("teleop.cli.classification", "phantoms", "identify and classify the 190 measured phantom curves"),
    "view": ("teleop.cli.view", "view", "live 3-D meshcat view of a session"),
    "foxglove": ("teleop.cli.foxglove", "foxglove", "serve a live session or a recording to Foxglove (WebSocket)"),
    "ros2-bridge": ("teleop.cli.ros2", "ros2_bridge", "a live session as ROS 2 topics and an identify service (rmw_zenoh)"),
    "record": ("teleop.cli.record", "record", "record every session topic to an MCAP file"),
    "replay": ("teleop.cli.record", "replay", "republish an MCAP recording over Zenoh"),
    "export": ("teleop.cli.record", "export", "add the decoded channels Foxglove plots to an existing recording"),
    "recover": ("teleop.cli.record", "recover", "complete the .part of a recorder that was killed (keeps every intact chunk)"),
    "plot": ("teleop.cli.plot", "plot", "PNG figures of a recording"),
    "keys": ("teleop.cli.keys", "keys", "make a session's certificate authority and role certificates (mutual TLS)"),
}


def _available() -> dict[str, tuple[str, str, str]]:
    """Commands whose module is present (an install may lack optional parts)."""
    found = {}
    for name, (module, stem, text) in COMMANDS.items():
        if importlib.util.find_spec(module) is not None:
            found[name] = (module, stem, text)
    return found


def build_parser(load: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; only the command ``load`` has its options filled in."""
    parser = argparse.ArgumentParser(
        prog="palpate",
        description="Force-sensorless robot-assisted palpation: teleoperation over Zenoh, a finite-time "
        "force observer, tissue identification and classification. Run 'palpate COMMAND --help' for details.",
    )
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, stem, text) in _available().items():
        p = sub.add_parser(name, help=text, description=text)
        if name == load:
            getattr(importlib.import_module(module), f"add_{stem}_arguments")(p)
        else:
            p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(load=command if command in COMMANDS else None)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    # started by `palpate launch`: end when the supervisor dies
    if SUPERVISOR_ENV in os.environ and follow_supervisor() == "supervisor gone":
        print(f"palpate {args.command}: the launch supervisor has gone; not starting", file=sys.stderr)
        return 143
    module, stem, _ = COMMANDS[args.command]
    run = getattr(importlib.import_module(module), f"run_{stem}")
    try:
        return int(run(args) or 0)
    except KeyboardInterrupt:
        print("palpate: interrupted", file=sys.stderr)
        return 130
    except (PalpateError, OSError, ValueError) as exc:
        if args.debug:
            raise
        print(f"palpate {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:
        if args.debug or not (type(exc).__module__ == "zenoh" and type(exc).__name__ == "ZError"):
            raise
        from teleop.transport.session import zenoh_message

        # a session that cannot open: an endpoint in use or unreachable, a name that does not resolve, ...
        print(f"palpate {args.command}: error: Zenoh: {zenoh_message(exc)} (check --listen, --connect and "
              "--zenoh-config)", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
