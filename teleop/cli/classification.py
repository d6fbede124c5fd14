"""``palpate`` subcommands for identification and classification.

Each subcommand is a pair ``add_<name>_arguments(parser)`` /
``run_<name>(args) -> int`` wired into the main CLI (teleop/cli.py):

``identify CSV``
    Fit tissue models to a phantom compression file or a palpate t,x,v,f
    recording (formats: :mod:`teleop.experiments.phantoms`).
``train INPUT --out LIBRARY``
    Build a :class:`~classification.library.TissueLibrary` JSON from
    labelled parameter estimates (format below).
``classify LIBRARY INPUT``
    Classify parameter estimates against a library.
``phantoms``
    The phantom identification/classification check (docs/phantoms.md).

Lengths on the command line are in **millimetres** (``--window``, ``--x0``);
files and JSON outputs are SI.

Estimates file (``train`` and ``classify`` input)
    CSV with a header: a ``label`` column (the class; optional for
    ``classify``) and one column per feature, named like the identified
    parameters, optionally with the unit in brackets::

        label,k_l [N/m],k_nl [N/m^3]
        EF10_0T,3904.5,2.21e8

    or JSON: ``{"feature_units": {"k_l": "N/m"}, "samples": [{"label":
    "EF10_0T", "k_l": 3904.5, "k_nl": 2.21e8}, ...]}``.  ``classify`` also
    accepts the JSON written by ``identify --json`` (one trial).

Errors in the input print one line ``palpate <command>: error: ...`` on
stderr and return exit code 2.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from device.errors import ConfigError, DataFormatError, PalpateError
from device.textfiles import text_lines

__all__ = [
    "add_classify_arguments",
    "add_identify_arguments",
    "add_phantoms_arguments",
    "add_train_arguments",
    "run_classify",
    "run_identify",
    "run_phantoms",
    "run_train",
]

#: the largest estimates JSON file read (larger is not an estimates file)
MAX_JSON_BYTES = 256_000_000


def _fail(cmd: str, msg: Any) -> int:
    print(f"palpate {cmd}: error: {msg}", file=sys.stderr)
    return 2


def _pair_mm(text: str, what: str) -> tuple[float, float]:
    try:
        lo, hi = (float(s) for s in text.replace(":", ",").split(","))
    except ValueError:
        raise ConfigError(f"{what} must be LO,HI (two numbers), got {text!r}") from None
    return lo, hi


def _x0_arg(text: str | None):
    if text is None or text.lower() in ("auto", "fit", "detect"):
        return None if text is None or text.lower() == "auto" else text.lower()
    try:
        return float(text) * 1e-3
    except ValueError:
        raise ConfigError(f"--x0 must be auto, fit, detect or a position in mm, got {text!r}") from None


# --------------------------------------------------------------------------
# identify
# --------------------------------------------------------------------------


def add_identify_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of ``palpate identify``."""
    parser.add_argument("csv", help="phantom compression file (.csv/.csv.gz), t,x,v,f recording, or an MCAP"
                                    " session recording (.mcap: the palpations of its identification events)")
    parser.add_argument("--palpation", type=int, metavar="K",
                        help=".mcap input: only the K-th palpation (0-based; default all)")
    parser.add_argument("--model", default="both",
                        help="linear, cubic, both (default), linear+cubic, linear-elastic, cubic-elastic,"
                             " hunt-crossley:N")
    parser.add_argument("--window", metavar="LO,HI", help="indentation window after contact, mm")
    parser.add_argument("--time-window", metavar="T0,T1", help="time window, s")
    parser.add_argument("--discard", type=float, default=None,
                        help="seconds of transient removed (default 0; .mcap: the recorded palpation's transient)")
    parser.add_argument("--x0", help="contact point: auto (default: fit, else detect), fit, detect, or mm"
                                     " (.mcap default: the contact point the palpation detected)")
    parser.add_argument("--contact-threshold", type=float, default=0.05,
                        help="force above which a sample is in contact, N (default 0.05)")
    parser.add_argument("--json", metavar="OUT", help="write the results as JSON")
    return parser


def _identify_inputs(args: argparse.Namespace, load_recording) -> list:
    """(record, contact point or None, transient or None) per input of ``identify``.

    A ``.mcap`` session recording gives one record per palpation
    (:func:`teleop.record.palpation_records_from_recording`) with the
    contact point and transient of the palpation; other files one record.
    """
    if not str(args.csv).lower().endswith(".mcap"):
        if args.palpation is not None:
            raise ConfigError("--palpation applies to .mcap session recordings only")
        return [(load_recording(args.csv), None, None)]
    from teleop.experiments.phantoms import Recording
    from teleop.record import palpation_records_from_recording

    pals = palpation_records_from_recording(args.csv)
    if not pals:
        raise DataFormatError(f"{args.csv}: the recording has no identification event (no palpation record)")
    if args.palpation is not None:
        if not 0 <= args.palpation < len(pals):
            raise ConfigError(f"--palpation {args.palpation}: {args.csv} holds palpations 0..{len(pals) - 1}")
        pals = [pals[args.palpation]]
    return [(Recording(p.record["t"], p.record["x"], p.record["v"], p.record["f"], f"{Path(args.csv).stem}#{p.index} ({p.name})",
                       {"format": "mcap identification event", "zone": str(p.zone.get("id", ""))}), p.x0, p.transient)
            for p in pals]


def run_identify(args: argparse.Namespace) -> int:
    """Run ``palpate identify``; returns the exit code."""
    from estimation.identification import get_model, identify
    from teleop.experiments.phantoms import load_recording

    try:
        inputs = _identify_inputs(args, load_recording)
        models = ["linear", "cubic"] if args.model == "both" else [args.model]
        window = tuple(v * 1e-3 for v in _pair_mm(args.window, "--window")) if args.window else None
        tw = _pair_mm(args.time_window, "--time-window") if args.time_window else None
        x0_arg = _x0_arg(args.x0)
        runs = []
        for rec, x0_rec, discard_rec in inputs:
            x0 = x0_arg if args.x0 is not None or x0_rec is None else x0_rec
            discard = args.discard if args.discard is not None else (discard_rec or 0.0)
            runs.append((rec, [identify(rec.x, rec.v, rec.f, m, x0=x0, t=rec.t, discard=discard, window=window,
                                        time_window=tw, contact_threshold=args.contact_threshold) for m in models]))
    except (PalpateError, OSError) as exc:
        return _fail("identify", exc)
    for rec, results in runs:
        print(f"{rec.name}: {rec.t.size} samples ({rec.metadata.get('format', '?')} format)")
        for r in results:
            table = r.as_table_units()
            print(f"model {r.model}: N = {r.n_samples}, R² = {r.r2:.5f}, residual rms = {r.residual_rms:.4g} N,"
                  f" cond = {r.condition_number:.3g}, x0 = {r.x0 * 1e3:.4f} mm ({r.x0_method})")
            for j, name in enumerate(r.parameter_names):
                tu = get_model(r.model).table_units[j]
                print(f"  {name:>7} = {r.theta[j]:.6g} ± {r.stderr[j]:.3g} {r.units[j]}"
                      f"   ({table[name]:.6g} {tu})")
            for w in r.warnings:
                print(f"  warning: {w}")
    if args.json:
        docs = [{"source": str(args.csv), "name": rec.name, "results": [r.to_dict() for r in results]}
                for rec, results in runs]
        # one trial keeps the format `palpate classify` reads; several palpations of a recording are listed
        out = docs[0] if len(docs) == 1 else {"source": str(args.csv), "palpations": docs}
        try:
            Path(args.json).write_text(json.dumps(out, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
        except OSError as exc:
            return _fail("identify", f"cannot write {args.json}: {exc.strerror or exc}")
    return 0


# --------------------------------------------------------------------------
# estimates files
# --------------------------------------------------------------------------


def _split_unit(col: str) -> tuple[str, str]:
    col = col.strip()
    if col.endswith("]") and "[" in col:
        name, unit = col[:-1].split("[", 1)
        return name.strip(), unit.strip()
    return col, ""


def read_estimates(path, require_labels: bool = True):
    """Read an estimates file (module docstring).

    Returns
    -------
    X : ndarray, shape (n, d)
    labels : ndarray of str, shape (n,), or None
    feature_names, feature_units : list of str
    """
    path = Path(path)
    if path.suffix.lower() == ".json":
        try:
            size = path.stat().st_size
            if size > MAX_JSON_BYTES:
                raise DataFormatError(f"{path}: {size / 1e6:.0f} MB, larger than an estimates file can be "
                                      f"({MAX_JSON_BYTES / 1e6:.0f} MB)")
            text = path.read_text(encoding="utf-8-sig")
        except OSError as exc:
            raise DataFormatError(f"{path}: cannot read ({exc.strerror or exc})") from None
        except UnicodeDecodeError:
            raise DataFormatError(f"{path}: not UTF-8 text: not an estimates JSON file") from None
        return _estimates_json(path, text, require_labels)
    rows = []
    try:
        for lineno, line in text_lines(path, what="estimates CSV"):
            r = next(csv.reader([line]), [])
            if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#"):
                rows.append((lineno, r))
    except csv.Error as exc:
        raise DataFormatError(f"{path}:{lineno}: not a CSV row ({exc})") from None
    if not rows:
        raise DataFormatError(f"{path}: empty")
    hline, header = rows[0]
    cols = [_split_unit(c) for c in header]
    names = [c[0] for c in cols]
    label_col = next((i for i, n in enumerate(names) if n.lower() in ("label", "class")), None)
    if label_col is None and require_labels:
        raise DataFormatError(f"{path}:{hline}: no 'label' column in the header")
    feat = [i for i in range(len(names)) if i != label_col]
    if not feat:
        raise DataFormatError(f"{path}:{hline}: no feature columns")
    X, y = [], []
    for lineno, r in rows[1:]:
        if len(r) != len(names):
            raise DataFormatError(f"{path}:{lineno}: expected {len(names)} fields, got {len(r)}")
        try:
            vals = [float(r[i]) for i in feat]
        except ValueError:
            raise DataFormatError(f"{path}:{lineno}: a feature value is not a number") from None
        if not all(math.isfinite(v) for v in vals):
            raise DataFormatError(f"{path}:{lineno}: a feature value is not finite")
        X.append(vals)
        if label_col is not None:
            y.append(r[label_col].strip())
    if not X:
        raise DataFormatError(f"{path}: no data rows")
    return (np.array(X), np.array(y) if label_col is not None else None,
            [names[i] for i in feat], [cols[i][1] for i in feat])


def _estimates_json(path, text, require_labels):
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DataFormatError(f"{path}:{exc.lineno}: invalid JSON ({exc.msg})") from None
    if isinstance(data, dict) and "results" in data and isinstance(data["results"], list):
        # output of `palpate identify --json`: one trial
        feats, units, vals = [], [], []
        for r in data["results"]:
            for n, u, v in zip(r.get("parameter_names", []), r.get("units", []), r.get("theta", [])):
                feats.append(n)
                units.append(u)
                vals.append(float(v))
        if not feats:
            raise DataFormatError(f"{path}: identify output without parameters")
        return np.array([vals]), None, feats, units
    if not isinstance(data, dict) or not isinstance(data.get("samples"), list) or not data["samples"]:
        raise DataFormatError(f"{path}: expected an object with a non-empty 'samples' list")
    first = data["samples"][0]
    if not isinstance(first, dict):
        raise DataFormatError(f"{path}: samples[0] is not an object")
    feats = [k for k in first if k not in ("label", "class")]
    units_map = data.get("feature_units") or {}
    X, y = [], []
    for i, s in enumerate(data["samples"]):
        if not isinstance(s, dict) or set(k for k in s if k not in ("label", "class")) != set(feats):
            raise DataFormatError(f"{path}: samples[{i}] must have the features {feats}")
        try:
            X.append([float(s[f]) for f in feats])
        except (TypeError, ValueError):
            raise DataFormatError(f"{path}: samples[{i}] has a non-numeric feature") from None
        lab = s.get("label", s.get("class"))
        if lab is None and require_labels:
            raise DataFormatError(f"{path}: samples[{i}] has no label")
        y.append(None if lab is None else str(lab))
    labels = None if all(v is None for v in y) else np.array(y, dtype=object)
    return np.array(X), labels, feats, [str(units_map.get(f, "")) for f in feats]


# --------------------------------------------------------------------------
# train
# --------------------------------------------------------------------------


def add_train_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of ``palpate train``."""
    parser.add_argument("input", help="labelled estimates, CSV or JSON (see `palpate classify` docs)")
    parser.add_argument("--out", required=True, help="library JSON to write")
    parser.add_argument("--features", help="comma-separated subset of features (default all)")
    parser.add_argument("--source", default="", help="provenance: data source")
    parser.add_argument("--protocol", default="", help="provenance: acquisition protocol")
    parser.add_argument("--notes", default="", help="provenance: notes")
    return parser


def run_train(args: argparse.Namespace) -> int:
    """Run ``palpate train``; returns the exit code."""
    from classification.library import Provenance, TissueLibrary

    try:
        X, y, names, units = read_estimates(args.input, require_labels=True)
        if args.features:
            want = [f.strip() for f in args.features.split(",") if f.strip()]
            missing = [f for f in want if f not in names]
            if missing:
                raise ConfigError(f"features {missing} not in {args.input} (has {names})")
            idx = [names.index(f) for f in want]
            X, names, units = X[:, idx], want, [units[i] for i in idx]
        lib = TissueLibrary.from_samples(X, y, names, feature_units=units,
                                         provenance=Provenance(source=args.source or str(args.input),
                                                               protocol=args.protocol, notes=args.notes))
        lib.save(args.out)
    except (PalpateError, OSError) as exc:
        return _fail("train", exc)
    print(f"wrote {args.out}: {len(lib)} classes, features {list(lib.feature_names)}")
    for c in lib.classes:
        print(f"  {c.name}: n = {c.n_trials}, mean = {np.array2string(c.mean, precision=5)}")
    return 0


# --------------------------------------------------------------------------
# classify
# --------------------------------------------------------------------------


def add_classify_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of ``palpate classify``."""
    parser.add_argument("library", help="tissue library JSON")
    parser.add_argument("input", help="estimates (CSV/JSON) or `palpate identify --json` output")
    parser.add_argument("--kind", choices=("naive", "full"), default="naive",
                        help="naive Bayes (BC/SBC, default) or full covariance")
    parser.add_argument("--features", help="comma-separated library features to use (default all)")
    parser.add_argument("--unknown-threshold", type=float, default=None,
                        help="novelty p-value below which the answer is 'unknown' (e.g. 0.001)")
    parser.add_argument("--json", metavar="OUT", help="write the predictions as JSON")
    return parser


def run_classify(args: argparse.Namespace) -> int:
    """Run ``palpate classify``; returns the exit code."""
    from classification.library import TissueLibrary, unit_factor

    try:
        lib = TissueLibrary.load(args.library)
        feats = [f.strip() for f in args.features.split(",")] if args.features else list(lib.feature_names)
        lib = lib.subset(feats)
        X, y, names, units = read_estimates(args.input, require_labels=False)
        missing = [f for f in feats if f not in names]
        if missing:
            raise ConfigError(f"{args.input} lacks the library features {missing} (has {names})")
        cols = []
        for f, lu in zip(feats, lib.feature_units):
            j = names.index(f)
            cols.append(X[:, j] * (unit_factor(units[j], lu) if units[j] and lu else 1.0))
        Xf = np.column_stack(cols)
        clf = lib.to_classifier(args.kind, unknown_threshold=args.unknown_threshold)
        pred = clf.predict(Xf)
        proba = clf.predict_proba(Xf)
        pval = clf.novelty_pvalue(Xf)
    except (PalpateError, OSError) as exc:
        return _fail("classify", exc)
    classes = [str(c) for c in clf.classes_]
    out = []
    for i in range(Xf.shape[0]):
        row = {"prediction": str(pred[i]), "probabilities": dict(zip(classes, proba[i].tolist())),
               "novelty_p_value": float(pval[i])}
        if y is not None:
            row["label"] = None if y[i] is None else str(y[i])
        out.append(row)
        best = int(np.argmax(proba[i]))
        truth = f" (label {row['label']})" if y is not None else ""
        print(f"{i}: {row['prediction']}  P = {proba[i, best]:.3f}  novelty p = {pval[i]:.3g}{truth}")
    if y is not None and all(v is not None for v in y):
        acc = float(np.mean([str(a) == str(b) for a, b in zip(pred, y)]))
        print(f"accuracy: {100 * acc:.1f} % of {len(y)}")
    if args.json:
        try:
            Path(args.json).write_text(json.dumps({"library": str(args.library), "kind": args.kind,
                                                   "features": feats, "predictions": out}, indent=2) + "\n",
                                       encoding="utf-8")
        except OSError as exc:
            return _fail("classify", f"cannot write {args.json}: {exc.strerror or exc}")
    return 0


# --------------------------------------------------------------------------
# phantoms
# --------------------------------------------------------------------------


def add_phantoms_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of ``palpate phantoms``."""
    parser.add_argument("--out", default="phantom_results", help="output folder (default phantom_results)")
    parser.add_argument("--window", metavar="LO,HI", default="0,10",
                        help="compression window after contact, mm (default 0,10)")
    parser.add_argument("--folds", default="loo",
                        help="loo (default), specimen, or an integer K for stratified K-fold")
    parser.add_argument("--seed", type=int, default=0, help="K-fold shuffle seed (default 0)")
    parser.add_argument("--x0", default="0", help="contact point: mm (default 0, the machine origin), fit, detect")
    parser.add_argument("--materials", help="comma-separated subset of recipes (default all 19)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    return parser


def run_phantoms(args: argparse.Namespace) -> int:
    """Run ``palpate phantoms``; returns the exit code."""
    from teleop.experiments import phantoms
    try:
        lo, hi = _pair_mm(args.window, "--window")
        folds = args.folds if args.folds in ("loo", "specimen") else int(args.folds) if args.folds.isdigit() else None
        if folds is None:
            raise ConfigError(f"--folds must be loo, specimen or an integer, got {args.folds!r}")
        x0 = _x0_arg(args.x0)
        if x0 is None:
            raise ConfigError("--x0 auto is not meaningful here: give mm, fit or detect")
        mats = [m.strip() for m in args.materials.split(",")] if args.materials else None
        rep = phantoms.phantom_study(args.out, window=(lo * 1e-3, hi * 1e-3), folds=folds, seed=args.seed,
                                    x0=x0, materials=mats, plots=not args.no_plots)
    except (PalpateError, OSError) as exc:
        return _fail("phantoms", exc)
    print(f"{rep['n_curves']} curves, {rep['n_classes']} materials, window {lo:g}-{hi:g} mm, {rep['folds']}")
    spec = rep["classification_specimen_out"]
    for name, r in rep["classification"].items():
        extra = f"   (specimen-out {100 * spec[name]['accuracy']:.1f} %)" if spec else ""
        print(f"  {name:<16} {100 * r['accuracy']:5.1f} %{extra}")
    print(f"results in {args.out}/ (summary.md, results.json, figures)")
    return 0
