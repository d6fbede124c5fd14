"""The zone worker: the zone registry (classification.registry, tested in-process in test_registry.py) in a child process."""

from __future__ import annotations

import json

import numpy as np
import pytest

from device.errors import PalpateError
from teleop.control.palpation import PalpationResult, Phase
from teleop.nodes.zone_worker import ZoneWorker


def spring_press(k_l: float, b: float, x0: float, rng, ok: bool = True) -> PalpationResult:
    """A 3 s press on a linear Kelvin–Voigt surface, F = k_l (x − x0) + b ẋ, with 5 mN of noise."""
    t = np.arange(0.0, 3.0, 1e-3)
    d = 2e-3 * (1.0 - np.cos(2 * np.pi * 0.5 * t))          # indentation, m (0–4 mm)
    v = 2e-3 * np.pi * np.sin(2 * np.pi * 0.5 * t)          # its rate, m/s
    f = k_l * d + b * v + rng.normal(0.0, 5e-3, t.size)
    record = {"t": t, "x": x0 + d, "v": v, "f": f, "f_desired": f.copy()}
    return PalpationResult(ok=ok, phase=Phase.DONE if ok else Phase.ABORTED, abort_reason=None if ok else "test abort",
                           x0=x0, t_contact=10.0, record=record, transient=0.2, max_force=float(f.max()),
                           max_indentation=float(d.max()), contact_point=np.array([0.2, 0.0, 0.05]),
                           normal=(0.0, 0.0, -1.0))


@pytest.fixture(scope="module")
def worker():
    with ZoneWorker() as w:
        yield w


def test_identifies_classifies_and_compares_zones(worker):
    rng = np.random.default_rng(11)
    reply, data, event = worker.identify(spring_press(300.0, 2.0, 0.03, rng), "A", [0.2, 0.0, 0.05], 1.0)
    assert reply["ok"] and reply["schema_version"] == 1 and json.loads(data) == reply
    zone = reply["zone"]
    assert zone["id"] == "zone-1" and zone["label"] == "A" and zone["differs_from_previous"] is None
    assert zone["linear"]["params"]["k_l"] == pytest.approx(300.0, rel=0.01)     # N/m
    assert zone["class"] == "unknown" or zone["class"] in zone["probabilities"]
    ev = json.loads(event)
    assert ev["type"] == "identification" and len(ev["record"]["f"]) == 3000 and ev["zone"] == zone
    assert ev["normal"] == [0.0, 0.0, -1.0]                       # the palpation's own pressing direction
    assert set(ev["record"]) == {"t", "x", "v", "f", "f_desired"}  # not the joint log (2.5× the size)

    reply2, _, _ = worker.identify(spring_press(900.0, 2.0, 0.03, rng), None, [0.21, 0.0, 0.05], 2.0)
    z2 = reply2["zone"]
    assert z2["id"] == "zone-2" and z2["differs_from_previous"]["zone"] == "zone-1"
    assert "A" in z2["compared_with_named"]                       # compared with the newest zone of each label
    doc = worker.compare("A", "zone-2")                           # by label or by id
    assert doc["schema_version"] == 1 and doc["a"] == "zone-1" and doc["b"] == "zone-2"
    with pytest.raises(KeyError, match="unknown zone 'nowhere'"):
        worker.compare("A", "nowhere")


def test_an_aborted_palpation_is_a_clear_error_reply_and_a_fault_event(worker):
    rng = np.random.default_rng(12)
    reply, data, event = worker.identify(spring_press(300.0, 2.0, 0.03, rng, ok=False), None, [0, 0, 0], 3.0)
    assert not reply["ok"] and "palpation aborted: test abort" in reply["error"]
    assert reply["palpation"]["abort_reason"] == "test abort" and json.loads(data) == reply
    assert json.loads(event)["type"] == "fault" and json.loads(event)["schema_version"] == 1


def test_a_bad_library_fails_at_start_and_a_closed_worker_says_so(tmp_path):
    bad = tmp_path / "library.json"
    bad.write_text("{not json")
    with pytest.raises(Exception, match="library"):
        ZoneWorker(str(bad))
    w = ZoneWorker()
    w.close()
    assert not w._proc.is_alive()
    with pytest.raises(PalpateError, match="zone worker process"):
        w.compare("a", "b")
