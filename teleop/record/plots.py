"""The figures of ``palpate plot`` (docs/recording.md; the command line is :mod:`teleop.cli.plot`).

* ``force.png`` — normal forces along the contact normal n vs time: desired
  (``slave/state`` f_desired, where non-zero), estimated (nᵀF̂_e,
  ``slave/estimate``), reflected to the operator's hand (−nᵀF_r,
  ``master/state``: the master pushes the hand back against n) and, in
  simulation, true (nᵀF_e, ``sim/truth``), with the errors below.
* ``indentation_<k>_<label>.png`` — indentation x − x0 during each
  palpation (from the identification events' records), with the true one
  when the event carries its contact time and ``sim/truth`` was recorded.
* ``identification_<k>_<label>.png`` — each palpation's data and the fitted
  linear and cubic laws (the parameters identified online, or re-fitted
  here when the event lacks them).

All streams are put on the recorder's receive clock (MCAP log time) to
line up processes and sampled at the estimate's instants (at the truth's
when the simulator publishes its truth at a lower rate, so that the truth is
never interpolated); time 0 is the first message.  The normal comes from the
recorded scene, else from an identification event, else n = (0, 0, −1).
The figures are drawn by :mod:`estimation.plots` (shared with the
experiment report).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from device.errors import DataFormatError

from teleop.record.adapters import palpation_records_from_recording
from teleop.record.reader import read_recording

#: plot at most this many points per trace (long recordings are decimated by a stride)
MAX_POINTS = 20_000
DEFAULT_NORMAL = (0.0, 0.0, -1.0)


def _stride(n: int) -> int:
    return max(1, int(np.ceil(n / MAX_POINTS)))


def _interp(t_new, t, y):
    """y(t) at t_new, NaN outside the stream's time span."""
    if t.size == 0:
        return np.full(t_new.size, np.nan)
    out = np.interp(t_new, t, y)
    out[(t_new < t[0]) | (t_new > t[-1])] = np.nan
    return out


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", text).strip("-")[:40] or "zone"


def force_plot(rec, path, normal) -> Path | None:
    """The force figure of a recording (module docstring); None when it has no force stream."""
    from estimation.plots import session_force_figure

    base = next((rec.streams[n] for n in ("slave/estimate", "slave/state", "sim/truth", "master/state")
                 if rec.has(n)), None)
    if base is None:
        return None
    if rec.has("sim/truth") and len(rec.streams["sim/truth"]) < len(base):
        base = rec.streams["sim/truth"]  # a decimated truth: compare on its own instants, never interpolate it
    t0 = min(s.log_time[0] for s in rec.streams.values() if len(s))
    t = base.log_time[:: _stride(len(base))]
    kw: dict = {}
    if rec.has("slave/estimate"):
        s = rec.streams["slave/estimate"]
        kw["estimates"] = {"online": _interp(t, s.log_time, s.field("f") @ normal)}
    if rec.has("slave/state"):
        s = rec.streams["slave/state"]
        fd = _interp(t, s.log_time, s.field("f_desired"))
        if np.any(np.nan_to_num(fd) > 0):
            kw["f_desired"] = np.where(fd > 0, fd, np.nan)
    if rec.has("sim/truth"):
        s = rec.streams["sim/truth"]
        kw["f_true"] = _interp(t, s.log_time, s.field("f_true") @ normal)
    if rec.has("master/state"):
        s = rec.streams["master/state"]
        kw["reflected"] = {"reflected to the hand ($-n^T F_r$)": _interp(t, s.log_time, -(s.field("f_reflected") @ normal))}
    title = f"{rec.path.name}: normal forces along n = {np.round(normal, 3).tolist()}"
    return session_force_figure(t - t0, path, title=title, **kw)


def _formula(m) -> str:
    return (m.formula or m.name).split("  (")[0]


def _fits_for(p) -> tuple[dict, str]:
    """(model label -> force at the data, source) for one palpation: the online fits, else re-fitted."""
    from estimation.identification import get_model, identify

    r = p.record
    x0 = p.x0 if p.x0 is not None else float(r["x"][0])
    delta = r["x"] - x0
    out = {}
    if p.fits:
        for name, fit in p.fits.items():
            m = get_model(name)
            out[f"{_formula(m)} (online)"] = m.predict(fit["theta"], delta, r["v"])
        return out, "online"
    for name in ("linear", "cubic"):
        try:
            res = identify(r["x"], r["v"], r["f"], name, x0=x0, t=r["t"], discard=p.transient or 0.0)
        except (ValueError, ArithmeticError):
            continue
        m = get_model(name)
        out[f"{_formula(m)} (re-fitted)"] = m.predict(res.theta, r["x"] - res.x0, r["v"])
    return out, "re-fitted"


def palpation_plots(rec, out_dir: Path, normal) -> list[Path]:
    """Indentation and identification-fit figures, one pair per identification event."""
    from estimation.plots import identification_fit_figure, indentation_figure

    written = []
    truth = rec.streams.get("sim/truth") if rec.has("sim/truth") else None
    for p in palpation_records_from_recording(rec):
        r = p.record
        if r["t"].size < 2:
            continue
        x0 = p.x0 if p.x0 is not None else float(r["x"][0])
        n = p.normal if p.normal is not None else normal
        stem = f"{p.index:02d}_{_slug(p.name)}"
        cls = p.zone.get("class")
        label = f"palpation {p.index} ({p.name}{f', classified {cls}' if cls else ''})"
        x_true = None
        if truth is not None and p.t_contact is not None:
            x_true = _interp(p.t_contact + r["t"], truth.t, truth.field("p_tip") @ n) - x0
        written.append(indentation_figure(r["t"], r["x"] - x0, out_dir / f"indentation_{stem}.png",
                                          title=f"{label}: indentation, x0 = {x0 * 1e3:.2f} mm", x_true=x_true))
        fits, source = _fits_for(p)
        excluded = r["t"] < p.transient if p.transient else None
        written.append(identification_fit_figure(r["t"], r["x"] - x0, r["f"], fits, out_dir / f"identification_{stem}.png",
                                                 title=f"{label}: identification ({source} fits)", excluded=excluded))
    return written


def plot_recording(path, out_dir) -> list[Path]:
    """Write every figure of a recording into ``out_dir``; returns the files written.

    Raises DataFormatError when the recording holds nothing to plot.
    """
    rec = read_recording(path)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    normal = rec.normal if rec.normal is not None else np.asarray(DEFAULT_NORMAL)
    written = []
    f = force_plot(rec, out_dir / "force.png", normal)
    if f is not None:
        written.append(f)
    written += palpation_plots(rec, out_dir, normal)
    if not written:
        held = ", ".join(f"{n} ({len(s)})" for n, s in sorted(rec.streams.items())) or "no messages"
        raise DataFormatError(f"{rec.path}: nothing to plot: no slave, master or truth stream and no identification "
                              f"event (it holds: {held})")
    return written

