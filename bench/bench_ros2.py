"""What the ROS 2 bridge costs: the translation and CDR encoding per message, and a live session.

Offline (always): a 10 s session synthesised at the slave's rates
(bench_foxglove.synthetic_session) is pushed through

- ``protocol.decode`` alone: the baseline every subscriber pays;
- the bridge's translation (:class:`teleop.ros2.bridge._Translator`: decode,
  forward kinematics, ROS message objects) and ``rosbags``' CDR encoding of
  every message it gives, per session sample; and the same per second at
  the default 100 Hz per topic.

Live (``--live``, about 3 × 50 s): ``palpate loopback`` alone; with a bare
zenoh-python peer draining every key of the session (the baseline: what any
listener of the whole session costs); with ``--ros2 none`` and a
zenoh-ros2-sdk subscriber on each of the bridge's topics.  Prints the loops'
overruns and watchdog trips, the master + slave CPU, the listening
process's CPU (from /proc) and what the ROS subscribers received per second.

Run: python bench/bench_ros2.py [--seconds 10] [--live]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from bench_foxglove import synthetic_session
from common import live_series, machine

from teleop.ros2 import messages as M
from teleop.ros2.bridge import DEFAULT_RATE, STREAMS, TOPICS, Ros2Config, _Translator
from teleop.transport import protocol as P

ROOT = Path(__file__).resolve().parents[1]


def offline(seconds: float) -> None:
    samples = [(name, data) for name, data, _ in synthetic_session(seconds) if name in STREAMS]
    n = len(samples)
    t = time.perf_counter()
    for _name, data in samples:
        P.decode(data)
    base = (time.perf_counter() - t) / n
    i = M.Interfaces()
    tr = _Translator(i, "bench")
    msgs = 0
    t = time.perf_counter()
    for name, data in samples:
        for topic, msg in tr.sample(name, data, 0):
            i.encode(msg, TOPICS[topic])
            msgs += 1
    per = (time.perf_counter() - t) / n
    per_sample = {name: sum(1 for s, _ in samples if s == name) / seconds for name in STREAMS}
    print(f"offline, {seconds:g} s synthesised ({n} samples of {', '.join(STREAMS)}; {msgs} ROS messages):")
    print(f"  protocol.decode alone            {1e6 * base:6.2f} µs per sample (the baseline)")
    print(f"  translation + CDR encoding       {1e6 * per:6.2f} µs per sample ({per / base:.1f}x the decode), "
          f"{1e6 * per * n / msgs:.2f} µs per ROS message")
    at_rate = sum(min(rate, DEFAULT_RATE) for rate in per_sample.values())
    print(f"  at {DEFAULT_RATE:g} Hz per topic: {at_rate:.0f} samples/s translated, {100 * per * at_rate:.2f} % of a "
          f"core (every sample at 1 kHz would be {100 * per * n / seconds:.0f} %)")


def _subscribers(log, stop, got) -> None:
    """A zenoh-ros2-sdk subscriber on each of the bridge's topics, until ``stop``: what they received per second."""
    import zenoh_ros2_sdk.message_registry as registry
    from zenoh_ros2_sdk import ROS2Subscriber
    from zenoh_ros2_sdk.session import ZenohSession

    registry.get_registry(str(ROOT / "tests" / "ros2_interfaces"))
    if not log.got_url.wait(120):
        return
    port = int(log.url.rsplit(":", 1)[1])
    counts = dict.fromkeys(TOPICS, 0)

    def count(name):
        def on(_msg) -> None:
            counts[name] += 1
        return on

    subs = [ROS2Subscriber(Ros2Config().name(name), ros_type, count(name), router_port=port)
            for name, ros_type in TOPICS.items()]
    t0 = time.monotonic()
    stop.wait()
    dt = time.monotonic() - t0
    for s in subs:
        s.close()
    ZenohSession._instance.close()
    got["rate"] = sum(counts.values()) / dt
    got["joint_states"] = counts["slave/joint_states"] / dt


def live() -> None:
    """Three loopback sessions: alone; with the bare-peer baseline; with --ros2 and a subscriber per topic."""
    live_series("--ros2 + subscribers", _subscribers, "teleop.cli ros2-bridge", {"ros2": "none"},
                lambda cpu, got: (f"; the bridge {cpu.get('cores', float('nan')):.2f} cores; the ROS subscribers "
                                  f"received {got.get('rate', 0):.0f} messages/s ({got.get('joint_states', 0):.0f}/s "
                                  "of slave/joint_states)"),
                url_pattern=r"(?<=ROS peers: connect to )tcp/127\.0\.0\.1:[0-9]+")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0, help="length of the synthesised session (default 10)")
    ap.add_argument("--live", action="store_true", help="also run three loopback sessions (about 2.5 min)")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    offline(args.seconds)
    if args.live:
        print("live, palpate loopback (seed 0, each zone once):")
        live()


if __name__ == "__main__":
    main()
