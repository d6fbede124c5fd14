"""``palpate sim-demo``: the simulated Omni presses one tissue zone and reports.

A deliberately simple controller: the tracking law of teleop.control.tracking,
Cartesian PD towards a setpoint with gravity compensation,
τ = g(q) + Jᵀ(K (p_d − p) − D v̂), applied unclamped (the demo shows what the
tissue does under a commanded depth), with v̂ = J q̂̇ and q̂̇ from a filtered
difference of the quantised joint positions (no observer).  The setpoint moves above the
zone, descends at constant speed to a set depth below the nominal surface,
holds, and lifts off.  The peak contact force and indentation printed at the
end come from the simulator's ground truth (reporting only: the controller
never sees it).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from device.backends.sim import SimConfig, SimulatedOmni
from device.tissue.laws import TissueSurface, Zone
from device.tissue.materials import get_material, list_materials
from estimation.observers.differentiator import FilteredDifferentiator
from teleop.control.tracking import cartesian_pd


def press(
    material: str = "dragon-skin-30",
    depth: float = 3e-3,
    hold: float = 1.0,
    speed: float = 5e-3,
    stiffness: float = 300.0,
    damping: float = 3.0,
    seed: int = 0,
) -> dict:
    """Run one press in lockstep; returns a summary dictionary (SI units)."""
    surface = TissueSurface(
        point=(0.18, 0.0, 0.03), normal=(0, 0, -1), zones=[Zone("zone-1", get_material(material), (0, 0), 0.02)], seed=seed
    )
    sim = SimulatedOmni(SimConfig(seed=seed), environments=[surface])
    kin, plant = sim.kinematics, sim.plant
    n = surface.n
    above = surface.point_at(0.0, 0.0, -5e-3)
    bottom = surface.point_at(0.0, 0.0, depth)
    dt = sim.period
    diff = FilteredDifferentiator(dt, omega=80.0)
    phases = []
    t_descend = float(np.linalg.norm(bottom - above)) / speed
    # (name, duration, start point, end point)
    plan = [
        ("approach", 1.0, None, above),
        ("descend", t_descend, above, bottom),
        ("hold", hold, bottom, bottom),
        ("lift", t_descend, bottom, above),
    ]
    peak_f = peak_delta = 0.0
    t_contact = 0.0
    max_torque = np.zeros(3)
    wall = time.perf_counter()
    with sim:
        p_start = kin.fk(sim.read().q)
        for name, duration, a, b in plan:
            a = p_start if a is None else a
            steps = max(1, int(round(duration / dt)))
            for k in range(steps):
                s = (k + 1) / steps
                p_d = a + (b - a) * s
                st = sim.read()
                qd_hat = diff.update(st.q)
                p, J = kin.fk_and_J_floats(st.q)
                v_hat = np.asarray(J) @ qd_hat                                   # v̂ = J q̂̇
                tau, _, _ = cartesian_pd(p, J, plant.g(st.q).tolist(), v_hat, p_d, stiffness, damping,
                                         absolute_limit=None)                    # g + Jᵀ (K (p_d − p) − D v̂)
                applied = sim.write(tau)
                max_torque = np.maximum(max_torque, np.abs(applied))
                truth = sim.ground_truth()
                fn = float(n @ truth.force_on_env)
                if fn > 0:
                    t_contact += dt
                if fn > peak_f:
                    peak_f = fn
                if truth.contact is not None and truth.contact.delta > peak_delta:
                    peak_delta = truth.contact.delta
            phases.append({"phase": name, "end_time_s": round(sim.t, 4)})
    wall = time.perf_counter() - wall
    return {
        "material": material,
        "law": surface.laws[0].to_dict(),
        "commanded_depth_m": depth,
        "peak_normal_force_N": peak_f,
        "peak_indentation_m": peak_delta,
        "time_in_contact_s": t_contact,
        "simulated_time_s": sim.t,
        "wall_time_s": wall,
        "real_time_factor": sim.t / wall,
        "max_abs_torque_Nm": max_torque.tolist(),
        "phases": phases,
    }


def add_sim_demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--material", default="dragon-skin-30", help=f"tissue material (one of: {', '.join(list_materials())})")
    p.add_argument("--depth", type=float, default=3.0, help="setpoint depth below the nominal surface, mm (default 3)")
    p.add_argument("--hold", type=float, default=1.0, help="hold time at depth, s (default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the per-trial material variability")
    p.add_argument("--json", metavar="FILE", help="also write the summary as JSON")


def run_sim_demo(args: argparse.Namespace) -> int:
    if not 0.0 < args.depth <= 10.0:
        raise SystemExit("palpate sim-demo: error: --depth must be in (0, 10] mm")
    out = press(material=args.material, depth=args.depth * 1e-3, hold=args.hold, seed=args.seed)
    print(f"simulated Omni pressed {out['material']} ({out['law']['kind']} law) to a setpoint {args.depth:.1f} mm deep:")
    print(f"  peak normal force   {out['peak_normal_force_N']:.3f} N")
    print(f"  peak indentation    {out['peak_indentation_m'] * 1e3:.3f} mm")
    print(f"  time in contact     {out['time_in_contact_s']:.3f} s of {out['simulated_time_s']:.3f} s simulated")
    print(f"  wall time           {out['wall_time_s']:.3f} s ({out['real_time_factor']:.1f}x real time)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
        print(f"  summary written to  {args.json}")
    return 0
