"""Cartesian tracking: the one PD + gravity law, and the force clamps every control law shares.

The law (the slave's TELEOP, RESYNC and SAFE_HOLD, the palpation routine's
approach and retract, the simulation demo, the observer trials' reference
controller)::

    F = clamp(K (p_d − p) + D (v_d − v̂))          commanded tip force, N
    τ = g(q) + Jᵀ(q) F                               joint torque, N·m

with p = p(q) the tip position, J(q) its Jacobian, v̂ an estimate of the tip
velocity (the observer's, or J q̂̇ from a differentiator) and v_d the
setpoint's velocity (0 unless given).  ``clamp`` acts on the command only
and does not depend on the estimate's quality or the network:

* along a unit normal n (into the tissue), nᵀF is clipped to ±``normal_limit``
  (the palpation limit, 1.5 N by default),
* then ‖F‖ is clipped to ``absolute_limit`` (the Omni's 3.3 N);

either clamp can be switched off (``None``) where a caller differs on
purpose (the demo and the trials' reference controller apply the law
unclamped, as they always did).

The arithmetic is on three floats, not numpy arrays: the slave runs this
every millisecond and a (3,)-array expression costs several microseconds
of Python overhead per operation (docs/performance.md).
"""

from __future__ import annotations

import math

import numpy as np

from device.backends.base import OMNI_FORCE_LIMIT
from device.errors import ConfigError
from device.models.interface import RobotModel

#: "no normal" for the clamp: nᵀF = 0, so only the norm is clipped
_NO_NORMAL = (0.0, 0.0, 0.0)


def clamp_force(f: np.ndarray, n: np.ndarray, normal_limit: float, absolute_limit: float) -> np.ndarray:
    """Clip the normal component to ±normal_limit and the norm to absolute_limit (N); f, n: (3,)."""
    f, _ = clamp_force_floats(np.asarray(f, dtype=float).tolist(), np.asarray(n, dtype=float).tolist(),
                              normal_limit, absolute_limit)
    return np.array(f)


def clamp_force_floats(f, n, normal_limit: float, absolute_limit: float) -> tuple[tuple[float, float, float], bool]:
    """:func:`clamp_force` on three floats (the control loops' form): (clamped f, whether it changed)."""
    f0, f1, f2 = f
    n0, n1, n2 = n
    fn = n0 * f0 + n1 * f1 + n2 * f2                       # normal component nᵀf
    clamped = False
    if abs(fn) > normal_limit:
        d = math.copysign(normal_limit, fn) - fn           # f ← f + n (±limit − nᵀf)
        f0, f1, f2 = f0 + n0 * d, f1 + n1 * d, f2 + n2 * d
        clamped = True
    norm = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
    if norm > absolute_limit:
        s = absolute_limit / norm                          # f ← f · limit / ‖f‖
        f0, f1, f2 = f0 * s, f1 * s, f2 * s
        clamped = True
    return (f0, f1, f2), clamped


def jacobian_transpose_torque(J, f, g=None) -> np.ndarray:
    """τ = Jᵀ f (+ g), N·m, (3,).

    ``J``: three row sequences (as :meth:`device.models.kinematics.OmniKinematics.fk_and_J_floats`
    returns), m/rad; ``f``: three floats, N; ``g``: gravity torque, three floats or None.
    """
    (j00, j01, j02), (j10, j11, j12), (j20, j21, j22) = J
    f0, f1, f2 = f
    g0, g1, g2 = (0.0, 0.0, 0.0) if g is None else g
    return np.array([g0 + j00 * f0 + j10 * f1 + j20 * f2,
                     g1 + j01 * f0 + j11 * f1 + j21 * f2,
                     g2 + j02 * f0 + j12 * f1 + j22 * f2])


def cartesian_pd(p, J, g, v_hat, p_desired, stiffness: float, damping: float, v_desired=None, *,
                 normal=_NO_NORMAL, normal_limit: float = math.inf,
                 absolute_limit: float | None = OMNI_FORCE_LIMIT) -> tuple[np.ndarray, tuple[float, float, float], bool]:
    """τ = g + Jᵀ clamp(K (p_d − p) + D (v_d − v̂)) at a known p, J, g (module docstring).

    Parameters
    ----------
    p : three floats, m — the tip position p(q)
    J : three row sequences, m/rad — J(q)
    g : three floats or None, N·m — g(q) (None: no gravity compensation)
    v_hat : (3,) array or three floats, m/s — v̂
    p_desired : (3,) array or three floats, m — p_d
    stiffness, damping : K in N/m, D in N·s/m
    v_desired : (3,) array or three floats, m/s, optional — v_d (default 0)
    normal : three floats — unit n for the normal clamp (default none)
    normal_limit : N — bound on |nᵀF|
    absolute_limit : N or None — bound on ‖F‖ (None: no clamp at all)

    Returns
    -------
    (τ (3,) N·m, F three floats N after clamping, whether a clamp acted)
    """
    ndarray = np.ndarray                          # (isinstance inline, not a helper: one call less per cycle)
    d0, d1, d2 = p_desired.tolist() if isinstance(p_desired, ndarray) else p_desired
    v0, v1, v2 = v_hat.tolist() if isinstance(v_hat, ndarray) else v_hat
    K, D = stiffness, damping
    if v_desired is None:
        f = (K * (d0 - p[0]) - D * v0, K * (d1 - p[1]) - D * v1, K * (d2 - p[2]) - D * v2)      # K (p_d − p) − D v̂
    else:
        w0, w1, w2 = v_desired.tolist() if isinstance(v_desired, ndarray) else v_desired
        f = (K * (d0 - p[0]) + D * (w0 - v0), K * (d1 - p[1]) + D * (w1 - v1), K * (d2 - p[2]) + D * (w2 - v2))
    clamped = False
    if absolute_limit is not None:
        f, clamped = clamp_force_floats(f, normal, normal_limit, absolute_limit)
    return jacobian_transpose_torque(J, f, g), f, clamped     # g + Jᵀ F


class CartesianPD:
    """The tracking law on a robot model: τ = g(q) + Jᵀ(q) clamp(K (p_d − p) + D (v_d − v̂)).

    Parameters
    ----------
    model : RobotModel
        For p(q), J(q) (``kinematics.fk_and_J_floats``) and g(q).
    stiffness, damping : float
        K, N/m and D, N·s/m (≥ 0).
    absolute_limit : float or None
        Bound on ‖F‖, N, in (0, 3.3]; None applies the law unclamped.
    normal : array_like (3,), optional
        Tissue normal for the normal clamp (normalised here).
    normal_limit : float, optional
        Bound on |nᵀF|, N (with ``normal``).
    gravity : bool
        Add g(q) (default).
    compiled : bool
        Run the law compiled (:mod:`teleop.control.law_kernels`) when the model has compiled terms
        (default); False, or a model without them: :meth:`step_python`, the reference.
    """

    def __init__(self, model: RobotModel, stiffness: float = 200.0, damping: float = 3.0,
                 absolute_limit: float | None = OMNI_FORCE_LIMIT, *, normal=None, normal_limit: float | None = None,
                 gravity: bool = True, compiled: bool = True):
        if not (stiffness >= 0 and damping >= 0):
            raise ConfigError(f"CartesianPD needs stiffness ≥ 0 and damping ≥ 0, got {stiffness!r}, {damping!r}")
        if absolute_limit is not None and not 0 < absolute_limit <= OMNI_FORCE_LIMIT:
            raise ConfigError(f"CartesianPD needs 0 < absolute_limit ≤ {OMNI_FORCE_LIMIT} N, got {absolute_limit!r}")
        if (normal is None) != (normal_limit is None):
            raise ConfigError("CartesianPD: give both normal and normal_limit, or neither")
        self.model = model
        self.k, self.d = float(stiffness), float(damping)
        self.limit = None if absolute_limit is None else float(absolute_limit)
        if normal is None:
            self._n, self.normal_limit = _NO_NORMAL, math.inf
        else:
            n = np.asarray(normal, dtype=float)
            norm = float(np.linalg.norm(n)) if n.shape == (3,) else 0.0
            if not (math.isfinite(norm) and norm > 1e-9):
                raise ConfigError(f"CartesianPD: the normal must be a non-zero 3-vector, got {normal!r}")
            if not normal_limit > 0:
                raise ConfigError(f"CartesianPD: normal_limit must be > 0 N, got {normal_limit!r}")
            self._n, self.normal_limit = tuple((n / norm).tolist()), float(normal_limit)
        self.gravity = bool(gravity)
        # the compiled law (teleop.control.law_kernels) when the model has compiled terms; None: Python only
        self._cfg = None
        if compiled:
            from teleop.control import law_kernels

            self._cfg = law_kernels.make_config(model, self.k, self.d, self._n, self.normal_limit, self.limit,
                                                    self.gravity)
            self._kernel = law_kernels.pd_torque
            self._out = np.zeros(6)

    @property
    def compiled(self) -> bool:
        """The law runs compiled (:mod:`teleop.control.law_kernels`)."""
        return self._cfg is not None

    def step(self, q, v_hat, p_desired, v_desired=None) -> tuple[np.ndarray, tuple[float, float, float], bool]:
        """(τ N·m (3,), F N three floats, whether a clamp acted) — the control loops' form."""
        cfg = self._cfg
        if cfg is not None:
            ndarray = np.ndarray
            q0, q1, q2 = q.tolist() if isinstance(q, ndarray) else q
            v0, v1, v2 = v_hat.tolist() if isinstance(v_hat, ndarray) else v_hat
            d0, d1, d2 = p_desired.tolist() if isinstance(p_desired, ndarray) else p_desired
            w0 = w1 = w2 = 0.0
            if v_desired is not None:
                w0, w1, w2 = v_desired.tolist() if isinstance(v_desired, ndarray) else v_desired
            out = self._out
            clamped = self._kernel(cfg, q0, q1, q2, v0, v1, v2, d0, d1, d2, w0, w1, w2, out)
            r = out.tolist()
            return np.array(r[:3]), (r[3], r[4], r[5]), clamped
        return self.step_python(q, v_hat, p_desired, v_desired)

    def step_python(self, q, v_hat, p_desired, v_desired=None) -> tuple[np.ndarray, tuple[float, float, float], bool]:
        """:meth:`step` in Python (:func:`cartesian_pd` on the model's own p, J, g): the compiled law's reference."""
        model = self.model
        p, J = model.kinematics.fk_and_J_floats(q)
        g = model.g(q).tolist() if self.gravity else None
        return cartesian_pd(p, J, g, v_hat, p_desired, self.k, self.d, v_desired,
                            normal=self._n, normal_limit=self.normal_limit, absolute_limit=self.limit)

    def torque(self, q, v_hat, p_desired, v_desired=None) -> tuple[np.ndarray, np.ndarray]:
        """(τ, F): joint torque N·m and the commanded tip force N after clamping, both (3,).

        ``p_desired``, ``v_desired`` (optional): three floats or (3,) arrays, m and m/s.
        """
        tau, f, _ = self.step(q, v_hat, p_desired, v_desired)
        return tau, np.array(f)
