"""Where the identified damping's bias comes from: (δ, v, f) swapped for the simulator's truth one at a time.

Runs ``--trials`` seeded palpations per paper silicone with the experiment's
protocol (``teleop.experiments.paper.run_trial``, eq 22 for 3 s, 1 s
discarded, FTO at ``--rate`` Hz) and keeps, per pressing sample, what the
loop measured (encoder x, the FTO's v̂ and F̂_e, the joint log q, τ) beside
the simulator's truth.  The truth is only used here, to score: the cubic
model (eq 16) is then fitted to every combination below and its mean k_nl
(relative to the law's k3) and b_nl (N·s/m, the law's b beside it) printed.

Rows (inputs to the least squares; x0 is the routine's detected contact unless the row says so):

* ``loop (FTO), detected x0``      — what ``palpate experiment`` identifies;
* ``+ true f`` / ``+ true v`` / ``+ true x`` / ``+ true x0`` — one input replaced by the truth;
* ``loop (FTO), fitted x0``        — the same signals, x0 by variable projection;
* ``zero-phase, fitted x0``        — v, F_e re-computed from q, τ by estimation.zero_phase, x0 fitted;
* ``zero-phase x only`` / ``v only`` / ``f only`` (true rest, true x0) — which zero-phase input carries what is left;
* ``all true``                      — the law itself (k_nl = k3, b_nl = b to rounding).

``--no-quantisation`` runs the same palpations with exact joint positions,
which separates the encoder's part.  ``--discard`` compares transients.

Run: python bench/bench_identification_bias.py [--trials 16] [--rate 500] [--jobs 2] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from common import machine

from device.models.by_name import make_model
from device.tissue.materials import PAPER_LABELS, PAPER_SILICONES
from estimation.identification import identify
from estimation.offline import JointLog
from estimation.zero_phase import zero_phase_estimates
from teleop.experiments.executor import LOCAL, open_executor
from teleop.experiments.paper import TrialSpec, run_trial


def _signals(spec: TrialSpec) -> dict:
    out = run_trial(spec)
    if not out["ok"]:
        return {"ok": False, "material": spec.material, "reason": out["abort_reason"]}
    s = {k: np.asarray(v) for k, v in out["signals"].items()}
    zp = zero_phase_estimates(JointLog(s["t"], s["q"], s["tau"]), make_model("rigid", for_simulator=True)).along(s["normal"])
    return {"ok": True, "material": spec.material, "law": out["law"], "x0": out["x0_detected"], "surface_x": out["surface_x"],
            **{k: s[k] for k in ("t", "x", "v", "f", "x_true", "v_true", "f_true")},
            "x_zp": zp["x"], "v_zp": zp["v"], "f_zp": zp["f"]}


ROWS = {
    "loop (FTO), detected x0": ("x", "v", "f", "detected"),
    "+ true f": ("x", "v", "f_true", "detected"),
    "+ true v": ("x", "v_true", "f", "detected"),
    "+ true x (no encoder error)": ("x_true", "v", "f", "detected"),
    "+ true x0": ("x", "v", "f", "true"),
    "loop (FTO), fitted x0": ("x", "v", "f", "fit"),
    "zero-phase, fitted x0": ("x_zp", "v_zp", "f_zp", "fit"),
    "zero-phase, true x0": ("x_zp", "v_zp", "f_zp", "true"),
    "zero-phase x only (true v, f, x0)": ("x_zp", "v_true", "f_true", "true"),
    "zero-phase v only (true x, f, x0)": ("x_true", "v_zp", "f_true", "true"),
    "zero-phase f only (true x, v, x0)": ("x_true", "v_true", "f_zp", "true"),
    "all true": ("x_true", "v_true", "f_true", "true"),
}


def _fit(d: dict, row, discard: float):
    xk, vk, fk, rule = row
    x0 = {"detected": d["x0"], "true": d["surface_x"], "fit": "fit"}[rule]
    r = identify(d[xk], d[vk], d[fk], "cubic", t=d["t"], discard=discard, x0=x0)
    return r.theta[0] / d["law"]["k3"] - 1.0, r.theta[1]


def table(data: list[dict], discard: float) -> dict:
    res = {}
    for name, row in ROWS.items():
        res[name] = {}
        for m in PAPER_SILICONES:
            fits = np.array([_fit(d, row, discard) for d in data if d["material"] == m])
            res[name][m] = {"k_nl_rel": float(fits[:, 0].mean()), "b_nl": float(fits[:, 1].mean()), "b_nl_sd": float(fits[:, 1].std(ddof=1))}
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=16, help="palpations per material (default 16)")
    ap.add_argument("--rate", type=float, default=500.0, help="control rate, Hz (default 500, the paper's)")
    ap.add_argument("--no-quantisation", action="store_true", help="exact joint positions (no encoder quantisation)")
    ap.add_argument("--discard", type=float, nargs="+", default=[1.0], help="transient(s) to discard, s (default 1.0)")
    ap.add_argument("--jobs", type=int, default=None, help="processes (default: all cores)")
    ap.add_argument("--seed", type=int, default=20)
    ap.add_argument("--json", help="write every figure here")
    a = ap.parse_args()
    specs = [TrialSpec(m, a.seed * 1_000_000 + mi * 10_000 + i, "train", dt=1.0 / a.rate, keep_signals=True,
                       quantisation=not a.no_quantisation)
             for mi, m in enumerate(PAPER_SILICONES) for i in range(a.trials)]
    t0 = time.perf_counter()
    with open_executor(LOCAL, a.jobs) as ex:
        data = list(ex.map(_signals, specs, chunksize=2))
    failed = [d for d in data if not d["ok"]]
    data = [d for d in data if d["ok"]]
    print(f"# identification bias: {len(data)}/{len(specs)} palpations at {a.rate:g} Hz, encoder quantisation "
          f"{'off' if a.no_quantisation else 'on'}, {time.perf_counter() - t0:.1f} s; {machine()}")
    for d in failed:
        print(f"#   failed: {d['material']}: {d['reason']}")
    laws = {m: next(d["law"] for d in data if d["material"] == m) for m in PAPER_SILICONES}
    doc = {"rate_hz": a.rate, "quantisation": not a.no_quantisation, "trials": a.trials, "tables": {}}
    for disc in a.discard:
        res = table(data, disc)
        doc["tables"][str(disc)] = res
        print(f"\n## cubic model (eq 16), {disc:g} s discarded: mean k_nl / law k3 − 1, mean b_nl ± sd (N·s/m)\n")
        print("| inputs | " + " | ".join(f"{PAPER_LABELS[m]} (b = {laws[m]['b']:g})" for m in PAPER_SILICONES) + " |")
        print("|---|" + "---|" * len(PAPER_SILICONES))
        for name, cols in res.items():
            print(f"| {name} | " + " | ".join(f"{100 * c['k_nl_rel']:+.1f} %, {c['b_nl']:+.2f} ± {c['b_nl_sd']:.2f}" for c in cols.values()) + " |")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(doc, fh, indent=1)


if __name__ == "__main__":
    main()
