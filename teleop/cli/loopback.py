"""``palpate loopback``: the main job — a headless master–slave palpation session on one machine.

The command line of :mod:`teleop.nodes.loopback`.
"""

from __future__ import annotations

import argparse

from teleop.cli.launch import add_foxglove_option, add_ros2_option, check_commands
from teleop.nodes.launcher import load_launch_file
from teleop.nodes.loopback import loopback, print_summary


def add_loopback_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, metavar="S",
                   help="run for S seconds, visiting the zones again and again: no visit starts that would not end by "
                        "then, one still running is abandoned safely (default: visit each zone once, about 45 s)")
    p.add_argument("--report", metavar="FILE.json", help="write the full report here")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated tissues and noise")
    p.add_argument("--view", action="store_true", help="also start the meshcat viewer (prints its URL)")
    p.add_argument("--record", metavar="FILE.mcap", help="also record the session to an MCAP file")
    add_foxglove_option(p)
    add_ros2_option(p)
    p.add_argument("--launch-file", default="loopback", help="launch file to run (default: the shipped loopback.toml)")
    p.add_argument("--run-dir", metavar="DIR",
                   help="keep the session's files here: each process's statistics, endpoints.json (the session's "
                        "name and each role's listen endpoint, written at the start), keys/ with --secure "
                        "(default: a temporary folder, removed at the end)")
    g = p.add_argument_group("network", "a link between master and slave (palpate link, docs/network.md): the master "
                                        "reaches the slave only through it")
    g.add_argument("--delay-ms", type=float, default=0.0, metavar="MS",
                   help="one-way delay each way (the round trip is about twice this, plus a period or two)")
    g.add_argument("--jitter-ms", type=float, default=0.0, metavar="MS",
                   help="each chunk's delay varies uniformly by ± MS (TCP keeps the order, so the samples bunch); the "
                        "watchdog and the force fade are lengthened by 2 × MS so that jitter never trips them")
    g.add_argument("--loss", type=float, default=0.0, metavar="PERCENT",
                   help="lose PERCENT of the 1 kHz stream samples each way (they cross a UDP link beside the TCP one; "
                        "over UDP Zenoh also drops what jitter reorders); losses start 5 s in, so that the session opens "
                        "first")
    o = p.add_argument_group("scripted operator", "how the virtual operator holds the stylus (palpate operator's "
                                                  "options; a relaxed grip and a longer touch show a delayed "
                                                  "session's stability: docs/passivity.md)")
    for option, metavar, text in (("--hand-stiffness", "N/M", "grip stiffness, N/m (default 300)"),
                                  ("--hand-damping", "N·S/M", "grip damping, N·s/m (default 5)"),
                                  ("--touch-depth", "MM", "how deep below the surface it aims at each zone (default 2.5)"),
                                  ("--touch-hold", "S", "how long it stays touched down at each zone (default 0.6)")):
        o.add_argument(option, type=float, metavar=metavar, help=text)
    p.add_argument("--no-passivity", dest="passivity", action="store_false",
                   help="turn the passivity controllers of master and slave off (the energies are still observed and "
                        "reported; docs/passivity.md)")
    p.add_argument("--secure", action="store_true",
                   help="mutual TLS on every link and the session's access rules (docs/security.md), with fresh "
                        "certificates in RUN_DIR/keys (palpate keys layout) that outside clients may use to join")


def operator_options(args: argparse.Namespace) -> list[str]:
    """The scripted operator's options given to ``palpate loopback``, checked by the operator's own settings now
    (ConfigError naming the option), not when its process starts."""
    from teleop.cli.operator import add_operator_arguments
    from teleop.cli.options import settings_from_args
    from teleop.nodes.operator import OperatorConfig

    out = []
    for name in ("hand_stiffness", "hand_damping", "touch_depth", "touch_hold"):
        value = getattr(args, name)
        if value is not None:
            out += ["--" + name.replace("_", "-"), f"{value:g}"]
    parser = argparse.ArgumentParser(prog="palpate operator")
    add_operator_arguments(parser)
    settings_from_args(OperatorConfig, parser.parse_args(out))
    return out


def run_loopback(args: argparse.Namespace) -> int:
    # --duration is checked by loopback(), before any process starts
    check_commands(load_launch_file(args.launch_file))
    operator = operator_options(args)
    report = loopback(args.duration, args.report, args.seed, args.view, args.record, args.launch_file,
                      foxglove=args.foxglove, ros2=args.ros2, run_dir=args.run_dir, secure=args.secure,
                      delay=args.delay_ms * 1e-3, jitter=args.jitter_ms * 1e-3, loss=args.loss / 100,
                      passivity=args.passivity, operator=operator)
    print_summary(report)
    if args.report:
        print(f"report written to {args.report}")
    if report["status"] >= 128:   # stopped by a signal (Ctrl-C: 130, SIGTERM: 143): say so in the exit status
        return report["status"]
    ok = report["status"] == 0 and report["zones"] and all(z["ok"] for z in report["zones"])
    return 0 if ok else 1
