"""Calibration recovers the simulated plant's own parameters."""

from __future__ import annotations

import numpy as np
import pytest

from device.calibration import ExcitationRecord, excitation_trajectory, fit_parameters, run_excitation
from device.errors import IdentificationError
from device.models.paper import PaperOmniModel
from device.models.rigid import RigidOmniModel
from device.backends.sim import SimConfig, SimulatedOmni


@pytest.fixture(scope="module")
def record():
    sim = SimulatedOmni(SimConfig(seed=11))
    traj = excitation_trajectory(sim.kinematics, duration=15.0, dt=sim.period, seed=11)
    lim = sim.kinematics.limits
    assert np.all(traj.q.min(axis=0) >= np.asarray(lim.lower)) and np.all(traj.q.max(axis=0) <= np.asarray(lim.upper))
    with sim:
        # a deliberately wrong nominal model for the feedforward: the fit must not depend on it
        rec = run_excitation(sim, traj, RigidOmniModel().scaled(1.3, 0.7))
    return sim, rec


def test_rigid_calibration_recovers_the_plant_base_parameters(record):
    sim, rec = record
    res = fit_parameters(rec, RigidOmniModel(), reference=sim.plant.params)
    ref = sim.plant.params
    big = np.abs(ref) > 1e-2 * np.max(np.abs(ref))
    # encoder quantisation (2e-4 rad) is the only error source; it biases inertias by < 1 % with the 0.1 s filter
    assert np.max(res.relative_error()[big]) < 0.02
    small = ~big  # parameters that are zero in the URDF come out near zero
    assert np.max(np.abs(res.params[small] - ref[small])) < 2e-3 * np.max(np.abs(ref))
    assert np.all(res.r2 > 0.999)


def test_paper_model_fit_is_reported(record):
    _, rec = record
    res = fit_parameters(rec, PaperOmniModel())
    assert res.names == PaperOmniModel().param_names
    assert np.all(res.r2 > 0.99) and np.all(res.rms < 2e-3)  # a lumped form fits this plant to a few mN·m
    # friction (pi4..pi6) is the plant's URDF damping
    assert res.params[3:6] == pytest.approx([0.01706838, 0.01920879, 0.01622868], rel=0.02)
    doc = res.to_dict()
    assert set(doc["params"]) == set(res.names) and "r2_per_joint" in doc["fit"]


def test_no_excitation_is_an_identification_error():
    t = np.arange(0, 5, 1e-3)
    still = ExcitationRecord(t, np.tile([0.0, 0.45, -1.55], (t.size, 1)), np.tile([0.0, 0.08, 0.01], (t.size, 1)), None)
    with pytest.raises(IdentificationError, match="excite|rank"):
        fit_parameters(still, RigidOmniModel())
