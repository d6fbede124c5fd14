"""The dynamic-model interface used by every observer and controller.

A model describes the arm's joint-space dynamics (eq 1, docs/method.md, eq 1–2)::

    H(q) q̈ + C(q, q̇) q̇ + τ_f(q̇) + g(q) = τ − τ_e,      τ_e = Jᵀ(q) F_e

and its kinematics (p = fk(q), v = J(q) q̇).  Two implementations exist:
:class:`device.models.paper.PaperOmniModel` (Appendix A of the paper, lumped)
and :class:`device.models.rigid.RigidOmniModel` (Pinocchio on a shipped URDF).

Both are linear in a parameter vector π, ``τ = Y(q, q̇, q̈) π``, which is what
``palpate calibrate`` identifies.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from device.models.kinematics import OmniKinematics

GRAVITY = 9.81  # m/s², along −z of the base frame


class RobotModel(ABC):
    """Joint-space dynamics and kinematics of a 3-DOF arm.

    All vectors are float arrays of shape (3,): q in rad, q̇ in rad/s, q̈ in
    rad/s², τ in N·m.  Matrices are (3, 3).  Subclasses implement the
    abstract terms; the shared algebra (forward/inverse dynamics, the
    regressor by linearity) lives here.
    """

    #: short name used by configuration files and the CLI ("paper", "rigid")
    name: str = ""
    #: which parameter set π the model carries ("urdf", "table-a1", "sim" or a file; set by device.models.by_name)
    param_set: str = "default"

    def __init__(self, kinematics: OmniKinematics | None = None) -> None:
        self.kinematics = kinematics or OmniKinematics()

    # ---------------------------------------------------------------- parameters
    @property
    @abstractmethod
    def params(self) -> np.ndarray:
        """The parameter vector π of the regressor form, shape (p,)."""

    @property
    @abstractmethod
    def param_names(self) -> tuple[str, ...]:
        """Names of the entries of π."""

    @abstractmethod
    def with_params(self, pi: np.ndarray) -> "RobotModel":
        """A copy of this model with parameter vector π (shape (p,))."""

    # ---------------------------------------------------------------- dynamics
    @abstractmethod
    def H(self, q: np.ndarray) -> np.ndarray:
        """Inertia matrix H(q), kg·m², (3, 3)."""

    @abstractmethod
    def C(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Coriolis/centrifugal matrix C(q, q̇) from the Christoffel symbols of H, (3, 3)."""

    @abstractmethod
    def g(self, q: np.ndarray) -> np.ndarray:
        """Gravity torque g(q), N·m, (3,)."""

    @abstractmethod
    def tau_f(self, qd: np.ndarray) -> np.ndarray:
        """Friction torque τ_f(q̇), N·m, (3,)."""

    def nle(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Non-linear effects C(q, q̇) q̇ + g(q), N·m, (3,)."""
        return self.C(q, qd) @ qd + self.g(q)

    def H_inv(self, q: np.ndarray) -> np.ndarray:
        """H(q)⁻¹, (3, 3)."""
        return np.linalg.inv(self.H(q))

    def H_and_inv(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """H(q), a usable inverse, and whether H(q) is positive definite.

        Where H is not positive definite (possible for the paper's lumped
        model, never for a rigid body) the inverse is that of H with its
        eigenvalues raised to a floor of 1e-3 of the largest one, and the
        flag is False: callers must report it, not use the result silently.
        """
        Hq = self.H(q)
        w, V = np.linalg.eigh(Hq)
        floor = 1e-3 * max(abs(w[-1]), 1e-12)
        if w[0] > floor:
            return Hq, np.linalg.inv(Hq), True
        w = np.maximum(w, floor)
        return Hq, (V / w) @ V.T, False

    def compiled_terms(self) -> tuple[int, np.ndarray] | None:
        """(kind, parameter vector) for the compiled kernels of :mod:`device.models.omni_terms`, or None.

        None (the default) means no compiled form: observers use this model's
        Python methods (the reference path).  The vector is built from the
        model's current parameters when asked; a model changed afterwards
        needs a new observer.
        """
        return None

    def report_not_positive_definite(self, q: np.ndarray) -> None:
        """Called by a compiled observer when its kernel found H(q) not positive definite.

        The Python :meth:`H_and_inv` does its own reporting; a model that warns
        there (the paper model) does the same here.  Default: nothing.
        """

    def min_eig_H(self, q: np.ndarray) -> float:
        """Smallest eigenvalue of H(q); ≤ 0 means H is not positive definite there."""
        return float(np.linalg.eigvalsh(self.H(q))[0])

    def is_H_positive_definite(self, q: np.ndarray) -> bool:
        return self.min_eig_H(q) > 0.0

    # ---------------------------------------------------------------- kinematics
    def fk(self, q: np.ndarray) -> np.ndarray:
        """Tip position, m, (3,)."""
        return self.kinematics.fk(q)

    def J(self, q: np.ndarray) -> np.ndarray:
        """Tip linear-velocity Jacobian, m/rad, (3, 3)."""
        return self.kinematics.J(q)

    # ---------------------------------------------------------------- algebra
    def forward_dynamics(
        self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray, tau_e: np.ndarray | None = None
    ) -> np.ndarray:
        """q̈ = H⁻¹ (τ − τ_e − C q̇ − τ_f − g), rad/s² (eq 1 solved for q̈)."""
        rhs = tau - self.nle(q, qd) - self.tau_f(qd)
        if tau_e is not None:
            rhs = rhs - tau_e
        return np.linalg.solve(self.H(q), rhs)

    def inverse_dynamics(
        self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, tau_e: np.ndarray | None = None
    ) -> np.ndarray:
        """τ = H q̈ + C q̇ + τ_f + g + τ_e, N·m (eq 1 solved for τ)."""
        tau = self.H(q) @ qdd + self.nle(q, qd) + self.tau_f(qd)
        if tau_e is not None:
            tau = tau + tau_e
        return tau

    def regressor(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Y(q, q̇, q̈) with τ = Y π, shape (3, p).

        Computed column by column from the inverse dynamics with unit
        parameter vectors: the dynamics are linear in π, so column k is the
        torque of a model whose only non-zero parameter is π_k = 1.
        Subclasses may override with a closed form.
        """
        p = len(self.params)
        Y = np.empty((3, p))
        for k in range(p):
            e = np.zeros(p)
            e[k] = 1.0
            Y[:, k] = self.with_params(e).inverse_dynamics(q, qd, qdd)
        return Y

    def kinetic_energy(self, q: np.ndarray, qd: np.ndarray) -> float:
        """½ q̇ᵀ H(q) q̇, J."""
        return 0.5 * float(qd @ self.H(q) @ qd)


def christoffel_C(H_fun, q: np.ndarray, qd: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """C(q, q̇) from the Christoffel symbols of H, by central differences.

    c_kj = Σ_i ½ (∂h_kj/∂q_i + ∂h_ki/∂q_j − ∂h_ij/∂q_k) q̇_i.  Used by the
    tests to check every model's closed-form C; too slow for a control loop.
    """
    n = len(q)
    dH = np.empty((n, n, n))  # dH[i] = ∂H/∂q_i
    for i in range(n):
        dq = np.zeros(n)
        dq[i] = eps
        dH[i] = (H_fun(q + dq) - H_fun(q - dq)) / (2.0 * eps)
    Cm = np.zeros((n, n))
    for k in range(n):
        for j in range(n):
            Cm[k, j] = sum(0.5 * (dH[i][k, j] + dH[j][k, i] - dH[k][i, j]) * qd[i] for i in range(n))
    return Cm

