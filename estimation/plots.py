"""Figures of forces and estimation errors (matplotlib, Agg backend: no display needed).

Shared by ``compare-observers``, ``experiment`` and ``plot``: a force-trace
figure like the paper's Fig. 2 (desired, true and estimated normal force,
with the tracking and estimation errors below), an indentation figure like
its Fig. 3, and summary bar charts.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path) -> Path:
    """Lay out, write the PNG (110 dpi) and free the figure; returns the path."""
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def force_figure(t, f_true=None, estimates: dict | None = None, f_desired=None, path=None, title: str = "",
                 true_label="true (simulator)", reflected: dict | None = None, width: float = 8.0):
    """Normal force vs time (top) and errors (bottom); returns the path written.

    Parameters
    ----------
    t : (N,) s
    f_true : (N,) N or None          true normal force (simulation) or a sensor's
    estimates : {label: (N,) N}      estimated normal forces
    f_desired : (N,) N or None       NaN where no force is commanded
    reflected : {label: (N,) N}      forces reflected to an operator, as the normal force they stand for
    """
    plt = _plt()
    estimates = estimates or {}
    reflected = reflected or {}
    fig, (ax, ax_e) = plt.subplots(2, 1, figsize=(width, 6), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    if f_desired is not None:
        ax.plot(t, f_desired, "k--", lw=1.2, label="desired $F_d$")
    if f_true is not None:
        ax.plot(t, f_true, "k", lw=1.6, label=true_label)
    for label, f in estimates.items():
        ax.plot(t, f, lw=1.0, label=f"estimated ({label})")
    for label, f in reflected.items():
        ax.plot(t, f, lw=0.9, alpha=0.8, label=label)
    ax.set_ylabel("normal force (N)")
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title, fontsize=10)
    if f_true is not None:
        if f_desired is not None:
            ax_e.plot(t, f_desired - f_true, "k--", lw=1.0, label="tracking error $F_d - F$")
        for label, f in estimates.items():
            ax_e.plot(t, f - f_true, lw=0.9, label=f"estimation error ({label})")
        ax_e.legend(loc="upper right", fontsize=7, ncol=2)
    elif f_desired is not None and estimates:   # no truth: the tracking error on the estimate
        for label, f in estimates.items():
            ax_e.plot(t, f_desired - f, lw=0.9, label=f"tracking error $F_d - \\hat F$ ({label})")
        ax_e.legend(loc="upper right", fontsize=7, ncol=2)
    ax_e.set_ylabel("error (N)")
    ax_e.set_xlabel("time (s)")
    ax_e.grid(alpha=0.3)
    return _save(plt, fig, path)


def force_traces(trial, traces: dict, path, title: str = ""):
    """Force figure of one recorded observer-comparison trial."""
    return force_figure(trial.t, trial.truth_fn, traces, np.where(trial.f_desired > 0, trial.f_desired, np.nan), path, title)


def indentation_figure(t, x, path, title: str = "", x_true=None):
    """Tip position along the normal (mm) vs time, like the paper's Fig. 3."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 3.2))
    ax.plot(t, np.asarray(x) * 1e3, lw=1.2, label="measured (encoders)")
    if x_true is not None:
        ax.plot(t, np.asarray(x_true) * 1e3, "k--", lw=1.0, label="true")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("indentation (mm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    return _save(plt, fig, path)


def error_summary(table: dict, path, key: str = "rms_fn", label: str = ""):
    """Grouped bars: one group per case, one bar per observer, of metric ``key``."""
    plt = _plt()
    cases = list(table)
    observers = list(next(iter(table.values())))
    width = 0.8 / len(observers)
    fig, ax = plt.subplots(figsize=(max(7, 1.3 * len(cases)), 4))
    x = np.arange(len(cases))
    for i, name in enumerate(observers):
        vals = [table[c][name][key] if table[c][name][key] is not None else np.nan for c in cases]
        ax.bar(x + (i - len(observers) / 2 + 0.5) * width, vals, width, label=name)
    ax.set_xticks(x, cases, rotation=20)
    ax.set_yscale("log")
    ax.set_ylabel(label or key)
    ax.grid(axis="y", alpha=0.3, which="both")
    ax.legend(fontsize=8, ncol=3)
    return _save(plt, fig, path)


def tuning_curves(tuning: dict, path):
    """RMS normal-force error vs each observer's knob during tuning."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, t in tuning.items():
        grid = np.asarray(t["grid"])
        ax.plot(grid / grid[0], t["rms_fn"], "o-", ms=3, label=f"{name} ({t['knob']} from {grid[0]:.3g})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("knob / first grid value")
    ax.set_ylabel("RMS normal-force error (N)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    return _save(plt, fig, path)


def session_force_figure(t, path, *, f_desired=None, f_true=None, estimates: dict | None = None,
                         reflected: dict | None = None, title: str = "", true_label: str = "true (simulator)"):
    """Normal forces of a teleoperation session: :func:`force_figure` with the reflected force, wider."""
    return force_figure(t, f_true, estimates, f_desired, path, title, true_label, reflected=reflected, width=9.0)


def identification_fit_figure(t, delta, f, fits: dict, path, title: str = "", excluded=None):
    """A palpation's data and fitted force laws: f vs indentation (left) and vs time (right).

    Parameters
    ----------
    t : (N,) s                      time since contact
    delta : (N,) m                  indentation x − x0
    f : (N,) N                      measured (estimated) normal force
    fits : {label: (N,) N}          each model's force at the data's (δ, v)
    excluded : (N,) bool, optional  samples not used by the fit (transient), drawn in grey
    """
    plt = _plt()
    t, d_mm, f = np.asarray(t, float), np.asarray(delta, float) * 1e3, np.asarray(f, float)
    used = np.ones(t.size, bool) if excluded is None else ~np.asarray(excluded, bool)
    fig, (ax, ax_t) = plt.subplots(1, 2, figsize=(10, 4))
    if np.any(~used):
        ax.plot(d_mm[~used], f[~used], ".", ms=2, color="0.7", label="data (not fitted)")
        ax_t.plot(t[~used], f[~used], ".", ms=2, color="0.7")
    ax.plot(d_mm[used], f[used], ".", ms=2, color="k", label="data")
    ax_t.plot(t[used], f[used], ".", ms=2, color="k", label="data")
    for label, fh in fits.items():
        fh = np.asarray(fh, float)
        ax.plot(d_mm[used], fh[used], lw=1.4, label=label)
        ax_t.plot(t[used], fh[used], lw=1.4, label=label)
    ax.set_xlabel("indentation δ (mm)")
    ax.set_ylabel("normal force (N)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax_t.set_xlabel("time since contact (s)")
    ax_t.set_ylabel("normal force (N)")
    ax_t.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(plt, fig, path)
