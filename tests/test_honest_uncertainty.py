"""Newey–West standard errors, the identifiable flag and the twin correction (docs/identification.md, "Honest uncertainty")."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from device.errors import ConfigError, IdentificationError
from estimation.identification import identify
from estimation.identification.batch import newey_west_covariance
from estimation.identification.result import MAX_RELATIVE_STDERR
from estimation.identification.twin import MIN_SLOPE, twin_corrected, twin_laws


def _ar1(rng, n, phi, sd):
    e = rng.normal(0.0, sd, n)
    r = np.empty(n)
    r[0] = e[0]
    for k in range(1, n):
        r[k] = phi * r[k - 1] + e[k]
    return r


def _record(rng, n=1500, dt=2e-3, phi=0.97, noise=0.01, k=300.0, b=5.0):
    t = np.arange(n) * dt
    x = 4e-3 + 1e-3 * np.sin(2 * np.pi * 0.5 * t)
    v = np.gradient(x, t)
    f = k * x + b * v + _ar1(rng, n, phi, noise * np.sqrt(1 - phi**2))
    return t, x, v, f


def test_newey_west_with_no_lag_is_the_white_covariance():
    rng = np.random.default_rng(1)
    J = rng.normal(size=(200, 2))
    r = rng.normal(size=200)
    bread = np.linalg.inv(J.T @ J)
    white = bread @ (J.T * r**2) @ J @ bread
    assert np.allclose(newey_west_covariance(J, r, 0), white, rtol=1e-10)


def test_newey_west_errors_match_the_spread_of_correlated_residuals():
    """AR(1) residuals with φ = 0.97 (correlation time ≈ 33 samples): over 200 seeded records the white-residual
    standard errors of k and b are more than 3× too small, the Newey–West ones (L = 0.4 s = 200 samples) within
    ±35 % of the actual spread."""
    rng = np.random.default_rng(2)
    est, se_w, se_nw = [], [], []
    for _ in range(200):
        t, x, v, f = _record(rng)
        white = identify(x, v, f, "linear", x0=0.0, t=t, contact_threshold=None)
        nw = identify(x, v, f, "linear", x0=0.0, t=t, contact_threshold=None, correlation_time=0.4)
        assert np.array_equal(white.theta, nw.theta)              # the same fit; only the covariance differs
        est.append(nw.theta)
        se_w.append(white.stderr)
        se_nw.append(nw.stderr)
    sd = np.std(est, axis=0, ddof=1)
    assert np.all(np.mean(se_w, axis=0) < sd / 3)
    assert np.all(np.abs(np.mean(se_nw, axis=0) / sd - 1) < 0.35)


def test_correlation_time_needs_time_and_a_sane_value():
    t, x, v, f = _record(np.random.default_rng(3), n=200)
    with pytest.raises(ConfigError, match="needs the time vector"):
        identify(x, v, f, "linear", x0=0.0, contact_threshold=None, correlation_time=0.2)
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="correlation_time"):
            identify(x, v, f, "linear", x0=0.0, t=t, contact_threshold=None, correlation_time=bad)


def test_identifiable_needs_a_positive_value_resolved_to_a_quarter():
    t, x, v, f = _record(np.random.default_rng(4), noise=1e-4)
    r = identify(x, v, f, "linear", x0=0.0, t=t, contact_threshold=None, correlation_time=0.2)
    assert r.identifiable == (True, True)
    assert r.reported() == r.params and r.to_dict()["identifiable"] == [True, True]
    for theta, se, want in ((1.0, MAX_RELATIVE_STDERR * 1.0, True), (1.0, 0.26, False), (-1.0, 0.01, False), (0.0, 0.0, False)):
        rr = dataclasses.replace(r, theta=np.array([300.0, theta]), stderr=np.array([1.0, se]))
        assert rr.identifiable == (True, want), (theta, se)
        assert (rr.reported()["b_l"] is None) is (not want)


def _fake_runs(result, theta, bias_at, noise, sd=(1e4, 0.3)):
    """Twin runs of a binding function m(θ) = θ + bias_at(θ): run i carries noise[i] (seeded, (B, 2), in sd units)."""
    cov = np.diag(np.square(sd))
    return [dataclasses.replace(result, theta=theta + bias_at(theta) + z * np.asarray(sd), covariance=cov,
                                stderr=np.sqrt(np.diag(cov))) for z in noise]


def _paired_noise(rng, B, rho):
    """(B, 2) standard normal draws for each law, correlated ρ between the laws (the same seed)."""
    a = rng.normal(size=(B, 2))
    return a, rho * a + np.sqrt(1 - rho**2) * rng.normal(size=(B, 2))


def test_twin_inverts_a_damping_dependent_bias():
    """m_b(θ) = b + 1.8 − 0.15 b (the Gel's, measured); the record's b̂ = m_b(4.7) + noise.  Over 400 seeded
    corrections with B = 4 runs per law whose noise is correlated 0.5 between the laws (as the twin's are), the
    mean of b̃ is within 0.1 N·s/m of 4.7 and the ±2σ interval (the correction's own uncertainty included) covers
    4.7 in 90–99 % of them.  The stiffness is left as identified, with the larger of the two variances."""
    rng = np.random.default_rng(5)
    k_true, b_true = 1.2e7, 4.7
    bias = lambda th: np.array([-1e5, 1.8 - 0.15 * th[1]])
    base = identify(*_record(rng)[1:], "cubic", x0=0.0, contact_threshold=None)
    got, covered, slopes = [], 0, []
    for _ in range(400):
        obs = np.array([k_true, b_true]) + bias(np.array([k_true, b_true])) + rng.normal(0.0, (1e4, 0.3))
        rec = dataclasses.replace(base, theta=obs, covariance=np.diag([1e8, 0.09]), stderr=np.array([1e4, 0.3]))
        th1, th2 = twin_laws(rec)
        assert th2[1] == 0.0 and th2[0] == th1[0]
        z1, z2 = _paired_noise(rng, 4, 0.5)
        out = twin_corrected(rec, _fake_runs(rec, th1, bias, z1), _fake_runs(rec, th2, bias, z2))
        assert out.theta[0] == rec.theta[0] and out.stderr[0] >= rec.stderr[0]
        got.append(out.theta)
        covered += abs(out.theta[1] - b_true) <= 2 * out.stderr[1]
        slopes.append(float(out.corrections[-1].rsplit("damping slope ", 1)[1]))
    got = np.array(got)
    assert abs(got[:, 1].mean() - b_true) < 0.1
    assert abs(np.mean(slopes) - 0.85) < 0.02            # the binding function's slope, 1 − 0.15
    assert 0.90 <= covered / 400 <= 0.99


def test_twin_with_a_non_positive_damping_removes_the_bias_with_slope_one():
    rng = np.random.default_rng(8)
    base = identify(*_record(rng)[1:], "cubic", x0=0.0, contact_threshold=None)
    rec = dataclasses.replace(base, theta=np.array([1e8, -2.0]), covariance=np.diag([1e10, 0.25]), stderr=np.array([1e5, 0.5]))
    th1, th2 = twin_laws(rec)
    assert th1[1] == th2[1] == 0.0
    with pytest.raises(IdentificationError, match="needs runs at both laws"):
        twin_corrected(dataclasses.replace(rec, theta=np.array([1e8, 2.0])), _fake_runs(rec, th1, lambda th: np.zeros(2), np.zeros((3, 2))))
    runs = _fake_runs(rec, th1, lambda th: np.array([0.0, -3.0]), rng.normal(size=(4, 2)), sd=(1e5, 0.5))
    out = twin_corrected(rec, runs)            # one law: θ̃ = θ̂ − (m̄ − θ_1)
    m = np.mean([r.theta[1] for r in runs])
    assert out.theta[1] == pytest.approx(-2.0 - m)
    assert out.stderr[1] > rec.stderr[1]


def test_twin_with_a_flat_binding_function_reports_the_damping_not_identifiable():
    rng = np.random.default_rng(6)
    base = identify(*_record(rng)[1:], "cubic", x0=0.0, contact_threshold=None)
    rec = dataclasses.replace(base, theta=np.array([1e8, 9.0]), covariance=np.diag([1e10, 1.0]), stderr=np.array([1e5, 1.0]))
    flat = lambda th: np.array([0.0, 9.0 - th[1]])  # every damping identifies as 9
    th1, th2 = twin_laws(rec)
    z = rng.normal(size=(4, 2))
    out = twin_corrected(rec, _fake_runs(rec, th1, flat, z, sd=(1e5, 1e-3)), _fake_runs(rec, th2, flat, z, sd=(1e5, 1e-3)))
    slope = float(out.corrections[-1].rsplit("damping slope ", 1)[1])
    assert abs(slope) < MIN_SLOPE
    assert np.isinf(out.stderr[1]) and out.identifiable == (True, False)


def test_twin_refuses_too_few_runs_or_another_model():
    rng = np.random.default_rng(7)
    base = identify(*_record(rng)[1:], "cubic", x0=0.0, contact_threshold=None)
    base = dataclasses.replace(base, theta=np.abs(base.theta) + 1.0)
    with pytest.raises(IdentificationError, match="at least 2 runs"):
        twin_corrected(base, [base], [base, base])
    with pytest.raises(IdentificationError, match="in pairs"):
        twin_corrected(base, [base, base, base], [base, base])
    other = identify(*_record(rng)[1:], "linear", x0=0.0, contact_threshold=None)
    with pytest.raises(IdentificationError, match="'cubic' model"):
        twin_corrected(base, [base, other], [base, base])


def test_newey_west_weights_pairs_by_their_distance_in_samples():
    """Rows on either side of a gap in the selection are not neighbours: with the index given, a record cut in two
    far-apart halves gets the sum of the halves' own sandwiches' meat; without it, the rows at the cut are paired."""
    rng = np.random.default_rng(9)
    J = rng.normal(size=(100, 2))
    r = _ar1(rng, 100, 0.9, 1.0)
    idx = np.r_[np.arange(50), 1000 + np.arange(50)]
    halves = [newey_west_covariance(J[h], r[h], 10) for h in (slice(0, 50), slice(50, 100))]
    bread = [np.linalg.inv(J[h].T @ J[h]) for h in (slice(0, 50), slice(50, 100))]
    meat = sum(np.linalg.inv(b) @ c @ np.linalg.inv(b) for b, c in zip(bread, halves))
    whole = np.linalg.inv(J.T @ J)
    assert np.allclose(newey_west_covariance(J, r, 10, index=idx), whole @ meat @ whole, rtol=1e-9)
    assert not np.allclose(newey_west_covariance(J, r, 10), whole @ meat @ whole, rtol=1e-3)


def test_newey_west_covers_the_fitted_contact_point():
    """x0 fitted: its standard error comes from the same sandwich, and with correlated residuals it is larger."""
    rng = np.random.default_rng(10)
    t, x, v, f = _record(rng)
    white = identify(x, v, f, "linear", t=t, x0="fit", contact_threshold=None)
    nw = identify(x, v, f, "linear", t=t, x0="fit", contact_threshold=None, correlation_time=0.4)
    assert nw.x0 == white.x0 and nw.x0_method == "fitted"
    assert nw.x0_stderr > 2 * white.x0_stderr
