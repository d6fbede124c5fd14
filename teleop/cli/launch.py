"""``palpate launch FILE``: start and supervise the processes of a launch file.

The command line of :mod:`teleop.nodes.launcher`.
"""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path

from device.errors import ConfigError
from teleop.nodes.launch_file import ROLE_COMMANDS, LaunchFile, secured
from teleop.nodes.launcher import Supervisor, load_launch_file, with_observers


class _RaisingParser(argparse.ArgumentParser):
    """An argument parser whose errors are exceptions instead of an exit."""

    def error(self, message: str):
        raise ConfigError(message)


def check_commands(lf: LaunchFile) -> LaunchFile:
    """Parse each process's command with its sub-command's own parser (placeholders filled in): an option the
    sub-command does not take, or a value it refuses, is a ConfigError naming the file and the process."""
    from teleop.cli import COMMANDS

    for i, p in enumerate(lf.processes):
        command = ROLE_COMMANDS[p.role]
        module, stem, _ = COMMANDS[command]
        parser = _RaisingParser(prog=f"palpate {command}", add_help=False)
        getattr(importlib.import_module(module), f"add_{stem}_arguments")(parser)
        words = [w.format(seed="0", run_dir=".", session="check") for w in p.command[1:]]
        try:
            parser.parse_args(words)
        except ConfigError as exc:
            raise ConfigError(f"{lf.path}: [[process]] #{i + 1} ({p.role}) 'command': {exc} "
                              f"(see 'palpate {command} --help')") from None
    return lf


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"a port is an integer in [0, 65535] (0: any free port), got {text!r}")
    return port


def add_foxglove_option(p: argparse.ArgumentParser) -> None:
    """``--foxglove [PORT]``: also serve the session to Foxglove (``palpate foxglove``; the URL is printed)."""
    from teleop.viewer.foxglove import DEFAULT_PORT

    p.add_argument("--foxglove", type=_port, nargs="?", const=DEFAULT_PORT, metavar="PORT",
                   help=f"also serve the session to Foxglove over WebSocket on PORT (default {DEFAULT_PORT}; 0: any "
                        "free port); the process prints the ws:// URL to open")


def _ros_router(text: str) -> str:
    from teleop.transport.session import check_endpoint

    if text == "none":
        return text
    try:
        return check_endpoint(text, "--ros2")
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(f"{exc}; or 'none'") from None


def add_ros2_option(p: argparse.ArgumentParser) -> None:
    """``--ros2 [ROUTER]``: also bridge the session to ROS 2 (``palpate ros2-bridge``, docs/ros2.md)."""
    from teleop.ros2.bridge import ROS_ROUTER

    p.add_argument("--ros2", type=_ros_router, nargs="?", const=ROS_ROUTER, metavar="ROUTER",
                   help=f"also publish the session as ROS 2 topics (rmw_zenoh), joining the ROS router at ROUTER "
                        f"(default {ROS_ROUTER}; 'none': no router); ROS peers may also connect to the endpoint "
                        "the bridge prints")


def add_launch_arguments(p: argparse.ArgumentParser) -> None:
    from teleop.nodes.launch_file import launch_dir

    shipped = ", ".join(sorted(f.stem for f in launch_dir().glob("*.toml")))
    p.add_argument("file", help=f"launch file (path, or the name of a shipped one: {shipped})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--session", help="session name (overrides the file's)")
    p.add_argument("--run-dir", default=".", help="folder substituted for {run_dir} (statistics files)")
    p.add_argument("--timeout", type=float, help="stop everything after this many seconds")
    p.add_argument("--view", action="store_true", help="also start the meshcat viewer")
    p.add_argument("--record", metavar="FILE.mcap", help="also record every session topic to this MCAP file")
    add_foxglove_option(p)
    add_ros2_option(p)
    p.add_argument("--keys", metavar="DIR", help="a secure session with the certificates in DIR (palpate keys "
                   "init; overrides the file's [security] keys): mutual TLS on every link, the session's access rules")
    p.add_argument("--dry-run", action="store_true", help="print the commands and exit")


def run_launch(args: argparse.Namespace) -> int:
    if args.timeout is not None and not args.timeout > 0:
        raise ConfigError(f"--timeout must be a positive number of seconds, got {args.timeout:g}")
    lf = with_observers(check_commands(load_launch_file(args.file)), args.view, args.record, args.foxglove,
                        args.ros2)
    lf = secured(lf, args.keys)
    sup = Supervisor(lf, seed=args.seed, run_dir=args.run_dir, session=args.session)
    if args.dry_run:
        for role, cmd in sup.commands().items():
            print(f"{role}: {' '.join(cmd)}")
        return 0
    sup.check_keys()
    Path(args.run_dir).mkdir(parents=True, exist_ok=True)
    secure = f", secure (mutual TLS, access rules; certificates in {lf.keys})" if lf.keys else ""
    print(f"[launch] session {sup.session!r} from {lf.path}: {', '.join(p.role for p in lf.processes)}{secure}")
    sup.start()
    return sup.wait(args.timeout)
