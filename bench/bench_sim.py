"""Simulated Omni in lockstep: real-time factor at 1 kHz with 10 physics sub-steps.

Scenarios: free motion (gravity compensation and a slow Cartesian move) and
palpation in contact (pressing a Dragon Skin 30 zone with ~1 N under a
Cartesian PD).  Only the device's read()+write() time is counted (the
controller's own cost is excluded).  Baseline in the same run: a bare loop of
Pinocchio ABA calls, one per sub-step — the floor of any Python simulator that
calls Pinocchio at every sub-step.

Run: python bench/bench_sim.py [--seconds 5]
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per scenario")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    base = baseline(args.seconds)
    print(f"baseline: bare Pinocchio ABA loop, 10 calls per ms: {base:6.1f}x real time")
    for integ in ("frozen", "aba"):
        for contact in (False, True):
            x = run(integ, contact, args.seconds)
            name = "palpation (in contact)" if contact else "free motion"
            print(f"sim {integ:6s} {name:24s}: {x:6.1f}x real time  (ratio to baseline {x / base:.2f})")


if __name__ == "__main__":
    main()
