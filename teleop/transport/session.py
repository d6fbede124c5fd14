"""Zenoh sessions for palpate processes: loopback peers, explicit endpoints, no multicast.

Defaults follow the deployment palpate is built for: peer mode, multicast
scouting off (nothing is discovered by accident on a lab network), explicit
``listen`` / ``connect`` endpoints.  A launch file gives every process its
own listen port and the others' as connect endpoints (a full mesh), so no
router is needed on one machine; for several machines see launch/router.toml.

A secure session (``--keys DIR``, docs/security.md) adds mutual TLS on every
link, with the certificates of ``DIR`` (:mod:`teleop.security.keys`), and the
session's access-control rules (:mod:`teleop.security.acl`) to the same
configuration.
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import json
import logging
import re
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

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
    session : the session's name (the access rules of a secure session are written for its keys)
    keys : a secure session: the folder of the session's certificates (``palpate keys init``); every endpoint
        is then ``tls/...``, with mutual authentication, and the session's access rules apply
    cert : which certificate of ``keys`` this process presents (its file name without ``.pem``)
    roles : the certificate roles (CNs) this process may run as (empty: any); e.g. a master needs a
        master certificate, since the session's rules would silently drop what it sends as anything else
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    config_file: str | None = None
    extra: dict = field(default_factory=dict)
    session: str = "default"
    keys: str | None = None
    cert: str | None = None
    roles: tuple[str, ...] = ()

    def __post_init__(self):
        if self.mode not in ("peer", "client", "router"):
            raise ConfigError(f"zenoh mode must be peer, client or router, got {self.mode!r}")
        for ep in self.listen:
            check_endpoint(ep, "--listen")
        for ep in self.connect:
            check_endpoint(ep, "--connect")
        if self.config_file is not None:
            check_config_file(self.config_file)
        if self.keys is not None:
            self.identity()
            for what, eps in (("--listen", self.listen), ("--connect", self.connect)):
                for ep in eps:
                    check_tls_endpoint(ep, what)
            if self.multicast_scouting:
                raise ConfigError("--multicast-scouting: a secure session (--keys) finds its peers only through "
                                  "the endpoints it is given (announcing them on the network helps nobody else)")

    def identity(self):
        """The checked certificate this process presents (:func:`teleop.security.keys.identity`); ConfigError if
        it cannot be used, or if its role is not one of :attr:`roles`."""
        from teleop.security.keys import identity

        if self.cert is None:
            raise ConfigError("--keys: say which certificate of the folder to present with --cert NAME")
        ident = identity(self.keys, self.cert)
        if self.roles and ident.role not in self.roles:
            raise ConfigError(f"--cert {self.cert}: {ident.cert} is a {ident.role} certificate, and this process "
                              f"runs as {' or '.join(self.roles)}: the session's access rules would drop what it "
                              f"sends; use a {self.roles[0]} certificate (palpate keys issue {self.roles[0]})")
        return ident

    def config(self) -> zenoh.Config:
        """The zenoh.Config these options describe."""
        conf = check_config_file(self.config_file) if self.config_file else zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(self.multicast_scouting)))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.keys is not None:
            from teleop.security import acl

            log_refused_links()
            ident = self.identity()
            conf.insert_json5("transport/link/tls", json.dumps(acl.tls(str(ident.ca), str(ident.cert),
                                                                       str(ident.key))))
            conf.insert_json5("access_control", json.dumps(acl.access_control(self.session)))
            if not self.listen:   # not Zenoh's default (a plain TCP listener on every interface)
                conf.insert_json5("listen/endpoints", "[]")
            # peers learn of each other only from the launch file's endpoints (each enforces its own rules)
            conf.insert_json5("scouting/gossip/enabled", "false")
        if self.multilink:
            conf.insert_json5("transport/unicast/max_links", "2")
        for k, v in self.extra.items():
            conf.insert_json5(k, json.dumps(v))
        return conf

    @property
    def multilink(self) -> bool:
        """Both a TCP (or TLS) and a UDP endpoint (listen or connect): the session then allows two links per peer
        (Zenoh multilink: reliable traffic over TCP, best-effort over UDP; docs/network.md)."""
        schemes = {ep.partition("/")[0] for ep in (*self.listen, *self.connect)}
        return "udp" in schemes and bool(schemes & {"tcp", "tls"})


#: Zenoh's own log in a secure session (``RUST_LOG`` replaces it): errors, and the TLS links refused (a peer
#: without a certificate, or with one of another authority, trying to join), one line per attempt on stdout
ZENOH_LOG = "error,zenoh_link_tls=warn,zenoh::net::routing::interceptor::access_control=info"


def log_refused_links() -> None:
    """Turn on Zenoh's own log (:data:`ZENOH_LOG`, or ``RUST_LOG`` if set) for this process, without colours
    (once per process; later calls do nothing)."""
    import os

    os.environ.setdefault("NO_COLOR", "1")
    zenoh.init_log_from_env_or(ZENOH_LOG)


#: the link protocols of Zenoh 1.x endpoints; those with an IP address and a port
ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_HOSTNAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")


def check_tls_endpoint(endpoint: str, what: str = "endpoint") -> str:
    """``endpoint`` if it is a ``tls/`` one; else ConfigError saying that a secure session needs it."""
    if not endpoint.startswith("tls/"):
        raise ConfigError(f"{what} {endpoint}: a secure session (--keys, [security] keys) runs every link over "
                          f"mutual TLS, so its endpoints are tls/HOST:PORT: write tls/{endpoint.partition('/')[2]}")
    return endpoint


def check_endpoint(endpoint: object, what: str = "endpoint") -> str:
    """``endpoint`` if it is a Zenoh endpoint (``tcp/127.0.0.1:7447``, ``tcp/[::1]:7447``, ``udp/host:7447``,
    ``unixsock-stream/PATH``, with an optional ``?config`` or ``#metadata`` tail); else ConfigError naming it."""
    example = "e.g. tcp/127.0.0.1:7447 or tcp/[::1]:7447"
    if not isinstance(endpoint, str):
        raise ConfigError(f"{what} {endpoint!r}: an endpoint is a string, {example}")
    proto, sep, rest = endpoint.partition("/")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if not sep or proto not in ENDPOINT_PROTOCOLS or not address:
        raise ConfigError(f"{what} {endpoint!r} is not a Zenoh endpoint: expected PROTOCOL/ADDRESS with PROTOCOL one "
                          f"of {', '.join(ENDPOINT_PROTOCOLS)}, {example}")
    if proto in IP_PROTOCOLS:
        host, colon, port = address.rpartition(":")
        if not colon or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ConfigError(f"{what} {endpoint!r}: the address needs HOST:PORT with a port 0-65535, {example}")
        if host.startswith("[") and host.endswith("]"):
            host = host[1:-1]
        try:
            ipaddress.ip_address(host)
        except ValueError:
            if not _HOSTNAME.match(host) or host.replace(".", "").isdigit():
                raise ConfigError(f"{what} {endpoint!r}: {host!r} is neither an IP address nor a host name, "
                                  f"{example}") from None
    return endpoint


#: s: the longest a palpate process waits for its Zenoh session to close (Zenoh's own limit is 10 s)
CLOSE_TIMEOUT = 2.0


def close_session(session: zenoh.Session, timeout: float = CLOSE_TIMEOUT) -> None:
    """Close ``session``, waiting at most ``timeout`` s.

    A peer that has stopped reading (a frozen process or host, a saturated
    link) keeps Zenoh's close waiting 10 s for the frames queued to it, and
    then it raises "close operation timed out" (eclipse-zenoh/zenoh#2675).
    A process at its end has nothing left to send (its device is off, its
    files are written), so the close goes on in a daemon thread and the
    process may end meanwhile: the kernel closes its sockets, and the
    peers see the links drop.  A close that fails or is abandoned is logged
    as a warning, never raised.
    """
    log = logging.getLogger("palpate.zenoh")
    failure: list[BaseException] = []

    def close() -> None:
        try:
            session.close()
        except Exception as exc:   # zenoh.ZError (the close timed out, or failed): logged, never raised
            failure.append(exc)

    closer = threading.Thread(target=close, name="zenoh-close", daemon=True)
    closer.start()
    closer.join(timeout)
    if closer.is_alive():
        log.warning("the Zenoh session did not close within %g s (a peer that stopped reading?): ending without "
                    "waiting for it", timeout)
    elif failure:
        log.warning("the Zenoh session's close failed: %s", zenoh_message(failure[0]))


@contextlib.contextmanager
def closing_session(session: zenoh.Session, close_timeout: float = CLOSE_TIMEOUT):
    """A context manager that yields ``session`` and closes it at the end with :func:`close_session`."""
    try:
        yield session
    finally:
        close_session(session, close_timeout)


def open_session(conf: zenoh.Config, close_timeout: float = CLOSE_TIMEOUT):
    """``with open_session(conf) as session:`` is ``with zenoh.open(conf) as session:`` whose close at the end
    waits at most ``close_timeout`` s (:func:`close_session`)."""
    return closing_session(zenoh.open(conf), close_timeout)


class LinkAudit:
    """Who is linked to this process: every link that comes up or goes down, logged with the peer's certificate
    role (the CN its TLS certificate carries; None on links without mutual TLS) and counted.

    In a secure session (``secure``) a link comes up only for a certificate of the session's authority, and
    each is logged at INFO; a second peer presenting the certificate role of this process's own kind, or a
    second master or slave, is a warning.  Elsewhere links are logged at DEBUG.  The callback runs on a
    Zenoh thread, once per link event (joins are rare), and does nothing else.
    """

    def __init__(self, session: zenoh.Session, secure: bool, own_role: str | None = None) -> None:
        self.log = logging.getLogger("palpate.links")
        self.secure = secure
        self.own_role = own_role
        self._lock = threading.Lock()
        self.joined: dict[str, int] = {}    # role (or "unauthenticated") -> links that came up
        self.up: dict[str, str] = {}        # "zid@dst" -> role, the links up now (a peer may have two)
        self.events: list[dict] = []        # the first 100 events, for the statistics
        self._listener = session.info.declare_link_events_listener(self._on_event, history=True)

    def _on_event(self, event) -> None:
        link = event.link
        role = link.auth_identifier or "unauthenticated"
        key = f"{link.zid}@{link.dst}"
        put = event.kind == zenoh.SampleKind.PUT
        with self._lock:
            if put:
                self.joined[role] = self.joined.get(role, 0) + 1
                self.up[key] = role
            else:
                self.up.pop(key, None)
            if len(self.events) < 100:
                self.events.append({"t": time.monotonic(), "peer": str(link.zid), "role": role,
                                    "link": str(link.dst), "up": put})
            same = len({k.partition("@")[0] for k, r in self.up.items() if r == role})   # peers, not links
        level = logging.INFO if self.secure else logging.DEBUG
        self.log.log(level, "link %s: peer %s as %s (%s)", "up" if put else "down", link.zid, role, link.dst)
        if put and self.secure and role == self.own_role:
            self.log.warning("another peer presents a %s certificate, like this process (%s): two %ss in one "
                             "session?", role, link.zid, role)
        elif put and self.secure and same > 1 and role in ("master", "slave"):
            self.log.warning("%d peers linked as %s: a session has one %s", same, role, role)

    def summary(self) -> dict:
        """The links that came up, per role, and the first events (for a process's statistics)."""
        with self._lock:
            return {"secure": self.secure, "joined": dict(self.joined), "up": sorted(set(self.up.values())),
                    "events": list(self.events)}

    def close(self) -> None:
        undeclare_all(self._listener)


def check_config_file(path: str) -> zenoh.Config:
    """The Zenoh configuration in the JSON5 file ``path``; ConfigError saying what is wrong with it."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"--zenoh-config {path}: no such file" if not p.exists() else
                          f"--zenoh-config {path}: not a file")
    try:
        return zenoh.Config.from_file(str(p))
    except zenoh.ZError as exc:
        raise ConfigError(f"--zenoh-config {path}: not a valid Zenoh configuration: {zenoh_message(exc)}") from None


def zenoh_message(exc: BaseException) -> str:
    """A Zenoh error's message without the Rust source locations in it."""
    text = re.sub(r"\s+at \S+?\.rs:\d+\.?", "", str(exc)).strip()
    m = re.search(r'msg: "(.*?)", location: Some\(Location \{ line: (\d+), column: (\d+)', text)
    if m:   # a JSON5 error: the message and where it is
        text = f"{m.group(1)} (line {m.group(2)}, column {m.group(3)})"
    return text


def free_port(host: str = "127.0.0.1", kind: int = socket.SOCK_STREAM) -> int:
    """A TCP port (``kind`` SOCK_DGRAM: a UDP one) that is free now on ``host`` (for loopback sessions and tests)."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, kind) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


#: command role -> (the certificate it presents by default, the certificate roles it may run as)
CERTIFICATES = {
    "master": ("master", ("master",)),
    "slave": ("slave", ("slave",)),
    "operator": ("operator", ("operator",)),
    "recorder": ("recorder", ("recorder",)),
    "viewer": ("viewer", ("viewer",)),
    "bridge": ("bridge", ("bridge",)),
    "router": ("router", ("router",)),
    "query": ("operator", ("operator", "viewer", "recorder", "bridge")),
}


def add_zenoh_arguments(p: argparse.ArgumentParser, role: str | None = None) -> None:
    """The session options every process takes; ``role`` (a key of :data:`CERTIFICATES`) is what the process
    runs as in a secure session (which certificate it presents by default, which it accepts)."""
    g = p.add_argument_group("zenoh")
    g.add_argument("--session", default="default", help="session name: keys are palpate/<session>/... (default 'default')")
    g.add_argument("--mode", default="peer", choices=["peer", "client", "router"], help="zenoh mode (default peer)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="listen endpoint, e.g. tcp/127.0.0.1:7447")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to (repeatable)")
    g.add_argument("--multicast-scouting", action="store_true", help="enable multicast discovery (off by default)")
    g.add_argument("--zenoh-config", metavar="FILE", help="zenoh JSON5 configuration applied before these options")
    if role is None:
        return
    cert, roles = CERTIFICATES[role]
    g.set_defaults(_certificate_roles=roles)
    g.add_argument("--keys", metavar="DIR", help="a secure session: mutual TLS on every link with the certificates "
                   "in DIR (palpate keys init; docs/security.md) and the session's access rules; every endpoint "
                   "is then tls/HOST:PORT")
    g.add_argument("--cert", default=cert, metavar="NAME",
                   help=f"with --keys: the certificate DIR/NAME.pem this process presents (default {cert}; "
                        f"its role must be {' or '.join(roles)})")


def options_from_args(args: argparse.Namespace, mode: str | None = None) -> ZenohOptions:
    """The :class:`ZenohOptions` of the arguments :func:`add_zenoh_arguments` added (``mode`` overrides
    ``--mode``)."""
    return ZenohOptions(mode or args.mode, tuple(args.listen), tuple(args.connect), args.multicast_scouting,
                        args.zenoh_config, session=args.session, keys=getattr(args, "keys", None),
                        cert=getattr(args, "cert", None), roles=getattr(args, "_certificate_roles", ()))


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
