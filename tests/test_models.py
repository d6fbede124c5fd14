"""The Omni's kinematics and its two dynamic models."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pinocchio as pin
import pytest

from conftest import random_states
from device.errors import JointLimitError, ModelError
from device.models.interface import RobotModel, christoffel_C
from device.models.by_name import make_model
from device.models.paper import TABLE_A1, NotPositiveDefiniteWarning, PaperOmniModel
from device.models.rigid import RigidOmniModel, default_urdf_path


@pytest.fixture(scope="module")
def rigid() -> RigidOmniModel:
    return RigidOmniModel()


@pytest.fixture(scope="module", params=["paper", "rigid"])
def model(request, rigid) -> RobotModel:
    return rigid if request.param == "rigid" else PaperOmniModel()


def test_jacobian_matches_finite_differences_of_fk(kin):
    rng = np.random.default_rng(1)
    eps = 1e-7
    for q, _, _ in random_states(rng, kin, 50):
        J = kin.J(q)
        Jfd = np.column_stack([(kin.fk(q + eps * e) - kin.fk(q - eps * e)) / (2 * eps) for e in np.eye(3)])
        assert np.max(np.abs(J - Jfd)) < 1e-8  # m/rad; central difference error ~eps² ≈ 1e-14


def test_det_J_closed_form_and_ik_roundtrip(kin):
    rng = np.random.default_rng(2)
    for q, _, _ in random_states(rng, kin, 50):
        assert kin.det_J(q) == pytest.approx(np.linalg.det(kin.J(q)), rel=1e-9, abs=1e-15)
        assert np.max(np.abs(kin.ik(kin.fk(q)) - q)) < 1e-9


def test_ik_out_of_reach_is_a_clear_error(kin):
    with pytest.raises(JointLimitError, match="out of reach"):
        kin.ik([1.0, 0.0, 0.0])


def test_geometry_matches_pinocchio_frames(rigid):
    rng = np.random.default_rng(3)
    for q, _, _ in random_states(rng, rigid.kinematics, 30):
        assert np.max(np.abs(rigid.fk(q) - rigid.fk_pinocchio(q))) < 1e-12
    g = rigid.kinematics.geometry
    assert (g.l1, g.l2, g.h) == pytest.approx((0.134, 0.1325, 0.09))


def test_C_from_christoffel_symbols(model):
    rng = np.random.default_rng(4)
    for q, qd, _ in random_states(rng, model.kinematics, 30):
        C_num = christoffel_C(model.H, q, qd)
        scale = np.max(np.abs(C_num)) + 1e-12
        assert np.max(np.abs(model.C(q, qd) - C_num)) / scale < 1e-6


def test_Hdot_minus_2C_is_skew_symmetric(model):
    rng = np.random.default_rng(5)
    eps = 1e-6
    for q, qd, _ in random_states(rng, model.kinematics, 30):
        Hdot = (model.H(q + eps * qd) - model.H(q - eps * qd)) / (2 * eps)
        N = Hdot - 2 * model.C(q, qd)
        assert np.max(np.abs(N + N.T)) < 1e-8 * (1 + np.max(np.abs(Hdot)))


def test_regressor_reproduces_inverse_dynamics(model):
    rng = np.random.default_rng(6)
    for q, qd, qdd in random_states(rng, model.kinematics, 30):
        tau = model.inverse_dynamics(q, qd, qdd)
        assert np.max(np.abs(model.regressor(q, qd, qdd) @ model.params - tau)) < 1e-12 + 1e-9 * np.max(np.abs(tau))


def test_paper_closed_form_regressor_equals_columnwise_construction():
    m = PaperOmniModel()
    rng = np.random.default_rng(7)
    for q, qd, qdd in random_states(rng, m.kinematics, 30):
        assert np.max(np.abs(m.regressor(q, qd, qdd) - RobotModel.regressor(m, q, qd, qdd))) < 1e-12


def test_rigid_terms_against_pinocchio_rnea_and_aba(rigid):
    rng = np.random.default_rng(8)
    pm, pd = rigid.pin_model, rigid.pin_model.createData()
    for q, qd, qdd in random_states(rng, rigid.kinematics, 30):
        tau_terms = rigid.H(q) @ qdd + rigid.C(q, qd) @ qd + rigid.g(q)
        assert np.max(np.abs(tau_terms - pin.rnea(pm, pd, q, qd, qdd))) < 1e-12
        tau = rng.normal(0, 0.3, 3)
        qdd_ours = rigid.forward_dynamics(q, qd, tau)
        qdd_solve = np.linalg.solve(rigid.H(q), tau - rigid.nle(q, qd) - rigid.tau_f(qd))
        assert np.max(np.abs(qdd_ours - qdd_solve)) < 1e-8 * (1 + np.max(np.abs(qdd_solve)))
        H, Hinv, ok = rigid.H_and_inv(q)
        assert ok and np.max(np.abs(H @ Hinv - np.eye(3))) < 1e-10


def test_rigid_H_is_positive_definite_everywhere(rigid):
    rng = np.random.default_rng(9)
    for q, _, _ in random_states(rng, rigid.kinematics, 100):
        assert rigid.min_eig_H(q) > 0


def test_paper_H_definiteness_is_flagged_not_silent():
    m = PaperOmniModel()  # Table A1: pi2² > pi1 pi3
    lo, hi = m.positive_definite_q3_range()
    assert np.degrees(lo) == pytest.approx(30.9, abs=0.1) and np.degrees(hi) == pytest.approx(149.1, abs=0.1)
    good = np.array([0.0, 0.4, -1.55])
    _, Hinv, ok = m.H_and_inv(good)
    assert ok and np.max(np.abs(m.H(good) @ Hinv - np.eye(3))) < 1e-9
    bad = np.array([0.0, 0.4, -0.3])  # |q3| = 17° < 30.9°
    assert not m.is_H_positive_definite(bad)
    with pytest.warns(NotPositiveDefiniteWarning, match="not positive definite"):
        _, Hinv_bad, ok_bad = m.H_and_inv(bad)
    assert not ok_bad and np.all(np.isfinite(Hinv_bad)) and np.all(np.linalg.eigvalsh(Hinv_bad) > 0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once per model, then only the flag
        assert m.H_and_inv(bad)[2] is False


def test_with_params_roundtrip_and_scaled_models(rigid):
    beta = rigid.params * 1.05
    assert np.max(np.abs(rigid.with_params(beta).params - beta)) < 1e-12
    scaled = rigid.scaled(inertial=1.2, friction=0.8)
    q = np.array([0.1, 0.5, -1.4])
    assert np.allclose(scaled.H(q), 1.2 * rigid.H(q), rtol=1e-12)
    assert np.allclose(scaled.tau_f(np.ones(3)), 0.8 * rigid.tau_f(np.ones(3)))
    p = PaperOmniModel().scaled(0.8, 1.2)
    assert np.allclose(p.params[[0, 1, 2, 6, 7]], 0.8 * TABLE_A1[[0, 1, 2, 6, 7]])


def test_malformed_urdf_is_a_clear_error(tmp_path):
    with pytest.raises(ModelError, match="could not parse"):
        RigidOmniModel(urdf_xml="<robot name='x'><link name='a'/><joint></robot>")
    with pytest.raises(ModelError, match="does not exist"):
        RigidOmniModel(tmp_path / "missing.urdf")
    text = default_urdf_path().read_text().replace('name="elbow"', 'name="knee"')
    with pytest.raises(ModelError, match="waist"):
        RigidOmniModel(urdf_xml=text)
    text = default_urdf_path().read_text().replace('<mass value="0.035"/>', '<mass value="0"/>')
    with pytest.raises(ModelError, match="positive finite mass"):
        RigidOmniModel(urdf_xml=text)


def test_malformed_pi_files_are_clear_errors(tmp_path):
    bad_json = tmp_path / "a.json"
    bad_json.write_text("{not json")
    with pytest.raises(ModelError, match="not valid JSON"):
        make_model("paper", params_file=bad_json)
    wrong = tmp_path / "b.json"
    wrong.write_text(json.dumps({"model": "rigid", "params": {"pi1": 1.0}}))
    with pytest.raises(ModelError, match="is for the 'rigid' model"):
        make_model("paper", params_file=wrong)
    nan = tmp_path / "c.json"
    nan.write_text('{"model": "paper", "params": {"pi1": NaN}}')
    with pytest.raises(ModelError, match="not a finite number"):
        make_model("paper", params_file=nan)
    names = tmp_path / "d.json"
    names.write_text(json.dumps({"model": "paper", "params": {f"p{i}": 1.0 for i in range(8)}}))
    with pytest.raises(ModelError, match="does not match"):
        make_model("paper", params_file=names)
    ok = tmp_path / "e.json"
    ok.write_text(json.dumps({"model": "paper", "params": {f"pi{i + 1}": float(v) for i, v in enumerate(TABLE_A1 * 2)}}))
    assert np.allclose(make_model("paper", params_file=ok).params, 2 * TABLE_A1)


def test_float_kinematics_equal_the_array_forms(kin):
    rng = np.random.default_rng(3)
    for q, _, _ in random_states(rng, kin, 50):
        p, J = kin.fk_and_J_floats(q)
        assert np.array_equal(np.array(p), kin.fk(q)) and np.array_equal(np.array(J), kin.J(q))
        assert kin.fk_floats(tuple(q.tolist())) == p    # plain sequences work too
