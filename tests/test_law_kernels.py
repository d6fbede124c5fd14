"""The compiled tracking law (teleop.control.law_kernels) against its Python reference (CartesianPD.step_python)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from device.models.by_name import make_model
from teleop.control.tracking import CartesianPD, clamp_force_floats

#: compiled p, J and g against the Python kinematics and the model's own g: agreement to rounding
TOL = 1e-12


def random_inputs(rng, n, model, spread=0.006):
    """n draws of (q, v̂, p_d): q over the workspace, p_d within a few mm of p(q) (so the clamps act on some
    draws and not on others), v̂ up to a few cm/s."""
    lo, hi = np.array([-0.9, 0.1, -2.2]), np.array([0.9, 1.6, -0.6])
    for _ in range(n):
        q = rng.uniform(lo, hi)
        v = rng.normal(0.0, 0.05, 3)
        p_d = (np.array(model.kinematics.fk_floats(q)) + rng.normal(0.0, spread, 3)).tolist()
        yield q, v, p_d


def clamp_outcome(f_unclamped, n, normal_limit, absolute_limit) -> str:
    """Which clamp the reference applies to F: "none", "normal" (the normal one only) or "absolute"."""
    f1, normal = clamp_force_floats(f_unclamped, n, normal_limit, math.inf)
    _, absolute = clamp_force_floats(f1, (0.0, 0.0, 0.0), math.inf, absolute_limit)
    return "absolute" if absolute else ("normal" if normal else "none")


@pytest.mark.parametrize("model_name", ["rigid", "paper"])
@pytest.mark.parametrize("clamps", ["normal+absolute", "absolute", "none"])
def test_compiled_law_equals_the_python_law(model_name, clamps):
    rng = np.random.default_rng(11)
    model = make_model(model_name)
    n = (0.0, 0.3, -1.0)
    kw = {"normal": n, "normal_limit": 1.5} if clamps == "normal+absolute" else {}
    limit = None if clamps == "none" else 3.3
    law = CartesianPD(model, 300.0, 5.0, limit, **kw)
    free = CartesianPD(model, 300.0, 5.0, None, compiled=False)     # the unclamped F, to classify each draw
    assert law.compiled
    seen = {"none": 0, "normal": 0, "absolute": 0}
    for q, v, p_d in random_inputs(rng, 300, model):
        tau, f, clamped = law.step(q, v, p_d)
        tau_ref, f_ref, clamped_ref = law.step_python(q, v, p_d)
        assert np.max(np.abs(tau - tau_ref)) <= TOL * max(1.0, np.max(np.abs(tau_ref)))
        assert max(abs(a - b) for a, b in zip(f, f_ref)) <= TOL * max(1.0, max(map(abs, f_ref)))
        assert clamped == clamped_ref
        if limit is None:
            outcome = "none"
        else:
            unit = np.array(n) / np.linalg.norm(n) if kw else (0.0, 0.0, 0.0)
            outcome = clamp_outcome(free.step_python(q, v, p_d)[1], tuple(unit), 1.5 if kw else math.inf, limit)
        assert clamped == (outcome != "none")
        seen[outcome] += 1
    # every branch of the clamps is reached by the draws (300 of them, p_d within ~6 mm of the tip)
    expected = {"normal+absolute": ("none", "normal", "absolute"), "absolute": ("none", "absolute"),
                "none": ("none",)}[clamps]
    assert all(seen[k] > 0 for k in expected), seen
    assert sum(seen[k] for k in expected) == 300, seen


@pytest.mark.parametrize("model_name", ["rigid", "paper"])
def test_compiled_law_with_a_setpoint_velocity_and_without_gravity(model_name):
    rng = np.random.default_rng(12)
    model = make_model(model_name)
    law = CartesianPD(model, 200.0, 3.0, None, gravity=False)
    for q, v, p_d in random_inputs(rng, 100, model):
        v_d = rng.normal(0.0, 0.05, 3)
        tau, f, _ = law.step(q, tuple(v.tolist()), np.array(p_d), v_d)
        tau_ref, f_ref, _ = law.step_python(q, v, p_d, v_d)
        assert np.max(np.abs(tau - tau_ref)) <= TOL * max(1.0, np.max(np.abs(tau_ref)))
        assert max(abs(a - b) for a, b in zip(f, f_ref)) <= TOL * max(1.0, max(map(abs, f_ref)))


def test_the_clamps_hold_in_the_compiled_law():
    rng = np.random.default_rng(13)
    n = np.array([0.0, 0.0, -1.0])
    model = make_model("rigid")
    law = CartesianPD(model, 3000.0, 5.0, 3.3, normal=n, normal_limit=1.5)
    for q, v, p_d in random_inputs(rng, 300, model):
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


EQ18_CASES = {
    "paper": {},
    "pi+damping": {"k_fp": 0.5, "normal_damping": 2.0},
    "windup": {"k_fi": 50.0, "k_fp": 1.0, "normal_damping": 3.0},     # the integral reaches its clamp
    "no integral": {"k_fi": 0.0},
    "tight limits": {"force_limit": 0.5, "absolute_limit": 0.6, "lateral_stiffness": 2000.0},   # meets the absolute clamp
}


@pytest.mark.parametrize("model_name", ["rigid", "paper"])
@pytest.mark.parametrize("case", list(EQ18_CASES))
def test_compiled_eq18_equals_the_python_eq18_over_a_press(model_name, case):
    # a press: F_d ramps to 2 N (beyond the normal clamp), F̂_e lags at 40 % of it (a sustained error), the tip
    # wanders laterally; the integral's state is carried by both forms, period by period
    from teleop.control.force_control import ForceControlConfig, ForceController

    rng = np.random.default_rng(14)
    model = make_model(model_name)
    cfg = ForceControlConfig(**EQ18_CASES[case])
    n = (0.1, 0.0, -1.0)
    fast = ForceController(model, n, 1e-3, cfg)
    ref = ForceController(model, n, 1e-3, cfg, compiled=False)
    assert fast.compiled and not ref.compiled
    i_max = cfg.force_limit / cfg.k_fi if cfg.k_fi > 0 else 0.0
    q = np.array([0.05, 0.6, -1.3])
    at_windup = at_absolute = 0
    for k in range(400):
        q = q + rng.normal(0.0, 2e-4, 3)
        f_d = min(2.0, 0.005 * k)
        f_hat = np.array(n) / np.linalg.norm(n) * 0.4 * f_d + rng.normal(0.0, 0.05, 3)
        v_hat = rng.normal(0.0, 0.01, 3)
        tau, f_cmd = fast.torque(q, f_hat, v_hat, f_d)
        tau_ref, f_ref = ref.torque(q, f_hat, v_hat, f_d)
        assert np.max(np.abs(tau - tau_ref)) <= TOL * max(1.0, np.max(np.abs(tau_ref)))
        assert np.max(np.abs(f_cmd - f_ref)) <= TOL
        assert abs(fast.integral - ref.integral) <= TOL
        assert abs(float(fast.n @ f_cmd)) <= cfg.force_limit + 1e-12
        assert np.linalg.norm(f_cmd) <= cfg.absolute_limit + 1e-12
        at_windup += i_max > 0 and abs(abs(ref.integral) - i_max) <= 1e-15
        at_absolute += abs(np.linalg.norm(f_ref) - cfg.absolute_limit) <= 1e-12
    if case == "windup":
        assert at_windup > 0
    if case == "no integral":
        assert ref.integral == 0.0 and fast.integral == 0.0
    if case == "tight limits":
        assert at_absolute > 0


def test_a_palpation_builds_its_compiled_laws_without_reading_the_model_again(monkeypatch):
    # the slave starts a palpation inside its 1 kHz loop: the compiled laws' configuration must not re-read the
    # Pinocchio model (0.3 ms) each time; the rigid model reads its compiled terms once
    from device.models import omni_terms
    from teleop.control.palpation import Palpation, PalpationConfig

    model = make_model("rigid")
    model.compiled_terms()
    calls = []
    real = omni_terms.rigid_params
    monkeypatch.setattr(omni_terms, "rigid_params", lambda pm: calls.append(1) or real(pm))
    for _ in range(2):
        Palpation(model, 1e-3, PalpationConfig())
    assert calls == []
