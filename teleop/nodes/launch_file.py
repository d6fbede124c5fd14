"""Launch files (TOML): their schema, and loading one with every mistake named before anything starts.

A launch file names a session and lists processes::

    [session]
    name = "auto"                 # "auto": a unique name per run
    [zenoh]
    host = "127.0.0.1"            # endpoints tcp/<host>:<port> (tls/<host>:<port> in a secure session)
    multicast_scouting = false
    [security]
    keys = "keys"                 # a secure session: the certificates of `palpate keys init keys` (relative to
                                  # the current folder); every link mutual TLS, the session's access rules
    [[process]]
    role = "master"               # master, slave, operator, router, recorder, viewer, foxglove, ros2, replay
    command = ["master", "--device", "sim", "--seed", "{seed}"]
    listen = "auto"               # a free port; or an endpoint "tcp/0.0.0.0:7447"; or "" (none)
    connect = []                  # extra endpoints; peers of this file are connected automatically
    until_exit = false            # true: the session ends when this process exits
    optional = false              # true: this process may end (or fail) without ending the session
    [[link]]                      # an impaired link between two roles (docs/network.md)
    between = ["master", "slave"] # the first reaches the second only through the link
    delay_ms = 25                 # one-way, ms; a number (both directions) or [forward, backward]
    jitter_ms = 2                 # ± ms; also loss_percent, reorder_percent, rate_kbps, stall_ms, stall_every_s
    udp = false                   # also a UDP link (best-effort traffic; default: when loss or reordering is set)
    after_s = 0                   # loss, reordering and stalls only after this (default 0; 5 with udp)
    seed = 0

The schema is a pydantic model in strict mode: a key that is not in it is
refused with the nearest valid name, a string where a list is meant (``connect
= "tcp/…"``) or where a boolean is meant (``until_exit = "no"``) is refused,
and the role must be a known one.  Beyond the types, :func:`load_launch_file`
checks what a schema cannot: the command is the role's own sub-command with
known placeholders only (``{seed}``, ``{run_dir}``, ``{session}``), the
endpoints are Zenoh endpoints (``tls/`` ones in a secure session), and the
roles are unique; the command line
(:func:`teleop.cli.launch.check_commands`) also parses each command with its
sub-command's own parser, so an option that sub-command does not take is
refused before anything starts.  Every error is a
one-line :class:`~device.errors.ConfigError` naming the file, the entry and
the key.
"""

from __future__ import annotations

import dataclasses
import difflib
import string
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from device.errors import ConfigError
from teleop.transport.link import Impairment, check_value
from teleop.transport.session import check_endpoint, check_tls_endpoint

#: role -> the palpate sub-command that role runs
ROLE_COMMANDS = {
    "master": "master",
    "slave": "slave",
    "operator": "operator",
    "router": "router",
    "recorder": "record",
    "viewer": "view",
    "foxglove": "foxglove",
    "ros2": "ros2-bridge",
    "replay": "replay",
}
#: the placeholders a command may use
PLACEHOLDERS = ("seed", "run_dir", "session")
#: options the launcher adds to every command itself (a launch file must not give them)
LAUNCHER_OPTIONS = ("--session", "--listen", "--connect", "--multicast-scouting")


@dataclass
class ProcessSpec:
    """One process of a launch file (see the module docstring for the keys)."""

    role: str
    command: list[str]
    listen: str = "auto"
    connect: list[str] = field(default_factory=list)
    until_exit: bool = False
    optional: bool = False


#: s: when a link has a UDP side, how long after it starts its impairments begin unless told (a Zenoh handshake
#: datagram lost on the way costs the session about 10 s to open)
UDP_AFTER = 5.0


@dataclass(frozen=True)
class LinkSpec:
    """An impaired link between two roles of a launch file (SI units; each pair is (forward, backward)).

    Attributes
    ----------
    between : (str, str)
        Two roles: the first reaches the second only through the link ("forward" is first → second).
    delay, jitter : (float, float)
        One-way delay and jitter, s.
    loss, reorder : (float, float)
        Fractions 0..1 of datagrams lost and reordered (they need the UDP side).
    rate : (float or None, float or None)
        Bytes/s; None: unlimited.
    stall, stall_every : (float, float), (float or None, float or None)
        Hold the direction for ``stall`` s every ``stall_every`` s.
    udp : bool or None
        Also a UDP link, for best-effort traffic (Zenoh multilink); None: when any loss or reordering is set.
    after : float or None
        s after the link starts before loss, reordering and stalls apply (delay, jitter and the rate apply from
        the start); None: 0, or :data:`UDP_AFTER` with a UDP side.
    seed : int
        Seeds the link's random draws.

    A single number for a pair means both directions.
    """

    between: tuple[str, str]
    delay: tuple[float, float] = (0.0, 0.0)
    jitter: tuple[float, float] = (0.0, 0.0)
    loss: tuple[float, float] = (0.0, 0.0)
    reorder: tuple[float, float] = (0.0, 0.0)
    rate: tuple[float | None, float | None] = (None, None)
    stall: tuple[float, float] = (0.0, 0.0)
    stall_every: tuple[float | None, float | None] = (None, None)
    udp: bool | None = None
    after: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        for name in _PAIRS:
            v = getattr(self, name)
            object.__setattr__(self, name, tuple(v) if isinstance(v, (tuple, list)) else (v, v))
        object.__setattr__(self, "between", tuple(self.between))
        lossy = any(self.loss) or any(self.reorder)
        if lossy and self.udp is False:
            raise ConfigError(f"link between {' and '.join(self.between)}: loss and reordering need its UDP side "
                              "(udp = true): TCP retransmits what is lost (emulate that with stall_ms)")
        self.impairments(udp=self.uses_udp)   # every value checked (ConfigError naming it)

    @property
    def uses_udp(self) -> bool:
        """The link has a UDP side (best-effort traffic crosses it; loss and reordering apply there)."""
        return self.udp if self.udp is not None else bool(any(self.loss) or any(self.reorder))

    @property
    def start_after(self) -> float:
        """s after the link starts before its impairments apply."""
        return self.after if self.after is not None else (UDP_AFTER if self.uses_udp else 0.0)

    def impairments(self, udp: bool) -> tuple[Impairment, Impairment]:
        """(forward, backward) of the link's TCP side (``udp`` False: no loss or reordering) or its UDP side."""
        out = []
        for i in range(2):
            kw = {name: getattr(self, name)[i] for name in _PAIRS}
            if not udp:
                kw["loss"] = kw["reorder"] = 0.0
            out.append(Impairment(**kw, after=self.start_after))
        return out[0], out[1]


#: LinkSpec's per-direction fields -> (the [[link]] key, SI units per unit of the key, the key's unit)
_PAIRS = {"delay": ("delay_ms", 1e-3, "ms"), "jitter": ("jitter_ms", 1e-3, "ms"),
          "loss": ("loss_percent", 1e-2, "%"), "reorder": ("reorder_percent", 1e-2, "%"),
          "rate": ("rate_kbps", 1e3 / 8, "kbit/s"), "stall": ("stall_ms", 1e-3, "ms"),
          "stall_every": ("stall_every_s", 1.0, "s")}


@dataclass
class LaunchFile:
    """A checked launch file."""

    path: str
    session: str
    host: str
    multicast_scouting: bool
    processes: list[ProcessSpec]
    keys: str | None = None   # a secure session's certificate folder ([security] keys)
    links: list[LinkSpec] = field(default_factory=list)   # [[link]] tables

    @property
    def scheme(self) -> str:
        """The link protocol of the session's endpoints: ``tls`` in a secure session, else ``tcp``."""
        return "tls" if self.keys else "tcp"


# ---------------------------------------------------------------- the schema
class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class _Session(_Strict):
    name: str = Field("auto", min_length=1, pattern=r"^[A-Za-z0-9_-]+$")


class _Zenoh(_Strict):
    host: str = "127.0.0.1"
    multicast_scouting: bool = False


class _Security(_Strict):
    keys: str | None = Field(None, min_length=1)


class _Process(_Strict):
    role: Literal[tuple(ROLE_COMMANDS)]  # type: ignore[valid-type]
    command: list[str] = Field(min_length=1)
    listen: str = "auto"
    connect: list[str] = []
    until_exit: bool = False
    optional: bool = False


class _Link(_Strict):
    between: list[str] = Field(min_length=2, max_length=2)
    # a number (both directions) or [forward, backward]: checked by _link_pair, which names the key
    delay_ms: object = 0.0
    jitter_ms: object = 0.0
    loss_percent: object = 0.0
    reorder_percent: object = 0.0
    rate_kbps: object = None
    stall_ms: object = 0.0
    stall_every_s: object = None
    udp: bool | None = None
    after_s: float | None = Field(None, ge=0.0)
    seed: int = 0


class _LaunchDoc(_Strict):
    session: _Session = _Session()
    zenoh: _Zenoh = _Zenoh()
    security: _Security = _Security()
    process: list[_Process] = Field(min_length=1)
    link: list[_Link] = []


#: the tables of a launch file and their schemas
_SECTIONS = {"session": _Session, "zenoh": _Zenoh, "security": _Security, "process": _Process, "link": _Link}


def _keys_of(loc: tuple) -> list[str]:
    """The valid keys beside the unknown key at ``loc``: the file's tables, or one table's keys."""
    return list((_SECTIONS[loc[0]] if len(loc) > 1 else _LaunchDoc).model_fields)


def _where(loc: tuple) -> str:
    """``[[process]] #2 'until_exit'`` for the location ("process", 1, "until_exit")."""
    parts = []
    i = 0
    while i < len(loc):
        if i + 1 < len(loc) and isinstance(loc[i + 1], int) and loc[i] in ("process", "link"):
            parts.append(f"[[{loc[i]}]] #{loc[i + 1] + 1}")
            i += 2
            continue
        if isinstance(loc[i], int):
            parts.append(f"item {loc[i] + 1}")
        else:
            parts.append(f"'{loc[i]}'" if parts else f"[{loc[i]}]" if i + 1 < len(loc) else f"'{loc[i]}'")
        i += 1
    return " ".join(parts)


def _message(path: Path, exc: ValidationError) -> str:
    """One line for the first error of ``exc`` (and how many more there are)."""
    errors = exc.errors(include_url=False)
    e = errors[0]
    loc, kind, value = tuple(e["loc"]), e["type"], e.get("input")
    where = _where(loc)
    if kind == "extra_forbidden":
        valid = _keys_of(loc)
        near = difflib.get_close_matches(str(loc[-1]), valid, n=1)
        text = f"unknown key{f'; did you mean {near[0]!r}?' if near else ''} (valid keys: {', '.join(valid)})"
    elif kind == "literal_error" and loc[-1] == "role":
        near = difflib.get_close_matches(str(value), ROLE_COMMANDS, n=1)
        text = (f"unknown role {value!r}{f' (did you mean {near[0]!r}?)' if near else ''}; roles: "
                f"{', '.join(ROLE_COMMANDS)}")
    elif kind == "list_type":
        text = f"must be a list, e.g. [\"...\"], got {type(value).__name__} {value!r}"
    elif kind == "bool_type":
        text = f"must be true or false (TOML booleans, unquoted), got {value!r}"
    elif kind == "string_type":
        text = f"must be a string (in quotes), got {type(value).__name__} {value!r}"
    elif kind == "missing" and loc == ("process",):
        text, where = "no [[process]] entries (each is a [[process]] table with a role and a command)", ""
    elif kind == "missing":
        text = "is required"
    elif kind in ("too_short", "too_long") and loc[-1] == "between":
        text = f"names two roles, e.g. [\"master\", \"slave\"] (the first reaches the second through the link), got {value!r}"
    elif kind == "too_short" and loc == ("process",):
        text = "no [[process]] entries"
        where = ""
    elif kind == "too_short":
        text = "must not be empty"
    elif kind in ("model_type", "dict_type"):
        text = f"must be a table, got {type(value).__name__} {value!r}"
    else:
        text = f"{e['msg']} (got {value!r})"
    more = f" (and {len(errors) - 1} more error{'s' if len(errors) > 2 else ''})" if len(errors) > 1 else ""
    return f"{path}: {where + ': ' if where else ''}{text}{more}"


# ---------------------------------------------------------------- finding and loading
def launch_dir() -> Path:
    """The shipped launch files: teleop/launch_files in an install, launch/ in a checkout."""
    installed = Path(str(resources.files("teleop"))) / "launch_files"
    if installed.is_dir():
        return installed
    return Path(__file__).resolve().parents[2] / "launch"


def find_launch_file(name: str) -> Path:
    """The launch file ``name``: a path, or the name of a shipped one (with or without ``.toml``)."""
    p = Path(name)
    if p.is_file():
        return p
    candidate = launch_dir() / (name if name.endswith(".toml") else f"{name}.toml")
    if candidate.is_file():
        return candidate
    raise ConfigError(f"launch file {name!r} not found (looked at {p} and {candidate}); shipped: "
                      f"{', '.join(sorted(f.name for f in launch_dir().glob('*.toml')))}")


def _check_words(command: list[str], role: str, where: str) -> None:
    """The command runs the role's sub-command, uses known placeholders and leaves the launcher's options alone.

    (That the options are ones the sub-command takes is checked by the command line,
    :func:`teleop.cli.launch.check_commands`, which has the sub-commands' parsers.)
    """
    expected = ROLE_COMMANDS[role]
    if command[0] != expected:
        raise ConfigError(f"{where} 'command': a {role} process runs {expected!r}, so the command must start with "
                          f"{expected!r}, got {command[0]!r}")
    for word in command:
        for _, name, _, _ in string.Formatter().parse(word):
            if name is not None and name not in PLACEHOLDERS:
                raise ConfigError(f"{where} 'command': unknown placeholder {{{name}}} in {word!r}; placeholders: "
                                  f"{', '.join('{' + p + '}' for p in PLACEHOLDERS)}")
        if word.split("=")[0] in LAUNCHER_OPTIONS:
            raise ConfigError(f"{where} 'command': {word.split('=')[0]} is set by the launcher; use the file's "
                              "[session], 'listen' and 'connect' keys instead")


def load_launch_file(path: str | Path) -> LaunchFile:
    """Parse and check a launch file; errors name the file, the entry and the key (module docstring)."""
    path = find_launch_file(str(path))
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text (UTF-8) file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    try:
        checked = _LaunchDoc.model_validate(doc)
    except ValidationError as exc:
        raise ConfigError(_message(path, exc)) from None
    procs = []
    keys = checked.security.keys
    for i, p in enumerate(checked.process):
        where = f"{path}: [[process]] #{i + 1} ({p.role})"
        _check_words(p.command, p.role, where)
        if p.listen not in ("auto", ""):
            check_endpoint(p.listen, f"{where} 'listen'")
        for ep in p.connect:
            check_endpoint(ep, f"{where} 'connect'")
        procs.append(ProcessSpec(p.role, list(p.command), p.listen, list(p.connect), p.until_exit, p.optional))
    check_secure(procs, keys, str(path))
    roles = [p.role for p in procs]
    if len(set(roles)) != len(roles):
        twice = sorted({r for r in roles if roles.count(r) > 1})
        raise ConfigError(f"{path}: each role may appear once; {', '.join(twice)} appear{'s' if len(twice) == 1 else ''} "
                          "more than once")
    check_endpoint(f"tcp/{checked.zenoh.host}:0", f"{path}: [zenoh] 'host'")
    links = [_link_spec(link, f"{path}: [[link]] #{i + 1}") for i, link in enumerate(checked.link)]
    for i in range(len(links)):
        check_links(procs, links[:i + 1], keys, f"{path}: [[link]] #{i + 1}")
    return LaunchFile(str(path), checked.session.name, checked.zenoh.host, checked.zenoh.multicast_scouting, procs,
                      keys, links)


def _link_pair(value: object, name: str, where: str) -> tuple:
    """A [[link]] key's (forward, backward) SI values: a number, or a [forward, backward] pair."""
    key, scale, unit = _PAIRS[name]
    what = f"{where} '{key}'"
    values = value if isinstance(value, list) else [value]
    if not 1 <= len(values) <= 2:
        raise ConfigError(f"{what}: a number (both directions) or [forward, backward], got {value!r}")
    si = [check_value(v, name, what, scale, unit) for v in values]
    return si[0], si[-1]


def _link_spec(link: _Link, where: str) -> LinkSpec:
    pairs = {name: _link_pair(getattr(link, key), name, where) for name, (key, _, _) in _PAIRS.items()}
    try:
        return LinkSpec(tuple(link.between), **pairs, udp=link.udp, after=link.after_s, seed=link.seed)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def check_links(procs: list[ProcessSpec], links: list[LinkSpec], keys: str | None, where: str) -> None:
    """The last of ``links`` fits the processes and the links before it: both roles exist and differ, one link per
    pair of roles, the second role listens, no UDP side in a secure session, and the two roles' commands leave
    the Zenoh configuration to the launcher (it turns gossip off for them, so that they never learn each other's
    real address and go round the link); ConfigError naming ``where`` otherwise."""
    if not links:
        return
    spec = links[-1]
    by_role = {p.role: p for p in procs}
    a, b = spec.between
    for role in (a, b):
        if role not in by_role:
            raise ConfigError(f"{where} 'between': no process has the role {role!r} (roles: {', '.join(by_role)})")
    if a == b:
        raise ConfigError(f"{where} 'between': a link joins two different roles, got {a!r} twice")
    if any({a, b} == set(other.between) for other in links[:-1]):
        raise ConfigError(f"{where} 'between': {a} and {b} already have a link (one link per pair of roles)")
    if not by_role[b].listen:
        raise ConfigError(f"{where} 'between': {b} has listen = \"\", so {a} cannot reach it through a link")
    if keys and spec.uses_udp:
        raise ConfigError(f"{where}: a secure session ([security] keys) cannot use a UDP link: Zenoh has no TLS over "
                          "UDP (loss and reordering need one); use delay, jitter, rate and stalls over TCP, or run "
                          "the session without keys")
    for role in (a, b):
        if any(w.split("=")[0] == "--zenoh-config" for w in by_role[role].command):
            raise ConfigError(f"{where}: the {role} process is at one end of a link, and its command gives "
                              "--zenoh-config: the launcher gives it a configuration of its own (gossip off, so "
                              "that it cannot go round the link)")
        if by_role[role].connect:
            raise ConfigError(f"{where}: the {role} process is at one end of a link and has connect = "
                              f"{by_role[role].connect}: another way out of it could go round the link; remove them")
    routers = [p.role for p in procs if p.role == "router" and p.role not in (a, b)]
    if routers:
        raise ConfigError(f"{where}: a router in the session would be joined to both {a} and {b} (the full mesh) and "
                          "could carry their traffic round the link; run the link's session without one")


#: roles that cannot join a secure session: a replay publishes a recording as its master and slave
INSECURE_ONLY = ("replay",)


def check_secure(procs: list[ProcessSpec], keys: str | None, where: str) -> None:
    """In a secure session (``keys``), the endpoints a file names are ``tls/`` ones and no process is one that
    cannot hold a role's certificate; ConfigError naming the entry otherwise."""
    if not keys:
        return
    for i, p in enumerate(procs):
        at = f"{where}: [[process]] #{i + 1} ({p.role})"
        if p.role in INSECURE_ONLY:
            raise ConfigError(f"{at}: a {p.role} process cannot join a secure session ([security] keys): it "
                              "publishes as master and slave; run it in a session of its own without keys")
        for key, eps in (("listen", [p.listen] if p.listen not in ("auto", "") else []), ("connect", p.connect)):
            for ep in eps:
                check_tls_endpoint(ep, f"{at} '{key}':")


def secured(lf: LaunchFile, keys: str | Path | None) -> LaunchFile:
    """``lf`` as a secure session with the certificates in ``keys`` (None: ``lf`` unchanged); checked like a
    file's ``[security]`` table."""
    if keys is None:
        return lf
    check_secure(lf.processes, str(keys), lf.path)
    for i in range(len(lf.links)):
        check_links(lf.processes, lf.links[:i + 1], str(keys), f"{lf.path}: link #{i + 1}")
    return dataclasses.replace(lf, keys=str(keys))


def with_link(lf: LaunchFile, spec: LinkSpec) -> LaunchFile:
    """``lf`` with one more impaired link (e.g. ``LinkSpec(between=("master", "slave"), delay=(d, d))``), checked
    like a file's ``[[link]]`` table."""
    links = [*lf.links, spec]
    check_links(lf.processes, links, lf.keys, f"{lf.path}: link between {' and '.join(spec.between)}")
    return dataclasses.replace(lf, links=links)


def with_observers(lf: LaunchFile, view: bool, record: str | None, foxglove: int | None = None,
                   ros2: str | None = None) -> LaunchFile:
    """Add the optional viewer, recorder, Foxglove server (on port ``foxglove``; 0: a free one) and ROS 2 bridge
    (joining the ROS router at endpoint ``ros2``, or none if "none"; ROS peers may also connect to it directly on a
    free loopback port, printed) processes."""
    procs = list(lf.processes)
    if record:
        procs.append(ProcessSpec("recorder", ["record", "-o", record], listen="auto", optional=True))
    if view:
        procs.append(ProcessSpec("viewer", ["view"], listen="auto", optional=True))
    if foxglove is not None:
        procs.append(ProcessSpec("foxglove", ["foxglove", "--port", str(int(foxglove))], listen="auto", optional=True))
    if ros2 is not None:
        procs.append(ProcessSpec("ros2", ["ros2-bridge", "--ros-connect", ros2, "--ros-listen", "tcp/127.0.0.1:0"],
                                 listen="auto", optional=True))
    return dataclasses.replace(lf, processes=procs)
