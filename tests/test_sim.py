"""The simulated Omni: determinism, quantisation, saturation, modes, integrators."""

from __future__ import annotations

import time

import numpy as np
import pytest

from device.errors import ConfigError, JointLimitError
from device.tissue.materials import get_material
from device.backends.sim import SimConfig, SimulatedOmni
from device.tissue.laws import TissueSurface, Zone


def _press(sim: SimulatedOmni, seconds: float, force=1.0):
    """Gravity compensation + a downward force + a lateral hold (uses only q)."""
    kin, plant = sim.kinematics, sim.plant
    p0 = kin.fk(sim.read().q)
    q_prev = sim.read().q
    out = []
    for _ in range(int(seconds / sim.period)):
        st = sim.read()
        p, J = kin.fk_and_J(st.q)
        v = J @ (st.q - q_prev) / sim.period
        q_prev = st.q
        f = 200.0 * (p0 - p) - 4.0 * v
        f[2] = -force
        sim.write(plant.g(st.q) + J.T @ f)
        out.append(sim.ground_truth())
    return out


def _surface(seed=0, **kw):
    return TissueSurface(point=(0.18, 0, 0.0302), zones=[Zone("z", get_material("dragon-skin-30"), (0, 0), 0.03)], seed=seed, **kw)


def test_same_seed_same_trajectory_and_different_seed_differs():
    def run(seed):
        sim = SimulatedOmni(SimConfig(seed=seed, position_noise=1e-4, torque_noise=1e-3), environments=[_surface(seed)])
        with sim:
            return np.array([t.q for t in _press(sim, 0.3)])

    a, b, c = run(1), run(1), run(2)
    assert np.array_equal(a, b)
    assert np.max(np.abs(a - c)) > 1e-6


def test_encoder_quantisation_is_to_the_stated_resolution():
    sim = SimulatedOmni(SimConfig())
    res = sim.encoder_resolution
    assert res == pytest.approx(0.055e-3 / np.array([0.2665, 0.2665, 0.1325]))
    with sim:
        for _ in range(200):
            q = sim.read().q
            truth = sim.ground_truth().q
            counts = q / res
            assert np.max(np.abs(counts - np.round(counts))) < 1e-6
            assert np.all(np.abs(q - truth) <= res / 2 + 1e-12)
            sim.write(np.array([0.0, 0.02, 0.0]))


def test_dac_quantisation_and_saturation():
    sim = SimulatedOmni(SimConfig(dac_bits=8))
    step = sim.torque_limit / 2**7
    with sim:
        applied = sim.write(np.array([0.0123, -0.0456, 5.0]))
    assert np.allclose(applied / step, np.round(applied / step))
    assert np.all(np.abs(applied - np.array([0.0123, -0.0456, sim.torque_limit[2]])) <= step / 2 + 1e-12)
    # 3.3 N at full reach: τ limit = 3.3 N × lever
    assert sim.torque_limit == pytest.approx(3.3 * np.array([0.2665, 0.2665, 0.1325]))


def test_contact_force_equilibrium_and_never_pulling():
    sim = SimulatedOmni(SimConfig(), environments=[_surface()])
    with sim:
        truths = _press(sim, 1.5, force=1.0)
        # lift off hard: the tissue must never pull the tip back
        for _ in range(300):
            st = sim.read()
            sim.write(sim.plant.g(st.q) + sim.kinematics.J(st.q).T @ np.array([0, 0, 2.0]))
            truths.append(sim.ground_truth())
    fz = np.array([t.force_on_env[2] for t in truths])  # F_e: the tip pushes down (−z) on the tissue
    assert np.all(fz <= 1e-12)
    assert np.mean(fz[1000:1500]) == pytest.approx(-1.0, abs=0.02)  # static equilibrium with the 1 N push
    assert fz[-1] == 0.0


def test_frozen_and_aba_integrators_agree_in_contact():
    runs = {}
    for integ in ("frozen", "aba"):
        sim = SimulatedOmni(SimConfig(integrator=integ, encoder_resolution=(0, 0, 0)), environments=[_surface()])
        with sim:
            runs[integ] = np.array([np.r_[t.p, t.force_on_env] for t in _press(sim, 1.0, force=1.2)])
    dp = np.max(np.abs(runs["frozen"][:, :3] - runs["aba"][:, :3]))
    df = np.max(np.abs(runs["frozen"][:, 3:] - runs["aba"][:, 3:]))
    assert dp < 5e-6   # m: a tenth of the Omni's 0.055 mm resolution
    assert df < 5e-3   # N


def test_moving_surface_pushes_the_tip():
    surf = _surface(motion=lambda t: 2e-3 * min(t, 0.5) / 0.5)  # rises 2 mm in 0.5 s
    sim = SimulatedOmni(SimConfig(), environments=[surf])
    with sim:
        truths = _press(sim, 1.0, force=0.2)
    assert max(t.contact.f_normal for t in truths) > 0.2


def test_realtime_mode_follows_the_wall_clock():
    sim = SimulatedOmni(SimConfig(mode="realtime"))
    with sim:
        t0 = sim.read().t
        time.sleep(0.1)
        t1 = sim.read().t
    assert 0.09 <= t1 - t0 <= 0.2


def test_config_and_start_errors():
    with pytest.raises(ConfigError, match="mode"):
        SimConfig(mode="turbo")
    with pytest.raises(ConfigError, match="substeps"):
        SimConfig(substeps=0)
    with pytest.raises(JointLimitError, match="joint 3"):
        SimulatedOmni(SimConfig(q0=(0.0, 0.4, 0.5)))


def test_ground_truth_is_not_part_of_the_device_interface():
    from device.backends.base import Device

    assert not hasattr(Device, "ground_truth")
    sim = SimulatedOmni(SimConfig())
    with sim:
        st = sim.read()
    assert set(vars(st)) == {"t", "q"}  # a reading carries positions and time only
