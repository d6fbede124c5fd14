"""Loop pacing, stage timers, CPU accounting and process age (teleop.transport.timing), on a fake clock where time
matters; and the wait of a query (teleop.transport.query.ask), which polls a stop check, on a loopback Zenoh session."""

from __future__ import annotations

import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from teleop.transport.query import answer, ask, error_doc
from teleop.transport.session import ZenohOptions, free_port
from teleop.transport.timing import CpuMeter, RateLoop, Samples, StageTimes, process_age

#: this module's import, on the monotonic clock: the process started before it
T_IMPORT = time.monotonic()


class FakeClock:
    """A clock that only moves when told to (``sleep`` moves it by exactly the time asked)."""

    def __init__(self) -> None:
        self.t = 100.0
        self.sleeps = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.sleeps.append(dt)
        self.t += dt


def test_rate_loop_keeps_the_grid_when_on_time():
    clock = FakeClock()
    loop = RateLoop(1e-3, clock=clock, sleep=clock.sleep)
    starts = []
    for _ in range(10):
        starts.append(loop.wait())
        clock.t += 2e-4                                  # a 200 µs cycle
    assert np.allclose(np.diff(starts), 1e-3, atol=1e-12)  # s: one period apart
    assert loop.overruns == 0 and loop.skipped == 0


def test_a_stall_skips_the_missed_periods_instead_of_running_them_back_to_back():
    clock = FakeClock()
    loop = RateLoop(1e-3, clock=clock, sleep=clock.sleep)
    loop.wait()
    clock.t += 10.5e-3                                   # the process was held up for 10.5 periods
    late = loop.wait()
    assert loop.overruns == 1 and loop.skipped == 9      # this cycle runs once, late; the 9 it missed are dropped
    n_sleeps = len(clock.sleeps)
    nxt = loop.wait()                                    # the next one sleeps to the next deadline of the grid
    assert len(clock.sleeps) == n_sleeps + 1
    assert 0 < nxt - late <= 1e-3 + 1e-12                # s: less than one period after the late start
    k = (nxt - 100.0) / 1e-3
    assert abs(k - round(k)) < 1e-6 and round(k) == 12    # on the grid t0 + k·dt: cycle 12 (1 + 1 late + 9 skipped + 1)
    assert loop.overruns == 1
    s = loop.summary()                                   # what a node reports
    assert s["overruns"] == 1 and s["skipped_periods"] == 9
    assert s["worst_late_starts"][0]["late_ms"] == pytest.approx(9.5, abs=1e-6)   # 10.5 ms stall − its own period
    assert s["worst_late_starts"][0]["t"] == pytest.approx(late, abs=1e-12)
    assert [w["late_ms"] for w in s["recent_stalls"]] == [pytest.approx(9.5, abs=1e-6)]   # the on-time ones are not


def test_the_newest_stalls_are_kept_beyond_the_sessions_worst():
    from teleop.transport.timing import STALL_LOG

    clock = FakeClock()
    loop = RateLoop(1e-3, clock=clock, sleep=clock.sleep)
    loop.wait()
    for stall in [20e-3] * 5 + [3e-3 + 1e-5 * i for i in range(STALL_LOG + 3)]:   # five big stalls, then small ones
        clock.t += stall
        loop.wait()
    s = loop.summary()
    assert all(w["late_ms"] > 18.0 for w in s["worst_late_starts"])             # the five big ones: the worst
    recent = [w["late_ms"] for w in s["recent_stalls"]]
    # ms: only the newest (small) ones, 2-4 ms late depending on where on the grid each stall ended
    assert len(recent) == STALL_LOG and min(recent) >= 2.0 and max(recent) < 5.0
    times = [w["t"] for w in s["recent_stalls"]]
    assert times == sorted(times) and times[-1] == pytest.approx(clock.t, abs=1e-9)   # oldest first, to the last


def test_stage_times_split_each_cycle_and_keep_only_the_newest():
    st = StageTimes(("a", "b"), window=100)
    rng = np.random.default_rng(3)
    for _ in range(250):
        t0 = float(rng.uniform(0, 1))
        st.add(t0, t0 + 10e-6, t0 + 30e-6)               # a: 10 µs, b: 20 µs
    s = st.summary()
    assert s["n"] == 100                                 # bounded memory: the window
    assert s["a"]["p50"] == pytest.approx(10.0, abs=1e-3) and s["b"]["max"] == pytest.approx(20.0, abs=1e-3)
    assert s["total"]["mean"] == pytest.approx(30.0, abs=1e-3)


def test_cpu_meter_counts_this_threads_work():
    meter = CpuMeter()
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    x = 0
    while True:                                          # burn 0.2 s of CPU, however long it takes in wall time
        x += sum(range(1000))
        ru = resource.getrusage(resource.RUSAGE_SELF)
        if ru.ru_utime + ru.ru_stime - ru0.ru_utime - ru0.ru_stime >= 0.2:
            break
    s = meter.summary()
    assert s["cpu_s"] >= 0.2 - 1e-3                      # s of CPU, whole process
    assert s["loop_thread_cores"] * s["wall_s"] >= 0.15  # most of it on this thread (/proc ticks of 10 ms)
    assert 0 <= s["cores"] <= 64


def test_a_late_wake_is_counted_and_an_on_time_one_is_not_among_the_worst():
    clock = FakeClock()
    oversleep = [3e-4]                                   # s: the kernel wakes the first sleep 300 µs late, then on time

    def sleep(dt: float) -> None:
        clock.sleep(dt + (oversleep.pop() if oversleep else 0.0))

    loop = RateLoop(1e-3, clock=clock, sleep=sleep)
    loop.wait()
    loop.wait()
    s = loop.summary()
    assert loop.overruns == 0 and s["cycle_start_lateness_us"]["n"] == 2   # both starts counted, neither overran
    assert s["cycle_start_lateness_us"]["max"] == pytest.approx(300.0, abs=1e-3)   # µs
    worst = s["worst_late_starts"]
    assert len(worst) == 1 and worst[0]["late_ms"] == pytest.approx(0.3, abs=1e-6)   # the on-time start is not listed
    assert worst[0]["t"] == pytest.approx(100.0 + 1.3e-3, abs=1e-9)                # when it woke


def test_stage_sums_add_stages_cycle_by_cycle_and_read_like_samples():
    st = StageTimes(("a", "b", "c"), window=500)
    rng = np.random.default_rng(7)
    ref = Samples()
    for _ in range(300):
        t0 = float(rng.uniform(0, 1))
        a, b, c = (float(x) for x in rng.uniform(1e-6, 50e-6, 3))
        st.add(t0, t0 + a, t0 + a + b, t0 + a + b + c)
        ref.add(a + c)                                   # what a loop timed again by hand before
    s = st.summary(sums={"ac": ("a", "c"), "just_b": ("b",)})
    want = ref.summary()
    assert s["ac"].keys() == want.keys()                 # n, p50, p90, p99, max, mean, as the reports read them
    for k in want:
        assert s["ac"][k] == pytest.approx(want[k], abs=1e-6)   # µs (the marks round at ~1e-10 s)
    assert s["just_b"]["p99"] == pytest.approx(s["b"]["p99"], abs=1e-9) and s["just_b"]["n"] == 300
    assert set(s) == {"n", "a", "b", "c", "total", "ac", "just_b"}


def test_stage_sums_before_the_first_cycle_and_misnamed():
    st = StageTimes(("a", "b"))
    assert st.summary(sums={"ab": ("a", "b")}) == {"n": 0, "ab": {"n": 0}}
    for bad in ({"a": ("a",)}, {"total": ("a",)}, {"x": ("a", "z")}, {"x": ()}):
        with pytest.raises(ValueError, match="StageTimes.summary"):
            st.summary(sums=bad)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_process_age_counts_from_the_process_start():
    age = process_age()
    assert age is not None and age >= time.monotonic() - T_IMPORT - 0.02   # s: started before this module's import
    t0 = time.monotonic()                                # a child's age is at most the time it has been running
    out = subprocess.run([sys.executable, "-c", "from teleop.transport.timing import process_age; print(process_age())"],
                         capture_output=True, text=True, timeout=120, check=True).stdout
    wall = time.monotonic() - t0
    assert 0.0 <= float(out) <= wall + 0.02              # s; start times are in 10 ms clock ticks


@pytest.fixture()
def session():
    conf = ZenohOptions(listen=(f"tcp/127.0.0.1:{free_port()}",)).config()   # loopback, no multicast scouting
    with zenoh.open(conf) as z:
        yield z


def test_ask_returns_the_first_reply_ok_or_error(session):
    queryables = []   # kept declared for the test
    queryables.append(session.declare_queryable("asktest/ok", lambda q: answer(q, {"ok": True, "x": 1})))
    queryables.append(session.declare_queryable("asktest/refused", lambda q: answer(q, error_doc("busy"), error=True)))
    queryables.append(session.declare_queryable("asktest/garbage", lambda q: answer(q, b"\xff not json")))
    assert ask(session, "asktest/ok", 30.0) == {"ok": True, "x": 1}
    assert ask(session, "asktest/refused", 30.0) == {"schema_version": 1, "ok": False, "error": "busy"}
    with pytest.raises(ValueError, match="the reply to asktest/garbage is not JSON"):
        ask(session, "asktest/garbage", 30.0)
    with pytest.raises(TimeoutError, match="no reply to asktest/nobody within 30 s"):   # no queryable: ends at once
        ask(session, "asktest/nobody", 30.0)


def test_ask_ends_when_its_check_raises_and_cancels_the_query(session):
    silent = session.declare_queryable("asktest/silent", zenoh.handlers.FifoChannel(4))   # never answers

    class Stop(Exception):
        pass

    calls = []

    def check() -> None:
        calls.append(1)
        if len(calls) == 3:
            raise Stop

    with pytest.raises(Stop):                            # not the TimeoutError of the 60 s (hang guard) timeout
        ask(session, "asktest/silent", 60.0, check=check, period=0.01)
    assert len(calls) == 3                               # the wait ended at the check that raised
    assert silent.try_recv() is not None                 # the query was out: it was cancelled, not never sent


def _fifo_allowed() -> bool:
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except (AttributeError, PermissionError, OSError):
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="thread scheduling read from /proc (Linux)")
@pytest.mark.parametrize("realtime", [True, False])
def test_the_router_runs_zenohs_threads_at_the_service_priority(realtime):
    # between master and slave the router carries the samples the slave's watchdog waits for: its Zenoh threads
    # run at the priority they have in the control processes (SCHED_FIFO 5), its main thread (which only waits)
    # under the normal scheduler; --no-realtime keeps every thread normal
    import os

    from teleop.transport.timing import SERVICE_PRIORITY

    if realtime and not _fifo_allowed():
        pytest.skip("SCHED_FIFO needs root or CAP_SYS_NICE here")
    cmd = [sys.executable, "-m", "teleop.cli", "router", "--listen", f"tcp/127.0.0.1:{free_port()}"]
    proc = subprocess.Popen(cmd + ([] if realtime else ["--no-realtime"]), stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        line = proc.stdout.readline()   # "zenoh router … listening on …": the session and its threads exist
        assert "listening" in line, line
        policies = {}
        for tid in os.listdir(f"/proc/{proc.pid}/task"):
            try:
                policies[int(tid)] = (os.sched_getscheduler(int(tid)), os.sched_getparam(int(tid)).sched_priority)
            except OSError:   # a thread that ended meanwhile
                pass
        main = policies.pop(proc.pid)
        assert main[0] == os.SCHED_OTHER
        assert len(policies) >= 2   # Zenoh's runtime threads
        want = (os.SCHED_FIFO, SERVICE_PRIORITY) if realtime else (os.SCHED_OTHER, 0)
        assert set(policies.values()) == {want}, policies
    finally:
        proc.terminate()
        proc.wait(10)


#: a child process: a thread started before pin_process, one after; prints each thread's allowed CPUs
PIN_CHILD = """
import os, sys, threading
from teleop.transport.timing import pin_process
stop = threading.Event()
before = threading.Thread(target=stop.wait); before.start()
got = pin_process([int(sys.argv[1])])
after = threading.Thread(target=stop.wait); after.start()
print(got, {int(t): sorted(os.sched_getaffinity(int(t))) for t in os.listdir("/proc/self/task")})
stop.set()
"""


def _threads_cpus(pid: int) -> dict[int, list[int]]:
    import os

    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out[int(tid)] = sorted(os.sched_getaffinity(int(tid)))
        except OSError:   # a thread that ended meanwhile
            pass
    return out


def _children_cpus(pid: int) -> dict[int, list[int]]:
    """The allowed CPUs of each multiprocessing child (spawned) of ``pid`` (its main thread); multiprocessing's
    resource tracker, idle, is not one of them."""
    import os

    out = {}
    try:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return out
    for c in map(int, children):
        try:
            if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes():
                out[c] = sorted(os.sched_getaffinity(c))
        except OSError:
            pass
    return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="CPU affinity (Linux)")
def test_pin_process_pins_every_thread_before_and_after_and_names_the_cpus_it_may_use():
    import ast
    import os

    from device.errors import ConfigError
    from teleop.transport.timing import pin_process

    cpu = max(os.sched_getaffinity(0))
    out = subprocess.run([sys.executable, "-c", PIN_CHILD, str(cpu)], capture_output=True, text=True, timeout=60,
                         check=True).stdout
    got, threads = out.split(" ", 1)
    assert ast.literal_eval(got) == (cpu,)
    threads = ast.literal_eval(threads)
    assert len(threads) >= 3 and set(map(tuple, threads.values())) == {(cpu,)}, threads   # main, before, after
    unavailable = max(os.sched_getaffinity(0)) + 1
    with pytest.raises(ConfigError, match=rf"CPU {unavailable} is not available to this process; it may use "):
        pin_process([unavailable])
    with pytest.raises(ConfigError, match="none given"):
        pin_process([])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="CPU affinity read from /proc (Linux)")
def test_the_router_pins_all_its_threads_with_cpus():
    import os

    cpu = min(os.sched_getaffinity(0))
    cmd = [sys.executable, "-m", "teleop.cli", "router", "--listen", f"tcp/127.0.0.1:{free_port()}",
           "--no-realtime", "--cpus", str(cpu)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        line = proc.stdout.readline()   # the session and its threads exist
        assert "listening" in line, line
        threads = _threads_cpus(proc.pid)
        assert len(threads) >= 3 and set(map(tuple, threads.values())) == {(cpu,)}, threads
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="CPU affinity read from /proc (Linux)")
def test_a_slave_with_cpus_runs_every_thread_there_and_reports_it(tmp_path):
    import json
    import os

    cpu = max(os.sched_getaffinity(0))
    stats = tmp_path / "slave.json"
    cmd = [sys.executable, "-m", "teleop.cli", "slave", "--device", "sim", "--listen", f"tcp/127.0.0.1:{free_port()}",
           "--no-realtime", "--duration", "4", "--cpus", str(cpu), "--stats", str(stats)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        seen: dict[int, list[int]] = {}
        workers: dict[int, set] = {}   # the zone worker (a child process): on the CPUs the slave had before
        t_end = time.monotonic() + 60
        while proc.poll() is None and time.monotonic() < t_end:
            seen.update(_threads_cpus(proc.pid))   # every thread it has had, Zenoh's among them
            for pid, cpus in _children_cpus(proc.pid).items():   # every mask a worker was seen with
                workers.setdefault(pid, set()).add(tuple(cpus))
            time.sleep(0.05)
        assert proc.wait(60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert len(seen) >= 5 and set(map(tuple, seen.values())) == {(cpu,)}, seen
    # started on the CPUs the slave had before less its own (all of them if it had only that one), from its start
    rest = tuple(sorted(os.sched_getaffinity(0) - {cpu})) or (cpu,)
    assert workers and all(masks == {rest} for masks in workers.values()), workers
    assert json.loads(stats.read_text())["cpus"] == [cpu]


#: a child process set up as a control process pinned to one CPU: loop thread at FIFO 10, every other thread
#: (the BLAS workers among them) at FIFO 5; scipy's BLAS loaded only after the set-up (as a lazy import would);
#: then a QR large enough for OpenBLAS to split
QR_CHILD = """
import sys
import numpy as np
from threadpoolctl import threadpool_info
from teleop.transport.timing import pin_process, prepare_realtime_process, realtime_thread, service_threads_priority
prepare_realtime_process()
import scipy.linalg
pin_process([int(sys.argv[1])])
realtime_thread(); service_threads_priority()
scipy.linalg.qr(np.random.default_rng(0).standard_normal((600, 600)))
print(sorted({p["num_threads"] for p in threadpool_info()}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="CPU affinity and SCHED_FIFO (Linux)")
def test_linear_algebra_in_a_pinned_realtime_process_runs_on_one_thread():
    # numpy's and scipy's OpenBLAS pools held to one thread: with two, a QR had the FIFO 10 loop thread spin for
    # a FIFO 5 worker on the same CPU, and a slave pinned with --cpus hung at start-up for good
    import os

    if not _fifo_allowed():
        pytest.skip("SCHED_FIFO needs root or CAP_SYS_NICE here")
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one CPU: OpenBLAS starts no workers (its pool is sized from the CPUs), so there is no pool to hold")
    out = subprocess.run([sys.executable, "-c", QR_CHILD, str(max(os.sched_getaffinity(0)))], capture_output=True,
                         text=True, timeout=60, check=False)   # a hang is killed (SIGKILL) at 60 s: the test fails
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[1]", out.stdout   # every pool loaded (BLAS, OpenMP): one thread


#: a child process: a thread that made itself real-time (as a haptic device's servo thread does), one that did
#: not; then the service priority given to "the other threads"; prints each one's policy and priority
SERVICE_CHILD = """
import os, threading
from teleop.transport.timing import service_threads_priority
ready, stop, tids = threading.Barrier(3), threading.Event(), {}
def servo():
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20)); tids["servo"] = threading.get_native_id()
    ready.wait(); stop.wait()
def other():
    tids["other"] = threading.get_native_id(); ready.wait(); stop.wait()
ts = [threading.Thread(target=servo), threading.Thread(target=other)]
[t.start() for t in ts]; ready.wait()
got = service_threads_priority()
print({k: (os.sched_getscheduler(v), os.sched_getparam(v).sched_priority) for k, v in tids.items()}, "|", got)
stop.set()
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="thread scheduling (Linux)")
def test_the_service_priority_leaves_a_devices_own_realtime_thread_alone():
    # the Touch's servo thread (OpenHaptics', the stand-in's) runs at SCHED_FIFO 80 from the device's connect; the
    # service priority, given after the connect, must not bring it down to 5, below the loop
    import ast
    import os

    from teleop.transport.timing import SERVICE_PRIORITY

    if not _fifo_allowed():
        pytest.skip("SCHED_FIFO needs root or CAP_SYS_NICE here")
    out = subprocess.run([sys.executable, "-c", SERVICE_CHILD], capture_output=True, text=True, timeout=60, check=True)
    policies, got = out.stdout.split(" | ")
    policies = ast.literal_eval(policies)
    assert policies["servo"] == (os.SCHED_FIFO, 20), policies
    assert policies["other"] == (os.SCHED_FIFO, SERVICE_PRIORITY), policies
    assert "own real-time priority" in got, got
