"""The slave's cycle compute (decode, FTO, control, encode) without Zenoh or other processes.

The live slave's code (teleop.nodes.slave.Slave: deferred master inbox, observer
update, the mode machine's law (teleop.control.modes), encode of the two stream messages), fed with encoded
master states, on the simulated Omni in lockstep, through the modes a
session spends its time in: TELEOP above the phantom, then an identify
request that runs the whole palpation (approach, press, retract) and the
re-sync.  Publishing goes to a null publisher, so the figure isolates the
Python work per cycle; compare with bench_teleop.py's live figure, timed
the same way inside the running process.

Two passes of the same session: a hot loop (as fast as the CPU allows) and
paced at 1 kHz by sleeping (cold caches after each sleep, as in the live
loop).  Percentiles per mode and overall.

Then the control part alone, in TELEOP (``Slave.cycle``: poll and decode
of the master sample, watchdog, mode machine, tracking law and clamps),
against its baseline in the same run: the bare tracking law
(``CartesianPD.step``, the arithmetic floor).  Min and median of 7 × 5000
calls; the ratio is what the wiring around the law costs.

Run: python bench/bench_slave_cycle.py [--teleop-cycles 2000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from common import machine

from device.backends.sim import SimConfig, SimulatedOmni
from device.models.by_name import make_model
from device.tissue.phantoms import get_phantom
from teleop.nodes.slave import Slave, SlaveConfig
from teleop.transport import protocol as P


class NullPublisher:
    def put(self, data: bytes) -> None:
        pass


class Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class Sample:
    """A Zenoh sample as the slave's loop sees it: a payload and the master's source id as its attachment."""

    def __init__(self, data: bytes) -> None:
        self.payload = Payload(data)
        self.attachment = SOURCE


#: the bench master's source id (a live master's is its Zenoh session id)
SOURCE = Payload(b"bench-master")


class Ring:
    """Stands in for a Zenoh subscriber with a ring channel: the slave's loop polls it."""

    def __init__(self) -> None:
        self.samples: list = []

    def try_recv(self):
        return self.samples.pop(0) if self.samples else None


class Query:
    """Stands in for a Zenoh query: keeps the reply."""

    key_expr = "bench/identify"

    def __init__(self) -> None:
        self.reply_payload = None

    def reply(self, key, payload) -> None:
        self.reply_payload = payload

    def reply_err(self, payload) -> None:
        self.reply_payload = payload

    def drop(self) -> None:
        pass


def session(teleop_cycles: int, paced: bool) -> tuple[dict[str, list], Slave]:
    surface = get_phantom("three-zones").surface(0)
    model = make_model("rigid")
    q0 = model.kinematics.ik(surface.point_at(0.0, 0.0, -0.002))   # 2 mm above zone A
    sim = SimulatedOmni(SimConfig(q0=tuple(q0)), environments=[surface])
    slave = Slave(None, P.Keys("bench"), sim, SlaveConfig(normal=tuple(surface.n)), sim=sim)
    slave.master_in.single_source = True   # as live: one master, told by each sample's source id
    slave.watchdog.arm_after = 0.0   # lockstep runs faster than real time: arm at once
    slave.watchdog.timeout = slave.watchdog.confirm = 1e9   # no master clock here: the watchdog is not under test
    null = NullPublisher()
    slave.pub_state = P.Outbox(null, P.MsgType.SLAVE_STATE)
    slave.pub_est = P.Outbox(null, P.MsgType.ESTIMATE)
    slave.pub_events = null
    master_out = P.Outbox(null, P.MsgType.MASTER_STATE)
    slave.master_source = ring = Ring()
    master = [*q0.tolist()] + [0.0] * 9
    times: dict[str, list] = {}
    tau_prev = np.zeros(3)
    query = None
    k = 0
    t0 = time.monotonic()
    with sim:
        while True:
            k += 1
            if paced:
                deadline = t0 + k * 1e-3
                now = time.monotonic()
                if deadline > now:
                    time.sleep(deadline - now)
            ring.samples.append(Sample(master_out.prepare(master)[0]))
            st = sim.read()
            c0 = time.perf_counter()
            est = slave.observer.update(st.q, tau_prev, st.t)
            if not slave.requests.empty():
                slave.handle_requests(st.t, st.q)
            tau = slave.cycle(st, est)
            c1 = time.perf_counter()
            tau_prev = sim.write(tau)
            c2 = time.perf_counter()
            msg = slave.master_used
            slave.pub_state.prepare([*st.q.tolist(), *tau_prev.tolist(), slave.f_desired])
            slave.pub_est.prepare([*est.f.tolist(), *est.v.tolist(), *est.tau_e.tolist(), *est.qd.tolist(), msg.seq, msg.t,
                                   *est.q.tolist(), *est.zeta.tolist(),
                                   *slave.machine.passivity.energies()], flags=int(est.flags) & 0xFFFF)
            dt = (c1 - c0) + (time.perf_counter() - c2)
            if k > 200:   # after the first cycles' lazy set-up
                times.setdefault(slave.mode.name, []).append(dt)
            if not slave.results.empty():
                slave.deliver_results()
            if k == teleop_cycles:
                query = Query()
                slave.requests.put(("identify", query, {"label": "A"}))
            if query is not None and query.reply_payload is not None and slave.mode == P.Mode.TELEOP:
                break
            if k > teleop_cycles + 20_000:
                raise RuntimeError(f"the palpation did not finish (mode {slave.mode.name})")
    slave.zones.close()
    return times, slave


def control_part(reps: int = 7, calls: int = 5000) -> tuple[list[float], list[float]]:
    """Per-call µs of Slave.cycle in TELEOP and of the bare law on the same state, ``reps`` times."""
    surface = get_phantom("three-zones").surface(0)
    model = make_model("rigid")
    q0 = model.kinematics.ik(surface.point_at(0.0, 0.0, -0.002))
    sim = SimulatedOmni(SimConfig(q0=tuple(q0)), environments=[surface])
    slave = Slave(None, P.Keys("bench"), sim, SlaveConfig(normal=tuple(surface.n)), sim=sim)
    slave.master_in.single_source = True   # as live: one master, told by each sample's source id
    slave.watchdog.arm_after = 0.0
    slave.watchdog.timeout = slave.watchdog.confirm = 1e9
    slave.pub_events = NullPublisher()   # the mode events of STARTING -> RESYNC -> TELEOP
    master_out = P.Outbox(NullPublisher(), P.MsgType.MASTER_STATE)
    slave.master_source = ring = Ring()
    master = [*q0.tolist()] + [0.0] * 9
    cycle_us, law_us = [], []
    with sim:
        st = sim.read()
        est = slave.observer.update(st.q, np.zeros(3), st.t)
        for _ in range(3000):      # through STARTING and RESYNC
            ring.samples.append(Sample(master_out.prepare(master)[0]))
            slave.cycle(st, est)
        if slave.mode is not P.Mode.TELEOP:
            raise RuntimeError(f"the slave did not reach TELEOP (mode {slave.mode.name})")
        law, p_d = slave.machine.law, slave.model.kinematics.fk_floats(q0)
        for _ in range(reps):
            samples = [Sample(master_out.prepare(master)[0]) for _ in range(calls)]
            t0 = time.perf_counter()
            for smp in samples:
                ring.samples.append(smp)
                slave.cycle(st, est)
            cycle_us.append((time.perf_counter() - t0) / calls * 1e6)
            t0 = time.perf_counter()
            for _ in range(calls):
                law.step(st.q, est.v, p_d)
            law_us.append((time.perf_counter() - t0) / calls * 1e6)
    slave.zones.close()
    return cycle_us, law_us


def line(name: str, t: list) -> str:
    a = np.asarray(t) * 1e6
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return f"  {name:10s} p50 {p50:6.1f} µs  p90 {p90:6.1f}  p99 {p99:6.1f}  max {a.max():7.1f}  (n {a.size})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--teleop-cycles", type=int, default=2000, help="TELEOP cycles before the identify request")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    for paced in (False, True):
        times, slave = session(args.teleop_cycles, paced)
        decode = slave.master_in.decode_timer.summary()
        print(f"slave cycle compute (decode, FTO, control, encode), {'paced at 1 kHz by sleep' if paced else 'hot loop'}:")
        for mode, t in times.items():
            print(line(mode, t))
        print(line("all", [x for t in times.values() for x in t]))
        print(f"  of which decode: p50 {decode['p50']:.1f} µs  p99 {decode['p99']:.1f}; "
              f"identifications {slave.stats['identifications']}, "
              f"aborted {slave.machine.stats['aborted_palpations'] + slave.stats['failed_identifications']}")
    cycle_us, law_us = control_part()
    c, b = min(cycle_us), min(law_us)
    print("control part in TELEOP (poll, decode, watchdog, mode machine, law, clamps) vs the bare law:")
    print(f"  Slave.cycle     min {c:6.2f} µs  median {sorted(cycle_us)[len(cycle_us) // 2]:6.2f}")
    print(f"  CartesianPD.step min {b:6.2f} µs  median {sorted(law_us)[len(law_us) // 2]:6.2f}  (baseline)")
    print(f"  ratio {c / b:.2f}")


if __name__ == "__main__":
    main()
