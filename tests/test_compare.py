"""A short compare-observers run produces every output with sane numbers."""

from __future__ import annotations

import json

from teleop.experiments.observers import KNOBS, OBSERVER_ORDER, compare


def test_short_comparison_writes_tables_and_figures(tmp_path):
    doc = compare(tmp_path, trials_per_case=1, tuning_trials=1, cases=["ideal", "quantised"], duration=1.5,
                  jobs=1, progress=False, knob_points=3)
    for name in ("compare_observers.json", "compare_observers.md", "force_ideal.png", "force_quantised.png",
                 "summary_rms_normal_force.png", "tuning.png"):
        assert (tmp_path / name).stat().st_size > 500, name
    saved = json.loads((tmp_path / "compare_observers.json").read_text())
    assert saved["results"].keys() == {"ideal", "quantised"}
    for case in saved["results"].values():
        assert list(case) == list(OBSERVER_ORDER)
    for name, t in doc["tuning"].items():
        assert len(t["grid"]) == 3 and t["chosen"] in t["grid"] and t["knob"] == KNOBS[name][0]
    ideal = doc["results"]["ideal"]
    # without quantisation every observer, tuned on this coarse 3-point grid, tracks within 50 mN in
    # steady contact, and the FTO with the paper's gains (untuned) within 10 mN
    for name in OBSERVER_ORDER:
        assert ideal[name]["rms_fn"] < 0.05, name
    assert ideal["fto-paper"]["rms_fn"] < 0.01
    assert ideal["fto-paper"]["rms_fn"] < doc["results"]["quantised"]["fto-paper"]["rms_fn"]
