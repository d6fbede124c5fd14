"""Rigid-body Omni model computed by Pinocchio from a URDF (docs/method.md, the rigid-body model).

H(q) is Pinocchio's CRBA, C(q, q̇) its Coriolis matrix (built from the
Christoffel symbols, so Ḣ − 2C is skew-symmetric), g(q) its generalized
gravity; τ_f = D q̇ with the URDF's joint damping D.

Regressor form: Pinocchio's joint-torque regressor gives τ = Y_std π_std
with ten standard parameters per body (m, m c, the inertia at the joint
frame) plus the three viscous coefficients.  Not all of them affect the
dynamics; the *base parameters* β are obtained once per kinematic structure
by a column-pivoted QR decomposition of the regressor stacked over random
states (Gautier's numerical method): β = π_indep + K π_dep and τ = Y_b β with
Y_b the independent columns.  ``params`` is β; ``with_params(β)`` returns the
model whose standard parameters are closest (least norm change) to this one's
and have base parameters β.
"""

from __future__ import annotations

import math
from functools import cached_property
from importlib import resources
from pathlib import Path

import numpy as np
import pinocchio as pin
import scipy.linalg

from device.errors import ModelError
from device.models.interface import RobotModel
from device.models.kinematics import JointLimits, OmniGeometry, OmniKinematics

#: Joint names expected in the URDF, in order q1, q2, q3.
JOINT_NAMES = ("waist", "shoulder", "elbow")
TIP_FRAME = "tip"
_STD_NAMES = ("m", "mcx", "mcy", "mcz", "Ixx", "Ixy", "Iyy", "Ixz", "Iyz", "Izz")


def default_urdf_path() -> Path:
    """The URDF shipped with palpate (device/data/omni3.urdf)."""
    return Path(str(resources.files("device") / "data" / "omni3.urdf"))


def _build(urdf: str | Path | None, urdf_xml: str | None) -> pin.Model:
    try:
        if urdf_xml is not None:
            model = pin.buildModelFromXML(urdf_xml)
        else:
            path = Path(urdf) if urdf is not None else default_urdf_path()
            if not path.is_file():
                raise ModelError(f"URDF file {path} does not exist")
            model = pin.buildModelFromUrdf(str(path))
    except ModelError:
        raise
    except Exception as exc:  # Pinocchio raises plain ValueError/RuntimeError on bad XML
        raise ModelError(f"could not parse the URDF: {exc}") from None
    names = tuple(model.names)[1:]
    if model.nq != 3 or names != JOINT_NAMES:
        raise ModelError(
            f"the URDF must describe exactly the revolute joints {JOINT_NAMES} in that order, "
            f"found {names} (nq = {model.nq})"
        )
    if not model.existFrame(TIP_FRAME):
        raise ModelError(f"the URDF has no frame named {TIP_FRAME!r} (the probe tip)")
    for i, inertia in enumerate(model.inertias[1:], start=1):
        if not (inertia.mass > 0.0 and np.all(np.isfinite(inertia.toDynamicParameters()))):
            raise ModelError(f"body of joint {names[i - 1]!r} needs a positive finite mass, got {inertia.mass}")
    return model


def geometry_from_model(model: pin.Model) -> OmniGeometry:
    """Read l1, l2, h from the joint placements of a URDF-built model."""
    h = float(model.jointPlacements[1].translation[2])
    l1 = float(model.jointPlacements[3].translation[0])
    tip = model.frames[model.getFrameId(TIP_FRAME)].placement.translation
    return OmniGeometry(l1=l1, l2=float(tip[0]), h=h)


class RigidOmniModel(RobotModel):
    """Pinocchio rigid-body dynamics of the three-joint arm.

    Parameters
    ----------
    urdf : path, optional
        URDF file; default: the one shipped with palpate.
    urdf_xml : str, optional
        URDF text (instead of a file).
    pin_model : pinocchio.Model, optional
        An already built model (used by :meth:`with_params`).
    """

    name = "rigid"

    def __init__(self, urdf=None, *, urdf_xml: str | None = None, pin_model: pin.Model | None = None) -> None:
        model = pin_model if pin_model is not None else _build(urdf, urdf_xml)
        limits = JointLimits(tuple(model.lowerPositionLimit), tuple(model.upperPositionLimit))
        super().__init__(OmniKinematics(geometry_from_model(model), limits))
        self.pin_model = model
        self.data = model.createData()
        self._damping = np.array(model.damping, dtype=float)
        self._tip = model.getFrameId(TIP_FRAME)
        self._lower_filled = self._check_lower_filled()

    def _check_lower_filled(self) -> bool:
        M = pin.crba(self.pin_model, self.data, np.array([0.1, 0.4, -1.2]))
        return bool(abs(M[2, 1] - M[1, 2]) < 1e-12 * max(1.0, abs(M[1, 2])))

    # ---------------------------------------------------------------- terms
    def H(self, q):
        M = pin.crba(self.pin_model, self.data, q).copy()
        if not self._lower_filled:  # older Pinocchio fills the upper triangle only
            M = np.triu(M) + np.triu(M, 1).T
        return M

    def H_and_inv(self, q):
        M = self.H(q)
        Minv = pin.computeMinverse(self.pin_model, self.data, q).copy()
        if not self._lower_filled:
            Minv = np.triu(Minv) + np.triu(Minv, 1).T
        return M, Minv, True

    def H_inv(self, q):
        return self.H_and_inv(q)[1]

    def C(self, q, qd):
        return pin.computeCoriolisMatrix(self.pin_model, self.data, q, qd).copy()

    def g(self, q):
        return pin.computeGeneralizedGravity(self.pin_model, self.data, q).copy()

    def nle(self, q, qd):
        return pin.nonLinearEffects(self.pin_model, self.data, q, qd).copy()

    def tau_f(self, qd):
        return self._damping * qd

    def forward_dynamics(self, q, qd, tau, tau_e=None):
        """q̈ by Pinocchio's ABA (eq 1 solved for q̈), rad/s²."""
        u = tau - self.tau_f(qd)
        if tau_e is not None:
            u = u - tau_e
        return pin.aba(self.pin_model, self.data, q, qd, u).copy()

    def inverse_dynamics(self, q, qd, qdd, tau_e=None):
        """τ by Pinocchio's RNEA plus friction and τ_e, N·m."""
        tau = pin.rnea(self.pin_model, self.data, q, qd, qdd) + self.tau_f(qd)
        if tau_e is not None:
            tau = tau + tau_e
        return tau

    def compiled_terms(self):
        """(omni_terms.RIGID, parameters) read from this Pinocchio model (its URDF or calibrated inertias,
        placements, axes, damping and gravity), or None if the compiled chain cannot represent it.

        Read once (it takes ~0.3 ms, and a palpation starting inside the slave's loop builds two compiled laws
        on this model) and kept: the same array on every call, which callers copy and must not modify.
        """
        if not hasattr(self, "_compiled_terms"):
            from device.models import omni_terms

            P = omni_terms.rigid_params(self.pin_model)
            self._compiled_terms = None if P is None else (omni_terms.RIGID, P)
        return self._compiled_terms

    def fk_pinocchio(self, q) -> np.ndarray:
        """Tip position from Pinocchio's frame kinematics (checks the closed form)."""
        pin.framesForwardKinematics(self.pin_model, self.data, q)
        return self.data.oMf[self._tip].translation.copy()

    # ---------------------------------------------------------------- parameters
    def standard_params(self) -> np.ndarray:
        """π_std: 10 dynamic parameters per body (Pinocchio's order) then 3 damping values, (33,)."""
        body = [self.pin_model.inertias[i].toDynamicParameters() for i in range(1, 4)]
        return np.concatenate(body + [self._damping])

    @staticmethod
    def standard_param_names() -> tuple[str, ...]:
        names = [f"{j}.{p}" for j in JOINT_NAMES for p in _STD_NAMES]
        return tuple(names + [f"{j}.damping" for j in JOINT_NAMES])

    def standard_regressor(self, q, qd, qdd) -> np.ndarray:
        """Y_std(q, q̇, q̈) with τ = Y_std π_std, (3, 33)."""
        Y = pin.computeJointTorqueRegressor(self.pin_model, self.data, q, qd, qdd)
        return np.hstack([Y, np.diag(qd)])

    @cached_property
    def _base(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(independent column indices, dependent indices, K) of the base-parameter map."""
        rng = np.random.default_rng(20221121)  # fixed: the base set depends on the structure only
        lo, hi = self.pin_model.lowerPositionLimit, self.pin_model.upperPositionLimit
        W = np.vstack(
            [
                self.standard_regressor(rng.uniform(lo, hi), rng.normal(0, 2, 3), rng.normal(0, 10, 3))
                for _ in range(200)
            ]
        )
        _, R, piv = scipy.linalg.qr(W, mode="economic", pivoting=True)
        diag = np.abs(np.diag(R))
        rank = int(np.sum(diag > 1e-8 * diag[0]))
        indep = np.sort(piv[:rank])
        dep = np.setdiff1d(np.arange(W.shape[1]), indep)
        # W_dep = W_indep K  →  β = π_indep + K π_dep
        K, *_ = np.linalg.lstsq(W[:, indep], W[:, dep], rcond=None)
        K[np.abs(K) < 1e-10] = 0.0
        return indep, dep, K

    @property
    def params(self) -> np.ndarray:
        """Base parameters β, shape (p_b,)."""
        indep, dep, K = self._base
        pi = self.standard_params()
        return pi[indep] + K @ pi[dep]

    @property
    def param_names(self) -> tuple[str, ...]:
        indep, dep, K = self._base
        std = self.standard_param_names()
        names = []
        for row, i in enumerate(indep):
            terms = [std[i]] + [f"{K[row, c]:+.4g}*{std[dep[c]]}" for c in range(len(dep)) if K[row, c] != 0.0]
            names.append(" ".join(terms))
        return tuple(names)

    def regressor(self, q, qd, qdd):
        """Base regressor Y_b(q, q̇, q̈), τ = Y_b β, shape (3, p_b)."""
        return self.standard_regressor(q, qd, qdd)[:, self._base[0]]

    def with_params(self, beta) -> "RigidOmniModel":
        """Model with base parameters β: least-norm change of this model's π_std.

        Raises :class:`ModelError` if the result needs a non-positive body
        mass (the parameters are then not physically realisable).
        """
        beta = np.asarray(beta, dtype=float)
        indep, dep, K = self._base
        if beta.shape != (len(indep),) or not np.all(np.isfinite(beta)):
            raise ModelError(f"the rigid model needs {len(indep)} finite base parameters, got shape {beta.shape}")
        P = np.zeros((len(indep), len(indep) + len(dep)))
        P[:, indep] = np.eye(len(indep))
        P[:, dep] = K
        pi = self.standard_params()
        pi = pi + np.linalg.pinv(P) @ (beta - P @ pi)
        model = self.pin_model.copy()
        for b in range(3):
            dyn = pi[10 * b : 10 * b + 10]
            if not dyn[0] > 1e-9:
                raise ModelError(
                    f"base parameters {beta.tolist()} need body {JOINT_NAMES[b]!r} to have mass {dyn[0]:.3g} kg "
                    "(not physically realisable)"
                )
            model.inertias[b + 1] = pin.Inertia.FromDynamicParameters(dyn)
        model.damping = pi[30:33].copy()
        return RigidOmniModel(pin_model=model)

    def scaled(self, inertial: float = 1.0, friction: float = 1.0) -> "RigidOmniModel":
        """A copy with every body's mass/inertia scaled by ``inertial`` and damping by ``friction``.

        Used to study model error (e.g. ±20 %); gravity terms scale with mass.
        """
        if not (inertial > 0 and friction >= 0 and math.isfinite(inertial) and math.isfinite(friction)):
            raise ModelError(f"scale factors must be positive and finite, got {inertial}, {friction}")
        model = self.pin_model.copy()
        for i in range(1, 4):
            model.inertias[i] = pin.Inertia.FromDynamicParameters(model.inertias[i].toDynamicParameters() * inertial)
        model.damping = np.array(model.damping) * friction
        return RigidOmniModel(pin_model=model)
