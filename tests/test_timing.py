"""Loop pacing, stage timers and CPU accounting (teleop.transport.timing), on a fake clock where time matters."""

from __future__ import annotations

import resource

import numpy as np
import pytest

from teleop.transport.timing import CpuMeter, RateLoop, StageTimes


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
