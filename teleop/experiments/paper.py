"""``palpate experiment``: the paper's protocol on the simulated Omni (docs/method.md, the experiment).

For each material, N training and N test palpations (default 32 + 32) on a
fresh per-trial draw of the material (seeded), each one: start 2 mm above
the surface, approach, force control with eq 22 for 3 s (1 s transient
discarded, 2 s identified), retract; FTO on the rigid-body model at 500 Hz
(2 ms, as the paper; ``--rate``), 10 physics sub-steps.  Both models are identified after the
press from its joint log (zero-phase signals, x0 fitted on the cubic model, Newey–West errors,
the damping's closed-loop bias inverted by ``--twin-runs`` twin runs; only identified
parameters are reported: docs/identification.md), and from the observer's causal signals at the
detected contact, as the live zone worker does: those, and again with the simulator's true
contact force, give the paper's validation (paired t-tests) and the tissue library.  Training
trials give Tables 1–2; test trials are classified by BC(k_l),
BC(k_nl) and SBC(k_l, k_nl) for Tables 3–5.  Each test trial is classified
by all three (the paper ran 32 fresh trials per classifier input;
``--separate-test-sets`` does that).

Outputs in ``--out``: ``report.md`` (every table beside the paper's),
``results.json``, ``trials.csv``, ``tissue_library.json`` and figures
``fig2_force.png``, ``fig3_indentation.png``, ``fig4_k_l.png``, ``fig5_k_nl.png``,
``scatter.png``.

The palpations are independent work units (:func:`run_trial` of a
:class:`TrialSpec`, every draw seeded by the spec), run by the executor of
:mod:`teleop.experiments.executor`: this machine's processes (``--executor
local``, the default) or a Dask cluster (``--executor dask://HOST:PORT``).
The results are the same bit for bit with either; only ``created``,
``wall_time_s``, ``jobs`` and ``executor`` differ.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime as _dt
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from device.backends.sim import SimConfig, SimulatedOmni
from device.errors import ConfigError, IdentificationError
from device.models.by_name import describe, make_model
from device.tissue.laws import DEFAULT_SURFACE_POINT, TissueSurface, Zone
from device.tissue.materials import PAPER_LABELS, PAPER_SILICONES, PAPER_TABLE1, PAPER_TABLE2, get_material, list_materials
from estimation.observers.interface import make_observer
from teleop.control.palpation import Palpation, PalpationConfig, identify_palpation
from teleop.experiments.executor import LOCAL, StudyExecutor, open_executor

PARAMS = ("k_l", "b_l", "k_nl", "b_nl")
#: paper Tables 3–5, percent correct (Gel, 00-50, DS10, DS30)
PAPER_TABLES_345 = {
    "BC(k_l)": dict(zip(PAPER_SILICONES, (100.0, 50.0, 50.0, 100.0))),
    "BC(k_nl)": dict(zip(PAPER_SILICONES, (100.0, 96.88, 100.0, 100.0))),
    "SBC(k_l,k_nl)": dict(zip(PAPER_SILICONES, (100.0, 100.0, 100.0, 100.0))),
}
CLASSIFIERS = {"BC(k_l)": ["k_l"], "BC(k_nl)": ["k_nl"], "SBC(k_l,k_nl)": ["k_l", "k_nl"]}


@dataclass(frozen=True)
class TrialSpec:
    material: str
    seed: int
    role: str                 # "train" or "test"
    dt: float = 2e-3
    substeps: int = 10
    model: str = "rigid"
    params: str | None = None         # parameter set of the model (device.models.by_name.make_model)
    keep_record: bool = False
    duration: float = 3.0
    transient: float = 1.0
    material_override: object = None   # a device.tissue.laws.Material used instead of the library's
    keep_signals: bool = False         # return the pressing samples beside the simulator's truth (bench_identification_bias)
    quantisation: bool = True          # encoder quantisation (False: exact joint positions, for the bias study)
    twin: int = 0                      # twin runs per law that invert the damping's closed-loop bias (0: none; DEFAULT_TWIN_RUNS)


#: Twin runs per law in ``palpate experiment`` (estimation.identification.twin): 4 runs at each of the two laws
#: give the bias to ±sd/2, at 9 palpations' cost per trial
DEFAULT_TWIN_RUNS = 4


def _simulate(spec: TrialSpec, truth: bool = True):
    """One palpation of ``spec`` in lockstep: (PalpationResult, robot model, surface, logs).

    ``logs``: the simulator's normal force per pressing sample (``f_true``, scoring only; with
    ``keep_signals`` also ``x_true``, ``v_true``) and, with ``keep_record``, the timeline (``t``, ``x``,
    ``f_est``).  ``truth=False`` (twin runs) logs no truth at all.
    """
    rng = np.random.default_rng(spec.seed)
    material = spec.material_override or get_material(spec.material)
    surface = TissueSurface(point=DEFAULT_SURFACE_POINT, zones=[Zone("sample", material, (0.0, 0.0), 0.03)], seed=rng)
    sim = SimulatedOmni(SimConfig(dt=spec.dt, substeps=spec.substeps, seed=int(rng.integers(2**31)),
                                  encoder_resolution=None if spec.quantisation else (0.0, 0.0, 0.0)), environments=[surface])
    kin = sim.kinematics
    # the sample sits under the tip, placed by hand: start 1.5-2.5 mm above it, ±2 mm laterally
    start = surface.point_at(float(rng.uniform(-2e-3, 2e-3)), float(rng.uniform(-2e-3, 2e-3)), -float(rng.uniform(1.5e-3, 2.5e-3)))
    sim.reset(kin.ik(start))
    model = make_model(spec.model, params=spec.params, for_simulator=True)
    observer = make_observer("fto", model, spec.dt)
    routine = Palpation(model, spec.dt, PalpationConfig(normal=tuple(surface.n), duration=spec.duration, transient=spec.transient))
    n = surface.n
    f_true, t_all, x_all, x_true_all, fest_all, v_true = [], [], [], [], [], []
    with sim:
        st = sim.read()
        observer.update(st.q, np.zeros(3), st.t)
        routine.start(st.t, st.q)
        tau_prev = np.zeros(3)
        t_max = 2.0 * (spec.duration + 5.0)
        while not routine.finished and st.t < t_max:
            st = sim.read()
            est = observer.update(st.q, tau_prev, st.t)
            n_rec = len(routine.record.t)
            tau = routine.step(st.t, st.q, est)
            if truth and len(routine.record.t) > n_rec:  # a pressing sample was recorded: log the truth beside it
                gt = sim.ground_truth()
                f_true.append(float(n @ gt.force_on_env))
                if spec.keep_signals:
                    x_true_all.append(float(n @ gt.p))
                    v_true.append(float(n @ gt.v))
            if spec.keep_record:
                t_all.append(st.t)
                x_all.append(float(n @ kin.fk(st.q)))
                fest_all.append(float(n @ est.f))
            tau_prev = sim.write(tau)
    return routine.result(), model, surface, {"f_true": f_true, "t": t_all, "x": x_all, "x_true": x_true_all,
                                              "f_est": fest_all, "v_true": v_true}


def run_trial(spec: TrialSpec) -> dict:
    """One palpation trial in lockstep; returns a JSON-ready dict (SI units).

    Keys beside the spec's: ``estimated`` / ``stderr`` / ``identifiable`` (Tables 1–5: zero-phase signals,
    x0 fitted on the cubic model, Newey–West errors, the cubic fit twin-corrected when ``spec.twin``),
    ``observer`` (the observer's signals and the detected contact, as the live zone worker identifies),
    ``true_force`` (the same with the simulator's force), ``twin``, quality figures, optional signals/record.
    """
    result, model, surface, logs = _simulate(spec)
    n = surface.n
    f_true, t_all, x_all, x_true_all, fest_all, v_true = (logs[k] for k in ("f_true", "t", "x", "x_true", "f_est", "v_true"))
    out = {
        "material": spec.material,
        "seed": spec.seed,
        "role": spec.role,
        "ok": result.ok,
        "abort_reason": result.abort_reason if result.ok is False else None,
        "law": surface.laws[0].to_dict(),
        "surface_x": float(n @ surface.point),
    }
    if not result.ok and result.abort_reason is None:
        out["abort_reason"] = "did not finish within the time limit"
    if result.ok:
        ft = np.asarray(f_true)
        rec = result.record
        used = rec["t"] >= result.transient
        out["rms_estimation_error_N"] = float(np.sqrt(np.mean((rec["f"][used] - ft[used]) ** 2)))
        out["rms_tracking_error_N"] = float(np.sqrt(np.mean((rec["f_desired"][used] - ft[used]) ** 2)))
        out["x0_detected"] = result.x0
        try:
            # the live zone worker's identification (observer signals, detected contact) and the paper's validation
            obs_id = identify_palpation(result)
            out["observer"] = _params(obs_id)
            out["true_force"] = _params(identify_palpation(result, force=ft))
            # the identification of Tables 1–5: zero-phase signals, x0 fitted, twin-corrected
            ident = identify_palpation(result, x0="cubic-fit", signals="zero-phase", model=model)
            if spec.twin:
                ident["cubic"], out["twin"] = _twin_corrected(ident["cubic"], spec)
            out["estimated"] = _params(ident)
            out["stderr"] = {k: (v if math.isfinite(v) else None) for k, v in _params(ident, "stderr").items()}
            out["identifiable"] = {k: bool(v) for k, v in _params(ident, "identifiable").items()}
            out["x0_identified"] = ident["cubic"].x0
        except IdentificationError as exc:
            out["ok"] = False
            out["abort_reason"] = f"identification failed: {exc}"
        if spec.keep_signals:   # the simulator's truth is for scoring only
            out["signals"] = {k: rec[k].tolist() for k in ("t", "x", "v", "f", "q", "tau")}
            out["signals"].update(x_true=x_true_all, v_true=v_true, f_true=ft.tolist(), normal=n.tolist())
        if spec.keep_record:
            out["record"] = {
                "t": (rec["t"]).tolist(),
                "f_est": rec["f"].tolist(),
                "f_true": ft.tolist(),
                "f_desired": rec["f_desired"].tolist(),
                "x": (rec["x"] - out["surface_x"]).tolist(),
            }
            out["timeline"] = {"t": t_all, "x": (np.asarray(x_all) - out["surface_x"]).tolist(), "f_est": fest_all}
    return out


def _params(ident: dict, attr: str = "theta") -> dict:
    lin, cub = getattr(ident["linear"], attr), getattr(ident["cubic"], attr)
    return {"k_l": float(lin[0]), "b_l": float(lin[1]), "k_nl": float(cub[0]), "b_nl": float(cub[1])}


def _twin_corrected(cubic, spec: TrialSpec):
    """The cubic fit with its damping's closed-loop bias inverted by twin runs (estimation.identification.twin).

    ``spec.twin`` runs at θ_1 (the identified law) and, when its damping is positive, as many at θ_2 (the same
    without damping), seed i the same for both; each is this protocol again (a fresh start draw) on the twin
    law, identified the same way.  Returns (result, {"runs", "failed", "bias": {k_nl, b_nl}} with bias = θ̂ − θ̃).
    When fewer than 2 runs succeed, the fit is kept uncorrected with its damping's variance infinite (reported
    not identifiable) and the dict says why ("error"): a trial is never dropped for its twin.
    """
    from device.tissue.laws import CubicLaw, Material
    from estimation.identification.twin import damping_index, twin_corrected, twin_laws

    theta1, theta2 = twin_laws(cubic)
    laws = [theta1] if np.array_equal(theta1, theta2) else [theta1, theta2]
    runs, failed = [[] for _ in laws], 0
    for j in range(spec.twin):
        seed = int(np.random.default_rng((spec.seed, 0x7717, j)).integers(2**31))
        got = [_twin_run(dataclasses.replace(
            spec, seed=seed, role="twin", twin=0, keep_record=False, keep_signals=False,
            material_override=Material(f"twin of {spec.material}", CubicLaw(float(th[0]), float(th[1]))))) for th in laws]
        if any(g is None for g in got):   # keep the pairs whole: the slope compares the same seeds
            failed += 1
        else:
            for r, g in zip(runs, got):
                r.append(g)
    try:
        corrected = twin_corrected(cubic, *runs)
    except IdentificationError as exc:
        var = np.diag(cubic.covariance).copy()
        var[damping_index(cubic)] = np.inf
        kept = dataclasses.replace(cubic, covariance=np.diag(var), stderr=np.sqrt(var),
                                   corrections=(*cubic.corrections, f"twin correction failed ({exc}): damping not identifiable"))
        return kept, {"runs": len(runs[0]), "failed": failed, "bias": None, "error": str(exc)}
    bias = cubic.theta - corrected.theta
    return corrected, {"runs": len(runs[0]), "failed": failed, "bias": {"k_nl": float(bias[0]), "b_nl": float(bias[1])}}


def _twin_run(spec: TrialSpec):
    """One twin run's zero-phase cubic identification (no truth logged, no other identification), or None."""
    result, model, _, _ = _simulate(spec, truth=False)
    if not result.ok:
        return None
    try:
        return identify_palpation(result, x0="cubic-fit", signals="zero-phase", model=model)["cubic"]
    except IdentificationError:
        return None


def _run(spec: TrialSpec) -> dict:
    return run_trial(spec)


# ---------------------------------------------------------------- the protocol
def run_protocol(
    materials: list[str],
    trials: int = 32,
    seed: int = 0,
    jobs: int | None = None,
    separate_test_sets: bool = False,
    model: str = "rigid",
    progress: bool = True,
    dt: float = 2e-3,
    params: str | None = None,
    executor: StudyExecutor | None = None,
    twin: int = DEFAULT_TWIN_RUNS,
) -> list[dict]:
    """All trials of the protocol, in a stable order.

    Run by ``executor`` (:func:`teleop.experiments.executor.open_executor`), or by ``jobs`` local processes
    (default: all cores) when it is None.
    """
    from tqdm import tqdm

    specs = []
    n_test = trials * (len(CLASSIFIERS) if separate_test_sets else 1)
    for mi, mat in enumerate(materials):
        base = seed * 1_000_000 + mi * 10_000
        specs += [TrialSpec(mat, base + i, "train", dt=dt, model=model, params=params, keep_record=(i == 0), twin=twin)
                  for i in range(trials)]
        roles = [f"test{i // trials}" if separate_test_sets else "test" for i in range(n_test)]
        specs += [TrialSpec(mat, base + 5_000 + i, roles[i], dt=dt, model=model, params=params, twin=twin) for i in range(n_test)]
    if executor is None:
        with open_executor(LOCAL, jobs) as ex:
            return run_protocol(materials, trials, seed, jobs, separate_test_sets, model, progress, dt, params, ex, twin)
    return list(tqdm(executor.map(_run, specs, chunksize=4), total=len(specs), unit="trial", desc="palpations",
                     disable=not progress))


def _mm(name: str, value: float) -> float:
    from device.tissue.materials import TABLE_TO_SI

    return value / TABLE_TO_SI[name]


def analyse(results: list[dict], materials: list[str], separate_test_sets: bool = False) -> dict:
    """Tables 1–5, t-tests and the classifiers from the trial results."""
    from scipy import stats

    from classification.bayes import GaussianBayesClassifier

    ok = [r for r in results if r["ok"]]
    aborted = [r for r in results if not r["ok"]]
    train = [r for r in ok if r["role"] == "train"]
    test = [r for r in ok if r["role"].startswith("test")]
    table1, table2, reported = {}, {}, {}
    for m in materials:
        rows = [r for r in train if r["material"] == m]
        if len(rows) < 2:
            raise IdentificationError(f"material {m!r} has {len(rows)} successful training trials; need ≥ 2")
        table1[m], table2[m], reported[m] = {}, {}, {}
        for p in PARAMS:
            # a parameter enters the tables only if most trials identified it; its mean and sd are then over every
            # trial (over the identified ones alone they would be truncated: selected on θ̂ ≥ 4σ)
            reported[m][p] = n_id = sum(1 for r in rows if r["identifiable"][p])
            vals = [_mm(p, r["estimated"][p]) for r in rows]
            use = n_id >= max(2, (len(rows) + 1) // 2)
            table1[m][p] = float(np.mean(vals)) if use else None
            table2[m][p] = float(np.std(vals, ddof=1)) if use else None
    # classification: classifiers fitted on training trials, tested on test trials
    tables345 = {}
    confusion = {}
    unclassified = {}
    for cname, feats in CLASSIFIERS.items():
        def usable(r, feats=feats):   # no number that is not identified reaches a classifier
            return all(r["identifiable"][f] for f in feats)
        fit_on = [r for r in train if usable(r)]
        Xtr = np.array([[r["estimated"][f] for f in feats] for r in fit_on])
        ytr = np.array([r["material"] for r in fit_on])
        clf = GaussianBayesClassifier().fit(Xtr, ytr, feature_names=feats)
        tset = [r for r in test if r["role"] == f"test{list(CLASSIFIERS).index(cname)}"] if separate_test_sets else test
        unclassified[cname] = {"test": sum(1 for r in tset if not usable(r)), "train": sum(1 for r in train if not usable(r))}
        tset = [r for r in tset if usable(r)]
        Xte = np.array([[r["estimated"][f] for f in feats] for r in tset])
        yte = np.array([r["material"] for r in tset])
        pred = clf.predict(Xte)
        tables345[cname] = {m: float(100.0 * np.mean(pred[yte == m] == m)) if np.any(yte == m) else None for m in materials}
        confusion[cname] = {m: {p: int(np.sum((yte == m) & (pred == p))) for p in materials} for m in materials}
    # the paper's validation: observer-estimated vs true-force identification (same signals otherwise), paired t-tests
    ttests = {}
    for m in materials:
        rows = [r for r in ok if r["material"] == m]
        ttests[m] = {}
        for p in PARAMS:
            a = np.array([r["observer"][p] for r in rows])
            b = np.array([r["true_force"][p] for r in rows])
            t, pval = stats.ttest_rel(a, b)
            ttests[m][p] = {"t": float(t), "p": float(pval), "mean_difference_table_units": float(_mm(p, np.mean(a - b))),
                            "significant_at_0.05": bool(pval < 0.05)}
    quality = {
        m: {
            "rms_estimation_error_N": float(np.mean([r["rms_estimation_error_N"] for r in ok if r["material"] == m])),
            "rms_tracking_error_N": float(np.mean([r["rms_tracking_error_N"] for r in ok if r["material"] == m])),
        }
        for m in materials
    }
    return {
        "table1": table1,
        "table2": table2,
        "reported": reported,
        "observer": {m: {p: float(np.mean([_mm(p, r["observer"][p]) for r in train if r["material"] == m])) for p in PARAMS}
                     for m in materials},
        "coverage": coverage_summary(ok, materials),
        "tables345": tables345,
        "unclassified": unclassified,
        "confusion": confusion,
        "ttests": ttests,
        "quality": quality,
        "n_trials": len(results),
        "n_ok": len(ok),
        "aborted": [{"material": r["material"], "seed": r["seed"], "reason": r["abort_reason"]} for r in aborted],
    }


def coverage_summary(ok: list[dict], materials: list[str]) -> dict:
    """The cubic model's k_nl and b_nl beside the simulator's law, per material of a cubic law, all completed trials.

    ``law``: the law's k3 and b (k3 is a per-trial draw: its mean), table units.  Per parameter: ``identified``
    (trials that report it), ``mean`` and ``sd`` over those (table units), and ``coverage``: the share of them whose
    ±2σ interval contains the trial's own law value (nominal 95.4 %; None when no trial reports it).
    ``x0_error_mm``: mean fitted x0 minus the true surface.
    """
    out = {}
    for m in materials:
        rows = [r for r in ok if r["material"] == m]
        law = [r["law"] for r in rows]
        if not rows or not all(w.get("kind") == "cubic" for w in law):
            continue
        truth = {"k_nl": np.array([w["k3"] for w in law]), "b_nl": np.array([w["b"] for w in law])}
        entry = {"n": len(rows), "law": {p: float(_mm(p, np.mean(truth[p]))) for p in truth},
                 "x0_error_mm": float(np.mean([(r["x0_identified"] - r["surface_x"]) * 1e3 for r in rows]))}
        for p, true in truth.items():
            sel = np.array([r["identifiable"][p] for r in rows])
            est = np.array([r["estimated"][p] for r in rows])
            se = np.array([r["stderr"][p] for r in rows])
            n = int(sel.sum())
            entry[p] = {"identified": n,
                        "mean": float(_mm(p, est[sel].mean())) if n else None,
                        "sd": float(_mm(p, est[sel].std(ddof=1))) if n > 1 else None,
                        "coverage": float(np.mean(np.abs(est[sel] - true[sel]) <= 2 * se[sel])) if n else None}
        out[m] = entry
    return out


def build_library(results: list[dict], materials: list[str], provenance_note: str = "", model: str = "rigid model, parameters urdf"):
    """The tissue library (k_l, k_nl, b_l, b_nl in SI) from the training trials."""
    from classification.library import Provenance, TissueLibrary

    train = [r for r in results if r["ok"] and r["role"] == "train" and r["material"] in materials]
    # the live zone worker identifies from the observer's signals at the detected contact: the library must match it
    X = np.array([[r["observer"][p] for p in ("k_l", "k_nl", "b_l", "b_nl")] for r in train])
    y = np.array([r["material"] for r in train])
    prov = Provenance(
        source="palpate experiment on the simulated Omni (FTO force estimates)",
        protocol="eq 22 force profile, 3 s with 1 s transient discarded, FTO (paper gains), " + model + ", "
                 "x0 = detected contact point (0.05 N), shared by both models",
        notes=provenance_note,
    )
    return TissueLibrary.from_samples(X, y, ["k_l", "k_nl", "b_l", "b_nl"], provenance=prov,
                                      feature_units=["N/m", "N/m^3", "N*s/m", "N*s/m"])


# ---------------------------------------------------------------- report
def format_value(x: float | None, digits: int = 4) -> str:
    """``x`` with ``digits`` significant digits for the report; an en dash for a missing value."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    return f"{x:.{digits}g}"


def report_markdown(doc: dict, materials: list[str]) -> str:
    a = doc["analysis"]
    paper = [m for m in materials if m in PAPER_TABLE1]
    L = [
        "# palpate experiment — the paper's protocol on the simulated Omni",
        "",
        f"{doc['trials_per_material']} training + {doc['test_trials_per_material']} test trials per material, seed {doc['seed']}, "
        f"{a['n_ok']}/{a['n_trials']} trials completed, wall time {doc['wall_time_s']:.1f} s on "
        f"{doc.get('executor', str(doc['jobs']) + ' process(es)')} ({doc['created']}).",
        "",
        "Protocol: start 1.5–2.5 mm above the sample (±2 mm laterally), approach at 5 mm/s until the estimated force "
        "exceeds 0.05 N on 5 consecutive samples, eq 18 force control (k_Fi = 5, gravity compensation) tracking eq 22 "
        f"for 3 s, first 1 s discarded, FTO (K1 = 60, K2 = 1200, K3 = 8000, α = 3/4) on the {doc.get('model_params', 'rigid model')} at {doc['rate_hz']:g} Hz, 10 "
        "physics sub-steps. Tables 1–5 identify after the press: v and F_e recomputed from the joint log by a zero-phase "
        "smoother and eq 1 (no observer lag), x0 fitted on the cubic model and shared with the linear one, Newey–West "
        f"standard errors, and the damping's closed-loop bias removed by {doc.get('twin_runs', 0)} twin runs per trial "
        "(docs/identification.md). A parameter is reported only where identified (σ ≤ 25 % of a positive value); "
        "'–' marks one that most trials could not resolve. Units below as printed in "
        "the paper: k_l N/mm, b_l N·s/mm, k_nl N/mm³, b_nl N·s/mm.",
        "",
        "## Materials (simulator laws)",
        "",
        "| material | law | parameters (SI) | per-trial variability |",
        "|---|---|---|---|",
    ]
    for m in materials:
        mat = get_material(m)
        law = mat.law.to_dict()
        params = ", ".join(f"{k} = {v:.4g}" for k, v in law.items() if k != "kind" and isinstance(v, (int, float)))
        var = ", ".join(f"{k} {v * 100:.1f} %" for k, v in mat.variability.items()) or ("specimen draw" if mat.variants else "none")
        L.append(f"| {m} | {law['kind']} | {params} | {var} |")
    L += ["", "## Table 1 — means (simulation | paper)", "", "| material | k_l | b_l | k_nl | b_nl |", "|---|---|---|---|---|"]
    for m in materials:
        row = [f"{format_value(a['table1'][m][p])} \\| {format_value(PAPER_TABLE1.get(m, {}).get(p))}" for p in PARAMS]
        L.append(f"| {PAPER_LABELS.get(m, m)} | " + " | ".join(row) + " |")
    L += ["", "## Table 2 — standard deviations (simulation | paper)", "", "| material | k_l | b_l | k_nl | b_nl |", "|---|---|---|---|---|"]
    for m in materials:
        row = [f"{format_value(a['table2'][m][p])} \\| {format_value(PAPER_TABLE2.get(m, {}).get(p))}" for p in PARAMS]
        L.append(f"| {PAPER_LABELS.get(m, m)} | " + " | ".join(row) + " |")
    if paper:
        L += ["", "Relative difference of the means from Table 1 (the calibration target is within 10 % for k_l and k_nl; "
              "spreads within a factor 2 of Table 2):", "", "| material | k_l mean | k_nl mean | k_l sd ratio | k_nl sd ratio |", "|---|---|---|---|---|"]
        for m in paper:
            t1, t2 = a["table1"][m], a["table2"][m]
            if None in (t1["k_l"], t1["k_nl"]):
                continue
            L.append(
                f"| {PAPER_LABELS[m]} | {100 * (t1['k_l'] / PAPER_TABLE1[m]['k_l'] - 1):+.1f} % | "
                f"{100 * (t1['k_nl'] / PAPER_TABLE1[m]['k_nl'] - 1):+.1f} % | {t2['k_l'] / PAPER_TABLE2[m]['k_l']:.2f} | "
                f"{t2['k_nl'] / PAPER_TABLE2[m]['k_nl']:.2f} |"
            )
    for i, (cname, vals) in enumerate(a["tables345"].items()):
        L += ["", f"## Table {3 + i} — {cname}, percent correct (simulation | paper)", "",
              "| " + " | ".join(PAPER_LABELS.get(m, m) for m in materials) + " |", "|" + "---|" * len(materials)]
        L.append("| " + " | ".join(f"{format_value(vals[m], 4)} \\| {format_value(PAPER_TABLES_345[cname].get(m), 4)}" for m in materials) + " |")
        skipped = (a.get("unclassified") or {}).get(cname) or {}
        if skipped.get("test") or skipped.get("train"):
            L += ["", f"Left out (a feature not identified): {skipped['test']} test and {skipped['train']} training trial(s)."]
    rep = a.get("reported") or {}
    if rep:
        L += ["", "Trials (of the training trials) that identified each parameter:", "",
              "| material | k_l | b_l | k_nl | b_nl |", "|---|---|---|---|---|"]
        for m in materials:
            L.append(f"| {PAPER_LABELS.get(m, m)} | " + " | ".join(str(rep[m][p]) for p in PARAMS) + " |")
    cov = a.get("coverage") or {}
    if cov:
        L += ["", "## Cubic model beside the simulator's law (all completed trials)", "",
              "identified = trials reporting the parameter; coverage = share of those whose ±2σ interval contains the "
              "trial's own law value (nominal 95.4 %).", "",
              "| material | k_nl (law) | identified | coverage | b_nl (law) | identified | coverage | x0 − surface (mm) |",
              "|---|---|---|---|---|---|---|---|"]
        for m in materials:
            if m not in cov:
                continue
            c = cov[m]
            cells = []
            for p in ("k_nl", "b_nl"):
                e = c[p]
                cv = "–" if e["coverage"] is None else f"{100 * e['coverage']:.0f} %"
                cells += [f"{format_value(e['mean'])} ({format_value(c['law'][p])})", f"{e['identified']}/{c['n']}", cv]
            L.append(f"| {PAPER_LABELS.get(m, m)} | " + " | ".join(cells) + f" | {c['x0_error_mm']:+.3f} |")
    obs = a.get("observer") or {}
    if obs:
        L += ["", "## The observer's identification (what the live zone worker and the tissue library use)", "",
              "The FTO's causal v̂ and F̂_e as the loop saw them, x0 = the detected contact (0.05 N), training-trial means; "
              "its damping carries the observer's lag and its k_nl the late contact point (docs/identification.md).", "",
              "| material | k_l | b_l | k_nl | b_nl |", "|---|---|---|---|---|"]
        for m in materials:
            L.append(f"| {PAPER_LABELS.get(m, m)} | " + " | ".join(format_value(obs[m][p]) for p in PARAMS) + " |")
    L += ["", "## Observer-estimated vs true-force identification (paired t-tests, all completed trials)", "",
          "| material | parameter | mean difference (table units) | t | p | significant at 0.05 |", "|---|---|---|---|---|---|"]
    for m in materials:
        for p in PARAMS:
            tt = a["ttests"][m][p]
            L.append(f"| {PAPER_LABELS.get(m, m)} | {p} | {format_value(tt['mean_difference_table_units'], 3)} | {format_value(tt['t'], 3)} | "
                     f"{format_value(tt['p'], 3)} | {'yes' if tt['significant_at_0.05'] else 'no'} |")
    L += ["", "## Force estimation and tracking (identified window)", "", "| material | RMS estimation error (N) | RMS tracking error (N) |", "|---|---|---|"]
    for m in materials:
        qd = a["quality"][m]
        L.append(f"| {PAPER_LABELS.get(m, m)} | {qd['rms_estimation_error_N']:.4f} | {qd['rms_tracking_error_N']:.4f} |")
    if a["aborted"]:
        L += ["", "## Aborted trials", ""] + [f"- {x['material']} seed {x['seed']}: {x['reason']}" for x in a["aborted"]]
    L += ["", "## Figures", "", "![Fig. 2](fig2_force.png)", "", "![Fig. 3](fig3_indentation.png)", "",
          "![Fig. 4](fig4_k_l.png)", "", "![Fig. 5](fig5_k_nl.png)", "", "![k_l vs k_nl](scatter.png)", ""]
    return "\n".join(L)


def write_figures(results: list[dict], out: Path, materials: list[str]) -> None:
    from classification.plots import plot_parameter_distributions, plot_parameter_scatter
    from estimation.plots import force_figure, indentation_figure

    shown = next((r for r in results if r.get("record") and r["material"] == "ecoflex-00-50"), None)
    shown = shown or next((r for r in results if r.get("record")), None)
    if shown:
        rec = shown["record"]
        force_figure(np.array(rec["t"]), np.array(rec["f_true"]), {"FTO": np.array(rec["f_est"])}, np.array(rec["f_desired"]),
                     out / "fig2_force.png", title=f"{PAPER_LABELS.get(shown['material'], shown['material'])}: force (time since contact)",
                     true_label="true (simulator; the paper's sensor)")
        tl = shown["timeline"]
        indentation_figure(np.array(tl["t"]), np.array(tl["x"]), out / "fig3_indentation.png",
                           title="tip position along n below the sample surface (positive = indenting)")
    test = [r for r in results if r["ok"] and r["role"].startswith("test")]
    train = [r for r in results if r["ok"] and r["role"] == "train"]
    for name, fig in (("k_l", "fig4_k_l.png"), ("k_nl", "fig5_k_nl.png")):
        stats = {}
        for m in materials:
            v = np.array([_mm(name, r["estimated"][name]) for r in train if r["material"] == m])
            stats[m] = (float(v.mean()), float(v.std(ddof=1)))
        vals = np.array([_mm(name, r["estimated"][name]) for r in test])
        labels = np.array([r["material"] for r in test])
        unit = "N/mm" if name == "k_l" else "N/mm³"
        plot_parameter_distributions(vals, labels, out / fig, feature_name=name, unit=unit, stats=stats)
    X = np.array([[_mm("k_l", r["estimated"]["k_l"]), _mm("k_nl", r["estimated"]["k_nl"])] for r in train + test])
    labels = np.array([r["material"] for r in train + test])
    plot_parameter_scatter(X, labels, out / "scatter.png", feature_names=("k_l", "k_nl"), units=("N/mm", "N/mm³"))


def experiment(out_dir, materials=None, trials=32, seed=0, jobs=None, separate_test_sets=False, model="rigid",
               progress=True, library_out=None, rate: float = 500.0, params: str | None = None,
               executor: str = LOCAL, twin: int = DEFAULT_TWIN_RUNS) -> dict:
    """The paper's protocol (module docstring): trials, analysis, library, figures and report in ``out_dir``.

    ``model`` and ``params`` choose the FTO's and the controller's dynamic
    model and its parameter set (:func:`device.models.by_name.make_model`).
    ``executor``: ``local`` (``jobs`` processes, default all cores) or
    ``dask://HOST:PORT`` (:mod:`teleop.experiments.executor`).  ``twin``: twin runs per trial that remove the
    damping's closed-loop bias (0: none; each run costs one palpation).
    """
    materials = list(materials or PAPER_SILICONES)
    known = set(list_materials())
    bad = [m for m in materials if m not in known]
    if bad:
        raise ConfigError(f"unknown material(s) {bad}; available: {', '.join(sorted(known))}")
    if trials < 2:
        raise ConfigError("--trials must be at least 2 (a spread needs two)")
    if not 100.0 <= rate <= 5000.0:
        raise ConfigError(f"--rate must be within 100-5000 Hz, got {rate}")
    if not (isinstance(twin, int) and (twin == 0 or 2 <= twin <= 64)):
        raise ConfigError(f"--twin-runs must be 0 (no correction) or 2-64, got {twin!r}")
    model_text = describe(make_model(model, params=params, for_simulator=True))   # fails early on a bad --params
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with open_executor(executor, jobs) as ex:
        wall = time.perf_counter()
        results = run_protocol(materials, trials, seed, jobs, separate_test_sets, model, progress, dt=1.0 / rate,
                               params=params, executor=ex, twin=twin)
        wall = time.perf_counter() - wall
        jobs, ran_on = ex.workers, ex.description
    analysis = analyse(results, materials, separate_test_sets)
    doc = {
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "materials": materials,
        "trials_per_material": trials,
        "test_trials_per_material": trials * (3 if separate_test_sets else 1),
        "seed": seed,
        "jobs": jobs,
        "executor": ran_on,
        "wall_time_s": wall,
        "model": model,
        "model_params": model_text,
        "rate_hz": rate,
        "twin_runs": twin,
        "analysis": analysis,
    }
    library = build_library(results, materials, provenance_note=f"seed {seed}, {trials} training trials per material, "
                                                                f"control and observer at {rate:g} Hz", model=model_text)
    library.save(out / "tissue_library.json")
    if library_out:
        library.save(library_out)
    (out / "results.json").write_text(json.dumps(doc, indent=2) + "\n")
    with open(out / "trials.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["material", "role", "seed", "ok", "abort_reason", *[f"{p}_est" for p in PARAMS],
                    *[f"{p}_stderr" for p in PARAMS], *[f"{p}_identifiable" for p in PARAMS],
                    *[f"{p}_observer" for p in PARAMS], *[f"{p}_true_force" for p in PARAMS],
                    "twin_bias_k_nl", "twin_bias_b_nl", "rms_estimation_error_N", "rms_tracking_error_N"])
        for r in results:
            est, se, ok_p = r.get("estimated", {}), r.get("stderr", {}), r.get("identifiable", {})
            obs, tru, tw = r.get("observer", {}), r.get("true_force", {}), ((r.get("twin") or {}).get("bias") or {})
            w.writerow([r["material"], r["role"], r["seed"], r["ok"], r.get("abort_reason") or "",
                        *[est.get(p, "") for p in PARAMS], *[se.get(p, "") for p in PARAMS], *[ok_p.get(p, "") for p in PARAMS],
                        *[obs.get(p, "") for p in PARAMS], *[tru.get(p, "") for p in PARAMS],
                        tw.get("k_nl", ""), tw.get("b_nl", ""),
                        r.get("rms_estimation_error_N", ""), r.get("rms_tracking_error_N", "")])
    write_figures(results, out, materials)
    (out / "report.md").write_text(report_markdown(doc, materials))
    return doc


# ---------------------------------------------------------------- calibration of the silicones
CALIBRATION_NOTE = (
    "Cubic law F = k3 d^3 + b v (eq 4), b = Table 1's b_l. Identified as Tables 1-5 are (zero-phase signals, x0 "
    "fitted on the cubic model and shared with the linear one, [1, 3] s window, no twin correction: the stiffness "
    "bias it removes is under 1 %), k_nl comes out within 1 % of k3 and k_l 2-9 % above Table 1 when k3 = Table 1's "
    "k_nl: the paper's (k_l, k_nl) pairs are those of a cubic material pressed by eq 22. k3 is scaled until the "
    "relative errors of k_l and k_nl are equal and opposite. One trial's two estimates move together (d log k_nl ~ "
    "3 d log k_l for any change of the law or of the contact point), so material variability alone cannot give "
    "Table 2's pattern (k_l relatively more spread than k_nl); the log-normal sd of k3 is the geometric compromise "
    "sqrt(3 s_l s_nl) of Table 2's relative spreads."
)


def calibrate_silicones(out_path, trials: int = 8, iterations: int = 3, seed: int = 90_000, jobs=None, progress=True,
                        executor: str = LOCAL) -> dict:
    """Scale each silicone's k3 until k_l and k_nl miss Table 1 by equal and opposite factors; set the variability.

    Writes the JSON that :func:`device.tissue.materials.silicone_laws` reads.  ``executor`` and ``jobs`` as
    for :func:`experiment`.
    """
    with open_executor(executor, jobs) as ex:
        return _calibrate_silicones(out_path, trials, iterations, seed, ex, progress)


def _calibrate_silicones(out_path, trials: int, iterations: int, seed: int, ex: StudyExecutor, progress: bool) -> dict:
    from device.tissue.laws import CubicLaw, Material
    from device.tissue.materials import silicone_laws

    laws = {m: dict(v) for m, v in silicone_laws().items()}
    k3 = {m: float(laws[m]["law"].get("k3", PAPER_TABLE1[m]["k_nl"] * 1e9)) for m in PAPER_SILICONES}
    b = {m: PAPER_TABLE1[m]["b_l"] * 1e3 for m in PAPER_SILICONES}
    history = []
    from tqdm import tqdm

    for it in range(iterations):
        specs = [
            TrialSpec(m, seed + 100 * it + i, "train", material_override=Material(m, CubicLaw(k3[m], b[m])))
            for m in PAPER_SILICONES
            for i in range(trials)
        ]
        res = list(tqdm(ex.map(_run, specs, chunksize=2), total=len(specs), desc=f"calibration {it + 1}/{iterations}",
                        disable=not progress))
        step = {}
        for m in PAPER_SILICONES:
            ok = [r["estimated"] for r in res if r["material"] == m and r["ok"]]
            if not ok:
                raise IdentificationError(f"calibration: no completed trial for {m}")
            kl = float(np.mean([r["k_l"] for r in ok]))
            knl = float(np.mean([r["k_nl"] for r in ok]))
            step[m] = {"k3": k3[m], "k_l_mm": kl / 1e3, "k_nl_mm": knl / 1e9}
            # balance the two relative errors, log(k_l/T1) = −log(k_nl/T1): for a cubic law scaling k3 by s
            # scales k_nl by s and k_l by s^(1/3), so their log-error sum moves by (4/3) log s
            e_sum = math.log(kl / (PAPER_TABLE1[m]["k_l"] * 1e3)) + math.log(knl / (PAPER_TABLE1[m]["k_nl"] * 1e9))
            k3[m] *= math.exp(-0.75 * e_sum)
        history.append(step)
    materials = {}
    for m in PAPER_SILICONES:
        s_l = PAPER_TABLE2[m]["k_l"] / PAPER_TABLE1[m]["k_l"]
        s_nl = PAPER_TABLE2[m]["k_nl"] / PAPER_TABLE1[m]["k_nl"]
        last = history[-1][m]
        materials[m] = {
            "law": CubicLaw(k3[m], b[m]).to_dict(),
            "variability": {"k3": math.sqrt(3.0 * s_l * s_nl)},
            "calibration": {"k_l_mm_last_iteration": last["k_l_mm"], "k_nl_mm_last_iteration": last["k_nl_mm"],
                            "k3_last_iteration": last["k3"]},
            "notes": "cubic law; k3 balances the k_l and k_nl errors; variability sqrt(3 s_l s_nl)",
        }
    doc = {
        "schema_version": 1,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "method": CALIBRATION_NOTE,
        "trials_per_iteration": trials,
        "history": history,
        "materials": materials,
    }
    Path(out_path).write_text(json.dumps(doc, indent=2) + "\n")
    return doc


# ---------------------------------------------------------------- CLI
