"""Compiled (numba) core of the simulated Omni's ``"compiled"`` integrator.

The same scheme as the pure-Python ``"frozen"`` integrator of
:mod:`device.backends.sim` (its reference), with every term evaluated in one
compiled call that may span several control periods::

    at each period start (q_k, q̇_k):
        H(q_k), b = C(q_k, q̇_k) q̇_k + g(q_k)      closed-form Newton–Euler (device.models.omni_terms)
        W = H⁻¹                                      3 × 3 adjugate
        p_k, J_k                                     closed-form Omni kinematics
        tissue broad phase and zone lookup at p_k    (TissueSurface.normal_contact)
    each sub-step, h = dt / substeps:
        u = τ − b − D q̇ − τ_c(q̇) − Σ a F_n(δ, δ̇) − D_t q̇ + J_kᵀ F_hand + τ_stop
        q̇ ← q̇ + h W u,   q ← q + h q̇

with δ = δ_k + aᵀ(q − q_k) + s(t) − s(t_k), δ̇ = aᵀq̇ + ṡ(t), a = J_kᵀ n, the
tangential drag D_t = b_t (J_kᵀJ_k − a aᵀ), the hand F = K (p_goal − p) − B v
at the linearised p = p_k + J_k (q − q_k), v = J_k q̇.  docs/simulator.md.

The rigid-body terms are the model's compiled ones, shared with the
observers (:mod:`device.models.omni_terms`: a recursive Newton–Euler pass
over the three revolute joints with the placements, axes and inertias of
the Pinocchio model, :func:`~device.models.omni_terms.rigid_params`); the
tests check H, H⁻¹ and C q̇ + g against Pinocchio's CRBA, computeMinverse and
nonLinearEffects to 1e-12 (relative).  numba's cache does not follow an
edit of omni_terms: touch this file too after changing it.

Environments are passed as arrays (:class:`KernelTissue`, hands): the five
tissue laws of :mod:`device.tissue.laws` are a law code and a parameter row
(:func:`encode_law`); a moving surface's s(t), ṡ(t) are evaluated by the
caller at every sub-step time and passed as a table.

Compilation (``@njit(cache=True)``) happens on the first call, or in
:func:`warm_up`, which control processes call before their first deadline.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from device.models.omni_terms import fk_and_J, rigid_H9, rigid_nle3, sym3_inverse
from device.tissue.laws import (
    CubicLaw,
    HuntCrossleyLaw,
    LinearCubicLaw,
    LinearLaw,
    MaterialLaw,
    TabulatedLaw,
    TissueSurface,
)

# --------------------------------------------------------------------- laws
#: law codes of the kernel; parameter rows (N_LAW_PAR floats, unused = 0):
LAW_LINEAR = 0          # k, b                         F = k δ + b δ̇
LAW_CUBIC = 1           # k3, b                        F = k3 δ³ + b δ̇
LAW_LINEAR_CUBIC = 2    # k, k3, b                     F = k δ + k3 δ³ + b δ̇
LAW_HUNT_CROSSLEY = 3   # k, n, λ                      F = k δⁿ + λ δⁿ δ̇
LAW_TABULATED = 4       # step, b, scale, offset, npts F = scale f_table(δ) + b δ̇
N_LAW_PAR = 5


def encode_law(law: MaterialLaw) -> tuple[int, tuple[float, ...], tuple[float, ...]] | None:
    """Kernel form of a material law: (code, parameter row, table), or None if unsupported.

    Only the exact classes of :mod:`device.tissue.laws` are encoded (a
    subclass may override ``raw_force``); the table is empty except for
    :class:`TabulatedLaw`, whose row's offset is filled by :class:`KernelTissue`.
    """
    kind = type(law)
    if kind is LinearLaw:
        return LAW_LINEAR, (float(law.k), float(law.b), 0.0, 0.0, 0.0), ()
    if kind is CubicLaw:
        return LAW_CUBIC, (float(law.k3), float(law.b), 0.0, 0.0, 0.0), ()
    if kind is LinearCubicLaw:
        return LAW_LINEAR_CUBIC, (float(law.k), float(law.k3), float(law.b), 0.0, 0.0), ()
    if kind is HuntCrossleyLaw:
        return LAW_HUNT_CROSSLEY, (float(law.k), float(law.n), float(law.lam), 0.0, 0.0), ()
    if kind is TabulatedLaw:
        forces = tuple(float(f) for f in law.forces)
        return LAW_TABULATED, (float(law.step), float(law.b), float(law.scale), 0.0, float(len(forces))), forces
    return None


@njit(cache=True, fastmath=False)
def law_force(law, li, tab, delta, delta_dot):
    """Law value F_n(δ, δ̇) of law row ``li`` before the unilateral clip, N (δ > 0 in m, δ̇ in m/s).

    ``law`` (nl, 1 + N_LAW_PAR): code, then the parameter row of :func:`encode_law`;
    ``tab``: the tables.  Same operations in the same order as the Python laws'
    ``raw_force`` (docs/method.md, eq 3–4).
    """
    code = law[li, 0]
    if code == LAW_LINEAR:
        return law[li, 1] * delta + law[li, 2] * delta_dot
    if code == LAW_CUBIC:
        return law[li, 1] * delta * delta * delta + law[li, 2] * delta_dot
    if code == LAW_LINEAR_CUBIC:
        return law[li, 1] * delta + law[li, 2] * delta * delta * delta + law[li, 3] * delta_dot
    if code == LAW_HUNT_CROSSLEY:
        dn = delta ** law[li, 2]
        return law[li, 1] * dn + law[li, 3] * dn * delta_dot
    # LAW_TABULATED: linear interpolation on the uniform grid, last slope extrapolated
    x = delta / law[li, 1]
    i = int(x)
    last = int(law[li, 5]) - 1
    if i >= last:
        i = last - 1
    off = int(law[li, 4])
    f0 = tab[off + i]
    f = f0 + (tab[off + i + 1] - f0) * (x - i)
    return law[li, 3] * f + law[li, 2] * delta_dot


#: columns of KernelTissue.surf
S_N, S_P, S_T1, S_T2, S_BT, S_MOVING, S_ZONE0, S_ZONE1, S_BASE = 0, 3, 6, 9, 12, 13, 14, 15, 16
SURF_COLS = 17


class KernelTissue:
    """Array form of a list of tissue surfaces for the kernel (indices stored as floats).

    Attributes
    ----------
    surf : ndarray (ns, SURF_COLS)
        n (3), p_s (3, m), t1 (3), t2 (3), tangential damping b_t (N·s/m), moving (0/1),
        first zone, end of its zones, base law (−1: no base material).
    zone : ndarray (nz, 4)
        Zone centre (u, v), m, radius², m², law index.
    law : ndarray (nl, 1 + N_LAW_PAR)
        Law code and parameter row (:func:`encode_law`; a table's offset in ``tab``).
    tab : ndarray (ntab,)
        The tabulated laws' force tables, concatenated, N.
    supported : bool
        False if some law has no kernel form (then the simulator uses its Python path).
    """

    def __init__(self, surfaces: list[TissueSurface]) -> None:
        surf, zone, law_rows, tab = [], [], [], []
        self.supported = True

        def add_law(law) -> int:
            enc = encode_law(law)
            if enc is None:
                self.supported = False
                return -1
            code, par, table = enc
            par = list(par)
            if code == LAW_TABULATED:
                par[3] = float(len(tab))
                tab.extend(table)
            law_rows.append((float(code), *par))
            return len(law_rows) - 1

        for s in surfaces:
            start = len(zone)
            for z, law in zip(s.zones, s.laws):
                zone.append((float(z.center[0]), float(z.center[1]), float(z.radius) * float(z.radius), add_law(law)))
            base = add_law(s.base_law) if s.base_law is not None else -1
            surf.append((*s.n.tolist(), *s.point.tolist(), *s.t1.tolist(), *s.t2.tolist(), float(s.tangential_damping),
                         1.0 if s.motion is not None else 0.0, start, len(zone), base))
        self.surf = np.array(surf, dtype=np.float64).reshape(len(surfaces), SURF_COLS)
        self.zone = np.array(zone, dtype=np.float64).reshape(len(zone), 4)
        self.law = np.array(law_rows, dtype=np.float64).reshape(len(law_rows), 1 + N_LAW_PAR)
        self.tab = np.array(tab, dtype=np.float64).reshape(len(tab))


# --------------------------------------------------------------------- rigid body
# --------------------------------------------------------------------- joint parameters
#: layout of the joint-parameter vector ``jp``
JP_DAMP, JP_COUL, JP_LO, JP_HI, JP_KS, JP_KD, JP_GEO = 0, 3, 6, 9, 12, 13, 14
JP_SIZE = 17


def joint_parameters(damping, coulomb, lower, upper, stop_stiffness, stop_damping, geometry) -> np.ndarray:
    """``jp``: viscous D (N·m·s/rad), Coulomb (N·m), limits (rad), stop k (N·m/rad), c (N·m·s/rad),
    l1, l2, h (m)."""
    jp = np.empty(JP_SIZE)
    jp[JP_DAMP:JP_DAMP + 3] = damping
    jp[JP_COUL:JP_COUL + 3] = coulomb
    jp[JP_LO:JP_LO + 3] = lower
    jp[JP_HI:JP_HI + 3] = upper
    jp[JP_KS] = stop_stiffness
    jp[JP_KD] = stop_damping
    jp[JP_GEO:JP_GEO + 3] = geometry
    return jp


# --------------------------------------------------------------------- the integrator


@njit(cache=True, fastmath=False)
def advance(xs, n, steps, per, h, P, jp, surf, zone, law, tab, motion, hands):
    """Integrate n sub-steps from sub-step index ``steps`` (module docstring); q, q̇ updated in place.

    Parameters
    ----------
    xs : ndarray (9,)
        q (rad), q̇ (rad/s) — updated — and the applied motor torque τ, held (N·m).
    n, steps, per : int
        Sub-steps to take, sub-steps taken so far, sub-steps per control period.
    h : float
        Sub-step, s.
    P : the rigid model's parameter vector (:func:`device.models.omni_terms.rigid_params`)
    jp : from :func:`joint_parameters`
    surf, zone, law, tab : :class:`KernelTissue` arrays
    motion : ndarray (ns, n, 2)
        s(t_i), ṡ(t_i) of each moving surface at the sub-step times t_i (m, m/s); unused for fixed ones.
    hands : ndarray (nh, 5)
        Hands' goal (m, 3), stiffness K (N/m), damping B (N·s/m); K = B = 0 for a hand that lets go.
    """
    q0, q1, q2, v0, v1, v2 = xs[0], xs[1], xs[2], xs[3], xs[4], xs[5]
    d0, d1, d2 = jp[JP_DAMP], jp[JP_DAMP + 1], jp[JP_DAMP + 2]
    fc0, fc1, fc2 = jp[JP_COUL], jp[JP_COUL + 1], jp[JP_COUL + 2]
    friction = fc0 != 0.0 or fc1 != 0.0 or fc2 != 0.0
    lo0, lo1, lo2 = jp[JP_LO], jp[JP_LO + 1], jp[JP_LO + 2]
    hi0, hi1, hi2 = jp[JP_HI], jp[JP_HI + 1], jp[JP_HI + 2]
    ks, kd = jp[JP_KS], jp[JP_KD]
    l1, l2, hb = jp[JP_GEO], jp[JP_GEO + 1], jp[JP_GEO + 2]
    ns = surf.shape[0]
    nh = hands.shape[0]
    Dt = np.empty((3, 3))
    # contacts of the period: a = J_kᵀ n (3), δ_k + s_k, s_k, law row, surface row
    con = np.empty((max(ns, 1), 7))
    i = 0
    while i < n:
        k = min(per - (steps + i) % per, n - i)     # sub-steps left in this control period
        # ---- frozen terms at (q_k, q̇_k)
        # the model's compiled terms (device.models.omni_terms: Newton–Euler from the Pinocchio model)
        w00, w01, w02, w10, w11, w12, w20, w21, w22 = sym3_inverse(rigid_H9(P, q0, q1, q2))   # W = H⁻¹
        b0, b1, b2 = rigid_nle3(P, q0, q1, q2, v0, v1, v2)                                  # b = C q̇ + g
        t0 = xs[6] - b0
        t1 = xs[7] - b1
        t2 = xs[8] - b2
        nc = 0
        has_dt = False
        px = py = pz = 0.0
        j00 = j01 = j02 = j10 = j11 = j12 = j20 = j21 = j22 = 0.0
        if ns > 0 or nh > 0:
            # p_k, J_k (device.models.omni_terms.fk_and_J, as OmniKinematics.fk_and_J_floats)
            (px, py, pz), (j00, j01, j02, j10, j11, j12, j20, j21, j22) = fk_and_J(l1, l2, hb, q0, q1, q2)
            vx = j00 * v0 + j01 * v1 + j02 * v2
            vy = j10 * v0 + j11 * v1 + j12 * v2
            vz = j20 * v0 + j21 * v1 + j22 * v2
            horizon = k * h
            for si in range(ns):   # TissueSurface.normal_contact: broad phase, then the zone under p_k
                n0, n1, n2 = surf[si, S_N], surf[si, S_N + 1], surf[si, S_N + 2]
                e0, e1, e2 = px - surf[si, S_P], py - surf[si, S_P + 1], pz - surf[si, S_P + 2]
                delta = e0 * n0 + e1 * n1 + e2 * n2
                vn = vx * n0 + vy * n1 + vz * n2
                s_k = 0.0
                if surf[si, S_MOVING] != 0.0:   # broad phase with s(t_k), ṡ(t_k)
                    s_k = motion[si, i, 0]
                    sd = motion[si, i, 1]
                    delta_b = delta + s_k
                    vn += sd
                    reach = (abs(vn) + 1e-3) * horizon + abs(sd) * horizon
                else:
                    delta_b = delta
                    reach = (abs(vn) + 1e-3) * horizon
                if delta_b + reach <= 0.0:
                    continue
                u = e0 * surf[si, S_T1] + e1 * surf[si, S_T1 + 1] + e2 * surf[si, S_T1 + 2]
                w = e0 * surf[si, S_T2] + e1 * surf[si, S_T2 + 1] + e2 * surf[si, S_T2 + 2]
                li = int(surf[si, S_BASE])
                for zi in range(int(surf[si, S_ZONE0]), int(surf[si, S_ZONE1])):   # first containing zone wins
                    du = u - zone[zi, 0]
                    dv = w - zone[zi, 1]
                    if du * du + dv * dv <= zone[zi, 2]:
                        li = int(zone[zi, 3])
                        break
                if li < 0:
                    continue
                a0 = j00 * n0 + j10 * n1 + j20 * n2    # a = J_kᵀ n
                a1 = j01 * n0 + j11 * n1 + j21 * n2
                a2 = j02 * n0 + j12 * n1 + j22 * n2
                con[nc, 0], con[nc, 1], con[nc, 2] = a0, a1, a2
                con[nc, 3] = delta + s_k
                con[nc, 4] = s_k
                con[nc, 5] = li
                con[nc, 6] = si
                nc += 1
                bt = surf[si, S_BT]
                if bt > 0.0:    # D_t += b_t (J_kᵀJ_k − a aᵀ)
                    if not has_dt:
                        Dt[:, :] = 0.0
                        has_dt = True
                    Dt[0, 0] += bt * (j00 * j00 + j10 * j10 + j20 * j20 - a0 * a0)
                    Dt[0, 1] += bt * (j00 * j01 + j10 * j11 + j20 * j21 - a0 * a1)
                    Dt[0, 2] += bt * (j00 * j02 + j10 * j12 + j20 * j22 - a0 * a2)
                    Dt[1, 0] += bt * (j01 * j00 + j11 * j10 + j21 * j20 - a1 * a0)
                    Dt[1, 1] += bt * (j01 * j01 + j11 * j11 + j21 * j21 - a1 * a1)
                    Dt[1, 2] += bt * (j01 * j02 + j11 * j12 + j21 * j22 - a1 * a2)
                    Dt[2, 0] += bt * (j02 * j00 + j12 * j10 + j22 * j20 - a2 * a0)
                    Dt[2, 1] += bt * (j02 * j01 + j12 * j11 + j22 * j21 - a2 * a1)
                    Dt[2, 2] += bt * (j02 * j02 + j12 * j12 + j22 * j22 - a2 * a2)
        qk0, qk1, qk2 = q0, q1, q2
        for sub in range(k):
            u0 = t0 - d0 * v0
            u1 = t1 - d1 * v1
            u2 = t2 - d2 * v2
            if friction:
                u0 -= fc0 * np.tanh(v0 / 0.01)
                u1 -= fc1 * np.tanh(v1 / 0.01)
                u2 -= fc2 * np.tanh(v2 / 0.01)
            for ci in range(nc):    # δ = δ_k + aᵀ(q − q_k) [+ s(t) − s(t_k)], δ̇ = aᵀq̇ [+ ṡ(t)]
                a0, a1, a2 = con[ci, 0], con[ci, 1], con[ci, 2]
                delta = con[ci, 3] + a0 * (q0 - qk0) + a1 * (q1 - qk1) + a2 * (q2 - qk2)
                ddot = a0 * v0 + a1 * v1 + a2 * v2
                si = int(con[ci, 6])
                if surf[si, S_MOVING] != 0.0:
                    delta += motion[si, i + sub, 0] - con[ci, 4]
                    ddot += motion[si, i + sub, 1]
                if delta > 0.0:
                    fn = law_force(law, int(con[ci, 5]), tab, delta, ddot)
                    if fn > 0.0:    # unilateral
                        u0 -= a0 * fn
                        u1 -= a1 * fn
                        u2 -= a2 * fn
            if has_dt:
                u0 += -(Dt[0, 0] * v0 + Dt[0, 1] * v1 + Dt[0, 2] * v2)
                u1 += -(Dt[1, 0] * v0 + Dt[1, 1] * v1 + Dt[1, 2] * v2)
                u2 += -(Dt[2, 0] * v0 + Dt[2, 1] * v1 + Dt[2, 2] * v2)
            for hj in range(nh):   # F = K (p_goal − p) − B v at the linearised p, v; τ += J_kᵀ F
                e0, e1, e2 = q0 - qk0, q1 - qk1, q2 - qk2
                ppx = px + j00 * e0 + j01 * e1 + j02 * e2
                ppy = py + j10 * e0 + j11 * e1 + j12 * e2
                ppz = pz + j20 * e0 + j21 * e1 + j22 * e2
                wx = j00 * v0 + j01 * v1 + j02 * v2
                wy = j10 * v0 + j11 * v1 + j12 * v2
                wz = j20 * v0 + j21 * v1 + j22 * v2
                kh, bh = hands[hj, 3], hands[hj, 4]
                fx = kh * (hands[hj, 0] - ppx) - bh * wx
                fy = kh * (hands[hj, 1] - ppy) - bh * wy
                fz = kh * (hands[hj, 2] - ppz) - bh * wz
                u0 += j00 * fx + j10 * fy + j20 * fz
                u1 += j01 * fx + j11 * fy + j21 * fz
                u2 += j02 * fx + j12 * fy + j22 * fz
            # joint end stops: unilateral spring-dampers beyond the limits
            if q0 < lo0:
                u0 += ks * (lo0 - q0) - kd * min(v0, 0.0)
            elif q0 > hi0:
                u0 += ks * (hi0 - q0) - kd * max(v0, 0.0)
            if q1 < lo1:
                u1 += ks * (lo1 - q1) - kd * min(v1, 0.0)
            elif q1 > hi1:
                u1 += ks * (hi1 - q1) - kd * max(v1, 0.0)
            if q2 < lo2:
                u2 += ks * (lo2 - q2) - kd * min(v2, 0.0)
            elif q2 > hi2:
                u2 += ks * (hi2 - q2) - kd * max(v2, 0.0)
            # semi-implicit Euler: q̇ ← q̇ + h W u, q ← q + h q̇
            v0 += h * (w00 * u0 + w01 * u1 + w02 * u2)
            v1 += h * (w10 * u0 + w11 * u1 + w12 * u2)
            v2 += h * (w20 * u0 + w21 * u1 + w22 * u2)
            q0 += h * v0
            q1 += h * v1
            q2 += h * v2
        i += k
    xs[0], xs[1], xs[2], xs[3], xs[4], xs[5] = q0, q1, q2, v0, v1, v2


# --------------------------------------------------------------------- warm-up
_WARM = False


def warm_up(P: np.ndarray) -> None:
    """Compile (first run, cold cache) or load (cached) the kernel with the types the simulator uses.

    Call it in a control process's set-up, before the first deadline;
    :class:`device.backends.sim.SimulatedOmni` calls it when built with the
    compiled integrator.  Later calls return at once.  The cost is in
    docs/simulator.md.

    Parameters
    ----------
    P : ndarray
        The rigid-body parameter vector the simulator integrates
        (:func:`device.models.omni_terms.rigid_params` of its plant); the run
        is on scratch state, so only its type matters to what is compiled.
    """
    global _WARM
    if _WARM:
        return
    from device.tissue.laws import Material, Zone

    laws = [LinearLaw(100.0), CubicLaw(1e6), LinearCubicLaw(100.0, 1e6), HuntCrossleyLaw(100.0),
            TabulatedLaw(1e-3, (0.0, 0.1, 0.3))]
    zones = [Zone(f"z{i}", Material(f"m{i}", law), (0.0, 0.0), 0.01) for i, law in enumerate(laws)]
    tissue = KernelTissue([TissueSurface(point=(0.0, 0.0, 0.3), zones=zones, tangential_damping=1.0)])
    jp = joint_parameters(np.zeros(3), np.full(3, 0.01), np.full(3, -1.0), np.full(3, 1.0), 1.0, 0.1,
                          (0.1, 0.1, 0.1))
    xs = np.array([0.0, 0.3, -1.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    advance(xs, 2, 0, 10, 1e-4, P, jp, tissue.surf, tissue.zone, tissue.law, tissue.tab,
            np.zeros((1, 2, 2)), np.zeros((1, 5)))
    _WARM = True
