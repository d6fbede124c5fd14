"""``palpate launch FILE``: start and supervise the processes of a launch file.

The command line of :mod:`teleop.nodes.launcher`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from teleop.nodes.launcher import Supervisor, load_launch_file, with_observers


def add_launch_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="launch file (path, or the name of a shipped one: loopback, master, slave, router)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--session", help="session name (overrides the file's)")
    p.add_argument("--run-dir", default=".", help="folder substituted for {run_dir} (statistics files)")
    p.add_argument("--timeout", type=float, help="stop everything after this many seconds")
    p.add_argument("--view", action="store_true", help="also start the meshcat viewer")
    p.add_argument("--record", metavar="FILE.mcap", help="also record every session topic to this MCAP file")
    p.add_argument("--dry-run", action="store_true", help="print the commands and exit")


def run_launch(args: argparse.Namespace) -> int:
    lf = with_observers(load_launch_file(args.file), args.view, args.record)
    sup = Supervisor(lf, seed=args.seed, run_dir=args.run_dir, session=args.session)
    if args.dry_run:
        for role, cmd in sup.commands().items():
            print(f"{role}: {' '.join(cmd)}")
        return 0
    Path(args.run_dir).mkdir(parents=True, exist_ok=True)
    print(f"[launch] session {sup.session!r} from {lf.path}: {', '.join(p.role for p in lf.processes)}")
    sup.start()
    return sup.wait(args.timeout)
