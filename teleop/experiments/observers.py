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
   normal-force error is kept (:func:`tune`).  The FTO is also scored with the
   paper's gains (``fto-paper``), untuned.  The baselines' default knobs
   (ESO, Kalman, EKF, momentum) are the values this tuning finds with the
   command's defaults, and the FTO's default is the paper's gains, next to
   its tuned pole (tests/test_compare.py holds them to that); the report
   prints each default beside the tuned value.
3. **Scoring** on fresh trials of every case: RMS and max error of the normal
   force and of the 3-D force in steady contact (the 0.3 s after each
   contact onset and the 0.1 s before each release excluded: transients are
   scored by the settling time), lag by
   cross-correlation, settling time after the first contact onset, RMS
   tip-velocity error, mean compute time per update.  Ground truth is used
   here only.

Every step is a map of a module-level function over work units, run by the
executor of :mod:`teleop.experiments.executor` (``--executor local`` or
``dask://HOST:PORT``); the result document is the same bit for bit with
either, apart from the measured compute times (``us_per_update``) and the
``executor`` line.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from device.models.by_name import describe, make_model
from estimation.observers.interface import make_observer
from teleop.experiments.executor import LOCAL, StudyExecutor, open_executor
from teleop.experiments.trials import CASES, TrialRecord, observer_model, run_observer, simulate_trial


def _pole(params: dict) -> float:
    return float(params["K1"][0]) / 3.0      # K1 = 3λ


#: knob name, scan grid, how the knob becomes constructor arguments, and how to read it from ``Observer.params()``
KNOBS = {
    "fto": ("pole_rad_s", np.geomspace(5, 320, 9), lambda v: {"pole": v}, _pole),
    "eso": ("pole_rad_s", np.geomspace(10, 640, 9), lambda v: {"pole": v}, _pole),
    "kalman": ("bandwidth_hz", np.geomspace(2, 128, 9), lambda v: {"bandwidth": v}, lambda p: float(p["bandwidth_hz"])),
    "ekf": ("bandwidth_hz", np.geomspace(2, 128, 9), lambda v: {"bandwidth": v}, lambda p: float(p["bandwidth_hz"])),
    "momentum": ("gain_rad_s", np.geomspace(5, 320, 9), lambda v: {"gain": v}, lambda p: float(p["gain"])),
}
#: the 'quantised' case's tuning trials have seeds TUNING_SEED + seed + i (never scored)
TUNING_SEED = 10_000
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


def default_knob(name: str, model, dt: float) -> float:
    """The knob value of observer ``name`` built with its default parameters (KNOBS' reading of its params())."""
    return KNOBS[name][3](make_observer(name, model, dt).params())


# ---------------------------------------------------------------- work units (run by the executor's workers)
def _simulate(args) -> TrialRecord:
    case_name, seed, duration = args
    return simulate_trial(CASES[case_name], seed, duration=duration)


def _tune_one(args) -> tuple[str, list[float]]:
    """One observer's RMS normal-force error on one trial for every value of its scan."""
    name, values, trial, (model_name, params) = args
    model = observer_model(CASES[trial.case], make_model(model_name, params=params, for_simulator=True))
    errs = []
    for value in values:
        run = run_observer(_build(name, model, trial.dt, value), trial)
        errs.append(score(trial, run.f, run.v, run.seconds_per_update).rms_fn)
    return name, errs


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


def simulate_tuning_trials(count: int = 2, duration: float = 3.5, seed: int = 0,
                           executor: StudyExecutor | None = None, progress: bool = False) -> list[TrialRecord]:
    """The tuning trials of :func:`compare`: the ``quantised`` case, seeds TUNING_SEED + seed + i (never scored)."""
    from tqdm import tqdm

    specs = [("quantised", TUNING_SEED + seed + i, duration) for i in range(count)]
    mapper = executor.map if executor else map
    return list(tqdm(mapper(_simulate, specs), total=len(specs), desc="tuning trials", disable=not progress))


def tune(trials: list[TrialRecord], model_name: str = "rigid", params: str | None = None, knob_points: int = 9,
         executor: StudyExecutor | None = None, progress: bool = False, names=None) -> dict:
    """Scan each observer's knob on ``trials``; keep the value with the lowest mean RMS normal-force error.

    Parameters
    ----------
    trials : list of TrialRecord
    model_name, params : str
        The observers' model and its parameter set (:func:`device.models.by_name.make_model`).
    knob_points : int
        Points of every 9-point grid used (fewer: thinned equally, for quick runs).
    executor : StudyExecutor, optional
        Runs one unit per observer and trial (default: in this process).
    names : iterable of str, optional
        Observers to tune (default: all of :data:`KNOBS`).

    Returns
    -------
    dict
        Per observer: ``knob``, ``grid``, ``rms_fn`` (N, mean over the trials, one per grid value),
        ``chosen`` (the grid value with the lowest error) and ``default`` (the knob of the observer's
        default parameters, :func:`default_knob`).
    """
    from tqdm import tqdm

    names = list(names or KNOBS)
    pick = np.unique(np.round(np.linspace(0, 8, max(1, min(9, knob_points)))).astype(int))
    grids = {name: [float(v) for v in KNOBS[name][1][pick]] for name in names}
    units = [(name, grids[name], trial, (model_name, params)) for name in names for trial in trials]
    mapper = executor.map if executor else map
    errs: dict[str, list] = {name: [] for name in names}
    for name, e in tqdm(mapper(_tune_one, units), total=len(units), desc="tuning", disable=not progress):
        errs[name].append(e)
    base = make_model(model_name, params=params, for_simulator=True)
    out = {}
    for name in names:
        mean = [float(np.mean([e[j] for e in errs[name]])) for j in range(len(grids[name]))]
        out[name] = {"knob": KNOBS[name][0], "grid": grids[name], "rms_fn": mean,
                     "chosen": grids[name][int(np.argmin(mean))], "default": default_knob(name, base, trials[0].dt)}
    return out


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
    executor: str = LOCAL,
) -> dict:
    """Run the whole comparison; write JSON, PNG and a Markdown table into ``out_dir``.

    ``knob_points`` < 9 thins every observer's tuning grid equally (for quick runs).
    ``executor`` is ``local`` (``jobs`` processes, default 2) or ``dask://HOST:PORT``
    (:mod:`teleop.experiments.executor`).
    """
    from tqdm import tqdm

    from estimation import plots

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cases = list(cases or CASES)
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        raise ValueError(f"unknown case(s) {unknown}; available: {', '.join(CASES)}")
    model_text = describe(make_model(model_name, params=params, for_simulator=True))   # fails early on a bad --params
    with open_executor(executor, jobs or min(2, os.cpu_count() or 1)) as ex:
        tuning = tune(simulate_tuning_trials(tuning_trials, duration, seed, ex, progress), model_name, params, knob_points,
                      ex, progress)
        tuned = {name: t["chosen"] for name, t in tuning.items()}
        # scoring trials: seeds seed*1000 + case index*100 + i
        specs = [(c, seed * 1000 + list(CASES).index(c) * 100 + i, duration) for c in cases for i in range(trials_per_case)]
        trials = list(tqdm(ex.map(_simulate, specs), total=len(specs), desc="trials", disable=not progress))
        results = list(
            tqdm(ex.map(_evaluate, [(t, tuned, (model_name, params)) for t in trials]), total=len(trials), desc="observers",
                 disable=not progress)
        )
        ran_on = ex.description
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
        "model_params": model_text,
        "trials_per_case": trials_per_case,
        "tuning_trials": tuning_trials,
        "duration_s": duration,
        "seed": seed,
        "executor": ran_on,
        "cases": {c: CASES[c].description for c in cases},
        "tuning": tuning,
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
        "Tuned knobs (default in brackets): "
        + ", ".join(f"{n} {t['knob']} = {t['chosen']:.3g}" + (f" ({t['default']:.3g})" if "default" in t else "")
                    for n, t in doc["tuning"].items()),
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
