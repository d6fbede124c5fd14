"""The zone registry's domain logic, in-process: identify, classify, novelty, compare, the zone entry."""

from __future__ import annotations

import json

import numpy as np
import pytest

from classification.registry import ZoneRegistry, classification_fields, fit_summary
from device.errors import IdentificationError
from estimation.identification import identify, identify_press

X0 = 0.03          # contact point along n, m
TRANSIENT = 0.2    # s recorded but not fitted
ENTRY_FIELDS = ["id", "label", "t", "position", "class", "most_likely", "novelty_p_value", "probabilities",
                "linear", "cubic", "differs_from_previous", "compared_with_named", "palpation"]


def press(f_of_delta, rng, noise=5e-3):
    """A 3 s, 1 kHz pressing record: δ = 2 mm (1 − cos πt) (0–4 mm), v = δ̇, f = f(δ, v) + N(0, noise) N."""
    t = np.arange(0.0, 3.0, 1e-3)
    d = 2e-3 * (1.0 - np.cos(np.pi * t))
    v = 2e-3 * np.pi * np.sin(np.pi * t)
    f = f_of_delta(d, v) + rng.normal(0.0, noise, t.size)
    return {"t": t, "x": X0 + d, "v": v, "f": f}


def spring(k_l, b=2.0):
    """Kelvin–Voigt law f = k_l δ + b v (N/m, N·s/m)."""
    return lambda d, v: k_l * d + b * v


def zone_at(k_l, k_nl, rng):
    """Both models' results for a zone whose linear stiffness is k_l (N/m) and cubic stiffness k_nl (N/m³)."""
    lin = press(spring(k_l), rng)
    cub = press(lambda d, v: k_nl * d**3 + 2.0 * v, rng)
    return {"linear": identify(lin["x"], lin["v"], lin["f"], "linear", x0=X0, t=lin["t"], discard=TRANSIENT),
            "cubic": identify(cub["x"], cub["v"], cub["f"], "cubic", x0=X0, t=cub["t"], discard=TRANSIENT)}


@pytest.fixture(scope="module")
def library_means():
    reg = ZoneRegistry()
    j = [reg.library.feature_names.index(f) for f in ("k_l", "k_nl")]
    return {c.name: np.asarray(c.mean)[j] for c in reg.library.classes}


def test_a_spring_press_is_identified_within_one_percent_and_becomes_zone_1():
    rng = np.random.default_rng(21)
    reg = ZoneRegistry()
    rec = press(spring(300.0), rng)
    summary = {"ok": True, "samples": 3000}
    entry = reg.add_press(rec, X0, TRANSIENT, None, [0.2, 0.0, 0.05], summary, 4.5)
    assert list(entry) == ENTRY_FIELDS                                   # the published document's fields, in order
    assert entry["linear"]["params"]["k_l"] == pytest.approx(300.0, rel=0.01)   # N/m
    assert entry["linear"]["params"]["b_l"] == pytest.approx(2.0, rel=0.05)     # N·s/m
    assert entry["linear"]["x0_m"] == entry["cubic"]["x0_m"] == X0              # the contact point, shared
    assert entry["id"] == entry["label"] == "zone-1" and entry["t"] == 4.5 and entry["palpation"] is summary
    assert entry["differs_from_previous"] is None and entry["compared_with_named"] == {}
    assert sum(entry["probabilities"].values()) == pytest.approx(1.0, abs=1e-9)
    assert json.loads(json.dumps(entry)) == entry                       # JSON-ready
    assert reg.zones == [entry]


def test_a_zone_at_a_class_mean_is_that_class_and_not_novel(library_means):
    rng = np.random.default_rng(22)
    reg = ZoneRegistry()
    for name, (k_l, k_nl) in library_means.items():
        c = reg.classify(zone_at(k_l, k_nl, rng))
        assert c["class"] == c["most_likely"] == name
        # Dragon Skin 10 and Ecoflex 00-50 overlap (k_l 508 vs 479 N/m, about 2 class standard deviations): the
        # calibrated posterior at either mean is near 0.87, not 1 (docs/classification.md, "Calibrated probabilities")
        if name in ("dragon-skin-10", "ecoflex-00-50"):
            assert 0.75 < c["probabilities"][name] < 0.95
        else:
            assert c["probabilities"][name] > 0.99
        assert c["novelty_p_value"] > 0.5          # D² ≈ 0 under its own class


def test_a_zone_far_from_every_class_is_unknown_and_novel():
    rng = np.random.default_rng(23)
    reg = ZoneRegistry()
    c = reg.classify(zone_at(5000.0, 1e10, rng))   # ~7x stiffer than the stiffest class
    assert c["class"] == "unknown" and c["most_likely"] in c["probabilities"]
    assert c["novelty_p_value"] < 1e-6
    x = reg.features_of(zone_at(5000.0, 1e10, rng))
    assert classification_fields(reg.classifier, x)["class"] == "unknown"


def test_zones_are_compared_with_the_previous_and_with_every_labelled_one(library_means):
    rng = np.random.default_rng(24)
    reg = ZoneRegistry()
    gel, ds30 = library_means["ecoflex-gel"], library_means["dragon-skin-30"]
    z1 = reg.add(zone_at(*gel, rng), "soft", [0.2, 0.0, 0.05], {}, 1.0)
    z2 = reg.add(zone_at(*ds30, rng), None, [0.21, 0.0, 0.05], {}, 2.0)
    z3 = reg.add(zone_at(*gel, rng), None, [0.22, 0.0, 0.05], {}, 3.0)
    assert (z1["label"], z2["label"], z3["label"]) == ("soft", "zone-2", "zone-3")
    prev = z2["differs_from_previous"]
    assert prev["zone"] == "zone-1" and prev["label"] == "soft"
    assert prev["differs"] and prev["probability"] > 0.99                # gel → Dragon Skin 30: differ
    assert z3["differs_from_previous"]["differs"]                        # Dragon Skin 30 → gel: differ
    assert list(z3["compared_with_named"]) == ["soft"]                   # unlabelled zones are not listed
    same = z3["compared_with_named"]["soft"]
    assert len(same) == 1 and same[0]["zone"] == "zone-1"
    assert not same[0]["differs"] and same[0]["probability"] < 0.01     # gel again: the same tissue

    doc = reg.compare("soft", "zone-3")                                  # by label or by id
    assert list(doc) == ["a", "b", "library", "statistical"]
    assert (doc["a"], doc["b"]) == ("zone-1", "zone-3") and not doc["library"]["differs"]
    assert doc["statistical"]["method"] == "wald"                        # one trial each, no library
    with pytest.raises(KeyError, match="unknown zone 'nowhere'"):
        reg.compare("soft", "nowhere")


def test_an_unidentifiable_record_raises_and_registers_nothing():
    rng = np.random.default_rng(25)
    reg = ZoneRegistry()
    rec = press(lambda d, v: np.full_like(d, 0.3), rng, noise=0.0)     # constant force: no information
    with pytest.raises(IdentificationError, match="constant force"):
        reg.add_press(rec, X0, TRANSIENT, "A", [0.0, 0.0, 0.0], {}, 1.0)
    assert reg.zones == []
    entry = reg.add_press(press(spring(300.0), rng), X0, TRANSIENT, None, [0.0, 0.0, 0.0], {}, 2.0)
    assert entry["id"] == "zone-1"


def test_identify_press_applies_one_contact_rule_to_both_models():
    rng = np.random.default_rng(26)
    rec = press(spring(300.0), rng)
    args = (rec["t"], rec["x"], rec["v"], rec["f"])
    both = identify_press(*args, contact_x0=X0 + 1e-4, discard=TRANSIENT)
    assert both["linear"].x0 == both["cubic"].x0 == X0 + 1e-4 and both["cubic"].x0_method == "given"
    direct = identify(rec["x"], rec["v"], rec["f"], "linear", x0=X0 + 1e-4, t=rec["t"], discard=TRANSIENT)
    assert np.array_equal(both["linear"].theta, direct.theta)           # the same computation, bit for bit
    lf = identify_press(*args, contact_x0=None, discard=TRANSIENT, x0="linear-fit")
    assert lf["linear"].x0_method == "fitted" and lf["cubic"].x0 == lf["linear"].x0
    assert lf["linear"].x0 == pytest.approx(X0, abs=1e-5)               # m: a Kelvin–Voigt press fixes x0


def test_fit_summary_is_si_with_table_units():
    rng = np.random.default_rng(27)
    r = zone_at(300.0, 1e8, rng)["linear"]
    s = fit_summary(r)
    assert s["params"]["k_l"] == pytest.approx(300.0, rel=0.01)                 # N/m
    assert s["table_units"]["k_l"] == pytest.approx(s["params"]["k_l"] * 1e-3)  # N/mm
    assert set(s) == {"params", "identifiable", "not_identifiable_because", "stderr", "table_units", "r2", "residual_rms_N", "x0_m"}
    # the stiffness is resolved; a damping fitted to the observer's causal signals is never reported as identified
    assert s["identifiable"] == {"k_l": True, "b_l": False}
    assert "observer's lag" in s["not_identifiable_because"]["b_l"] and "k_l" not in s["not_identifiable_because"]
    # a twin-corrected fit (identified elsewhere and added) keeps its own flags; an infinite error is None in JSON
    import dataclasses
    import json
    from estimation.identification.twin import CORRECTION_NOTE
    tw = dataclasses.replace(r, corrections=(f"{CORRECTION_NOTE} (8): ...",))
    assert fit_summary(tw)["identifiable"] == dict(zip(r.parameter_names, r.identifiable))
    inf = dataclasses.replace(tw, stderr=np.array([r.stderr[0], np.inf]))
    assert fit_summary(inf)["stderr"]["b_l"] is None and fit_summary(inf)["identifiable"]["b_l"] is False
    json.dumps(fit_summary(inf), allow_nan=False)
    json.dumps(dataclasses.replace(inf, covariance=np.diag([1.0, np.inf])).to_dict(), allow_nan=False)


def test_an_entry_compares_with_the_newest_zone_of_each_label_so_its_size_stays_bounded(library_means):
    """Revisiting labels A, B again and again: each entry holds one comparison per label, and its JSON
    size stops growing (it grew with every earlier visit before: quadratic memory over a session)."""
    import json

    rng = np.random.default_rng(31)
    reg = ZoneRegistry()
    gel, ds30 = library_means["ecoflex-gel"], library_means["dragon-skin-30"]
    sizes = []
    for i in range(12):
        label, mean = ("A", gel) if i % 2 == 0 else ("B", ds30)
        entry = reg.add(zone_at(*mean, rng), label, [0.2, 0.0, 0.05], {}, float(i))
        sizes.append(len(json.dumps(entry)))
        if i >= 2:
            named = entry["compared_with_named"]
            assert sorted(named) == ["A", "B"] and all(len(v) == 1 for v in named.values())
            newest_same = named[label][0]["zone"]
            assert newest_same == f"zone-{i - 1}"                   # the previous visit of the same label
    assert max(sizes[4:]) - min(sizes[4:]) < 200                      # bytes: constant size, whatever the visit count
