"""Decode a palpate session with nothing but eclipse-zenoh and the standard library.

(Kept in the tests as it shipped with protocol version 1, a third-party reader written to that version:
tests/test_protocol.py checks that it refuses version-2 messages with a clear error.)

Written from docs/protocol.md alone (no palpate import), as a template for
third-party tools: subscribes to palpate/<session>/**, decodes the binary
stream messages and prints one line per message (or JSON lines).

    python examples/decode_stream.py --session S --connect tcp/127.0.0.1:7447 [--count 20] [--json]
"""

import argparse
import json
import math
import struct
import sys
import threading

import zenoh

HEADER = struct.Struct("<2sBBIdHH")   # magic, version, type, seq, t, n, flags: 20 bytes
TYPES = {
    1: ("MASTER_STATE", [("q", 3), ("qd", 3), ("f_reflected", 3)]),
    2: ("SLAVE_STATE", [("q", 3), ("tau", 3), ("f_desired", 1)]),
    3: ("ESTIMATE", [("f", 3), ("v", 3), ("tau_e", 3), ("qd", 3), ("echo_seq", 1), ("echo_t", 1), ("q_hat", 3), ("zeta", 3)]),
    4: ("STATUS", [("mode", 1), ("faults", 1), ("watchdog_trips", 1), ("rejected", 1), ("overruns", 1), ("zones", 1)]),
    5: ("TRUTH", [("f_true", 3), ("p_tip", 3)]),
    6: ("HAND", [("p_goal", 3), ("stiffness", 1), ("damping", 1), ("grip", 1)]),
}


def decode(data):
    """Return a dict, or raise ValueError naming what is wrong."""
    if len(data) < HEADER.size:
        raise ValueError(f"{len(data)} bytes: shorter than the header")
    magic, version, mtype, seq, t, n, flags = HEADER.unpack_from(data)
    if magic != b"PL" or version != 1:
        raise ValueError(f"not a palpate v1 message (magic {magic!r}, version {version})")
    if mtype not in TYPES:
        raise ValueError(f"unknown message type {mtype}")
    name, layout = TYPES[mtype]
    if n != sum(k for _, k in layout) or len(data) != HEADER.size + 8 * n:
        raise ValueError(f"{name}: bad length ({len(data)} bytes, n = {n})")
    values = struct.unpack_from(f"<{n}d", data, HEADER.size)
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name}: non-finite values")
    out, i = {"type": name, "seq": seq, "t": t, "flags": flags}, 0
    for field, k in layout:
        out[field] = list(values[i:i + k]) if k > 1 else values[i]
        i += k
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", default="default")
    ap.add_argument("--connect", action="append", default=[], help="endpoint of a session process, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--count", type=int, default=0, help="stop after this many decoded messages (0: run until Ctrl-C)")
    ap.add_argument("--json", action="store_true", help="print JSON lines")
    args = ap.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    done = threading.Event()
    seen = [0]

    def on_sample(sample):
        key = str(sample.key_expr)
        if key.endswith("/events"):
            return  # JSON, not a binary stream message
        try:
            msg = decode(bytes(sample.payload.to_bytes()))
        except ValueError as exc:
            print(f"{key}: rejected: {exc}", file=sys.stderr)
            return
        seen[0] += 1
        if args.json:
            print(json.dumps({"key": key, **msg}), flush=True)
        else:
            rest = {k: v for k, v in msg.items() if k not in ("type", "seq", "t", "flags")}
            print(f"{key} {msg['type']} #{msg['seq']} t={msg['t']:.4f} {rest}", flush=True)
        if args.count and seen[0] >= args.count:
            done.set()

    with zenoh.open(conf) as session:
        session.declare_subscriber(f"palpate/{args.session}/**", on_sample)
        try:
            done.wait()
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
