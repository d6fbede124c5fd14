"""``palpate launch FILE``: start and supervise the processes of a launch file.

A launch file (TOML, see launch/ and :mod:`teleop.nodes.launch_file`, which
checks it) names a session and lists processes.

Each process runs ``python -m teleop.cli <command> --session S --listen …
--connect …`` (a full mesh between the file's processes, so no router is
needed on one machine).  ``{seed}``, ``{run_dir}`` and ``{session}`` in a
command are replaced.  Output lines are prefixed with the role.  All
processes stop together (all but the master first, so the slave comes to
rest while its master still streams; then SIGINT, SIGTERM and SIGKILL) when one fails, when an ``until_exit`` process ends, or on Ctrl-C,
SIGTERM or SIGHUP; and each process ends by itself (SIGTERM from the kernel)
when the supervisor dies, even by SIGKILL (:mod:`teleop.nodes.supervised`).

A launch file's ``[[link]]`` (:class:`~teleop.nodes.launch_file.LinkSpec`)
puts an impaired link between two roles: one more process, ``palpate link``
(role "link"; with a UDP side a second, "link-udp"), starts first and stops
last; the first role connects to the link instead of the second, the second
does not connect to the first, both run with gossip off (so neither learns
the other's address from a third peer), and the other processes keep the
full mesh (docs/network.md).

Shutdown: each process runs in a process group of its own (a terminal's
Ctrl-C reaches the supervisor only, which then stops the processes
together); the signals go to the whole group, so a process's children (the
slave's zone worker) are included, and a process counts as stopped when its
whole group has gone.  From :meth:`Supervisor.start` until the end of
:meth:`Supervisor.stop`, SIGINT, SIGTERM and SIGHUP of the supervisor (in
its main thread) stop the session: :meth:`Supervisor.wait` returns 128 +
the signal's number; outside ``wait`` a SIGINT raises KeyboardInterrupt as
usual and a SIGTERM or SIGHUP too (so the caller unwinds), and a signal
during :meth:`Supervisor.stop` does not interrupt it.  A supervisor that
exits without stopping its processes (an exception past ``start``) stops
them at interpreter exit.
"""

from __future__ import annotations

import atexit
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from device.errors import ConfigError
from teleop.nodes.launch_file import (  # noqa: F401  (the launcher's public names, re-exported)
    LaunchFile,
    LinkSpec,
    ProcessSpec,
    find_launch_file,
    launch_dir,
    load_launch_file,
    secured,
    with_link,
    with_observers,
)
from teleop.nodes.supervised import SUPERVISOR_ENV
from teleop.transport.link import link_arguments
from teleop.transport.session import free_port

#: a launch file's role -> the certificate it presents by default (otherwise the role's own)
CERTIFICATE = {"foxglove": "bridge", "ros2": "bridge"}
#: roles stopped after the others (the slave comes to rest while its master still streams)
STOP_LAST = ("master",)
#: the supervisor's signals that stop the session
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
#: the Zenoh configuration of the two roles at the ends of a link: gossip off, so that neither learns the other's
#: real locators from a third peer and dials round the link (the launch file's full mesh needs no gossip)
LINK_ZENOH_CONFIG = {"scouting": {"gossip": {"enabled": False}}}


class Supervisor:
    """Runs a launch file's processes and stops them together."""

    def __init__(self, lf: LaunchFile, seed: int = 0, run_dir: str | Path | None = None, extra: dict | None = None,
                 session: str | None = None, stream=None) -> None:
        self.lf = lf
        self.session = session or (lf.session if lf.session != "auto" else f"run{os.getpid()}x{int(time.time() * 1e3) % 100000}")
        self.seed = seed
        self.run_dir = Path(run_dir or ".")
        self.extra = extra or {}   # role -> extra argument list
        self.stream = stream or sys.stdout
        self.procs: dict[str, subprocess.Popen] = {}
        self._threads = []
        self._lock = threading.Lock()
        self._signalled: int | None = None   # the stop signal received, if any
        self._in_wait = False
        self._stopping = False
        self._saved_handlers: dict[int, object] = {}

    def endpoints(self) -> dict[str, str]:
        """Each process's listen endpoint ("auto" resolved to a free port once per supervisor)."""
        if getattr(self, "_eps", None) is not None:
            return self._eps
        eps = {}
        for p in self.lf.processes:
            if p.listen == "auto":
                eps[p.role] = f"{self.lf.scheme}/{self.lf.host}:{free_port(self.lf.host)}"
            elif p.listen:
                eps[p.role] = p.listen
        self._eps = eps
        return eps

    def _reachable(self, ep: str) -> str:
        """``ep`` with a wildcard host (0.0.0.0) replaced by the file's host, for connecting to it."""
        scheme, _, address = ep.partition("/")
        return f"{scheme}/{self.lf.host}{address[7:]}" if address.startswith("0.0.0.0:") else ep

    def links(self) -> list[dict]:
        """The link processes (ports chosen once per supervisor): for each ``[[link]]`` a TCP one (role "link",
        then "link-2", ...) and, with a UDP side, a UDP one ("link-udp", ...).

        Each is a dict: ``role``, ``between`` (first, second), ``scheme``, ``listen`` (the link's endpoint),
        ``to`` (the second role's), ``connect`` (what the first role connects to instead of the second),
        ``forward`` and ``backward`` (:class:`~teleop.transport.link.Impairment`), ``seed`` and ``stats`` (its
        statistics file).  With a UDP side, the second role also listens on the UDP link's ``to``.
        """
        if getattr(self, "_links", None) is not None:
            return self._links
        eps = self.endpoints()
        host = self.lf.host
        out = []
        for i, spec in enumerate(self.lf.links):
            first, second = spec.between
            name = "link" if i == 0 else f"link-{i + 1}"
            port = free_port(host)
            fwd, bwd = spec.impairments(udp=False)
            out.append({"role": name, "between": (first, second), "scheme": "tcp", "listen": f"tcp/{host}:{port}",
                        "to": "tcp/" + self._reachable(eps[second]).partition("/")[2],
                        "connect": f"{self.lf.scheme}/{host}:{port}", "forward": fwd, "backward": bwd,
                        "seed": spec.seed, "stats": str(self.run_dir / f"{name}.json")})
            if spec.uses_udp:
                port, target = free_port(host, socket.SOCK_DGRAM), free_port(host, socket.SOCK_DGRAM)
                fwd, bwd = spec.impairments(udp=True)
                out.append({"role": f"{name}-udp", "between": (first, second), "scheme": "udp",
                            "listen": f"udp/{host}:{port}", "to": f"udp/{host}:{target}",
                            "connect": f"udp/{host}:{port}", "forward": fwd, "backward": bwd, "seed": spec.seed + 1,
                            "stats": str(self.run_dir / f"{name}-udp.json")})
        self._links = out
        return out

    @property
    def link_zenoh_config(self) -> Path:
        """The Zenoh configuration file of the roles at the ends of a link (:data:`LINK_ZENOH_CONFIG`), written
        by :meth:`start`."""
        return (self.run_dir / "zenoh-link-ends.json5").resolve()

    def commands(self) -> dict[str, list[str]]:
        """Each process's command line, the link processes first (role -> argument list)."""
        eps = self.endpoints()
        links = self.links()
        ends = {role for link in links for role in link["between"]}
        subst = {"seed": str(self.seed), "run_dir": str(self.run_dir), "session": self.session}
        out = {}
        for link in links:   # not Zenoh peers: no session, no endpoints of their own
            out[link["role"]] = [sys.executable, "-m", "teleop.cli", "link", "--listen", link["listen"], "--to",
                                 link["to"], *link_arguments(link["forward"], link["backward"]), "--seed",
                                 str(link["seed"]), "--stats", link["stats"], *self.extra.get(link["role"], [])]
        for p in self.lf.processes:
            cmd = [c.format(**subst) for c in p.command]
            args = [sys.executable, "-m", "teleop.cli", *cmd, "--session", self.session]
            if self.lf.keys:
                args += ["--keys", str(Path(self.lf.keys).resolve())]
            if p.role in eps:
                args += ["--listen", eps[p.role]]
            for link in links:   # the second role of a link with a UDP side listens on UDP too
                if link["scheme"] == "udp" and link["between"][1] == p.role:
                    args += ["--listen", link["to"]]
            for role, ep in eps.items():
                if role == p.role:
                    continue
                through = [link["connect"] for link in links if link["between"] == (p.role, role)]
                if through:          # the first role reaches the second through the link only
                    for via in through:
                        args += ["--connect", via]
                elif not any(link["between"] == (role, p.role) for link in links):   # the second: no bypass
                    args += ["--connect", self._reachable(ep)]
            for ep in p.connect:
                args += ["--connect", ep]
            if self.lf.multicast_scouting:
                args.append("--multicast-scouting")
            if p.role in ends:
                args += ["--zenoh-config", str(self.link_zenoh_config)]
            args += self.extra.get(p.role, [])
            out[p.role] = args
        return out

    def _pump(self, role: str, pipe) -> None:
        width = max(len(r) for r in [*(p.role for p in self.lf.processes), *(link["role"] for link in self.links())])
        for line in iter(pipe.readline, ""):
            with self._lock:
                self.stream.write(f"[{role:>{width}}] {line}")
                self.stream.flush()
        pipe.close()

    # ------------------------------------------------------------ signals
    def _on_signal(self, signum, frame) -> None:
        first = self._signalled is None
        self._signalled = self._signalled or signum
        if self._in_wait or self._stopping:
            return             # wait() sees the flag; stop() goes on with its own schedule
        if first:              # elsewhere: unwind the caller (whose finally or atexit stops the processes)
            raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")

    def _install_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread() or self._saved_handlers:
            return
        for sig in STOP_SIGNALS:
            self._saved_handlers[sig] = signal.signal(sig, self._on_signal)

    def _restore_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for sig, handler in self._saved_handlers.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)
        self._saved_handlers = {}

    def check_keys(self) -> None:
        """In a secure session, every process's certificate is usable (ConfigError naming the first that is not,
        before anything starts)."""
        if not self.lf.keys:
            return
        from teleop.security.keys import identity

        if not Path(self.lf.keys).is_dir():
            raise ConfigError(f"{self.lf.path}: a secure session needs its certificates in {self.lf.keys}/, and "
                              f"there is no such folder: make them with `palpate keys init {self.lf.keys} --host "
                              "HOST ...` (docs/security.md), give another with --keys DIR, or run an insecure "
                              "variant (e.g. master-insecure) on a closed bench")
        for p in self.lf.processes:
            words = p.command
            given = [w.partition("=")[2] for w in words if w.startswith("--cert=")]
            given += [words[i + 1] for i, w in enumerate(words[:-1]) if w == "--cert"]
            name = given[-1] if given else CERTIFICATE.get(p.role, p.role)
            identity(self.lf.keys, name)

    def write_endpoints(self) -> Path:
        """``run_dir/endpoints.json``: the session's name, whether it is secure (and where its certificates are),
        and each role's listen endpoint, for a client that joins the session from outside."""
        doc = {"session": self.session, "secure": bool(self.lf.keys),
               "keys": str(Path(self.lf.keys).resolve()) if self.lf.keys else None,
               "endpoints": self.endpoints(),
               "links": [{"role": link["role"], "between": list(link["between"]), "listen": link["listen"],
                          "to": link["to"], "impairments": {"forward": link["forward"].describe(),
                                                            "backward": link["backward"].describe()},
                          "stats": link["stats"]} for link in self.links()]}
        self.run_dir.mkdir(parents=True, exist_ok=True)
        path = self.run_dir / "endpoints.json"
        path.write_text(json.dumps(doc, indent=2) + "\n")
        if self.links():
            self.link_zenoh_config.write_text(json.dumps(LINK_ZENOH_CONFIG, indent=2) + "\n")
        return path

    # ------------------------------------------------------------ processes
    def start(self) -> None:
        """Start the processes (each in a process group of its own) and the threads that relay their output;
        first check the certificates of a secure session and write ``endpoints.json`` in the run folder."""
        self.check_keys()
        self.write_endpoints()
        self._install_signal_handlers()
        atexit.register(self.stop)
        env = dict(os.environ, PYTHONUNBUFFERED="1", **{SUPERVISOR_ENV: str(os.getpid())})
        for role, args in self.commands().items():
            proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                                    start_new_session=True)
            self.procs[role] = proc
            t = threading.Thread(target=self._pump, args=(role, proc.stdout), daemon=True)
            t.start()
            self._threads.append(t)

    @staticmethod
    def _group_alive(p: subprocess.Popen) -> bool:
        """The process, or another member of its process group (its children), is still running."""
        if p.poll() is None:
            return True
        try:
            os.killpg(p.pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True

    def _escalate(self, procs: list[subprocess.Popen], grace: float) -> None:
        """SIGINT, then SIGTERM, then SIGKILL to the process groups of ``procs`` that are alive, until each has gone
        (``grace`` s after SIGINT, 2 s after each of the others)."""
        for sig, wait in ((signal.SIGINT, grace), (signal.SIGTERM, 2.0), (signal.SIGKILL, 2.0)):
            alive = [p for p in procs if self._group_alive(p)]
            if not alive:
                break
            for p in alive:
                try:
                    os.killpg(p.pid, sig)
                except (ProcessLookupError, PermissionError):
                    pass
            t_end = time.monotonic() + wait
            while time.monotonic() < t_end and any(self._group_alive(p) for p in alive):
                time.sleep(0.05)

    def stop(self, grace: float = 4.0) -> None:
        """Everyone but the master and the links first (SIGINT; up to 2 s for the slave: its loop ends, torques
        zeroed, drives disabled), then everyone but the links: SIGINT, then SIGTERM, then SIGKILL (whole process
        groups, until each has gone); then the links the same way.

        The master stops last so that the slave never sees its master go
        silent while it still drives the arm; the operator stops with the
        slave (so it does not take the slave's leaving for a failure); the
        links carry the master's stream until it has stopped.  Takes at most
        ``grace`` + 6 s, + 6 s with links (+ 1 s for the output threads);
        idempotent.
        """
        self._stopping = True
        link_roles = {link["role"] for link in self.links()}
        try:
            first = {r: p for r, p in self.procs.items()
                     if r not in STOP_LAST and r not in link_roles and self._group_alive(p)}
            for p in first.values():
                try:
                    os.killpg(p.pid, signal.SIGINT)
                except (ProcessLookupError, PermissionError):
                    pass
            slaves = [p for r, p in first.items() if r == "slave"]
            t_end = time.monotonic() + 2.0
            while time.monotonic() < t_end and any(self._group_alive(p) for p in slaves):
                time.sleep(0.02)
            self._escalate([p for r, p in self.procs.items() if r not in link_roles], grace)
            self._escalate([p for r, p in self.procs.items() if r in link_roles], 2.0)
            for t in self._threads:
                t.join(timeout=1.0)
        finally:
            self._stopping = False
            atexit.unregister(self.stop)
            self._restore_signal_handlers()

    def wait(self, timeout: float | None = None) -> int:
        """Supervise until an until_exit process ends, one fails, or ``timeout`` (s); then stop all.

        Returns 0 on success, else the failing process's code (124 on timeout; 128 + the signal's
        number when a stop signal ended the session: 130 on Ctrl-C, 143 on SIGTERM).
        """
        until = {p.role for p in self.lf.processes if p.until_exit}
        optional = {p.role for p in self.lf.processes if p.optional}
        t_end = None if timeout is None else time.monotonic() + timeout
        code = 0
        self._in_wait = True
        try:
            while True:
                if self._signalled is not None:
                    name = signal.Signals(self._signalled).name
                    self.stream.write(f"[launch] {'interrupted' if name == 'SIGINT' else name}: stopping everything\n")
                    code = 128 + self._signalled
                    break
                done = {r: p.poll() for r, p in self.procs.items() if p.poll() is not None}
                failed = {r: c for r, c in done.items() if c != 0 and r not in optional}
                if failed:
                    role, code = next(iter(failed.items()))
                    self.stream.write(f"[launch] {role} exited with status {code}: stopping everything\n")
                    break
                if until and until <= set(done):
                    break
                if not until and set(done) >= {p.role for p in self.lf.processes}:   # the links never end alone
                    break
                if any(r in done for r in self.procs if r not in until and r not in optional) and until:
                    role = next(r for r in done if r not in until and r not in optional)
                    self.stream.write(f"[launch] {role} ended before the session did: stopping everything\n")
                    code = 1
                    break
                if t_end is not None and time.monotonic() > t_end:
                    self.stream.write("[launch] time limit reached: stopping everything\n")
                    code = 124
                    break
                time.sleep(0.05)
        except KeyboardInterrupt:   # no handler of ours (not the main thread), or one installed by the caller
            self.stream.write("[launch] interrupted: stopping everything\n")
            code = 130
        finally:
            self._in_wait = False
            self.stop()
        return code
