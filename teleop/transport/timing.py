"""Fixed-rate loops with absolute deadlines, and latency statistics."""

from __future__ import annotations

import collections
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


#: SCHED_FIFO priority of a control loop's thread
LOOP_PRIORITY = 10
#: SCHED_FIFO priority of the few Python threads beside a loop (query service, identification waiters):
#: below the loop, above every ordinary program, so they never hold the GIL while preempted by one
SERVICE_PRIORITY = 5
#: nice level asked for the process's other threads (Zenoh's links, callbacks): ahead of ordinary
#: programs under the normal scheduler, never ahead of a control loop
SERVICE_NICE = -10


def realtime_thread(priority: int = LOOP_PRIORITY, what: str = "loop thread") -> str:
    """Best effort: run the *calling thread only* under SCHED_FIFO at ``priority``.

    Linux, needs CAP_SYS_NICE or root; otherwise the thread's nice level is
    raised (−5) if allowed.  Returns what was obtained, for the statistics.

    The policy carries SCHED_RESET_ON_FORK, so threads and processes started
    from the loop afterwards (the slave's identification waiters, a child
    process) start under the normal scheduler.  Only the loop thread runs at
    ``LOOP_PRIORITY``; Zenoh's threads run below it
    (:func:`service_threads_priority`), the few Python helper threads at
    ``SERVICE_PRIORITY``.  A 1 kHz loop that sleeps most of its period then
    preempts everything else when its deadline comes.  Before this, the
    whole process (Zenoh's threads and Python callbacks included) ran at
    the loop's priority: they delayed the loop, and on a slow machine the
    real-time threads together came near the kernel's real-time budget
    (95 % of each second per CPU), beyond which it stalls every real-time
    thread for the rest of the second (docs/performance.md).
    """
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0), os.sched_param(priority))
        return f"SCHED_FIFO {priority} ({what})"
    except (AttributeError, PermissionError, OSError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, 0, -5)   # the calling thread on Linux
        return f"nice -5 ({what})"
    except (AttributeError, PermissionError, OSError):
        return "default"


def normal_thread() -> None:
    """Best effort: the calling thread back under the normal scheduler at nice 0 (the loop has ended: what
    the process does next must not hold up a loop that still runs on the same CPU)."""
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.setpriority(os.PRIO_PROCESS, 0, 0)   # undoes realtime_thread's fallback (nice −5)
    except (AttributeError, PermissionError, OSError):
        pass


def service_threads_priority(priority: int = SERVICE_PRIORITY) -> str:
    """Best effort: put the process's other threads (Zenoh's) under SCHED_FIFO at ``priority``, below the loop.

    Call from the loop thread once the Zenoh session and its declarations
    exist; threads Zenoh starts later inherit the policy from the Zenoh
    thread that starts them.  Zenoh's threads carry the peer's samples the
    watchdog waits for: under the normal scheduler any ordinary load (a
    compiler, a browser, a test run) delays them by milliseconds and trips
    the watchdog on a master that is alive (measured in docs/performance.md);
    below the loop's priority they never delay the loop.  No Python code
    runs on them in a control process (streams are polled by the loop,
    queries served by :class:`teleop.transport.query.QueryService`), so they
    never hold the GIL.  Without the privilege their nice level is raised
    instead (−10), if allowed.  A thread that is already real-time (SCHED_FIFO
    or SCHED_RR) keeps the priority it chose: a haptic device's servo thread
    (OpenHaptics', and palpate's stand-in, run at FIFO 80) is started by the
    device's connect, before this call.  Returns what was obtained.
    """
    import os
    import threading

    if not sys.platform.startswith("linux"):
        return "default"
    me = threading.get_native_id()
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return "default"
    got = set()
    for tid in tids:
        if tid == me:
            continue
        try:
            if os.sched_getscheduler(tid) in (os.SCHED_FIFO, os.SCHED_RR):
                got.add("own real-time priority")
                continue
        except (AttributeError, OSError):   # ended meanwhile, or no such call: try to set it below
            pass
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            got.add(f"SCHED_FIFO {priority}")
            continue
        except (AttributeError, PermissionError, OSError):
            pass
        try:
            os.setpriority(os.PRIO_PROCESS, tid, SERVICE_NICE)
            got.add(f"nice {SERVICE_NICE}")
        except (PermissionError, OSError):
            got.add("default")
    return f"{', '.join(sorted(got)) or 'default'} ({len(tids) - 1} threads)"


def check_cpus(cpus) -> set[int]:
    """``cpus`` as a set, if this process may run on every one of them (its affinity now).

    Raises
    ------
    ConfigError
        ``cpus`` empty, or naming a CPU this process may not use (the message lists the ones it may), or no
        CPU affinity on this system.
    """
    import os

    from device.errors import ConfigError

    wanted = {int(c) for c in cpus}
    try:
        available = os.sched_getaffinity(0)
    except AttributeError as exc:   # not Linux
        raise ConfigError("--cpus: this system cannot pin a process to CPUs (no sched_setaffinity)") from exc
    if not wanted or not wanted <= available:
        missing = ", ".join(str(c) for c in sorted(wanted - available)) or "none given"
        raise ConfigError(f"--cpus: CPU {missing} is not available to this process; it may use "
                          f"{', '.join(str(c) for c in sorted(available))} (give one or more of those)")
    return wanted


def pin_process(cpus) -> tuple[int, ...]:
    """Pin this process to ``cpus`` (CPU numbers): every thread it has now, and every thread they start later
    (a new thread inherits its creator's affinity), so call it before the Zenoh session opens.  Returns the
    CPUs now allowed.

    Where it helps (docs/teleoperation.md, "Scheduling"): a loop thread that stays on one CPU keeps its caches
    warm between cycles, and its Zenoh threads waking it on the same CPU need no interrupt from the other one;
    a lab PC can keep its control processes on CPUs isolated from ordinary programs (``isolcpus``).

    Raises
    ------
    ConfigError
        ``cpus`` empty, or naming a CPU this process may not use (the message lists the ones it may).
    """
    import os

    wanted = check_cpus(cpus)
    available = os.sched_getaffinity(0)
    global _UNPINNED
    if _UNPINNED is None:
        _UNPINNED = tuple(sorted(available))
    for tid in os.listdir("/proc/self/task") if os.path.isdir("/proc/self/task") else [0]:
        try:
            os.sched_setaffinity(int(tid), wanted)
        except ProcessLookupError:   # a thread that ended meanwhile
            pass
    return tuple(sorted(os.sched_getaffinity(0)))


#: the CPUs this process could use before :func:`pin_process` first narrowed them (None: never pinned)
_UNPINNED: tuple[int, ...] | None = None


def helper_cpus() -> tuple[int, ...] | None:
    """Where a helper process this one starts (the slave's zone worker) belongs: the CPUs it could use before
    :func:`pin_process`, less the ones it is pinned to now when that leaves any; None if it never pinned
    itself (the helper inherits the process's CPUs)."""
    import os

    if _UNPINNED is None:
        return None
    rest = set(_UNPINNED) - os.sched_getaffinity(0)
    return tuple(sorted(rest or _UNPINNED))


#: glibc's mallopt parameter numbers (malloc.h)
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
#: bytes: allocations from this size up get their own mapping, returned to the system when freed
MMAP_THRESHOLD = 128 * 1024


def steady_allocator() -> bool:
    """Best effort (glibc): keep a long-running process's heap from creeping up; True if set.

    glibc raises its mmap threshold each time a large block is freed, up
    to 32 MB, so that later large blocks (a palpation's record pickled for
    the zone worker, 0.1–0.5 MB; an identification's JSON) come from the
    heap of whichever thread's arena allocates them; the small blocks left
    between them keep that memory from going back, and the process grew by
    5–10 MB an hour at one identification every 9 s (docs/performance.md,
    "Memory").  Fixing the threshold (128 kB, glibc's own starting value)
    stops the adjustment: large blocks are mapped and unmapped as they come
    and go, and free heap tops beyond 128 kB are trimmed.  The number of
    arenas is left alone: fewer arenas would make the loop thread wait on a
    lock held by a Zenoh thread.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(libc.mallopt(M_TRIM_THRESHOLD, MMAP_THRESHOLD))
    except (OSError, AttributeError):   # not glibc (musl has no mallopt)
        return False


def prepare_realtime_process() -> None:
    """Call at process start: a 100 µs GIL switch interval (CPython's default is 5 ms),
    so a callback thread holding the GIL delays the control loop by at most that much;
    a steady allocator (:func:`steady_allocator`); and single-threaded linear algebra
    (:func:`single_threaded_math`)."""
    sys.setswitchinterval(1e-4)
    steady_allocator()
    single_threaded_math()


def single_threaded_math() -> list[dict]:
    """Hold every BLAS and OpenMP thread pool loaded in this process to one thread (threadpoolctl); returns
    the pools as they are now (threadpoolctl's ``threadpool_info``).

    numpy's and scipy's OpenBLAS start a pool as large as the CPUs they saw at import, and
    :func:`service_threads_priority` gives those workers SCHED_FIFO 5 like every thread but the loop.  A
    matrix operation large enough for OpenBLAS to split (the model's QR at start-up) then has the loop thread,
    at SCHED_FIFO 10, spin waiting for a worker that cannot run while it spins on the same CPU: a process
    pinned to one CPU (``--cpus``) hung there for good, and on two busy CPUs it is a stall.  The loops' own
    numerics are 3×3 and compiled; they lose nothing.  threadpoolctl reaches the libraries loaded so far;
    the environment variables they read when loaded hold those loaded later, and the process's children
    (the zone worker: a least-squares fit of four parameters gains nothing from more threads).
    """
    import os

    from threadpoolctl import threadpool_info, threadpool_limits

    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    threadpool_limits(limits=1)   # not as a context: for the rest of the process
    return threadpool_info()


def _read_stat(path: str) -> tuple[str, list[str]]:
    """The command name and the fields after it (field 3, the state, first) of a /proc ``stat`` file.

    The name is in parentheses and may itself hold spaces and parentheses,
    so the fields are split after its last ``)``.  OSError when unreadable.
    """
    with open(path) as fh:
        st = fh.read()
    end = st.rindex(")")
    return st[st.index("(") + 1: end], st[end + 2:].split()


def thread_cpu_seconds() -> dict[str, float]:
    """CPU time (user + system, s) of each of this process's threads, by ``name:tid`` (Linux; {} elsewhere)."""
    import os

    out = {}
    try:
        tids = os.listdir("/proc/self/task")
        tick = os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, AttributeError):
        return out
    for tid in tids:
        try:
            name, fields = _read_stat(f"/proc/self/task/{tid}/stat")
        except OSError:
            continue
        out[f"{name}:{tid}"] = (int(fields[11]) + int(fields[12])) / tick   # fields 14, 15: utime, stime
    return out


def process_age() -> float | None:
    """Seconds since this process started, ≥ 0 (Linux: its start time in /proc/self/stat); None where unreadable.

    The start time (field 22) is in clock ticks since boot, the clock of
    ``CLOCK_BOOTTIME`` (and of /proc/uptime).
    """
    import os

    try:
        start_ticks = int(_read_stat("/proc/self/stat")[1][19])
        return max(0.0, time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError, AttributeError):
        return None


def machine_times() -> dict[str, float]:
    """The machine's CPU time since boot by kind (s, all CPUs, from /proc/stat; {} off Linux).

    ``steal`` is the time the hypervisor ran something else while this
    virtual machine's CPUs had work: on a virtual machine, the part of every
    stall that no setting inside it can remove.
    """
    import os

    try:
        with open("/proc/stat") as fh:
            fields = fh.readline().split()[1:]
        tick = os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, AttributeError):
        return {}
    names = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")
    return {n: int(v) / tick for n, v in zip(names, fields)}


def steal_fraction(before: dict[str, float], after: dict[str, float]) -> float | None:
    """Share of the machine's CPU time stolen by the hypervisor between two :func:`machine_times` readings."""
    if not before or not after:
        return None
    total = sum(after.values()) - sum(before.values())
    return None if total <= 0 else (after.get("steal", 0.0) - before.get("steal", 0.0)) / total


class CpuMeter:
    """CPU used by the whole process (every thread) over an interval, in cores (CPU s per wall s)."""

    def __init__(self) -> None:
        self.start()

    def start(self) -> None:
        import resource

        self._wall = time.monotonic()
        ru = resource.getrusage(resource.RUSAGE_SELF)
        self._cpu = ru.ru_utime + ru.ru_stime
        self._threads = thread_cpu_seconds()
        self._machine = machine_times()

    def summary(self, loop_thread: int | None = None) -> dict:
        """Cores used since :meth:`start`: the process, its loop thread, and the other threads together."""
        import resource
        import threading

        wall = max(time.monotonic() - self._wall, 1e-9)
        ru = resource.getrusage(resource.RUSAGE_SELF)
        cpu = ru.ru_utime + ru.ru_stime - self._cpu
        now = thread_cpu_seconds()
        loop_tid = str(threading.get_native_id() if loop_thread is None else loop_thread)
        per = {k: v - self._threads.get(k, 0.0) for k, v in now.items()}
        loop = sum(v for k, v in per.items() if k.rsplit(":", 1)[-1] == loop_tid)
        top = sorted(per.items(), key=lambda kv: -kv[1])[:8]
        return {"wall_s": wall, "cpu_s": cpu, "cores": cpu / wall, "loop_thread_cores": loop / wall,
                "machine_steal": steal_fraction(self._machine, machine_times()),
                "other_threads_cores": max(cpu - loop, 0.0) / wall,
                "threads_cores": {k: v / wall for k, v in top if v > 0}}


#: a cycle start this late (s) is a stall, kept among the newest ``STALL_LOG`` for a trip's diagnosis
STALL_LOG_MIN = 0.002
STALL_LOG = 64


class RateLoop:
    """Absolute-deadline pacing on a fixed grid: cycle k starts at t0 + k·dt.

    ``wait()`` sleeps until the next deadline and returns the cycle's start
    time.  A cycle that begins after its deadline counts as an overrun; it
    runs at once, but the periods it missed entirely are *skipped*, not
    caught up: the next deadline is the next one of the grid still ahead.
    Catching up (running the missed cycles back to back) was the old
    behaviour, and it was harmful: on one core, a loop that ran fifty cycles
    back to back at real-time priority kept the other loop (master or slave,
    same priority) off the CPU for tens of milliseconds, long enough to trip
    the watchdog; and the cycles it ran read a device that had barely moved.
    A late cycle also yields the CPU once (``sched_yield``), so another
    real-time loop that is due on the same core runs first.

    The sleep ends early by the running average of the kernel's wake-up
    lateness, so cycles start close to their deadline; ``lateness`` collects
    how late each one really began, ``skipped`` counts the periods skipped.

    ``clock`` and ``sleep`` are ``time.monotonic`` and ``time.sleep``
    (replaceable for tests).
    """

    def __init__(self, dt: float, clock=time.monotonic, sleep=time.sleep) -> None:
        reduce_timer_slack()
        self.dt = float(dt)
        self.clock, self.sleep = clock, sleep
        self.t0 = clock()
        self.k = 0
        self.overruns = 0
        self.skipped = 0
        self._wake = 0.0         # EMA of the sleep's overshoot, s
        self.lateness = Samples(50_000)
        self.worst: list[tuple[float, float]] = [(0.0, 0.0)] * 5   # (lateness s, monotonic time), worst first
        self.stalls: collections.deque = collections.deque(maxlen=STALL_LOG)   # the newest starts ≥ STALL_LOG_MIN late
        self._yield = getattr(__import__("os"), "sched_yield", lambda: None)

    def summary(self) -> dict:
        """The loop's statistics for a node's report: overruns, skipped periods, start lateness (µs), worst starts."""
        return {"overruns": self.overruns, "skipped_periods": self.skipped,
                "cycle_start_lateness_us": self.lateness.summary(),
                "worst_late_starts": [{"late_ms": 1e3 * late, "t": t} for late, t in self.worst if late > 0],
                "recent_stalls": [{"late_ms": 1e3 * late, "t": t} for late, t in self.stalls]}

    def _note_late(self, late: float, t: float) -> None:
        """Count a cycle start ``late`` s after its deadline, at monotonic time ``t``, among the worst few if it is."""
        self.lateness.add(late)
        if late > self.worst[-1][0]:               # the worst few, with when they happened (for diagnosis)
            self.worst[-1] = (late, t)
            self.worst.sort(reverse=True)
        if late >= STALL_LOG_MIN:                  # and the newest stalls, whatever the session's worst were
            self.stalls.append((late, t))

    def wait(self) -> float:
        self.k += 1
        deadline = self.t0 + self.k * self.dt
        now = self.clock()
        if now > deadline:
            self.overruns += 1
            missed = int((now - deadline) / self.dt)   # whole periods gone by since this cycle's deadline
            if missed:
                self.k += missed                         # skip them: the next deadline is ahead of now
                self.skipped += missed
            self._note_late(now - deadline, now)
            self._yield()
            return now
        target = deadline - self._wake
        if target > now:
            self.sleep(target - now)
        woke = self.clock()
        self._wake += 0.05 * ((woke - target) - self._wake)
        self._note_late(max(0.0, woke - deadline), woke)
        return max(woke, deadline)


def _percentiles(a: np.ndarray, qs: tuple[int, ...] = (50, 99)) -> dict:
    """``{"p50": …, "p99": …, "max": …, "mean": …}`` of the non-empty array ``a`` (the percentiles ``qs``)."""
    ps = np.percentile(a, qs)
    return {**{f"p{q}": float(p) for q, p in zip(qs, ps)}, "max": float(a.max()), "mean": float(a.mean())}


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
        return {"n": self.n, **_percentiles(a, (50, 90, 99))}


class StageTimes:
    """Where a loop's period goes: the time between consecutive marks of each cycle, for the newest ``window`` cycles.

    The loop takes ``time.perf_counter()`` at each stage boundary and hands
    the marks over once per cycle (:meth:`add`: one slice assignment into a
    preallocated list, 0.36 µs here; a numpy row write took 0.77 µs);
    :meth:`summary` gives per-stage percentiles in µs.  The memory is fixed
    (``window`` × number of marks floats).
    """

    def __init__(self, stages: tuple[str, ...], window: int = 10_000) -> None:
        self.stages = tuple(stages)
        self._k = len(self.stages) + 1
        self._window = int(window)
        self._flat = [0.0] * (self._window * self._k)
        self.n = 0

    def add(self, *marks: float) -> None:
        """The cycle's ``len(stages) + 1`` marks (s, ``time.perf_counter()``), in stage order."""
        k = self._k
        j = (self.n % self._window) * k
        self._flat[j:j + k] = marks
        self.n += 1

    def summary(self, sums: dict[str, tuple[str, ...]] | None = None) -> dict:
        """Per stage: p50, p99, max and mean in µs over the newest cycles, and the whole cycle's (``total``).

        ``sums`` maps a name to stages whose times are added up cycle by
        cycle (e.g. ``{"compute": ("observer", "control", "encode")}``); each
        comes as one more entry, shaped like :meth:`Samples.summary` (``n``,
        p50, p90, p99, max, mean; ``{"n": 0}`` before the first cycle), so a
        loop times those intervals once, here, rather than again with
        :class:`Samples` of their own.

        Raises
        ------
        ValueError
            A name of ``sums`` is a stage, ``n`` or ``total``, or one of its stages is not a stage.
        """
        sums = sums or {}
        for name, parts in sums.items():
            if name in self.stages or name in ("n", "total"):
                raise ValueError(f"StageTimes.summary: the sum {name!r} has the name of an entry of the summary")
            unknown = [p for p in parts if p not in self.stages]
            if unknown or not parts:
                raise ValueError(f"StageTimes.summary: the sum {name!r} needs stages among {', '.join(self.stages)}, "
                                 f"got {', '.join(map(repr, parts)) or 'none'}")
        rows = np.asarray(self._flat).reshape(self._window, self._k)[: min(self.n, self._window)]
        if rows.shape[0] == 0:
            return {"n": 0, **{name: {"n": 0} for name in sums}}
        d = np.diff(rows, axis=1) * 1e6
        out: dict = {"n": int(rows.shape[0])}
        for i, name in enumerate(self.stages):
            out[name] = _percentiles(d[:, i])
        out["total"] = _percentiles(d.sum(axis=1))
        for name, parts in sums.items():
            cols = [self.stages.index(p) for p in parts]
            out[name] = {"n": out["n"], **_percentiles(d[:, cols].sum(axis=1), (50, 90, 99))}
        return out
