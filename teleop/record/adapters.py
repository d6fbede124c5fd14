"""From a recording to the inputs of the offline tools (docs/recording.md).

* :func:`joint_log_from_recording` — the slave's q_k and applied τ as an
  :class:`estimation.offline.JointLog`, for the offline observers
  (``palpate observe``);
* :func:`palpation_records_from_recording` — the palpation records carried
  by the identification events, for ``palpate identify`` and the plots.

Reading is :func:`teleop.record.reader.read_recording`'s; these only select
and reshape.  The default transient of recordings whose events do not carry
it comes from the slave's palpation routine
(:class:`teleop.control.palpation.PalpationConfig`, imported only then), so
this module, unlike the reader, may use the Zenoh-free control layer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from device.errors import DataFormatError
from estimation.identification import get_model
from estimation.offline import JointLog

from teleop.record.reader import SessionRecording, read_recording, unit_vector


def joint_log_from_recording(path) -> JointLog:
    """The slave's joint log (q_k and the torque applied at cycle k) from ``slave/state``.

    Returns an :class:`estimation.offline.JointLog` with ``t`` the slave's
    timestamps (s, its CLOCK_MONOTONIC), ``q`` (rad) and ``tau`` (N·m):
    exactly the JointLog convention "tau[k] applied over [t_k, t_k+1]", so
    :func:`estimation.offline.run_offline` feeds ``update(q_k, tau_{k-1})``
    like the slave's loop.  Samples lost on the way (sequence gaps,
    ``read_recording(path).stream("slave/state").lost``) leave holes in the
    time base; ``palpate observe`` warns about irregular sampling then.

    Raises DataFormatError when the file holds fewer than 2 slave states.
    """
    rec = path if isinstance(path, SessionRecording) else read_recording(path)
    s = rec.stream("slave/state")
    t = s.t
    # JointLog needs increasing time: drop a sample not later than every one before it (a restarted sender)
    keep = np.r_[True, t[1:] > np.maximum.accumulate(t)[:-1]] if t.size else np.zeros(0, dtype=bool)
    if int(keep.sum()) < 2:
        raise DataFormatError(f"{rec.path}: needs at least 2 slave states with increasing time, found {int(keep.sum())}")
    return JointLog(t[keep].copy(), s.field("q")[keep].copy(), s.field("tau")[keep].copy())


@dataclass
class RecordedPalpation:
    """One palpation, from an identification event of a recording.

    Attributes
    ----------
    index : int
        Position among the recording's identification events (0-based).
    t_event : float
        Event timestamp, s (sender clock).
    zone : dict
        The zone entry (id, label, position, class, probabilities, ...).
    x0 : float or None
        Contact point along n, m.
    normal : (3,) or None
        Surface normal (into the tissue).
    record : dict of str to ndarray
        ``t`` (s since contact), ``x`` (m, nᵀp), ``v`` (m/s), ``f`` (N, nᵀF̂_e), ``f_desired`` (N).
    fits : dict
        ``{"linear": {"parameter_names", "theta", "stderr"}, "cubic": ...}`` as identified online.
    transient : float
        Seconds at the start of the press excluded from the online fit: the event's ``transient``,
        else the default of :class:`teleop.control.palpation.PalpationConfig` (``transient_source`` says which).
    transient_source : "event" | "default"
    t_contact : float or None
        Absolute contact time (sender clock), when the event says.
    """

    index: int
    t_event: float
    zone: dict
    x0: float | None
    normal: np.ndarray | None
    record: dict[str, np.ndarray]
    fits: dict[str, dict]
    transient: float = 0.0
    transient_source: str = "event"
    t_contact: float | None = None

    @property
    def name(self) -> str:
        z = self.zone or {}
        return str(z.get("label") or z.get("id") or f"palpation-{self.index}")


def _fit_from_event(name: str, *blocks) -> dict | None:
    """Fitted parameters of model ``name`` from an event block ({"theta": [...]} or {"params": {...}})."""
    names = list(get_model(name).parameter_names)
    for b in blocks:
        if not isinstance(b, dict):
            continue
        if "theta" in b:
            theta = np.asarray(b["theta"], dtype=float)
            se = np.asarray(b.get("stderr", [np.nan] * theta.size), dtype=float)
            return {"parameter_names": list(b.get("parameter_names", names)), "theta": theta, "stderr": se}
        if isinstance(b.get("params"), dict):
            p, s = b["params"], b.get("stderr") or {}
            keys = [k for k in names if k in p] or list(p)
            return {"parameter_names": keys, "theta": np.array([float(p[k]) for k in keys]),
                    "stderr": np.array([float(s.get(k, np.nan)) for k in keys])}
    return None


def palpation_records_from_recording(path) -> list[RecordedPalpation]:
    """The palpations of a recording: every identification event with its record.

    Raises DataFormatError naming the event when a record is malformed; an
    empty list when the recording has no identification event.
    """
    rec = path if isinstance(path, SessionRecording) else read_recording(path)
    out = []
    for i, e in enumerate(rec.events("identification")):
        r = e.get("record")
        if not isinstance(r, dict):
            raise DataFormatError(f"{rec.path}: identification event {i} carries no palpation record")
        try:
            arrays = {k: np.asarray(r[k], dtype=float) for k in ("t", "x", "f")}
            n = arrays["t"].size
            for k in ("v", "f_desired"):
                arrays[k] = np.asarray(r[k], dtype=float) if k in r else (
                    np.gradient(arrays["x"], arrays["t"]) if k == "v" and n > 1 else np.full(n, np.nan))
        except (KeyError, TypeError, ValueError) as exc:
            raise DataFormatError(f"{rec.path}: identification event {i}: record lacks or mangles {exc}") from None
        if any(a.shape != (n,) for a in arrays.values()):
            raise DataFormatError(f"{rec.path}: identification event {i}: record arrays differ in length "
                                  f"({ {k: a.size for k, a in arrays.items()} })")
        zone = e.get("zone") if isinstance(e.get("zone"), dict) else {}
        fits = {}
        for m in ("linear", "cubic"):
            fit = _fit_from_event(m, e.get(m), zone.get(m))
            if fit is not None:
                fits[m] = fit
        x0 = e.get("x0")
        if x0 is None:
            x0 = (zone.get("palpation") or {}).get("x0_m")
        pal = zone.get("palpation") or {}
        transient = e.get("transient", pal.get("transient"))
        transient_source = "event"
        if transient is None:  # older slaves do not say: their routine's default
            # imported here so that reading a recording (teleop.record) loads no control code
            from teleop.control.palpation import PalpationConfig

            transient, transient_source = PalpationConfig().transient, "default"
        out.append(RecordedPalpation(
            index=i, t_event=float(e.get("t", math.nan)), zone=zone, x0=None if x0 is None else float(x0),
            normal=unit_vector(e["normal"]) if e.get("normal") is not None else rec.normal,
            record=arrays, fits=fits, transient=float(transient), transient_source=transient_source,
            t_contact=None if e.get("t_contact") is None else float(e["t_contact"])))
    return out


