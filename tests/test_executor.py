"""Studies on an executor: local processes or a Dask cluster give the same results bit for bit.

The cluster is a ``distributed.LocalCluster`` of two worker processes (one thread each) on 127.0.0.1 at a free
port, closed at the end of the module.  Every run here is short: few, short trials.
"""

from __future__ import annotations

import json

import pytest

from device.errors import ConfigError
from teleop.cli import main
from teleop.experiments import executor as executor_module
from teleop.experiments.executor import open_executor, parse_executor
from teleop.experiments.observers import compare
from teleop.experiments.paper import experiment
from teleop.transport.session import free_port

#: fields that measure this run rather than compute a result: excluded from the bit-for-bit comparison
RUN_FIELDS = {"created", "wall_time_s", "jobs", "executor", "us_per_update"}


def _without_run_fields(doc):
    if isinstance(doc, dict):
        return {k: _without_run_fields(v) for k, v in doc.items() if k not in RUN_FIELDS}
    if isinstance(doc, list):
        return [_without_run_fields(v) for v in doc]
    return doc


@pytest.fixture(scope="module")
def dask_executor():
    import distributed   # in the test extra (pyproject.toml): these tests run wherever the README's test command does

    port = free_port()
    cluster = distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None,
                                       host="127.0.0.1", scheduler_port=port, silence_logs=40)
    try:
        yield f"dask://127.0.0.1:{port}"
    finally:
        cluster.close()


def _square(x):
    return x * x


def test_executor_spellings():
    assert parse_executor("local") is None
    assert parse_executor("dask://127.0.0.1:8786") == "tcp://127.0.0.1:8786"
    assert parse_executor("dask://scheduler.example:8786") == "tcp://scheduler.example:8786"
    for bad in ("dask://127.0.0.1", "dask://:8786", "dask://host:0", "dask://host:http", "spark://host:7077", "Local", ""):
        with pytest.raises(ConfigError, match=r"--executor .*expected 'local' or 'dask://HOST:PORT'"):
            parse_executor(bad)
    with pytest.raises(ConfigError, match="--jobs"), open_executor("local", jobs=-1):
        pass


def test_every_executor_maps_in_order(dask_executor):
    items = list(range(40))
    for spec, jobs in (("local", 1), ("local", 2), (dask_executor, None)):
        with open_executor(spec, jobs) as ex:
            assert list(ex.map(_square, items)) == [x * x for x in items], spec
            assert ex.workers == (jobs or 2)


def test_experiment_on_dask_equals_the_local_run_bit_for_bit(tmp_path, dask_executor, capsys):
    args = ["--materials", "ecoflex-gel", "dragon-skin-30", "--trials", "2", "--seed", "3", "--quiet", "--twin-runs", "2"]
    local = experiment(tmp_path / "local", materials=["ecoflex-gel", "dragon-skin-30"], trials=2, seed=3, jobs=1,
                       progress=False, twin=2)
    assert main(["experiment", *args, "--out", str(tmp_path / "dask"), "--executor", dask_executor]) == 0
    assert dask_executor in capsys.readouterr().out          # the summary line says where it ran
    remote = json.loads((tmp_path / "dask" / "results.json").read_text())
    assert local["analysis"]["n_trials"] == 8 and remote["executor"].startswith(dask_executor)
    assert _without_run_fields(remote) == _without_run_fields(json.loads(json.dumps(local)))
    for name in ("trials.csv", "tissue_library.json"):
        assert (tmp_path / "dask" / name).read_bytes() == (tmp_path / "local" / name).read_bytes(), name


def test_compare_observers_on_dask_equals_the_local_run_bit_for_bit(tmp_path, dask_executor):
    kw = {"trials_per_case": 1, "tuning_trials": 1, "cases": ["quantised"], "duration": 1.5, "seed": 2, "progress": False,
          "knob_points": 3}
    local = compare(tmp_path / "local", jobs=1, **kw)
    remote = compare(tmp_path / "dask", executor=dask_executor, **kw)
    assert local["executor"] == "local, 1 process" and remote["executor"].startswith(dask_executor)
    a, b = _without_run_fields(local), _without_run_fields(remote)
    assert set(a["results"]) == {"quantised"} and len(a["tuning"]["eso"]["grid"]) == 3
    assert a == b
    # the excluded timings are the only difference, and they are measured, not copied
    assert {name: m["us_per_update"] > 0 for name, m in remote["results"]["quantised"].items()} == \
        dict.fromkeys(local["results"]["quantised"], True)


def test_an_unreachable_scheduler_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(executor_module, "CONNECT_TIMEOUT", 2.0)   # a hang guard: nothing listens there
    spec = f"dask://127.0.0.1:{free_port()}"
    assert main(["compare-observers", "--out", str(tmp_path), "--executor", spec, "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("palpate compare-observers: error: --executor " + spec) and "no Dask scheduler" in err
    assert "\n" not in err and "Traceback" not in err
    assert main(["experiment", "--out", str(tmp_path), "--executor", "dask:/host:8786", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("palpate experiment: error: --executor 'dask:/host:8786': expected 'local' or 'dask://HOST:PORT' "
                   "(the Dask scheduler's host and port, e.g. dask://127.0.0.1:8786)")
