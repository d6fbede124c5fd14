"""The slave's zone registry, run in a child process so the control loop never shares its GIL with it.

:class:`ZoneRegistry` holds the zones explored so far: each identification
(both models, from :func:`teleop.control.palpation.identify_palpation`), its class
from the tissue library's Gaussian naive Bayes classifier, and its
comparison with the previous zone and with every labelled one.

:class:`ZoneWorker` runs a ZoneRegistry in a child process (spawned, at
normal scheduling priority, below the real-time loops) and talks to it over
a pipe.  Identification, classification and the JSON encoding of the
identification event (the whole pressing record, ~150 kB) take 5–20 ms of
Python and numpy; in a thread of the slave process they held the GIL the
1 kHz loop needs (a 150 kB ``json.dumps`` is one uninterruptible C call of
~5 ms).  In a child process they cost the loop nothing.
"""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing
import threading
import time

import numpy as np

from device.errors import IdentificationError, PalpateError

log = logging.getLogger("palpate.zones")


class ZoneRegistry:
    """The zones explored so far: identification results, classes and comparisons.

    Used by one thread (the zone worker process serves its requests in turn).
    """

    def __init__(self, library_path: str | None = None) -> None:
        from importlib import resources

        from classification.library import TissueLibrary

        path = library_path or str(resources.files("classification") / "data" / "tissue_library.json")
        self.library = TissueLibrary.load(path)
        self.library_path = path
        self.features = [f for f in ("k_l", "k_nl") if f in self.library.feature_names]
        self.classifier = self.library.to_classifier(kind="naive", features=self.features, unknown_threshold=1e-3)
        self.zones: list[dict] = []
        self._results: dict[str, tuple] = {}

    def add(self, ident: dict, label: str | None, position, palpation_summary: dict, t: float) -> dict:
        """Register an identification (dict of IdentificationResult) and build the reply."""
        from classification.zones import compare_zones

        lin, cub = ident["linear"], ident["cubic"]
        x = np.array([[lin.theta[0] if f == "k_l" else cub.theta[0] for f in self.features]])
        proba = self.classifier.predict_proba(x)[0]
        cls = str(self.classifier.predict(x)[0])          # "unknown" when no class explains the estimate
        likely = str(self.classifier.classes_[int(np.argmax(proba))])
        novelty = float(np.max(self.classifier.novelty_pvalue(x)))
        zid = f"zone-{len(self.zones) + 1}"
        label = label or zid
        trial = [(lin, cub)]   # one trial whose two models are merged by parameter name
        previous = self.zones[-1] if self.zones else None
        differs_prev = None
        if previous is not None:
            cmp = compare_zones(trial, self._results[previous["id"]], library=self.library, parameters=self.features)
            differs_prev = {"zone": previous["id"], "label": previous["label"], **cmp.to_dict()}
        named = {}  # every earlier zone the operator gave a label to
        for z in self.zones:
            if z["label"] != z["id"]:
                cmp = compare_zones(trial, self._results[z["id"]], library=self.library, parameters=self.features)
                named.setdefault(z["label"], []).append({"zone": z["id"], **cmp.to_dict()})
        entry = {
            "id": zid,
            "label": label,
            "t": t,
            "position": [float(v) for v in position],
            "class": cls,
            "most_likely": likely,
            "novelty_p_value": novelty,
            "probabilities": {str(c): float(p) for c, p in zip(self.classifier.classes_, proba)},
            "linear": _fit_dict(lin),
            "cubic": _fit_dict(cub),
            "differs_from_previous": differs_prev,
            "compared_with_named": named,
            "palpation": palpation_summary,
        }
        self.zones.append(entry)
        self._results[zid] = trial
        return entry

    def compare(self, a: str, b: str) -> dict:
        from classification.zones import compare_zones

        ids = {z["id"]: z for z in self.zones} | {z["label"]: z for z in self.zones}
        if a not in ids or b not in ids:
            raise KeyError(f"unknown zone {a if a not in ids else b!r}; known: {sorted(ids)}")
        za, zb = ids[a], ids[b]
        cmp = compare_zones(self._results[za["id"]], self._results[zb["id"]], library=self.library, parameters=self.features)
        stat = compare_zones(self._results[za["id"]], self._results[zb["id"]], parameters=self.features)
        return {"schema_version": 1, "a": za["id"], "b": zb["id"], "library": cmp.to_dict(), "statistical": stat.to_dict()}


def _fit_dict(r) -> dict:
    return {
        "params": {n: float(v) for n, v in zip(r.parameter_names, r.theta)},
        "stderr": {n: float(v) for n, v in zip(r.parameter_names, r.stderr)},
        "table_units": {k: float(v) for k, v in r.as_table_units().items()},
        "r2": float(r.r2),
        "residual_rms_N": float(r.residual_rms),
        "x0_m": None if r.x0 is None else float(r.x0),
    }


def _identify(registry: ZoneRegistry, result, label: str | None, position, t: float, normal: list) -> tuple[dict, bytes, bytes]:
    """Identify, classify and register one palpation: (reply, reply JSON, event JSON)."""
    from teleop.control.palpation import identify_palpation

    try:
        if not result.ok:
            raise IdentificationError(f"palpation aborted: {result.abort_reason}")
        ident = identify_palpation(result)
        entry = registry.add(ident, label, position, result.summary(), t)
        reply = {"schema_version": 1, "ok": True, "zone": entry}
        event = {"schema_version": 1, "type": "identification", "t": time.monotonic(), "zone": entry, "normal": normal,
                 "x0": result.x0, "transient": result.transient, "t_contact": result.t_contact,
                 "t_contact_clock": "slave device time (s)", "record": {k: v.tolist() for k, v in result.record.items()}}
    except (PalpateError, ValueError) as exc:
        reply = {"schema_version": 1, "ok": False, "error": str(exc), "palpation": result.summary()}
        event = {"schema_version": 1, "type": "fault", "t": time.monotonic(), "error": str(exc)}
    return reply, json.dumps(reply).encode(), json.dumps(event).encode()


def serve_zones(conn, library_path: str | None) -> None:
    """The child process: answer (operation, arguments) requests on ``conn`` until "stop" or EOF."""
    import os

    try:  # started under SCHED_OTHER (ZoneWorker); also below any nice level the parent fell back to
        os.nice(10)
    except (AttributeError, OSError):
        pass
    try:
        registry = ZoneRegistry(library_path)
    except Exception as exc:  # a bad library: the parent raises it
        conn.send(("error", exc))
        return
    conn.send(("ok", {"library": registry.library_path}))
    while True:
        try:
            op, args = conn.recv()
        except (EOFError, OSError):
            return
        if op == "stop":
            conn.send(("ok", None))
            return
        try:
            value = _identify(registry, *args) if op == "identify" else registry.compare(*args)
            conn.send(("ok", value))
        except Exception as exc:
            conn.send(("error", exc))


@contextlib.contextmanager
def _normal_scheduling():
    """Run the block under SCHED_OTHER, then restore the calling thread's real-time policy.

    A child process inherits the scheduling policy of the thread that starts
    it; started from a SCHED_FIFO loop thread, its start-up would compete
    with the loops at their priority (it stalled the master's loop by 50–60 ms).
    """
    import os

    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    except (AttributeError, OSError):
        yield
        return
    if policy == os.SCHED_OTHER:
        yield
        return
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    try:
        yield
    finally:
        try:
            os.sched_setscheduler(0, policy, param)
        except OSError as exc:
            log.warning("could not restore the real-time scheduling policy %s: %s", policy, exc)


class ZoneWorker:
    """A :class:`ZoneRegistry` in a child process; each call is a pipe round trip (thread-safe).

    Parameters
    ----------
    library_path : str, optional
        Tissue library JSON (default: the one shipped with palpate).  A
        library that cannot be loaded raises here, with the child's error.
    """

    def __init__(self, library_path: str | None = None) -> None:
        ctx = multiprocessing.get_context("spawn")   # never fork a process that runs Zenoh's threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=serve_zones, args=(child, library_path), name="palpate-zones", daemon=True)
        with _normal_scheduling():   # the child's start-up (a second of imports) must not run at the loops' priority
            self._proc.start()
        child.close()
        self._lock = threading.Lock()
        self.library_path = self._receive()["library"]

    def _receive(self):
        try:
            status, value = self._conn.recv()
        except (EOFError, OSError) as exc:
            raise PalpateError(f"the zone worker process exited (exit code {self._proc.exitcode}): {exc!r}") from None
        if status == "error":
            raise value
        return value

    def _call(self, op: str, *args):
        with self._lock:
            try:
                self._conn.send((op, args))
            except (OSError, ValueError) as exc:
                raise PalpateError(f"the zone worker process is gone (exit code {self._proc.exitcode}): {exc!r}") from None
            return self._receive()

    def identify(self, result, label: str | None, position, t: float, normal) -> tuple[dict, bytes, bytes]:
        """Identify and register a palpation (:class:`teleop.control.palpation.PalpationResult`).

        Returns (reply, reply as JSON bytes, event as JSON bytes): the reply
        holds the zone entry (``ok``) or the error; the event is the
        ``identification`` (with the pressing record) or ``fault`` event.
        """
        return self._call("identify", result, label, [float(v) for v in position], float(t), [float(v) for v in normal])

    def compare(self, a: str, b: str) -> dict:
        """:meth:`ZoneRegistry.compare` (KeyError for an unknown zone)."""
        return self._call("compare", a, b)

    def close(self, timeout: float = 2.0) -> None:
        """Stop the child (terminate it if it does not stop within ``timeout`` s)."""
        if self._proc.is_alive():
            try:
                self._call("stop")
            except Exception:
                pass
            self._proc.join(timeout)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(timeout)
        self._conn.close()

    def __enter__(self) -> "ZoneWorker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
