"""The FTO/ESO update fused into one compiled (numba) call: eqs 8–11 and the Cartesian maps, eqs 13–14.

:func:`fto_update` does, for one sample, what the reference path does in
Python (:func:`estimation.observers.fto.fto_step` ``substeps`` times, then
:func:`estimation.observers.interface.cartesian_maps`), with the model terms
from :mod:`device.models.omni_terms`:

1. the finite-input test of :meth:`Observer.update` (returns NONFINITE_INPUT, nothing written);
2. H(q) and its (possibly regularised) inverse at the measured q, once;
3. ``substeps`` forward-Euler steps of eqs 8–10 with the right-hand sides at
   the previous state (docs/method.md, eq 8–11; docs/observers.md);
4. τ̂_e = −H(q) ζ̂ (eq 11) and the divergence test (returns DIVERGED: the caller re-initialises);
5. v̂ = J q̂̇ (eq 13) and Jᵀ F̂_e = τ̂_e by the adjugate (eq 14), or, where
   |det J| is below the threshold, the damped least-squares
   (J Jᵀ + λ I)⁻¹ J τ̂_e with SINGULAR_J.

It reads the previous state from ``prev`` and writes the new one into
``out`` (rows q̂, q̂̇, τ̂_e, v̂, F̂_e, ζ̂), so the caller hands out rows of a
fresh (6, 3) array as the estimate's fields and keeps that array as the next
``prev``: one allocation and one compiled call per sample.

Every constant (model kind and parameters, gains, exponents, step, link
lengths, thresholds) is packed once into ``cfg`` by :func:`make_config`.
The pure-Python path stays the reference; tests/test_observers.py checks this
kernel against it to 1e-12 (relative) on seeded random trajectories.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba import types as nt

from device.models import omni_terms as T

# flag bits (the values of estimation.observers.interface.Flags; checked by tests/test_observers.py)
SINGULAR_J = 1
H_NOT_PD = 2
NONFINITE_INPUT = 4
DIVERGED = 8

BAD_SHAPE = 32       # q or τ not of length 3 (the caller treats it as NONFINITE_INPUT)

#: where the model's parameter vector starts in ``cfg``
MODEL_OFFSET = 32

_V = nt.Array(nt.float64, 1, "C")
_M = nt.Array(nt.float64, 2, "C")
#: the one signature of :func:`fto_update` (writable C-contiguous float64 arrays: an exact match is the cheapest
#: dispatch; a read-only array would match through a conversion costing ~0.9 µs a call): given explicitly, so it
#: is compiled (or loaded from the cache) when this module is imported and never again — any other argument type
#: raises TypeError instead of compiling (the caller converts)
SIGNATURE = nt.int64(_V, _V, _M, _V, _M)


def make_config(model, gains, dt: float, substeps: int, singularity_threshold: float, dls_damping: float,
                divergence_velocity: float) -> np.ndarray | None:
    """``cfg`` for :func:`fto_update`, or None when the model has no compiled terms.

    Parameters
    ----------
    model : RobotModel
        Its ``compiled_terms()`` gives (kind, parameter vector), its kinematics the link lengths.
    gains : FTOGains
    dt : float
        Sample period, s (each Euler step is dt / substeps).
    substeps : int
    singularity_threshold, dls_damping, divergence_velocity : float
        As in :mod:`estimation.observers.interface` (dimensionless, (N·m)², rad/s).
    """
    terms = model.compiled_terms()
    if terms is None:
        return None
    kind, P = terms
    g = model.kinematics.geometry
    cfg = np.zeros(MODEL_OFFSET + P.size)
    cfg[0] = kind
    cfg[1] = substeps
    cfg[2] = dt / substeps
    cfg[3:6], cfg[6:9], cfg[9:12] = gains.K1, gains.K2, gains.K3
    cfg[12:15] = gains.exponents
    cfg[15:18] = g.l1, g.l2, g.h
    cfg[18] = singularity_threshold * g.l1 * g.l2 * (g.l1 + g.l2)   # |det J| threshold, m³ (the reference's product)
    cfg[19] = dls_damping
    cfg[20] = divergence_velocity**2
    cfg[MODEL_OFFSET:] = P
    return cfg


@njit(cache=True, fastmath=False, error_model="numpy")
def _spow(e, a):
    """⌈e⌋^a = |e|^a sign(e)."""
    return math.copysign(abs(e) ** a, e)


@njit([SIGNATURE], cache=True, fastmath=False, error_model="numpy")
def fto_update(q, tau, prev, cfg, out):
    """One FTO/ESO sample (module docstring); returns the flag bits.

    Parameters
    ----------
    q, tau : (3,) float64, C-contiguous, writable
        q_k (rad) and τ_{k−1} (N·m); another length returns BAD_SHAPE.
    prev : (6, 3) float64
        Rows 0, 1, 5: q̂1 (rad), q̂2 (rad/s), ζ̂ (rad/s²) of the previous sample (other rows unused).
    cfg : float64 array
        From :func:`make_config`.
    out : (6, 3) float64
        Written (unless NONFINITE_INPUT or DIVERGED is returned): q̂, q̂̇, τ̂_e (N·m), v̂ (m/s), F̂_e (N), ζ̂.
    """
    if q.shape[0] != 3 or tau.shape[0] != 3:
        return BAD_SHAPE
    q0, q1, q2 = q[0], q[1], q[2]
    t0, t1, t2 = tau[0], tau[1], tau[2]
    if not math.isfinite(q0 + q1 + q2 + t0 + t1 + t2):
        return NONFINITE_INPUT
    kind = int(cfg[0])
    n = int(cfg[1])
    h = cfg[2]
    P = cfg[MODEL_OFFSET:]
    H, Hi, pd = T.H_and_inv9(kind, P, q0, q1, q2)        # at the measured q, held over the substeps
    x0, x1, x2 = prev[0, 0], prev[0, 1], prev[0, 2]
    w0, w1, w2 = prev[1, 0], prev[1, 1], prev[1, 2]
    z0, z1, z2 = prev[5, 0], prev[5, 1], prev[5, 2]
    a1, a2, a3 = cfg[12], cfg[13], cfg[14]
    for _ in range(n):
        nl, tf = T.bias3(kind, P, x0, x1, x2, w0, w1, w2)
        r0 = t0 - nl[0] - tf[0]                           # τ − C q̂2 − g − τ_f
        r1 = t1 - nl[1] - tf[1]
        r2 = t2 - nl[2] - tf[2]
        c0 = Hi[0] * r0 + Hi[1] * r1 + Hi[2] * r2         # H⁻¹[τ − C q̂2 − τ_f − g]
        c1 = Hi[3] * r0 + Hi[4] * r1 + Hi[5] * r2
        c2 = Hi[6] * r0 + Hi[7] * r1 + Hi[8] * r2
        e0, e1, e2 = q0 - x0, q1 - x1, q2 - x2           # q̃1 = q1 − q̂1
        x0, w0, z0 = (x0 + h * (w0 + cfg[3] * _spow(e0, a1)),            # (8)
                      w0 + h * (c0 + z0 + cfg[6] * _spow(e0, a2)),       # (9)
                      z0 + h * (cfg[9] * _spow(e0, a3)))                 # (10)
        x1, w1, z1 = (x1 + h * (w1 + cfg[4] * _spow(e1, a1)),
                      w1 + h * (c1 + z1 + cfg[7] * _spow(e1, a2)),
                      z1 + h * (cfg[10] * _spow(e1, a3)))
        x2, w2, z2 = (x2 + h * (w2 + cfg[5] * _spow(e2, a1)),
                      w2 + h * (c2 + z2 + cfg[8] * _spow(e2, a2)),
                      z2 + h * (cfg[11] * _spow(e2, a3)))
    te0 = -(H[0] * z0 + H[1] * z1 + H[2] * z2)            # (11) τ̂_e = −H ζ̂
    te1 = -(H[3] * z0 + H[4] * z1 + H[5] * z2)
    te2 = -(H[6] * z0 + H[7] * z1 + H[8] * z2)
    flags = 0 if pd else H_NOT_PD
    if not (w0 * w0 + w1 * w1 + w2 * w2 <= cfg[20] and math.isfinite(te0 + te1 + te2)):
        return flags | DIVERGED
    _, J = T.fk_and_J(cfg[15], cfg[16], cfg[17], q0, q1, q2)
    j00, j01, j02, j10, j11, j12, j20, j21, j22 = J
    v0 = j00 * w0 + j01 * w1 + j02 * w2                   # v̂ = J q̂̇   (13)
    v1 = j10 * w0 + j11 * w1 + j12 * w2
    v2 = j20 * w0 + j21 * w1 + j22 * w2
    # Jᵀ F̂_e = τ̂_e by the adjugate of A = Jᵀ (the reference's solve3)   (14)
    a, b, c, d, e, f, g, hh, i = j00, j10, j20, j01, j11, j21, j02, j12, j22
    co00, co01, co02 = e * i - f * hh, f * g - d * i, d * hh - e * g
    det = a * co00 + b * co01 + c * co02
    if det != 0.0 and abs(det) >= cfg[18]:
        inv = 1.0 / det
        f0 = (co00 * te0 + (c * hh - b * i) * te1 + (b * f - c * e) * te2) * inv
        f1 = (co01 * te0 + (a * i - c * g) * te1 + (c * d - a * f) * te2) * inv
        f2 = (co02 * te0 + (b * g - a * hh) * te1 + (a * e - b * d) * te2) * inv
    else:
        # damped least squares near the singularity: (J Jᵀ + λ I) F̂_e = J τ̂_e
        lam = cfg[19]
        M = (j00 * j00 + j01 * j01 + j02 * j02 + lam, j00 * j10 + j01 * j11 + j02 * j12, j00 * j20 + j01 * j21 + j02 * j22,
             0.0, j10 * j10 + j11 * j11 + j12 * j12 + lam, j10 * j20 + j11 * j21 + j12 * j22,
             0.0, 0.0, j20 * j20 + j21 * j21 + j22 * j22 + lam)
        M = (M[0], M[1], M[2], M[1], M[4], M[5], M[2], M[5], M[8])
        Mi = T.sym3_inverse(M)
        b0 = j00 * te0 + j01 * te1 + j02 * te2
        b1 = j10 * te0 + j11 * te1 + j12 * te2
        b2 = j20 * te0 + j21 * te1 + j22 * te2
        f0 = Mi[0] * b0 + Mi[1] * b1 + Mi[2] * b2
        f1 = Mi[3] * b0 + Mi[4] * b1 + Mi[5] * b2
        f2 = Mi[6] * b0 + Mi[7] * b1 + Mi[8] * b2
        flags |= SINGULAR_J
    out[0, 0], out[0, 1], out[0, 2] = x0, x1, x2
    out[1, 0], out[1, 1], out[1, 2] = w0, w1, w2
    out[2, 0], out[2, 1], out[2, 2] = te0, te1, te2
    out[3, 0], out[3, 1], out[3, 2] = v0, v1, v2
    out[4, 0], out[4, 1], out[4, 2] = f0, f1, f2
    out[5, 0], out[5, 1], out[5, 2] = z0, z1, z2
    return flags


def step(cfg: np.ndarray, q1, q2, zeta, q, tau) -> tuple[np.ndarray, int]:
    """:func:`fto_update` on plain arrays (tests, offline): returns the (6, 3) output and the flag bits."""
    prev = np.zeros((6, 3))
    prev[0], prev[1], prev[5] = q1, q2, zeta
    out = np.full((6, 3), np.nan)
    flags = fto_update(np.array(q, dtype=np.float64), np.array(tau, dtype=np.float64), prev, cfg, out)
    return out, int(flags)


def warm_up(cfg: np.ndarray) -> None:
    """Run :func:`fto_update` (compiled or loaded at import) once through every branch.

    Regular, singular Jacobian (q3 = 0: stretched elbow), non-finite input
    and a diverging state, on scratch arrays; the caller's state is not touched.
    """
    prev = np.zeros((6, 3))
    out = np.empty((6, 3))
    tau = np.zeros(3)
    for q in (np.array([0.1, 0.4, -1.2]), np.array([0.1, 0.4, 0.0]), np.array([np.nan, 0.0, 0.0])):
        fto_update(q, tau, prev, cfg, out)
    prev[1] = 1e6                                                     # |q̂̇| beyond the divergence limit
    fto_update(np.array([0.1, 0.4, -1.2]), tau, prev, cfg, out)
