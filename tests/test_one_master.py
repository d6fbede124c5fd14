"""One master per session: the slave follows the master-state samples of one publisher, told apart by the source id
each sample carries as its Zenoh attachment (docs/protocol.md, "Source id").

The unit tests feed an Inbox fake samples (real ``zenoh.ZBytes`` payloads and attachments) on a fake clock; the
live ones run a real master and slave on loopback (tests/test_teleop.py's Harness) and publish a second master's
valid samples from the test's own Zenoh session.
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from typing import NamedTuple

import numpy as np
import zenoh
from test_teleop import Harness, _silence_ms

from teleop.control.watchdog import Watchdog
from teleop.transport import protocol as P

MS = 1e-3


class FakeSample(NamedTuple):
    payload: zenoh.ZBytes
    attachment: zenoh.ZBytes | None


class FakeRing:
    """Stands in for a subscriber with a ring channel (``try_recv``)."""

    def __init__(self) -> None:
        self.samples: list[FakeSample] = []

    def try_recv(self):
        return self.samples.pop(0) if self.samples else None


def master_state(seq: int, q, t: float = 1.0) -> bytes:
    return P.encode(P.MsgType.MASTER_STATE, seq % 2**32, t, [*q] + [0.0] * 9)


def sample(seq: int, q, source: bytes | None) -> FakeSample:
    return FakeSample(zenoh.ZBytes(master_state(seq, q)), None if source is None else zenoh.ZBytes(source))


# ---------------------------------------------------------------- unit
def test_the_first_source_locks_the_inbox_and_others_are_refused_and_counted():
    rng = np.random.default_rng(13)
    inbox = P.Inbox(P.MsgType.MASTER_STATE, "master state", single_source=True, sender="master")
    changes, refusals = [], []
    inbox.on_source(lambda old, new: changes.append((old, new)))
    inbox.on_foreign(lambda *args: refusals.append(args))
    ring = FakeRing()
    a, b = b"a" * 32, b"b" * 32
    qa, qb = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
    t0 = time.monotonic()
    for k in range(200):
        ring.samples.append(sample(k, qa, a))
        ring.samples.append(sample(k + 7, qb, b))        # ahead of a's numbering, as an intruder would be
        if k % 10 == 0:
            ring.samples.append(sample(k + 9, qb, None))  # no attachment
        if k % 20 == 0:
            ring.samples.append(sample(k + 9, qb, b"x" * (P.MAX_SOURCE_ID + 1)))   # an id too long to be one
        inbox.poll(ring)
        msg, _ = inbox.latest()
        assert msg.seq == k and np.array_equal(msg.field("q"), qa)   # never b's value, at any point
    s = inbox.stats
    assert inbox.source == a and s.source == a.decode()
    assert changes == [(None, a.decode())]
    assert s.accepted == 200 and s.gaps == 0 and s.stale == 0 and s.rejected == 0   # b touched no bookkeeping
    assert s.foreign == 200 + 20 + 10 and s.received == 200 + s.foreign
    assert s.reasons == {"another master": 200, P.NO_SOURCE_ID: 30}
    # the listeners heard of each refused source at least once, and at most once a second (poll's clock is real)
    per_source = max(1, int(time.monotonic() - t0) + 1)
    for source in ("", "b" * 32):
        assert 1 <= [r[0] or "" for r in refusals].count(source) <= per_source, refusals
    assert all(r[1] == "a" * 32 for r in refusals)


def test_foreign_reports_come_at_most_once_a_second_per_source():
    inbox = P.Inbox(P.MsgType.MASTER_STATE, single_source=True, sender="master")
    heard = []
    inbox.on_foreign(lambda refused, followed, reason, n: heard.append((refused, reason)))
    inbox.on_bytes(master_state(0, (0.0, 0.0, 0.0)), b"A", rx=0.0)
    for k in range(1, 2500):                                # 2.5 s at 1 kHz from two other sources
        inbox.on_bytes(master_state(k + 5, (0.2, 0.0, 0.0)), b"B", rx=k * MS)
        inbox.on_bytes(master_state(k + 5, (0.2, 0.0, 0.0)), None, rx=k * MS)
    assert heard.count(("B", "another master")) == 3        # at 1 ms, 1.002 s and 2.003 s: at most 1 a second
    assert heard.count((None, P.NO_SOURCE_ID)) == 3
    assert inbox.stats.foreign == 2 * 2499 and inbox.stats.accepted == 1


def test_only_a_switch_after_a_silence_changes_the_source():
    inbox = P.Inbox(P.MsgType.MASTER_STATE, single_source=True, sender="master")
    changes = []
    inbox.on_source(lambda old, new: changes.append((old, new)))
    timeout = 0.014
    for k in range(100):                                   # A streams, B streams 1000 ahead
        inbox.on_bytes(master_state(k, (0.0, 0.0, 0.0)), b"A", rx=k * MS)
        inbox.on_bytes(master_state(k + 1000, (0.2, 0.0, 0.0)), b"B", rx=k * MS)
    # A still streaming: no switch
    assert inbox.switch_source(99 * MS + 0.5 * MS, timeout) is None and inbox.source == b"A"
    # A silent for 50 ms while B streams on: a switch follows B from its newest sample, with no gap counted
    for k in range(100, 150):
        inbox.on_bytes(master_state(k + 1000, (0.2, 0.0, 0.0)), b"B", rx=k * MS)
    assert inbox.latest()[0].seq == 99                     # B never became the newest value by itself
    assert inbox.switch_source(150 * MS, timeout) == ("A", "B")
    msg, rx = inbox.latest()
    assert msg.seq == 1149 and rx == 149 * MS and msg.field("q")[0] == 0.2
    inbox.on_bytes(master_state(1150, (0.2, 0.0, 0.0)), b"B", rx=150 * MS)
    assert inbox.stats.gaps == 0 and inbox.stats.source_changes == 1
    # B silent, nobody else streaming: nothing to switch to
    assert inbox.switch_source(400 * MS, timeout) is None and inbox.source == b"B"
    # a newer source whose newest sample is malformed is not switched to (it is decoded only now)
    inbox.on_bytes(b"\x00" * 20, b"C", rx=401 * MS)
    assert inbox.switch_source(402 * MS, timeout) is None and inbox.source == b"B"
    assert changes == [(None, "A"), ("A", "B")]


def test_refused_samples_never_feed_the_watchdog():
    """A second master streaming while the followed one is silent: the watchdog trips as it would in silence."""
    inbox = P.Inbox(P.MsgType.MASTER_STATE, single_source=True, sender="master")
    wd = Watchdog(timeout=0.014, arm_after=0.5, confirm=0.002)
    tripped_at = None
    last_a = None
    for k in range(2000):                                  # 2 s at 1 kHz; A dies at 1 s, B streams from 0.8 s
        now = k * MS
        if k < 1000:
            inbox.on_bytes(master_state(k, (0.0, 0.0, 0.0)), b"A", rx=now)
            last_a = now
        if k >= 800:
            inbox.on_bytes(master_state(k + 10, (0.2, 0.0, 0.0)), b"B", rx=now)
        _, rx = inbox.latest()
        if not wd.check(now, rx, inbox.stats.gaps) and tripped_at is None:
            tripped_at = now
    assert wd.armed and tripped_at is not None
    # s: the watchdog's own bound (timeout + confirmation + one period), as if nothing had come at all
    assert 0.014 < tripped_at - last_a <= 0.014 + 0.002 + MS + 1e-9
    assert inbox.latest()[0].field("q")[0] == 0.0


# ---------------------------------------------------------------- live
class Watcher:
    """What the test sees of the live session: the real master's samples and source id, every estimate's echo of
    the master sample the slave used, every STATUS."""

    def __init__(self, h: Harness, intruder_id: str) -> None:
        self.h, self.intruder_id = h, intruder_id.encode()
        self.lock = threading.Lock()
        self.master: P.Message | None = None
        self.master_ids: set[bytes] = set()
        self.echoes: list[tuple[float, int, float]] = []   # (receive time, echo_seq, echo_t)
        self.statuses: list[tuple[float, P.Message]] = []
        z, k = h.z, h.keys
        self.subs = [z.declare_subscriber(k.master_state, self._on_master),
                     z.declare_subscriber(k.estimate, self._on_estimate),
                     z.declare_subscriber(k.status, self._on_status)]

    def _on_master(self, s) -> None:
        att = s.attachment
        if att is None or att.to_bytes() == self.intruder_id:
            return
        m = P.decode(s.payload.to_bytes(), P.MsgType.MASTER_STATE)
        with self.lock:
            self.master = m
            self.master_ids.add(att.to_bytes())

    def _on_estimate(self, s) -> None:
        m = P.decode(s.payload.to_bytes(), P.MsgType.ESTIMATE)
        with self.lock:
            self.echoes.append((time.monotonic(), int(m.field("echo_seq")[0]), float(m.field("echo_t")[0])))

    def _on_status(self, s) -> None:
        m = P.decode(s.payload.to_bytes(), P.MsgType.STATUS)
        with self.lock:
            self.statuses.append((time.monotonic(), m))

    def master_id(self) -> str:
        with self.lock:
            assert len(self.master_ids) == 1, self.master_ids
            return next(iter(self.master_ids)).decode()

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


class Intruder:
    """A second master: valid MASTER_STATE samples at about 1 kHz from the test's Zenoh session, with that session's
    id as source, sequence numbers 5 ahead of the real master's and q 0.2 rad away on joint 1 (the issue's figures)."""

    def __init__(self, h: Harness, watcher: Watcher) -> None:
        self.watcher = watcher
        self.id = str(h.z.zid())
        self.pub = h.z.declare_publisher(h.keys.master_state, congestion_control=zenoh.CongestionControl.DROP)
        self.box = P.Outbox(self.pub, P.MsgType.MASTER_STATE, attachment=zenoh.ZBytes(self.id.encode()))
        self.sent: set[tuple[int, float]] = set()
        self.lock = threading.Lock()
        self.q: list[float] | None = None
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        seq = 0
        while not self._stop.is_set():
            with self.watcher.lock:
                m = self.watcher.master
            if m is not None:
                seq = max(seq + 1, m.seq + 5)
                self.box.seq = seq % 2**32
                q = [m.field("q")[0] + 0.2, *m.field("q")[1:].tolist()]
                _, t = self.box.send([*q] + [0.0] * 9)
                with self.lock:
                    self.sent.add((seq % 2**32, t))
                    self.q = q
            time.sleep(MS)

    def followed(self, echoes) -> int:
        """How many of these estimates echo (were computed from) a sample of ours."""
        with self.lock:
            return sum((s, t) in self.sent for _, s, t in echoes)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self.thread.join(timeout=2)
        self.pub.undeclare()


def wait_event(h: Harness, match, timeout: float = 5.0) -> dict:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        for e in list(h.events):
            if match(e):
                return e
        time.sleep(0.02)
    raise AssertionError(f"no such event; newest: {h.events[-5:]}; log: {h.log.name}")


def test_a_second_master_is_refused_while_the_first_streams(tmp_path):
    name = f"two-masters-{os.getpid()}"
    with Harness(tmp_path, name) as h:
        h.ensure_teleop()
        w = Watcher(h, str(h.z.zid()))
        try:
            time.sleep(0.3)
            t0 = time.monotonic()
            with Intruder(h, w) as intruder:
                fault = wait_event(h, lambda e: e["type"] == "fault" and e.get("refused_source") == intruder.id)
                time.sleep(1.0)
                reply = h.ask(h.keys.rearm)              # a re-arm while the followed master streams keeps it
                time.sleep(2.0)
            t1 = time.monotonic()
            time.sleep(0.2)
            with w.lock:
                echoes = [e for e in w.echoes if t0 <= e[0] <= t1]
                statuses = [m for rx, m in w.statuses if t0 <= rx <= t1]
            master_id = w.master_id()
        finally:
            w.close()
        assert len(intruder.sent) > 1000 and len(echoes) > 1000     # both streamed about 3 s at ~1 kHz
        assert intruder.followed(echoes) == 0                       # not one estimate from the intruder's samples
        assert fault["followed_source"] == master_id and fault["reason"] == "another master"
        assert fault["fault"] == "FOREIGN_MASTER" and intruder.id in fault["error"]
        faults = [e for e in h.events if e["type"] == "fault" and e.get("refused_source") == intruder.id]
        assert 1 <= len(faults) <= math.ceil(t1 - t0) + 1         # at most one a second while it streamed
        assert reply["ok"] and "master_source" not in reply, reply
        assert not any(e["type"] == "master_source" for e in h.events)
        assert len(statuses) > 20
        assert all(P.Mode(int(m.field("mode")[0])) is P.Mode.TELEOP for m in statuses), \
            [P.mode_name(int(m.field("mode")[0])) for m in statuses]
        assert len({int(m.field("watchdog_trips")[0]) for m in statuses}) == 1   # no watchdog trip meanwhile
        assert any(int(m.field("faults")[0]) & P.Fault.FOREIGN_MASTER for m in statuses)
    stats = json.loads((tmp_path / "slave.json").read_text())["master_inbox"]
    print(f"second master: {len(intruder.sent)} samples sent, {stats['foreign']} refused, 0 of {len(echoes)} estimates "
          f"from them, {len(faults)} fault events, {len(statuses)} STATUS all TELEOP")
    assert stats["foreign"] > 1000 and stats["reasons"].get("another master") == stats["foreign"]
    assert stats["source"] == master_id and stats["source_changes"] == 0 and stats["rejected"] == 0


def test_a_re_arm_after_the_master_died_switches_to_the_second_and_says_so(tmp_path):
    name = f"master-dies-{os.getpid()}"
    with Harness(tmp_path, name) as h:
        h.ensure_teleop()
        w = Watcher(h, str(h.z.zid()))
        try:
            time.sleep(0.3)
            with Intruder(h, w) as intruder:
                wait_event(h, lambda e: e["type"] == "fault" and e.get("refused_source") == intruder.id)
                master_id = w.master_id()
                t_kill = time.monotonic()
                os.kill(h.sup.procs["master"].pid, signal.SIGKILL)
                event = h.safe_hold_event()
                silence = _silence_ms(event)
                print(f"safe-hold after {silence:.1f} ms of silence of the followed master, another one streaming")
                assert silence <= 20.0                               # the watchdog's bound, as with no one else
                time.sleep(1.0)
                assert h.mode() == P.Mode.SAFE_HOLD                  # latched: the second master is not followed
                t_rearm = time.monotonic()
                with w.lock:
                    before = [e for e in w.echoes if e[0] < t_rearm]
                assert intruder.followed(before) == 0
                assert not any(e["type"] == "master_source" for e in h.events)
                reply = h.ask(h.keys.rearm)
                assert reply["ok"], reply
                assert reply["master_source"] == {"old": master_id, "new": intruder.id}, reply
                assert "master source changed" in reply["message"]
                change = wait_event(h, lambda e: e["type"] == "master_source")
                assert (change["old"], change["new"], change["why"]) == (master_id, intruder.id, "re-arm")
                h.wait_mode(P.Mode.TELEOP, timeout=15.0)            # through re-sync, towards the new master
                time.sleep(0.3)
                with w.lock:
                    after = [e for e in w.echoes if e[0] > time.monotonic() - 0.2]
                assert after and intruder.followed(after) == len(after)   # now every estimate is from it
            assert t_kill < t_rearm
        finally:
            w.close()
    stats = json.loads((tmp_path / "slave.json").read_text())["master_inbox"]
    assert stats["source"] == intruder.id and stats["source_changes"] == 1 and stats["foreign"] > 0
