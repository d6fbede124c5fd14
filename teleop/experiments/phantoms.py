"""Recordings and the phantom identification/classification check.

Data
----
190 uniaxial compression curves of 19 Ecoflex recipes (10 tests each: two
specimens A and B, five tests each), from A. B. Dawood, Z. Zhang, D. Osman,
C. Suulker, A. Abdulali, M. Angelmahr, K. Althoefer, *Hyperelastic
Characterisation of Silicone Tissue Phantoms: A Parametric Database with
Model Selection and Inverse Design Framework* (2026),
https://github.com/abubakardawood/tissue-phantom-material-database,
licensed CC BY 4.0.  They ship in the ``device`` package under
``data/phantoms`` (see CREDIT.md there) and are read by
:mod:`device.tissue.measured` (:func:`~device.tissue.measured.load_compression_curve`,
:class:`~device.tissue.measured.CompressionCurve`).  Cylinders Ø50 × 30 mm
compressed by 20 mm at a constant 10 mm/min (Instron 5900), sampled at 10 Hz.

File formats read by :func:`load_recording`
-------------------------------------------
Phantom files (``.csv`` or ``.csv.gz``) as distributed: a name line,
metadata lines ``Key: value;``, then the header
``Time (s),Compression (mm),Load (N),Engineering Strain [-],...`` and numeric
rows.  They are converted by :func:`curve_to_xvf` (compression as position,
load tared by its first sample, gradient velocity).

palpate recordings (the simple format): UTF-8 CSV, optionally gzip-compressed,

.. code-block:: text

    # palpate recording
    # source: omni-bench, phantom EF30_0T
    t,x,v,f
    0.000,0.01000,0.0000,0.000
    0.002,0.01001,0.0005,0.012

Lines starting with ``#`` before the header are comments (``# key: value``
lines become metadata).  The header names the columns; ``t`` (s), ``x`` (m,
along the surface normal, into the tissue) and ``f`` (N, pressing positive)
are required, ``v`` (m/s) is optional (computed as ``np.gradient(x, t)`` when
absent); order is free and other columns are ignored.  All values SI.

The check (:func:`phantom_study`)
--------------------------------
Each curve is identified on a compression window after contact (default
0–10 mm, i.e. up to 33 % strain, which the project's cylinder-to-probe
mapping of docs/tissue.md turns into 0–2.1 mm of indentation under a Ø4 mm
probe: a palpation depth), with the compression origin as contact point (the
machine zeroes the crosshead at contact; the load rises from the first
sample) and the load tared by its first sample (some tests start at up to
−0.24 N).  Because the compression speed is constant, ``v`` is constant:
``b v`` is then just an intercept, confounded with any contact-point or load
offset, so a damping coefficient cannot be identified from these data.  The
classifier features are therefore the elastic-only ``k_l`` (``f = k_l δ``)
and ``k_nl`` (``f = k_nl δ³``); the viscous models are fitted too and their
"b" reported only to show it.  Cross-validated accuracies and confusion
matrices of BC(k_l), BC(k_nl), SBC(k_l, k_nl) and the full-covariance
classifier over the 19 classes, the closest material pairs and a Markdown
summary go to ``out_dir``.
"""

from __future__ import annotations

import io
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

from classification.bayes import FullCovarianceGaussianClassifier, GaussianBayesClassifier, stratified_folds
from classification.library import Provenance, TissueLibrary, software_version
from device.errors import ConfigError, DataFormatError, IdentificationError
from device.textfiles import text_lines
from device.tissue.measured import (
    CompressionCurve,
    describe_recipe,
    list_phantom_materials,
    load_compression_curve,
    load_phantom,
    phantom_dir,
)
from estimation.identification import identify

__all__ = [
    "CREDIT",
    "DEFAULT_WINDOW",
    "CompressionCurve",
    "Recording",
    "bhattacharyya_distance",
    "cross_validated_predictions",
    "curve_to_xvf",
    "iter_phantom_curves",
    "load_compression_curve",
    "load_recording",
    "phantom_dir",
    "phantom_study",
    "specimen_of",
    "stratified_folds",
    "elastic_features",
    "elastic_fits",
]

#: Default compression window of :func:`phantom_study`, m (module docstring).
DEFAULT_WINDOW = (0.0, 10e-3)
#: Attribution required by the data's CC BY 4.0 licence.
CREDIT = ("Phantom data: A. B. Dawood, Z. Zhang, D. Osman, C. Suulker, A. Abdulali, M. Angelmahr,"
          " K. Althoefer, Hyperelastic Characterisation of Silicone Tissue Phantoms (2026),"
          " https://github.com/abubakardawood/tissue-phantom-material-database, CC BY 4.0.")

_NAME_RE = re.compile(r"^(EF\d+_[\d_]+T)_([A-Za-z])(\d+)$")


def specimen_of(curve: CompressionCurve) -> str:
    """Specimen letter of a phantom test (``"A"``/``"B"``; ``""`` if the name does not say)."""
    m = _NAME_RE.match(curve.name)
    return m.group(2) if m else ""


def curve_to_xvf(curve: CompressionCurve, tare: bool = True):
    """A compression curve in the identification convention.

    Parameters
    ----------
    curve : CompressionCurve
    tare : bool
        Subtract the first load sample (the reading at zero compression).

    Returns
    -------
    t, x, v, f : ndarray, shape (N,)
        s; m (compression = indentation, origin at contact); m/s
        (``np.gradient``); N.
    """
    f = curve.load - curve.load[0] if tare else curve.load.copy()
    return curve.t, curve.compression, np.gradient(curve.compression, curve.t), f


def iter_phantom_curves(materials: Sequence[str] | None = None) -> Iterator[CompressionCurve]:
    """Yield the packaged phantom curves, sorted by recipe then test.

    Parameters
    ----------
    materials : sequence of str, optional
        Recipe codes to keep (default all 19).
    """
    known = list_phantom_materials()
    if materials is not None:
        unknown = sorted(set(materials) - set(known))
        if unknown:
            raise ConfigError(f"unknown phantom material(s) {unknown}; available: {', '.join(known)}")
        known = [m for m in known if m in set(materials)]
    for m in known:
        yield from load_phantom(m)


# --------------------------------------------------------------------------
# palpate recordings
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Recording:
    """A position/velocity/force record in SI (see module docstring).

    Attributes
    ----------
    t, x, v, f : ndarray, shape (N,)
        s, m, m/s, N.
    name : str
    metadata : dict of str
    """

    t: np.ndarray
    x: np.ndarray
    v: np.ndarray
    f: np.ndarray
    name: str
    metadata: dict[str, str] = field(default_factory=dict)


def _text(path: Path) -> str:
    """The file's text (gzip-compressed or not), read in bounded lines (device.textfiles)."""
    return "\n".join(line for _, line in text_lines(path, what="t,x,v,f or phantom compression CSV"))


def _parse_rows(name: str, lines: list[str], start: int, header: list[str]) -> np.ndarray:
    """Numeric rows after the header; errors name the 1-based file line."""
    body = [(i + 1, ln) for i, ln in enumerate(lines[start:], start) if ln.strip()]
    if not body:
        raise DataFormatError(f"{name}: no data rows after the header (line {start})")
    ncol = len(header)
    try:  # fast path
        arr = np.loadtxt(io.StringIO("\n".join(ln for _, ln in body)), delimiter=",", ndmin=2)
        if arr.shape[1] == ncol and np.all(np.isfinite(arr)):
            return arr
    except ValueError:
        pass
    rows = []
    for lineno, ln in body:  # slow path: find the offending line
        fields = ln.split(",")
        if len(fields) != ncol:
            raise DataFormatError(f"{name}:{lineno}: expected {ncol} fields, got {len(fields)}")
        row = []
        for j, s in enumerate(fields):
            try:
                val = float(s)
            except ValueError:
                raise DataFormatError(
                    f"{name}:{lineno}: column {j + 1} ({header[j]!r}) is not a number: {s.strip()!r}") from None
            if not math.isfinite(val):
                raise DataFormatError(f"{name}:{lineno}: column {j + 1} ({header[j]!r}) is not finite")
            row.append(val)
        rows.append(row)
    return np.array(rows)


def _stem(path: Path) -> str:
    return path.name.split(".")[0]


def load_recording(path) -> Recording:
    """Read a phantom compression file or a palpate t,x,v,f recording, SI.

    The format is recognised by its header: a line starting with ``Time``
    followed by ``Compression`` and ``Load`` columns is a phantom file
    (read by :func:`device.tissue.measured.load_compression_curve` and
    converted by :func:`curve_to_xvf`); anything else must be the simple
    format of the module docstring.

    Raises
    ------
    DataFormatError
        Unreadable or malformed file (names file and line).
    """
    path = Path(path)
    text = _text(path)
    lines = text.splitlines()
    for ln in lines[:50]:  # phantom files have a few metadata lines before their header
        low = ln.strip().lower()
        if low.startswith("time") and "compression" in low and "load" in low:
            c = load_compression_curve(path)
            t, x, v, f = curve_to_xvf(c, tare=True)
            return Recording(t, x, v, f, c.name, dict(c.metadata, material=c.material, format="phantom",
                                                      tared="first load sample"))
    meta: dict[str, str] = {}
    h = None
    for i, ln in enumerate(lines):
        s = ln.strip()
        if not s:
            continue
        if s.startswith("#"):
            body = s.lstrip("#").strip()
            if ":" in body:
                k, val = body.split(":", 1)
                meta[k.strip()] = val.strip()
            continue
        h = i
        break
    if h is None:
        raise DataFormatError(f"{path}: no header line (expected columns t,x,f[,v], or a phantom file)")
    header = [c.strip().lower() for c in lines[h].split(",")]
    missing = [c for c in ("t", "x", "f") if c not in header]
    if missing:
        raise DataFormatError(
            f"{path}:{h + 1}: header {lines[h].strip()!r} lacks column(s) {missing};"
            " a palpate recording needs t,x,f (SI) and optionally v")
    if len(set(header)) != len(header):
        raise DataFormatError(f"{path}:{h + 1}: duplicate column names in the header")
    data = _parse_rows(str(path), lines, h + 1, header)
    if data.shape[0] < 2:
        raise DataFormatError(f"{path}: fewer than 2 data rows")
    col = {c: data[:, j] for j, c in enumerate(header)}
    bad = np.flatnonzero(np.diff(col["t"]) < 0)
    if bad.size:
        raise DataFormatError(f"{path}:{h + 3 + bad[0]}: time decreases")
    if "v" in col:
        v = col["v"]
    else:
        if np.any(np.diff(col["t"]) <= 0):
            raise DataFormatError(f"{path}: repeated time stamps; cannot differentiate x without a v column")
        v = np.gradient(col["x"], col["t"])
    meta.setdefault("format", "palpate")
    return Recording(col["t"], col["x"], v, col["f"], _stem(path), meta)


# --------------------------------------------------------------------------
# cross-validation helpers
# --------------------------------------------------------------------------


def elastic_fits(curve: CompressionCurve, window: tuple[float, float] = DEFAULT_WINDOW, x0: float = 0.0):
    """The linear- and cubic-elastic fits (k_l; k_nl) of one curve over ``window`` (s): two IdentificationResults.

    Raises IdentificationError naming the curve.
    """
    t, x, v, f = curve_to_xvf(curve, tare=True)
    kw = {"x0": x0, "t": t, "window": (float(window[0]), float(window[1]))}
    try:
        return identify(x, v, f, "linear-elastic", **kw), identify(x, v, f, "cubic-elastic", **kw)
    except IdentificationError as exc:
        raise IdentificationError(f"{curve.name}: {exc}") from None


def elastic_features(curves: Iterable[CompressionCurve] | None = None, window: tuple[float, float] = DEFAULT_WINDOW):
    """(k_l, k_nl) of each curve (all 190 shipped ones by default): X (n, 2), materials (n,), specimens (n,)."""
    X, y, spec = [], [], []
    for c in iter_phantom_curves() if curves is None else curves:
        lin, cub = elastic_fits(c, window)
        X.append([lin.theta[0], cub.theta[0]])
        y.append(c.material)
        spec.append(specimen_of(c))
    return np.array(X), np.array(y), np.array(spec)


def cross_validated_predictions(make: Callable[[], Any], X: np.ndarray, y: np.ndarray,
                                fold_of: np.ndarray) -> np.ndarray:
    """Out-of-fold predictions: for each fold, fit ``make()`` on the others.

    Parameters
    ----------
    make : callable
        Returns a fresh unfitted classifier.
    X : ndarray, shape (n, d)
    y : ndarray, shape (n,)
    fold_of : ndarray of int, shape (n,)
        Fold of each sample (``arange(n)`` = leave-one-out).
    """
    pred = np.empty(y.size, dtype=object)
    for k in np.unique(fold_of):
        te = fold_of == k
        clf = make().fit(X[~te], y[~te])
        pred[te] = clf.predict(X[te])
    return pred


def _confusion(y, pred, classes) -> np.ndarray:
    index = {c: i for i, c in enumerate(classes)}
    cm = np.zeros((len(classes), len(classes)), int)
    for a, b in zip(y.tolist(), pred.tolist()):
        cm[index[a], index[b]] += 1
    return cm


def bhattacharyya_distance(m1, S1, m2, S2) -> float:
    """Bhattacharyya distance between two Gaussians N(m1, S1), N(m2, S2).

    ``D_B = ⅛ Δᵀ S⁻¹ Δ + ½ ln(det S / √(det S1 det S2))`` with ``S = (S1 + S2)/2``;
    the Bayes error of the pair (equal priors) is at most ``½ exp(−D_B)``.
    """
    m1, m2 = np.atleast_1d(m1).astype(float), np.atleast_1d(m2).astype(float)
    S1, S2 = np.atleast_2d(S1).astype(float), np.atleast_2d(S2).astype(float)
    s = np.sqrt(np.maximum(np.diag(S1), np.diag(S2)))  # standardise for conditioning
    D = np.outer(s, s)
    A, B = S1 / D, S2 / D
    S = 0.5 * (A + B)
    d = (m1 - m2) / s
    _, ld = np.linalg.slogdet(S)
    _, l1 = np.linalg.slogdet(A)
    _, l2 = np.linalg.slogdet(B)
    return float(d @ np.linalg.solve(S, d) / 8.0 + 0.5 * (ld - 0.5 * (l1 + l2)))


# --------------------------------------------------------------------------
# the check
# --------------------------------------------------------------------------

_CLASSIFIERS: dict[str, tuple[tuple[int, ...], Callable[[], Any]]] = {
    "BC(k_l)": ((0,), GaussianBayesClassifier),
    "BC(k_nl)": ((1,), GaussianBayesClassifier),
    "SBC(k_l,k_nl)": ((0, 1), GaussianBayesClassifier),
    "Full(k_l,k_nl)": ((0, 1), FullCovarianceGaussianClassifier),
}


def _fold_assignment(folds, y, curves, seed):
    if folds is None or folds == "loo":
        return np.arange(y.size), "leave-one-out"
    if folds == "specimen":
        spec = np.array([specimen_of(c) for c in curves])
        if np.any(spec == ""):
            raise ConfigError("folds='specimen' needs specimen letters in the curve names")
        return np.unique(spec, return_inverse=True)[1], "leave-one-specimen-out (train on A, test on B and vice versa)"
    try:
        k = int(folds)
    except (TypeError, ValueError):
        raise ConfigError(f"folds must be 'loo', 'specimen' or an integer >= 2, got {folds!r}") from None
    counts = np.unique(y, return_counts=True)[1]
    if k > counts.min():
        raise ConfigError(f"{k} folds but the smallest class has {counts.min()} curves")
    return stratified_folds(y, k, seed), f"stratified {k}-fold (seed {seed})"


def _evaluate(X, y, classes, fold_of):
    out = {}
    for name, (cols, make) in _CLASSIFIERS.items():
        pred = cross_validated_predictions(make, X[:, list(cols)], y, fold_of)
        cm = _confusion(y, pred, classes)
        per_class = np.diag(cm) / cm.sum(axis=1)
        out[name] = {"accuracy": float(np.trace(cm) / cm.sum()),
                     "per_class": dict(zip(classes, per_class.tolist())),
                     "confusion": cm.tolist()}
    return out


def phantom_study(out_dir, *, window: tuple[float, float] = DEFAULT_WINDOW, folds: str | int | None = "loo",
                 seed: int = 0, x0: float | str = 0.0, materials: Sequence[str] | None = None,
                 curves: Sequence[CompressionCurve] | None = None, plots: bool = True) -> dict[str, Any]:
    """Identify every phantom curve, cross-validate the classifiers, write a report.

    Parameters
    ----------
    out_dir : str or Path
        Output folder (created): ``results.json``, ``summary.md``,
        ``phantom_library.json``, ``confusion_*.png``, ``features.png``,
        ``k_l_distributions.png``, ``k_nl_distributions.png``.
    window : (float, float)
        Compression window (δ_min, δ_max) after contact, m (default 0–10 mm).
    folds : "loo", "specimen" or int
        Leave-one-out (default), leave-one-specimen-out, or stratified k-fold.
    seed : int
        Seed of the k-fold shuffle.
    x0 : float or "fit"/"detect"
        Contact rule passed to :func:`~estimation.identification.identify`
        (default 0.0: the machine's compression origin).
    materials : sequence of str, optional
        Subset of recipes (default all 19).
    curves : sequence of CompressionCurve, optional
        Use these instead of the packaged data.
    plots : bool
        Write the PNG figures.

    Returns
    -------
    dict
        The content of ``results.json``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    curves = list(curves) if curves is not None else list(iter_phantom_curves(materials))
    if not curves:
        raise ConfigError("no phantom curves to analyse")
    lo, hi = float(window[0]), float(window[1])
    rows, feats, labels = [], [], []
    for c in curves:
        t, x, v, f = curve_to_xvf(c, tare=True)
        kw = dict(x0=x0, t=t, window=(lo, hi))
        lin, cub = elastic_fits(c, (lo, hi), x0)
        visc = {}
        for model in ("linear", "cubic"):
            try:
                r = identify(x, v, f, model, **kw)
                visc[model] = {"parameter_names": list(r.parameter_names), "theta": r.theta.tolist(),
                               "stderr": r.stderr.tolist(), "r2": r.r2, "warnings": list(r.warnings)}
            except IdentificationError as exc:
                visc[model] = {"error": str(exc)}
        feats.append([lin.theta[0], cub.theta[0]])
        labels.append(c.material)
        rows.append({"name": c.name, "material": c.material, "specimen": specimen_of(c),
                     "k_l": float(lin.theta[0]), "k_l_stderr": float(lin.stderr[0]), "r2_linear": lin.r2,
                     "k_nl": float(cub.theta[0]), "k_nl_stderr": float(cub.stderr[0]), "r2_cubic": cub.r2,
                     "x0": lin.x0, "n_samples": lin.n_samples, "viscous_fits": visc})
    X = np.array(feats)
    y = np.array(labels, dtype=object)
    classes = sorted(set(labels))
    if len(classes) < 2:
        raise ConfigError("need curves of at least 2 materials")
    fold_of, fold_desc = _fold_assignment(folds, y, curves, seed)
    results = _evaluate(X, y, classes, fold_of)
    specimen = None
    letters = {specimen_of(c) for c in curves}
    if folds != "specimen" and "" not in letters and len(letters) > 1:
        specimen = _evaluate(X, y, classes, _fold_assignment("specimen", y, curves, seed)[0])

    # per-class statistics, closest pairs, correlation ------------------------------
    lib = TissueLibrary.from_samples(
        X, y.astype(str), ("k_l", "k_nl"), feature_units=("N/m", "N/m^3"),
        provenance=Provenance(
            source="Dawood et al. 2026 silicone phantom database (CC BY 4.0), 190 compression tests",
            protocol=(f"uniaxial compression 10 mm/min; elastic-only LS on compression window "
                      f"{lo * 1e3:g}-{hi * 1e3:g} mm, x0={x0!r}, load tared by its first sample"),
            notes="cylinder compression, not probe indentation: absolute values differ from palpation"))
    lib.save(out / "phantom_library.json")
    stats_rows = []
    for cl in lib.classes:
        r = float(cl.covariance[0, 1] / (cl.std[0] * cl.std[1]))
        stats_rows.append({"material": cl.name, "description": describe_recipe(cl.name),
                           "n": cl.n_trials, "k_l_mean_N_per_mm": cl.mean[0] * 1e-3,
                           "k_l_std_N_per_mm": cl.std[0] * 1e-3, "k_nl_mean_N_per_mm3": cl.mean[1] * 1e-9,
                           "k_nl_std_N_per_mm3": cl.std[1] * 1e-9, "corr_k_l_k_nl": r})
    pairs = []
    for i in range(len(lib.classes)):
        for j in range(i + 1, len(lib.classes)):
            a, b = lib.classes[i], lib.classes[j]
            ia, ib = classes.index(a.name), classes.index(b.name)
            confused = {k: results[k]["confusion"][ia][ib] + results[k]["confusion"][ib][ia] for k in results}
            pairs.append({"pair": [a.name, b.name],
                          "bhattacharyya_full": bhattacharyya_distance(a.mean, a.covariance, b.mean, b.covariance),
                          "bhattacharyya_k_l": bhattacharyya_distance(a.mean[:1], a.covariance[:1, :1],
                                                                      b.mean[:1], b.covariance[:1, :1]),
                          "confusions": confused})
    pairs_k_l = sorted(pairs, key=lambda p: p["bhattacharyya_k_l"])[:8]
    pairs.sort(key=lambda p: p["bhattacharyya_full"])
    report = {
        "credit": CREDIT,
        "software_version": software_version(),
        "n_curves": len(curves), "n_classes": len(classes), "classes": classes,
        "window_m": [lo, hi], "x0": x0, "folds": fold_desc, "seed": seed,
        "features": {"k_l": "N/m (f = k_l δ)", "k_nl": "N/m^3 (f = k_nl δ^3)"},
        "damping_note": ("v is constant (10 mm/min), so b·v is an intercept confounded with contact-point and "
                         "load offsets: b is not identifiable as damping; elastic-only models are classified"),
        "classification": results,
        "classification_specimen_out": specimen,
        "mean_within_class_corr_k_l_k_nl": float(np.mean([r["corr_k_l_k_nl"] for r in stats_rows])),
        "class_statistics": stats_rows,
        "closest_pairs": pairs[:8],
        "closest_pairs_k_l": pairs_k_l,
        "curves": rows,
    }
    (out / "results.json").write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    if plots:
        _write_plots(out, X, y, classes, results)
    (out / "summary.md").write_text(_summary(report), encoding="utf-8")
    return report


def _write_plots(out: Path, X, y, classes, results):
    from classification.plots import plot_confusion_matrix, plot_parameter_distributions, plot_parameter_scatter

    for name, res in results.items():
        slug = re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_")
        plot_confusion_matrix(np.array(res["confusion"]), classes, out / f"confusion_{slug}.png",
                              title=f"{name}: accuracy {100 * res['accuracy']:.1f} %")
    mm = X * np.array([1e-3, 1e-9])
    plot_parameter_scatter(mm, y, out / "features.png", feature_names=("k_l", "k_nl"),
                           units=("N/mm", "N/mm³"))
    plot_parameter_distributions(mm[:, 0], y, out / "k_l_distributions.png", feature_name="k_l", unit="N/mm",
                                 log=True)
    plot_parameter_distributions(mm[:, 1], y, out / "k_nl_distributions.png", feature_name="k_nl",
                                 unit="N/mm³", log=True)


def _summary(rep: Mapping[str, Any]) -> str:
    lo, hi = rep["window_m"]
    res = rep["classification"]
    spec = rep["classification_specimen_out"]
    lines = [
        "# Phantom identification and classification check", "",
        f"{rep['n_curves']} compression curves, {rep['n_classes']} materials; compression window "
        f"{lo * 1e3:g}–{hi * 1e3:g} mm, x0 = {rep['x0']!r}; cross-validation: {rep['folds']}.", "",
        "| classifier | accuracy | worst class |" + (" specimen-out accuracy |" if spec else ""),
        "|---|---|---|" + ("---|" if spec else ""),
    ]
    for name, r in res.items():
        worst = min(r["per_class"].items(), key=lambda kv: kv[1])
        row = f"| {name} | {100 * r['accuracy']:.1f} % | {worst[0]} ({100 * worst[1]:.0f} %) |"
        if spec:
            row += f" {100 * spec[name]['accuracy']:.1f} % |"
        lines.append(row)
    lines += ["", f"Mean within-class correlation of k_l and k_nl: {rep['mean_within_class_corr_k_l_k_nl']:.3f}.",
              "", "Closest material pairs by the Bhattacharyya distance D_B of their class Gaussians "
              "(Bayes error of the pair <= exp(-D_B)/2); confusions = misclassifications between the "
              "pair, both directions:", ""]
    for title, key in (("(k_l, k_nl) jointly", "closest_pairs"), ("k_l alone", "closest_pairs_k_l")):
        lines += [f"By {title}:", "",
                  "| pair | D_B (k_l, k_nl) | D_B (k_l) | BC(k_l) | SBC | Full |", "|---|---|---|---|---|---|"]
        for p in rep[key][:5]:
            c = p["confusions"]
            lines.append(f"| {p['pair'][0]} – {p['pair'][1]} | {p['bhattacharyya_full']:.2f} | "
                         f"{p['bhattacharyya_k_l']:.2f} | {c.get('BC(k_l)', 0)} | {c.get('SBC(k_l,k_nl)', 0)} | "
                         f"{c.get('Full(k_l,k_nl)', 0)} |")
        lines.append("")
    lines += ["", "| material | k_l (N/mm) | k_nl (N/mm³) | corr |", "|---|---|---|---|"]
    for s in rep["class_statistics"]:
        lines.append(f"| {s['material']} | {s['k_l_mean_N_per_mm']:.4f} ± {s['k_l_std_N_per_mm']:.4f} | "
                     f"{s['k_nl_mean_N_per_mm3']:.5f} ± {s['k_nl_std_N_per_mm3']:.5f} | {s['corr_k_l_k_nl']:.3f} |")
    lines += ["", f"Note: {rep['damping_note']}.", "", rep["credit"], ""]
    return "\n".join(lines)
