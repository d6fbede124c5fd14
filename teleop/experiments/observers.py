"""``palpate compare-observers``: the FTO against its baselines, on the same recorded trials.

Procedure (docs/observers.md):

1. **Trials.** For every case in :data:`teleop.experiments.trials.CASES`, the
   simulated Omni presses a paper silicone (drawn per trial) under a
   reference controller that uses no observer; each trial is recorded once
   and replayed through every observer, so all see identical data.
2. **Tuning, the same effort for each.** Every observer has one bandwidth
   knob — FTO and ESO: the pole λ of (s + λ)³ (K1 = 3λ, K2 = 3λ², K3 = λ³);
   Kalman and EKF: the force bandwidth f_b of the noise rule; momentum: the
   gain K_O (its differentiator at 3 K_O).  Each knob is scanned over the same
   number of log-spaced values on separate tuning trials of the ``quantised``
   case (seeds never used for scoring) and the value with the lowest RMS
   normal-force error is kept.  The FTO is also scored with the paper's
   gains (``fto-paper``), untuned.
3. **Scoring** on fresh trials of every case: RMS and max error of the normal
   force and of the 3-D force in steady contact (the 0.3 s after each
   contact onset and the 0.1 s before each release excluded: transients are
   scored by the settling time), lag by
   cross-correlation, settling time after the first contact onset, RMS
   tip-velocity error, mean compute time per update.  Ground truth is used
   here only.
"""

from __future__ import annotations

import json
import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from device.models.by_name import describe, make_model
from estimation.observers.interface import make_observer
from teleop.experiments.trials import CASES, TrialRecord, observer_model, run_observer, simulate_trial

#: knob name, scan grid, and how the knob becomes constructor arguments
KNOBS = {
    "fto": ("pole_rad_s", np.geomspace(5, 320, 9), lambda v: {"pole": v}),
    "eso": ("pole_rad_s", np.geomspace(10, 640, 9), lambda v: {"pole": v}),
    "kalman": ("bandwidth_hz", np.geomspace(2, 128, 9), lambda v: {"bandwidth": v}),
    "ekf": ("bandwidth_hz", np.geomspace(2, 128, 9), lambda v: {"bandwidth": v}),
    "momentum": ("gain_rad_s", np.geomspace(5, 320, 9), lambda v: {"gain": v}),
}
OBSERVER_ORDER = ("fto-paper", "fto", "eso", "kalman", "ekf", "momentum")
SKIP = 0.1  # s of initialisation excluded from every metric
TRANSIENT = 0.3  # s after each contact onset excluded from the steady-contact force metrics


@dataclass(frozen=True)
class Metrics:
    rms_fn: float          # N, normal force
    max_fn: float
    rms_f3: float          # N, 3-D force error norm
    max_f3: float
    lag_ms: float          # estimate behind truth (+)
    settling_ms: float     # after the first contact onset; nan if never settles
    rms_v: float           # m/s, tip velocity error norm
    us_per_update: float

    def to_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in self.__dict__.items()}


def contact_masks(fn_true: np.ndarray, dt: float, after_onset: float = TRANSIENT, before_release: float = 0.1):
    """(contact, steady, onsets): true normal force above 0.05 N; contact outside the
    ``after_onset`` s after each onset and the ``before_release`` s before each release;
    the onset indices."""
    contact = fn_true > 0.05
    steady = contact.copy()
    onsets = np.flatnonzero(contact[1:] & ~contact[:-1]) + 1
    releases = np.flatnonzero(~contact[1:] & contact[:-1]) + 1
    if contact[0]:
        onsets = np.r_[0, onsets]
    w_on, w_off = int(after_onset / dt), int(before_release / dt)
    for k in onsets:
        steady[k : k + w_on] = False
    for k in releases:
        steady[max(0, k - w_off) : k] = False
    return contact, steady, onsets


def score(trial: TrialRecord, f: np.ndarray, v: np.ndarray, seconds_per_update: float) -> Metrics:
    """Metrics of one observer run on one trial (module docstring).

    Force errors and lag are over *steady contact* (true force > 0.05 N,
    excluding the 0.3 s after each contact onset, whose transient is scored
    by the settling time); velocity error over the whole trial after 0.1 s.
    """
    dt = trial.dt
    k0 = int(SKIP / dt)
    n = trial.n
    fn_true = trial.truth_fn
    fn_hat = f @ n
    contact, steady, onsets = contact_masks(fn_true, dt)
    steady[:k0] = False
    if not steady.any():
        steady = contact
    e_n = (fn_hat - fn_true)[steady]
    e_3 = np.linalg.norm(f - trial.truth_f, axis=1)[steady]
    e_v = np.linalg.norm(v - trial.truth_v, axis=1)[k0:]
    # lag: maximise the cross-correlation of the de-meaned normal forces over ±100 ms (steady contact)
    a = np.where(steady, fn_true - fn_true[steady].mean(), 0.0)
    b = np.where(steady, fn_hat - fn_hat[steady].mean(), 0.0)
    max_lag = int(0.1 / dt)
    lags = np.arange(-max_lag, max_lag + 1)
    corr = [np.dot(a[max(0, -L): a.size - max(0, L)], b[max(0, L): b.size - max(0, -L)]) for L in lags]
    lag_ms = float(lags[int(np.argmax(corr))] * dt * 1e3)
    # settling: from the first onset until |error| < max(0.05 N, 10 % of the force) for 200 ms
    settling = math.nan
    if onsets.size:
        k_on = int(onsets[0])
        ok = np.abs(fn_hat - fn_true) < np.maximum(0.05, 0.1 * np.abs(fn_true))
        window = int(0.2 / dt)
        for k in range(k_on, ok.size - window):
            if ok[k : k + window].all():
                settling = (k - k_on) * dt * 1e3
                break
    return Metrics(
        rms_fn=float(np.sqrt(np.mean(e_n**2))),
        max_fn=float(np.max(np.abs(e_n))),
        rms_f3=float(np.sqrt(np.mean(e_3**2))),
        max_f3=float(np.max(e_3)),
        lag_ms=lag_ms,
        settling_ms=settling,
        rms_v=float(np.sqrt(np.mean(e_v**2))),
        us_per_update=seconds_per_update * 1e6,
    )


def _build(name: str, model, dt: float, knob_value: float | None):
    if name == "fto-paper":
        return make_observer("fto", model, dt)
    kwargs = KNOBS[name][2](knob_value) if knob_value is not None else {}
    return make_observer(name, model, dt, **kwargs)


# ---------------------------------------------------------------- work units (run in worker processes)
def _simulate(args) -> TrialRecord:
    case_name, seed, duration = args
    return simulate_trial(CASES[case_name], seed, duration=duration)


def _tune_one(args) -> tuple[str, float, float]:
    name, value, trials, (model_name, params) = args
    errs = []
    for trial in trials:
        model = observer_model(CASES[trial.case], make_model(model_name, params=params, for_simulator=True))
        run = run_observer(_build(name, model, trial.dt, value), trial)
        errs.append(score(trial, run.f, run.v, run.seconds_per_update).rms_fn)
    return name, float(value), float(np.mean(errs))


def _evaluate(args):
    trial, tuned, (model_name, params) = args
    model = observer_model(CASES[trial.case], make_model(model_name, params=params, for_simulator=True))
    out = {}
    traces = {}
    for name in OBSERVER_ORDER:
        run = run_observer(_build(name, model, trial.dt, tuned.get(name)), trial)
        out[name] = score(trial, run.f, run.v, run.seconds_per_update)
        traces[name] = run.f @ trial.n
    return trial, out, traces


def compare(
    out_dir: str | Path,
    trials_per_case: int = 3,
    tuning_trials: int = 2,
    cases: list[str] | None = None,
    model_name: str = "rigid",
    duration: float = 3.5,
    seed: int = 0,
    jobs: int | None = None,
    progress: bool = True,
    knob_points: int = 9,
    params: str | None = None,
) -> dict:
    """Run the whole comparison; write JSON, PNG and a Markdown table into ``out_dir``.

    ``knob_points`` < 9 thins every observer's tuning grid equally (for quick runs).
    """
    from tqdm import tqdm

    from estimation import plots

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cases = list(cases or CASES)
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        raise ValueError(f"unknown case(s) {unknown}; available: {', '.join(CASES)}")
    jobs = jobs or min(2, os.cpu_count() or 1)
    pool = ProcessPoolExecutor(jobs) if jobs > 1 else None
    mapper = pool.map if pool else map
    try:
        # tuning trials: 'quantised' case, seeds 10_000+ (never scored)
        tune_specs = [("quantised", 10_000 + seed + i, duration) for i in range(tuning_trials)]
        tune_trials = list(mapper(_simulate, tune_specs))
        pick = np.unique(np.round(np.linspace(0, 8, max(1, min(9, knob_points)))).astype(int))
        grid = [(name, float(v), tune_trials, (model_name, params)) for name in KNOBS for v in KNOBS[name][1][pick]]
        tuning: dict[str, list] = {name: [] for name in KNOBS}
        for name, value, err in tqdm(mapper(_tune_one, grid), total=len(grid), desc="tuning", disable=not progress):
            tuning[name].append((value, err))
        tuned = {name: min(vals, key=lambda ve: ve[1])[0] for name, vals in tuning.items()}
        # scoring trials: seeds seed*1000 + case index*100 + i
        specs = [(c, seed * 1000 + list(CASES).index(c) * 100 + i, duration) for c in cases for i in range(trials_per_case)]
        trials = list(tqdm(mapper(_simulate, specs), total=len(specs), desc="trials", disable=not progress))
        results = list(
            tqdm(mapper(_evaluate, [(t, tuned, (model_name, params)) for t in trials]), total=len(trials), desc="observers", disable=not progress)
        )
    finally:
        if pool:
            pool.shutdown()
    # aggregate: mean over trials per case and observer
    table: dict[str, dict[str, dict]] = {}
    for case in cases:
        table[case] = {}
        for name in OBSERVER_ORDER:
            ms = [res[name] for trial, res, _ in results if trial.case == case]
            agg = {}
            for key in Metrics.__dataclass_fields__:
                vals = np.array([getattr(m, key) for m in ms], dtype=float)
                agg[key] = None if np.all(np.isnan(vals)) else float(np.nanmean(vals))
            agg["settled_trials"] = int(sum(not math.isnan(m.settling_ms) for m in ms))
            agg["trials"] = len(ms)
            table[case][name] = agg
    doc = {
        "model": model_name,
        "model_params": describe(make_model(model_name, params=params, for_simulator=True)),
        "trials_per_case": trials_per_case,
        "tuning_trials": tuning_trials,
        "duration_s": duration,
        "seed": seed,
        "cases": {c: CASES[c].description for c in cases},
        "tuning": {
            name: {"knob": KNOBS[name][0], "grid": [v for v, _ in tuning[name]], "rms_fn": [e for _, e in tuning[name]], "chosen": tuned[name]}
            for name in KNOBS
        },
        "results": table,
    }
    (out_dir / "compare_observers.json").write_text(json.dumps(doc, indent=2) + "\n")
    first = {}
    for trial, _, traces in results:
        first.setdefault(trial.case, (trial, traces))
    for case, (trial, traces) in first.items():
        plots.force_traces(trial, traces, out_dir / f"force_{case}.png", title=f"{case}: {CASES[case].description}")
    plots.error_summary(table, out_dir / "summary_rms_normal_force.png", key="rms_fn", label="RMS normal-force error (N)")
    plots.tuning_curves(doc["tuning"], out_dir / "tuning.png")
    (out_dir / "compare_observers.md").write_text(markdown_table(doc))
    return doc


def markdown_table(doc: dict) -> str:
    """The results as a Markdown table (one row per case and observer)."""
    lines = [
        f"Model: {doc.get('model_params', doc['model'])}; {doc['trials_per_case']} scored trials per case of {doc['duration_s']} s; "
        f"tuned on {doc['tuning_trials']} separate trials.",
        "",
        "Tuned knobs: " + ", ".join(f"{n} {t['knob']} = {t['chosen']:.3g}" for n, t in doc["tuning"].items()),
        "",
        "| case | observer | RMS F_n (N) | max F_n (N) | RMS |F| (N) | max |F| (N) | lag (ms) | settling (ms) | RMS v (mm/s) | µs/update |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def fmt(x, scale=1.0, digits=3):
        return "–" if x is None else f"{x * scale:.{digits}g}"

    for case, per in doc["results"].items():
        for name, m in per.items():
            settle = fmt(m["settling_ms"], digits=3)
            if m["settled_trials"] < m["trials"]:
                settle += f" ({m['settled_trials']}/{m['trials']})"
            lines.append(
                f"| {case} | {name} | {fmt(m['rms_fn'])} | {fmt(m['max_fn'])} | {fmt(m['rms_f3'])} | {fmt(m['max_f3'])} "
                f"| {fmt(m['lag_ms'])} | {settle} | {fmt(m['rms_v'], 1e3)} | {fmt(m['us_per_update'])} |"
            )
    lines += ["", "µs/update: fto and eso run compiled (numba) when the model has compiled terms; kalman and ekf "
              "(filterpy) and momentum run in Python. bench/bench_observers.py times both FTO paths beside them."]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- CLI
