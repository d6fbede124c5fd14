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


def _fake_runs(result, theta, bias_at, rng, B=4, sd=(1e4, 0.3)):
    """Twin runs of a binding function m(θ) = θ + bias_at(θ), each with noise of sd and that covariance."""
    cov = np.diag(np.square(sd))
    return [dataclasses.replace(result, theta=theta + bias_at(theta) + rng.normal(0.0, sd), covariance=cov,
                                stderr=np.sqrt(np.diag(cov))) for _ in range(B)]


def test_twin_inverts_a_damping_dependent_bias():
    """m_b(θ) = b + 1.8 − 0.15 b (the Gel's, measured); the record's b̂ = m_b(4.7) = 5.8.  Over 400 seeded
    corrections with B = 4 runs per law, the mean of b̃ is within 0.1 N·s/m of 4.7 and the ±2σ interval
    (including the correction's own uncertainty) covers 4.7 in 90–99 % of them; k's flat bias is removed."""
    rng = np.random.default_rng(5)
    k_true, b_true = 1.2e7, 4.7
    bias = lambda th: np.array([-1e5, 1.8 - 0.15 * th[1]])
    base = identify(*_record(rng)[1:], "cubic", x0=0.0, contact_threshold=None)
    got, covered = [], 0
    for _ in range(400):
        obs = np.array([k_true, b_true]) + bias(np.array([k_true, b_true])) + rng.normal(0.0, (1e4, 0.3))
        rec = dataclasses.replace(base, theta=obs, covariance=np.diag([1e8, 0.09]), stderr=np.array([1e4, 0.3]))
        th1, th2 = twin_laws(rec)
        assert th2[1] == 0.0 and th2[0] == th1[0]
        out = twin_corrected(rec, _fake_runs(rec, th1, bias, rng), _fake_runs(rec, th2, bias, rng))
        got.append(out.theta)
        covered += abs(out.theta[1] - b_true) <= 2 * out.stderr[1]
        assert out.corrections and "damping slope" in out.corrections[-1]
    got = np.array(got)
    assert abs(got[:, 1].mean() - b_true) < 0.1
    assert abs(got[:, 0].mean() / k_true - 1) < 1e-3
    assert 0.90 <= covered / 400 <= 0.99


def test_twin_with_a_flat_binding_function_reports_the_damping_not_identifiable():
    rng = np.random.default_rng(6)
    base = identify(*_record(rng)[1:], "cubic", x0=0.0, contact_threshold=None)
    rec = dataclasses.replace(base, theta=np.array([1e8, 9.0]), covariance=np.diag([1e10, 1.0]), stderr=np.array([1e5, 1.0]))
    flat = lambda th: np.array([0.0, 9.0 - th[1]])  # every damping identifies as 9
    th1, th2 = twin_laws(rec)
    out = twin_corrected(rec, _fake_runs(rec, th1, flat, rng, sd=(1e5, 1e-3)), _fake_runs(rec, th2, flat, rng, sd=(1e5, 1e-3)))
    assert np.isinf(out.stderr[1]) and out.identifiable == (True, False)
    assert MIN_SLOPE > 0


def test_twin_refuses_too_few_runs_or_another_model():
    rng = np.random.default_rng(7)
    base = identify(*_record(rng)[1:], "cubic", x0=0.0, contact_threshold=None)
    with pytest.raises(IdentificationError, match="at least 2 runs"):
        twin_corrected(base, [base], [base, base])
    other = identify(*_record(rng)[1:], "linear", x0=0.0, contact_threshold=None)
    with pytest.raises(IdentificationError, match="'cubic' model"):
        twin_corrected(base, [base, other], [base, base])
