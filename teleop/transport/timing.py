"""Fixed-rate loops with absolute deadlines, and latency statistics."""

from __future__ import annotations

import ctypes
import sys
import time

import numpy as np


def reduce_timer_slack() -> bool:
    """Ask Linux for 1 ns timer slack (default 50 µs) so short sleeps wake on time; best effort."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        return libc.prctl(29, 1, 0, 0, 0) == 0  # PR_SET_TIMERSLACK
    except OSError:
        return False


def realtime_priority(priority: int = 10) -> str:
    """Best effort: run the calling thread under SCHED_FIFO at ``priority`` (Linux, needs
    CAP_SYS_NICE or root), else raise its nice level.  Returns what was obtained.

    A control loop that sleeps most of each period then preempts everything
    else on the machine when its deadline comes, which is what keeps a 1 kHz
    loop on time while other processes load the CPU.
    """
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"SCHED_FIFO {priority}"
    except (AttributeError, PermissionError, OSError):
        pass
    try:
        os.nice(-5)
        return "nice -5"
    except (AttributeError, PermissionError, OSError):
        return "default"


def prepare_realtime_process(priority: int = 10) -> str:
    """Call at process start, before Zenoh creates its threads (they inherit the policy).

    Real-time priority for the whole process (:func:`realtime_priority`) and a
    100 µs GIL switch interval, so a callback thread holding the GIL delays
    the control loop by at most that much (CPython's default is 5 ms).
    """
    sys.setswitchinterval(1e-4)
    return realtime_priority(priority)


class RateLoop:
    """Absolute-deadline pacing: cycle k starts at t0 + k·dt, whatever the previous cycle took.

    ``wait()`` sleeps until the next deadline and returns the cycle's start
    time; a cycle that ends after its deadline counts as an overrun and the
    next one starts at once (deadlines are not re-based, so the average rate
    holds; after more than ``max_behind`` late cycles in a row the schedule is
    re-based to now and the skip is counted).  The sleep ends early by the
    running average of the kernel's wake-up lateness, so cycles start close
    to their deadline; ``lateness`` collects how late each one really began.
    """

    def __init__(self, dt: float, max_behind: int = 50) -> None:
        reduce_timer_slack()
        self.dt = float(dt)
        self.t0 = time.monotonic()
        self.k = 0
        self.overruns = 0
        self.rebases = 0
        self.max_behind = max_behind
        self._late_run = 0
        self._wake = 0.0         # EMA of the sleep's overshoot, s
        self.lateness = Samples(50_000)

    def wait(self) -> float:
        self.k += 1
        deadline = self.t0 + self.k * self.dt
        now = time.monotonic()
        if now > deadline:
            self.overruns += 1
            self._late_run += 1
            if self._late_run > self.max_behind:
                self.t0 = now - self.k * self.dt
                self.rebases += 1
                self._late_run = 0
            self.lateness.add(now - deadline)
            return now
        self._late_run = 0
        target = deadline - self._wake
        if target > now:
            time.sleep(target - now)
        woke = time.monotonic()
        self._wake += 0.05 * ((woke - target) - self._wake)
        self.lateness.add(max(0.0, woke - deadline))
        return max(woke, deadline)


class Samples:
    """Bounded reservoir of durations (s) with percentile summaries in µs."""

    def __init__(self, capacity: int = 200_000) -> None:
        self.buf = np.empty(capacity)
        self.n = 0
        self._rng = np.random.default_rng(0)  # reservoir sampling only

    def add(self, x: float) -> None:
        if self.n < self.buf.size:
            self.buf[self.n] = x
        else:  # keep a uniform sample of the whole run
            j = int(self._rng.integers(0, self.n + 1))
            if j < self.buf.size:
                self.buf[j] = x
        self.n += 1

    def summary(self, scale: float = 1e6) -> dict:
        if self.n == 0:
            return {"n": 0}
        a = self.buf[: min(self.n, self.buf.size)] * scale
        return {"n": self.n, "p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
                "p99": float(np.percentile(a, 99)), "max": float(a.max()), "mean": float(a.mean())}
