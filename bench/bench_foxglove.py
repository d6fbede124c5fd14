"""What the Foxglove view costs: the decoder per sample, the recorder with decoded channels, and a live session.

Offline (always): a 10 s session synthesised at the slave's rates (master
and slave states and estimates at 1 kHz, the virtual hand at 200 Hz, truth
and status at 100 Hz; a scene) is pushed through

- ``protocol.decode`` alone: the baseline every subscriber pays;
- :class:`teleop.record.decoded.SessionDecoder` at the default 100 Hz and at
  every sample (rate 0);
- :class:`teleop.record.writer.RecordingWriter` to a file, raw only and with
  the decoder (what ``palpate record`` does per sample), file sizes too.

Live (``--live``, about 2 × 50 s): ``palpate loopback`` without and then with
``--foxglove`` and a Foxglove WebSocket client (tests/foxglove_client.py)
subscribed to every channel; prints the loops' overruns and watchdog
trips, the master + slave CPU, the Foxglove process's CPU (from /proc), and
what the client received per second.

``--figure OUT.png --recording FILE.mcap`` draws what the shipped layout's
panels show, from the decoded channels of a recording alone (read with
``mcap`` and ``mcap-protobuf-support``, as Foxglove reads them): the force
plots, the mode timeline, the palpation force and indentation, and the 3-D
scene seen from above and from the side.

Run: python bench/bench_foxglove.py [--seconds 10] [--live] [--figure OUT.png --recording FILE.mcap]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from common import live_series, machine

from teleop.record.decoded import SessionDecoder
from teleop.record.writer import RecordingWriter
from teleop.transport import protocol as P

ROOT = Path(__file__).resolve().parents[1]


def synthetic_session(seconds: float, seed: int = 0):
    """(stream, payload, log_time_ns) of a session at the slave's rates, in arrival order."""
    rng = np.random.default_rng(seed)
    out = []
    n = int(seconds * 1000)
    t0 = 1000.0
    for k in range(n):
        t = t0 + 1e-3 * k
        ns = int(t * 1e9) + 150_000
        q = np.array([0.0, 0.35, -1.25]) + 0.05 * np.sin(1e-3 * k + np.arange(3))
        out.append(("master/state", P.encode(P.MsgType.MASTER_STATE, k, t, np.r_[q, rng.normal(0, 0.1, 3), 0.0, 0.0, -0.5, 0.0, 0.0, 0.0]), ns))
        out.append(("slave/state", P.encode(P.MsgType.SLAVE_STATE, k, t, np.r_[q, rng.normal(0, 0.05, 3), 0.5]), ns + 1000))
        est = np.zeros(P.COUNTS[P.MsgType.ESTIMATE])
        est[:3] = (0.0, 0.0, -0.6 + rng.normal(0, 0.01))
        out.append(("slave/estimate", P.encode(P.MsgType.ESTIMATE, k, t, est), ns + 2000))
        if k % 5 == 0:
            out.append(("operator/hand", P.encode(P.MsgType.HAND, k // 5, t, np.r_[0.2, 0.0, 0.05, 300.0, 3.0, 1.0]), ns + 3000))
        if k % 10 == 0:
            out.append(("sim/truth", P.encode(P.MsgType.TRUTH, k // 10, t, np.r_[0.0, 0.0, -0.6, 0.2, 0.0, 0.03]), ns + 4000))
            out.append(("slave/status", P.encode(P.MsgType.STATUS, k // 10, t, [2.0, 0, 0, 0, 0, 0], flags=2), ns + 5000))
    return out


SCENE = {"schema_version": 1, "surface": {"point": [0.18, 0.0, 0.03], "normal": [0.0, 0.0, -1.0]},
         "zones": [{"name": z, "material": "ecoflex-gel", "center": [0.18 + dx, 0.0, 0.03], "radius": 0.01,
                    "color": [0.8, 0.6, 0.5]} for z, dx in (("A", -0.03), ("B", 0.0), ("C", 0.03))],
         "master_to_slave": {"offset": [0.0, 0.0, 0.0], "scale": 1.0}}


def offline(seconds: float) -> None:
    samples = synthetic_session(seconds)
    n = len(samples)
    print(f"offline: {n} samples ({seconds:g} s of a palpating session at the slave's rates)")
    t = time.perf_counter()
    for stream, data, _ in samples:
        P.decode(data)
    base = (time.perf_counter() - t) / n
    print(f"  protocol.decode alone (baseline):     {1e6 * base:6.2f} µs per sample")
    warm = SessionDecoder()   # imports foxglove-sdk and builds the arms' Pinocchio model once (about 0.3 s)
    warm.scene(SCENE, samples[0][2])
    for stream, data, ns in samples[:100]:
        warm.decode(stream, data, ns)
    for rate in (100.0, 0):
        dec = SessionDecoder(rate=rate)
        dec._arms = warm._arms
        dec.scene(SCENE, samples[0][2])
        t = time.perf_counter()
        out = sum(len(dec.decode(stream, data, ns)) for stream, data, ns in samples)
        per = (time.perf_counter() - t) / n
        what = f"{rate:g} Hz" if rate else "every sample"
        print(f"  SessionDecoder at {what:<13}       {1e6 * per:6.2f} µs per sample ({per / base:4.1f}× the baseline), "
              f"{out} decoded messages, {per * n / seconds * 100:.1f} % of a core")
    with tempfile.TemporaryDirectory() as tmp:
        for label, rate in (("raw only", None), ("+ decoded, 100 Hz", 100.0), ("+ decoded, every sample", 0)):
            decoder = None
            if rate is not None:
                decoder = SessionDecoder(rate=rate)
                decoder._arms = warm._arms
            path = Path(tmp) / f"{len(label)}.mcap"
            w = RecordingWriter(path, "bench", decoder=decoder, fsync=False)
            w.add_scene(SCENE, samples[0][2])
            t = time.perf_counter()
            for stream, data, ns in samples:
                w.add(f"palpate/bench/{stream}", data, ns)
            per = (time.perf_counter() - t) / n
            w.close()
            print(f"  RecordingWriter {label:<24} {1e6 * per:6.2f} µs per sample, {per * n / seconds * 100:5.1f} % of a "
                  f"core, file {path.stat().st_size / 1e6:5.1f} MB ({path.stat().st_size / seconds / 1e3:.0f} kB/s)")


def _client(log, stop, got) -> None:
    """A Foxglove WebSocket client on every channel of the session, until ``stop``: what it received per second."""
    from foxglove_client import FoxgloveClient

    if not log.got_url.wait(120):
        return
    with FoxgloveClient(log.url, timeout=30) as c:
        c.wait_for_channels(["/slave/estimate"], 30)
        c.subscribe(sorted(c.channels))
        t0 = time.monotonic()
        msgs = []
        while not stop.is_set():
            try:
                msgs += c.receive(1.0)
            except RuntimeError:   # the server went at the end of the session
                break
        got["rate"] = len(msgs) / (time.monotonic() - t0)
        got["estimates"] = sum(m.topic == "/slave/estimate" for m in msgs) / (time.monotonic() - t0)


def live() -> None:
    """Three loopback sessions: alone; with the bare-peer baseline; with --foxglove and a client on every channel."""
    live_series("--foxglove + client", _client, "teleop.cli foxglove", {"foxglove": 0},
                lambda cpu, got: (f"; the Foxglove process {cpu.get('cores', float('nan')):.2f} cores; the client "
                                  f"received {got.get('rate', 0):.0f} messages/s ({got.get('estimates', 0):.0f}/s "
                                  "of /slave/estimate)"))


def figure(recording: str, out: str) -> None:
    """The layout's panels drawn with matplotlib from the decoded channels of ``recording``."""
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    series: dict[str, list] = {}
    arms = tissue = None
    with open(recording, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _, ch, m in reader.iter_messages(topics=["/slave/estimate", "/sim/truth", "/master/state", "/slave/status",
                                                     "/slave/palpation"]):
            series.setdefault(ch.topic, []).append((m.log_time * 1e-9, json.loads(m.data)))
    with open(recording, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        best = -1.0
        for _, ch, m, dec in reader.iter_decoded_messages(topics=["/scene/arms", "/scene/tissue"]):
            if ch.topic == "/scene/tissue":
                tissue = dec
            else:   # the frame with the largest estimated force: the deepest press
                forces = [e for e in dec.entities if e.id == "forces"]
                mag = max((a.shaft_length + a.head_length for e in forces for a in e.arrows), default=0.0)
                if mag > best:
                    best, arms = mag, dec
    if not series.get("/slave/estimate"):
        raise SystemExit(f"{recording} has no decoded channels: run 'palpate export' on it first")
    t0 = series["/slave/estimate"][0][0]

    def col(topic, fn):
        rows = series.get(topic, [])
        return np.array([r[0] - t0 for r in rows]), np.array([fn(r[1]) for r in rows], dtype=float)

    fig = plt.figure(figsize=(13, 9.5))
    gs = fig.add_gridspec(4, 3, width_ratios=[1.25, 1, 1])
    ax = fig.add_subplot(gs[0, 0])
    for topic, key, label, c in (("/slave/estimate", "f", "estimated", "#e5484d"), ("/sim/truth", "f_true", "true", "#30a46c")):
        t, z = col(topic, lambda d, k=key: d[k]["z"])
        ax.plot(t, z, color=c, lw=0.8, label=f"{label} F_e z")
    ax.set(title="contact force z: /slave/estimate.f, /sim/truth.f_true", ylabel="N")
    ax.legend(loc="lower left", fontsize=8)
    ax = fig.add_subplot(gs[1, 0], sharex=ax)
    for c, comp in zip(("#0090ff", "#8e4ec6", "#e5484d"), "xyz"):
        t, v = col("/master/state", lambda d, k=comp: d["f_reflected"][k])
        ax.plot(t, v, color=c, lw=0.8, label=comp)
    ax.set(title="reflected force: /master/state.f_reflected", ylabel="N")
    ax.legend(loc="lower left", fontsize=8, ncol=3)
    ax = fig.add_subplot(gs[2, 0], sharex=ax)
    t, mode = col("/slave/status", lambda d: d["mode"])
    names = {int(m): P.Mode(int(m)).name for m in np.unique(mode)}
    ax.step(t, mode, where="post", color="#333333", lw=1.0)
    ax.set_yticks(list(names), list(names.values()), fontsize=8)
    ax.set(title="mode: /slave/status.mode_name")
    ax = fig.add_subplot(gs[3, 0], sharex=ax)
    for key, label, c in (("f_desired", "desired", "#333333"), ("f_normal", "estimated", "#e5484d"),
                          ("f_normal_true", "true", "#30a46c")):
        t, v = col("/slave/palpation", lambda d, k=key: np.nan if d[k] is None else d[k])
        ax.plot(t, v, ".", ms=1.5, color=c, label=label)
    ax2 = ax.twinx()
    t, d = col("/slave/palpation", lambda d: np.nan if d["indentation"] is None else 1e3 * d["indentation"])
    ax2.plot(t, d, ".", ms=1.5, color="#0090ff")
    ax2.set_ylabel("indentation (mm)", color="#0090ff")
    ax.set(title="/slave/palpation: normal forces, indentation", ylabel="N", xlabel="time (s)")
    ax.legend(loc="upper left", fontsize=8, markerscale=6)

    def draw(ax, i, j, view, labels=True):
        for upd, alpha in ((tissue, 0.5), (arms, 1.0)):
            if upd is None:
                continue
            for e in upd.entities:
                for c in list(e.cylinders) + list(e.cubes):
                    p = np.array([c.pose.position.x, c.pose.position.y, c.pose.position.z])
                    q = c.pose.orientation
                    import pinocchio as pin

                    R = pin.Quaternion(q.w, q.x, q.y, q.z).toRotationMatrix()
                    half = 0.5 * np.array([c.size.x, c.size.y, c.size.z])
                    if e.id.startswith("arm/"):   # a link: its axis (local z) as a thick segment
                        a, b = p - R[:, 2] * half[2], p + R[:, 2] * half[2]
                        ax.plot([a[i], b[i]], [a[j], b[j]], lw=max(1.0, 600 * half[0]),
                                color=(c.color.r, c.color.g, c.color.b), alpha=max(c.color.a, 0.3), solid_capstyle="round")
                    else:                         # a box or a disc: its outline in the local x-y plane
                        u = np.linspace(0, 2 * np.pi, 60)
                        pts = ([p + R @ (half * np.array([np.cos(s), np.sin(s), 0])) for s in u] if e.id != "tissue" or
                               c.size.z < 0.005 else [p + R @ (half * np.array([sx, sy, 0])) for sx, sy in
                                                      ((-1, -1), (1, -1), (1, 1), (-1, 1), (-1, -1))])
                        pts = np.array(pts)
                        ax.plot(pts[:, i], pts[:, j], color=(c.color.r, c.color.g, c.color.b), lw=1.0, alpha=alpha)
                for a in e.arrows:
                    p = np.array([a.pose.position.x, a.pose.position.y, a.pose.position.z])
                    q = a.pose.orientation
                    import pinocchio as pin

                    d = pin.Quaternion(q.w, q.x, q.y, q.z).toRotationMatrix()[:, 0] * (a.shaft_length + a.head_length)
                    ax.annotate("", xy=(p[i] + d[i], p[j] + d[j]), xytext=(p[i], p[j]),
                                arrowprops={"arrowstyle": "->", "color": (a.color.r, a.color.g, a.color.b), "lw": 1.5})
                for tx in e.texts if labels else ():
                    ax.text(tx.pose.position.x if i == 0 else tx.pose.position.y,
                            [tx.pose.position.x, tx.pose.position.y, tx.pose.position.z][j], tx.text, fontsize=7)
        ax.set_aspect("equal")
        ax.set_title(view, fontsize=10)
        ax.set_xlabel("xyz"[i] + " (m)")
        ax.set_ylabel("xyz"[j] + " (m)")

    draw(fig.add_subplot(gs[0:2, 1:3]), 0, 1, "3-D panel, from above: /scene/tissue and /scene/arms (slave_base, deepest press)",
         labels=False)
    draw(fig.add_subplot(gs[2:4, 1:3]), 0, 2, "3-D panel, from the side (x–z)")
    fig.suptitle(f"What the shipped Foxglove layout shows, drawn from the decoded channels of {Path(recording).name}",
                 fontsize=11)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="length of the synthetic session (default 10 s)")
    ap.add_argument("--live", action="store_true", help="also run palpate loopback without and with --foxglove")
    ap.add_argument("--figure", metavar="OUT.png", help="draw the layout's panels from --recording and exit")
    ap.add_argument("--recording", metavar="FILE.mcap", help="a recording with decoded channels (for --figure)")
    args = ap.parse_args()
    if args.figure:
        if not args.recording:
            ap.error("--figure needs --recording FILE.mcap")
        figure(args.recording, args.figure)
        return
    print(machine())
    offline(args.seconds)
    if args.live:
        print("live (palpate loopback, seed 0):")
        live()


if __name__ == "__main__":
    main()
