"""Kinematics of the first three joints of an Omni-type arm.

Conventions (docs/conventions.md): base frame at the centre of the base
plate, z up, x forward (towards the operator) at q1 = 0.  q1 is the waist
angle about z, q2 the shoulder angle measured from the horizontal (positive
raises the upper arm), q3 the elbow angle relative to the upper arm (negative
folds the forearm down).  With r = l1 c2 + l2 c23 (docs/method.md, kinematics)::

    p(q) = [c1 r,  s1 r,  h + l1 s2 + l2 s23]

The same function serves both dynamic models, so a rigid-body model and the
paper's lumped model agree on where the tip is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from device.errors import ConfigError, JointLimitError

#: Nominal tip resolution of the Phantom Omni / Touch (manufacturer's figure), m.
OMNI_TIP_RESOLUTION = 0.055e-3


@dataclass(frozen=True)
class OmniGeometry:
    """Link lengths of the first three joints, in metres.

    Defaults are taken from the public URDF descriptions of the device
    (shoulder to elbow 0.134 m, elbow to the tip of joint 3's link 0.1325 m,
    waist/shoulder axes 0.09 m above the base plate).
    """

    l1: float = 0.134
    l2: float = 0.1325
    h: float = 0.09

    def __post_init__(self) -> None:
        for name in ("l1", "l2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"OmniGeometry.{name} must be a positive length in metres, got {value!r}")
        if not math.isfinite(self.h):
            raise ConfigError(f"OmniGeometry.h must be finite, got {self.h!r}")


@dataclass(frozen=True)
class JointLimits:
    """Joint position limits, rad, shape (3,) each.

    The defaults bound the Omni's mechanical range in this document's joint
    convention and keep the elbow away from the stretched (q3 = 0) singularity.
    """

    lower: tuple[float, float, float] = (-1.0, -0.35, -2.6)
    upper: tuple[float, float, float] = (1.0, 1.6, -0.35)

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.lower, float), np.asarray(self.upper, float)
        if lo.shape != (3,) or hi.shape != (3,):
            raise ConfigError("JointLimits.lower and .upper must each hold 3 values (rad)")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise ConfigError(f"JointLimits need finite lower < upper per joint, got {self.lower} / {self.upper}")

    def check(self, q: np.ndarray, *, margin: float = 0.0, what: str = "q") -> None:
        """Raise :class:`JointLimitError` naming the joint if q is outside the limits."""
        q = as_joint_vector(q, what)
        for i in range(3):
            if not (self.lower[i] - margin <= q[i] <= self.upper[i] + margin):
                raise JointLimitError(
                    f"{what}[{i}] = {q[i]:.4f} rad is outside joint {i + 1}'s limits "
                    f"[{self.lower[i]:.3f}, {self.upper[i]:.3f}] rad"
                )

    def clip(self, q: np.ndarray) -> np.ndarray:
        return np.clip(q, self.lower, self.upper)


def as_joint_vector(value, what: str = "q") -> np.ndarray:
    """Return ``value`` as a finite float array of shape (3,), or raise naming ``what``."""
    arr = np.asarray(value, dtype=float)
    if arr.shape != (3,):
        raise JointLimitError(f"{what} must have shape (3,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = [i for i in range(3) if not math.isfinite(arr[i])]
        raise JointLimitError(f"{what} has non-finite entries at joints {[b + 1 for b in bad]}: {arr.tolist()}")
    return arr


@dataclass(frozen=True)
class OmniKinematics:
    """Forward kinematics and Jacobian of the 3-joint Omni arm.

    Parameters
    ----------
    geometry : OmniGeometry
        Link lengths, m.
    limits : JointLimits
        Joint position limits, rad.
    """

    geometry: OmniGeometry = field(default_factory=OmniGeometry)
    limits: JointLimits = field(default_factory=JointLimits)

    def fk(self, q: np.ndarray) -> np.ndarray:
        """Tip position p(q) in the base frame, m, shape (3,)."""
        return np.array(self.fk_floats(q))

    def fk_floats(self, q) -> tuple[float, float, float]:
        """:meth:`fk` as a 3-tuple of floats (for the control loop); ``q``: three angles, rad."""
        q1, q2, q3 = q.tolist() if isinstance(q, np.ndarray) else q
        l1, l2 = self.geometry.l1, self.geometry.l2
        r = l1 * math.cos(q2) + l2 * math.cos(q2 + q3)      # horizontal reach
        z = l1 * math.sin(q2) + l2 * math.sin(q2 + q3)      # height above the shoulder
        return (math.cos(q1) * r, math.sin(q1) * r, self.geometry.h + z)

    def J(self, q: np.ndarray) -> np.ndarray:
        """Geometric (linear-velocity) Jacobian ∂p/∂q, m/rad, shape (3, 3)."""
        return self.fk_and_J(q)[1]

    def fk_and_J(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """p(q) and J(q) computed together (they share every trigonometric term)."""
        p, J = self.fk_and_J_floats(q)
        return np.array(p), np.array(J)

    def fk_and_J_floats(self, q) -> tuple[tuple[float, float, float], tuple[tuple[float, ...], ...]]:
        """:meth:`fk_and_J` as plain floats: p as a 3-tuple, J as three row tuples.

        For the control loop, where a 3-vector is cheaper as floats than as
        a numpy array; ``q`` is any sequence of three angles, rad.
        """
        q1, q2, q3 = q.tolist() if isinstance(q, np.ndarray) else q
        g = self.geometry
        l1, l2 = g.l1, g.l2
        c1, s1 = math.cos(q1), math.sin(q1)
        c2, s2 = math.cos(q2), math.sin(q2)
        c23, s23 = math.cos(q2 + q3), math.sin(q2 + q3)
        r = l1 * c2 + l2 * c23                 # horizontal reach
        z = l1 * s2 + l2 * s23                 # height above the shoulder
        dr2 = -z                               # ∂r/∂q2 = −l1 s2 − l2 s23
        dr3 = -l2 * s23                        # ∂r/∂q3
        p = (c1 * r, s1 * r, g.h + z)
        J = (
            (-s1 * r, c1 * dr2, c1 * dr3),
            (c1 * r, s1 * dr2, s1 * dr3),
            (0.0, r, l2 * c23),                # ∂z/∂q2 = l1 c2 + l2 c23 = r, ∂z/∂q3 = l2 c23
        )
        return p, J

    def det_J(self, q: np.ndarray) -> float:
        """det J(q) = −l1 l2 r s3 (zero at the stretched elbow or with the tip on the waist axis)."""
        l1, l2 = self.geometry.l1, self.geometry.l2
        r = l1 * math.cos(q[1]) + l2 * math.cos(q[1] + q[2])
        return -l1 * l2 * r * math.sin(q[2])

    def conditioning(self, q: np.ndarray) -> float:
        """Dimensionless distance from singularity, |det J| / (l1 l2 (l1 + l2)) ∈ [0, 1]."""
        l1, l2 = self.geometry.l1, self.geometry.l2
        return abs(self.det_J(q)) / (l1 * l2 * (l1 + l2))

    def ik(self, p: np.ndarray, *, elbow: str = "down") -> np.ndarray:
        """Closed-form inverse kinematics for a tip position p, m → q, rad.

        ``elbow="down"`` gives q3 < 0 (forearm folded down, the working posture).
        Raises :class:`JointLimitError` when p is out of reach.
        """
        p = np.asarray(p, dtype=float)
        l1, l2, h = self.geometry.l1, self.geometry.l2, self.geometry.h
        q1 = math.atan2(p[1], p[0])
        r = math.hypot(p[0], p[1])
        z = p[2] - h
        d2 = r * r + z * z
        c3 = (d2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
        if not -1.0 <= c3 <= 1.0:
            raise JointLimitError(f"tip position {p.tolist()} m is out of reach (|p - shoulder| = {math.sqrt(d2):.4f} m)")
        s3 = -math.sqrt(1.0 - c3 * c3) if elbow == "down" else math.sqrt(1.0 - c3 * c3)
        q3 = math.atan2(s3, c3)
        q2 = math.atan2(z, r) - math.atan2(l2 * s3, l1 + l2 * c3)
        return np.array([q1, q2, q3])

    def default_resolution(self) -> np.ndarray:
        """Joint encoder resolution that gives the Omni's nominal 0.055 mm at the tip, rad, (3,).

        Joints 1 and 2 move the tip on a radius of about l1 + l2 at full
        reach, joint 3 on l2; one count moves the tip by 0.055 mm there.
        """
        l1, l2 = self.geometry.l1, self.geometry.l2
        return np.array([OMNI_TIP_RESOLUTION / (l1 + l2), OMNI_TIP_RESOLUTION / (l1 + l2), OMNI_TIP_RESOLUTION / l2])
