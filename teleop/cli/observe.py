"""``palpate observe``: re-run an observer offline on logged joint data (docs/data-formats.md).

Input: a joint log CSV — a header row naming at least the columns
``t,q1,q2,q3,tau1,tau2,tau3`` (s, rad, N·m; any order, extra columns
ignored), one row per control sample; ``tau`` on row k is the torque
commanded at t_k and applied until t_{k+1}, so row k is processed as
``update(q_k, tau_{k-1})`` exactly like the online loop — or an MCAP
recording of ``palpate record`` (its ``slave/state`` stream,
:func:`teleop.record.adapters.joint_log_from_recording`).

Output CSV: the input's seven columns, then
``qd1,qd2,qd3,tau_e1,tau_e2,tau_e3,v_x,v_y,v_z,f_x,f_y,f_z,flags`` —
q̂̇ (rad/s), τ̂_e (N·m), v̂ (m/s) and F̂_e (N, the force the tip exerts on the
environment, base frame), and the integer bitmask of
:class:`estimation.observers.interface.Flags`.

The re-run itself is :func:`estimation.offline.run_offline` (arrays only);
this module reads and writes the files.  ``--params`` chooses the model's
parameter set π (``table-a1``, ``sim`` or a calibration file; default ``sim``
for the paper model), named in the log line; the output CSV has no header
comment (docs/data-formats.md), so the line is where the choice is recorded.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from array import array
from pathlib import Path

import numpy as np

from device.errors import DataFormatError
from device.models.by_name import MODEL_NAMES, PARAM_SETS, describe, make_model
from device.textfiles import text_lines
from estimation.observers.interface import OBSERVERS, Flags
from estimation.offline import ESTIMATE_COLUMNS, JointLog, run_offline
from teleop.record.adapters import joint_log_from_recording

IN_COLUMNS = ("t", "q1", "q2", "q3", "tau1", "tau2", "tau3")
OUT_COLUMNS = IN_COLUMNS + ESTIMATE_COLUMNS
#: the parameter set of each model when --params is not given: what ``palpate observe`` has always used —
#: π calibrated on the simulated Omni for the paper's model, the URDF's inertias for the rigid one (None)
DEFAULT_PARAMS: dict[str, str | None] = {"paper": "sim", "rigid": None}


def read_joint_csv(path: str | Path) -> JointLog:
    """Read and validate an input CSV, streaming (8 bytes a value in memory); errors name the file and line."""
    path = Path(path)
    where = [0]

    def lines():
        for lineno, line in text_lines(path, what="joint log CSV (t,q1,q2,q3,tau1,tau2,tau3)"):
            where[0] = lineno
            yield line

    reader = csv.reader(lines())
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise DataFormatError(f"{path}: empty file (expected a header row {','.join(IN_COLUMNS)})") from None
    except csv.Error as exc:
        raise DataFormatError(f"{path}:{where[0]}: not a CSV row ({exc})") from None
    missing = [c for c in IN_COLUMNS if c not in header]
    if missing:
        raise DataFormatError(f"{path}:1: header lacks column(s) {', '.join(missing)}; need {','.join(IN_COLUMNS)}")
    idx = [header.index(c) for c in IN_COLUMNS]
    values = array("d")
    t_prev = -math.inf
    try:
        for row in reader:
            lineno = where[0]
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != len(header):
                raise DataFormatError(f"{path}:{lineno}: {len(row)} columns, the header has {len(header)}")
            try:
                vals = [float(row[i]) for i in idx]
            except ValueError:
                raise DataFormatError(f"{path}:{lineno}: non-numeric value in {','.join(row)[:200]!r}") from None
            bad = [IN_COLUMNS[j] for j, v in enumerate(vals) if not math.isfinite(v)]
            if bad:
                raise DataFormatError(f"{path}:{lineno}: non-finite value in column(s) {', '.join(bad)}")
            if vals[0] <= t_prev:
                raise DataFormatError(f"{path}:{lineno}: time {vals[0]} s does not increase (previous {t_prev} s)")
            t_prev = vals[0]
            values.extend(vals)
    except csv.Error as exc:
        raise DataFormatError(f"{path}:{where[0]}: not a CSV row ({exc})") from None
    n = len(values) // len(IN_COLUMNS)
    if n < 2:
        raise DataFormatError(f"{path}: needs at least 2 data rows, found {n}")
    arr = np.frombuffer(values, dtype=float).reshape(n, len(IN_COLUMNS)).copy()
    return JointLog(arr[:, 0], arr[:, 1:4], arr[:, 4:7])


def write_joint_csv(path: str | Path, log: JointLog) -> Path:
    """Write a log in the input format (what the online loop records)."""
    path = Path(path)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(IN_COLUMNS)
        for k in range(log.t.size):
            w.writerow([repr(float(log.t[k]))] + [repr(float(x)) for x in log.q[k]] + [repr(float(x)) for x in log.tau[k]])
    return path


def write_estimates_csv(path: str | Path, log: JointLog, out: np.ndarray) -> Path:
    """Write the output CSV: the log's seven columns and ``out`` (N, 13) from :func:`run_offline`."""
    path = Path(path)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(OUT_COLUMNS)
        for k in range(log.t.size):
            vals = [log.t[k], *log.q[k], *log.tau[k], *out[k, :12]]
            w.writerow([repr(float(v)) for v in vals] + [str(int(out[k, 12]))])
    return path


def settable_parameters(observer: str) -> tuple[str, ...]:
    """The numeric parameters ``--set`` may give the observer ``observer``."""
    import importlib

    module, _, cls = OBSERVERS[observer].partition(":")
    names = getattr(importlib.import_module(module), cls).parameter_names()
    return tuple(n for n in names if n not in ("gains", "compiled"))   # objects and switches, not numbers


def _parse_set(items: list[str] | None, observer: str) -> dict:
    """Observer parameters from ``--set KEY=VALUE`` options (numbers; whole numbers as int), keys checked."""
    params: dict = {}
    allowed = settable_parameters(observer)
    for item in items or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep:
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        if key not in allowed:
            raise ValueError(f"--set {key}: the {observer} observer has no such parameter; it has: {', '.join(allowed)}")
        try:
            params[key] = int(value) if value.strip().lstrip("+-").isdigit() else float(value)
        except ValueError:
            raise ValueError(f"--set {key}: {value!r} is not a number") from None
        if not math.isfinite(params[key]):
            raise ValueError(f"--set {key}: {value!r} is not a finite number")
    return params


def add_observe_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="CSV with t,q1,q2,q3,tau1,tau2,tau3 (docs/data-formats.md), or an MCAP recording")
    p.add_argument("--observer", default="fto", choices=list(OBSERVERS), help="observer (default fto)")
    p.add_argument("--model", default="rigid", choices=list(MODEL_NAMES), help="robot model (default rigid)")
    p.add_argument("--params", metavar="|".join((*PARAM_SETS, "FILE")),
                   help="parameter set π of the model: table-a1 (the paper's Table A1, the authors' physical Omni; "
                        "paper model), sim (calibrated on the simulated Omni; paper model) or a JSON FILE written "
                        "by 'palpate calibrate'. Default: sim for the paper model (data from a physical Omni needs "
                        "table-a1 or its own calibration), the URDF's inertias for the rigid model")
    p.add_argument("--dt", type=float, help="sample period, s (default: median spacing of t)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="observer parameter, e.g. pole=30 or alpha=1 (FTO/ESO: pole, alpha, K1, K2, K3, substeps; kalman/ekf: resolution, bandwidth; momentum: gain, velocity_bandwidth)")
    p.add_argument("-o", "--output", required=True, help="output CSV")


def run_observe(args: argparse.Namespace) -> int:
    if args.input.endswith(".mcap"):
        log = joint_log_from_recording(args.input)
    else:
        log = read_joint_csv(args.input)
    dt = args.dt or log.dt
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"--dt must be a positive number of seconds, got {dt}")
    jitter = float(np.max(np.abs(np.diff(log.t) - dt)))
    if jitter > 0.5 * dt:
        print(f"palpate observe: warning: sampling is irregular (max deviation {jitter * 1e3:.2f} ms from "
              f"dt = {dt * 1e3:.3f} ms); the observer steps with a fixed dt", file=sys.stderr)
    if args.params is None:
        args.params = DEFAULT_PARAMS[args.model]
    model = make_model(args.model, params=args.params)
    out = run_offline(log, args.observer, model, dt, **_parse_set(args.set, args.observer))
    write_estimates_csv(args.output, log, out)
    flagged = int(np.count_nonzero(out[:, 12].astype(int) & ~int(Flags.INITIALISING)))
    print(f"{args.observer} ({describe(model)}, dt = {dt * 1e3:.3f} ms): {log.t.size} samples -> {args.output}; "
          f"{flagged} flagged samples")
    return 0
