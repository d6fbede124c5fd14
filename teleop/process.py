"""Running a control-loop node (master, slave) as an OS process.

The common lifecycle: real-time scheduling before Zenoh creates its threads,
``with zenoh.open(conf) as session``, SIGINT/SIGTERM stop the loop cleanly,
the device is connected for the loop's lifetime (torques zeroed and drives
disabled on the way out, whatever happens), the node's declarations are
undone and its statistics written.
"""

from __future__ import annotations

import json
import signal
from typing import Callable

import zenoh

from device.base import Device

from .session import ZenohOptions
from .timing import prepare_realtime_process


def serve(options: ZenohOptions, make_node: Callable[[zenoh.Session], object], device: Device,
          duration: float | None = None, stats_path: str | None = None, realtime: bool = True):
    """Run ``make_node(session)``'s loop until a signal or ``duration``; returns the node.

    The node provides ``declare()``, ``run(duration)``, ``stop()``,
    ``undeclare()``, ``report()`` and a ``stats`` dict.
    """
    scheduling = prepare_realtime_process() if realtime else "default"
    with zenoh.open(options.config()) as session:
        node = make_node(session)
        node.stats["scheduling"] = scheduling
        signal.signal(signal.SIGINT, lambda *_: node.stop())
        signal.signal(signal.SIGTERM, lambda *_: node.stop())
        node.declare()
        try:
            with device:
                node.run(duration)
        finally:
            node.undeclare()
            if stats_path:
                with open(stats_path, "w") as fh:
                    json.dump(node.report(), fh, indent=2)
    return node
