"""Observers: FTO convergence within the quantisation-derived bound, ESO, Kalman, momentum."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import rel_error

from device.models.paper import PaperOmniModel
from device.models.rigid import RigidOmniModel
from estimation.observers.fto import ESO_DEFAULT_POLE, FiniteTimeObserver, FTOGains
from estimation.observers.interface import Flags, cartesian_maps, make_observer
from teleop.experiments.observers import contact_masks, score
from teleop.experiments.trials import CASES, run_observer, simulate_trial


@pytest.fixture(scope="module")
def model():
    return RigidOmniModel()


@pytest.fixture(scope="module")
def quantised_trial():
    return simulate_trial(CASES["quantised"], seed=21, duration=3.0, material="ecoflex-00-50")


@pytest.fixture(scope="module")
def ideal_trial():
    # the softest silicone: on the stiffer ones (since their issue-20 recalibration, k3 3.0-4.1x higher) the arm on
    # the tissue rings faster than the FTO's (s + 20)^3 bandwidth follows (Dragon Skin 10: 21 mN RMS, 7 ms lag)
    return simulate_trial(CASES["ideal"], seed=22, duration=3.0, material="ecoflex-gel")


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


def test_fto_without_quantisation_on_a_stiff_silicone(model):
    """Dragon Skin 10 (k3 1.3e8 N/m³): the arm rings on it faster than (s + 20)³ follows, so the error is the
    observer's bandwidth, not its discretisation (measured 21 mN RMS, 7 ms lag), still a small share of the ≈ 1 N force."""
    tr = simulate_trial(CASES["ideal"], seed=22, duration=3.0, material="dragon-skin-10")
    run = run_observer(FiniteTimeObserver(model, tr.dt), tr)
    m = score(tr, run.f, run.v, run.seconds_per_update)
    assert m.rms_fn < 0.03 and m.max_fn < 0.25 and abs(m.lag_ms) < 15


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
    """Every observer at its default parameters (the tuned values, tests/test_compare.py)."""
    tr = ideal_trial
    _, steady, _ = contact_masks(tr.truth_fn, tr.dt)
    fn = {}
    for name in ("fto", "eso", "kalman", "ekf", "momentum"):
        run = run_observer(make_observer(name, model, tr.dt), tr)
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


def test_eso_defaults_to_its_tuned_pole_and_takes_overrides(model):
    default = make_observer("eso", model, 1e-3)
    assert default.gains == FTOGains.from_pole(ESO_DEFAULT_POLE, alpha=1.0) and ESO_DEFAULT_POLE == 226.0
    assert make_observer("eso", model, 1e-3, pole=20.0).gains == FTOGains(alpha=1.0)   # the paper's gains, linear
    partial = make_observer("eso", model, 1e-3, K1=300.0).gains                        # the rest from the default
    assert partial.K1 == (300.0,) * 3 and partial.K3 == default.gains.K3 and partial.alpha == 1.0
    reference = make_observer("eso", model, 1e-3, compiled=False)
    assert not reference.compiled and reference.gains == default.gains
    # the FTO's default stays the paper's (s + 20)^3 with alpha = 3/4
    assert make_observer("fto", model, 1e-3).gains == FTOGains()
    assert make_observer("kalman", model, 1e-3).bandwidth == 27.0 and make_observer("momentum", model, 1e-3).gain == 113.0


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


# ---------------------------------------------------------------- compiled FTO/ESO (estimation/observers/fto_kernel.py)
def test_kernel_flag_bits_are_the_interface_flags():
    from estimation.observers import fto_kernel as K

    assert (K.SINGULAR_J, K.H_NOT_PD, K.NONFINITE_INPUT, K.DIVERGED) == (
        Flags.SINGULAR_J, Flags.H_NOT_PD, Flags.NONFINITE_INPUT, Flags.DIVERGED)
    assert K.BAD_SHAPE not in {int(f) for f in Flags}


@pytest.mark.parametrize("model_name", ["rigid", "paper"])
@pytest.mark.parametrize("alpha, substeps", [(0.75, 1), (1.0, 1), (0.75, 3)])
def test_compiled_step_matches_fto_step_and_cartesian_maps(model_name, alpha, substeps):
    """One compiled sample against the reference fto_step × substeps + cartesian_maps, from random states,
    singular Jacobians (q3 near 0) and, for the paper model, an indefinite H included: 1e-12 relative."""
    import warnings

    from device.models.paper import NotPositiveDefiniteWarning
    from estimation.observers import fto_kernel as K
    from estimation.observers.fto import FTOState, fto_step
    from estimation.observers.interface import DIVERGENCE_VELOCITY, DLS_DAMPING, SINGULARITY_THRESHOLD

    model = RigidOmniModel() if model_name == "rigid" else PaperOmniModel()
    gains = FTOGains(K1=(60.0, 55.0, 70.0), K2=(1200.0, 1100.0, 1300.0), K3=(8000.0, 7000.0, 9000.0), alpha=alpha)
    dt = 1e-3
    cfg = K.make_config(model, gains, dt, substeps, SINGULARITY_THRESHOLD, DLS_DAMPING, DIVERGENCE_VELOCITY)
    rng = np.random.default_rng(17)
    seen = set()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotPositiveDefiniteWarning)
        for k in range(300):
            q = rng.uniform([-0.8, -0.3, -2.6], [0.8, 1.5, -0.3])
            if k % 3 == 0:
                q[2] = rng.uniform(-2e-3, 2e-3)     # stretched elbow: singular J (and indefinite paper H)
            x = FTOState(q + rng.normal(0, 2e-3, 3), rng.normal(0, 0.5, 3), rng.normal(0, 5.0, 3))
            tau = rng.normal(0, 0.2, 3)
            ref, pd_all = x, True
            for _ in range(substeps):
                ref, tau_e, pd = fto_step(ref, q, tau, model, gains, dt / substeps)
                pd_all = pd_all and pd
            out, bits = K.step(cfg, x.q1, x.q2, x.zeta, q, tau)
            if not (ref.q2 @ ref.q2 <= DIVERGENCE_VELOCITY**2 and np.all(np.isfinite(tau_e))):   # update()'s test
                assert bits == (Flags.OK if pd_all else Flags.H_NOT_PD) | Flags.DIVERGED
                continue
            v, f, cflags = cartesian_maps(model, q, ref.q2, tau_e)
            want_flags = (Flags.OK if pd_all else Flags.H_NOT_PD) | cflags
            assert bits == want_flags
            seen.add(want_flags)
            for got, want in zip(out, (ref.q1, ref.q2, tau_e, v, f, ref.zeta)):
                assert rel_error(got, want, floor=1e-9) < 1e-12, (k, bits)   # measured ≤ 3e-13 (F̂_e next to the singularity)
    assert Flags.SINGULAR_J in {f & Flags.SINGULAR_J for f in seen}
    assert model_name == "rigid" or Flags.H_NOT_PD in {f & Flags.H_NOT_PD for f in seen}


def _trajectory(rng, n):
    """q_k, τ_{k−1} wandering over the workspace, through the stretched elbow, with NaN samples and a torque spike."""
    t = np.arange(n) * 1e-3
    q = np.stack([0.4 * np.sin(1.3 * t), 0.5 + 0.4 * np.sin(0.9 * t + 1.0), -1.0 + 1.05 * np.sin(2.1 * t)], axis=1)
    q = q + rng.normal(0, 3e-5, q.shape)
    tau = rng.normal(0, 0.05, (n, 3))
    q[n // 5, 1] = np.nan
    tau[n // 3, 0] = np.inf
    tau[n // 2] = (1e9, 0.0, 0.0)     # blows the state up: DIVERGED, re-initialised
    return q, tau


@pytest.mark.parametrize("model_name", ["rigid", "paper"])
@pytest.mark.parametrize("kw", [{}, {"alpha": 1.0}, {"substeps": 4}], ids=["fto", "eso", "substeps4"])
def test_compiled_observer_matches_the_reference_observer(model_name, kw):
    """The stateful FTO/ESO, compiled against reference, over a seeded 4 s trajectory with singular J,
    indefinite H (paper), non-finite samples and a divergence: same flags, estimates within 1e-10 relative
    (single steps differ by ≤ 3e-13, accumulated through the observer's feedback; measured ≤ 3e-12)."""
    import warnings

    from device.models.paper import NotPositiveDefiniteWarning

    model = RigidOmniModel() if model_name == "rigid" else PaperOmniModel()
    ref = FiniteTimeObserver(model, 1e-3, compiled=False, **kw)
    fast = FiniteTimeObserver(model, 1e-3, **kw)
    assert fast.compiled and not ref.compiled
    q, tau = _trajectory(np.random.default_rng(23), 4000)
    seen = Flags.OK
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotPositiveDefiniteWarning)
        for k in range(len(q)):
            a, b = ref.update(q[k], tau[k]), fast.update(q[k], tau[k])
            assert a.flags == b.flags and a.t == b.t, k
            seen |= a.flags
            for name in ("q", "qd", "tau_e", "v", "f", "zeta"):
                assert rel_error(getattr(b, name), getattr(a, name), floor=1e-9) < 1e-10, (k, name)
                assert getattr(b, name).shape == (3,)
    want = Flags.SINGULAR_J | Flags.NONFINITE_INPUT | Flags.DIVERGED | Flags.INITIALISING
    assert seen & want == want and (model_name == "rigid" or seen & Flags.H_NOT_PD)


def test_compiled_observer_resumes_bit_for_bit_and_takes_any_input_type():
    """resume() from a published estimate continues bit-exactly; lists, read-only, non-contiguous and integer
    arrays give the estimates float arrays give, and never make the kernel compile another version."""
    from estimation.observers import fto_kernel as K

    model = RigidOmniModel()
    q, tau = _trajectory(np.random.default_rng(29), 600)
    q, tau = q[300:], tau[300:]                    # past the NaN sample
    a = FiniteTimeObserver(model, 1e-3)
    for k in range(200):
        est = a.update(q[k], tau[k])
    b = FiniteTimeObserver(model, 1e-3)
    b.resume(est.q, est.qd, est.zeta, est.t)
    for k in range(200, 300):
        ea, eb = a.update(q[k], tau[k]), b.update(q[k], tau[k])
        assert all(np.array_equal(getattr(ea, n), getattr(eb, n)) for n in ("q", "qd", "tau_e", "v", "f", "zeta"))
    c = FiniteTimeObserver(model, 1e-3)
    d = FiniteTimeObserver(model, 1e-3)
    wide = np.zeros((len(q), 6))
    wide[:, ::2] = q                              # non-contiguous rows
    for k in range(300):
        qk = q[k].copy()
        qk.flags.writeable = False
        ec = c.update(qk, tau[k].tolist() if k % 2 else tau[k])
        ed = d.update(wide[k, ::2], tau[k])
        assert np.array_equal(ec.f, ed.f) and ec.flags == ed.flags
    assert np.array_equal(c.update(np.zeros(3, dtype=int), np.zeros(3)).f, d.update(np.zeros(3), np.zeros(3)).f)
    assert c.update(np.zeros(2), np.zeros(3)).flags & Flags.NONFINITE_INPUT
    assert len(K.fto_update.signatures) == 1       # one compiled version, whatever the callers passed


def test_filtered_differentiator_on_floats_matches_its_matrix_form():
    """The per-channel float update is x_{k+1} = Φ x_k + Γ q_k (the ZOH discretisation), to 1e-12."""
    from estimation.observers.differentiator import FilteredDifferentiator

    rng = np.random.default_rng(11)
    d = FilteredDifferentiator(1e-3, 150.0)
    x = None
    for q in rng.normal(0.0, 0.5, size=(400, 3)):
        v = d.update(q)
        if x is None:
            x, ref = np.vstack([q, np.zeros(3)]), np.zeros(3)
        else:
            x = d.Phi @ x + np.outer(d.Gamma, q)
            ref = x[1]
        assert np.allclose(v, ref, rtol=0.0, atol=1e-12)      # rad/s
    assert np.allclose(d.x, x, rtol=0.0, atol=1e-12)
