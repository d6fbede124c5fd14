"""Observers: FTO convergence within the quantisation-derived bound, ESO, Kalman, momentum."""

from __future__ import annotations

import numpy as np
import pytest

from device.models.paper import PaperOmniModel
from device.models.rigid import RigidOmniModel
from teleop.experiments.observers import contact_masks, score
from estimation.observers.fto import FiniteTimeObserver, FTOGains
from estimation.observers.interface import Flags, cartesian_maps, make_observer
from teleop.experiments.trials import CASES, run_observer, simulate_trial


@pytest.fixture(scope="module")
def model():
    return RigidOmniModel()


@pytest.fixture(scope="module")
def quantised_trial():
    return simulate_trial(CASES["quantised"], seed=21, duration=3.0, material="ecoflex-00-50")


@pytest.fixture(scope="module")
def ideal_trial():
    return simulate_trial(CASES["ideal"], seed=22, duration=3.0, material="dragon-skin-10")


def quantisation_bounds(model, gains: FTOGains, resolution: np.ndarray, q: np.ndarray):
    """Force and tip-velocity error the FTO's fractional gains leave for a measurement error ε = Δq/2.

    Near convergence the FTO behaves like a linear observer with pole
    λ(ε) = K1 ε^(α1−1) / 3; the disturbance state then moves by
    Δζ = K3 ε^α3 / λ(ε) and the velocity state by Δq̇ = K2 ε^α2 / λ(ε) within
    one time constant.  Mapped to the tip: ΔF = ‖J⁻ᵀ H‖ Δζ, Δv = ‖J‖ Δq̇.
    """
    a1, a2, a3 = gains.exponents
    eps = float(np.max(resolution)) / 2
    K1, K2, K3 = (max(k) for k in (gains.K1, gains.K2, gains.K3))
    lam = K1 * eps ** (a1 - 1) / 3
    dzeta = K3 * eps**a3 / lam
    dqd = K2 * eps**a2 / lam
    J = model.J(q)
    dF = np.linalg.norm(np.linalg.inv(J.T) @ model.H(q), 2) * dzeta
    dv = np.linalg.norm(J, 2) * dqd
    return dF, dv


def test_fto_converges_within_the_quantisation_bound(model, quantised_trial):
    tr = quantised_trial
    obs = FiniteTimeObserver(model, tr.dt)
    run = run_observer(obs, tr)
    res = model.kinematics.default_resolution()
    dF, dv = quantisation_bounds(model, obs.gains, res, tr.q[len(tr.q) // 2])
    assert 0.02 < dF < 0.5  # N: the bound is meaningful (neither trivial nor vacuous)
    _, steady, _ = contact_masks(tr.truth_fn, tr.dt)
    err = run.f @ tr.n - tr.truth_fn
    assert steady.sum() > 1500
    # dF is a first-order (one time constant) estimate: RMS well inside it, peaks within 1.5 dF
    assert np.sqrt(np.mean(err[steady] ** 2)) < dF / 3
    assert np.max(np.abs(err[steady])) < 1.5 * dF
    v_err = np.linalg.norm(run.v - tr.truth_v, axis=1)[steady]
    assert np.sqrt(np.mean(v_err**2)) < dv             # the velocity estimate matches the truth
    v_all = np.linalg.norm(run.v - tr.truth_v, axis=1)[100:]
    assert np.sqrt(np.mean(v_all**2)) < 0.03           # m/s over the whole trial, impact included


def test_fto_without_quantisation_tracks_within_millinewtons(model, ideal_trial):
    tr = ideal_trial
    run = run_observer(FiniteTimeObserver(model, tr.dt), tr)
    m = score(tr, run.f, run.v, run.seconds_per_update)
    assert m.rms_fn < 0.006 and m.max_fn < 0.03  # N; residual from Euler discretisation and the moving force
    assert m.settling_ms < 250


def _linear_eso_reference(model, trial, K1, K2, K3):
    """An independent matrix implementation of the linear ESO (α = 1), forward Euler."""
    dt = trial.dt
    x = None
    out = []
    tau_prev = np.zeros(3)
    for k in range(trial.t.size):
        q = trial.q[k]
        if x is None:
            x = np.zeros((3, 3))
            x[0] = q
            out.append(np.zeros(3))
            tau_prev = trial.tau[k]
            continue
        H = model.H(q)
        a = np.linalg.solve(H, tau_prev - model.C(x[0], x[1]) @ x[1] - model.g(x[0]) - model.tau_f(x[1]))
        e = q - x[0]
        A = np.array([[0, 1, 0], [0, 0, 1], [0, 0, 0]])
        L = np.vstack([K1, K2, K3])
        x = x + dt * (A @ x + np.vstack([np.zeros(3), a, np.zeros(3)]) + L * e)
        out.append(-(H @ x[2]))
        tau_prev = trial.tau[k]
    return np.array(out)


def test_alpha_one_reproduces_the_linear_eso(model, quantised_trial):
    tr = quantised_trial
    lam = 150.0
    eso = make_observer("eso", model, tr.dt, pole=lam)
    fto1 = FiniteTimeObserver(model, tr.dt, FTOGains.from_pole(lam, alpha=1.0))
    ref = _linear_eso_reference(model, tr, np.full(3, 3 * lam), np.full(3, 3 * lam**2), np.full(3, lam**3))
    tau_e_eso, tau_e_fto = [], []
    tau_prev = np.zeros(3)
    for k in range(tr.t.size):
        tau_e_eso.append(eso.update(tr.q[k], tau_prev).tau_e)
        tau_e_fto.append(fto1.update(tr.q[k], tau_prev).tau_e)
        tau_prev = tr.tau[k]
    assert np.max(np.abs(np.array(tau_e_eso) - ref)) < 1e-9
    assert np.max(np.abs(np.array(tau_e_fto) - ref)) < 1e-9


def test_kalman_baseline_runs_filterpy(model, quantised_trial, monkeypatch):
    from filterpy.kalman import KalmanFilter

    calls = {"predict": 0, "update": 0}
    orig_p, orig_u = KalmanFilter.predict, KalmanFilter.update

    def predict(self, *a, **k):
        calls["predict"] += 1
        return orig_p(self, *a, **k)

    def update(self, *a, **k):
        calls["update"] += 1
        return orig_u(self, *a, **k)

    monkeypatch.setattr(KalmanFilter, "predict", predict)
    monkeypatch.setattr(KalmanFilter, "update", update)
    obs = make_observer("kalman", model, quantised_trial.dt)
    assert isinstance(obs.kf, KalmanFilter)
    run = run_observer(obs, quantised_trial)
    n = quantised_trial.t.size
    assert calls["predict"] == calls["update"] == n - 1  # every sample after the first
    assert np.allclose(obs.kf.x[3:6], run.qd[-1])        # the estimate is filterpy's state
    # the documented noise rule: R = Δq²/12
    assert np.allclose(np.diag(obs.R), model.kinematics.default_resolution() ** 2 / 12)


def test_observers_agree_on_a_noise_free_case(model, ideal_trial):
    tr = ideal_trial
    settings = {"fto": {}, "eso": {"pole": 226.0}, "kalman": {"bandwidth": 27.0}, "ekf": {"bandwidth": 27.0}, "momentum": {"gain": 113.0}}
    _, steady, _ = contact_masks(tr.truth_fn, tr.dt)
    fn = {}
    for name, kw in settings.items():
        run = run_observer(make_observer(name, model, tr.dt, **kw), tr)
        fn[name] = run.f @ tr.n
        err = fn[name][steady] - tr.truth_fn[steady]
        assert np.sqrt(np.mean(err**2)) < 0.015, name  # N, each against the truth
    names = list(fn)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            d = fn[a][steady] - fn[b][steady]
            assert np.sqrt(np.mean(d**2)) < 0.02, (a, b)  # N, pairwise


def test_flags_for_singularity_indefinite_H_and_bad_input(model):
    q_sing = np.array([0.0, 0.3, -1e-3])  # elbow stretched
    _, _, flags = cartesian_maps(model, q_sing, np.zeros(3), np.array([0.0, 0.01, 0.0]))
    assert flags & Flags.SINGULAR_J
    paper = PaperOmniModel()  # Table A1: indefinite for |q3| < 30.9°
    obs = make_observer("fto", paper, 1e-3)
    q = np.array([0.0, 0.5, -0.4])
    obs.update(q, np.zeros(3))
    with pytest.warns(RuntimeWarning, match="not positive definite"):
        est = obs.update(q, np.zeros(3))
    assert est.flags & Flags.H_NOT_PD
    good = obs.update(q, np.zeros(3))
    bad = obs.update(np.array([np.nan, 0.5, -0.4]), np.zeros(3))
    assert bad.flags & Flags.NONFINITE_INPUT and np.array_equal(bad.f, good.f)
    obs2 = make_observer("fto", model, 1e-3)
    obs2.update(np.array([0.0, 0.45, -1.55]), np.zeros(3))
    blown = obs2.update(np.array([0.0, 0.45, -1.55]), np.array([1e12, 0.0, 0.0]))
    assert blown.flags & Flags.DIVERGED and np.all(blown.f == 0)


def test_unknown_observer_and_bad_gains():
    with pytest.raises(ValueError, match="unknown observer"):
        make_observer("luenberger", RigidOmniModel(), 1e-3)
    with pytest.raises(ValueError, match="alpha"):
        FTOGains(alpha=0.5)
    with pytest.raises(ValueError, match="positive"):
        FTOGains(K1=(60.0, -1.0, 60.0))


@pytest.mark.parametrize("alpha", [0.75, 1.0])
def test_fto_step_matches_the_equations_written_with_numpy(model, alpha):
    """The float-per-joint fto_step against eqs 8–11 written as array expressions (an independent oracle)."""
    from estimation.observers.fto import FTOState, fto_step

    rng = np.random.default_rng(7)
    gains = FTOGains(K1=(60.0, 55.0, 70.0), K2=(1200.0, 1100.0, 1300.0), K3=(8000.0, 7000.0, 9000.0), alpha=alpha)
    a1, a2, a3 = gains.exponents
    K1, K2, K3 = (np.array(k) for k in (gains.K1, gains.K2, gains.K3))
    spow = lambda z, a: np.sign(z) * np.abs(z) ** a   # ⌈z⌋^a
    dt = 1e-3
    for _ in range(50):
        q = rng.uniform([-0.8, 0.0, -2.0], [0.8, 1.2, -0.6])
        x = FTOState(q + rng.normal(0, 2e-3, 3), rng.normal(0, 0.5, 3), rng.normal(0, 5.0, 3))
        tau = rng.normal(0, 0.2, 3)
        e = q - x.q1
        H = model.H(q)
        acc = np.linalg.solve(H, tau - model.C(x.q1, x.q2) @ x.q2 - model.tau_f(x.q2) - model.g(x.q1))
        q1 = x.q1 + dt * (x.q2 + K1 * spow(e, a1))
        q2 = x.q2 + dt * (acc + x.zeta + K2 * spow(e, a2))
        zeta = x.zeta + dt * K3 * spow(e, a3)
        new, tau_e, pd = fto_step(x, q, tau, model, gains, dt)
        assert pd
        for got, want in ((new.q1, q1), (new.q2, q2), (new.zeta, zeta), (tau_e, -H @ zeta)):
            assert np.allclose(got, want, rtol=1e-10, atol=1e-12)
