"""``palpate router``: a Zenoh router run from Python, for multi-machine sessions."""

from __future__ import annotations

import signal
import threading

import zenoh

from teleop.transport.session import ZenohOptions


def main(options: ZenohOptions) -> int:
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    with zenoh.open(options.config()) as session:
        print(f"zenoh router {session.zid()} listening on {', '.join(options.listen) or 'the default endpoints'}", flush=True)
        stop.wait()
    return 0
