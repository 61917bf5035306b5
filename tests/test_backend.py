"""mapping.study.backend: the Dask backend gives the local backend's results bit for bit; errors are one line."""

from __future__ import annotations

import csv
import math
import sys

import pytest

from mapping.cli import main
from mapping.core.errors import ConfigError, TrialError
from mapping.study import experiments as ex
from mapping.study.backend import DASK_INSTALL, map_trials

TIMING = {"ms_per_step", "mean_ms_per_step", "median_ms_per_step"}  # measured, so they differ between runs


def _untimed(rows: list[dict]) -> list[dict]:
    """The rows without their timing fields; NaN as a string so that equal rows compare equal."""
    nan = lambda v: "nan" if isinstance(v, float) and math.isnan(v) else v  # noqa: E731
    return [{k: nan(v) for k, v in r.items() if k not in TIMING} for r in rows]


def _csv(path) -> list[dict]:
    with open(path) as fh:
        return _untimed(list(csv.DictReader(fh)))


@pytest.fixture(scope="module")
def scheduler():
    """The address of a 2-worker LocalCluster, as a remote scheduler would be given with --scheduler."""
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        yield cluster.scheduler_address


def test_a_local_cluster_gives_the_local_rows_bit_for_bit():
    pytest.importorskip("dask.distributed")
    tasks = ex.tasks_for(["E1"], 2, seed=5, max_points=2)
    local = ex.run_tasks(tasks, jobs=1)
    dask = ex.run_tasks(tasks, jobs=2, backend="dask")  # starts and stops its own 2-worker LocalCluster
    assert len(dask) == len(tasks) * len(ex.EXPERIMENTS["E1"].methods)
    assert _untimed(dask) == _untimed(local)  # floats compared exactly, in task order
    assert {r["method"] for r in dask} >= {"chi2", "proposed", "conventional"}


def test_experiments_on_a_scheduler_write_the_local_summary(tmp_path, scheduler):
    common = ["--trials", "2", "--experiments", "E1", "--seed", "5", "--max-points", "3", "--circling-seeds", "1"]
    assert main(["experiments", "--out", str(tmp_path / "local"), "--jobs", "2", *common]) == 0
    argv = ["experiments", "--out", str(tmp_path / "dask"), "--backend", "dask", "--scheduler", scheduler, *common]
    assert main(argv) == 0
    for name in ("summary.csv", "trials.csv"):
        local, dask = _csv(tmp_path / "local" / name), _csv(tmp_path / "dask" / name)
        assert len(local) > 0 and dask == local
    assert "chi2" in {r["method"] for r in _csv(tmp_path / "dask" / "summary.csv")}
    assert f"--scheduler {scheduler}" in (tmp_path / "dask" / "report.md").read_text()


def test_results_come_back_in_task_order(scheduler):
    values = [float(v) for v in range(40, 0, -1)]
    seen = []
    out = map_trials(math.sqrt, values, backend="dask", scheduler=scheduler, on_result=lambda i, r: seen.append(i))
    assert out == [math.sqrt(v) for v in values]
    assert sorted(seen) == list(range(len(values)))


@pytest.mark.parametrize(("backend", "workers"), [("local", 1), ("local", 2), ("dask", None)])
def test_a_failing_trial_is_a_one_line_error(backend, workers, request):
    address = request.getfixturevalue("scheduler") if backend == "dask" else None
    with pytest.raises(TrialError) as exc:
        map_trials(math.sqrt, [4.0, 1.0, -1.0, 9.0], backend=backend, scheduler=address, workers=workers)
    text = str(exc.value)
    assert "\n" not in text and "trial 2 (-1.0)" in text and "ValueError" in text


def test_missing_dask_asks_for_the_extra(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "dask", None)  # import dask now raises ImportError
    with pytest.raises(ConfigError, match=DASK_INSTALL.replace("[", r"\[").replace("]", r"\]")):
        map_trials(math.sqrt, [1.0], backend="dask")
    argv = ["experiments", "--out", str(tmp_path), "--trials", "1", "--experiments", "E1", "--backend", "dask"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pip install 'euclid-slam[dask]'" in err


def test_bad_backend_options():
    with pytest.raises(ConfigError, match="backend"):
        map_trials(math.sqrt, [1.0], backend="spark")
    with pytest.raises(ConfigError, match="needs backend 'dask'"):
        map_trials(math.sqrt, [1.0], backend="local", scheduler="tcp://127.0.0.1:8786")
    with pytest.raises(ConfigError, match="workers=0"):
        map_trials(math.sqrt, [1.0], workers=0)
