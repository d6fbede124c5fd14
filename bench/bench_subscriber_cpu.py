"""CPU a process spends on the master's 1 kHz state stream, by how it takes the samples.

A publisher process sends MASTER_STATE messages at 1 kHz (absolute
deadlines, as the master does); a subscriber process takes them for
``--seconds`` in one of three ways and reports its own CPU time
(``resource.getrusage(RUSAGE_SELF)``: every thread, Zenoh's included),
while its main thread does what the virtual operator does (wakes every
5 ms):

- ``callback``: a Python callback decodes every sample into an Inbox
  (the operator before: 1000 callbacks a second);
- ``ring``: a ``RingChannel(1)`` subscriber, the newest sample taken every
  5 ms by the main thread (200 polls a second, one decode each);
- ``none``: no subscriber (the operator between touches now); the
  publisher then has no remote subscriber and sends nothing.

The publisher's CPU is reported too (what the master spends sending to
this subscriber).  Peers on loopback, multicast scouting off.

Run: python bench/bench_subscriber_cpu.py [--seconds 20] [--repeat 2]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

from common import machine


def cpu_self() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def publisher(listen: str, seconds: float, session: str) -> None:
    import zenoh

    from teleop.transport import protocol as P
    from teleop.transport.session import ZenohOptions

    with zenoh.open(ZenohOptions("peer", (listen,), ()).config()) as z:
        pub = P.Outbox(z.declare_publisher(P.Keys(session).master_state,
                                           congestion_control=zenoh.CongestionControl.DROP), P.MsgType.MASTER_STATE)
        values = [0.1] * 9
        t_next = time.monotonic()
        t_end = t_next + seconds
        c0, w0 = cpu_self(), time.monotonic()
        while t_next < t_end:
            pub.send(values)
            t_next += 1e-3
            time.sleep(max(0.0, t_next - time.monotonic()))
        print(json.dumps({"cpu_cores": (cpu_self() - c0) / (time.monotonic() - w0)}))


def subscriber(connect: str, seconds: float, session: str, how: str) -> None:
    import zenoh

    from teleop.transport import protocol as P
    from teleop.transport.session import ZenohOptions, free_port

    with zenoh.open(ZenohOptions("peer", (f"tcp/127.0.0.1:{free_port()}",), (connect,)).config()) as z:
        inbox = P.Inbox(P.MsgType.MASTER_STATE)
        key = P.Keys(session).master_state
        sub = None
        if how == "callback":
            sub = z.declare_subscriber(key, inbox.on_sample)
        elif how == "ring":
            sub = z.declare_subscriber(key, zenoh.handlers.RingChannel(1))
        time.sleep(1.0)                           # connected and declared
        n0 = inbox.stats.received
        c0, w0 = cpu_self(), time.monotonic()
        t_end = w0 + seconds
        while time.monotonic() < t_end:
            if how == "ring":
                inbox.poll(sub)
            inbox.latest()
            time.sleep(0.005)
        wall = time.monotonic() - w0
        print(json.dumps({"cpu_cores": (cpu_self() - c0) / wall, "decoded_per_s": (inbox.stats.received - n0) / wall}))


def run_pair(how: str, seconds: float) -> tuple[dict, dict]:
    from teleop.transport.session import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    session = f"subcpu{int(time.time() * 1e3) % 10**8}"
    pub = subprocess.Popen([sys.executable, __file__, "--role", "pub", "--endpoint", ep, "--session", session,
                            "--seconds", str(seconds + 3.0)], stdout=subprocess.PIPE, text=True)
    time.sleep(1.0)
    sub = subprocess.Popen([sys.executable, __file__, "--role", "sub", "--endpoint", ep, "--session", session,
                            "--seconds", str(seconds), "--how", how], stdout=subprocess.PIPE, text=True)
    s_out, _ = sub.communicate(timeout=seconds + 60)
    p_out, _ = pub.communicate(timeout=seconds + 60)
    return json.loads(s_out.strip().splitlines()[-1]), json.loads(p_out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--role", choices=["pub", "sub"], help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--session", help=argparse.SUPPRESS)
    ap.add_argument("--how", choices=["callback", "ring", "none"], help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "pub":
        publisher(args.endpoint, args.seconds, args.session)
        return
    if args.role == "sub":
        subscriber(args.endpoint, args.seconds, args.session, args.how)
        return
    print(f"machine: {machine()}")
    print(f"{'subscriber':10s} {'subscriber CPU, cores':>22s} {'decoded/s':>10s} {'publisher CPU, cores':>21s}")
    for _ in range(args.repeat):
        for how in ("callback", "ring", "none"):
            s, p = run_pair(how, args.seconds)
            print(f"{how:10s} {s['cpu_cores']:22.4f} {s['decoded_per_s']:10.0f} {p['cpu_cores']:21.4f}", flush=True)


if __name__ == "__main__":
    main()
