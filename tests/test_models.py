"""The Omni's kinematics and its two dynamic models."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pinocchio as pin
import pytest
from conftest import random_states, rel_error

from device.errors import JointLimitError, ModelError
from device.models.by_name import make_model
from device.models.interface import RobotModel, christoffel_C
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


# ---------------------------------------------------------------- compiled terms (device/models/omni_terms.py)
def _tilted_urdf() -> str:
    """The shipped URDF with rotated joint placements, off-diagonal inertias, a y/z centre-of-mass offset
    and an x-axis elbow: exercises every term of the compiled chain that the shipped URDF leaves zero."""
    text = default_urdf_path().read_text()
    text = text.replace('<origin xyz="0 0 0" rpy="0 0 0"/>\n    <axis xyz="0 -1 0"/>',
                        '<origin xyz="0.01 -0.02 0.005" rpy="0.1 -0.2 0.3"/>\n    <axis xyz="0 -1 0"/>', 1)
    text = text.replace('<origin xyz="0.134 0 0" rpy="0 0 0"/>\n    <axis xyz="0 -1 0"/>',
                        '<origin xyz="0.134 0.01 0" rpy="0 0 0.2"/>\n    <axis xyz="0.6 -0.8 0"/>', 1)
    text = text.replace('<origin xyz="0.06 0 0" rpy="0 0 0"/>', '<origin xyz="0.06 0.004 -0.003" rpy="0.2 0.1 0"/>')
    text = text.replace('ixx="3.0e-6" ixy="0" ixz="0"', 'ixx="3.0e-6" ixy="1.0e-7" ixz="-2.0e-7"')
    return text


def _rigid_variants(rigid, tmp_path):
    """The rigid models the slave can build: URDF, calibrated π file (make_model), scaled, another URDF."""
    beta = rigid.params * np.random.default_rng(11).uniform(0.95, 1.05, rigid.params.size)
    path = tmp_path / "rigid_pi.json"
    path.write_text(json.dumps({"model": "rigid", "params": dict(zip(rigid.param_names, beta.tolist()))}))
    return {"urdf": rigid, "file": make_model("rigid", params=path), "scaled": rigid.scaled(1.2, 0.7),
            "tilted": RigidOmniModel(urdf_xml=_tilted_urdf())}


def test_compiled_rigid_terms_match_pinocchio(rigid, tmp_path):
    """H, H⁻¹, C q̇ + g, g, τ_f of the compiled chain against Pinocchio (the reference) to 1e-12, over random
    configurations well outside the joint limits, for every way the rigid model gets its parameters."""
    from device.models import omni_terms as T

    rng = np.random.default_rng(5)
    for label, m in _rigid_variants(rigid, tmp_path).items():
        kind, P = m.compiled_terms()
        assert kind == T.RIGID
        for _ in range(100):
            q, qd = rng.uniform(-np.pi, np.pi, 3), rng.normal(0.0, 5.0, 3)
            got = T.terms(kind, P, q, qd)
            assert got["pd"] and np.array_equal(got["H"], got["H"].T), label
            for key, want in (("H", m.H(q)), ("H_inv", m.H_inv(q)), ("nle", m.nle(q, qd)), ("g", m.g(q)),
                              ("tau_f", m.tau_f(qd))):
                assert rel_error(got[key], want) < 1e-12, (label, key, q, qd)   # measured ≤ 2e-14 (H⁻¹)


def test_compiled_rigid_terms_fall_back_where_the_chain_cannot_represent_the_model(rigid):
    """A model with rotor armature (not in the compiled chain) has no compiled terms: the FTO keeps Pinocchio."""
    from estimation.observers.fto import FiniteTimeObserver

    pm = rigid.pin_model.copy()
    pm.armature = np.array([1e-5, 0.0, 0.0])
    m = RigidOmniModel(pin_model=pm)
    assert m.compiled_terms() is None
    assert not FiniteTimeObserver(m, 1e-3).compiled and FiniteTimeObserver(rigid, 1e-3).compiled
    with pytest.raises(ValueError, match="no compiled terms"):
        FiniteTimeObserver(m, 1e-3, compiled=True)


@pytest.mark.parametrize("pi", ["table-a1", "sim", "scaled"])
def test_compiled_paper_terms_match_the_numpy_model(pi):
    """Appendix A compiled against PaperOmniModel to 1e-12, including where H is not positive definite
    (the flag and the floored inverse)."""
    from device.models import omni_terms as T

    m = {"table-a1": make_model("paper"), "sim": make_model("paper", for_simulator=True),
         "scaled": PaperOmniModel().scaled(1.3, 0.6)}[pi]
    kind, P = m.compiled_terms()
    rng = np.random.default_rng(6)
    seen = set()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotPositiveDefiniteWarning)
        for _ in range(300):
            q, qd = rng.uniform(-np.pi, np.pi, 3), rng.normal(0.0, 5.0, 3)
            got = T.terms(kind, P, q, qd)
            H, Hinv, pd = m.H_and_inv(q)
            assert got["pd"] == pd
            seen.add(pd)
            for key, want in (("H", H), ("H_inv", Hinv), ("nle", m.nle(q, qd)), ("g", m.g(q)), ("tau_f", m.tau_f(qd))):
                assert rel_error(got[key], want) < 1e-12, (key, q, qd, pd)   # measured ≤ 1e-15
    assert seen == {True, False} or pi == "sim"   # both branches met (the sim set may be definite everywhere)


def test_compiled_fk_and_J_match_the_kinematics(kin):
    from device.models import omni_terms as T

    rng = np.random.default_rng(8)
    for _ in range(100):
        q = rng.uniform(-np.pi, np.pi, 3)
        p, J = T.fk_and_J_array(kin.geometry, q)
        p_ref, J_ref = kin.fk_and_J(q)
        assert rel_error(p, p_ref) < 1e-14 and rel_error(J, J_ref) < 1e-14   # same expressions: measured 0
