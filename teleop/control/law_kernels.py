"""The control laws compiled (numba): the tracking law and eq 18, each in one call.

:func:`pd_torque` is τ = g(q) + Jᵀ(q) clamp(K (p_d − p) + D (v_d − v̂)), the
arithmetic of :func:`teleop.control.tracking.cartesian_pd`; :func:`force_torque`
is eq 18 with its lateral hold, that of
:meth:`teleop.control.force_control.ForceController.torque`.  Both run on the
model's compiled terms (:mod:`device.models.omni_terms`: the closed-form p(q),
J(q) and g(q) the observers' kernel uses), in the same order as the Python
forms, so the two agree to rounding (tests/test_law_kernels.py: 1e-12).
The Python forms stay: they are the references, and they serve models
without compiled terms.

``cfg`` layout (float64), both laws: kind (omni_terms.RIGID or PAPER), l1,
l2, h (m), two gains (pd: K N/m, D N·s/m; force: k_Fi 1/s, k_Fp), n (3,
unit, or zeros), the normal limit (N, inf: none), the absolute limit (N;
for the tracking law ≤ 0 means no clamp at all, eq 18 always clamps),
gravity (1/0), then, for eq 18, d_n (N·s/m), K_t
(N/m), D_t (N·s/m) and dt (s) at ``FORCE_EXTRA``; the model's parameter
vector from ``PARAMS``.  The signatures are explicit: the kernels are
compiled (or loaded from numba's cache) at import, never at a first call
inside a control loop.  Numba's cache does not follow
device/models/omni_terms.py: after editing it, touch this file too.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types

from device.models import omni_terms as T

KIND, L1, L2, H, K, D, N0, NORMAL_LIMIT, ABSOLUTE_LIMIT, GRAVITY = 0, 1, 2, 3, 4, 5, 6, 9, 10, 11
#: eq 18's own settings: d_n, K_t, D_t, dt
FORCE_EXTRA = 12
#: the model's parameter vector starts here
PARAMS = 16

_F = types.float64
SIGNATURE = types.boolean(types.float64[::1], _F, _F, _F, _F, _F, _F, _F, _F, _F, _F, _F, _F, types.float64[::1])
#: force_torque(cfg, q0, q1, q2, f0, f1, f2, v0, v1, v2, F_d, r0, r1, r2, integral, out)
FORCE_SIGNATURE = types.float64(types.float64[::1], _F, _F, _F, _F, _F, _F, _F, _F, _F, _F, _F, _F, _F, _F,
                                types.float64[::1])


def make_config(model, stiffness: float, damping: float, normal, normal_limit: float,
                absolute_limit: float | None, gravity: bool) -> np.ndarray | None:
    """``cfg`` for :func:`pd_torque` (module docstring), or None when the model has no compiled terms."""
    terms = model.compiled_terms()
    if terms is None:
        return None
    kind, P = terms
    g = model.kinematics.geometry
    cfg = np.zeros(PARAMS + P.size)
    cfg[KIND], cfg[L1], cfg[L2], cfg[H] = kind, g.l1, g.l2, g.h
    cfg[K], cfg[D] = stiffness, damping
    cfg[N0:N0 + 3] = normal
    cfg[NORMAL_LIMIT] = normal_limit
    cfg[ABSOLUTE_LIMIT] = -1.0 if absolute_limit is None else absolute_limit
    cfg[GRAVITY] = 1.0 if gravity else 0.0
    cfg[PARAMS:] = P
    return cfg


def make_force_config(model, config, n, dt: float) -> np.ndarray | None:
    """``cfg`` for :func:`force_torque` from a ForceControlConfig, the unit normal n and the period dt (s); None
    when the model has no compiled terms."""
    cfg = make_config(model, config.k_fi, config.k_fp, n, config.force_limit, config.absolute_limit,
                      config.gravity_compensation)
    if cfg is not None:
        cfg[FORCE_EXTRA:FORCE_EXTRA + 4] = config.normal_damping, config.lateral_stiffness, config.lateral_damping, dt
    return cfg


@njit(cache=True, fastmath=False, error_model="numpy")
def _gravity(cfg, q0, q1, q2):
    if cfg[GRAVITY] == 0.0:
        return 0.0, 0.0, 0.0
    return T.g3(int(cfg[KIND]), cfg[PARAMS:], q0, q1, q2)


@njit(cache=True, fastmath=False, error_model="numpy")
def _clamp(cfg, f0, f1, f2):
    """teleop.control.tracking.clamp_force_floats: (F, whether it changed)."""
    n0, n1, n2 = cfg[N0], cfg[N0 + 1], cfg[N0 + 2]
    fn = n0 * f0 + n1 * f1 + n2 * f2                      # normal component nᵀF
    nl = cfg[NORMAL_LIMIT]
    clamped = False
    if abs(fn) > nl:
        dlt = math.copysign(nl, fn) - fn                   # F ← F + n (±limit − nᵀF)
        f0, f1, f2 = f0 + n0 * dlt, f1 + n1 * dlt, f2 + n2 * dlt
        clamped = True
    limit = cfg[ABSOLUTE_LIMIT]
    norm = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
    if norm > limit:
        s = limit / norm                                   # F ← F · limit / ‖F‖
        f0, f1, f2 = f0 * s, f1 * s, f2 * s
        clamped = True
    return f0, f1, f2, clamped


@njit(cache=True, fastmath=False, error_model="numpy")
def _joint_torque(J, g, f0, f1, f2, out):
    j00, j01, j02, j10, j11, j12, j20, j21, j22 = J
    out[0] = g[0] + j00 * f0 + j10 * f1 + j20 * f2            # τ = g + Jᵀ F
    out[1] = g[1] + j01 * f0 + j11 * f1 + j21 * f2
    out[2] = g[2] + j02 * f0 + j12 * f1 + j22 * f2
    out[3], out[4], out[5] = f0, f1, f2


@njit(SIGNATURE, cache=True, fastmath=False, error_model="numpy")
def pd_torque(cfg, q0, q1, q2, v0, v1, v2, d0, d1, d2, w0, w1, w2, out):
    """The tracking law: τ into out[0:3] (N·m), the commanded force F into out[3:6] (N); returns whether a clamp
    acted.  q (rad), v̂ (m/s), p_d (m), v_d (m/s) as floats; ``cfg`` from :func:`make_config`."""
    p, J = T.fk_and_J(cfg[L1], cfg[L2], cfg[H], q0, q1, q2)
    kk, dd = cfg[K], cfg[D]
    f0 = kk * (d0 - p[0]) + dd * (w0 - v0)                     # K (p_d − p) + D (v_d − v̂)
    f1 = kk * (d1 - p[1]) + dd * (w1 - v1)
    f2 = kk * (d2 - p[2]) + dd * (w2 - v2)
    clamped = False
    if cfg[ABSOLUTE_LIMIT] > 0.0:
        f0, f1, f2, clamped = _clamp(cfg, f0, f1, f2)
    _joint_torque(J, _gravity(cfg, q0, q1, q2), f0, f1, f2, out)
    return clamped


@njit(FORCE_SIGNATURE, cache=True, fastmath=False, error_model="numpy")
def force_torque(cfg, q0, q1, q2, f0, f1, f2, v0, v1, v2, fd, r0, r1, r2, integral, out):
    """Eq 18 with the lateral hold: τ into out[0:3] (N·m), the commanded force into out[3:6] (N); returns the
    integral's new value (N·s).  q (rad), F̂_e (N), v̂ (m/s), F_d (N), p_ref (m) as floats; ``cfg`` from
    :func:`make_force_config`."""
    n0, n1, n2 = cfg[N0], cfg[N0 + 1], cfg[N0 + 2]
    k_fi, k_fp = cfg[K], cfg[D]
    d_n, kt, dt_ = cfg[FORCE_EXTRA], cfg[FORCE_EXTRA + 1], cfg[FORCE_EXTRA + 2]
    dt = cfg[FORCE_EXTRA + 3]
    limit = cfg[NORMAL_LIMIT]
    p, J = T.fk_and_J(cfg[L1], cfg[L2], cfg[H], q0, q1, q2)
    fd = min(max(fd, -limit), limit)
    err = n0 * f0 + n1 * f1 + n2 * f2 - fd                       # nᵀF̂_e − F_d
    i_max = limit / k_fi if k_fi > 0 else 0.0                  # anti-windup
    integral = min(max(integral + err * dt, -i_max), i_max)
    fn = fd - k_fi * integral - k_fp * err - d_n * (n0 * v0 + n1 * v1 + n2 * v2)   # (18)
    u0, u1, u2 = kt * (r0 - p[0]) - dt_ * v0, kt * (r1 - p[1]) - dt_ * v1, kt * (r2 - p[2]) - dt_ * v2
    un = n0 * u0 + n1 * u1 + n2 * u2                           # F_t = P u = u − n nᵀu
    c0, c1, c2, _ = _clamp(cfg, n0 * (fn - un) + u0, n1 * (fn - un) + u1, n2 * (fn - un) + u2)
    _joint_torque(J, _gravity(cfg, q0, q1, q2), c0, c1, c2, out)
    return integral
