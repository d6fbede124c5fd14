"""Kalman-filter baselines built on filterpy.

State x = [q, q̇, ζ] (9,), with ζ the unknown joint acceleration caused by
the contact (ζ = −H⁻¹ τ_e, the same quantity the FTO estimates), modelled
as a random walk.  The robot model enters as a known input: the computed
acceleration a(q̂, q̂̇, τ) = H(q)⁻¹ [τ − C(q̂, q̂̇) q̂̇ − τ_f(q̂̇) − g(q̂)]::

    q_{k+1} = q_k + dt q̇_k + ½dt² (a_k + ζ_k)
    q̇_{k+1} = q̇_k + dt (a_k + ζ_k)
    ζ_{k+1} = ζ_k + w_k                     z_k = q_k + encoder noise

* :class:`KalmanObserver` — filterpy's ``KalmanFilter`` with u = a_k and
  B = [½dt² I; dt I; 0]; the dependence of a on the state is ignored in P.
* :class:`ExtendedKalmanObserver` — filterpy's ``ExtendedKalmanFilter``
  whose prediction propagates the same equations and whose F adds the
  Jacobians ∂a/∂q and ∂a/∂q̇ (friction and Coriolis damping, by central
  differences); it helps when the model's velocity terms are large.

Noise rule (docs/observers.md): R = Δq²/12 per joint, the variance of
uniform quantisation with encoder resolution Δq.  Q is filterpy's
piecewise-white-noise model on ζ (``Q_discrete_white_noise(3, dt, σ², 
block_size=3)``, ζ a Wiener process): a Kalman filter on this triple
integrator with white process noise q and measurement noise r has the
bandwidth ω ≈ (q/r)^(1/6), so Q follows from R and the force bandwidth the
estimate must follow, f_b: ω = 2π f_b, q = r ω⁶, i.e. σ² = R dt² ω⁶ per
sample.  f_b is the tuning knob; its default, :data:`DEFAULT_BANDWIDTH` = 27 Hz
(ω ≈ 170 rad/s: contact transients of tens of ms), is the value
``palpate compare-observers`` tunes with its defaults (docs/observers.md).
τ̂_e = −H(q) ζ̂.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import ExtendedKalmanFilter, KalmanFilter

from device.models.interface import RobotModel

from estimation.observers.interface import Flags, Observer

#: Default force bandwidth f_b, Hz: what ``palpate compare-observers`` tunes with its defaults (2 tuning trials of
#: the quantised case, rigid model, 1 kHz: the grid point 26.9 Hz, for the Kalman filter and the EKF alike).
DEFAULT_BANDWIDTH = 27.0


def noise_model(dt: float, resolution, bandwidth: float):
    """(R, Q) by the documented rule (module docstring): R = Δq²/12, σ² = R dt² (2π f_b)⁶."""
    res = np.maximum(np.asarray(resolution, dtype=float), 1e-9)
    R = np.diag(res**2 / 12.0)
    omega = 2.0 * math.pi * bandwidth
    Q = np.zeros((9, 9))
    for j in range(3):
        var = R[j, j] * dt * dt * omega**6
        Qj = Q_discrete_white_noise(dim=3, dt=dt, var=var)  # for [q_j, q̇_j, ζ_j]
        idx = [j, 3 + j, 6 + j]
        Q[np.ix_(idx, idx)] = Qj
    return R, Q


class KalmanObserver(Observer):
    """Linear Kalman filter (filterpy) with the model's acceleration as input.

    Parameters
    ----------
    model : RobotModel
    dt : float
    resolution : array_like (3,), rad
        Encoder resolution used for R (default: the Omni's 0.055 mm at the tip).
    bandwidth : float
        Force bandwidth f_b of the noise rule, Hz (sets Q from R); default
        :data:`DEFAULT_BANDWIDTH`, the tuned value.
    """

    name = "kalman"

    def __init__(self, model: RobotModel, dt: float, resolution=None, bandwidth: float = DEFAULT_BANDWIDTH) -> None:
        super().__init__(model, dt)
        if not (bandwidth > 0 and math.isfinite(bandwidth)):
            raise ValueError(f"Kalman bandwidth must be positive (Hz), got {bandwidth!r}")
        self.resolution = model.kinematics.default_resolution() if resolution is None else np.asarray(resolution, float)
        self.bandwidth = float(bandwidth)
        self.R, self.Q = noise_model(dt, self.resolution, bandwidth)
        I, Z = np.eye(3), np.zeros((3, 3))
        self.F = np.block([[I, dt * I, 0.5 * dt * dt * I], [Z, I, dt * I], [Z, Z, I]])
        self.B = np.vstack([0.5 * dt * dt * I, dt * I, Z])
        self.Hm = np.hstack([I, Z, Z])
        self.kf = self._make_filter()

    def _make_filter(self):
        kf = KalmanFilter(dim_x=9, dim_z=3, dim_u=3)
        kf.F, kf.B, kf.H, kf.R, kf.Q = self.F.copy(), self.B.copy(), self.Hm.copy(), self.R.copy(), self.Q.copy()
        return kf

    def _P0(self) -> np.ndarray:
        # q known to the quantisation, q̇ at rest ± 0.1 rad/s, ζ ± 1000 rad/s² (a contact may already be on)
        return np.diag(np.r_[np.diag(self.R), np.full(3, 0.1**2), np.full(3, 1000.0**2)])

    def _init_state(self, q):
        self.kf.x = np.r_[q, np.zeros(6)]
        self.kf.P = self._P0()

    def acceleration(self, q, x) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """a = H(q)⁻¹ [τ − nle(q̂, q̂̇) − τ_f(q̂̇)] pieces: (H, H⁻¹, nle + τ_f, pd)."""
        H, Hinv, pd = self.model.H_and_inv(q)
        qh, qdh = x[0:3], x[3:6]
        return H, Hinv, self.model.nle(qh, qdh) + self.model.tau_f(qdh), pd

    def _step(self, q, tau):
        kf = self.kf
        H, Hinv, bias, pd = self.acceleration(q, kf.x)
        a = Hinv @ (tau - bias)
        kf.predict(u=a)
        kf.update(q)
        x = kf.x
        return x[0:3].copy(), x[3:6].copy(), -(H @ x[6:9]), Flags.OK if pd else Flags.H_NOT_PD

    def params(self) -> dict:
        return {"bandwidth_hz": self.bandwidth, "resolution_rad": self.resolution.tolist()}


class _ModelEKF(ExtendedKalmanFilter):
    """filterpy EKF whose state prediction is the nonlinear model step."""

    def __init__(self, owner: "ExtendedKalmanObserver") -> None:
        super().__init__(dim_x=9, dim_z=3, dim_u=3)
        self.owner = owner

    def predict_x(self, u=0):
        # u = a_k, the model acceleration at the current estimate
        self.x = self.owner.F @ self.x + self.owner.B @ u


class ExtendedKalmanObserver(KalmanObserver):
    """EKF (filterpy) — :class:`KalmanObserver` plus the model's state Jacobians in F."""

    name = "ekf"

    def _make_filter(self):
        ekf = _ModelEKF(self)
        ekf.R, ekf.Q = self.R.copy(), self.Q.copy()
        return ekf

    def _jacobian(self, q, x, tau, Hinv, eps=1e-6) -> np.ndarray:
        """F = ∂x_{k+1}/∂x_k with ∂a/∂q̂ and ∂a/∂q̂̇ by central differences."""
        dadx = np.zeros((3, 6))
        m = self.model
        for j in range(6):
            dx = np.zeros(9)
            dx[j] = eps
            xp, xm = x + dx, x - dx
            bp = m.nle(xp[0:3], xp[3:6]) + m.tau_f(xp[3:6])
            bm = m.nle(xm[0:3], xm[3:6]) + m.tau_f(xm[3:6])
            dadx[:, j] = -Hinv @ (bp - bm) / (2 * eps)
        F = self.F.copy()
        dt = self.dt
        F[0:3, 0:6] += 0.5 * dt * dt * dadx
        F[3:6, 0:6] += dt * dadx
        return F

    def _step(self, q, tau):
        ekf = self.kf
        H, Hinv, bias, pd = self.acceleration(q, ekf.x)
        a = Hinv @ (tau - bias)
        ekf.F = self._jacobian(q, ekf.x, tau, Hinv)
        ekf.predict(u=a)
        ekf.update(q, HJacobian=lambda _x: self.Hm, Hx=lambda x: x[0:3])
        x = ekf.x
        return x[0:3].copy(), x[3:6].copy(), -(H @ x[6:9]), Flags.OK if pd else Flags.H_NOT_PD
