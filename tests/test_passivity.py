"""Time-domain passivity (teleop.control.passivity): the pure controllers, the port books, and a delayed loop."""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest

from teleop.control.passivity import (
    MasterPassivity,
    PassivityConfig,
    SlavePassivity,
    admittance_pc,
    dot,
    impedance_pc,
    split_power,
)

DT = 1e-3
EXACT = PassivityConfig(jump_limit=0.0)   # no jump limit: exactly passive


def vec(rng, scale):
    return tuple(float(x) for x in rng.normal(0.0, scale, 3))


def test_power_splits_into_energy_in_and_out():
    assert split_power(2.0, DT) == (0.0, 2.0 * DT)
    assert split_power(-3.0, DT) == (3.0 * DT, 0.0)
    assert split_power(0.0, DT) == (0.0, 0.0)


def test_each_controller_dissipates_exactly_the_deficit():
    rng = np.random.default_rng(0)
    n_exact = n_capped = 0
    for _ in range(2000):
        f, v = vec(rng, 1.0), vec(rng, 0.1)
        p = dot(f, v)
        if p <= 0:   # nothing leaves the port this period: nothing to do, whatever the deficit
            assert impedance_pc(f, v, -1.0, DT) == (f, 0.0) and admittance_pc(v, f, -1.0, DT) == (v, 0.0)
            continue
        w0 = float(rng.uniform(-1e-4, 1e-4))               # the observer before this period, J
        w = w0 - p * DT                                    # with this period's output counted
        g, alpha = impedance_pc(f, v, w, DT)
        u, beta = admittance_pc(v, f, w, DT)
        assert np.allclose(np.subtract(g, f), -alpha * np.array(v)) and np.allclose(np.subtract(u, v), -beta * np.array(f))
        if w >= 0:
            assert alpha == beta == 0
        elif w0 >= 0:   # not negative to begin with: exact, dt P' = W₀ (the deficit dissipated, no more)
            n_exact += 1
            assert dot(g, v) * DT == pytest.approx(p * DT + w, abs=1e-15) and dot(f, u) * DT == pytest.approx(p * DT + w, abs=1e-15)
        else:           # already in deficit: capped where the power leaving reaches zero, never reversed
            n_capped += 1
            assert dot(g, v) == pytest.approx(0.0, abs=1e-12) and dot(f, u) == pytest.approx(0.0, abs=1e-12)
        assert dot(g, g) <= dot(f, f) + 1e-12          # the damper never adds force beyond the reflected one
    assert n_exact > 100 and n_capped > 100


def test_the_master_port_stays_passive_against_any_remote_energy_when_uncapped():
    """Random forces and velocities, the other port's energy-in arriving late, lost and out of order: with no
    cap the observed energy never goes below zero (to rounding), and the books add up."""
    rng = np.random.default_rng(1)
    port = MasterPassivity(EXACT, DT)
    remote = 0.0
    history = deque(maxlen=80)
    for _ in range(20_000):
        remote += abs(float(rng.normal(0.0, 1e-5)))
        history.append(remote)
        if rng.random() < 0.7:                                   # 30 % lost
            port.receive(history[int(rng.integers(0, len(history)))])   # any delay up to 80 periods
        f = port.step(vec(rng, 1.0), vec(rng, 0.05), lambda f: f)
        assert math.isfinite(sum(f))
    s = port.summary()
    assert s["min_observed_energy_J"] >= -1e-12
    assert s["active_fraction"] > 0.05 and s["dissipated_J"] > 0
    assert s["energy_out_J"] <= s["remote_energy_in_J"] + 1e-12


def test_the_slave_port_stays_passive_with_drift_compensation_spending_only_the_surplus():
    rng = np.random.default_rng(2)
    port = SlavePassivity(EXACT, DT)
    remote = 0.0
    p_d = np.zeros(3)
    for k in range(20_000):
        remote += abs(float(rng.normal(0.0, 1e-5)))
        if k % 7:
            port.receive(remote - abs(float(rng.normal(0.0, 1e-3))))   # late, noisy (never above the truth)
        p_d = p_d + rng.normal(0.0, 1e-4, 3)
        port.step(tuple(p_d.tolist()), vec(rng, 1.0))
    s = port.summary()
    assert s["min_observed_energy_J"] >= -1e-12
    assert s["active_fraction"] > 0.05 and s["dissipated_J"] > 0


def test_drift_compensation_brings_the_command_back_to_the_master_in_free_motion():
    port = SlavePassivity(PassivityConfig(), DT)
    port.receive(0.0)
    p = np.array([0.1, 0.0, 0.05])
    port.step(tuple(p), (0.0, 0.0, 0.0))
    for _ in range(200):     # pushing into a 2 N force with no energy: the command is held back
        p = p + np.array([0.0, 0.0, -1e-5])                     # 1 cm/s towards the tissue
        c = port.step(tuple(p), (0.0, 0.0, -2.0))
    drift = np.linalg.norm(p - c)
    assert drift > 1.5e-3                                        # the resistor let the command lag 1.5 mm and more
    assert port.summary()["min_observed_energy_J"] >= -1e-9
    for _ in range(2000):    # free motion (no force): compensation costs nothing and closes the gap (τ = 0.2 s)
        c = port.step(tuple(p), (0.0, 0.0, 0.0))
    assert np.linalg.norm(p - c) < 1e-5


def test_the_master_controller_force_changes_by_at_most_the_jump_limit_per_period():
    """A hand yielding along a 2 N reflected force with no energy from the slave: the damper's force grows by at
    most 0.02 N a period (the deficit this leaves stays within the tolerance), always damps, never exceeds the
    reflected force's component along the motion, and W ≥ −tolerance throughout."""
    cfg = PassivityConfig(jump_limit=0.02, jump_tolerance=5e-3)
    port = MasterPassivity(cfg, DT)
    rng = np.random.default_rng(3)
    f = (0.0, 0.0, 2.0)
    prev = 0.0
    speed = 0.01
    limited = 0
    for _ in range(4000):
        speed = max(1e-4, 0.99 * speed + 0.01 * 0.01 + float(rng.normal(0.0, 5e-4)))   # smooth, along the force
        v = (0.0, 0.0, speed)
        out = np.array(port.step(f, v, lambda x: x))
        pc = out - np.array(f)
        m = float(np.linalg.norm(pc))
        assert dot(tuple(pc), v) <= 1e-12 and m <= 2.0 + 1e-12   # a damper, within the cap
        if abs(m - prev) <= 0.02 + 1e-12:
            limited += 1
        else:   # a bigger step only when the deficit would pass the tolerance
            assert port.w >= -5e-3 - 1e-9
        assert port.w_min >= -5e-3 - 2.0 * speed * DT       # W ≥ −tolerance (to one period's worth)
        prev = m
    assert limited > 3000 and port.active > 1000


def test_a_limited_damper_never_outlives_the_force_it_damps():
    """The kick the jump limit must not cause: the hand yields to 2 N with no energy (the damper cancels it), then
    the reflected force drops to zero — the applied force is zero at once, not a decaying push the other way."""
    port = MasterPassivity(PassivityConfig(jump_limit=0.02, jump_tolerance=1e-3), DT)
    v = (0.0, 0.0, 0.01)
    for _ in range(500):
        out = port.step((0.0, 0.0, 2.0), v, lambda x: x)
    assert abs(out[2]) < 0.05                                   # cancelled: nothing to pay for it
    for _ in range(5):
        out = port.step((0.0, 0.0, 0.0), v, lambda x: x)
        assert out == (0.0, 0.0, 0.0)
    for _ in range(5):                                          # and a force against the motion is left alone
        assert port.step((0.0, 0.0, -1.0), v, lambda x: x) == (0.0, 0.0, -1.0)


def test_a_hand_held_almost_still_against_a_force_stays_passive():
    """3 N with the stylus creeping at 30 µm/s (a held hand and a differentiator's noise): the controller still
    acts, however small the velocity, and W stays within the tolerance."""
    port = MasterPassivity(PassivityConfig(), DT)
    for _ in range(30_000):
        port.step((0.0, 0.0, 3.0), (0.0, 0.0, 3e-5), lambda x: x)
    assert port.w_min >= -1e-3 - 1e-9 and port.active > 0


def test_a_new_sender_s_energy_counts_from_zero():
    """A restarted master (or another one followed after a re-arm) sends energy from zero again: after
    new_remote the slave follows its energy instead of waiting for it to pass the old master's total."""
    port = SlavePassivity(PassivityConfig(), DT)
    port.receive(5.0)                                           # the old master's total
    port.step((0.0, 0.0, 0.0), (0.0, 0.0, -1.0))
    port.new_remote()
    assert port.w == 0.0 and port.remote_in == 0.0
    port.receive(0.01)                                          # the new master's first 10 mJ
    assert port.w == pytest.approx(0.01)
    p = 0.0
    for _ in range(100):                                        # 1 cm/s into a 1 N force: 10 mW, paid by the credit
        p -= 1e-5
        c = port.step((0.0, 0.0, p), (0.0, 0.0, -1.0))
    assert c[2] == pytest.approx(p, abs=1e-9) and port.active == 0


def test_the_newest_energy_is_kept_and_non_finite_inputs_never_reach_the_books():
    port = MasterPassivity(PassivityConfig(), DT)
    port.receive(2.0)
    port.receive(1.0)            # older: reordered, or the one before a loss
    assert port.remote_in == 2.0
    out = port.step((math.nan, 0.0, 0.0), (0.1, 0.0, 0.0), lambda f: f)
    assert math.isnan(out[0]) and port.e_out == 0.0 and port.nonfinite == 1 and port.periods == 0
    slave = SlavePassivity(PassivityConfig(), DT)
    assert math.isnan(slave.step((math.nan, 0.0, 0.0), (0.0, 0.0, 1.0))[0])   # returned as it came, for the law's guard
    assert slave.e_out == 0.0 and slave.nonfinite == 1
    c = slave.step((0.1, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert c == (0.1, 0.0, 0.0) and math.isfinite(slave.w)        # follows again from there


def test_with_the_controller_off_the_books_still_run_and_nothing_changes():
    off = PassivityConfig(enabled=False)
    port = MasterPassivity(off, DT)
    f, v = (0.0, 0.0, 1.0), (0.0, 0.0, 0.1)
    assert port.step(f, v, lambda x: x) == f
    assert port.e_out == pytest.approx(0.1 * DT) and port.w < 0 and port.active == 0
    slave = SlavePassivity(off, DT)
    slave.step((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    assert slave.step((0.0, 0.0, 1e-4), (0.0, 0.0, 1.0)) == (0.0, 0.0, 1e-4)
    assert slave.e_out == pytest.approx(0.1 * DT)


def test_energy_exchanged_while_the_slave_does_not_follow_is_not_the_networks():
    """The slave palpating: the reflected force works on the hand, but the loop through the channel is open, so
    the controller does not act, nothing of it is sent (it would be credit for the slave later) or observed,
    and W restarts at 0 when the loop closes."""
    for enabled in (True, False):
        port = MasterPassivity(PassivityConfig(enabled=enabled), DT)
        f, v = (0.0, 0.0, 1.5), (0.0, 0.0, 0.01)                 # the hand yields to a 1.5 N palpation force
        for _ in range(500):
            assert port.step(f, v, lambda x: x, closed=False) == f
        assert port.energies() == (0.0, 0.0, 0.0) and port.w == 0.0 and port.active == 0
        assert port.summary()["open_loop_energy_out_J"] == pytest.approx(1.5 * 0.01 * 0.5)
        port.step((0.0, 0.0, 0.0), v, lambda x: x, closed=True)   # following again
        assert port.w == pytest.approx(0.0, abs=1e-15) and port.w_min == 0.0
        for _ in range(100):                                      # closed, with no energy from the slave
            port.step(f, v, lambda x: x, closed=True)
        s = port.summary()
        if enabled:
            assert s["network_created_J"] <= 1e-3 + 1e-9 and s["min_observed_energy_J"] >= -1e-3 - 1e-9
        else:
            assert s["network_created_J"] == pytest.approx(1.5 * 0.01 * 0.1) and port.w_min == pytest.approx(-1.5e-3)
        port.step(f, v, lambda x: x, closed=False)                # opens again: the stretch's deficit is kept
        assert port.summary()["network_created_J"] == pytest.approx(s["network_created_J"])
        assert port.open_periods == 501


# ---------------------------------------------------------------- a delayed 1-DOF loop
def delayed_loop(delay_periods: int, enabled: bool, seconds: float = 6.0):
    """One axis: a hand (150 N/m, 3 N·s/m) pushing a 0.1 kg master towards a wall; the master's position goes to
    a 0.1 kg slave tracking it with 300 N/m, 5 N·s/m against a 300 N/m tissue; the tissue force comes back and
    is reflected.  Each direction delayed by ``delay_periods`` ms.  Returns (peak-to-peak slave motion over
    the last 2 s in m, master books, slave books)."""
    cfg = PassivityConfig(enabled=enabled)
    mp, sp = MasterPassivity(cfg, DT), SlavePassivity(cfg, DT)
    xm = vm = xs = vs = 0.0
    goal, wall, m, kh, bh, k, d, ke = 0.01, 0.005, 0.1, 150.0, 3.0, 300.0, 5.0, 300.0
    fwd = deque([(0.0, 0.0)] * delay_periods)
    back = deque([(0.0, 0.0)] * delay_periods)
    tail = []
    n = int(seconds / DT)
    for i in range(n):
        fwd.append((xm, mp.e_in))
        pd, e_master = fwd.popleft()
        fe = ke * (xs - wall) if xs > wall else 0.0
        sp.receive(e_master)
        pc = sp.step((pd, 0.0, 0.0), (fe, 0.0, 0.0))[0]
        back.append((fe, sp.e_in))
        fe_rx, e_slave = back.popleft()
        mp.receive(e_slave)
        fm = mp.step((-fe_rx, 0.0, 0.0), (vm, 0.0, 0.0), lambda f: f)[0]
        h = DT / 10
        for _ in range(10):
            vm += (kh * (goal - xm) - bh * vm + fm) / m * h
            xm += vm * h
            fs = k * (pc - xs) - d * vs - (ke * (xs - wall) if xs > wall else 0.0)
            vs += fs / m * h
            xs += vs * h
        if i >= n - int(2.0 / DT):
            tail.append(xs)
    return max(tail) - min(tail), mp.summary(), sp.summary()


@pytest.mark.parametrize("delay_ms", [25, 100])
def test_a_delayed_loop_that_oscillates_without_the_controllers_is_held_with_them(delay_ms):
    amp_off, m_off, _ = delayed_loop(delay_ms, False)
    amp_on, m_on, s_on = delayed_loop(delay_ms, True)
    assert amp_off > 5e-3                                           # sustained oscillation of 5 mm and more
    assert m_off["min_observed_energy_J"] < -0.05                   # the network created energy: 50 mJ and more
    assert amp_on < 0.5e-3                                          # held: under 0.5 mm
    assert m_on["min_observed_energy_J"] > -0.01 and s_on["min_observed_energy_J"] > -1e-4   # caps: 10 mJ, 0.1 mJ
    assert m_on["dissipated_J"] + s_on["dissipated_J"] > 0
