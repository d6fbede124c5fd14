"""``palpate router``: a Zenoh router run from Python, for multi-machine sessions."""

from __future__ import annotations

import logging
import threading

from teleop.nodes.stop_signals import StopOnSignals
from teleop.transport.session import LinkAudit, ZenohOptions, open_session
from teleop.transport.timing import pin_process, prepare_realtime_process, service_threads_priority


def main(options: ZenohOptions, realtime: bool = True, cpus: tuple[int, ...] | None = None) -> int:
    """Route until SIGINT/SIGTERM.  With ``realtime`` (default), Zenoh's threads run at the priority they have
    in the master and the slave (SCHED_FIFO 5, teleop.transport.timing.service_threads_priority): between
    them, the router carries the samples the slave's watchdog waits for, and under the normal scheduler any
    ordinary program's load can delay them past the watchdog's timeout (a session through a router, pinned to
    one core, tripped it once while the operator's process ended).  ``cpus``: the whole process pinned to
    these CPUs (teleop.transport.timing.pin_process), e.g. beside the slave it serves."""
    stop = threading.Event()
    prepare_realtime_process()
    if cpus is not None:
        pin_process(cpus)   # before Zenoh's threads exist: they inherit it
    # the session first: a stop signal during a Zenoh open that blocks still ends the process (default action)
    with open_session(options.config()) as session, StopOnSignals(stop):
        links = LinkAudit(session, secure=options.keys is not None)
        got = service_threads_priority() if realtime else "default"   # every thread but this one (it only waits)
        secure = f", secure session {options.session!r} (mutual TLS, access rules)" if options.keys else ""
        print(f"zenoh router {session.zid()} listening on {', '.join(options.listen) or 'the default endpoints'}"
              f"{secure}", flush=True)   # the first line: launchers and tests wait for it
        logging.getLogger("palpate.router").info("Zenoh's threads: %s", got)
        stop.wait()
        links.close()
    return 0
