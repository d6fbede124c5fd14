"""palpate observe: the documented CSV format, round trip, bad rows, the model's parameter set (--params)."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from device.errors import DataFormatError
from device.models.by_name import make_model
from estimation.observers.interface import make_observer
from estimation.offline import ESTIMATE_COLUMNS, JointLog, run_offline
from teleop.experiments.trials import CASES, simulate_trial
from teleop.cli import main
from teleop.cli.observe import OUT_COLUMNS, read_joint_csv, write_joint_csv


@pytest.fixture(scope="module")
def trial():
    return simulate_trial(CASES["quantised"], seed=31, duration=1.5)


def test_observe_cli_round_trips_the_documented_format(tmp_path, trial):
    src = write_joint_csv(tmp_path / "in.csv", JointLog(trial.t, trial.q, trial.tau))
    log = read_joint_csv(src)
    assert np.array_equal(log.q, trial.q) and np.array_equal(log.tau, trial.tau)  # repr() keeps every bit
    out = tmp_path / "out.csv"
    assert main(["observe", str(src), "--observer", "fto", "-o", str(out)]) == 0
    with open(out) as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == OUT_COLUMNS
    data = np.array([[float(x) for x in r] for r in rows[1:]])
    # the online loop: update(q_k, tau_{k-1}) with the same model
    obs = make_observer("fto", make_model("rigid"), trial.dt)
    online = []
    tau_prev = np.zeros(3)
    for k in range(trial.t.size):
        est = obs.update(trial.q[k], tau_prev)
        online.append(np.r_[est.qd, est.tau_e, est.v, est.f, int(est.flags)])
        tau_prev = trial.tau[k]
    # equal to float tolerance (the offline dt is the median spacing of the logged t)
    assert np.allclose(data[:, 7:], np.array(online), rtol=1e-9, atol=1e-9)
    assert np.array_equal(data[:, :7], np.column_stack([trial.t, trial.q, trial.tau]))


@pytest.mark.parametrize("observer", ["eso", "kalman", "momentum"])
def test_every_observer_runs_offline(trial, observer):
    out = run_offline(JointLog(trial.t, trial.q, trial.tau), observer)
    assert out.shape == (trial.t.size, 13) and np.all(np.isfinite(out))


def _write(path, lines):
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize(
    "lines, message",
    [
        (["t,q1,q2,q3,tau1,tau2,tau3", "0,0,0.4,-1.5,0,0,0", "0.001,0,nan,-1.5,0,0,0"], r":3: non-finite value in column\(s\) q2"),
        (["t,q1,q2,q3,tau1,tau2,tau3", "0.001,0,0.4,-1.5,0,0,0", "0.001,0,0.4,-1.5,0,0,0"], r":3: time 0.001 s does not increase"),
        (["t,q1,q2,q3,tau1,tau2,tau3", "0,0,0.4,-1.5,0,0,0", "0.001,0,0.4,-1.5,0,0"], r":3: 6 columns, the header has 7"),
        (["t,q1,q2,q3,tau1,tau2", "0,0,0.4,-1.5,0,0"], r":1: header lacks column\(s\) tau3"),
        (["t,q1,q2,q3,tau1,tau2,tau3", "0,0,0.4,-1.5,0,0,x"], r":2: non-numeric"),
        ([""], "empty file|header lacks"),
    ],
)
def test_bad_rows_name_the_line(tmp_path, lines, message):
    path = _write(tmp_path / "bad.csv", lines)
    with pytest.raises(DataFormatError, match=message):
        read_joint_csv(path)


def test_cli_reports_bad_input_without_a_traceback(tmp_path, capsys):
    path = _write(tmp_path / "bad.csv", ["t,q1,q2,q3,tau1,tau2,tau3", "0,0,0.4,-1.5,0,0,0", "0.001,inf,0.4,-1.5,0,0,0"])
    assert main(["observe", str(path), "-o", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err
    assert "bad.csv:3" in err and "Traceback" not in err


def _read_estimates(path):
    with open(path) as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == OUT_COLUMNS
    return np.array([[float(x) for x in r] for r in rows[1:]])


def test_run_offline_takes_arrays_and_a_model(trial):
    """A model object or its name give the same estimates; the columns are ESTIMATE_COLUMNS."""
    log = JointLog(trial.t, trial.q, trial.tau)
    by_name = run_offline(log, "fto", "rigid", dt=trial.dt)
    by_model = run_offline(log, "fto", make_model("rigid"), dt=trial.dt)
    assert by_name.shape == (trial.t.size, len(ESTIMATE_COLUMNS))
    assert np.array_equal(by_name, by_model)


def test_observe_paper_model_defaults_to_the_simulator_parameters(tmp_path, trial, capsys):
    """--model paper without --params is --params sim (bit-identical output), and the log line says so."""
    src = write_joint_csv(tmp_path / "in.csv", JointLog(trial.t, trial.q, trial.tau))
    default, sim = tmp_path / "default.csv", tmp_path / "sim.csv"
    assert main(["observe", str(src), "--model", "paper", "-o", str(default)]) == 0
    line = capsys.readouterr().out
    assert "paper model, parameters sim" in line
    assert main(["observe", str(src), "--model", "paper", "--params", "sim", "-o", str(sim)]) == 0
    assert np.array_equal(_read_estimates(default), _read_estimates(sim))
    expected = run_offline(JointLog(trial.t, trial.q, trial.tau), "fto", make_model("paper", params="sim"), trial.dt)
    assert np.allclose(_read_estimates(sim)[:, 7:], expected, rtol=1e-9, atol=1e-9)


def test_observe_params_table_a1_changes_the_model(tmp_path, trial, capsys):
    """--params table-a1 runs the paper's Table A1 π: named in the log line, and the force estimate differs."""
    src = write_joint_csv(tmp_path / "in.csv", JointLog(trial.t, trial.q, trial.tau))
    a1, sim = tmp_path / "a1.csv", tmp_path / "sim.csv"
    assert main(["observe", str(src), "--model", "paper", "--params", "table-a1", "-o", str(a1)]) == 0
    assert "paper model, parameters table-a1" in capsys.readouterr().out
    assert main(["observe", str(src), "--model", "paper", "--params", "sim", "-o", str(sim)]) == 0
    f_a1, f_sim = _read_estimates(a1)[:, 16:19], _read_estimates(sim)[:, 16:19]
    # the two parameter sets describe different arms: on this trial the estimates are ~0.2 N apart (median)
    assert np.median(np.abs(f_a1 - f_sim)) > 0.05


def test_observe_help_states_the_params_default(capsys):
    with pytest.raises(SystemExit):
        main(["observe", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "table-a1" in out and "Default: sim for the paper model" in out


@pytest.mark.parametrize("model, params, message", [
    ("rigid", "table-a1", "belongs to the paper model"),
    ("paper", "no-such-file.json", "neither table-a1 nor sim"),
])
def test_observe_rejects_a_wrong_params_choice(tmp_path, trial, capsys, model, params, message):
    src = write_joint_csv(tmp_path / "in.csv", JointLog(trial.t, trial.q, trial.tau))
    assert main(["observe", str(src), "--model", model, "--params", params, "-o", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
