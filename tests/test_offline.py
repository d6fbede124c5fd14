"""palpate observe: the documented CSV format, round trip, bad rows."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from device.errors import DataFormatError
from device.models.by_name import make_model
from estimation.observers.interface import make_observer
from estimation.offline import OUT_COLUMNS, JointLog, read_joint_csv, run_offline, write_joint_csv
from teleop.experiments.trials import CASES, simulate_trial
from teleop.cli import main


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
