"""Stability and transparency of a delayed session, with and without time-domain passivity (docs/passivity.md).

For each one-way delay (round trip about twice that), and each network variant — jitter (±10 % of the delay,
at least ±1 ms, over TCP) and 1 % loss (over UDP beside TCP) — runs ``palpate loopback`` through the link
twice, with the passivity controllers on and off, and prints one table row per run:

* round trip (master publish → echoing estimate arrival, p50/p99) and samples lost each way;
* the slave tip's oscillation in contact (high-passed position along the normal, RMS and peak);
* the energy the network created (the deficits its observers saw) and what each controller dissipated;
* the reflected force against the simulator's true contact force (RMS);
* zones identified and classified right, and k_l of each (the identification runs on the slave under local
  force control, so delay must not change it).

The scripted operator holds each touch ``--touch-hold`` s with a relaxed grip (``--hand-stiffness``,
``--hand-damping``) pressing ``--touch-depth`` below the surface, so that a delay-driven oscillation has
time to build up.  Writes every report's figures to ``--out`` (JSON) and a plot to ``--plot``.

    python bench/bench_passivity.py                         # the full sweep: 20 sessions, about 20 min
    python bench/bench_passivity.py --delays-ms 0 50 --variants jitter    # a quick look
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import machine
from teleop.nodes.loopback import loopback


def jitter_for(delay_ms: float) -> float:
    """The jitter variant's jitter, ms: ±10 % of the one-way delay, at least ±1 ms."""
    return max(1.0, 0.1 * delay_ms)


def one_run(delay_ms: float, variant: str, passivity: bool, operator: list[str], seed: int) -> dict:
    jitter = jitter_for(delay_ms) if variant == "jitter" else 0.0
    loss = 0.01 if variant == "loss" else 0.0
    out = io.StringIO()
    t0 = time.monotonic()
    r = loopback(seed=seed, stream=out, delay=delay_ms / 1e3, jitter=jitter / 1e3, loss=loss, passivity=passivity,
                 operator=operator)
    p, t, n = r["passivity"], r["teleop"], r["network"]
    osc = p["contact_oscillation"]
    return {
        "delay_ms": delay_ms, "round_trip_nominal_ms": 2 * delay_ms, "variant": variant, "jitter_ms": jitter,
        "loss_percent": 100 * loss, "passivity": passivity, "status": r["status"], "wall_s": time.monotonic() - t0,
        "round_trip_ms": n["round_trip_ms"], "samples_lost": n["samples_lost"],
        "oscillation_rms_mm": osc["rms_mm"], "oscillation_peak_mm": osc["peak_mm"], "oscillation_samples": osc["samples"],
        "network_created_energy_mJ": 1e3 * (p["network_created_energy_J"] or 0.0),
        "dissipated_mJ": {side: 1e3 * p[side]["dissipated_J"] for side in ("master", "slave")},
        "active_fraction": {side: p[side]["active_fraction"] for side in ("master", "slave")},
        "min_observed_energy_mJ": {side: 1e3 * p[side]["min_observed_energy_J"] for side in ("master", "slave")},
        "master_controller_force_rms_N": p["master"]["controller_force_rms_N"],
        "slave_max_drift_mm": 1e3 * p["slave"]["max_position_drift_m"],
        "reflected_vs_true_rms_N": t["reflected_vs_true_force_rms_N"],
        "max_reflected_N": t["max_reflected_force_N"],
        "felt_peak_N": [z["felt_peak_reflected_N"] for z in r["zones"]],
        "watchdog_trips": t["watchdog_trips"],
        "zones": [{"label": z["label"], "truth": z["material_truth"], "ok": z["ok"], "class": z["class"],
                   "correct": z["correct"], "k_l_N_per_mm": z["k_l_N_per_mm"]} for z in r["zones"]],
    }


def row(x: dict) -> str:
    rtt = x["round_trip_ms"]
    ok = sum(z["ok"] for z in x["zones"])
    right = sum(z["correct"] for z in x["zones"])
    osc = "–" if x["oscillation_rms_mm"] is None else f"{x['oscillation_rms_mm']:.2f} / {x['oscillation_peak_mm']:.2f}"
    lost = x["samples_lost"]
    return (f"| {x['round_trip_nominal_ms']:g} | {x['variant']} | {'on' if x['passivity'] else 'off'} | "
            f"{rtt.get('p50', float('nan')):.1f} / {rtt.get('p99', float('nan')):.1f} | "
            f"{lost['master_states_at_slave']} / {lost['estimates_at_master']} | {osc} | "
            f"{x['network_created_energy_mJ']:.1f} | {x['dissipated_mJ']['master']:.1f} / {x['dissipated_mJ']['slave']:.2f} | "
            f"{x['reflected_vs_true_rms_N']:.3f} | {ok}/{len(x['zones'])}, {right} right | {x['watchdog_trips']} |")


HEADER = ("| round trip (nominal) ms | network | passivity | round trip p50 / p99 ms | lost at slave / master | "
          "tip oscillation in contact RMS / peak mm | energy created by the network mJ | dissipated master / slave mJ "
          "| reflected vs true force RMS N | zones identified, classified right | watchdog trips |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|")


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    style = {(True, "jitter"): ("tab:blue", "o-"), (False, "jitter"): ("tab:red", "o-"),
             (True, "loss"): ("tab:blue", "s--"), (False, "loss"): ("tab:red", "s--")}
    for (pas, variant), (color, fmt) in style.items():
        rs = sorted((x for x in results if x["passivity"] is pas and x["variant"] == variant),
                    key=lambda x: x["delay_ms"])
        if not rs:
            continue
        rt = [x["round_trip_nominal_ms"] for x in rs]
        label = f"passivity {'on' if pas else 'off'}, {'jitter' if variant == 'jitter' else '1 % loss'}"
        axes[0].plot(rt, [x["oscillation_rms_mm"] or 0.0 for x in rs], fmt, color=color, label=label)
        axes[1].plot(rt, [x["network_created_energy_mJ"] for x in rs], fmt, color=color, label=label)
        axes[2].plot(rt, [x["reflected_vs_true_rms_N"] for x in rs], fmt, color=color, label=label)
    for ax, title, unit in zip(axes, ("slave tip oscillation in contact (RMS)", "energy created by the network",
                                      "reflected vs true contact force (RMS)"), ("mm", "mJ", "N")):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("round trip delay, ms")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("palpate loopback through a delayed link (bench/bench_passivity.py)", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--delays-ms", type=float, nargs="+", default=[0, 5, 25, 50, 100],
                    help="one-way delays, ms (the round trip is about twice; default 0 5 25 50 100)")
    ap.add_argument("--variants", nargs="+", choices=("jitter", "loss"), default=["jitter", "loss"])
    ap.add_argument("--hand-stiffness", type=float, default=100.0, help="the operator's grip, N/m (default 100)")
    ap.add_argument("--hand-damping", type=float, default=1.0, help="the operator's grip damping, N·s/m (default 1)")
    ap.add_argument("--touch-depth", type=float, default=5.0, help="mm below the surface (default 5)")
    ap.add_argument("--touch-hold", type=float, default=3.0, help="s held at each touch (default 3)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="bench_passivity.json", help="the results, JSON (default bench_passivity.json)")
    ap.add_argument("--plot", default="passivity_delay.png", help="the plot, PNG (default passivity_delay.png)")
    args = ap.parse_args()
    operator = ["--hand-stiffness", f"{args.hand_stiffness:g}", "--hand-damping", f"{args.hand_damping:g}",
                "--touch-depth", f"{args.touch_depth:g}", "--touch-hold", f"{args.touch_hold:g}"]
    runs = [(d, v, p) for v in args.variants for d in args.delays_ms for p in (True, False)]
    print(f"# {machine()}")
    print(f"# operator: {' '.join(operator)}; {len(runs)} sessions")
    print(HEADER, flush=True)
    results = []
    for d, v, p in runs:
        x = one_run(d, v, p, operator, args.seed)
        results.append(x)
        print(row(x), flush=True)
        Path(args.out).write_text(json.dumps({"machine": machine(), "operator": operator, "runs": results}, indent=1))
    plot(results, Path(args.plot))
    base = {(z["label"], i): z["k_l_N_per_mm"] for x in results if x["delay_ms"] == min(args.delays_ms)
            and x["passivity"] for i, z in enumerate(x["zones"]) if z["ok"]}
    dev = [abs(z["k_l_N_per_mm"] / base[(z["label"], i)] - 1) for x in results for i, z in enumerate(x["zones"])
           if z["ok"] and (z["label"], i) in base]
    if dev:
        print(f"k_l against the {min(args.delays_ms):g} ms runs: largest relative difference {100 * max(dev):.1f} % "
              f"over {len(dev)} identifications")
    print(f"results in {args.out}, plot in {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
