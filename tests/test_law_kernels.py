"""The compiled tracking law (teleop.control.law_kernels) against its Python reference (CartesianPD.step_python)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from device.models.by_name import make_model
from teleop.control.tracking import CartesianPD

#: compiled p, J and g against the Python kinematics and the model's own g: agreement to rounding
TOL = 1e-12


def random_inputs(rng, n):
    lo, hi = np.array([-0.9, 0.1, -2.2]), np.array([0.9, 1.6, -0.6])
    for _ in range(n):
        q = rng.uniform(lo, hi)
        v = rng.normal(0.0, 0.05, 3)
        p_d = (rng.normal(0.0, 0.02, 3) + [0.0, 0.12, -0.06]).tolist()   # near the workspace, up to a few cm off
        yield q, v, p_d


@pytest.mark.parametrize("model_name", ["rigid", "paper"])
@pytest.mark.parametrize("clamps", ["normal+absolute", "absolute", "none"])
def test_compiled_law_equals_the_python_law(model_name, clamps):
    rng = np.random.default_rng(11)
    model = make_model(model_name)
    kw = {"normal": (0.0, 0.3, -1.0), "normal_limit": 1.5} if clamps == "normal+absolute" else {}
    limit = None if clamps == "none" else 3.3
    law = CartesianPD(model, 300.0, 5.0, limit, **kw)
    assert law.compiled
    clamped_seen = 0
    for q, v, p_d in random_inputs(rng, 200):
        tau, f, clamped = law.step(q, v, p_d)
        tau_ref, f_ref, clamped_ref = law.step_python(q, v, p_d)
        assert np.max(np.abs(tau - tau_ref)) <= TOL * max(1.0, np.max(np.abs(tau_ref)))
        assert max(abs(a - b) for a, b in zip(f, f_ref)) <= TOL * max(1.0, max(map(abs, f_ref)))
        assert clamped == clamped_ref
        clamped_seen += clamped
    if limit is not None:
        assert clamped_seen > 0   # the sample reaches the clamps (a few cm at 300 N/m is beyond 1.5 N)
    else:
        assert clamped_seen == 0


@pytest.mark.parametrize("model_name", ["rigid", "paper"])
def test_compiled_law_with_a_setpoint_velocity_and_without_gravity(model_name):
    rng = np.random.default_rng(12)
    model = make_model(model_name)
    law = CartesianPD(model, 200.0, 3.0, None, gravity=False)
    for q, v, p_d in random_inputs(rng, 100):
        v_d = rng.normal(0.0, 0.05, 3)
        tau, f, _ = law.step(q, tuple(v.tolist()), np.array(p_d), v_d)
        tau_ref, f_ref, _ = law.step_python(q, v, p_d, v_d)
        assert np.max(np.abs(tau - tau_ref)) <= TOL * max(1.0, np.max(np.abs(tau_ref)))
        assert max(abs(a - b) for a, b in zip(f, f_ref)) <= TOL * max(1.0, max(map(abs, f_ref)))


def test_the_clamps_hold_in_the_compiled_law():
    rng = np.random.default_rng(13)
    n = np.array([0.0, 0.0, -1.0])
    law = CartesianPD(make_model("rigid"), 3000.0, 5.0, 3.3, normal=n, normal_limit=1.5)
    for q, v, p_d in random_inputs(rng, 300):
        _, f, _ = law.step(q, v, p_d)
        assert abs(float(n @ f)) <= 1.5 + 1e-12
        assert math.hypot(*f) <= 3.3 + 1e-12


def test_a_non_finite_input_gives_a_non_finite_torque_as_in_python():
    # the mode machine replaces a non-finite torque by g(q) (BAD_COMMAND): the compiled law must not hide one
    law = CartesianPD(make_model("rigid"), 300.0, 5.0, 3.3)
    q = np.array([0.1, 0.5, -1.2])
    tau, _, _ = law.step(q, (math.nan, 0.0, 0.0), (0.0, 0.1, -0.05))
    tau_ref, _, _ = law.step_python(q, (math.nan, 0.0, 0.0), (0.0, 0.1, -0.05))
    assert not np.all(np.isfinite(tau)) and not np.all(np.isfinite(tau_ref))


class _NoCompiledTerms:
    """A model without compiled terms (kinematics and g(q) of a real one): the law falls back to Python."""

    def __init__(self, inner):
        self.kinematics, self.g = inner.kinematics, inner.g

    def compiled_terms(self):
        return None


def test_a_model_without_compiled_terms_runs_the_python_law():
    model = make_model("rigid")
    law = CartesianPD(_NoCompiledTerms(model), 300.0, 5.0, 3.3)
    assert not law.compiled
    q = np.array([0.1, 0.5, -1.2])
    tau, _, _ = law.step(q, np.zeros(3), (0.0, 0.1, -0.05))
    ref, _, _ = CartesianPD(model, 300.0, 5.0, 3.3, compiled=False).step(q, np.zeros(3), (0.0, 0.1, -0.05))
    assert np.array_equal(tau, ref)


@pytest.mark.parametrize("model_name", ["rigid", "paper"])
@pytest.mark.parametrize("gains", ["paper", "pi+damping"])
def test_compiled_eq18_equals_the_python_eq18_over_a_press(model_name, gains):
    # a press: F_d ramps to 1.4 N and beyond the 1.5 N clamp, F̂_e follows with noise; the integral's state
    # is carried by both forms, period by period
    from teleop.control.force_control import ForceControlConfig, ForceController

    rng = np.random.default_rng(14)
    model = make_model(model_name)
    cfg = ForceControlConfig() if gains == "paper" else ForceControlConfig(k_fp=0.5, normal_damping=2.0)
    n = (0.1, 0.0, -1.0)
    fast = ForceController(model, n, 1e-3, cfg)
    ref = ForceController(model, n, 1e-3, cfg, compiled=False)
    assert fast.compiled and not ref.compiled
    q = np.array([0.05, 0.6, -1.3])
    for k in range(400):
        q = q + rng.normal(0.0, 2e-4, 3)
        f_d = min(2.0, 0.005 * k)
        f_hat = np.array(n) / np.linalg.norm(n) * 0.8 * f_d + rng.normal(0.0, 0.05, 3)
        v_hat = rng.normal(0.0, 0.01, 3)
        tau, f_cmd = fast.torque(q, f_hat, v_hat, f_d)
        tau_ref, f_ref = ref.torque(q, f_hat, v_hat, f_d)
        assert np.max(np.abs(tau - tau_ref)) <= TOL * max(1.0, np.max(np.abs(tau_ref)))
        assert np.max(np.abs(f_cmd - f_ref)) <= TOL
        assert abs(fast.integral - ref.integral) <= TOL
        assert abs(float(fast.n @ f_cmd)) <= cfg.force_limit + 1e-12
