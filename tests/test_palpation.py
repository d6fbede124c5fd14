"""Force control, the palpation routine and its safety, and a small experiment run."""

from __future__ import annotations

import json

import numpy as np
import pytest

from device.tissue.materials import get_material
from device.models.by_name import make_model
from device.backends.sim import SimConfig, SimulatedOmni
from device.tissue.laws import LinearLaw, Material, TissueSurface, Zone
from estimation.observers.interface import Estimate, Flags, make_observer
from teleop.experiments.paper import experiment
from teleop.control.force_control import clamp_force
from teleop.control.palpation import Palpation, PalpationConfig, Phase, identify_palpation

DT = 2e-3


def palpate(material: Material, *, seed=0, motion=None, start_above=2e-3, config=None, max_time=12.0):
    """One palpation in lockstep.

    Returns (result, true normal force over the whole run, true normal force beside
    each recorded pressing sample, commanded normal force over the run).  The truth
    is logged for scoring only.
    """
    surface = TissueSurface(point=(0.18, 0, 0.03), zones=[Zone("z", material, (0, 0), 0.03)], motion=motion, seed=seed)
    sim = SimulatedOmni(SimConfig(dt=DT, seed=seed), environments=[surface])
    sim.reset(sim.kinematics.ik(surface.point_at(0, 0, -start_above)))
    model = make_model("rigid")
    obs = make_observer("fto", model, DT)
    routine = Palpation(model, DT, config or PalpationConfig())
    f_true, f_press, f_cmd = [], [], []
    with sim:
        st = sim.read()
        obs.update(st.q, np.zeros(3))
        routine.start(st.t, st.q)
        tau_prev = np.zeros(3)
        while not routine.finished and st.t < max_time:
            st = sim.read()
            est = obs.update(st.q, tau_prev)
            n_rec = len(routine.record.t)
            tau = routine.step(st.t, st.q, est)
            fn = float(surface.n @ sim.ground_truth().force_on_env)
            if len(routine.record.t) > n_rec:
                f_press.append(fn)
            # what the controller asked the tip to push, from the torque: F = J⁻ᵀ (τ − g)
            J = model.J(st.q)
            f_cmd.append(float(surface.n @ np.linalg.solve(J.T, tau - model.g(st.q))))
            tau_prev = sim.write(tau)
            f_true.append(float(surface.n @ sim.ground_truth().force_on_env))
    return routine.result(), np.array(f_true), np.array(f_press), np.array(f_cmd)


def test_force_control_tracks_the_profile_on_the_estimated_force():
    result, _, f_press, _ = palpate(get_material("ecoflex-00-50"), seed=3)
    assert result.ok and result.phase == Phase.DONE
    rec = result.record
    used = rec["t"] >= 1.0
    err = rec["f_desired"][used] - f_press[used]
    assert np.sqrt(np.mean(err**2)) < 0.02   # N (measured ≈ 5 mN); the paper's Fig. 2 shows errors of this order
    assert np.max(np.abs(err)) < 0.08
    est_err = rec["f"][used] - f_press[used]
    assert np.sqrt(np.mean(est_err**2)) < 0.02  # N: the FTO estimate the controller closes the loop on
    ident = identify_palpation(result)
    # both models identified from the detected contact point (docs/experiment.md discusses their fit quality)
    for model in ("linear", "cubic"):
        assert ident[model].theta[0] > 0 and np.all(np.isfinite(ident[model].stderr)) and ident[model].r2 > 0.5


def test_commanded_force_is_clamped_to_the_limits():
    n = np.array([0.0, 0.0, -1.0])
    f = clamp_force(np.array([2.0, 0.0, -5.0]), n, 1.5, 3.3)
    assert f @ n == pytest.approx(1.5) and np.linalg.norm(f) <= 3.3 + 1e-12
    f = clamp_force(np.array([3.0, 3.0, -1.0]), n, 1.5, 3.3)
    assert np.linalg.norm(f) == pytest.approx(3.3)


def test_a_very_stiff_surface_aborts_and_retracts():
    fixture = Material("stiff", LinearLaw(1e6, 5.0))   # a rigid fixture under the probe
    result, f_true, _, f_cmd = palpate(fixture, seed=1)
    assert result.phase == Phase.ABORTED and not result.ok
    assert "stiffer than 2.5 N/mm" in result.abort_reason
    assert np.max(f_cmd) <= 1.5 + 1e-9            # the command never asks more than the limit (network-free clamp)
    # A rigid arm bouncing on a rigid fixture shows sub-millisecond impulses (up to ~10 N at a sample instant);
    # the force averaged over 10 ms (5 samples), what the tissue and the arm feel, stays within the device limit.
    assert np.max(np.convolve(f_true, np.ones(5) / 5, mode="valid")) < 3.3
    assert f_true[-1] == 0.0                      # retracted: off the surface


def test_a_receding_surface_aborts_on_the_indentation_limit():
    receding = lambda t: -min(0.012, 0.01 * max(0.0, t - 1.0))   # the tissue drops 12 mm at 10 mm/s
    result, f_true, _, f_cmd = palpate(get_material("dragon-skin-30"), seed=2, motion=receding)
    assert result.phase == Phase.ABORTED
    assert "indentation" in result.abort_reason and "exceeded the 8.0 mm limit" in result.abort_reason
    assert np.max(f_cmd) <= 1.5 + 1e-9 and np.max(f_true) < 1.6


def test_no_contact_aborts_with_a_reason():
    result, _, _, _ = palpate(get_material("ecoflex-gel"), start_above=0.03, config=PalpationConfig(approach_max=5e-3))
    assert result.phase == Phase.ABORTED and "no contact" in result.abort_reason


def test_an_unreliable_estimate_aborts():
    model = make_model("rigid")
    routine = Palpation(model, DT)
    q = np.array([0.0, 0.45, -1.55])
    routine.start(0.0, q)
    z = np.zeros(3)
    routine.step(DT, q, Estimate(DT, q, z, z, z, z, Flags.OK))
    routine.step(2 * DT, q, Estimate(2 * DT, q, z, z, z, z, Flags.DIVERGED))
    assert routine.abort_reason and "unreliable" in routine.abort_reason
    assert routine.phase in (Phase.RETRACT, Phase.ABORTED)


def test_a_small_experiment_produces_every_table_and_figure(tmp_path):
    # 8 training trials: from 3, a Gaussian per class can come out 2 % wide for a material that varies by 16 %
    # (the Gel's k3), and BC(k_nl) then calls a Gel test trial 25 % off the mean Dragon Skin 30.  No twin runs:
    # the tables do not need them (tests/test_executor.py runs the experiment with them)
    doc = experiment(tmp_path, materials=["ecoflex-gel", "dragon-skin-30"], trials=8, jobs=1, progress=False, twin=0)
    report = (tmp_path / "report.md").read_text()
    for title in ("Table 1", "Table 2", "Table 3", "Table 4", "Table 5", "paired t-tests"):
        assert title in report
    for fig in ("fig2_force.png", "fig3_indentation.png", "fig4_k_l.png", "fig5_k_nl.png", "scatter.png"):
        assert (tmp_path / fig).stat().st_size > 5000, fig
    res = json.loads((tmp_path / "results.json").read_text())
    a = res["analysis"]
    assert a["n_ok"] == a["n_trials"] == 32
    # gel and Dragon Skin 30 are far apart: every classifier gets them right
    for table in a["tables345"].values():
        assert table == {"ecoflex-gel": 100.0, "dragon-skin-30": 100.0}
    lib = json.loads((tmp_path / "tissue_library.json").read_text())
    assert {c["name"] for c in lib["classes"]} == {"ecoflex-gel", "dragon-skin-30"}
    assert doc["analysis"]["table1"]["dragon-skin-30"]["k_l"] > doc["analysis"]["table1"]["ecoflex-gel"]["k_l"]
