"""``palpate ros2-bridge``: a live session's streams as ROS 2 topics over rmw_zenoh, no ROS install needed (docs/ros2.md).

The bridge is :mod:`teleop.ros2.bridge`.  With ROS 2's Zenoh router running
(``ros2 run rmw_zenoh_cpp rmw_zenohd``, and ``RMW_IMPLEMENTATION=rmw_zenoh_cpp``
in the ROS shells), ``ros2 topic list`` shows the session's topics and
``ros2 service call /palpate/bridge/identify std_srvs/srv/Trigger`` palpates.
"""

from __future__ import annotations

import argparse
import math
import os
import threading

from device.errors import ConfigError
from teleop.transport.session import add_zenoh_arguments, options_from_args


def _domain_default() -> int:
    text = os.environ.get("ROS_DOMAIN_ID", "0").strip() or "0"
    try:
        return int(text)
    except ValueError:
        raise ConfigError(f"ROS_DOMAIN_ID={text!r} is not an integer: unset it or give --domain") from None


def add_ros2_bridge_arguments(p: argparse.ArgumentParser) -> None:
    from teleop.ros2.bridge import DEFAULT_RATE, DEFAULT_STATUS_RATE, ROS_ROUTER
    from teleop.ros2.messages import DISTROS

    g = p.add_argument_group("ROS 2")
    g.add_argument("--ros-connect", action="append", metavar="ENDPOINT",
                   help=f"the ROS router (rmw_zenohd) to join (repeatable; default {ROS_ROUTER}; 'none': no router, "
                        "ROS peers connect to --ros-listen)")
    g.add_argument("--ros-listen", action="append", default=[], metavar="ENDPOINT",
                   help="where ROS peers may connect to the bridge directly, e.g. tcp/127.0.0.1:7450 (port 0: a free "
                        "one, printed)")
    g.add_argument("--domain", type=int, metavar="N", help="ROS domain id (default: $ROS_DOMAIN_ID, else 0)")
    g.add_argument("--distro", default="jazzy", choices=list(DISTROS),
                   help="ROS 2 distribution of the peers (default jazzy; humble: keys without type hashes)")
    g.add_argument("--namespace", default="/palpate", help="the bridge node's namespace (default /palpate)")
    g.add_argument("--node-name", default="bridge", help="the bridge node's name (default bridge)")
    g.add_argument("--rate", type=float, default=DEFAULT_RATE, metavar="HZ",
                   help=f"most messages per second per topic (default {DEFAULT_RATE:g})")
    g.add_argument("--status-rate", type=float, default=DEFAULT_STATUS_RATE, metavar="HZ",
                   help=f"rate of /diagnostics when nothing changes (default {DEFAULT_STATUS_RATE:g})")
    g.add_argument("--ros-identify", action=argparse.BooleanOptionalAction, default=None,
                   help="offer the identify service to ROS peers (default: yes, but no in a secure session, --keys: "
                        "the ROS side has no authentication, so any ROS peer could start a palpation)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    add_zenoh_arguments(p, role="bridge")


def ros_config(args: argparse.Namespace):
    """The :class:`~teleop.ros2.bridge.Ros2Config` of the command line."""
    from teleop.ros2.bridge import ROS_ROUTER, Ros2Config

    connect = args.ros_connect or [ROS_ROUTER]
    if "none" in connect:
        if len(connect) > 1:
            raise ConfigError("--ros-connect none means no router: give it alone")
        connect = []
    if not connect and not args.ros_listen:
        raise ConfigError("with --ros-connect none, give --ros-listen ENDPOINT: ROS peers need a way in")
    return Ros2Config(domain=_domain_default() if args.domain is None else args.domain, distro=args.distro,
                      namespace=args.namespace, node=args.node_name, rate=args.rate, status_rate=args.status_rate,
                      connect=tuple(connect), listen=tuple(args.ros_listen))


def run_ros2_bridge(args: argparse.Namespace) -> int:
    from teleop.nodes.stop_signals import StopOnSignals
    from teleop.ros2.bridge import SERVICE, TOPICS, main

    ros = ros_config(args)
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        raise ConfigError(f"--duration must be a positive number of seconds, got {args.duration}")
    stop = threading.Event()
    identify = args.ros_identify if args.ros_identify is not None else args.keys is None

    def ready(s) -> None:
        where = []
        if ros.connect:
            where.append(f"joining the ROS router at {', '.join(ros.connect)}")
        if s.ros_endpoints:
            where.append(f"ROS peers: connect to {', '.join(s.ros_endpoints)}")
        print(f"ROS 2 bridge: session {args.session!r} as node {ros.namespace.rstrip('/')}/{ros.node} "
              f"(domain {ros.domain}, {ros.distro}), {len(TOPICS)} topics and "
              + (f"the service {ros.name(SERVICE)}" if identify else
                 "no identify service (a secure session: --ros-identify offers it to every ROS peer)")
              + f"; {'; '.join(where)} (Ctrl-C to stop)", flush=True)

    with StopOnSignals(stop):
        s = main(options_from_args(args).config(), args.session, ros, stop=stop, duration=args.duration,
                 on_ready=ready, serve_identify=identify)
    n = sum(s.published.values())
    print(f"ROS 2 bridge stopped after {s.duration:.1f} s: {s.received} samples in, {n} messages on "
          f"{len(s.published)} topics out, {s.calls} identify calls"
          + (f", {sum(s.rejected.values())} samples refused" if s.rejected else ""))
    return 0
