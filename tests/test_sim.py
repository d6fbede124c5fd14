"""The simulated Omni: determinism, quantisation, saturation, modes, integrators."""

from __future__ import annotations

import time

import numpy as np
import pytest

from device.backends import sim_kernel
from device.backends.hand import HandImpedance
from device.backends.sim import SimConfig, SimulatedOmni
from device.errors import ConfigError, JointLimitError
from device.tissue.laws import (
    CubicLaw,
    HuntCrossleyLaw,
    LinearCubicLaw,
    LinearLaw,
    Material,
    TabulatedLaw,
    TissueSurface,
    Zone,
)
from device.tissue.materials import get_material
from device.tissue.phantoms import get_phantom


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


@pytest.mark.parametrize("frozen", ["frozen", "compiled"])
def test_frozen_and_aba_integrators_agree_in_contact(frozen):
    runs = {}
    for integ in (frozen, "aba"):
        sim = SimulatedOmni(SimConfig(integrator=integ, encoder_resolution=(0, 0, 0)), environments=[_surface()])
        with sim:
            runs[integ] = np.array([np.r_[t.p, t.force_on_env] for t in _press(sim, 1.0, force=1.2)])
    dp = np.max(np.abs(runs[frozen][:, :3] - runs["aba"][:, :3]))
    df = np.max(np.abs(runs[frozen][:, 3:] - runs["aba"][:, 3:]))
    assert dp < 5e-6   # m: a tenth of the Omni's 0.055 mm resolution
    assert df < 5e-3   # N


def test_moving_surface_pushes_the_tip():
    surf = _surface(motion=lambda t: 2e-3 * min(t, 0.5) / 0.5)  # rises 2 mm in 0.5 s
    sim = SimulatedOmni(SimConfig(), environments=[surf])
    with sim:
        truths = _press(sim, 1.0, force=0.2)
    assert max(t.contact.f_normal for t in truths) > 0.2


def test_realtime_mode_follows_the_wall_clock_from_the_first_command():
    sim = SimulatedOmni(SimConfig(mode="realtime"), environments=[get_phantom("three-zones").surface(0)])
    with sim:
        first = sim.read()
        time.sleep(0.1)
        held = sim.read()   # no command yet: held where it was (drives not enabled), however long it waits
        assert held.t == first.t == 0.0 and np.array_equal(held.q, first.q)
        sim.write(np.zeros(3))
        t0 = sim.read().t
        time.sleep(0.1)
        t1 = sim.read().t
    assert 0.09 <= t1 - t0 <= 0.2   # s: the wall clock's 0.1 s (a loaded machine may read late)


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


# ------------------------------------------------------------------ the compiled integrator
LAWS = {
    "linear": LinearLaw(800.0, 2.0),
    "cubic": CubicLaw(9e7, 0.6),
    "linear+cubic": LinearCubicLaw(300.0, 5e7, 1.0),
    "hunt-crossley": HuntCrossleyLaw(2e4, 1.5, 30.0),
    "tabulated": TabulatedLaw(4e-4, tuple(np.cumsum(np.linspace(0.0, 0.08, 12))), b=1.0, scale=1.1),
}


def test_simulator_integrates_the_plants_compiled_rigid_terms():
    """The compiled integrator's parameter vector is its plant's compiled rigid terms, for the shipped plant and
    a plant passed in (their agreement with Pinocchio: tests/test_models.py, test_compiled_rigid_terms_match_pinocchio)."""
    from device.models import omni_terms
    from device.models.rigid import RigidOmniModel

    shipped = SimulatedOmni(SimConfig())
    scaled = SimulatedOmni(SimConfig(), plant=RigidOmniModel().scaled(1.2, 0.7))
    for sim in (shipped, scaled):
        kind, P = sim.plant.compiled_terms()
        assert kind == omni_terms.RIGID
        assert sim._P is not None and np.array_equal(sim._P, P)
    assert not np.array_equal(shipped._P, scaled._P)   # the plant's own parameters, not the URDF's


def test_compiled_integrator_keeps_the_python_path_for_a_plant_the_chain_cannot_represent():
    """A plant with rotor armature has no compiled terms: the compiled integrator runs the frozen one's states
    exactly (same code), in free motion and in contact."""
    from device.models.rigid import RigidOmniModel

    pm = RigidOmniModel().pin_model.copy()
    pm.armature = np.array([1e-5, 0.0, 0.0])
    runs = {}
    for integ in ("compiled", "frozen"):
        sim = SimulatedOmni(SimConfig(integrator=integ, encoder_resolution=(0, 0, 0)),
                            environments=[_surface()], plant=RigidOmniModel(pin_model=pm))
        if integ == "compiled":
            assert sim._P is None
        with sim:
            runs[integ] = np.array([np.r_[t.q, t.qd, t.force_on_env] for t in _press(sim, 0.3, force=1.2)])
    assert np.array_equal(runs["compiled"], runs["frozen"])
    assert np.max(np.abs(runs["frozen"][:, 8])) > 0.5   # the run reaches the surface (N)


@pytest.mark.parametrize("name", list(LAWS))
def test_kernel_laws_match_the_python_laws(name):
    law = LAWS[name]
    surf = TissueSurface(zones=[Zone("z", Material("m", law))])
    tissue = sim_kernel.KernelTissue([surf])
    assert tissue.supported
    rng = np.random.default_rng(3)
    for delta, delta_dot in zip(rng.uniform(1e-7, 8e-3, 300), rng.uniform(-0.2, 0.2, 300)):  # past the table too
        ref = law.raw_force(delta, delta_dot)
        got = sim_kernel.law_force(tissue.law, 0, tissue.tab, delta, delta_dot)
        assert abs(got - ref) <= 1e-12 * max(1.0, abs(ref))


def _drive(integrator: str, envs, periods: int = 600, push=-1.0, chunks=None, **cfg):
    """Hold the start point laterally, push along z (N); exact readings so the two runs see the same q."""
    sim = SimulatedOmni(SimConfig(integrator=integrator, encoder_resolution=(0, 0, 0), dac_bits=None,
                                  q0=tuple(SimulatedOmni().kinematics.ik(np.array([0.18, 0.0, 0.0322]))), **cfg),
                        environments=envs)
    kin, plant = sim.kinematics, sim.plant
    out = []
    with sim:
        q_prev = sim.read().q
        p0 = kin.fk(q_prev)
        for k in range(periods):
            q = sim.read().q
            p, J = kin.fk_and_J(q)
            v = J @ (q - q_prev) / sim.period
            q_prev = q
            f = 150.0 * (p0 - p) - 3.0 * v
            f[2] = push(k) if callable(push) else push
            tau = plant.g(q) + J.T @ f
            if chunks is None:
                sim.write(tau)
            else:  # realtime-like: the torque held over uneven numbers of sub-steps
                sim._write(np.clip(tau, -sim.torque_limit, sim.torque_limit))
                sim._advance(chunks[k % len(chunks)])
            gt = sim.ground_truth()
            out.append(np.r_[gt.q, gt.qd, gt.force_on_env])
    return np.array(out)


def _scenarios():
    def tissue(law, **kw):
        return lambda: [TissueSurface(point=(0.18, 0, 0.0302), zones=[Zone("z", Material("m", law), (0, 0), 0.03)], **kw)]

    cases = {f"contact {name}": (tissue(law, tangential_damping=3.0), {}) for name, law in LAWS.items()}
    cases["moving surface"] = (tissue(LAWS["cubic"], motion=lambda t: 1.5e-3 * np.sin(8.0 * t)), {})
    def zoned(centre_a, centre_b):   # zone a (tabulated) listed first, b (Hunt–Crossley), base linear
        return lambda: [TissueSurface(
            point=(0.18, 0, 0.0302), base=Material("base", LAWS["linear"]),
            zones=[Zone("a", Material("a", LAWS["tabulated"]), centre_a, 0.002),
                   Zone("b", Material("b", LAWS["hunt-crossley"]), centre_b, 0.01)])]

    cases["contact overlapping zones (first wins)"] = (zoned((0.0, 0.0), (0.001, 0.0)), {})
    cases["contact base material"] = (zoned((0.03, 0.0), (-0.03, 0.0)), {})
    cases["free, Coulomb friction"] = (list, {"coulomb_friction": (0.01, 0.012, 0.006)})
    cases["hand"] = (lambda: [HandImpedance(goal=(0.15, 0.04, 0.07), stiffness=250.0, damping=4.0)], {})
    cases["end stop"] = (list, {"push": 3.2})
    cases["tissue and hand, uneven chunks"] = (lambda: [*tissue(LAWS["linear+cubic"])(), HandImpedance(goal=(0.18, 0.0, 0.02))],
                                              {"chunks": (3, 17, 10, 1, 9)})
    return cases


@pytest.mark.parametrize("case", list(_scenarios()))
def test_compiled_integrator_matches_the_python_frozen_one(case):
    """Same inputs, 600 periods: q within 1e-12 rad, q̇ within 1e-9 rad/s, F_e within 1e-9 N."""
    make, kw = _scenarios()[case]
    ref = _drive("frozen", make(), **kw)
    got = _drive("compiled", make(), **kw)
    assert np.max(np.abs(got[:, :3] - ref[:, :3])) < 1e-12
    assert np.max(np.abs(got[:, 3:6] - ref[:, 3:6])) < 1e-9
    assert np.max(np.abs(got[:, 6:] - ref[:, 6:])) < 1e-9
    if case.startswith("contact"):
        assert np.max(np.abs(ref[:, 8])) > 0.5   # the scenario really is in contact (N)
    if case == "end stop":
        assert np.max(ref[:, 2]) > SimulatedOmni().kinematics.limits.upper[2]   # beyond the elbow's limit (rad)


def test_compiled_integrator_follows_a_released_hand_and_resampled_laws():
    """A hand that lets go and a surface whose laws are redrawn mid-run: still the Python path's states (1e-12 rad)."""
    def run(integrator):
        hand = HandImpedance(goal=(0.16, 0.02, 0.06))
        surf = _surface(seed=1)
        sim = SimulatedOmni(SimConfig(integrator=integrator, encoder_resolution=(0, 0, 0)), environments=[hand, surf])
        qs = []
        with sim:
            for k in range(400):
                if k == 150:
                    hand.set(hand.goal, grip=False)
                    surf.resample(5)
                sim.write(sim.plant.g(sim.read().q) + np.array([0.0, -0.02, 0.0]))
                qs.append(sim.ground_truth().q)
        return np.array(qs)

    assert np.max(np.abs(run("compiled") - run("frozen"))) < 1e-12


def test_unknown_environments_take_the_python_path():
    class Wall:  # only force_on_tip: a spring wall at x = 0.2 m
        def force_on_tip(self, t, p, v):
            return (-500.0 * max(p[0] - 0.2, 0.0), 0.0, 0.0)

    class OddLaw(LinearLaw):  # a subclass may change raw_force: the kernel must not assume it
        def raw_force(self, delta, delta_dot):
            return 2.0 * super().raw_force(delta, delta_dot)

    for envs in (lambda: [Wall()], lambda: [TissueSurface(point=(0.18, 0, 0.0302),
                                                          zones=[Zone("z", Material("m", OddLaw(900.0)), (0, 0), 0.03)])]):
        ref = _drive("frozen", envs(), periods=300)
        got = _drive("compiled", envs(), periods=300)
        assert np.array_equal(got, ref)   # the very same Python code ran


def test_integrator_choice_is_checked():
    assert SimConfig().integrator == "compiled"
    with pytest.raises(ConfigError, match="integrator"):
        SimConfig(integrator="rk4")


def test_a_state_that_blew_up_reads_as_a_device_fault_not_a_crash():
    """A non-finite simulated state (physics blown up) gives DeviceFaultError from read(), torques zeroed."""
    from device.errors import DeviceFaultError

    sim = SimulatedOmni(SimConfig())
    with sim:
        sim.read()
        sim._q = [float("nan"), 0.4, -1.5]          # what a diverged integration leaves behind
        with pytest.raises(DeviceFaultError, match="non-finite"):
            sim.read()
        assert np.all(sim.last_applied == 0.0)      # N·m: torques zeroed
