"""Calibration of the tissue classifiers' probabilities: ECE before and after the library's temperature.

Three sets of held-out samples, each classified with the naive SBC(k_l, k_nl)
(eq 21, the identify reply's classifier) and the full-covariance one, once
untempered (T = 1, before) and once with the library's cross-validated
temperature (after):

1. simulated palpations that the library was not built from: the ``test``
   trials of ``palpate experiment --rate 1000`` runs (``--experiment DIR``,
   their ``trials.csv``), classified with the shipped library (or
   ``--library``); without ``--experiment`` the bench runs a small protocol
   itself (``--trials`` per material, seed 1, 1 kHz);
2. the 190 measured phantom curves, nested cross-validation: per outer fold
   (stratified 5-fold, and specimen-out) a library from the other folds,
   calibrated by its own inner cross-validation;
3. ``palpate loopback`` reports (``--loopback FILE.json ...``): the confusion
   matrix of the zone visits against their true material, the reply's
   probability as it was sent, and the probabilities recomputed from the
   visits' identified k_l and k_nl with ``--before-library`` (T = 1) and with
   ``--library``.

Printed per set: n, accuracy, mean top-class probability, ECE (10 bins),
log loss, Brier score, and for the Ecoflex 00-50 / Dragon Skin 10 pair the
same restricted to its samples.  ``--plot PNG`` draws the reliability
diagram of set 1 (naive), ``--json OUT`` keeps every figure.

Run: python bench/bench_calibration.py [--experiment DIR ...] [--loopback R.json ...] [--plot PNG]
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from common import machine
from classification.bayes import calibration_curve, calibration_summary, stratified_folds
from classification.library import TissueLibrary
from classification.registry import STIFFNESS_FEATURES, default_library_path

PAIR = ("ecoflex-00-50", "dragon-skin-10")
KINDS = ("naive", "full")
FEATS = list(STIFFNESS_FEATURES)


def _fmt(s: dict) -> str:
    return (f"n {s['n']:4d}  acc {s['accuracy']:.3f}  conf {s['mean_confidence']:.3f}  ECE {s['ece']:.3f}  "
            f"log loss {s['log_loss']:.3f}  Brier {s['brier']:.3f}")


def _evaluate(lib: TissueLibrary, X: np.ndarray, y: np.ndarray, kinds=KINDS) -> dict:
    """before/after summaries of each kind on (X, y), overall and on the overlapping pair."""
    out = {}
    pair = np.isin(y, PAIR)
    for kind in kinds:
        res = {}
        for when, T in (("before", 1.0), ("after", None)):
            clf = lib.to_classifier(kind, FEATS, **({} if T is None else {"temperature": T}))
            P = clf.predict_proba(X)
            res[when] = {"temperature": float(clf.temperature), "all": calibration_summary(y, P, clf.classes_),
                         "pair": calibration_summary(y[pair], P[pair], clf.classes_) if pair.any() else None,
                         "curve": calibration_curve(y, P, clf.classes_)}
        out[kind] = res
    return out


def _print(title: str, res: dict) -> None:
    print(f"\n{title}")
    for kind, r in res.items():
        for when in ("before", "after"):
            s = r[when]
            print(f"  {kind:5s} {when:6s} T = {s['temperature']:5.2f}  {_fmt(s['all'])}")
            if s["pair"] is not None:
                print(f"  {'':5s} {'':6s} {'00-50/DS10 pair':>10s}  {_fmt(s['pair'])}")


def _experiment_rows(dirs: list[str], trials: int, jobs: int) -> tuple[np.ndarray, np.ndarray, str]:
    rows = []
    if dirs:
        for d in dirs:
            with open(Path(d) / "trials.csv", newline="") as fh:
                rows += [r for r in csv.DictReader(fh) if r["ok"] == "True" and r["role"].startswith("test")]
        X = np.array([[float(r["k_l_est"]), float(r["k_nl_est"])] for r in rows])
        return X, np.array([r["material"] for r in rows]), f"test trials of {', '.join(dirs)}"
    from device.tissue.materials import PAPER_SILICONES
    from teleop.experiments.paper import run_protocol

    res = run_protocol(list(PAPER_SILICONES), trials=trials, seed=1, jobs=jobs, progress=False, dt=1e-3,
                      twin=0)   # stiffnesses only: their bias needs no twin
    res = [r for r in res if r["ok"]]
    X = np.array([[r["estimated"]["k_l"], r["estimated"]["k_nl"]] for r in res])
    return X, np.array([r["material"] for r in res]), f"{len(res)} trials of a 1 kHz protocol run here (seed 1)"


def _phantoms() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from teleop.experiments.phantoms import elastic_features

    return elastic_features()


def _nested(X, y, fold_of) -> dict:
    classes = np.unique(y)
    out = {}
    for kind in KINDS:
        P = {"before": np.zeros((y.size, classes.size)), "after": np.zeros((y.size, classes.size))}
        Ts = []
        for f in np.unique(fold_of):
            te = fold_of == f
            lib = TissueLibrary.from_samples(X[~te], y[~te], FEATS)
            P["before"][te] = lib.to_classifier(kind, temperature=1.0).predict_proba(X[te])
            clf = lib.to_classifier(kind)
            P["after"][te] = clf.predict_proba(X[te])
            Ts.append(clf.temperature)
        out[kind] = {"before": {"temperature": 1.0, "all": calibration_summary(y, P["before"], classes), "pair": None},
                     "after": {"temperature": float(np.median(Ts)), "all": calibration_summary(y, P["after"], classes),
                               "pair": None, "temperature_range": [float(min(Ts)), float(max(Ts))]}}
    return out


def _loopback(paths: list[str], before: TissueLibrary, after: TissueLibrary) -> dict:
    visits = []
    for p in paths:
        doc = json.loads(Path(p).read_text())
        for z in doc["zones"]:
            visits.append((doc.get("seed"), z))
    ok = [(s, z) for s, z in visits if z.get("ok") and z.get("class") is not None]
    truths = sorted({z["material_truth"] for _, z in ok})
    calls = sorted({z["class"] for _, z in ok} | set(truths))
    cm = {t: {c: sum(1 for _, z in ok if z["material_truth"] == t and z["class"] == c) for c in calls} for t in truths}
    # the stiffnesses as identified (the report gives them per mm)
    X = np.array([[z["k_l_N_per_mm"] * 1e3, z["k_nl_N_per_mm3"] * 1e9] for _, z in ok])
    y = np.array([z["material_truth"] for _, z in ok])
    sent = np.array([z["probability"] for _, z in ok])
    right = np.array([z["class"] == z["material_truth"] for _, z in ok])
    res = {"n_visits": len(visits), "n_identified": len(ok), "seeds": sorted({s for s, _ in visits if s is not None}),
           "confusion": cm, "sent_mean_probability": float(sent.mean()), "sent_accuracy": float(right.mean())}
    for name, lib in (("before", before), ("after", after)):
        clf = lib.to_classifier("naive", FEATS, **({"temperature": 1.0} if name == "before" else {}))
        P = clf.predict_proba(X)
        res[name] = {"temperature": float(clf.temperature), "all": calibration_summary(y, P, clf.classes_)}
        c = y == PAIR[0]
        if c.any():
            j = list(clf.classes_).index(PAIR[0])
            k = list(clf.classes_).index(PAIR[1])
            res[name]["zone_C"] = {"P(00-50)": [round(float(v), 3) for v in P[c, j]],
                                   "P(DS10)": [round(float(v), 3) for v in P[c, k]]}
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--library", default=default_library_path(), help="calibrated library (default: the shipped one)")
    ap.add_argument("--before-library", help="library the loopback replies were made with (default --library)")
    ap.add_argument("--experiment", nargs="*", default=[], metavar="DIR", help="palpate experiment output folders")
    ap.add_argument("--trials", type=int, default=8, help="without --experiment: trials per material and role")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--loopback", nargs="*", default=[], metavar="REPORT", help="palpate loopback --report files")
    ap.add_argument("--plot", help="reliability diagram of the simulated held-out set (PNG)")
    ap.add_argument("--json", help="write every figure here")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    lib = TissueLibrary.load(args.library)
    print(f"library: {args.library}")
    for kind in KINDS:
        cal = lib.calibration_for(kind, FEATS)
        print(f"  {kind:5s} SBC/QDA(k_l, k_nl): T = {cal.temperature:.3f} ({cal.method}; CV ECE {cal.ece_before:.3f}"
              f" -> {cal.ece_after:.3f}, log loss {cal.log_loss_before:.3f} -> {cal.log_loss_after:.3f})"
              if cal else f"  {kind}: no calibration (T = 1)")
    doc = {"library": args.library}

    X, y, what = _experiment_rows(args.experiment, args.trials, args.jobs)
    sim = _evaluate(lib, X, y)
    _print(f"1. simulated palpations, held out: {what}", sim)
    doc["simulated"] = {k: {w: {kk: vv for kk, vv in r.items() if kk != "curve"} for w, r in v.items()} for k, v in sim.items()}
    if args.plot:
        from classification.plots import plot_reliability_diagram

        curves = {"T = 1 (eq 21 as it stands)": sim["naive"]["before"]["curve"],
                  f"T = {sim['naive']['after']['temperature']:.2f} (library calibration)": sim["naive"]["after"]["curve"]}
        path = plot_reliability_diagram(curves, args.plot,
                                        title=f"SBC(k_l, k_nl), {y.size} held-out simulated palpations")
        print(f"  reliability diagram: {path}")

    Xp, yp, spec = _phantoms()
    for name, folds in (("stratified 5-fold (seed 1)", stratified_folds(yp, 5, seed=1)),
                        ("specimen-out", np.unique(spec, return_inverse=True)[1])):
        res = _nested(Xp, yp, folds)
        _print(f"2. measured phantoms (190 curves, 19 recipes), nested cross-validation, {name}", res)
        for kind in KINDS:
            lo, hi = res[kind]["after"]["temperature_range"]
            print(f"  {kind}: fold temperatures {lo:.2f}-{hi:.2f}")
        doc[f"phantoms {name}"] = res

    if args.loopback:
        before = TissueLibrary.load(args.before_library) if args.before_library else lib
        lb = _loopback(args.loopback, before, lib)
        print(f"\n3. loopback: {lb['n_visits']} visits in seeds {lb['seeds']}, {lb['n_identified']} identified")
        calls = list(next(iter(lb["confusion"].values())))
        print("  truth \\ call      " + "".join(f"{c[:16]:>17s}" for c in calls))
        for t, row in lb["confusion"].items():
            print(f"  {t:17s}" + "".join(f"{row[c]:17d}" for c in calls))
        print(f"  as sent: accuracy {lb['sent_accuracy']:.3f}, mean top probability {lb['sent_mean_probability']:.3f}")
        for name in ("before", "after"):
            s = lb[name]
            print(f"  recomputed {name:6s} T = {s['temperature']:.2f}  {_fmt(s['all'])}")
            if "zone_C" in s:
                print(f"    zone C (Ecoflex 00-50): P(00-50) {s['zone_C']['P(00-50)']}")
        doc["loopback"] = lb
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=1, default=lambda o: None) + "\n")
        print(f"\nfigures: {args.json}")


if __name__ == "__main__":
    main()
