"""Recorded palpation trials on the simulated Omni, for comparing observers.

A trial is simulated once, with a reference controller that uses no
observer (so every observer sees exactly the same data), and recorded as
the measured joint positions, the applied torques and — for scoring only —
the simulator's ground truth.  Each observer is then run on the recording
(:func:`run_observer`).

Reference controller, on a model-free velocity estimate v̂ = J q̂̇: before
and between presses, the tracking law of teleop.control.tracking (Cartesian
PD + gravity, τ = g(q) + Jᵀ(K (p_ref − p) − D v̂), unclamped); while pressing,
gravity compensation plus, along the surface normal n, the feedforward force
n F_d(t) of eq 22 (or force pulses) with light normal damping, and the PD in
the tangent plane only (a different law on purpose: the normal force is
open-loop, so every observer is scored on the same commanded force).  The
tip starts 2 mm above the surface, so every trial contains a contact onset.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from device.backends.sim import SimConfig, SimulatedOmni
from device.models.interface import RobotModel
from device.models.rigid import RigidOmniModel
from device.tissue.laws import TissueSurface, Zone
from device.tissue.materials import PAPER_SILICONES, get_material
from estimation.observers.differentiator import FilteredDifferentiator
from estimation.observers.interface import Observer
from estimation.profiles import paper_profile
from teleop.control.tracking import cartesian_pd

SURFACE_POINT = (0.18, 0.0, 0.03)
#: reference controller: lateral stiffness N/m, lateral damping N·s/m, normal damping N·s/m,
#: bandwidth of its velocity differentiator rad/s (stable with quantised encoders on every case)
REFERENCE_GAINS = (150.0, 2.0, 1.0, 150.0)


@dataclass(frozen=True)
class Case:
    """One comparison condition.

    Attributes
    ----------
    name : str
    description : str
    quantisation : bool          encoder quantisation (0.055 mm at the tip) on
    position_noise : float       rad (std), added before quantisation
    torque_noise : float         N·m (std), actuator noise unknown to the observer
    model_inertial, model_friction : float
        Scale of the observer model's inertial and friction parameters
        relative to the plant (1.2 = the model overestimates by 20 %).
    lateral_speed : float        m/s of lateral motion during contact
    tangential_damping : float   N·s/m of tissue drag (lateral force)
    pulses : bool                force pulses with releases instead of eq 22
    """

    name: str
    description: str
    quantisation: bool = True
    position_noise: float = 0.0
    torque_noise: float = 0.0
    model_inertial: float = 1.0
    model_friction: float = 1.0
    lateral_speed: float = 0.0
    tangential_damping: float = 0.0
    pulses: bool = False


CASES: dict[str, Case] = {
    c.name: c
    for c in [
        Case("ideal", "no quantisation, no noise, exact model (reference)", quantisation=False),
        Case("quantised", "encoder quantisation 0.055 mm at the tip, exact model"),
        Case("model+20%", "model inertia and friction 20 % too high", model_inertial=1.2, model_friction=1.2),
        Case("model-20%", "model inertia and friction 20 % too low", model_inertial=0.8, model_friction=0.8),
        Case("noise", "position noise 1 count + torque noise 2 mN·m", position_noise=2e-4, torque_noise=2e-3),
        Case("lateral", "10 mm/s lateral motion in contact, 2 N·s/m drag", lateral_speed=0.01, tangential_damping=2.0),
        Case("onset-release", "three 1 N presses with releases in between", pulses=True),
    ]
}


@dataclass
class TrialRecord:
    """A recorded trial (arrays over N samples).

    ``tau[k]`` is the torque applied over [t_k, t_k+1]; observers are fed
    ``update(q[k], tau[k-1])``.  ``truth_*`` are for scoring only.
    """

    case: str
    seed: int
    material: str
    dt: float
    n: np.ndarray            # surface normal into the tissue
    t: np.ndarray            # (N,)
    q: np.ndarray            # (N, 3) measured (quantised/noisy)
    tau: np.ndarray          # (N, 3) applied
    f_desired: np.ndarray    # (N,) desired normal force (0 when not pressing)
    truth_qd: np.ndarray     # (N, 3)
    truth_v: np.ndarray      # (N, 3) tip velocity
    truth_f: np.ndarray      # (N, 3) F_e
    meta: dict = field(default_factory=dict)

    @property
    def truth_fn(self) -> np.ndarray:
        return self.truth_f @ self.n


def simulate_trial(case: Case, seed: int, duration: float = 3.5, dt: float = 1e-3, material: str | None = None) -> TrialRecord:
    """Simulate one trial of ``case`` (deterministic in ``seed``)."""
    rng = np.random.default_rng(seed)
    material = material or PAPER_SILICONES[int(rng.integers(len(PAPER_SILICONES)))]
    surface = TissueSurface(
        point=SURFACE_POINT,
        zones=[Zone("zone", get_material(material), (0.0, 0.0), 0.05)],
        tangential_damping=case.tangential_damping,
        seed=rng,
    )
    cfg = SimConfig(
        dt=dt,
        seed=int(rng.integers(2**31)),
        encoder_resolution=None if case.quantisation else (0.0, 0.0, 0.0),
        position_noise=case.position_noise,
        torque_noise=case.torque_noise,
    )
    sim = SimulatedOmni(cfg, environments=[surface])
    kin, plant = sim.kinematics, sim.plant
    n = surface.n
    P_lat = np.eye(3) - np.outer(n, n)
    p_above = surface.point_at(float(rng.uniform(-3e-3, 3e-3)), float(rng.uniform(-3e-3, 3e-3)), -2e-3)
    sim.reset(kin.ik(p_above))
    k_lat, d_lat, d_n, w_v = REFERENCE_GAINS
    diff = FilteredDifferentiator(dt, w_v)
    steps = int(round(duration / dt))
    rec = {k: np.empty((steps, 3)) for k in ("q", "tau", "qd", "v", "f")}
    t_arr, fd_arr = np.empty(steps), np.empty(steps)
    t_on = 0.5
    with sim:
        for k in range(steps):
            st = sim.read()
            qd_hat = diff.update(st.q)
            p, J = kin.fk_and_J(st.q)
            v_hat = J @ qd_hat
            t = k * dt
            if case.pulses:
                phase = (t - t_on) % 1.3 if t >= t_on else -1.0
                pressing = 0.0 <= phase < 0.8 and t < t_on + 3 * 1.3
                fd = 1.0 if pressing else 0.0
            else:
                pressing = t >= t_on
                fd = paper_profile(t - t_on) if pressing else 0.0
            lat_ref = p_above + (P_lat @ np.array([0.0, 1.0, 0.0])) * case.lateral_speed * max(0.0, t - t_on - 0.5)
            if pressing:
                f_cmd = n * fd + P_lat @ (k_lat * (lat_ref - p) - d_lat * v_hat) - d_n * n * (n @ v_hat)
                tau = plant.g(st.q) + J.T @ f_cmd
            else:
                tau, _, _ = cartesian_pd(p.tolist(), J.tolist(), plant.g(st.q).tolist(), v_hat, lat_ref, k_lat, d_lat,
                                         absolute_limit=None)          # g + Jᵀ (K (p_ref − p) − D v̂)
            applied = sim.write(tau)
            truth = sim.ground_truth()
            rec["q"][k], rec["tau"][k] = st.q, applied
            rec["qd"][k], rec["v"][k], rec["f"][k] = truth.qd, truth.v, truth.force_on_env
            t_arr[k], fd_arr[k] = st.t, fd
    return TrialRecord(
        case=case.name,
        seed=seed,
        material=material,
        dt=dt,
        n=n.copy(),
        t=t_arr,
        q=rec["q"],
        tau=rec["tau"],
        f_desired=fd_arr,
        truth_qd=rec["qd"],
        truth_v=rec["v"],
        truth_f=rec["f"],
        meta={"law": surface.laws[0].to_dict(), "onset_command_s": t_on},
    )


def observer_model(case: Case, base: RobotModel | None = None) -> RobotModel:
    """The observer's model for a case: the nominal model scaled by the case's error."""
    base = base or RigidOmniModel()
    if case.model_inertial == 1.0 and case.model_friction == 1.0:
        return base
    return base.scaled(case.model_inertial, case.model_friction)


@dataclass
class ObserverRun:
    """Observer outputs over a trial: f, v (N, 3), qd (N, 3), flags (N,), compute time per update (s)."""

    f: np.ndarray
    v: np.ndarray
    qd: np.ndarray
    flags: np.ndarray
    seconds_per_update: float


def run_observer(obs: Observer, trial: TrialRecord) -> ObserverRun:
    """Feed a recorded trial through ``obs`` (fresh state), timing every update."""
    obs.reset()
    N = trial.t.size
    f = np.empty((N, 3))
    v = np.empty((N, 3))
    qd = np.empty((N, 3))
    flags = np.empty(N, dtype=int)
    tau_prev = np.zeros(3)
    spent = 0.0
    clock = time.perf_counter
    for k in range(N):
        c = clock()
        est = obs.update(trial.q[k], tau_prev, trial.t[k])
        spent += clock() - c
        f[k], v[k], qd[k], flags[k] = est.f, est.v, est.qd, int(est.flags)
        tau_prev = trial.tau[k]
    return ObserverRun(f, v, qd, flags, spent / N)
