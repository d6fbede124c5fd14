"""Compiled (numba) model terms of the three-joint Omni: H(q), H⁻¹, C(q, q̇) q̇, g(q), τ_f, p(q), J(q).

The control loop's observer needs, every period, the inertia matrix and its
inverse, the non-linear effects C q̇ + g and the friction (docs/method.md,
eq 1–2 and eq 8–11), then p(q) and J(q) for the Cartesian maps (eq 13–14).
Pinocchio and the paper model's numpy code compute them in tens of µs of
Python calls; these kernels compute the same numbers in well under a µs and
are what :mod:`estimation.observers.fto_kernel` fuses into one call.

The references stay: :class:`device.models.rigid.RigidOmniModel` (Pinocchio,
the URDF path and the calibrator) and :class:`device.models.paper.PaperOmniModel`
(numpy); tests/test_models.py checks these kernels against them to 1e-12 on
seeded random states.

Rigid model (``RIGID``): not a hand expansion for one URDF but the recursive
Newton–Euler algorithm of a serial chain of three revolute joints, written
for three joints and compiled, parameterised by what Pinocchio built from the
URDF (or from calibrated parameters): each joint's fixed placement in its
parent (rotation R₀, translation p₀), its axis a, and its body's mass m,
centre of mass c and rotational inertia I_c about c (body frame).  With
ᵖR_i = R₀ Rot(a, q_i) (child to parent) and Featherstone's spatial algebra
in body coordinates::

    ω_i = R_iᵀ ω_p + a q̇_i                      v_i = R_iᵀ (v_p + ω_p × p₀)
    ω̇_i = R_iᵀ ω̇_p + a q̈_i + ω_i × a q̇_i        a_i = R_iᵀ (a_p + ω̇_p × p₀) + v_i × a q̇_i
    f_i = I_i (ω̇_i, a_i) + (ω_i, v_i) ×* I_i (ω_i, v_i),   τ_i = aᵀ n_i,   f_p += ᵖX_i* f_i

with the base acceleration −g_vec (gravity).  τ = RNEA(q, q̇, q̈): C q̇ + g =
RNEA(q, q̇, 0), g = RNEA(q, 0, 0), column j of H = RNEA(q, 0, e_j) without
gravity (upper triangle kept, mirrored: H is exactly symmetric, as
Pinocchio's CRBA).  τ_f = D q̇ with the URDF's joint damping.

Paper model (``PAPER``): Appendix A's closed form, as :mod:`device.models.paper`.

Parameter vectors (float64, built once per model by :func:`rigid_params` /
:func:`paper_params`; the layout is private to this module and the kernel):

* rigid, 30 per joint j at offset 30 j: R₀ (9, row-major), p₀ (3), a (3),
  m (1), c (3), I_c (9, row-major), damping (1), spare (1); then the gravity
  vector (3) at 90.
* paper: π1..π8 then g (m/s²).

Compilation: ``@njit(cache=True, fastmath=False, error_model="numpy")``; the first call in a fresh
cache compiles (docs/observers.md gives the cost), later processes load the
cache.  Vectors are tuples of floats inside the kernels (no heap allocation).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# numba freezes a global's value into the compiled (and cached) kernel and its cache follows only this file:
# after changing PD_FLOOR in device/models/paper.py, touch this file (and estimation/observers/fto_kernel.py)
from device.models.paper import PD_FLOOR

RIGID = 0
PAPER = 1
RIGID_PARAM_SIZE = 93
PAPER_PARAM_SIZE = 9
_JOINT_STRIDE = 30


# ---------------------------------------------------------------- parameter vectors (Python)
def rigid_params(pin_model) -> np.ndarray | None:
    """The rigid kernels' parameter vector from a Pinocchio model, or None if they cannot represent it.

    Representable: three revolute joints (any fixed axis) in a serial chain
    0 → 1 → 2 → 3, no armature.  Anything else keeps Pinocchio (the caller
    falls back to the reference path).
    """
    import pinocchio as pin

    m = pin_model
    if m.nq != 3 or m.nv != 3 or list(m.parents)[1:4] != [0, 1, 2]:
        return None
    if np.any(np.asarray(m.armature, float) != 0.0):
        return None
    data = m.createData()
    pin.forwardKinematics(m, data, np.zeros(3))
    P = np.zeros(RIGID_PARAM_SIZE)
    damping = np.asarray(m.damping, dtype=float)
    for j in range(3):
        i = j + 1
        if not m.joints[i].shortname().startswith(("JointModelR", "JointModelRevolute")) or m.joints[i].nq != 1:
            return None
        S = np.asarray(data.joints[i].S, dtype=float).ravel()     # motion subspace (linear, angular)
        if S.shape != (6,) or np.any(S[:3] != 0.0):
            return None
        axis = S[3:]
        if abs(float(np.linalg.norm(axis)) - 1.0) > 1e-12:
            return None
        place = m.jointPlacements[i]
        inertia = m.inertias[i]
        o = _JOINT_STRIDE * j
        P[o:o + 9] = np.asarray(place.rotation, float).ravel()
        P[o + 9:o + 12] = np.asarray(place.translation, float)
        P[o + 12:o + 15] = axis
        P[o + 15] = float(inertia.mass)
        P[o + 16:o + 19] = np.asarray(inertia.lever, float)
        P[o + 19:o + 28] = np.asarray(inertia.inertia, float).ravel()
        P[o + 28] = damping[j]
    P[90:93] = np.asarray(m.gravity.linear, float)
    return P if np.all(np.isfinite(P)) else None


def paper_params(pi, gravity: float) -> np.ndarray:
    """The paper kernels' parameter vector: π1..π8 and g (m/s²), shape (9,)."""
    return np.concatenate([np.asarray(pi, dtype=float), [float(gravity)]])


# ---------------------------------------------------------------- small tuple algebra
@njit(cache=True, fastmath=False, error_model="numpy")
def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@njit(cache=True, fastmath=False, error_model="numpy")
def _add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@njit(cache=True, fastmath=False, error_model="numpy")
def _scale(s, a):
    return (s * a[0], s * a[1], s * a[2])


@njit(cache=True, fastmath=False, error_model="numpy")
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True, fastmath=False, error_model="numpy")
def _mv(R, x):
    """R x, R a row-major 9-tuple."""
    return (R[0] * x[0] + R[1] * x[1] + R[2] * x[2],
            R[3] * x[0] + R[4] * x[1] + R[5] * x[2],
            R[6] * x[0] + R[7] * x[1] + R[8] * x[2])


@njit(cache=True, fastmath=False, error_model="numpy")
def _mtv(R, x):
    """Rᵀ x."""
    return (R[0] * x[0] + R[3] * x[1] + R[6] * x[2],
            R[1] * x[0] + R[4] * x[1] + R[7] * x[2],
            R[2] * x[0] + R[5] * x[1] + R[8] * x[2])


@njit(cache=True, fastmath=False, error_model="numpy")
def _mm(A, B):
    return (A[0] * B[0] + A[1] * B[3] + A[2] * B[6], A[0] * B[1] + A[1] * B[4] + A[2] * B[7],
            A[0] * B[2] + A[1] * B[5] + A[2] * B[8],
            A[3] * B[0] + A[4] * B[3] + A[5] * B[6], A[3] * B[1] + A[4] * B[4] + A[5] * B[7],
            A[3] * B[2] + A[4] * B[5] + A[5] * B[8],
            A[6] * B[0] + A[7] * B[3] + A[8] * B[6], A[6] * B[1] + A[7] * B[4] + A[8] * B[7],
            A[6] * B[2] + A[7] * B[5] + A[8] * B[8])


@njit(cache=True, fastmath=False, error_model="numpy")
def _vec(P, o):
    return (P[o], P[o + 1], P[o + 2])


@njit(cache=True, fastmath=False, error_model="numpy")
def _mat(P, o):
    return (P[o], P[o + 1], P[o + 2], P[o + 3], P[o + 4], P[o + 5], P[o + 6], P[o + 7], P[o + 8])


# ---------------------------------------------------------------- rigid chain (RNEA)
@njit(cache=True, fastmath=False, error_model="numpy")
def _joint_rotation(P, j, qj):
    """ᵖR_j = R₀ Rot(a, q_j) (Rodrigues: I + s [a]× + (1 − c) [a]×²)."""
    o = _JOINT_STRIDE * j
    x, y, z = P[o + 12], P[o + 13], P[o + 14]
    c, s = math.cos(qj), math.sin(qj)
    t = 1.0 - c
    rot = (c + t * x * x, t * x * y - s * z, t * x * z + s * y,
           t * x * y + s * z, c + t * y * y, t * y * z - s * x,
           t * x * z - s * y, t * y * z + s * x, c + t * z * z)
    return _mm(_mat(P, o), rot)


@njit(cache=True, fastmath=False, error_model="numpy")
def _forward(P, j, R, qdj, qddj, w_p, v_p, dw_p, a_p):
    """Velocity and spatial acceleration of body j from its parent's (module docstring)."""
    o = _JOINT_STRIDE * j
    p0 = _vec(P, o + 9)
    ax = _vec(P, o + 12)
    s = _scale(qdj, ax)                                        # S q̇
    w = _add(_mtv(R, w_p), s)                                  # ω_i = Rᵀ ω_p + a q̇
    v = _mtv(R, _add(v_p, _cross(w_p, p0)))                    # v_i = Rᵀ (v_p + ω_p × p₀)
    dw = _add(_add(_mtv(R, dw_p), _scale(qddj, ax)), _cross(w, s))       # ω̇_i
    a = _add(_mtv(R, _add(a_p, _cross(dw_p, p0))), _cross(v, s))         # a_i (spatial, linear part)
    return w, v, dw, a


@njit(cache=True, fastmath=False, error_model="numpy")
def _body_force(P, j, w, v, dw, a):
    """f_i = I_i a_i + v_i ×* I_i v_i about the body origin: (moment n, force f)."""
    o = _JOINT_STRIDE * j
    m = P[o + 15]
    c = _vec(P, o + 16)
    Ic = _mat(P, o + 19)
    L = _scale(m, _add(v, _cross(w, c)))                       # linear momentum m (v + ω × c)
    K = _add(_mv(Ic, w), _cross(c, L))                         # angular momentum about the origin
    F = _scale(m, _add(a, _cross(dw, c)))                      # m (a + ω̇ × c)
    N = _add(_mv(Ic, dw), _cross(c, F))
    n = _add(_add(N, _cross(w, K)), _cross(v, L))              # (ω, v) ×* (K, L)
    f = _add(F, _cross(w, L))
    return n, f


@njit(cache=True, fastmath=False, error_model="numpy")
def _rnea(P, R1, R2, R3, qd0, qd1, qd2, qdd0, qdd1, qdd2, gravity):
    """τ = RNEA(q, q̇, q̈) (rotations precomputed), with or without gravity; a 3-tuple, N·m."""
    zero = (0.0, 0.0, 0.0)
    base_a = _scale(-1.0, _vec(P, 90)) if gravity else zero   # base acceleration −g_vec
    w1, v1, dw1, a1 = _forward(P, 0, R1, qd0, qdd0, zero, zero, zero, base_a)
    w2, v2, dw2, a2 = _forward(P, 1, R2, qd1, qdd1, w1, v1, dw1, a1)
    w3, v3, dw3, a3 = _forward(P, 2, R3, qd2, qdd2, w2, v2, dw2, a2)
    n3, f3 = _body_force(P, 2, w3, v3, dw3, a3)
    n2, f2 = _body_force(P, 1, w2, v2, dw2, a2)
    n1, _f1 = _body_force(P, 0, w1, v1, dw1, a1)     # the base reaction force is not needed
    t3 = _dot(_vec(P, 2 * _JOINT_STRIDE + 12), n3)
    g3 = _mv(R3, f3)                                           # child force in the parent frame
    f2 = _add(f2, g3)
    n2 = _add(n2, _add(_mv(R3, n3), _cross(_vec(P, 2 * _JOINT_STRIDE + 9), g3)))
    t2 = _dot(_vec(P, _JOINT_STRIDE + 12), n2)
    g2 = _mv(R2, f2)
    n1 = _add(n1, _add(_mv(R2, n2), _cross(_vec(P, _JOINT_STRIDE + 9), g2)))
    t1 = _dot(_vec(P, 12), n1)
    return (t1, t2, t3)


@njit(cache=True, fastmath=False, error_model="numpy")
def _rotations(P, q0, q1, q2):
    return _joint_rotation(P, 0, q0), _joint_rotation(P, 1, q1), _joint_rotation(P, 2, q2)


@njit(cache=True, fastmath=False, error_model="numpy")
def rigid_H9(P, q0, q1, q2):
    """H(q) as a row-major 9-tuple (upper triangle from RNEA(q, 0, e_j), mirrored), kg·m²."""
    R1, R2, R3 = _rotations(P, q0, q1, q2)
    c0 = _rnea(P, R1, R2, R3, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, False)
    c1 = _rnea(P, R1, R2, R3, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, False)
    c2 = _rnea(P, R1, R2, R3, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, False)
    return (c0[0], c1[0], c2[0], c1[0], c1[1], c2[1], c2[0], c2[1], c2[2])


@njit(cache=True, fastmath=False, error_model="numpy")
def rigid_nle3(P, q0, q1, q2, qd0, qd1, qd2):
    """C(q, q̇) q̇ + g(q) = RNEA(q, q̇, 0), N·m."""
    R1, R2, R3 = _rotations(P, q0, q1, q2)
    return _rnea(P, R1, R2, R3, qd0, qd1, qd2, 0.0, 0.0, 0.0, True)


@njit(cache=True, fastmath=False, error_model="numpy")
def rigid_g3(P, q0, q1, q2):
    """g(q) = RNEA(q, 0, 0), N·m."""
    R1, R2, R3 = _rotations(P, q0, q1, q2)
    return _rnea(P, R1, R2, R3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, True)


# ---------------------------------------------------------------- paper model (Appendix A)
@njit(cache=True, fastmath=False, error_model="numpy")
def paper_H9(P, q0, q1, q2):
    """Appendix A's H(q), row-major 9-tuple."""
    p1, p2, p3 = P[0], P[1], P[2]
    c2 = math.cos(q1)
    c3 = math.cos(q2)
    c23, s23 = math.cos(q1 + q2), math.sin(q1 + q2)
    h11 = c2 * c2 * p1 + c2 * c23 * p2 + s23 * s23 * p3
    h22 = p1 + 2.0 * c3 * p2 + p3
    h23 = c3 * p2 + p3
    return (h11, 0.0, 0.0, 0.0, h22, h23, 0.0, h23, p3)


@njit(cache=True, fastmath=False, error_model="numpy")
def paper_nle3(P, q0, q1, q2, qd0, qd1, qd2):
    """C(q, q̇) q̇ + g(q) of Appendix A (C from the Christoffel symbols), N·m."""
    p1, p2, p3, p7, p8, grav = P[0], P[1], P[2], P[6], P[7], P[8]
    c2, s2 = math.cos(q1), math.sin(q1)
    s3 = math.sin(q2)
    c23, s23 = math.cos(q1 + q2), math.sin(q1 + q2)
    c11 = (-c2 * s2 * qd1 * p1
           - 0.5 * (c2 * s23 * (qd1 + qd2) + s2 * c23 * qd1) * p2
           + c23 * s23 * (qd1 + qd2) * p3)
    c12 = (-c2 * s2 * p1 - 0.5 * (s2 * c23 + c2 * s23) * p2 + s23 * c23 * p3) * qd0
    c13 = (-0.5 * c2 * s23 * p2 + c23 * s23 * p3) * qd0
    c22 = -s3 * qd2 * p2
    c23_ = -s3 * (qd1 + qd2) * p2
    c32 = s3 * qd1 * p2
    g2 = grav * (c2 * p7 + c23 * p8)
    g3 = grav * c23 * p8
    return (c11 * qd0 + c12 * qd1 + c13 * qd2 + 0.0,
            -c12 * qd0 + c22 * qd1 + c23_ * qd2 + g2,
            -c13 * qd0 + c32 * qd1 + 0.0 * qd2 + g3)


@njit(cache=True, fastmath=False, error_model="numpy")
def paper_g3(P, q0, q1, q2):
    c2, c23 = math.cos(q1), math.cos(q1 + q2)
    return (0.0, P[8] * (c2 * P[6] + c23 * P[7]), P[8] * c23 * P[7])


@njit(cache=True, fastmath=False, error_model="numpy")
def _sym2_floored_inverse(a, b, c, floor):
    """Σ_k v_k v_kᵀ / max(w_k, floor) for the symmetric 2×2 [[a, b], [b, c]] (closed-form eigenpairs)."""
    m = 0.5 * (a + c)
    d = 0.5 * (a - c)
    r = math.hypot(d, b)
    theta = 0.5 * math.atan2(b, d)                 # eigenvector of the larger eigenvalue m + r
    ct, st = math.cos(theta), math.sin(theta)
    u1 = 1.0 / max(m + r, floor)
    u2 = 1.0 / max(m - r, floor)
    return (u1 * ct * ct + u2 * st * st, (u1 - u2) * ct * st, u1 * st * st + u2 * ct * ct)


@njit(cache=True, fastmath=False, error_model="numpy")
def paper_H_and_inv9(P, q0, q1, q2):
    """(H, usable H⁻¹, positive definite?) as PaperOmniModel.H_and_inv (block-diagonal test, floored inverse)."""
    H = paper_H9(P, q0, q1, q2)
    h11, h22, h23, h33 = H[0], H[4], H[5], H[8]
    det = h22 * h33 - h23 * h23
    scale = max(abs(h11), abs(h22), abs(h33), 1e-12)
    floor = PD_FLOOR * scale
    if h11 > floor and h22 > 0.0 and det > floor * max(h22, h33):
        return H, (1.0 / h11, 0.0, 0.0, 0.0, h33 / det, -h23 / det, 0.0, -h23 / det, h22 / det), True
    i22, i23, i33 = _sym2_floored_inverse(h22, h23, h33, floor)
    return H, (1.0 / max(h11, floor), 0.0, 0.0, 0.0, i22, i23, 0.0, i23, i33), False


# ---------------------------------------------------------------- dispatch on the model kind
@njit(cache=True, fastmath=False, error_model="numpy")
def sym3_inverse(H):
    """Inverse of a symmetric positive definite 3×3 (row-major 9-tuple) by the adjugate."""
    a, b, c, e, f, i = H[0], H[1], H[2], H[4], H[5], H[8]
    A, B, C = e * i - f * f, c * f - b * i, b * f - c * e
    inv = 1.0 / (a * A + b * B + c * C)
    D, E, F = (a * i - c * c) * inv, (b * c - a * f) * inv, (a * e - b * b) * inv
    A, B, C = A * inv, B * inv, C * inv
    return (A, B, C, B, D, E, C, E, F)


@njit(cache=True, fastmath=False, error_model="numpy")
def H_and_inv9(kind, P, q0, q1, q2):
    """(H(q), H(q)⁻¹ or the model's regularised inverse, positive definite?) for either kind."""
    if kind == RIGID:
        H = rigid_H9(P, q0, q1, q2)
        return H, sym3_inverse(H), True
    return paper_H_and_inv9(P, q0, q1, q2)


@njit(cache=True, fastmath=False, error_model="numpy")
def bias3(kind, P, q0, q1, q2, qd0, qd1, qd2):
    """(C q̇ + g, τ_f(q̇)), N·m, for either kind."""
    if kind == RIGID:
        n = rigid_nle3(P, q0, q1, q2, qd0, qd1, qd2)
        o = _JOINT_STRIDE
        return n, (P[28] * qd0, P[o + 28] * qd1, P[2 * o + 28] * qd2)
    return paper_nle3(P, q0, q1, q2, qd0, qd1, qd2), (P[3] * qd0, P[4] * qd1, P[5] * qd2)


@njit(cache=True, fastmath=False, error_model="numpy")
def fk_and_J(l1, l2, h, q0, q1, q2):
    """p(q) (3-tuple, m) and J(q) (row-major 9-tuple, m/rad), as OmniKinematics.fk_and_J_floats."""
    c1, s1 = math.cos(q0), math.sin(q0)
    c2, s2 = math.cos(q1), math.sin(q1)
    c23, s23 = math.cos(q1 + q2), math.sin(q1 + q2)
    r = l1 * c2 + l2 * c23
    z = l1 * s2 + l2 * s23
    dr2 = -z
    dr3 = -l2 * s23
    return ((c1 * r, s1 * r, h + z),
            (-s1 * r, c1 * dr2, c1 * dr3, c1 * r, s1 * dr2, s1 * dr3, 0.0, r, l2 * c23))


@njit(cache=True, fastmath=False, error_model="numpy")
def g3(kind, P, q0, q1, q2):
    """g(q) of either model, N·m."""
    if kind == RIGID:
        return rigid_g3(P, q0, q1, q2)
    return paper_g3(P, q0, q1, q2)


# ---------------------------------------------------------------- array-level kernels (tests, offline callers)
@njit(cache=True, fastmath=False, error_model="numpy")
def _terms_into(kind, P, q, qd, out):
    H, Hi, pd = H_and_inv9(kind, P, q[0], q[1], q[2])
    n, tf = bias3(kind, P, q[0], q[1], q[2], qd[0], qd[1], qd[2])
    g = g3(kind, P, q[0], q[1], q[2])
    for k in range(9):
        out[k] = H[k]
        out[9 + k] = Hi[k]
    for k in range(3):
        out[18 + k] = n[k]
        out[21 + k] = g[k]
        out[24 + k] = tf[k]
    return pd


def terms(kind: int, P: np.ndarray, q, qd) -> dict:
    """All compiled terms at (q, q̇) as numpy arrays (tests and offline use, not the loop).

    Returns a dict with ``H`` (3, 3), ``H_inv`` (3, 3), ``pd`` (bool), ``nle``
    = C q̇ + g, ``g``, ``tau_f`` (each (3,), N·m).
    """
    out = np.empty(27)
    pd = _terms_into(kind, P, np.ascontiguousarray(q, dtype=np.float64), np.ascontiguousarray(qd, dtype=np.float64), out)
    return {"H": out[0:9].reshape(3, 3), "H_inv": out[9:18].reshape(3, 3), "pd": bool(pd),
            "nle": out[18:21], "g": out[21:24], "tau_f": out[24:27]}


@njit(cache=True, fastmath=False, error_model="numpy")
def _fk_J_into(l1, l2, h, q, out):
    p, J = fk_and_J(l1, l2, h, q[0], q[1], q[2])
    for k in range(3):
        out[k] = p[k]
    for k in range(9):
        out[3 + k] = J[k]


def fk_and_J_array(geometry, q) -> tuple[np.ndarray, np.ndarray]:
    """p(q) (3,) and J(q) (3, 3) by the compiled kernel, for an :class:`OmniGeometry`."""
    out = np.empty(12)
    _fk_J_into(geometry.l1, geometry.l2, geometry.h, np.ascontiguousarray(q, dtype=np.float64), out)
    return out[:3], out[3:].reshape(3, 3)
