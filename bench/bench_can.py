"""CAN Omni over python-can's virtual bus with emulated MIT drives: cycle time and fault detection.

One cycle = ``read()`` + ``write(tau)`` of :class:`device.backends.can.omni.CanOmni`:
3 torque commands out, 3 replies in, through python-can's ``virtual``
interface to :class:`device.backends.can.emulator.MotorEmulator` (which decodes the
commands, steps the simulated Omni one period and encodes the replies).
Only the device calls are timed (the gravity-compensation torque is computed
outside the timer).  Two emulator modes:

- stepped: the drives answer inside the host's ``send`` (one thread);
  reported also as host-only time (the emulator's own time subtracted), the
  part a real bus leaves on the host;
- threaded: the drives answer from a second thread (two GIL hand-offs per frame).

Baselines in the same run, same modes: a bare python-can virtual bus moving
the same 3 + 3 frames (8-byte out, 6-byte back) with no protocol work, no
physics.  Then the fault-detection times of each injected fault (20 ms reply
timeout, threaded drives, garbage collector paused while timing).

Run: python bench/bench_can.py [--cycles 20000]
"""

from __future__ import annotations

import argparse
import gc
import threading
import time
import uuid

import can
import numpy as np

from common import machine, percentiles
from device.backends.can import CanConfig, CanOmni, MitLimits
from device.backends.can.emulator import MotorEmulator
from device.errors import DeviceFaultError

TARGET_P99_US = 300.0
CMD = bytes(8)
REPLY = bytes.fromhex("01 80 00 80 08 00")


def _config(**kw) -> CanConfig:
    base = dict(interface="virtual", channel=f"bench-{uuid.uuid4().hex}", models=("omni", "omni", "omni"),
                limits=(MitLimits(t_min=-1.0, t_max=1.0),) * 3, reply_timeout_ms=200.0)
    base.update(kw)
    return CanConfig(**base)


def baseline(cycles: int, threaded: bool) -> list[float]:
    """3 frames out and 3 back on a bare virtual bus; the responder inline or in a thread."""
    ch = f"bench-{uuid.uuid4().hex}"
    host = can.Bus(interface="virtual", channel=ch)
    peer = can.Bus(interface="virtual", channel=ch)
    stop = threading.Event()

    def echo() -> None:
        while not stop.is_set():
            m = peer.recv(0.005)
            if m is not None:
                peer.send(can.Message(arbitration_id=0, data=REPLY, is_extended_id=False))

    th = threading.Thread(target=echo, daemon=True) if threaded else None
    if th:
        th.start()
    out = []
    try:
        for _ in range(cycles):
            c = time.perf_counter()
            for i in (1, 2, 3):
                host.send(can.Message(arbitration_id=i, data=CMD, is_extended_id=False))
                if not threaded:
                    peer.recv(0.0)
                    peer.send(can.Message(arbitration_id=0, data=REPLY, is_extended_id=False))
            for _ in range(3):
                host.recv(0.2)
            out.append(time.perf_counter() - c)
    finally:
        stop.set()
        if th:
            th.join()
        host.shutdown()
        peer.shutdown()
    return out


def can_cycles(cycles: int, threaded: bool) -> tuple[list[float], list[float]]:
    """(cycle times, emulator time within each cycle), s."""
    cfg = _config()
    emu = MotorEmulator(cfg, threaded=threaded)
    dev = CanOmni(cfg, bus_factory=emu.open_host_bus)
    g = emu.sim.plant.g
    total, inside = [], []
    with dev:
        for _ in range(cycles):
            b0 = emu.busy_s
            c = time.perf_counter()
            st = dev.read()
            spent = time.perf_counter() - c
            tau = g(st.q)
            c = time.perf_counter()
            dev.write(tau)
            spent += time.perf_counter() - c
            total.append(spent)
            inside.append(emu.busy_s - b0)
    return total, inside


def fault_detection(trials: int) -> dict[str, list[float]]:
    """Seconds from the write() that meets an injected fault to its DeviceFaultError."""
    out: dict[str, list[float]] = {}
    for fault in ("drop", "wrong_id", "bad_length", "garbage", "motor_error", "bus_off"):
        times = []
        for k in range(trials):
            cfg = _config(reply_timeout_ms=20.0)
            emu = MotorEmulator(cfg, threaded=True, reply_length=8, seed=k)
            dev = CanOmni(cfg, bus_factory=emu.open_host_bus)
            with dev:
                dev.write(np.zeros(3))
                emu.inject(fault, joint=k % 3)
                gc.collect()
                gc.disable()
                try:
                    c = time.monotonic()
                    try:
                        dev.write(np.zeros(3))
                    except DeviceFaultError:
                        times.append(time.monotonic() - c)
                finally:
                    gc.enable()
        out[fault] = times
    return out


def _row(name: str, samples, base=None) -> str:
    p = percentiles(samples)
    ratio = f"  (p50 ratio to baseline {p['p50'] / base['p50']:.2f}, p99 {p['p99'] / base['p99']:.2f})" if base else ""
    return f"{name:44s} p50 {p['p50']:7.1f}  p90 {p['p90']:7.1f}  p99 {p['p99']:7.1f} µs{ratio}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=20000, help="timed cycles per scenario")
    ap.add_argument("--trials", type=int, default=6, help="trials per injected fault")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    print(f"python-can {can.__version__}, {args.cycles} cycles per scenario, 3 drives, 1 kHz lockstep physics")
    for threaded in (False, True):
        mode = "threaded" if threaded else "stepped"
        baseline(500, threaded)
        can_cycles(500, threaded)  # warm-up
        base_samples = baseline(args.cycles, threaded)
        base = percentiles(base_samples)
        print(_row(f"baseline, bare virtual bus 3+3 frames ({mode})", base_samples))
        total, inside = can_cycles(args.cycles, threaded)
        print(_row(f"CanOmni read+write, emulated drives ({mode})", total, base))
        if not threaded:
            host = np.asarray(total) - np.asarray(inside)
            print(_row("  of which host only (emulator time removed)", host, base))
            print(_row("  of which emulated drives + physics", inside))
        p99 = percentiles(total)["p99"]
        verdict = "met" if p99 <= TARGET_P99_US else "NOT met"
        print(f"  target p99 ≤ {TARGET_P99_US:.0f} µs ({mode}): {verdict} ({p99:.1f} µs)")
    print("fault detection, reply timeout 20 ms (ms from the write that meets the fault):")
    for fault, times in fault_detection(args.trials).items():
        ms = np.asarray(times) * 1e3
        print(f"  {fault:12s} detected {len(ms)}/{args.trials}: min {ms.min():6.2f}  median {np.median(ms):6.2f}  max {ms.max():6.2f}")


if __name__ == "__main__":
    main()
