"""The slave's cycle compute in a hot loop, without Zenoh or other processes.

Same code as the live slave (observer update, mode law, encode of the two
stream messages), fed with master states decoded by the real Inbox, on the
simulated Omni in lockstep.  Publishing goes to a null publisher, so the
figure isolates the Python work per cycle; compare with bench_teleop.py's
live figure, measured in the same way inside the running process.

Run: python bench/bench_slave_cycle.py [--cycles 5000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from common import machine
from device.models import make_model
from device.sim import SimConfig, SimulatedOmni
from teleop import protocol as P
from teleop.scenarios import get_phantom
from teleop.slave import Slave, SlaveConfig
from teleop.timing import Samples


class NullPublisher:
    def put(self, data: bytes) -> None:
        pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=5000)
    args = ap.parse_args()
    print(f"machine: {machine()}")
    surface = get_phantom("three-zones").surface(0)
    model = make_model("rigid")
    q0 = model.kinematics.ik(surface.point_at(0, 0, -0.02))
    sim = SimulatedOmni(SimConfig(q0=tuple(q0)), environments=[surface])
    slave = Slave(None, P.Keys("bench"), sim, SlaveConfig(), sim=sim)
    slave.watchdog.arm_after = 0.0   # lockstep runs faster than real time: arm at once, reach TELEOP
    null = NullPublisher()
    slave.pub_state = P.Outbox(null, P.MsgType.SLAVE_STATE)
    slave.pub_est = P.Outbox(null, P.MsgType.ESTIMATE)
    slave.pub_events = null
    compute = Samples()
    paced = Samples()
    tau_prev = np.zeros(3)
    with sim:
        for k in range(args.cycles):
            slave.master_in.on_bytes(P.encode(P.MsgType.MASTER_STATE, k, P.now(), [*q0, 0, 0, 0, 0, 0, 0]))
            st = sim.read()
            c0 = time.perf_counter()
            est = slave.observer.update(st.q, tau_prev, st.t)
            tau = slave.cycle(st, est)
            c1 = time.perf_counter()
            tau_prev = sim.write(tau)
            c2 = time.perf_counter()
            slave.pub_state.send([*st.q.tolist(), *tau_prev.tolist(), slave.f_desired])
            slave.pub_est.send([*est.f.tolist(), *est.v.tolist(), *est.tau_e.tolist(), *est.qd.tolist(), 0.0, 0.0,
                                *est.q.tolist(), *est.zeta.tolist()])
            if k >= 500:
                compute.add((c1 - c0) + (time.perf_counter() - c2))
        # the same cycles paced at 1 kHz by sleeping (no other process, no Zenoh)
        t0 = time.monotonic()
        for k in range(args.cycles, args.cycles + 3000):
            deadline = t0 + (k - args.cycles + 1) * 1e-3
            now = time.monotonic()
            if deadline > now:
                time.sleep(deadline - now)
            slave.master_in.on_bytes(P.encode(P.MsgType.MASTER_STATE, k, P.now(), [*q0, 0, 0, 0, 0, 0, 0]))
            st = sim.read()
            c0 = time.perf_counter()
            est = slave.observer.update(st.q, tau_prev, st.t)
            tau = slave.cycle(st, est)
            slave.pub_est.prepare([*est.f.tolist(), *est.v.tolist(), *est.tau_e.tolist(), *est.qd.tolist(), 0.0, 0.0,
                                   *est.q.tolist(), *est.zeta.tolist()])
            paced.add(time.perf_counter() - c0)
            tau_prev = sim.write(tau)
    for name, smp in (("hot loop", compute), ("paced at 1 kHz by sleep", paced)):
        s = smp.summary()
        print(f"slave cycle compute, {name} (mode {slave.mode.name}): p50 {s['p50']:.1f} µs  p90 {s['p90']:.1f}  "
              f"p99 {s['p99']:.1f}  max {s['max']:.1f}  (n {s['n']})")


if __name__ == "__main__":
    main()
