"""Zero-phase velocity and force from a joint log (estimation.zero_phase), the x0 bracket, and their use in identification."""

from __future__ import annotations

import numpy as np
import pytest

from device.errors import ConfigError, IdentificationError
from device.models.by_name import make_model
from estimation.identification import identify
from estimation.offline import JointLog
from estimation.zero_phase import zero_phase_estimates
from teleop.control.palpation import identify_palpation
from teleop.experiments.paper import TrialSpec, run_trial

MODEL = make_model("rigid", for_simulator=True)
DT = 2e-3


def _log(rng, n=1500, dt=DT):
    """A smooth joint trajectory (0.5 Hz + 0.15 Hz) with a known contact force, and the torques that produce it.

    tau[k] is held over [t_k, t_k+1]: it is the torque of the mid-point t_k + dt/2, as a real controller's
    zero-order hold would apply a smooth command.
    """
    q_c = np.array([0.05, 0.35, -0.6]) + rng.uniform(-0.05, 0.05, 3)
    a = np.array([0.0, 0.02, -0.015])
    w1, w2 = np.pi, 0.3 * np.pi

    def state(t):
        q = q_c + np.outer(np.sin(w1 * t), a) + np.outer(np.sin(w2 * t), 0.5 * a)
        qd = np.outer(w1 * np.cos(w1 * t), a) + np.outer(w2 * np.cos(w2 * t), 0.5 * a)
        qdd = np.outer(-w1**2 * np.sin(w1 * t), a) + np.outer(-w2**2 * np.sin(w2 * t), 0.5 * a)
        return q, qd, qdd

    def force(t):   # F_e, N: about 1 N into -z, varying
        return np.column_stack([0.05 * np.sin(w1 * t), 0.0 * t, -(0.9 - 0.3 * np.cos(w1 * t) + 0.2 * np.sin(w2 * t))])

    t = np.arange(n) * dt
    tm = t + dt / 2
    q_m, qd_m, qdd_m = state(tm)
    F_m = force(tm)
    tau = np.array([MODEL.inverse_dynamics(q_m[k], qd_m[k], qdd_m[k]) + MODEL.J(q_m[k]).T @ F_m[k] for k in range(n)])
    q, qd, _ = state(t)
    v = np.array([MODEL.J(q[k]) @ qd[k] for k in range(n)])
    return JointLog(t, q, tau), force(t), v


def test_recovers_force_and_velocity_without_lag():
    """Exact log: F_e within 2 mN and v within 2 µm/s of the truth away from the ends, and no delay (< dt/20)."""
    rng = np.random.default_rng(3)
    log, F, v = _log(rng)
    zp = zero_phase_estimates(log, MODEL)
    inner = slice(100, -100)
    assert np.max(np.abs(zp.f[inner] - F[inner])) < 2e-3
    assert np.max(np.abs(zp.v[inner] - v[inner])) < 2e-6
    # delay of the normal force: least-squares time shift of the estimate against the truth
    fz, fz_true, t = zp.f[inner, 2], F[inner, 2], log.t[inner]
    shifts = np.linspace(-DT, DT, 81)
    err = [np.mean((fz - np.interp(t - s, log.t, F[:, 2])) ** 2) for s in shifts]
    assert abs(shifts[int(np.argmin(err))]) <= DT / 20
    assert np.sqrt(np.mean((fz - fz_true) ** 2)) < 1e-3


def test_quantised_encoders_are_smoothed_not_delayed():
    """Encoder counts (2e-4 rad) on the same log: force error RMS below 20 mN, still no delay beyond dt/4."""
    rng = np.random.default_rng(4)
    log, F, _ = _log(rng)
    res = 2e-4
    q = np.round(log.q / res) * res
    zp = zero_phase_estimates(JointLog(log.t, q, log.tau), MODEL)
    inner = slice(100, -100)
    assert np.sqrt(np.mean((zp.f[inner, 2] - F[inner, 2]) ** 2)) < 0.02
    t = log.t[inner]
    shifts = np.linspace(-2 * DT, 2 * DT, 81)
    err = [np.mean((zp.f[inner, 2] - np.interp(t - s, log.t, F[:, 2])) ** 2) for s in shifts]
    assert abs(shifts[int(np.argmin(err))]) <= DT / 4


@pytest.mark.parametrize("bad, match", [
    ("nonuniform", "not uniformly sampled"),
    ("short", "shorter than the smoother's window"),
    ("nan", "NaN/inf in q: first at sample 7"),
    ("shape", "mismatched log"),
])
def test_bad_logs_are_named(bad, match):
    rng = np.random.default_rng(5)
    log, _, _ = _log(rng, n=200)
    t, q, tau = log.t.copy(), log.q.copy(), log.tau.copy()
    if bad == "nonuniform":
        t[50:] += 0.5 * DT
    elif bad == "short":
        t, q, tau = t[:20], q[:20], tau[:20]
    elif bad == "nan":
        q[7, 1] = np.nan
    elif bad == "shape":
        tau = tau[:, :2]
    with pytest.raises(IdentificationError, match=match):
        zero_phase_estimates(JointLog(t, q, tau), MODEL)


def test_a_singular_configuration_is_refused():
    """At q = (0, 1.5, −0.25) rad the observers flag SINGULAR_J; the zero-phase force there is refused, naming the sample."""
    t = np.arange(200) * DT
    q = np.tile([0.0, 1.5, -0.25], (t.size, 1))
    with pytest.raises(IdentificationError, match="singular configuration at sample 0"):
        zero_phase_estimates(JointLog(t, q, np.zeros((t.size, 3))), MODEL)


def test_bad_options_are_config_errors():
    rng = np.random.default_rng(6)
    log, _, _ = _log(rng, n=200)
    with pytest.raises(ConfigError, match="order"):
        zero_phase_estimates(log, MODEL, order=1)
    with pytest.raises(ConfigError, match="window"):
        zero_phase_estimates(log, MODEL, window=float("nan"))


def test_x0_bracket_widens_for_a_stiffening_tissue():
    """A cubic tissue pressed by eq 22 after its first second (0.79–1.36 N): its contact point lies 5 position ranges
    above the data.

    The default bracket (3 ranges) used to stop at its lower end with a warning and k3 three times too high;
    widened, the fit finds x0 within 4 of its standard errors (about 1 µm) and k3 within 0.5 %.  Explicit bounds are never widened.
    """
    from estimation.profiles import paper_profile

    rng = np.random.default_rng(7)
    k3, b, x0 = 4e6, 4.7, 0.010
    t = 1.0 + np.arange(1000) * DT
    f_d = np.array([paper_profile(tk) for tk in t])
    delta = (f_d / k3) ** (1 / 3)
    assert delta.min() / np.ptp(delta) > 4.5          # the premise: x0 is more than 3 ranges away
    v = np.gradient(delta, t)
    f = k3 * delta**3 + b * v + rng.normal(0.0, 1e-3, t.size)
    r = identify(x0 + delta, v, f, "cubic", x0="fit")
    assert not r.warnings and r.x0_stderr < 2e-6                       # 1 mN noise: x0 to about a micrometre
    assert abs(r.x0 - x0) < 4 * r.x0_stderr
    assert abs(r.theta[0] / k3 - 1) < 5e-3
    lo = x0 + delta.min() - 3 * np.ptp(delta)
    r2 = identify(x0 + delta, v, f, "cubic", x0="fit", x0_bounds=(lo, x0 + delta.min()))
    assert any("lower bracket bound" in w for w in r2.warnings)


def test_palpation_identified_without_the_observers_lag():
    """One simulated Gel palpation, exact encoders, x0 fitted either way: the FTO's signals miss the law's
    b = 4.7 N·s/m by more than 2 N·s/m (its lag: the bench measures +1.2 on average); the zero-phase ones
    give it within 0.5 N·s/m and k3 within 2 %.  The simulator's truth only scores."""
    out = run_trial(TrialSpec("ecoflex-gel", 11, "train", keep_signals=True, quantisation=False))
    assert out["ok"], out["abort_reason"]
    law = out["law"]
    s = {k: np.asarray(v) for k, v in out["signals"].items()}
    fto = identify(s["x"], s["v"], s["f"], "cubic", t=s["t"], discard=1.0, x0="fit")
    assert fto.theta[1] < law["b"] - 2.0
    zp = out["estimated"]
    assert abs(zp["b_nl"] - law["b"]) < 0.5
    assert abs(zp["k_nl"] / law["k3"] - 1) < 0.02
    assert abs(out["x0_identified"] - out["surface_x"]) < 0.05e-3


def test_identify_palpation_zero_phase_needs_the_model():
    from device.backends.sim import SimConfig, SimulatedOmni
    from device.tissue.laws import DEFAULT_SURFACE_POINT, TissueSurface, Zone
    from device.tissue.materials import get_material
    from estimation.observers.interface import make_observer
    from teleop.control.palpation import Palpation, PalpationConfig

    surface = TissueSurface(point=DEFAULT_SURFACE_POINT, zones=[Zone("s", get_material("ecoflex-00-50"), (0.0, 0.0), 0.03)], seed=1)
    sim = SimulatedOmni(SimConfig(dt=DT, seed=1), environments=[surface])
    sim.reset(sim.kinematics.ik(surface.point_at(0.0, 0.0, -2e-3)))
    obs = make_observer("fto", MODEL, DT)
    routine = Palpation(MODEL, DT, PalpationConfig(normal=tuple(surface.n), duration=1.5, transient=0.5))
    with sim:
        st = sim.read()
        obs.update(st.q, np.zeros(3), st.t)
        routine.start(st.t, st.q)
        tau = np.zeros(3)
        while not routine.finished and st.t < 20:
            st = sim.read()
            tau = sim.write(routine.step(st.t, st.q, obs.update(st.q, tau, st.t)))
    res = routine.result()
    assert res.ok
    n = len(res.record["t"])
    assert res.record["q"].shape == (n, 3) and res.record["tau"].shape == (n, 3)
    with pytest.raises(ConfigError, match="model"):
        identify_palpation(res, signals="zero-phase")
    with pytest.raises(ConfigError, match="signals"):
        identify_palpation(res, signals="smoothed")
    ids = identify_palpation(res, x0="cubic-fit", signals="zero-phase", model=MODEL)
    assert ids["linear"].x0 == ids["cubic"].x0


def test_the_twin_corrects_the_gels_damping_and_a_failed_twin_keeps_the_trial(monkeypatch):
    """Quantised encoders, one Gel palpation: uncorrected, the zero-phase b_nl is 1–2 N·s/m high (the closed loop's
    quantisation bias, docs/identification.md); with 2 + 2 twin runs it is within 1 N·s/m of the law's 4.7 and
    reported identified.  When the twin runs fail, the trial stays in (ok), its damping not identifiable."""
    from teleop.experiments import paper

    plain = run_trial(TrialSpec("ecoflex-gel", 12, "train"))
    twin = run_trial(TrialSpec("ecoflex-gel", 12, "train", twin=2))
    b = twin["law"]["b"]
    assert plain["ok"] and twin["ok"]
    assert plain["estimated"]["b_nl"] - b > 0.8                       # the bias the twin removes
    assert abs(twin["estimated"]["b_nl"] - b) < 1.0 and twin["identifiable"]["b_nl"]
    assert twin["twin"]["runs"] == 2 and twin["twin"]["bias"]["b_nl"] > 0.5
    assert twin["estimated"]["k_nl"] == plain["estimated"]["k_nl"]    # the stiffness is left as identified
    monkeypatch.setattr(paper, "_twin_run", lambda spec: None)
    failed = paper.run_trial(TrialSpec("ecoflex-gel", 12, "train", twin=2))
    assert failed["ok"] and "at least 2 runs" in failed["twin"]["error"]
    assert failed["identifiable"]["b_nl"] is False and failed["stderr"]["b_nl"] is None
    assert failed["identifiable"]["k_nl"] is True
