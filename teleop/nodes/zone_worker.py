"""The slave's zone worker: a :class:`classification.registry.ZoneRegistry` in a child process.

The registry (classification.registry) holds the zones explored so far:
each identification (both models), its class from the tissue library's
Gaussian naive Bayes classifier, and its comparison with the previous zone
and with every labelled one.  This module is only the plumbing around it.

:class:`ZoneWorker` runs a ZoneRegistry in a child process (spawned, at
normal scheduling priority, below the real-time loops) and talks to it over
a pipe.  Identification, classification and the JSON encoding of the
identification event (the whole pressing record, ~150 kB) take 5–20 ms of
Python and numpy; in a thread of the slave process they held the GIL the
1 kHz loop needs (a 150 kB ``json.dumps`` is one uninterruptible C call of
~5 ms).  In a child process they cost the loop nothing.

Shutdown: the child ignores SIGINT (a terminal's Ctrl-C reaches the whole
process group, and the slave, not the child, decides when the registry
stops); it ends on the slave's "stop" request or when the pipe closes (the
slave exited or was killed), and SIGTERM still ends it at once.
"""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing
import os
import signal
import sys
import threading
import time
from typing import TYPE_CHECKING

from device.errors import IdentificationError, PalpateError
from teleop.transport.query import error_doc, reply_doc
from teleop.transport.timing import helper_cpus, steady_allocator

if TYPE_CHECKING:
    from classification.registry import ZoneRegistry
    from teleop.control.palpation import PalpationResult

log = logging.getLogger("palpate.zones")

#: the pressing record's columns an identification event carries (not the joint log q, tau: 2.5× the size)
EVENT_RECORD_KEYS = ("t", "x", "v", "f", "f_desired")


def _identify(registry: ZoneRegistry, result: PalpationResult, label: str | None, position,
              t: float) -> tuple[dict, bytes, bytes]:
    """Identify, classify and register one palpation: (reply, reply JSON, event JSON)."""
    try:
        if not result.ok:
            raise IdentificationError(f"palpation aborted: {result.abort_reason}")
        entry = registry.add_press(result.record, result.x0, result.transient, label, position, result.summary(), t)
        reply = reply_doc(ok=True, zone=entry)
        event = reply_doc(type="identification", t=time.monotonic(), zone=entry, normal=list(result.normal),
                          x0=result.x0, transient=result.transient, t_contact=result.t_contact,
                          t_contact_clock="slave device time (s)",
                          record={k: result.record[k].tolist() for k in EVENT_RECORD_KEYS})
    except (PalpateError, ValueError) as exc:
        reply = error_doc(str(exc), palpation=result.summary())
        event = reply_doc(type="fault", t=time.monotonic(), error=str(exc))
    return reply, json.dumps(reply).encode(), json.dumps(event).encode()


def _compare(registry: ZoneRegistry, a: str, b: str) -> dict:
    """The zones comparison reply: :meth:`classification.registry.ZoneRegistry.compare` (KeyError for an unknown zone)."""
    return reply_doc(**registry.compare(a, b))


def serve_zones(conn, library_path: str | None) -> None:
    """The child process: answer (operation, arguments) requests on ``conn`` until "stop" or EOF.

    SIGINT is ignored (module docstring, "Shutdown"); a parent that has gone
    (EOF, or a broken pipe on a reply) ends the loop quietly.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # also inherited from ZoneWorker's start; set again here
    steady_allocator()   # every palpation's record arrives here pickled: large blocks, mapped and returned
    try:  # started under SCHED_OTHER (ZoneWorker); also below any nice level the parent fell back to
        os.nice(10)
    except (AttributeError, OSError):
        pass

    def send(item) -> bool:
        try:
            conn.send(item)
        except OSError:   # BrokenPipeError: the slave has gone
            return False
        return True

    try:
        from classification.registry import ZoneRegistry  # here, not in the parent: the slave never needs it

        registry = ZoneRegistry(library_path)
    except Exception as exc:  # a bad library: the parent raises it
        send(("error", exc))
        return
    if not send(("ok", {"library": registry.library_path})):
        return
    while True:
        try:
            op, args = conn.recv()
        except (EOFError, OSError):
            return
        if op == "stop":
            send(("ok", None))
            # nothing is left to write (the registry lives in memory, the reply is sent): end here rather than
            # through the interpreter's teardown, which at nice 10 beside two busy programs took 1.5-1.9 s
            # against 0.08 s on a quiet machine, and ZoneWorker.close() allows 2 s
            conn.close()
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(0)
        try:
            value = _identify(registry, *args) if op == "identify" else _compare(registry, *args)
            item = ("ok", value)
        except Exception as exc:
            item = ("error", exc)
        if not send(item):
            return


@contextlib.contextmanager
def _on_cpus(cpus: tuple[int, ...] | None):
    """Run the body (a child's start) with the calling thread on ``cpus``: a child inherits the affinity of the
    thread that starts it.  None: as it is."""
    if cpus is None:
        yield
        return
    before = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, cpus)
    except OSError:   # the CPUs are gone (a changed cpuset): start it where this thread runs
        yield
        return
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


@contextlib.contextmanager
def _sigint_ignored():
    """Start a child with SIGINT ignored: an ignored signal stays ignored across exec, so the spawned
    interpreter never installs its KeyboardInterrupt handler, even during its second of imports.

    Only the main thread can change a handler; elsewhere the child sets it itself (serve_zones).
    """
    try:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:   # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


class ZoneWorker:
    """A :class:`classification.registry.ZoneRegistry` in a child process; each call is a pipe round trip (thread-safe).

    Parameters
    ----------
    library_path : str, optional
        Tissue library JSON (default: the one shipped with palpate).  A
        library that cannot be loaded raises here, with the child's error.
    """

    def __init__(self, library_path: str | None = None) -> None:
        ctx = multiprocessing.get_context("spawn")   # never fork a process that runs Zenoh's threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=serve_zones, args=(child, library_path), name="palpate-zones", daemon=True)
        # the child must not die of a Ctrl-C (it runs at normal priority: the loops' real-time policy is
        # SCHED_RESET_ON_FORK, teleop.nodes.process.realtime_thread); a slave pinned with --cpus starts it on the
        # other CPUs, from its first instruction (its imports included)
        with _sigint_ignored(), _on_cpus(helper_cpus()):
            self._proc.start()
        child.close()
        self._lock = threading.Lock()
        self.library_path = self._receive()["library"]

    def _receive(self):
        try:
            status, value = self._conn.recv()
        except (EOFError, OSError) as exc:
            raise PalpateError(f"the zone worker process exited (exit code {self._proc.exitcode}): {exc!r}") from None
        if status == "error":
            raise value
        return value

    def _call(self, op: str, *args):
        with self._lock:
            try:
                self._conn.send((op, args))
            except (OSError, ValueError) as exc:
                raise PalpateError(f"the zone worker process is gone (exit code {self._proc.exitcode}): {exc!r}") from None
            return self._receive()

    def identify(self, result, label: str | None, position, t: float) -> tuple[dict, bytes, bytes]:
        """Identify and register a palpation (:class:`teleop.control.palpation.PalpationResult`).

        Returns (reply, reply as JSON bytes, event as JSON bytes): the reply
        holds the zone entry (``ok``) or the error; the event is the
        ``identification`` (with the pressing record) or ``fault`` event.
        """
        return self._call("identify", result, label, [float(v) for v in position], float(t))

    def compare(self, a: str, b: str) -> dict:
        """Compare two zones by id or label: the reply document of
        :meth:`classification.registry.ZoneRegistry.compare` (KeyError for an unknown zone)."""
        return self._call("compare", a, b)

    def close(self, timeout: float = 2.0) -> None:
        """Stop the child (terminate it if it does not stop within ``timeout`` s)."""
        if self._proc.is_alive():
            try:
                self._call("stop")
            except Exception:
                pass
            self._proc.join(timeout)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(timeout)
        self._conn.close()

    def __enter__(self) -> "ZoneWorker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
