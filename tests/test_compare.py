"""A short compare-observers run produces every output with sane numbers."""

from __future__ import annotations

import json
import math

import pytest

from device.models.by_name import make_model
from device.models.rigid import RigidOmniModel
from estimation.observers.interface import make_observer
from teleop.experiments.executor import open_executor
from teleop.experiments.observers import KNOBS, OBSERVER_ORDER, compare, default_knob, score, simulate_tuning_trials, tune
from teleop.experiments.trials import CASES, run_observer, simulate_trial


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


# ---------------------------------------------------------------- the baselines' defaults are their tuned values
@pytest.fixture(scope="module")
def default_tuning():
    """What ``palpate compare-observers`` tunes with its defaults: 2 quantised trials of 3.5 s, 9 points, rigid."""
    with open_executor("local", jobs=2) as ex:
        return tune(simulate_tuning_trials(2, 3.5, seed=0, executor=ex), "rigid", executor=ex)


def test_the_default_knobs_are_the_tuned_values(default_tuning):
    half_step = math.log(KNOBS["eso"][1][1] / KNOBS["eso"][1][0]) / 2     # every grid: 9 points over a factor 64
    for name, t in default_tuning.items():
        assert t["default"] == default_knob(name, RigidOmniModel(), 1e-3)
        if name == "fto":
            # the documented rule: the paper's gains, (s + 20)^3; the tuner's pole is the grid point nearest 20 rad/s
            assert t["default"] == pytest.approx(20.0)
            assert abs(math.log(t["chosen"] / t["default"])) < half_step
        else:
            # the baselines' defaults are the tuner's grid value, rounded to 3 significant digits
            assert t["default"] == pytest.approx(t["chosen"], rel=5e-3), name
        # and the scan has a clear minimum there: both neighbours at least 5 % worse (the flattest side, the
        # momentum observer's lower neighbour, is 7.6 % worse on the silicones recalibrated in issue 20; 15 % before)
        k = t["grid"].index(t["chosen"])
        assert 0 < k < len(t["grid"]) - 1, name
        assert min(t["rms_fn"][k - 1], t["rms_fn"][k + 1]) > 1.05 * t["rms_fn"][k], name


def test_every_observer_at_its_defaults_is_near_its_best_on_an_independent_trial():
    """On a fresh quantised trial (a seed no tuning uses) each observer at its default parameters is within 1.5x
    of the lowest error any value of its knob's grid reaches on that very trial (docs/observers.md has the same
    check with the Appendix-A model: ratios 1.00-1.01)."""
    trial = simulate_trial(CASES["quantised"], seed=4321, duration=3.0)
    model = make_model("rigid", for_simulator=True)
    with open_executor("local", jobs=2) as ex:
        best = tune([trial], "rigid", executor=ex)
    for name, t in best.items():
        run = run_observer(make_observer(name, model, trial.dt), trial)
        at_default = score(trial, run.f, run.v, run.seconds_per_update).rms_fn
        assert at_default <= 1.5 * min(t["rms_fn"]), (name, at_default, min(t["rms_fn"]))
        assert at_default < 0.025, name     # N: within 25 mN in steady contact (the ESO's old default: ~170 mN)
