"""The watchdog's arming, confirmation, latching and re-arming (simulated clock)."""

from __future__ import annotations

import math

from teleop.control.watchdog import TripKind, Watchdog


def run(wd: Watchdog, rx_times, until: float, gaps=lambda t: 0, dt: float = 1e-3):
    """Step a 1 kHz loop; rx_times(t) gives the newest receive time at t. Returns the trip time or None."""
    for k in range(int(round(until / dt))):
        t = k * dt
        if not wd.check(t, rx_times(t), gaps(t)):
            return t
    return None


def test_arms_only_after_a_healthy_stream_and_trips_within_timeout_plus_confirm():
    wd = Watchdog(timeout=0.015, confirm=0.002, arm_after=0.5)
    silence_at = 1.0
    tripped = run(wd, lambda t: min(t, silence_at), until=2.0)
    assert wd.tripped and wd.kind is TripKind.SILENT and "no sample" in wd.reason
    # sampled at 1 kHz: the first check past 15 ms is at 16 ms, confirmed 2 ms later: 18 ms, within 20 ms
    assert 0.015 + 0.002 - 1e-9 <= tripped - silence_at <= 0.015 + 0.002 + 0.002 + 1e-9
    wd2 = Watchdog(arm_after=0.5)
    assert run(wd2, lambda t: t if t < 0.3 else 0.3, until=1.0) is None   # silent before arming: no trip
    assert not wd2.armed and wd2.kind is TripKind.NONE


def test_a_hiccup_of_the_receiver_is_not_taken_for_silence():
    wd = Watchdog(timeout=0.015, confirm=0.002, arm_after=0.1)

    def rx(t):   # the receiving process stalls 16 ms at t = 1 s; the queued samples arrive 1 ms after it resumes
        if 1.0 <= t < 1.017:
            return 1.0
        return t

    assert run(wd, rx, until=2.0) is None and not wd.tripped


def test_lost_samples_trip_and_trips_are_latched_until_rearm():
    wd = Watchdog(max_gap=20, arm_after=0.1)
    tripped = run(wd, lambda t: t, until=1.0, gaps=lambda t: 0 if t < 0.5 else 25)
    assert tripped is not None and wd.kind is TripKind.SAMPLES_LOST and "25 samples lost" in wd.reason
    assert not wd.check(tripped + 0.1, tripped + 0.1, 25)   # fresh samples do not clear it
    wd.rearm(2.0, 25)
    assert wd.check(2.001, 2.001, 25) and not wd.tripped and wd.trips == 1 and wd.kind is TripKind.NONE and wd.reason == ""
    assert not math.isnan(wd.timeout)


def jittered_arrivals(rng, seconds: float, delay: float, jitter: float, dt: float = 1e-3):
    """Arrival times of a 1 kHz stream through a TCP link with ``delay`` ± ``jitter`` (uniform): a byte stream
    keeps the order, so each sample arrives no earlier than the one before (teleop.transport.link)."""
    import numpy as np

    sent = np.arange(int(seconds / dt)) * dt
    return np.maximum.accumulate(sent + delay + rng.uniform(-jitter, jitter, sent.size))


def test_jitter_within_the_configured_bound_never_trips_and_a_cut_link_still_does():
    """A timeout of 14 ms + 2 J (what ``palpate loopback --jitter-ms J`` sets) against a minute of a stream
    jittered by ± J: no trip and no fade; then the link is cut and the trip comes within timeout + confirm + one
    period of the last arrival."""
    import bisect

    import numpy as np

    from teleop.nodes.master import fade_factor

    rng = np.random.default_rng(7)
    for jitter in (0.002, 0.010, 0.050):
        arrivals = jittered_arrivals(rng, 60.0, 0.1, jitter)
        if jitter >= 0.010:   # gaps the default 14 ms timeout would take for a lost master
            assert np.diff(arrivals).max() > 0.014
        timeout = 0.014 + 2 * jitter
        wd = Watchdog(timeout=timeout)
        fade = (0.005 + 2 * jitter, 0.015 + 2 * jitter)
        t_cut = arrivals[-1]
        dt = 1e-3
        tripped = None
        for k in range(int(0.2 / dt), int((t_cut + 1.0) / dt)):
            now = k * dt
            i = bisect.bisect_right(arrivals, now) - 1
            rx = arrivals[i] if i >= 0 else -math.inf
            if i >= 0 and now < t_cut:
                assert fade_factor(now - rx, *fade) == 1.0, (jitter, now)
            if not wd.check(now, rx, 0):
                tripped = now
                break
        assert wd.armed and tripped is not None and tripped > t_cut, (jitter, tripped, t_cut)
        assert tripped - t_cut <= timeout + wd.confirm + dt + 1e-9
