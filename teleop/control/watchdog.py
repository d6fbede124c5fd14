"""Watchdog on a peer's stream: sample age and sequence gaps.

The receiving loop calls ``check(now, rx_time, gaps)`` every cycle with the
receive time of the newest accepted sample and the inbox's running count of
lost samples.  It trips (latched) when the newest sample is older than
``timeout`` — which covers a killed peer, a frozen one (SIGSTOP) and a cut
network alike, since all three look like silence — and still is ``confirm``
later, or when more than ``max_gap`` samples were lost since the previous
check.  The confirmation exists because the receiver itself can be held up
(on a loaded or virtualised machine the whole process, its receiving
thread included, may not run for 15 ms): when it resumes, the samples that
queued meanwhile arrive within a millisecond, a silent peer's do not.  A
silence is therefore acted on after timeout + confirm (+ one loop period,
+ up to one more when the loop stamps a sample as it takes it from a
polled subscriber): 14 + 2 + 2 = 18 ms by default.  Only ``rearm()`` clears
a trip.

Why it tripped is :attr:`Watchdog.kind` (a :class:`TripKind`: the peer went
silent, or samples were lost), for the caller to act on; :attr:`Watchdog.reason`
is the same in words, with the measured figures, for events and logs.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass


class TripKind(enum.Enum):
    """Why the watchdog tripped."""

    NONE = "none"                   # healthy (or not armed yet)
    SILENT = "silent"               # no sample for longer than the timeout, confirmed
    SAMPLES_LOST = "samples lost"   # more than max_gap samples lost between two checks


@dataclass
class Watchdog:
    """Latched watchdog (times in s, on the clock of the receive times; the caller passes ``now``).

    Attributes
    ----------
    timeout : a sample older than this trips the watchdog (default 14 ms: at
        1 kHz fourteen missing samples; with the confirmation and a 1 ms loop
        the trip is acted on within 18 ms, inside the 20 ms requirement, with
        margin for the scheduling jitter of a loaded 2-core machine)
    max_gap : lost samples between two checks that trip it
    arm_after : the link counts as established, and the watchdog arms, once
        samples have kept arriving (each younger than ``timeout``) for this
        long — so a peer's start-up hiccups do not trip it
    confirm : a silence must still be there this long after it was first
        seen before it trips (module docstring)
    kind, reason : why the watchdog tripped (:class:`TripKind`) and the same
        in words (``""`` while healthy)
    """

    timeout: float = 0.014
    max_gap: int = 20
    arm_after: float = 0.5
    confirm: float = 0.002

    def __post_init__(self):
        self.tripped = False
        self.kind = TripKind.NONE
        self.reason = ""
        self.trips = 0
        self._last_gaps = 0
        self._first_seen = None
        self._suspect = None
        self.armed = False

    def arm(self, now: float, gaps: int = 0) -> None:
        """Start watching (first sample seen, or explicit re-arm)."""
        self.armed = True
        self.tripped = False
        self.kind = TripKind.NONE
        self.reason = ""
        self._suspect = None
        self._last_gaps = gaps

    def rearm(self, now: float, gaps: int = 0) -> None:
        """Clear a trip and watch again (``gaps``: the inbox's running count of lost samples now)."""
        self.arm(now, gaps)

    def check(self, now: float, rx_time: float, gaps: int) -> bool:
        """True while healthy; False (and latched) once tripped."""
        if self.tripped:
            return False
        if not self.armed:
            if not math.isfinite(rx_time) or now - rx_time > self.timeout:
                self._first_seen = None          # not (or no longer) streaming: start over
            elif self._first_seen is None:
                self._first_seen = now
            elif now - self._first_seen >= self.arm_after:
                self.arm(now, gaps)
            return True
        age = now - rx_time
        if age > self.timeout:
            if self._suspect is None:
                self._suspect = now
            if now - self._suspect >= self.confirm:
                self._trip(TripKind.SILENT, f"no sample for {age * 1e3:.1f} ms (timeout {self.timeout * 1e3:.0f} ms, "
                           f"confirmed after {self.confirm * 1e3:.0f} ms)")
                return False
            return True
        self._suspect = None
        lost = gaps - self._last_gaps
        self._last_gaps = gaps
        if lost > self.max_gap:
            self._trip(TripKind.SAMPLES_LOST, f"{lost} samples lost at once (limit {self.max_gap})")
            return False
        return True

    def _trip(self, kind: TripKind, reason: str) -> None:
        self.tripped = True
        self.kind = kind
        self.reason = reason
        self.trips += 1
