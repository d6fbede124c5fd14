"""What the viewer knows of the session: the newest sample of each stream and the newest query replies.

Zenoh callbacks decode each stream's newest sample into a
:class:`teleop.transport.protocol.Inbox` (microseconds, on Zenoh's threads);
a poller thread asks ``sim/scene`` (every ``scene_retry`` s until it
answers) and ``slave/zones`` (every ``zones_period`` s) with
:func:`teleop.transport.query.try_ask`, and hands the replies over through a
queue.  The drawing thread only reads: :meth:`SessionFeed.snapshot` and
:meth:`QueryPoller.drain`.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from teleop.transport import protocol as P
from teleop.transport.query import try_ask
from teleop.transport.session import undeclare_all

#: an estimate, truth or master sample older than this is not drawn, s
STALE_AFTER = 0.5
#: how long one query waits for its reply, s
QUERY_TIMEOUT = 0.5
#: the streams the viewer subscribes to: key under palpate/<session>/, message type
STREAMS = (("slave/state", P.MsgType.SLAVE_STATE), ("master/state", P.MsgType.MASTER_STATE),
           ("slave/estimate", P.MsgType.ESTIMATE), ("sim/truth", P.MsgType.TRUTH))


@dataclass
class ViewerState:
    """What the live viewer saw (returned by :func:`teleop.viewer.app.main`)."""

    frames: int = 0
    scene: bool = False
    zones_polls: int = 0
    received: dict = field(default_factory=dict)   # stream -> samples accepted


@dataclass(frozen=True)
class Snapshot:
    """The newest drawable state (None: not received, or stale)."""

    slave_q: np.ndarray | None = None   # (3,) rad; the last one however old (the arm stays where it was)
    master_q: np.ndarray | None = None  # (3,) rad
    f_est: np.ndarray | None = None     # (3,) N, F̂_e of slave/estimate
    f_true: np.ndarray | None = None    # (3,) N, sim/truth
    p_true: np.ndarray | None = None    # (3,) m, sim/truth tip position


class SessionFeed:
    """One :class:`~teleop.transport.protocol.Inbox` per stream of :data:`STREAMS`, fed by Zenoh subscribers."""

    def __init__(self, session: str) -> None:
        self.session = session
        self.inboxes = {name: P.Inbox(t, name) for name, t in STREAMS}
        self._subs: list = []

    def subscribe(self, z) -> None:
        """Declare the subscribers on the open Zenoh session ``z``."""
        self._subs = [z.declare_subscriber(P.key(self.session, *name.split("/")), box.on_sample)
                      for name, box in self.inboxes.items()]

    def close(self) -> None:
        undeclare_all(*self._subs)
        self._subs = []

    def received(self) -> dict[str, int]:
        """Samples accepted per stream."""
        return {n: b.stats.accepted for n, b in self.inboxes.items()}

    def snapshot(self, now: float | None = None) -> Snapshot:
        """The newest samples at ``now`` (monotonic s; default: the current time)."""
        now = time.monotonic() if now is None else now

        def fresh(name):
            msg, rx = self.inboxes[name].latest()
            return msg if msg is not None and now - rx < STALE_AFTER else None

        sl, _ = self.inboxes["slave/state"].latest()
        ma, est, tr = fresh("master/state"), fresh("slave/estimate"), fresh("sim/truth")
        return Snapshot(slave_q=None if sl is None else sl.field("q"),
                        master_q=None if ma is None else ma.field("q"),
                        f_est=None if est is None else est.field("f"),
                        f_true=None if tr is None else tr.field("f_true"),
                        p_true=None if tr is None else tr.field("p_tip"))


class QueryPoller:
    """A thread asking ``sim/scene`` until it answers and ``slave/zones`` periodically.

    Parameters
    ----------
    z : zenoh.Session
    session : str
    zones_period, scene_retry : s
    """

    def __init__(self, z, session: str, zones_period: float = 1.0, scene_retry: float = 1.0) -> None:
        self.z = z
        self.keys = P.Keys(session)
        self.zones_period, self.scene_retry = zones_period, scene_retry
        self.have_scene = threading.Event()   # set by the drawing thread once a scene reply was drawn
        self.stop = threading.Event()
        self._replies: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="view-poll", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self, timeout: float = 2.0) -> None:
        self.stop.set()
        self._thread.join(timeout=timeout)

    def _run(self) -> None:
        next_scene = next_zones = 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            if not self.have_scene.is_set() and now >= next_scene:
                next_scene = now + self.scene_retry
                doc = try_ask(self.z, self.keys.scene, QUERY_TIMEOUT)
                if doc is not None:
                    self._replies.put(("scene", doc))
            if now >= next_zones:
                next_zones = now + self.zones_period
                doc = try_ask(self.z, self.keys.zones, QUERY_TIMEOUT)
                if doc is not None:
                    self._replies.put(("zones", doc))
            self.stop.wait(0.05)

    def drain(self) -> list[tuple[str, dict]]:
        """The replies received since the last call, oldest first: ("scene" | "zones", document)."""
        out = []
        while True:
            try:
                out.append(self._replies.get_nowait())
            except queue.Empty:
                return out
