"""Least-squares identification (eqs 15–17), x0 rules, failure modes, RLS."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from device.errors import ConfigError, IdentificationError
from estimation.identification import (
    CUBIC,
    LINEAR,
    MAX_CONDITION,
    RecursiveLeastSquares,
    detect_contact,
    get_model,
    hunt_crossley,
    identify,
    least_squares,
    rls_update,
)

K_L, B_L = 490.0, 4.0  # N/m, N·s/m (Ecoflex 00-50-like, Table 1 in SI)
K_NL = 1.1e8  # N/m^3
X0 = 0.012  # m


def palpation(rng, n=400, noise=0.01, dt=0.005, x0=X0, model=LINEAR, theta=(K_L, B_L)):
    """A paper-like force-controlled palpation record (eq 22 shape), in contact throughout."""
    t = np.arange(n) * dt
    delta = 2.5e-3 + 0.8e-3 * np.sin(np.pi * t) + 0.5e-3 * np.sin(0.3 * np.pi * t) + 0.3e-3 * np.sin(7 * t)
    v = np.gradient(delta, t)
    f = model.predict(np.asarray(theta), delta, v) + rng.normal(0.0, noise, n)
    return t, x0 + delta, v, f


# --------------------------------------------------------------------------
# recovery and standard errors
# --------------------------------------------------------------------------


def test_recovers_parameters_within_reported_stderr_coverage():
    """~95.4 % of ±2σ intervals cover the truth, over 300 seeds.

    Nominal coverage 0.9545; binomial sd over 300 trials is 0.012, so a
    correct implementation lies in [0.91, 0.99] with probability > 0.999.
    """
    hits = np.zeros(2)
    n_seeds = 300
    for seed in range(n_seeds):
        rng = np.random.default_rng(seed)
        t, x, v, f = palpation(rng)
        r = identify(x, v, f, "linear", x0=X0)
        hits += np.abs(r.theta - [K_L, B_L]) <= 2 * r.stderr
    cover = hits / n_seeds
    assert np.all(cover >= 0.91) and np.all(cover <= 0.99), cover


def test_fitted_x0_coverage_and_accuracy():
    """With x0 fitted, θ and x0 intervals still cover (full-Jacobian covariance)."""
    hits = np.zeros(3)
    n_seeds = 200
    errors = []
    for seed in range(n_seeds):
        rng = np.random.default_rng(1000 + seed)
        t, x, v, f = palpation(rng, model=CUBIC, theta=(K_NL, B_L))
        r = identify(x, v, f, "cubic", x0="fit")
        assert r.x0_method == "fitted" and r.dof == r.n_samples - 3
        hits[:2] += np.abs(r.theta - [K_NL, B_L]) <= 2 * r.stderr
        hits[2] += abs(r.x0 - X0) <= 2 * r.x0_stderr
        errors.append(r.x0 - X0)
    cover = hits / n_seeds
    # nominal 0.9545, binomial sd 0.015 over 200 seeds -> [0.90, 1.0]
    assert np.all(cover >= 0.90), cover
    # x0 recovered within 10 µm in every trial (its stderr is ~1.6 µm at 0.01 N
    # noise, so 10 µm is > 6σ: exceeded with probability < 1e-6 over 200 trials)
    assert np.max(np.abs(errors)) < 10e-6


def test_x0_fit_recovers_contact_point_linear():
    rng = np.random.default_rng(7)
    t, x, v, f = palpation(rng, x0=0.0305)
    r = identify(x, v, f, "linear", x0="fit")
    assert r.x0_method == "fitted"
    assert abs(r.x0 - 0.0305) < 4 * r.x0_stderr
    assert abs(r.x0 - 0.0305) < 20e-6
    assert abs(r.theta[0] - K_L) < 4 * r.stderr[0]


def test_default_x0_is_fit():
    rng = np.random.default_rng(8)
    t, x, v, f = palpation(rng)
    assert identify(x, v, f).x0_method == "fitted"


def test_detect_interpolates_threshold_crossing():
    # approach from free space: f = 0 until contact at 10 mm, then k δ (noise-free)
    x = np.linspace(0.008, 0.014, 601)
    f = np.where(x > 0.010, K_L * (x - 0.010), 0.0)
    xc, i = detect_contact(x, f, 0.05)
    # f crosses 0.05 N at δ = 0.05 / k exactly (linear in between samples)
    assert abs(xc - (0.010 + 0.05 / K_L)) < 1e-12
    assert f[i] > 0.05 and f[i - 1] <= 0.05
    r = identify(x, np.zeros_like(x), f, "linear-elastic", x0="detect")
    assert r.x0_method == "detected" and abs(r.x0 - xc) < 1e-15
    # the detected contact is late by thr/k, so the fit with x0 fitted is better
    rf = identify(x, np.zeros_like(x), f, "linear-elastic", x0="fit")
    assert abs(rf.x0 - 0.010) < 1e-9


def test_exact_data_exact_fit_and_table_units():
    rng = np.random.default_rng(3)
    t, x, v, f = palpation(rng, noise=0.0)
    r = identify(x, v, f, "linear", x0=X0)
    np.testing.assert_allclose(r.theta, [K_L, B_L], rtol=1e-10)
    assert r.r2 > 1 - 1e-12
    tab = r.as_table_units()
    assert tab["k_l"] == pytest.approx(K_L * 1e-3) and tab["b_l"] == pytest.approx(B_L * 1e-3)
    t, x, v, f = palpation(rng, noise=0.0, model=CUBIC, theta=(K_NL, B_L))
    rc = identify(x, v, f, "cubic", x0=X0)
    assert rc.as_table_units()["k_nl"] == pytest.approx(K_NL * 1e-9, rel=1e-9)
    d = rc.to_dict()
    json.dumps(d)
    assert d["table_units"]["units"] == ["N/mm^3", "N·s/mm"]


@pytest.mark.parametrize("name, theta", [
    ("linear+cubic", (K_L, 3e7, B_L)),
    ("hunt-crossley:1.5", (K_L / math.sqrt(2.5e-3), 50.0)),
    ("linear-elastic", (K_L,)),
    ("cubic-elastic", (K_NL,)),
])
def test_other_models_recover_parameters(name, theta):
    rng = np.random.default_rng(11)
    m = get_model(name)
    t, x, v, f = palpation(rng, model=m, theta=theta, noise=0.005)
    r = identify(x, v, f, m, x0=X0)
    # every parameter within 4 reported standard errors of the truth
    assert np.all(np.abs(r.theta - theta) <= 4 * r.stderr), (r.theta, r.stderr)
    assert r.parameter_names == m.parameter_names


def test_windows_select_samples():
    rng = np.random.default_rng(5)
    t, x, v, f = palpation(rng, n=800)
    r = identify(x, v, f, "linear", x0=X0, window=(2e-3, 3e-3))
    assert 2e-3 <= r.delta_range[0] and r.delta_range[1] <= 3e-3
    full = identify(x, v, f, "linear", x0=X0)
    r2 = identify(x, v, f, "linear", x0=X0, t=t, discard=1.0)
    assert r2.n_samples == full.n_samples - int(np.sum(t < 1.0))
    r3 = identify(x, v, f, "linear", x0=X0, t=t, time_window=(1.0, 2.0))
    assert r3.n_samples == int(np.sum((t >= 1.0) & (t <= 2.0)))


def test_model_registry():
    assert get_model("LINEAR") is LINEAR
    hc = get_model("hunt-crossley:1.5")
    assert hc == hunt_crossley(1.5) and hc.units == ("N/m^1.5", "N·s/m^2.5")
    with pytest.raises(ConfigError, match="unknown model"):
        get_model("quadratic")
    with pytest.raises(ConfigError, match=">= 1"):
        hunt_crossley(0.5)


# --------------------------------------------------------------------------
# failure modes
# --------------------------------------------------------------------------


def _ok(rng=None):
    return palpation(rng or np.random.default_rng(0))


def test_nan_inf_rejected():
    t, x, v, f = _ok()
    f = f.copy()
    f[17] = np.nan
    with pytest.raises(IdentificationError, match=r"NaN/inf in f.*index 17"):
        identify(x, v, f, x0=X0)
    v = v.copy()
    v[3] = np.inf
    with pytest.raises(IdentificationError, match="NaN/inf in v"):
        identify(x, v, f, x0=X0)


def test_mismatched_and_empty():
    t, x, v, f = _ok()
    with pytest.raises(IdentificationError, match="mismatched lengths"):
        identify(x, v[:-1], f, x0=X0)
    with pytest.raises(IdentificationError, match="empty"):
        identify([], [], [], x0=X0)


def test_too_few_samples():
    t, x, v, f = _ok()
    with pytest.raises(IdentificationError, match="too few samples: 9"):
        identify(x[:9], v[:9], f[:9], x0=X0)
    # fitting x0 counts as a parameter: 2 + 1 parameters need 15 samples
    with pytest.raises(IdentificationError, match="too few samples: 12 .* at least 15"):
        identify(x[:12], v[:12], f[:12], x0="fit")
    # the default (fit, else detect) falls back to the detected contact instead
    r = identify(x[:12], v[:12], f[:12])
    assert r.x0_method == "detected" and any("fell back" in w for w in r.warnings)


def test_no_contact():
    t, x, v, f = _ok()
    with pytest.raises(IdentificationError, match="no contact: force never exceeds"):
        identify(x, v, np.full_like(f, 0.01) + 1e-3 * np.sin(t), x0=X0)
    with pytest.raises(IdentificationError, match=r"no contact: all selected positions.*δ ≤ 0"):
        identify(x, v, f, x0=1.0)


def test_constant_force():
    t, x, v, f = _ok()
    with pytest.raises(IdentificationError, match="constant force"):
        identify(x, v, np.full_like(f, 0.8), x0=X0)


def test_zero_velocity_makes_damping_unidentifiable():
    t, x, v, f = _ok()
    with pytest.raises(IdentificationError, match=r"no excitation.*b_l.*v ≡ 0"):
        identify(x, np.zeros_like(v), f, "linear", x0=X0)
    # the elastic-only model is fine on the same data
    assert identify(x, np.zeros_like(v), f, "linear-elastic", x0=X0).n_samples == x.size


def test_constant_velocity():
    """Constant v: fine for the linear model with a given x0 (b v is an offset,
    flagged), impossible when x0 is fitted (b v absorbs k x0) or for Hunt–Crossley."""
    rng = np.random.default_rng(2)
    t = np.arange(300) * 0.1
    v = np.full(t.size, 1e-4)
    delta = v * t + 1e-4
    x = X0 + delta
    f = K_L * delta + B_L * v + rng.normal(0, 0.005, t.size)
    r = identify(x, v, f, "linear", x0=X0)
    assert any("nearly constant" in w for w in r.warnings)
    with pytest.raises(IdentificationError, match="x0 is not identifiable"):
        identify(x, v, f, "linear", x0="fit")
    auto = identify(x, v, f, "linear", x0=None)
    assert auto.x0_method == "detected" and any("fell back" in w for w in auto.warnings)
    with pytest.raises(IdentificationError, match=r"no excitation: v is nearly constant.*k, lambda"):
        identify(x, v, f, "hunt-crossley:1.5", x0=X0)


def test_rank_deficient_regressor():
    # δ and δ³ over a tiny indentation range are collinear beyond MAX_CONDITION
    rng = np.random.default_rng(4)
    t = np.arange(200) * 0.01
    delta = 3e-3 + 1e-6 * np.sin(2 * t)
    x, v = X0 + delta, np.gradient(delta, t)
    f = K_L * delta + rng.normal(0, 1e-4, t.size)
    with pytest.raises(IdentificationError, match=rf"rank-deficient.*MAX_CONDITION={MAX_CONDITION:g}"):
        identify(x, v, f, "linear+cubic", x0=X0)


def test_bad_arguments_are_config_errors():
    t, x, v, f = _ok()
    with pytest.raises(ConfigError, match="need the time vector"):
        identify(x, v, f, x0=X0, discard=1.0)
    with pytest.raises(ConfigError, match="lo < hi"):
        identify(x, v, f, x0=X0, window=(3e-3, 1e-3))
    with pytest.raises(ConfigError, match="x0 must be"):
        identify(x, v, f, x0="somewhere")


# --------------------------------------------------------------------------
# recursive least squares
# --------------------------------------------------------------------------


def test_rls_equals_regularised_batch_and_converges_to_batch():
    rng = np.random.default_rng(21)
    t, x, v, f = palpation(rng)
    Y = LINEAR.regressor(x - X0, v)
    P0 = np.diag([1e9, 1e9])
    rls = RecursiveLeastSquares(2, forgetting=1.0, P0=P0)
    for row, fi in zip(Y, f):
        rls.update(row, fi)
    # exact identity: θ_N = (YᵀY + P0⁻¹)⁻¹ Yᵀ f (θ0 = 0)
    exact = np.linalg.solve(Y.T @ Y + np.linalg.inv(P0), Y.T @ f)
    np.testing.assert_allclose(rls.theta, exact, rtol=1e-8)
    np.testing.assert_allclose(rls.P, np.linalg.inv(Y.T @ Y + np.linalg.inv(P0)), rtol=1e-6)
    # as P0 grows the prior's weight P0⁻¹ vanishes against YᵀY (smallest
    # eigenvalue ~4e-4 here): with P0 = 1e12 RLS is batch LS (eq 17) to 1e-6
    batch, *_ = least_squares(Y, f)
    diffuse = RecursiveLeastSquares(2, P0=1e12)
    for row, fi in zip(Y, f):
        diffuse.update(row, fi)
    np.testing.assert_allclose(diffuse.theta, batch, rtol=1e-6)


def test_rls_update_is_pure_and_forgetting_tracks_a_change():
    rng = np.random.default_rng(22)
    theta, P = np.zeros(2), np.eye(2) * 1e9
    y = np.array([1e-3, 2e-3])
    th2, P2 = rls_update(theta, P, y, 1.0, 1.0)
    assert np.all(theta == 0) and P[0, 0] == 1e9 and not np.allclose(th2, 0)
    # a stiffness step from 490 to 600 N/m is tracked with λ = 0.98 (memory ~50 samples)
    t, x, v, f = palpation(rng, n=1200, noise=0.005)
    Y = LINEAR.regressor(x - X0, v)
    f = f + np.where(np.arange(f.size) >= 600, 110.0 * (x - X0), 0.0)
    rls = RecursiveLeastSquares(2, forgetting=0.98, P0=1e9)
    for row, fi in zip(Y, f):
        rls.update(row, fi)
    assert abs(rls.theta[0] - 600.0) < 6.0  # within 1 %


def test_rls_rejects_bad_input():
    with pytest.raises(ConfigError):
        RecursiveLeastSquares(2, forgetting=1.5)
    rls = RecursiveLeastSquares(2)
    with pytest.raises(IdentificationError, match="shape"):
        rls.update([1.0, 2.0, 3.0], 1.0)
    with pytest.raises(IdentificationError, match="NaN"):
        rls.update([1.0, np.nan], 1.0)
