"""CPU of the two control processes against raw eclipse-zenoh doing their messaging, in the same run.

Three pairs of processes, run in turn (``--rounds`` times), each for ``--seconds``:

* **bare**: two processes, each a 1 kHz loop at the control loops' real-time
  priority (``teleop.transport.timing``: ``RateLoop``, ``realtime_thread``)
  that only sleeps to its deadline: what waking 1000 times a second costs.
* **raw zenoh**: two processes with the control processes' 1 kHz messaging
  and scheduling and nothing else.  The "master" puts one sample the size of
  a MASTER_STATE per period with a 32-byte attachment (the master's source
  id), the "slave" one the size of an ESTIMATE and one
  the size of a SLAVE_STATE (best effort, DROP, as palpate's streams); each
  polls a ring channel (64) for the other's samples every period, as the
  loops do.  The loop thread at SCHED_FIFO 10, Zenoh's threads at FIFO 5,
  a 100 µs GIL switch interval, gc frozen: palpate's own settings.  This is
  the floor under palpate's messaging in two Python processes.
* **palpate**: ``palpate master`` and ``palpate slave`` (simulated Omnis, the
  slave in TELEOP above the three-zone phantom, the master's hand at rest):
  the framework's loops with the simulated physics, the observer, control,
  passivity, the codec, the 100 Hz truth stream and the 20 Hz status.

CPU: each process's user + system time (every thread: ``getrusage``), in
cores: for the raw and bare pairs over their loop once linked; for palpate
its loops' own ``cpu`` statistic, which also spans the device's opening,
the warm-up and the wait for the peer (about 0.06 CPU s, 0.004 core over
15 s: within the rounds' spread).  The machine's steal is printed with each pair.
The issue-19 target is master + slave ≤ 0.5 core on the slow machine class
(2.5× this one's ``sum(range(10**7))`` time): compare it with the floor.

Run: python bench/bench_cpu.py [--seconds 15] [--rounds 2] [--json FILE]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import machine

from teleop.transport import protocol as P
from teleop.transport.session import ZenohOptions, free_port
from teleop.transport.timing import (
    CpuMeter,
    RateLoop,
    machine_times,
    prepare_realtime_process,
    realtime_thread,
    service_threads_priority,
    steal_fraction,
)


class _Null:
    def put(self, data: bytes) -> None:
        pass


def message_size(kind: P.MsgType, n: int) -> int:
    """Bytes of an encoded message of ``kind`` with ``n`` values (the wire size palpate sends)."""
    data, _, _ = P.Outbox(_Null(), kind).prepare([0.0] * n)
    return len(data)


#: the 1 kHz samples each side puts per period
SIZES = {"master": (message_size(P.MsgType.MASTER_STATE, P.COUNTS[P.MsgType.MASTER_STATE]),),
         "slave": (message_size(P.MsgType.ESTIMATE, P.COUNTS[P.MsgType.ESTIMATE]),
                   message_size(P.MsgType.SLAVE_STATE, P.COUNTS[P.MsgType.SLAVE_STATE]))}
#: the master's samples carry its source id (its Zenoh session id) as their attachment
ATTACHMENT_BYTES = 32


def peer(kind: str, role: str, listen: str, connect: str, key: str, seconds: float) -> None:
    """One process of a bare or raw pair: print its CPU (JSON) after ``seconds`` of 1 kHz loop."""
    prepare_realtime_process()
    if kind == "bare":
        sched = realtime_thread()
        gc.freeze()
        meter, loop = CpuMeter(), RateLoop(1e-3)
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            loop.wait()
        print(json.dumps({"cpu": meter.summary(), "scheduling": sched, "received": 0}), flush=True)
        return
    import zenoh

    other = "slave" if role == "master" else "master"
    with zenoh.open(ZenohOptions("peer", (listen,), (connect,)).config()) as s:
        stream = {"congestion_control": zenoh.CongestionControl.DROP, "reliability": zenoh.Reliability.BEST_EFFORT}
        pubs = [s.declare_publisher(f"{key}/{role}/{i}", **stream) for i in range(len(SIZES[role]))]
        sub = s.declare_subscriber(f"{key}/{other}/0", zenoh.handlers.RingChannel(64))
        payloads = [bytes(n) for n in SIZES[role]]
        attachment = zenoh.ZBytes(bytes(ATTACHMENT_BYTES)) if role == "master" else None
        sched = realtime_thread()
        service = service_threads_priority()
        gc.collect()
        gc.freeze()
        loop = RateLoop(1e-3)
        t_wait = time.monotonic() + 20.0
        while sub.try_recv() is None:       # the pair is linked: start counting
            loop.wait()
            for pub, data in zip(pubs, payloads):
                pub.put(data, attachment=attachment)
            if time.monotonic() > t_wait:
                raise SystemExit(f"raw {role}: no sample from the {other} in 20 s")
        meter, received = CpuMeter(), 0
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            loop.wait()
            while sub.try_recv() is not None:
                received += 1
            for pub, data in zip(pubs, payloads):
                pub.put(data, attachment=attachment)
        cpu = meter.summary()
        # a few more periods so the other side's last window still gets samples
        for _ in range(500):
            loop.wait()
            for pub, data in zip(pubs, payloads):
                pub.put(data, attachment=attachment)
    print(json.dumps({"cpu": cpu, "scheduling": f"{sched}; {service}", "received": received}), flush=True)


def run_pair(kind: str, seconds: float) -> dict:
    """A bare or raw pair: both processes' CPU summaries."""
    key = f"bench/cpu{os.getpid()}x{time.monotonic_ns() % 10**6}"
    a, b = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    me = [sys.executable, __file__, "--peer", kind]
    procs = {"master": subprocess.Popen([*me, "master", a, b, key, str(seconds)], stdout=subprocess.PIPE, text=True),
             "slave": subprocess.Popen([*me, "slave", b, a, key, str(seconds)], stdout=subprocess.PIPE, text=True)}
    out = {}
    try:
        for role, p in procs.items():
            try:
                text, _ = p.communicate(timeout=seconds + 60)
            except subprocess.TimeoutExpired:
                raise SystemExit(f"{kind} {role} did not finish") from None
            if p.returncode != 0:
                raise SystemExit(f"{kind} {role} failed with status {p.returncode}")
            out[role] = json.loads(text.strip().splitlines()[-1])
    finally:
        for p in procs.values():   # a failed peer leaves the other one waiting: never leave it running
            if p.poll() is None:
                p.kill()
                p.wait()
    return out


def run_palpate(seconds: float, seed: int) -> dict:
    """``palpate master`` and ``palpate slave`` in TELEOP for ``seconds``: their ``cpu`` statistics."""
    from teleop.nodes.launcher import LaunchFile, ProcessSpec, Supervisor

    name = f"cpu-{os.getpid()}-{time.monotonic_ns() % 10**6}"
    with tempfile.TemporaryDirectory() as tmp:
        dur = ["--duration", f"{seconds:g}"]
        lf = LaunchFile("bench-cpu", name, "127.0.0.1", False, [
            ProcessSpec("master", ["master", "--device", "sim", *dur, "--stats", "{run_dir}/master.json"]),
            ProcessSpec("slave", ["slave", "--device", "sim", "--phantom", "three-zones", *dur, "--stats",
                                  "{run_dir}/slave.json"]),
        ])
        with open(Path(tmp) / "session.log", "w") as log:
            sup = Supervisor(lf, run_dir=tmp, session=name, seed=seed, stream=log)
            sup.start()
            rc = sup.wait(timeout=seconds + 120)
        if rc != 0:
            raise SystemExit(f"palpate pair ended with status {rc}; log: {(Path(tmp) / 'session.log').read_text()[-2000:]}")
        out = {}
        for role in ("master", "slave"):
            st = json.loads((Path(tmp) / f"{role}.json").read_text())
            out[role] = {"cpu": st["cpu"], "scheduling": f"{st['scheduling']}; {st['service_threads']}",
                         "trips": st.get("watchdog_trips"), "mode": st.get("final_mode")}
        return out


def line(kind: str, r: dict, steal: float | None) -> tuple[str, float]:
    m, s = r["master"]["cpu"], r["slave"]["cpu"]
    total = m["cores"] + s["cores"]
    st = "n/a" if steal is None else f"{100 * steal:.1f} %"
    return (f"  {kind:10s} master {m['cores']:.3f} (loop {m['loop_thread_cores']:.3f}, other threads "
            f"{m['other_threads_cores']:.3f})  slave {s['cores']:.3f} (loop {s['loop_thread_cores']:.3f}, other "
            f"{s['other_threads_cores']:.3f})  sum {total:.3f} cores; steal {st}"), total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="length of each pair's loop (default 15)")
    ap.add_argument("--rounds", type=int, default=2, help="times each pair runs, in turn (default 2)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write every figure to this file")
    ap.add_argument("--peer", nargs=6, metavar=("KIND", "ROLE", "LISTEN", "CONNECT", "KEY", "SECONDS"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.peer:
        kind, role, listen, connect, key, seconds = args.peer
        peer(kind, role, listen, connect, key, float(seconds))
        return
    print(f"machine: {machine()}")
    print(f"1 kHz samples per period: master {SIZES['master']} bytes, slave {SIZES['slave']} bytes")
    results: dict[str, list] = {"bare": [], "raw": [], "palpate": []}
    for k in range(args.rounds):
        print(f"round {k + 1}/{args.rounds} ({args.seconds:g} s each):", flush=True)
        for kind in ("bare", "raw", "palpate"):
            t0 = machine_times()
            r = run_pair(kind, args.seconds) if kind != "palpate" else run_palpate(args.seconds, args.seed)
            steal = steal_fraction(t0, machine_times())
            text, total = line(kind, r, steal)
            print(text, flush=True)
            results[kind].append({"master": r["master"], "slave": r["slave"], "sum": total, "steal": steal})
    summary = {kind: [x["sum"] for x in v] for kind, v in results.items()}
    print("master + slave, cores (min–max over rounds):")
    for kind, sums in summary.items():
        print(f"  {kind:10s} {min(sums):.3f}–{max(sums):.3f}")
    raw, pal = min(summary["raw"]), min(summary["palpate"])
    print(f"palpate / raw zenoh: {pal / raw:.2f} (best rounds); palpate above the raw floor: {pal - raw:.3f} cores")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
