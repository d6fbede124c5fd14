"""Hosts on one machine for the tests: Linux network namespaces joined by veth pairs (root only).

Each namespace has a network stack of its own (interfaces, addresses,
routes, its own loopback), so processes in two namespaces talk only over
the veth link between them, as two hosts would over a cable:

- :func:`two_hosts`: namespaces A and B, one veth pair, one /30 subnet.
- :func:`three_hosts`: A, R and B in a line, veth pairs A–R and R–B in two
  /30 subnets, a route in A and in B towards the far subnet through R, and
  IPv4 forwarding off in R: a packet from A to B reaches R and is dropped
  there, so A and B can reach each other only through a process in R (a
  Zenoh router).

The names are unique per run (the process id and random hex), link names
stay within the kernel's 15 characters, and every namespace and link is
deleted at the end, also when the test fails.  The fixtures skip, with the
reason, where the tests are not root, where iproute2's ``ip`` is missing or
where ``ip netns add`` (or ``ip link add ... type veth``) fails.  The helpers
below run commands inside a namespace (``ip netns exec``; Python 3.11 has no
``os.setns``), say which namespace a process is in, try TCP connections from
a namespace, and start and stop a session's processes in their namespaces
(:class:`Processes`).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


def _skip_reason() -> str | None:
    """Why namespaces cannot be made here (None: they can be tried)."""
    if os.geteuid() != 0:
        return "needs root to create network namespaces (ip netns add); run the tests as root"
    if shutil.which("ip") is None:
        return "needs iproute2's ip command to create network namespaces (apt-get install iproute2)"
    return None


class Unsupported(Exception):
    """This machine cannot make namespaces or veth pairs (``ip netns add`` or ``ip link add`` failed)."""


def _ip_capability(*args: str) -> None:
    """``ip ARGS`` for a capability the machine may lack: its failure raises :class:`Unsupported`."""
    try:
        _ip(*args)
    except subprocess.CalledProcessError as exc:
        raise Unsupported(f"`ip {' '.join(args)}`: {exc.stderr.strip()}") from None


class TestBed:
    """The namespaces and veth pairs of one test; :meth:`close` deletes them all (idempotent)."""

    __test__ = False   # not a test class for pytest

    def __init__(self) -> None:
        self.tag = f"{os.getpid() % 10000}{uuid.uuid4().hex[:4]}"   # ≤ 8 characters: link names stay ≤ 15
        self.namespaces: list[str] = []
        self.links: list[str] = []     # veth ends created in the root namespace (gone once moved and deleted)

    def namespace(self, letter: str) -> str:
        """A new namespace ``pal<letter><tag>`` with its loopback up (it is down in a new namespace)."""
        name = f"pal{letter}{self.tag}"
        _ip_capability("netns", "add", name)
        self.namespaces.append(name)
        _ip("-n", name, "link", "set", "lo", "up")
        return name

    def veth(self, ns1: str, addr1: str, ns2: str, addr2: str, prefix: int = 30) -> tuple[str, str]:
        """A veth pair with one end in each namespace, ``addr1/prefix`` and ``addr2/prefix``, both up;
        returns the two link names."""
        n = len(self.links) // 2
        dev1, dev2 = f"v{n}a{self.tag}", f"v{n}b{self.tag}"
        self.links += [dev1, dev2]
        _ip_capability("link", "add", dev1, "type", "veth", "peer", "name", dev2)
        for ns, dev, addr in ((ns1, dev1, addr1), (ns2, dev2, addr2)):
            _ip("link", "set", dev, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{addr}/{prefix}", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
        return dev1, dev2

    def close(self) -> None:
        # deleting a namespace deletes the veth ends in it, and with one end the whole pair
        for ns in self.namespaces:
            subprocess.run(["ip", "netns", "del", ns], check=False, capture_output=True)
        for dev in self.links:   # a pair that never left the root namespace (a failure half-way)
            subprocess.run(["ip", "link", "del", dev], check=False, capture_output=True)
        self.namespaces, self.links = [], []


def _subnets(n: int) -> list[tuple[str, int]]:
    """``n`` /30 subnets in one 10.x.y.0/24 test range: (the first three octets, the subnet's last octet)."""
    rng = np.random.default_rng(os.getpid())
    base = f"10.{int(rng.integers(64, 250))}.{int(rng.integers(0, 250))}"
    return [(base, 4 * i) for i in range(n)]


def _build(make):
    """Run ``make(bed)`` on a new test bed; skip with the reason when namespaces or veth pairs cannot be made
    here (any other failure is the test bed's error, raised after everything made is deleted)."""
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    bed = TestBed()
    try:
        return bed, make(bed)
    except Unsupported as exc:
        bed.close()
        pytest.skip(f"cannot create network namespaces here: {exc}")
    except BaseException:
        bed.close()
        raise


@pytest.fixture
def two_hosts():
    """Two network namespaces joined by a veth pair: (namespace, address) of each end, in one 10.x /30."""
    def make(bed: TestBed):
        (net, o), = _subnets(1)
        a, b = bed.namespace("A"), bed.namespace("B")
        bed.veth(a, f"{net}.{o + 1}", b, f"{net}.{o + 2}")
        return (a, f"{net}.{o + 1}"), (b, f"{net}.{o + 2}")

    bed, hosts = _build(make)
    try:
        yield hosts
    finally:
        bed.close()


@dataclass(frozen=True)
class ThreeHosts:
    """Namespaces A, R and B in a line (see the module docstring)."""

    a: str            #: namespace A
    r: str            #: namespace R, between A and B (IPv4 forwarding off)
    b: str            #: namespace B
    a_addr: str       #: A's address on the A–R link
    r_a_addr: str     #: R's address on the A–R link
    r_b_addr: str     #: R's address on the R–B link
    b_addr: str       #: B's address on the R–B link


@pytest.fixture
def three_hosts():
    """Namespaces A, R, B: veth pairs A–R and R–B in two 10.x /30 subnets, A and B routed to each other
    through R, whose IPv4 forwarding is off (so only a process in R joins them)."""
    def make(bed: TestBed) -> ThreeHosts:
        (net, o1), (_, o2) = _subnets(2)
        a, r, b = bed.namespace("A"), bed.namespace("R"), bed.namespace("B")
        hosts = ThreeHosts(a, r, b, f"{net}.{o1 + 1}", f"{net}.{o1 + 2}", f"{net}.{o2 + 1}", f"{net}.{o2 + 2}")
        bed.veth(a, hosts.a_addr, r, hosts.r_a_addr)
        bed.veth(r, hosts.r_b_addr, b, hosts.b_addr)
        # routes through R, so that what stops A's packets to B is R not forwarding them, not a missing route
        _ip("-n", a, "route", "add", f"{net}.{o2}/30", "via", hosts.r_a_addr)
        _ip("-n", b, "route", "add", f"{net}.{o1}/30", "via", hosts.r_b_addr)
        forward_off = "open('/proc/sys/net/ipv4/ip_forward', 'w').write('0')"
        subprocess.run(in_namespace(r, [sys.executable, "-c", forward_off]), check=True, capture_output=True, text=True)
        return hosts

    bed, hosts = _build(make)
    try:
        yield hosts
    finally:
        bed.close()


# ---------------------------------------------------------------- helpers
def in_namespace(ns: str, cmd: list[str]) -> list[str]:
    """``cmd`` run inside namespace ``ns`` (``ip`` execs it: the process id is the command's own)."""
    return ["ip", "netns", "exec", ns, *cmd]


def namespace_of(pid: int) -> str:
    """The name of the network namespace process ``pid`` is in ("" for the root namespace or an unnamed one)."""
    return subprocess.run(["ip", "netns", "identify", str(pid)], check=True, capture_output=True,
                          text=True).stdout.strip()


def net_namespace_inode(pid: int | str = "self") -> int:
    """The inode of the network namespace of process ``pid``: equal for two processes in one namespace."""
    return os.stat(f"/proc/{pid}/ns/net").st_ino


def entered_namespace(p: subprocess.Popen, guard: float = 30.0) -> str:
    """The name of the namespace a process started with :func:`in_namespace` runs in, once ``ip netns exec``
    has entered it (until then it is still in the root namespace; ``guard`` s: a hang guard)."""
    root = net_namespace_inode()
    t_end = time.monotonic() + guard
    while net_namespace_inode(p.pid) == root:
        assert p.poll() is None, f"process {p.pid} ended (status {p.returncode}) before it entered a namespace"
        assert time.monotonic() < t_end, f"process {p.pid} still in the root network namespace after {guard:g} s"
        time.sleep(0.05)
    return namespace_of(p.pid)


def ip_forward(ns: str) -> str:
    """The value of net.ipv4.ip_forward inside namespace ``ns`` ("0" or "1")."""
    code = "print(open('/proc/sys/net/ipv4/ip_forward').read().strip())"
    return subprocess.run(in_namespace(ns, [sys.executable, "-c", code]), check=True, capture_output=True,
                          text=True).stdout.strip()


def addresses(ns: str | None = None) -> set[str]:
    """The IPv4 addresses of every interface of namespace ``ns`` (None: the root namespace)."""
    out = subprocess.run(["ip", *(["-n", ns] if ns else []), "-j", "addr", "show"], check=True,
                         capture_output=True, text=True).stdout
    return {a["local"] for link in json.loads(out) for a in link.get("addr_info", []) if a.get("family") == "inet"}


_CONNECT = """
import socket, sys
try:
    socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=float(sys.argv[3])).close()
    print("connected")
except OSError as exc:
    print(type(exc).__name__)
"""


def tcp_connect(ns: str | None, host: str, port: int, timeout: float = 2.0) -> str:
    """Try a TCP connection from namespace ``ns`` (None: the root namespace) to ``host:port``: "connected", or
    the error's class name (ConnectionRefusedError, TimeoutError, OSError for an unreachable network, ...)."""
    cmd = [sys.executable, "-c", _CONNECT, host, str(port), str(timeout)]
    out = subprocess.run(in_namespace(ns, cmd) if ns else cmd, check=True, capture_output=True, text=True,
                         timeout=timeout + 30)
    return out.stdout.strip()


_LISTEN = """
import socket, sys
s = socket.create_server((sys.argv[1], 0))
print(s.getsockname()[1], flush=True)
sys.stdin.read()
"""


@contextlib.contextmanager
def tcp_listener(ns: str, host: str):
    """A TCP listener on ``host`` inside namespace ``ns`` while the context lasts; yields its port."""
    p = subprocess.Popen(in_namespace(ns, [sys.executable, "-c", _LISTEN, host]), stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline()
        assert line.strip().isdigit(), f"the listener in {ns} failed: {line}{p.stderr.read()}"
        yield int(line)
    finally:
        p.stdin.close()
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def wait_connectable(ns: str, host: str, port: int, guard: float = 60.0, procs: dict | None = None) -> None:
    """Wait until ``host:port`` accepts a TCP connection from namespace ``ns`` (``guard`` s: a hang guard;
    fails at once when one of ``procs`` has ended)."""
    t_end = time.monotonic() + guard
    while (outcome := tcp_connect(ns, host, port, timeout=1.0)) != "connected":
        ended = {r: p.returncode for r, p in (procs or {}).items() if p.poll() is not None}
        assert not ended, f"ended before {host}:{port} listened: {ended}"
        assert time.monotonic() < t_end, f"{host}:{port} never accepted a connection from {ns}: {outcome}"
        time.sleep(0.2)


class Processes:
    """Processes started in namespaces, each in a process group of its own, output to one log file.

    :meth:`stop` ends them in the given order (SIGINT to the whole group,
    then SIGKILL after ``grace`` s), as the launcher does: the slave first,
    so it comes to rest while its master still streams.
    """

    def __init__(self, log_path: Path, cwd: Path) -> None:
        self.log_path = log_path
        self.log = open(log_path, "w")  # noqa: SIM115  (closed by stop())
        self.cwd = cwd
        self.procs: dict[str, subprocess.Popen] = {}
        # the children end when this process dies (teleop.nodes.supervised): `ip netns exec` execs the command,
        # so this process is its parent
        from teleop.nodes.supervised import SUPERVISOR_ENV

        self.env = dict(os.environ, NO_COLOR="1", PYTHONUNBUFFERED="1", **{SUPERVISOR_ENV: str(os.getpid())})

    def start(self, role: str, ns: str, cmd: list[str]) -> subprocess.Popen:
        p = subprocess.Popen(in_namespace(ns, cmd), stdout=self.log, stderr=subprocess.STDOUT, cwd=self.cwd,
                             env=self.env, start_new_session=True)
        self.procs[role] = p
        return p

    def failed(self) -> dict[str, int]:
        """The processes that have ended with a non-zero status: role -> status."""
        return {r: p.returncode for r, p in self.procs.items() if p.poll() is not None and p.returncode != 0}

    def wait(self, role: str, guard: float) -> int:
        """Wait for ``role`` to end (``guard`` s: a hang guard); fail as soon as another process fails."""
        t_end = time.monotonic() + guard
        p = self.procs[role]
        while p.poll() is None:
            others = {r: c for r, c in self.failed().items() if r != role}
            assert not others, f"{others} failed before {role} ended; log: {self.log_path}"
            assert time.monotonic() < t_end, f"{role} still running after {guard:g} s; log: {self.log_path}"
            time.sleep(0.1)
        return p.returncode

    def stop(self, order: list[str], grace: float = 10.0) -> None:
        for role in [*order, *(r for r in self.procs if r not in order)]:
            p = self.procs.get(role)
            if p is None:
                continue
            for sig in (signal.SIGINT, signal.SIGKILL):
                try:
                    os.killpg(p.pid, sig)   # the whole group: the slave's zone worker too
                except ProcessLookupError:
                    break
                try:
                    p.wait(timeout=grace)
                    break
                except subprocess.TimeoutExpired:
                    continue
            if p.poll() is None:
                p.wait()
        self.log.close()
