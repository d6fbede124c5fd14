"""Zenoh sessions for palpate processes: loopback peers, explicit endpoints, no multicast.

Defaults follow the deployment palpate is built for: peer mode, multicast
scouting off (nothing is discovered by accident on a lab network), explicit
``listen`` / ``connect`` endpoints.  A launch file gives every process its
own listen port and the others' as connect endpoints (a full mesh), so no
router is needed on one machine; for several machines see launch/router.toml.
"""

from __future__ import annotations

import argparse
import json
import socket
from dataclasses import dataclass, field

import zenoh

from device.errors import ConfigError


@dataclass(frozen=True)
class ZenohOptions:
    """Session options.

    Attributes
    ----------
    mode : "peer" | "client" | "router"
    listen, connect : endpoints such as ``tcp/127.0.0.1:7447``
    multicast_scouting : enable UDP multicast discovery (off by default)
    config_file : a Zenoh JSON5 configuration applied first (then the above)
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    config_file: str | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.mode not in ("peer", "client", "router"):
            raise ConfigError(f"zenoh mode must be peer, client or router, got {self.mode!r}")
        for ep in (*self.listen, *self.connect):
            if "/" not in ep:
                raise ConfigError(f"zenoh endpoint {ep!r} must look like tcp/127.0.0.1:7447")

    def config(self) -> zenoh.Config:
        """The zenoh.Config these options describe."""
        conf = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(self.multicast_scouting)))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        for k, v in self.extra.items():
            conf.insert_json5(k, json.dumps(v))
        return conf


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free now on ``host`` (for loopback sessions and tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def add_zenoh_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("zenoh")
    g.add_argument("--session", default="default", help="session name: keys are palpate/<session>/... (default 'default')")
    g.add_argument("--mode", default="peer", choices=["peer", "client", "router"], help="zenoh mode (default peer)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="listen endpoint, e.g. tcp/127.0.0.1:7447")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to (repeatable)")
    g.add_argument("--multicast-scouting", action="store_true", help="enable multicast discovery (off by default)")
    g.add_argument("--zenoh-config", metavar="FILE", help="zenoh JSON5 configuration applied before these options")


def options_from_args(args: argparse.Namespace) -> ZenohOptions:
    return ZenohOptions(args.mode, tuple(args.listen), tuple(args.connect), args.multicast_scouting, args.zenoh_config)


def undeclare_all(*entities) -> None:
    """Undeclare Zenoh entities (subscribers, queryables, liveliness tokens; None is skipped).

    One that fails (its session already closed) does not stop the others.
    """
    for x in entities:
        if x is None:
            continue
        try:
            x.undeclare()
        except Exception:  # zenoh raises ZError, whose type is not importable by name
            pass
