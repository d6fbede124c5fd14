"""Phantom data loading, the phantom check, and the classification CLI.

Phantom data: Dawood et al. 2026, CC BY 4.0 (device/data/phantoms/CREDIT.md).
"""

from __future__ import annotations

import argparse
import gzip
import json

import numpy as np
import pytest

from teleop.cli import classification as cli
from teleop.experiments.phantoms import (
    curve_to_xvf,
    iter_phantom_curves,
    load_compression_curve,
    load_recording,
    phantom_dir,
    phantom_study,
    specimen_of,
    stratified_folds,
)
from device.errors import DataFormatError

A1 = phantom_dir() / "EF10_0T" / "EF10_0T_A1.csv.gz"


@pytest.fixture(scope="module")
def all_curves():
    return list(iter_phantom_curves())


def test_loader_reads_a_real_file():
    c = load_compression_curve(A1)
    assert c.name == "EF10_0T_A1" and c.material == "EF10_0T" and specimen_of(c) == "A"
    assert c.metadata["Cylinder Diameter"] == "50mm" and c.metadata["Speed (mm/min)"] == "10"
    assert c.t.shape == c.compression.shape == c.load.shape and c.t.size > 1000
    # 20 mm of compression at 10 mm/min, 10 Hz sampling
    assert c.compression.max() == pytest.approx(0.020, abs=1e-5)
    assert np.median(np.diff(c.t)) == pytest.approx(0.1)
    t, x, v, f = curve_to_xvf(c)
    assert f[0] == 0.0 and np.median(v) == pytest.approx(10e-3 / 60, rel=0.01)


def test_all_190_curves_present(all_curves):
    assert len(all_curves) == 190
    mats = {c.material for c in all_curves}
    assert len(mats) == 19 and all(sum(c.material == m for c in all_curves) == 10 for m in mats)


def test_plain_csv_and_malformed_file_line_numbers(tmp_path):
    lines = gzip.decompress(A1.read_bytes()).decode().splitlines()
    plain = tmp_path / "EF10_0T_A1.csv"
    plain.write_text("\n".join(lines) + "\n")
    assert load_recording(plain).t.size == load_compression_curve(A1).t.size
    bad = list(lines)
    bad[11] = bad[11].replace(bad[11].split(",")[2], "oops")  # file line 12, Load column
    p = tmp_path / "EF10_0T_A9.csv.gz"
    p.write_bytes(gzip.compress(("\n".join(bad) + "\n").encode()))
    for load in (load_compression_curve, load_recording):
        with pytest.raises(DataFormatError, match=r"EF10_0T_A9.csv.gz:12: non-numeric value"):
            load(p)
    short = list(lines)
    short[20] = "1.0,2.0"
    p.write_bytes(gzip.compress(("\n".join(short) + "\n").encode()))
    with pytest.raises(DataFormatError, match=r":21: expected 7 columns, found 2"):
        load_recording(p)


def test_simple_recording_format(tmp_path):
    rng = np.random.default_rng(0)
    t = np.arange(200) * 0.01
    x = 0.01 + 1e-3 * (1 + np.sin(2 * t))
    f = 500 * (x - 0.01) + rng.normal(0, 0.01, t.size)
    body = "\n".join(f"{a:.6f},{b:.9f},{c:.6f}" for a, b, c in zip(t, x, f))
    p = tmp_path / "rec.csv"
    p.write_text("# palpate recording\n# source: unit test\nt,x,f\n" + body + "\n")
    r = load_recording(p)
    assert r.metadata["source"] == "unit test" and r.name == "rec"
    np.testing.assert_allclose(r.v, np.gradient(r.x, r.t))
    p.write_text("# only two columns\nt,x\n0,1\n1,2\n")
    with pytest.raises(DataFormatError, match=r"rec.csv:2: .*lacks column\(s\) \['f'\]"):
        load_recording(p)
    p.write_text("t,x,v,f\n0,1,0,0\n0.1,1,0,nan\n")
    with pytest.raises(DataFormatError, match=r"rec.csv:3: column 4 \('f'\) is not finite"):
        load_recording(p)
    # the phantom format is accepted too, tared
    ph = load_recording(A1)
    assert ph.f[0] == 0.0 and ph.metadata["format"] == "phantom"


def test_stratified_folds_are_balanced_and_seeded():
    y = np.repeat(np.arange(19), 10)
    a, b = stratified_folds(y, 5, seed=3), stratified_folds(y, 5, seed=3)
    np.testing.assert_array_equal(a, b)
    for k in range(5):
        assert np.all(np.bincount(y[a == k], minlength=19) == 2)


def test_run_phantoms_subset_writes_outputs(tmp_path):
    rep = phantom_study(tmp_path, materials=["EF10_0T", "EF10_100T", "EF50_0T"], folds=5, seed=1)
    for name in ("results.json", "summary.md", "phantom_library.json", "features.png",
                 "confusion_SBC_k_l_k_nl.png", "confusion_Full_k_l_k_nl.png", "k_l_distributions.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["n_curves"] == 30 and saved["n_classes"] == 3
    # three stiffness-distinct recipes (k_l ≈ 0.53, 4.4, 13.2 N/mm) are never confused
    assert rep["classification"]["SBC(k_l,k_nl)"]["accuracy"] == 1.0
    assert "Dawood" in (tmp_path / "summary.md").read_text()
    # damping is not identifiable at constant speed: the viscous fits say so
    assert all(any("nearly constant" in w for w in c["viscous_fits"]["linear"]["warnings"])
               for c in saved["curves"])


def test_full_phantom_accuracy(all_curves, tmp_path):
    """All 190 curves, default 0–10 mm window, x0 = 0, leave-one-out.

    Measured (docs/phantoms.md): BC(k_l) 98.4 %, BC(k_nl) 98.4 %, SBC
    98.4 %, full covariance 99.5 % (187, 187, 187, 189 of 190).  LOO is
    deterministic; the bounds leave 5–6 curves of slack for floating-point
    differences at near-tied decisions on other platforms.
    """
    rep = phantom_study(tmp_path, curves=all_curves, plots=False)
    acc = {k: v["accuracy"] for k, v in rep["classification"].items()}
    assert acc["SBC(k_l,k_nl)"] >= 0.95
    assert acc["BC(k_l)"] >= 0.95
    assert acc["Full(k_l,k_nl)"] >= 0.96
    # with the contact point known, k_nl is nearly a multiple of k_l:
    # k_nl / k_l ≈ 7 / (5 W²) for a nearly linear curve on [0, W]
    assert rep["mean_within_class_corr_k_l_k_nl"] > 0.95
    ratio = np.array([c["k_nl"] / c["k_l"] for c in rep["curves"]]) * 1e-6  # per mm²
    assert np.all(np.abs(ratio / (7 / (5 * 10.0**2)) - 1) < 0.05)


# --------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------


def _args(add, argv):
    return add(argparse.ArgumentParser()).parse_args(argv)


def test_cli_identify_phantom_and_json(tmp_path, capsys):
    out = tmp_path / "id.json"
    code = cli.run_identify(_args(cli.add_identify_arguments, [str(A1), "--window", "0,5", "--x0", "0",
                                                              "--json", str(out)]))
    assert code == 0
    data = json.loads(out.read_text())
    assert [r["model"] for r in data["results"]] == ["linear", "cubic"]
    text = capsys.readouterr().out
    assert "k_l" in text and "N/mm" in text and "nearly constant" in text


def test_cli_errors_are_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x,f\n0,0,zero\n0.1,0,1\n")
    assert cli.run_identify(_args(cli.add_identify_arguments, [str(bad)])) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("palpate identify: error:") and "bad.csv:2" in err[0]
    assert cli.run_identify(_args(cli.add_identify_arguments, [str(tmp_path / "nope.csv")])) == 2
    assert cli.run_classify(_args(cli.add_classify_arguments, [str(bad), str(bad)])) == 2
    assert "Traceback" not in capsys.readouterr().err


def test_cli_train_and_classify(tmp_path, capsys):
    rng = np.random.default_rng(2)
    rows = ["label,k_l [N/mm],k_nl [N/mm^3]"]
    for lab, m, s in (("soft", (0.5, 0.03), (0.02, 0.002)), ("hard", (4.0, 0.22), (0.1, 0.007))):
        rows += [f"{lab},{a:.5f},{b:.6f}" for a, b in rng.normal(m, s, (10, 2))]
    train = tmp_path / "train.csv"
    train.write_text("\n".join(rows) + "\n")
    lib = tmp_path / "lib.json"
    assert cli.run_train(_args(cli.add_train_arguments, [str(train), "--out", str(lib), "--source", "test"])) == 0
    # an identify JSON (SI units) is classified against the per-mm library
    idj = tmp_path / "id.json"
    cli.run_identify(_args(cli.add_identify_arguments, [str(A1), "--window", "0,5", "--x0", "0",
                                                       "--model", "linear-elastic", "--json", str(idj)]))
    idc = tmp_path / "idc.json"
    cli.run_identify(_args(cli.add_identify_arguments, [str(A1), "--window", "0,5", "--x0", "0",
                                                       "--model", "cubic-elastic", "--json", str(idc)]))
    merged = json.loads(idj.read_text())
    merged["results"] += json.loads(idc.read_text())["results"]
    idj.write_text(json.dumps(merged))
    out = tmp_path / "pred.json"
    capsys.readouterr()
    assert cli.run_classify(_args(cli.add_classify_arguments, [str(lib), str(idj), "--json", str(out)])) == 0
    pred = json.loads(out.read_text())["predictions"]
    assert pred[0]["prediction"] == "hard"  # EF10_0T: k_l ≈ 3.9 N/mm
    assert cli.run_classify(_args(cli.add_classify_arguments, [str(lib), str(train)])) == 0
    assert "accuracy: 100.0 %" in capsys.readouterr().out
