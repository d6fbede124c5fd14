"""Simulated Omni in lockstep: real-time factor at 1 kHz with 10 physics sub-steps.

Scenarios: free motion (gravity compensation and a slow Cartesian move) and
palpation in contact (pressing a Dragon Skin 30 zone with ~1 N under a
Cartesian PD).  Only the device's read()+write() time is counted (the
controller's own cost is excluded).  Baseline in the same run: a bare loop of
Pinocchio ABA calls, one per sub-step — the floor of any Python simulator that
calls Pinocchio at every sub-step.  Each figure is the best of ``--repeat``
runs, the runs of all rows interleaved (a loaded machine slows every row alike).

``--substeps-study`` instead measures the integration error of the compiled
integrator with 5, 10 and 20 sub-steps against the ``aba`` reference with 10
and with 40 (docs/simulator.md, "Sub-steps").

Run: python bench/bench_sim.py [--seconds 5] [--repeat 3] [--substeps-study]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pinocchio as pin

from common import machine
from device.tissue.materials import get_material
from device.backends.sim import SimConfig, SimulatedOmni
from device.tissue.laws import TissueSurface, Zone

INTEGRATORS = ("compiled", "frozen", "aba")


def run(integrator: str, contact: bool, seconds: float) -> float:
    surf = TissueSurface(point=(0.18, 0, 0.0302), zones=[Zone("z", get_material("dragon-skin-30"), (0, 0), 0.03)])
    sim = SimulatedOmni(SimConfig(integrator=integrator), environments=[surf] if contact else [])
    kin, plant = sim.kinematics, sim.plant
    spent = 0.0
    with sim:
        q_prev = sim.read().q
        p0 = kin.fk(q_prev)
        for k in range(int(seconds / sim.period)):
            c = time.perf_counter()
            st = sim.read()
            spent += time.perf_counter() - c
            p, J = kin.fk_and_J(st.q)
            v = J @ (st.q - q_prev) / sim.period
            q_prev = st.q
            target = p0 + (np.array([0, 0.02 * np.sin(k * 1e-3), 0]) if not contact else 0)
            f = 200.0 * (target - p) - 4.0 * v
            if contact:
                f[2] = -1.0
            tau = plant.g(st.q) + J.T @ f
            c = time.perf_counter()
            sim.write(tau)
            spent += time.perf_counter() - c
        if contact:
            assert sim.ground_truth().contact.f_normal > 0.5, "the contact scenario lost contact"
    return seconds / spent


def baseline(seconds: float) -> float:
    sim = SimulatedOmni(SimConfig())
    pm, pd = sim.plant.pin_model, sim.plant.pin_model.createData()
    q, v, tau = np.array([0.0, 0.45, -1.55]), np.zeros(3), np.zeros(3)
    n = int(seconds / 1e-3) * 10
    c = time.perf_counter()
    for _ in range(n):
        pin.aba(pm, pd, q, v, tau)
    return seconds / (time.perf_counter() - c)


# ------------------------------------------------------------------ sub-step study
def press_trajectory(integrator: str, substeps: int, material: str, seconds: float = 1.5) -> np.ndarray:
    """Approach, tap and a 0.5–2.5 N sinusoidal press at 2 Hz; rows (p (m), F_e (N)) per period, exact q."""
    surf = TissueSurface(point=(0.18, 0, 0.0302), zones=[Zone("z", get_material(material), (0, 0), 0.03)])
    sim = SimulatedOmni(SimConfig(integrator=integrator, substeps=substeps, encoder_resolution=(0, 0, 0),
                                  dac_bits=None, q0=tuple(SimulatedOmni().kinematics.ik(np.array([0.18, 0.0, 0.034])))),
                        environments=[surf])
    kin, plant = sim.kinematics, sim.plant
    out = []
    with sim:
        q_prev = sim.read().q
        p0 = kin.fk(q_prev)
        for k in range(int(seconds / sim.period)):
            t = k * sim.period
            q = sim.read().q
            p, J = kin.fk_and_J(q)
            v = J @ (q - q_prev) / sim.period
            q_prev = q
            f = 200.0 * (p0 - p) - 4.0 * v
            # 0.2 s free fall onto the tissue under 1.5 N (a tap), then 1.5 ± 1 N at 2 Hz
            f[2] = -1.5 if t < 0.5 else -(1.5 + np.sin(2 * np.pi * 2.0 * (t - 0.5)))
            sim.write(plant.g(q) + J.T @ f)
            gt = sim.ground_truth()
            out.append(np.r_[gt.p, gt.force_on_env])
    return np.array(out)


def free_trajectory(integrator: str, substeps: int, seconds: float = 1.0) -> np.ndarray:
    """A 2 cm, 2 Hz lateral swing under a Cartesian PD and a virtual hand; rows p (m) per period."""
    from device.backends.hand import HandImpedance

    sim = SimulatedOmni(SimConfig(integrator=integrator, substeps=substeps, encoder_resolution=(0, 0, 0), dac_bits=None),
                        environments=[HandImpedance(goal=(0.17, 0.02, 0.06))])
    kin, plant = sim.kinematics, sim.plant
    out = []
    with sim:
        q_prev = sim.read().q
        p0 = kin.fk(q_prev)
        for k in range(int(seconds / sim.period)):
            q = sim.read().q
            p, J = kin.fk_and_J(q)
            v = J @ (q - q_prev) / sim.period
            q_prev = q
            target = p0 + np.array([0.0, 0.02 * np.sin(2 * np.pi * 2.0 * k * sim.period), 0.0])
            sim.write(plant.g(q) + J.T @ (300.0 * (target - p) - 5.0 * v))
            out.append(sim.ground_truth().p)
    return np.array(out)


def substeps_study() -> None:
    print("sub-step study: max |Δp| (µm) and max |ΔF_e| (mN) against aba with 40 and with 10 sub-steps")
    for material in ("dragon-skin-30", "EF50_0T", "ecoflex-gel"):
        ref40 = press_trajectory("aba", 40, material)
        ref10 = press_trajectory("aba", 10, material)
        for integ, n in (("aba", 10), ("compiled", 20), ("compiled", 10), ("compiled", 5), ("compiled", 2)):
            run_ = ref10 if (integ, n) == ("aba", 10) else press_trajectory(integ, n, material)
            row = []
            for ref in (ref40, ref10):
                row.append(1e6 * np.max(np.abs(run_[:, :3] - ref[:, :3])))
                row.append(1e3 * np.max(np.abs(run_[:, 3:] - ref[:, 3:])))
            print(f"  press {material:15s} {integ:8s} {n:2d} sub-steps: vs aba/40 {row[0]:7.3f} µm {row[1]:7.2f} mN"
                  f" | vs aba/10 {row[2]:7.3f} µm {row[3]:7.2f} mN   (peak F {np.max(np.abs(run_[:, 5])):.2f} N)")
    ref40 = free_trajectory("aba", 40)
    ref10 = free_trajectory("aba", 10)
    for integ, n in (("aba", 10), ("compiled", 20), ("compiled", 10), ("compiled", 5), ("compiled", 2)):
        run_ = ref10 if (integ, n) == ("aba", 10) else free_trajectory(integ, n)
        print(f"  free swing + hand      {integ:8s} {n:2d} sub-steps: vs aba/40 "
              f"{1e6 * np.max(np.abs(run_ - ref40)):7.3f} µm | vs aba/10 {1e6 * np.max(np.abs(run_ - ref10)):7.3f} µm")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per scenario")
    ap.add_argument("--repeat", type=int, default=3, help="runs per row (the best is reported)")
    ap.add_argument("--substeps-study", action="store_true", help="integration error against sub-steps instead")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    if args.substeps_study:
        substeps_study()
        return
    rows = [(integ, contact) for integ in INTEGRATORS for contact in (False, True)]
    best = {row: 0.0 for row in rows}
    base = 0.0
    for _ in range(args.repeat):
        base = max(base, baseline(args.seconds))
        for row in rows:
            best[row] = max(best[row], run(*row, args.seconds))
    print(f"baseline: bare Pinocchio ABA loop, 10 calls per ms: {base:6.1f}x real time")
    for integ, contact in rows:
        x = best[integ, contact]
        name = "palpation (in contact)" if contact else "free motion"
        print(f"sim {integ:8s} {name:24s}: {x:6.1f}x real time  (ratio to baseline {x / base:.2f}, "
              f"{1e6 * 1e-3 / x:5.1f} µs per 1 ms period)")


if __name__ == "__main__":
    main()
