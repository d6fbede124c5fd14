"""Figures for identification/classification results (matplotlib, no GUI).

Every function takes data and an output path, writes a PNG (or whatever the
suffix says) and returns the path.  Figures are built with
:class:`matplotlib.figure.Figure` and the Agg canvas directly, so nothing
here touches the global pyplot state or needs a display.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

__all__ = ["plot_confusion_matrix", "plot_parameter_distributions", "plot_parameter_scatter", "plot_reliability_diagram"]


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    return path


def _colors(n: int):
    from matplotlib import colormaps

    cmap = colormaps["tab20" if n > 10 else "tab10"]
    return [cmap(i % cmap.N) for i in range(n)]


def plot_confusion_matrix(cm, labels: Sequence[str], path, *, title: str | None = None,
                          normalize: bool = True) -> Path:
    """Heatmap of a confusion matrix.

    Parameters
    ----------
    cm : array_like, shape (k, k)
        Counts; rows = true class, columns = predicted class.
    labels : sequence of str, length k
    path : str or Path
    title : str, optional
    normalize : bool
        Colour by row fraction (per-class rate) instead of counts; cells
        still show counts.

    Returns
    -------
    Path
    """
    cm = np.asarray(cm, float)
    k = cm.shape[0]
    if cm.shape != (k, k) or len(labels) != k:
        raise ValueError(f"confusion matrix shape {cm.shape} does not match {len(labels)} labels")
    rows = cm.sum(axis=1, keepdims=True)
    shown = np.divide(cm, rows, out=np.zeros_like(cm), where=rows > 0) if normalize else cm
    size = max(4.0, 0.42 * k + 2.0)
    fig = _figure(size + 1.0, size)
    ax = fig.add_subplot(1, 1, 1)
    im = ax.imshow(shown, cmap="Blues", vmin=0, vmax=1 if normalize else None)
    ax.set_xticks(range(k), labels, rotation=90, fontsize=7 if k > 8 else 9)
    ax.set_yticks(range(k), labels, fontsize=7 if k > 8 else 9)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    for i in range(k):
        for j in range(k):
            if cm[i, j]:
                ax.text(j, i, f"{int(cm[i, j])}", ha="center", va="center", fontsize=6 if k > 8 else 9,
                        color="white" if shown[i, j] > 0.6 * (shown.max() or 1) else "black")
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="row fraction" if normalize else "count")
    if title:
        ax.set_title(title)
    return _save(fig, path)


def plot_parameter_distributions(values, labels, path, *, feature_name: str, unit: str = "",
                                 stats: Mapping[str, tuple[float, float]] | None = None,
                                 bins: int = 12, log: bool = False) -> Path:
    """Per-class histograms of one parameter with fitted Gaussian pdfs (paper's Figs 4–5).

    Parameters
    ----------
    values : array_like, shape (n,)
        Parameter estimates.
    labels : array_like, shape (n,)
        Class of each estimate.
    path : str or Path
    feature_name, unit : str
        Axis label.
    stats : mapping class -> (mean, std), optional
        Gaussians to draw (default: the sample mean and std, ddof = 1).
    bins : int
        Histogram bins per class.
    log : bool
        Logarithmic x axis (for parameters spanning decades; values must be > 0).

    Returns
    -------
    Path
    """
    values = np.asarray(values, float)
    labels = np.asarray(labels)
    classes = [c for c in dict.fromkeys(sorted(labels.tolist()))]
    fig = _figure(9.0, 4.5)
    ax = fig.add_subplot(1, 1, 1)
    log = log and bool(np.all(values > 0))
    if log:
        grid = np.geomspace(values.min() / 1.2, values.max() * 1.2, 2000)
    else:
        grid = np.linspace(values.min() - 0.1 * np.ptp(values), values.max() + 0.1 * np.ptp(values), 2000)
    peak = 0.0
    for c, col in zip(classes, _colors(len(classes))):
        v = values[labels == c]
        mu, sd = stats[c] if stats and c in stats else (v.mean(), v.std(ddof=1) if v.size > 1 else 0.0)
        ax.hist(v, bins=bins, density=True, alpha=0.35, color=col)
        if sd > 0:
            pdf = np.exp(-0.5 * ((grid - mu) / sd) ** 2) / (np.sqrt(2 * np.pi) * sd)  # eq 19
            peak = max(peak, float(pdf.max()))
            ax.plot(grid, pdf, color=col, label=str(c), lw=1.3)
    if log:
        ax.set_xscale("log")
    if peak > 0:
        ax.set_ylim(0, 1.4 * peak)  # histograms of few trials spike far above their pdfs
    ax.set_xlabel(f"{feature_name} ({unit})" if unit else feature_name)
    ax.set_ylabel("probability density")
    ax.legend(fontsize=7, ncol=2 if len(classes) > 8 else 1, loc="upper right")
    return _save(fig, path)


def plot_parameter_scatter(X, labels, path, *, feature_names: Sequence[str] = ("k_l", "k_nl"),
                           units: Sequence[str] | None = None, ellipses: bool = True,
                           log: bool = True) -> Path:
    """Scatter of two parameters per class with 2σ covariance ellipses.

    Parameters
    ----------
    X : array_like, shape (n, 2)
    labels : array_like, shape (n,)
    path : str or Path
    feature_names : pair of str
    units : pair of str, optional
    ellipses : bool
        Draw each class's 2σ ellipse (sample covariance).
    log : bool
        Logarithmic axes (stiffnesses span a decade or more).

    Returns
    -------
    Path
    """
    X = np.asarray(X, float)
    labels = np.asarray(labels)
    if X.ndim != 2 or X.shape[1] != 2:
        raise ValueError(f"X must have shape (n, 2), got {X.shape}")
    classes = sorted(set(labels.tolist()))
    fig = _figure(8.0, 6.0)
    ax = fig.add_subplot(1, 1, 1)
    th = np.linspace(0, 2 * np.pi, 100)
    for c, col in zip(classes, _colors(len(classes))):
        P = X[labels == c]
        ax.scatter(P[:, 0], P[:, 1], s=12, color=col, label=str(c))
        if ellipses and P.shape[0] > 2:
            w, V = np.linalg.eigh(np.cov(P, rowvar=False))
            pts = P.mean(0)[:, None] + V @ (2 * np.sqrt(np.clip(w, 0, None))[:, None] * np.array([np.cos(th), np.sin(th)]))
            ax.plot(pts[0], pts[1], color=col, lw=0.8)
    u = list(units) if units is not None else ["", ""]
    ax.set_xlabel(f"{feature_names[0]} ({u[0]})" if u[0] else feature_names[0])
    ax.set_ylabel(f"{feature_names[1]} ({u[1]})" if u[1] else feature_names[1])
    if log and np.all(X > 0):
        ax.set_xscale("log")
        ax.set_yscale("log")
    ax.legend(fontsize=7, ncol=2 if len(classes) > 8 else 1)
    return _save(fig, path)


def plot_reliability_diagram(curves: Mapping[str, object], path, *, title: str | None = None) -> Path:
    """Reliability diagram: accuracy against top-class confidence, one line per curve.

    Parameters
    ----------
    curves : mapping label -> CalibrationCurve
        :func:`classification.bayes.calibration_curve` results (e.g. before
        and after calibration); the label gets the curve's ECE appended.
    path : str or Path
    title : str, optional

    Returns
    -------
    Path

    Notes
    -----
    The upper panel plots each non-empty bin's accuracy at its mean
    confidence (marker area ∝ count) against the diagonal of perfect
    calibration; the lower one the fraction of samples per bin.
    """
    if not curves:
        raise ValueError("no calibration curves to plot")
    fig = _figure(6.0, 6.4)
    gs = fig.add_gridspec(2, 1, height_ratios=(3, 1), hspace=0.08)
    ax = fig.add_subplot(gs[0])
    axh = fig.add_subplot(gs[1], sharex=ax)
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="perfect calibration")
    cols = _colors(len(curves))
    n_curves = len(curves)
    for i, ((label, c), col) in enumerate(zip(curves.items(), cols)):
        used = np.asarray(c.count) > 0
        n = max(int(np.sum(c.count)), 1)
        conf, acc = np.asarray(c.confidence)[used], np.asarray(c.accuracy)[used]
        ax.plot(conf, acc, "-", color=col, lw=1.2, label=f"{label} (ECE {c.ece:.3f})")
        ax.scatter(conf, acc, s=12 + 400 * np.asarray(c.count)[used] / n, color=col, alpha=0.7, zorder=3)
        edges = np.asarray(c.edges)
        width = np.diff(edges) / (n_curves + 0.5)
        axh.bar(edges[:-1] + (i + 0.25) * width, np.asarray(c.count) / n, width=width, align="edge", color=col)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_ylabel("accuracy of the top class")
    ax.legend(fontsize=8, loc="upper left")
    ax.tick_params(labelbottom=False)
    axh.set_xlabel("top-class probability (confidence)")
    axh.set_ylabel("fraction")
    if title:
        ax.set_title(title)
    return _save(fig, path)
