"""``palpate router``: a Zenoh router run from Python, for multi-machine sessions."""

from __future__ import annotations

import threading

from teleop.nodes.stop_signals import StopOnSignals
from teleop.transport.session import LinkAudit, ZenohOptions, open_session


def main(options: ZenohOptions) -> int:
    stop = threading.Event()
    # the session first: a stop signal during a Zenoh open that blocks still ends the process (default action)
    with open_session(options.config()) as session, StopOnSignals(stop):
        links = LinkAudit(session, secure=options.keys is not None)
        secure = f", secure session {options.session!r} (mutual TLS, access rules)" if options.keys else ""
        print(f"zenoh router {session.zid()} listening on {', '.join(options.listen) or 'the default endpoints'}"
              f"{secure}", flush=True)
        stop.wait()
        links.close()
    return 0
