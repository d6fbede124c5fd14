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
EXACT = PassivityConfig(alpha_max=math.inf, beta_max=math.inf, jump_limit=0.0)   # no caps: exactly passive


def vec(rng, scale):
    return tuple(float(x) for x in rng.normal(0.0, scale, 3))


def test_power_splits_into_energy_in_and_out():
    assert split_power(2.0, DT) == (0.0, 2.0 * DT)
    assert split_power(-3.0, DT) == (3.0 * DT, 0.0)
    assert split_power(0.0, DT) == (0.0, 0.0)


def test_each_controller_dissipates_exactly_the_deficit():
    rng = np.random.default_rng(0)
    for _ in range(500):
        f, v = vec(rng, 1.0), vec(rng, 0.1)
        w = -abs(float(rng.normal(0.0, 1e-3)))       # a deficit with this period's output counted, J
        g, alpha = impedance_pc(f, v, w, DT, math.inf)
        assert alpha > 0 and dot(g, v) * DT == pytest.approx(dot(f, v) * DT + w, abs=1e-15)   # dt P' = dt P + W
        u, beta = admittance_pc(v, f, w, DT, math.inf)
        assert beta > 0 and dot(f, u) * DT == pytest.approx(dot(f, v) * DT + w, abs=1e-15)
        # capped: never more than the cap, and the direction of the correction is −v (−F)
        g, alpha = impedance_pc(f, v, w, DT, 2.0)
        assert alpha <= 2.0 and np.allclose(np.subtract(g, f), -alpha * np.array(v))
    assert impedance_pc((1.0, 0, 0), (0.1, 0, 0), 0.5, DT, math.inf) == ((1.0, 0.0, 0.0), 0.0)   # W ≥ 0: no action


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
    cfg = PassivityConfig(jump_limit=0.02)
    port = MasterPassivity(cfg, DT)
    rng = np.random.default_rng(3)
    f = (0.0, 0.0, 2.0)
    prev = np.zeros(3)
    for _ in range(2000):
        v = vec(rng, 0.05)
        out = np.array(port.step(f, v, lambda x: x))
        pc = out - np.array(f)
        assert np.linalg.norm(pc - prev) <= 0.02 + 1e-12 or np.linalg.norm(pc) == 0.0
        assert dot(tuple(pc), v) <= 1e-12                        # it only ever damps
        prev = pc


def test_the_newest_energy_is_kept_and_non_finite_inputs_never_reach_the_books():
    port = MasterPassivity(PassivityConfig(), DT)
    port.receive(2.0)
    port.receive(1.0)            # older: reordered, or the one before a loss
    assert port.remote_in == 2.0
    out = port.step((math.nan, 0.0, 0.0), (0.1, 0.0, 0.0), lambda f: f)
    assert math.isnan(out[0]) and port.e_out == 0.0 and port.nonfinite == 1 and port.periods == 0
    slave = SlavePassivity(PassivityConfig(), DT)
    assert slave.step((math.nan, 0.0, 0.0), (0.0, 0.0, 1.0))[0] != 0.0   # returned as it came, for the law's guard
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
