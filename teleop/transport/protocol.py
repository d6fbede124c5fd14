"""palpate's wire protocol: key expressions and a compact binary encoding (docs/protocol.md).

Every stream sample is one message::

    offset  size  type      field
    0       2     bytes     magic b"PL"
    2       1     uint8     protocol version (2)
    3       1     uint8     message type (MsgType)
    4       4     uint32    sequence number (per sender and key, +1 per message)
    8       8     float64   sender timestamp, s (the sender's CLOCK_MONOTONIC)
    16      2     uint16    number n of float64 values that follow
    18      2     uint16    flags (meaning per type; 0 if unused)
    20      8 n   float64   values (layout per type, SI units)

little-endian throughout; total length 20 + 8 n bytes.  Version 2 added the
port energies of the time-domain passivity scheme to MASTER_STATE and
ESTIMATE (docs/passivity.md); a version-1 reader refuses a version-2 message
("protocol version 2 is not supported (this build speaks 1)") and this one
refuses version 1 the same way, naming the upgrade.  Decoding validates
the length, magic, version, type, the value count for the type, finiteness
and ranges, and raises :class:`ProtocolError` naming the problem;
:class:`Inbox` wraps decoding for subscriber callbacks so that a rejected
sample is counted and logged with its reason and never raises, and drops
stale or reordered samples (sequence not increasing).  In single-source mode
an inbox follows one publisher only, told apart by the Zenoh attachment of
each sample (its source id: the master's Zenoh session id, ASCII): the
first accepted sample's source locks the inbox, another source's samples are
refused and counted (``foreign``) and only :meth:`Inbox.switch_source`
(the slave's re-arm) changes the source.

Queries (identify, zones, rearm, scene) and the events stream carry UTF-8
JSON (schema_version 1).
"""

from __future__ import annotations

import enum
import logging
import math
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from device.errors import ProtocolError

MAGIC = b"PL"
VERSION = 2
HEADER = struct.Struct("<2sBBIdHH")
HEADER_SIZE = HEADER.size  # 20
MAX_VALUES = 64
#: a sequence number that goes backwards after this much silence (s) is a restarted sender, not a stale sample
RESTART_SILENCE = 0.5
#: s: the largest sender timestamp accepted (570 years of CLOCK_MONOTONIC; t·1e9 ns still fits an MCAP uint64)
MAX_TIMESTAMP = 1.8e10

log = logging.getLogger("palpate.protocol")


class MsgType(enum.IntEnum):
    MASTER_STATE = 1   # q(3) rad, qd(3) rad/s, f_reflected(3) N (force the master applies to the hand), energy(3) J
    SLAVE_STATE = 2    # q(3) rad, tau(3) N·m applied this cycle, f_desired N (palpation; 0 otherwise)
    ESTIMATE = 3       # f(3) N, v(3) m/s, tau_e(3) N·m, qd(3) rad/s, echo_seq, echo_t, q_hat(3) rad, zeta(3) rad/s²,
    #                    energy(3) J  (flags: Flags)
    STATUS = 4         # mode, faults, watchdog_trips, rejected, overruns, zone_count  (flags: mode)
    TRUTH = 5          # simulation only: f_true(3) N, p_tip(3) m
    HAND = 6           # operator: p_goal(3) m (master frame), stiffness N/m, damping N·s/m, grip (0/1)


#: J: the largest port energy carried (a 3.3 N device moving at 1 m/s without pause for a month is 8.6e6 J)
MAX_ENERGY = 1e9
#: (the ``energy`` block of MASTER_STATE and ESTIMATE, protocol version 2, is the sender's port energies in the
#: channel's units, teleop.control.passivity: energy in, energy out and the energy its passivity controller
#: dissipated, each accumulated since the sender started, J)

#: ESTIMATE flags bit (protocol version 2; the low bits are the observer's Flags): the slave's command followed the
#: master in the period of this estimate (TELEOP) — the delayed loop through the channel is closed.  While it is
#: not (palpating, holding, re-syncing) the master's passivity controller keeps its books but does not act.
SLAVE_FOLLOWS = 0x8000

#: value count and the physical range of each value block, per type
LAYOUT: dict[MsgType, tuple[tuple[str, int, float], ...]] = {
    MsgType.MASTER_STATE: (("q", 3, 10.0), ("qd", 3, 200.0), ("f_reflected", 3, 50.0), ("energy", 3, MAX_ENERGY)),
    MsgType.SLAVE_STATE: (("q", 3, 10.0), ("tau", 3, 50.0), ("f_desired", 1, 50.0)),
    MsgType.ESTIMATE: (("f", 3, 1e3), ("v", 3, 100.0), ("tau_e", 3, 1e3), ("qd", 3, 200.0), ("echo_seq", 1, 2.0**32), ("echo_t", 1, 1e12),
                       ("q_hat", 3, 10.0), ("zeta", 3, 1e7), ("energy", 3, MAX_ENERGY)),
    MsgType.STATUS: (("mode", 1, 16.0), ("faults", 1, 2.0**32), ("watchdog_trips", 1, 1e12), ("rejected", 1, 1e12),
                     ("overruns", 1, 1e12), ("zones", 1, 1e9)),
    MsgType.TRUTH: (("f_true", 3, 1e4), ("p_tip", 3, 10.0)),
    MsgType.HAND: (("p_goal", 3, 10.0), ("stiffness", 1, 1e5), ("damping", 1, 1e4), ("grip", 1, 1.0)),
}
COUNTS = {t: sum(n for _, n, _ in blocks) for t, blocks in LAYOUT.items()}


def _offsets(msg_type: MsgType) -> dict[str, tuple[int, int]]:
    out, i = {}, 0
    for name, n, _ in LAYOUT[msg_type]:
        out[name] = (i, n)
        i += n
    return out


#: per type, each value block's (offset, count) in the values
OFFSETS = {t: _offsets(t) for t in LAYOUT}
#: where the ``energy`` block starts in the values of the types that carry one (its first value: energy in)
ENERGY_AT = {t: OFFSETS[t]["energy"][0] for t in (MsgType.MASTER_STATE, MsgType.ESTIMATE)}


class Mode(enum.IntEnum):
    """Slave modes, carried in STATUS messages."""

    STARTING = 0
    TELEOP = 1
    PALPATING = 2
    SAFE_HOLD = 3
    RESYNC = 4
    STOPPED = 5


class Fault(enum.IntFlag):
    NONE = 0
    MASTER_SILENT = 1       # watchdog: no master state within the timeout
    SEQUENCE_GAP = 2        # watchdog: too many master samples lost
    DEVICE = 4              # the device raised a fault
    ESTIMATE = 8            # the observer flagged its estimate unreliable
    FORCE_LIMIT = 16        # the force clamp was active
    BAD_COMMAND = 32        # a computed torque was not finite (zeroed)
    FOREIGN_MASTER = 64     # master-state samples from a publisher other than the followed master were refused


def mode_name(mode: int) -> str:
    """The name of a STATUS mode (``MODE_<n>`` for one this build does not know, e.g. a newer slave's)."""
    try:
        return Mode(int(mode)).name
    except ValueError:
        return f"MODE_{int(mode)}"


def fault_names(faults: int) -> list[str]:
    """The names of the bits set in a STATUS faults bitmask."""
    return [f.name for f in Fault if f and int(faults) & int(f)]


# ---------------------------------------------------------------- key expressions
def key(session: str, *parts: str) -> str:
    """``palpate/<session>/<parts...>``; the session name must be a plain key chunk."""
    if not session or any(c in "/*$?#" or c.isspace() for c in session):
        raise ProtocolError(f"session name {session!r} must be non-empty without '/', '*', '$', '?', '#' or spaces")
    return "/".join(("palpate", session) + parts)


@dataclass(frozen=True)
class Keys:
    """All key expressions of one session."""

    session: str

    @property
    def master_state(self) -> str:
        return key(self.session, "master", "state")

    @property
    def slave_state(self) -> str:
        return key(self.session, "slave", "state")

    @property
    def estimate(self) -> str:
        return key(self.session, "slave", "estimate")

    @property
    def status(self) -> str:
        return key(self.session, "slave", "status")

    @property
    def identify(self) -> str:
        return key(self.session, "slave", "identify")

    @property
    def zones(self) -> str:
        return key(self.session, "slave", "zones")

    @property
    def rearm(self) -> str:
        return key(self.session, "slave", "rearm")

    @property
    def events(self) -> str:
        """JSON events: mode changes, faults, identification results (for recordings)."""
        return key(self.session, "slave", "events")

    @property
    def truth(self) -> str:
        return key(self.session, "sim", "truth")

    @property
    def scene(self) -> str:
        """Queryable (simulation): the phantom's geometry, zones and materials, and the master→slave mapping (JSON)."""
        return key(self.session, "sim", "scene")

    @property
    def hand(self) -> str:
        return key(self.session, "operator", "hand")

    def alive(self, role: str) -> str:
        return key(self.session, "alive", role)

    @property
    def alive_all(self) -> str:
        return key(self.session, "alive", "*")

    @property
    def all(self) -> str:
        return key(self.session, "**")


# ---------------------------------------------------------------- encoding
class Message(NamedTuple):
    """A decoded stream message (a named tuple: immutable, cheap to build at 1 kHz)."""

    type: MsgType
    seq: int
    t: float               # sender timestamp, s
    values: np.ndarray     # float64, layout per LAYOUT[type]
    flags: int = 0

    def field(self, name: str) -> np.ndarray:
        """The named block of values (e.g. ``msg.field("q")``)."""
        try:
            i, n = OFFSETS[self.type][name]
        except KeyError:
            raise KeyError(f"{self.type.name} has no field {name!r}") from None
        return self.values[i : i + n]


_PACKERS = {t: struct.Struct(f"<{n}d") for t, n in COUNTS.items()}


def encode(msg_type: MsgType, seq: int, t: float, values, flags: int = 0) -> bytes:
    """Pack one message (see module docstring).  Raises ProtocolError on bad input.

    ``values``: a sequence of COUNTS[msg_type] numbers (floats or a numpy array).
    """
    try:
        packer = _PACKERS[msg_type]
    except KeyError:
        raise ProtocolError(f"unknown message type {msg_type!r}") from None
    if not (0 <= seq < 2**32 and 0 <= flags < 2**16):
        raise ProtocolError(f"sequence {seq} or flags {flags} out of range")
    if isinstance(values, np.ndarray):
        values = values.tolist()
    if len(values) != packer.size // 8:
        raise ProtocolError(f"{MsgType(msg_type).name} carries {packer.size // 8} values, got {len(values)}")
    return HEADER.pack(MAGIC, VERSION, int(msg_type), seq, t, packer.size // 8, flags) + packer.pack(*values)


_TYPES = {int(t): t for t in MsgType}
#: per type, the range limit of each value (|x| ≤ limit)
_LIMITS = {t: tuple(limit for _, n, limit in blocks for _ in range(n)) for t, blocks in LAYOUT.items()}


def _bad_values(mt: MsgType, vals: tuple) -> ProtocolError:
    """The error for values that failed the range test: non-finite ones first, else the block out of range."""
    bad = [k for k, x in enumerate(vals) if not math.isfinite(x)]
    if bad:
        return ProtocolError(f"{mt.name} has non-finite values at positions {bad}")
    i = 0
    for name, n, limit in LAYOUT[mt]:
        block = vals[i : i + n]
        if any(abs(x) > limit for x in block):
            return ProtocolError(f"{mt.name}.{name} = {list(block)} is out of range (|x| ≤ {limit:g})")
        i += n
    return ProtocolError(f"{mt.name} has invalid values {list(vals)}")


def decode(data: bytes | bytearray | memoryview, expect: MsgType | None = None) -> Message:
    """Unpack and validate one message; raises ProtocolError naming the problem."""
    if not isinstance(data, bytes):
        data = bytes(data)
    if len(data) < HEADER_SIZE:
        raise ProtocolError(f"message of {len(data)} bytes is shorter than the {HEADER_SIZE}-byte header")
    magic, version, mtype, seq, t, n, flags = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError(f"bad magic {magic!r} (expected {MAGIC!r}): not a palpate message")
    if version != VERSION:
        newer = "upgrade this reader" if version > VERSION else "upgrade the sender"
        raise ProtocolError(f"protocol version {version} is not supported (this build speaks {VERSION}; {newer}: "
                            f"docs/protocol.md, 'Versions')")
    mt = _TYPES.get(mtype)
    if mt is None:
        raise ProtocolError(f"unknown message type {mtype}")
    if expect is not None and mt != expect:
        raise ProtocolError(f"expected a {expect.name} message, got {mt.name}")
    if n != COUNTS[mt]:
        raise ProtocolError(f"{mt.name} must carry {COUNTS[mt]} values, header says {n}")
    if len(data) != HEADER_SIZE + 8 * n:
        raise ProtocolError(f"{mt.name} with {n} values must be {HEADER_SIZE + 8 * n} bytes, got {len(data)}")
    if not -MAX_TIMESTAMP <= t <= MAX_TIMESTAMP:   # false for NaN and ±inf as well
        raise ProtocolError(f"sender timestamp {t} is not finite or beyond ±{MAX_TIMESTAMP:g} s")
    vals = _PACKERS[mt].unpack_from(data, HEADER_SIZE)
    for v, limit in zip(vals, _LIMITS[mt]):
        if not -limit <= v <= limit:      # false for NaN and ±inf as well
            raise _bad_values(mt, vals)
    return Message(mt, seq, t, np.array(vals), flags)


def now() -> float:
    """The protocol's sender clock: CLOCK_MONOTONIC in seconds (shared by processes on one machine)."""
    return time.monotonic()


class Outbox:
    """Per-key sender: numbers messages and counts what was sent.

    ``attachment``: sent as the Zenoh attachment of every sample (the
    master's source id, built once: a ``zenoh.ZBytes``, or bytes), or None.
    """

    def __init__(self, publisher, msg_type: MsgType, attachment=None) -> None:
        self.publisher = publisher
        self.type = msg_type
        self.attachment = attachment
        self.seq = 0
        self.sent = 0

    def send(self, values, flags: int = 0, t: float | None = None) -> tuple[int, float]:
        """Encode the next message and publish it; returns (seq, t)."""
        data, seq, t = self.prepare(values, flags, t)
        self.put(data)
        return seq, t

    def prepare(self, values, flags: int = 0, t: float | None = None) -> tuple[bytes, int, float]:
        """Encode the next message without publishing it (so a loop can time encoding apart)."""
        t = now() if t is None else t
        seq = self.seq
        data = encode(self.type, seq, t, values, flags)
        self.seq = (seq + 1) % 2**32
        return data, seq, t

    def put(self, data: bytes) -> None:
        if self.attachment is None:
            self.publisher.put(data)
        else:
            self.publisher.put(data, attachment=self.attachment)
        self.sent += 1


#: distinct rejection reasons an inbox counts apart (the rest under "other")
MAX_REASONS = 32


def count_reason(reasons: dict[str, int], reason: str, other: str = "other") -> str:
    """Count one refusal under ``reason`` in ``reasons``; once :data:`MAX_REASONS` distinct reasons are there, a
    new one is counted under ``other`` (bounded: some messages carry the offending value, and hostile traffic
    varies it).  Returns the key it was counted under."""
    if reason not in reasons and len(reasons) >= MAX_REASONS:
        reason = other
    reasons[reason] = reasons.get(reason, 0) + 1
    return reason


#: the longest source id (sample attachment) a single-source inbox accepts, bytes (a Zenoh session id is 32)
MAX_SOURCE_ID = 64
#: the refusal reason of a sample with no usable source id (no attachment, an empty one or one too long)
NO_SOURCE_ID = "no source id"
#: s: a single-source inbox tells its foreign listeners about one source at most this often (and logs as often)
FOREIGN_REPORT_PERIOD = 1.0


def source_text(source: bytes | None) -> str | None:
    """A source id as text for events and logs (ASCII; anything else escaped), or None."""
    if source is None:
        return None
    return source.decode("ascii", "backslashreplace")


@dataclass
class InboxStats:
    received: int = 0
    accepted: int = 0
    rejected: int = 0        # malformed (failed decoding); counted by reason in ``reasons``
    stale: int = 0           # reordered or duplicated (sequence not increasing)
    gaps: int = 0            # messages missing between accepted ones
    restarts: int = 0        # sender restarted its numbering after a silence
    foreign: int = 0         # single-source mode: well-formed samples refused for their source (also in ``reasons``)
    source: str | None = None   # single-source mode: the source id followed
    source_changes: int = 0  # single-source mode: times a re-arm switched the followed source
    reasons: dict = field(default_factory=dict)


class Inbox:
    """Thread-safe latest-value holder for one stream, fed by a Zenoh subscriber callback.

    ``on_sample`` decodes; a malformed sample is counted under its reason and
    logged (at most once per second per reason), a sample whose sequence
    number is not newer than the last accepted one is dropped as stale.  The
    control loop reads ``latest()`` — the newest accepted message and its
    receive time (receiver's monotonic clock) — and never sees an exception.

    A control loop can instead :meth:`poll` a subscriber declared with a
    Zenoh channel handler (``zenoh.handlers.RingChannel``): the samples
    wait in Zenoh's Rust queue and are decoded by the loop itself, inside
    its own timed cycle, so no Python callback thread competes with the
    loop for the GIL.  The receive time is then when the loop took the
    sample (at most one period after its arrival).

    Parameters
    ----------
    msg_type : MsgType
        The one type the stream carries.
    name : str, optional
        The stream's name in logs.
    single_source : bool, optional
        Follow one publisher only (module docstring).  A sample's source id
        is its attachment (1 to :data:`MAX_SOURCE_ID` bytes): the first
        well-formed sample with one locks the inbox to its source; after
        that, a sample from another source is refused before it is even
        decoded (a flood from a second publisher costs a comparison per
        sample) under the reason ``"another <sender>"``; a sample without a
        usable id is decoded (a malformed one is ``rejected``) and refused
        under :data:`NO_SOURCE_ID`; neither touches the newest value or the
        sequence bookkeeping.  Both count as ``foreign`` (not as
        ``rejected``), are logged at most once a second per reason and are
        reported to the :meth:`on_foreign` listeners at most once a second
        per source.
    sender : str, optional
        What the publisher is, for the refusal reason (``"another master"``).
    """

    def __init__(self, msg_type: MsgType, name: str = "", single_source: bool = False, sender: str = "source") -> None:
        self.type = msg_type
        self.name = name or msg_type.name
        self.stats = InboxStats()
        self.single_source = single_source
        self.foreign_reason = f"another {sender}"
        self._lock = threading.Lock()
        self._latest: Message | None = None
        self._rx_time = -math.inf
        self._last_log: dict[str, float] = {}
        self._listeners = []
        self._source: bytes | None = None          # the followed source id (single-source mode)
        self._candidate: tuple[bytes, bytes, float] | None = None   # newest refused sample with a usable id
        self._reported: dict[bytes | None, float] = {}   # source -> last time the foreign listeners heard of it
        self._foreign_listeners = []
        self._source_listeners = []
        #: receive time of the newest refused (foreign) sample, s (−inf before any)
        self.last_foreign = -math.inf
        self.decode_timer = None   # set to a teleop.transport.timing.Samples to time decode() (seconds per accepted sample)

    @property
    def source(self) -> bytes | None:
        """The source id followed (single-source mode; None before the first sample)."""
        return self._source

    def on_sample(self, sample) -> None:
        att = sample.attachment if self.single_source else None
        self._process(sample.payload.to_bytes(), time.monotonic(), None if att is None else att.to_bytes())

    def on_bytes(self, data: bytes, source: bytes | None = None, rx: float | None = None) -> None:
        """Take one encoded message; ``source``: its source id (single-source mode); ``rx``: its receive time
        (s, monotonic; default now)."""
        self._process(data, time.monotonic() if rx is None else rx, source)

    def poll(self, subscriber) -> int:
        """Take and decode every sample waiting in ``subscriber`` (anything with ``try_recv()``
        returning a sample or None, e.g. a Zenoh subscriber with a channel handler); returns how many."""
        n = 0
        while (sample := subscriber.try_recv()) is not None:
            att = sample.attachment if self.single_source else None
            self._process(sample.payload.to_bytes(), time.monotonic(), None if att is None else att.to_bytes())
            n += 1
        return n

    def _process(self, data: bytes, rx: float, source: bytes | None = None) -> None:
        locked = report = None
        refused = False
        with self._lock:
            self.stats.received += 1
            if self.single_source and self._source is not None and source is not None and source != self._source:
                # another source, once one is followed: refused before anything else, not even decoded (a flood
                # from a second master costs the loop a comparison per sample); a sample with no source id is
                # decoded first, so that a malformed one counts as rejected whoever sent it
                refused, report = True, self._refuse(data, source, rx)
            else:
                c = time.perf_counter()
                try:
                    msg = decode(data, self.type)
                    if self.decode_timer is not None:
                        self.decode_timer.add(time.perf_counter() - c)
                except ProtocolError as exc:
                    self.stats.rejected += 1
                    reason = count_reason(self.stats.reasons, str(exc).split(":")[0][:80])
                    if rx - self._last_log.get(reason, -math.inf) > 1.0:
                        self._last_log[reason] = rx
                        log.warning("%s: rejected a sample: %s", self.name, exc)
                    return
                last = self._latest
                if self.single_source and source != self._source:
                    if source is None or not 0 < len(source) <= MAX_SOURCE_ID:
                        refused, report = True, self._refuse(data, source, rx)   # before it touches the newest value
                    else:   # the first well-formed sample with a source id locks the inbox
                        self._source, last = source, None
                        locked = (None, source_text(source))
                        self.stats.source = locked[1]
            if refused:
                foreign = list(self._foreign_listeners) if report is not None else []
            else:
                if last is not None:
                    ahead = (msg.seq - last.seq) % 2**32
                    if ahead == 0 or ahead > 2**31:  # duplicate, or older (modulo wrap-around)
                        if rx - self._rx_time < RESTART_SILENCE:
                            self.stats.stale += 1
                            return
                        self.stats.restarts += 1  # the sender restarted its numbering after a silence
                    else:
                        self.stats.gaps += ahead - 1
                self.stats.accepted += 1
                self._latest = msg
                self._rx_time = rx
                listeners = list(self._listeners)
        if refused:
            for fn in foreign:
                fn(*report)
            return
        if locked is not None:
            for fn in list(self._source_listeners):
                fn(*locked)
        for fn in listeners:
            fn(msg)

    def _refuse(self, data: bytes, source: bytes | None, rx: float):
        """Count a well-formed sample refused for its source (lock held); returns the foreign listeners'
        arguments when they are due to hear of this source, else None."""
        usable = source is not None and 0 < len(source) <= MAX_SOURCE_ID
        reason = self.foreign_reason if usable else NO_SOURCE_ID
        self.stats.foreign += 1
        count_reason(self.stats.reasons, reason)
        self.last_foreign = rx
        if usable:
            self._candidate = (source, data, rx)   # decoded only if a re-arm switches to it
        key = source if usable else None
        if rx - self._last_log.get(reason, -math.inf) > FOREIGN_REPORT_PERIOD:
            self._last_log[reason] = rx
            log.warning("%s: refused a sample from %s (%s): following %s", self.name,
                        source_text(key) or "a publisher without a source id", reason, source_text(self._source))
        reported = self._reported
        if rx - reported.get(key, -math.inf) <= FOREIGN_REPORT_PERIOD:
            return None
        if key not in reported and len(reported) >= MAX_REASONS:   # bounded, whatever ids hostile traffic sends
            for k in [k for k, t in reported.items() if rx - t > FOREIGN_REPORT_PERIOD]:
                del reported[k]
            if len(reported) >= MAX_REASONS:
                return None
        reported[key] = rx
        return source_text(key), source_text(self._source), reason, self.stats.foreign

    def switch_source(self, now: float, silence: float) -> tuple[str | None, str] | None:
        """Follow another source if the followed one has gone silent (single-source mode).

        When the followed source's newest sample is older than ``silence``
        (s) and a refused source sent a well-formed sample within
        ``silence`` of ``now`` (both on the receive clock), that source is
        followed from its newest refused sample on: it becomes the newest
        value (received when it was refused) and the sequence bookkeeping
        starts over with it.  Returns (old id, new id) as text, or None
        (nothing changed: the followed source still streams, or no other
        one does).  The :meth:`on_source` listeners hear of a change.
        """
        with self._lock:
            cand = self._candidate
            if (self._source is None or cand is None or not now - self._rx_time > silence
                    or not now - cand[2] <= silence):
                return None
            old, (new, data, rx) = self._source, cand
            try:
                msg = decode(data, self.type)
            except ProtocolError:   # its newest sample was malformed: wait for a well-formed one
                self._candidate = None
                return None
            self._source, self._candidate = new, None
            self._latest, self._rx_time = msg, rx
            self.stats.accepted += 1
            self.stats.source_changes += 1
            self.stats.source = source_text(new)
            change = (source_text(old), source_text(new))
            listeners = list(self._listeners)
        for fn in list(self._source_listeners):
            fn(*change)
        for fn in listeners:
            fn(msg)
        return change

    def on_foreign(self, fn) -> None:
        """Call ``fn(refused, followed, reason, foreign_count)`` when a source's samples are refused, at most
        once a second per source (:data:`FOREIGN_REPORT_PERIOD`; ids as text, ``refused`` None for samples
        with no source id).  Called from the thread that feeds the inbox (the slave: its loop)."""
        with self._lock:
            self._foreign_listeners.append(fn)

    def on_source(self, fn) -> None:
        """Call ``fn(old, new)`` (ids as text; ``old`` None at the first lock) when the followed source changes."""
        with self._lock:
            self._source_listeners.append(fn)

    def latest(self) -> tuple[Message | None, float]:
        """(newest accepted message or None, its receive time in s)."""
        with self._lock:
            return self._latest, self._rx_time

    def subscribe(self, fn) -> None:
        """Call ``fn(msg)`` on each accepted message (from the Zenoh callback thread)."""
        with self._lock:
            self._listeners.append(fn)

    def reset(self) -> None:
        """Forget the newest message (e.g. after the sender restarted)."""
        with self._lock:
            self._latest = None
            self._rx_time = -math.inf
