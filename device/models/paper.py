"""The paper's 3-DOF Omni model, exactly as printed in its Appendix A (docs/method.md, Appendix A).

c_i = cos q_i, s_i = sin q_i, c23 = cos(q2 + q3), s23 = sin(q2 + q3)::

    H = [[c2² π1 + c2 c23 π2 + s23² π3, 0,                 0        ],
         [0,                         π1 + 2 c3 π2 + π3,  c3 π2 + π3 ],
         [0,                         c3 π2 + π3,         π3         ]]
    g = [0, g (c2 π7 + c23 π8), g c23 π8]
    τ_f = [π4 q̇1, π5 q̇2, π6 q̇3]

C is derived from the Christoffel symbols of this H (signs restored:
docs/method.md, Appendix A).  The model is *lumped*, not a rigid body: with the
paper's Table A1 values (π2² > π1 π3) the lower 2×2 block of H is positive
definite only for cos² q3 < π1 π3 / π2² (|q3| within about 30.9°–149.1°), and
H11 can vanish.  :meth:`PaperOmniModel.H_and_inv` reports that with a flag;
the first time it happens a :class:`NotPositiveDefiniteWarning` is issued.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np

from device.errors import ModelError
from device.models.interface import GRAVITY, RobotModel
from device.models.kinematics import OmniKinematics

#: Table A1 of the paper (identified with the force sensor mounted), SI units.
TABLE_A1 = np.array(
    [0.00027632, 0.00056422, 0.00084797, 0.01706838, 0.01920879, 0.01622868, 0.00357954, 0.00551499]
)
PAPER_PARAM_NAMES = ("pi1", "pi2", "pi3", "pi4", "pi5", "pi6", "pi7", "pi8")
#: H(q) counts as positive definite if H11 and the 2×2 block's determinant (over its larger diagonal entry)
#: exceed this fraction of H's largest diagonal entry; below it the inverse's eigenvalues are floored there.
#: Shared with the compiled terms (device.models.omni_terms), whose numba cache does not see an edit here.
PD_FLOOR = 1e-3


class NotPositiveDefiniteWarning(RuntimeWarning):
    """The lumped model's H(q) is not positive definite at the queried q."""


class PaperOmniModel(RobotModel):
    """Appendix A of Gutierrez-Giles et al. (2022), parameters π1..π8.

    Parameters
    ----------
    pi : array_like, shape (8,), optional
        π1..π3 inertial (kg·m²), π4..π6 viscous friction (N·m·s/rad),
        π7, π8 gravity (kg·m).  Default: Table A1.
    kinematics : OmniKinematics, optional
    gravity : float
        m/s².
    """

    name = "paper"

    def __init__(self, pi=None, kinematics: OmniKinematics | None = None, gravity: float = GRAVITY) -> None:
        super().__init__(kinematics)
        pi = TABLE_A1 if pi is None else np.asarray(pi, dtype=float)
        if pi.shape != (8,) or not np.all(np.isfinite(pi)):
            raise ModelError(f"the paper model needs 8 finite parameters pi1..pi8, got {np.asarray(pi).tolist()}")
        self._pi = pi.copy()
        self.gravity = float(gravity)
        self._warned = False

    # ---------------------------------------------------------------- parameters
    @property
    def params(self) -> np.ndarray:
        return self._pi.copy()

    @property
    def param_names(self) -> tuple[str, ...]:
        return PAPER_PARAM_NAMES

    def with_params(self, pi) -> PaperOmniModel:
        return PaperOmniModel(pi, self.kinematics, self.gravity)

    def scaled(self, inertial: float = 1.0, friction: float = 1.0) -> PaperOmniModel:
        """A copy with the inertial and gravity terms (π1–π3, π7, π8) scaled by ``inertial``
        and the friction terms (π4–π6) by ``friction`` (model-error studies)."""
        if not (inertial > 0 and friction >= 0 and math.isfinite(inertial) and math.isfinite(friction)):
            raise ModelError(f"scale factors must be positive and finite, got {inertial}, {friction}")
        pi = self._pi.copy()
        pi[[0, 1, 2, 6, 7]] *= inertial
        pi[[3, 4, 5]] *= friction
        return self.with_params(pi)

    # ---------------------------------------------------------------- terms
    def H(self, q):
        p1, p2, p3 = self._pi[0], self._pi[1], self._pi[2]
        c2 = math.cos(q[1])
        c3 = math.cos(q[2])
        c23, s23 = math.cos(q[1] + q[2]), math.sin(q[1] + q[2])
        h11 = c2 * c2 * p1 + c2 * c23 * p2 + s23 * s23 * p3
        h22 = p1 + 2.0 * c3 * p2 + p3
        h23 = c3 * p2 + p3
        return np.array([[h11, 0.0, 0.0], [0.0, h22, h23], [0.0, h23, p3]])

    def C(self, q, qd):
        p1, p2, p3 = self._pi[0], self._pi[1], self._pi[2]
        c2, s2 = math.cos(q[1]), math.sin(q[1])
        s3 = math.sin(q[2])
        c23, s23 = math.cos(q[1] + q[2]), math.sin(q[1] + q[2])
        qd1, qd2, qd3 = qd[0], qd[1], qd[2]
        c11 = (-c2 * s2 * qd2 * p1
               - 0.5 * (c2 * s23 * (qd2 + qd3) + s2 * c23 * qd2) * p2
               + c23 * s23 * (qd2 + qd3) * p3)
        c12 = (-c2 * s2 * p1 - 0.5 * (s2 * c23 + c2 * s23) * p2 + s23 * c23 * p3) * qd1
        c13 = (-0.5 * c2 * s23 * p2 + c23 * s23 * p3) * qd1
        c22 = -s3 * qd3 * p2
        c23_ = -s3 * (qd2 + qd3) * p2
        c32 = s3 * qd2 * p2
        return np.array([[c11, c12, c13], [-c12, c22, c23_], [-c13, c32, 0.0]])

    def g(self, q):
        p7, p8 = self._pi[6], self._pi[7]
        c2, c23 = math.cos(q[1]), math.cos(q[1] + q[2])
        return np.array([0.0, self.gravity * (c2 * p7 + c23 * p8), self.gravity * c23 * p8])

    def tau_f(self, qd):
        return np.array([self._pi[3] * qd[0], self._pi[4] * qd[1], self._pi[5] * qd[2]])

    # ---------------------------------------------------------------- definiteness
    def H_and_inv(self, q):
        """H(q), an inverse, and whether H(q) is positive definite (closed form).

        H is block diagonal (H11 | 2×2 block), so definiteness is H11 > 0 and
        the block's leading minor and determinant positive.  Where that fails
        the inverse uses H11 and the block's eigenvalues floored at
        :data:`PD_FLOOR` of the largest, the flag is False and a warning is issued once.
        """
        Hq = self.H(q)
        h11, h22, h23, h33 = Hq[0, 0], Hq[1, 1], Hq[1, 2], Hq[2, 2]
        det = h22 * h33 - h23 * h23
        scale = max(abs(h11), abs(h22), abs(h33), 1e-12)
        floor = PD_FLOOR * scale
        if h11 > floor and h22 > 0.0 and det > floor * max(h22, h33):
            inv = np.array([[1.0 / h11, 0.0, 0.0], [0.0, h33 / det, -h23 / det], [0.0, -h23 / det, h22 / det]])
            return Hq, inv, True
        if not self._warned:
            self._warn_not_pd(q, h11, det, stacklevel=3)
        w, V = np.linalg.eigh(Hq[1:, 1:])
        w = np.maximum(w, floor)
        inv = np.zeros((3, 3))
        inv[0, 0] = 1.0 / max(h11, floor)
        inv[1:, 1:] = (V / w) @ V.T
        return Hq, inv, False

    def _warn_not_pd(self, q, h11: float, det: float, stacklevel: int) -> None:
        self._warned = True
        warnings.warn(
            f"paper model: H(q) is not positive definite at q = {np.round(q, 4).tolist()} rad "
            f"(H11 = {h11:.3g}, det of the 2x2 block = {det:.3g}); with Table A1 keep |q3| within "
            "about 30.9-149.1 deg. A regularised inverse is used and the estimate is flagged.",
            NotPositiveDefiniteWarning,
            stacklevel=stacklevel,
        )

    def report_not_positive_definite(self, q) -> None:
        """The warning :meth:`H_and_inv` issues (once per model), for a compiled caller."""
        if not self._warned:
            Hq = self.H(q)
            self._warn_not_pd(q, Hq[0, 0], Hq[1, 1] * Hq[2, 2] - Hq[1, 2] ** 2, stacklevel=4)

    def compiled_terms(self):
        """(omni_terms.PAPER, [π1..π8, g]): Appendix A compiled (device.models.omni_terms)."""
        from device.models import omni_terms

        return omni_terms.PAPER, omni_terms.paper_params(self._pi, self.gravity)

    def min_eig_H(self, q) -> float:
        Hq = self.H(q)
        return float(min(Hq[0, 0], np.linalg.eigvalsh(Hq[1:, 1:])[0]))

    def positive_definite_q3_range(self) -> tuple[float, float] | None:
        """|q3| interval (rad) where the 2×2 block is positive definite, None if everywhere.

        The block's determinant is π1 π3 − c3² π2², positive iff
        cos² q3 < π1 π3 / π2².
        """
        p1, p2, p3 = self._pi[0], self._pi[1], self._pi[2]
        ratio = p1 * p3 / (p2 * p2) if p2 != 0 else math.inf
        if ratio >= 1.0:
            return None
        a = math.acos(math.sqrt(ratio))
        return a, math.pi - a

    # ---------------------------------------------------------------- regressor
    def regressor(self, q, qd, qdd):
        """Closed-form Y(q, q̇, q̈), τ = Y π, shape (3, 8).

        Each column is the torque contribution of one parameter; it equals
        the base class's column-by-column construction (tested).
        """
        c2, s2 = math.cos(q[1]), math.sin(q[1])
        c3, s3 = math.cos(q[2]), math.sin(q[2])
        c23, s23 = math.cos(q[1] + q[2]), math.sin(q[1] + q[2])
        qd1, qd2, qd3 = qd
        a1, a2, a3 = qdd
        g = self.gravity
        Y = np.zeros((3, 8))
        # π1: H11 = c2², H22 = 1; C: c11 = −c2 s2 q̇2, c12 = −c2 s2 q̇1, c21 = c2 s2 q̇1
        Y[0, 0] = c2 * c2 * a1 - c2 * s2 * qd2 * qd1 - c2 * s2 * qd1 * qd2
        Y[1, 0] = a2 + c2 * s2 * qd1 * qd1
        # π2: H11 = c2 c23, H22 = 2 c3, H23 = c3
        c11 = -0.5 * (c2 * s23 * (qd2 + qd3) + s2 * c23 * qd2)
        c12 = -0.5 * (s2 * c23 + c2 * s23) * qd1
        c13 = -0.5 * c2 * s23 * qd1
        Y[0, 1] = c2 * c23 * a1 + c11 * qd1 + c12 * qd2 + c13 * qd3
        Y[1, 1] = 2.0 * c3 * a2 + c3 * a3 - c12 * qd1 - s3 * qd3 * qd2 - s3 * (qd2 + qd3) * qd3
        Y[2, 1] = c3 * a2 - c13 * qd1 + s3 * qd2 * qd2
        # π3: H11 = s23², H22 = H23 = H33 = 1
        c11 = c23 * s23 * (qd2 + qd3)
        c12 = s23 * c23 * qd1
        c13 = c23 * s23 * qd1
        Y[0, 2] = s23 * s23 * a1 + c11 * qd1 + c12 * qd2 + c13 * qd3
        Y[1, 2] = a2 + a3 - c12 * qd1
        Y[2, 2] = a2 + a3 - c13 * qd1
        # π4..π6: viscous friction
        Y[0, 3], Y[1, 4], Y[2, 5] = qd1, qd2, qd3
        # π7, π8: gravity
        Y[1, 6] = g * c2
        Y[1, 7] = g * c23
        Y[2, 7] = g * c23
        return Y


def load_params_file(path: str | Path) -> dict:
    """Read a π file written by ``palpate calibrate`` and validate it.

    Returns the parsed dictionary; raises :class:`ModelError` naming the
    problem (missing file, not JSON, wrong keys, non-finite values).
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ModelError(f"parameter file {path} does not exist") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelError(f"parameter file {path} is not valid JSON: {exc}") from None
    if not isinstance(doc, dict) or "model" not in doc or "params" not in doc:
        raise ModelError(f"parameter file {path} must be a JSON object with keys 'model' and 'params'")
    params = doc["params"]
    if not isinstance(params, dict) or not params:
        raise ModelError(f"parameter file {path}: 'params' must map parameter names to numbers")
    for key, value in params.items():
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ModelError(f"parameter file {path}: parameter {key!r} = {value!r} is not a finite number")
    return doc
