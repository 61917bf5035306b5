"""Tests of mapping.study.experiments and the dataset / experiments commands (miniature runs)."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from mapping.cli import main
from mapping.core.errors import ConfigError
from mapping.evaluation.trajectory_metrics import (
    GateCounts,
    ate_rmse,
    final_error,
    gate_counts,
    gate_precision_recall,
    iae,
    landmark_map_rmse,
)
from mapping.study import experiments as ex
from sim_lidar.landmarks import load_trial


def test_trial_seeds_are_distinct_and_reproducible():
    a = ex.trial_seed("E1", 2, 5).generate_state(4)
    b = ex.trial_seed("E1", 2, 5).generate_state(4)
    np.testing.assert_array_equal(a, b)
    others = [ex.trial_seed(e, p, t).generate_state(4) for e, p, t in (("E2", 2, 5), ("E1", 3, 5), ("E1", 2, 6))]
    assert all(not np.array_equal(a, o) for o in others)
    with pytest.raises(ConfigError):
        ex.trial_seed("E9", 0, 0)


def test_experiment_grids():
    assert ex.EXPERIMENTS["E1"].values == tuple(range(10))
    assert ex.EXPERIMENTS["E2"].values[0] == 4 and ex.EXPERIMENTS["E2"].values[-1] == 30
    assert ex.EXPERIMENTS["E3"].values[0] == 5 and ex.EXPERIMENTS["E3"].values[-1] == 50
    cfg = ex.EXPERIMENTS["E2"].config(12)
    assert (cfg.n_landmarks, cfg.n_moving, cfg.n_waypoints) == (12, 3, 20)
    assert ex.point_indices("E3", 3) == [0, 4, 9]


@pytest.mark.parametrize("name", list(ex.EXPERIMENTS))
def test_three_trial_miniature_of_each_experiment(name):
    tasks = ex.tasks_for([name], 3, max_points=2)
    rows = ex.run_tasks(tasks, jobs=1)
    exp = ex.EXPERIMENTS[name]
    assert len(rows) == len(tasks) * len(exp.methods)
    summary = ex.summarise(rows)
    assert len(summary) == 2 * len(exp.methods)
    for s in summary:
        assert s["trials"] == 3 and s["failures"] == 0
        assert np.isfinite(s["mean_iae"]) and s["mean_iae"] > 0
        assert s["mean_ms_per_step"] > 0
        if s["method"] != "conventional":
            assert 0.0 <= s["win_rate_vs_conventional"] <= 1.0


def test_results_do_not_depend_on_the_job_count():
    tasks = ex.tasks_for(["E1"], 2, max_points=2)
    one = ex.run_tasks(tasks, jobs=1)
    two = ex.run_tasks(tasks, jobs=2)
    for a, b in zip(one, two, strict=True):
        assert (a["experiment"], a["value"], a["trial"], a["method"]) == (
            b["experiment"],
            b["value"],
            b["trial"],
            b["method"],
        )
        assert a["iae"] == b["iae"] and a["ate_m"] == b["ate_m"]


def test_acceptance_logic():
    summary = [
        {"experiment": "E1", "value": 0, "method": "proposed", "mean_iae": 9.0},
        {"experiment": "E1", "value": 0, "method": "conventional", "mean_iae": 4.0},
        {"experiment": "E1", "value": 2, "method": "proposed", "mean_iae": 5.0},
        {"experiment": "E1", "value": 2, "method": "conventional", "mean_iae": 50.0},
        {"experiment": "E1", "value": 3, "method": "proposed", "mean_iae": 60.0},
        {"experiment": "E1", "value": 3, "method": "conventional", "mean_iae": 50.0},
    ]
    acc = ex.acceptance(summary)
    assert [(a["value"], a["passed"]) for a in acc] == [(2, True), (3, False)]  # N_d = 0 is not checked


def test_metrics_on_known_trajectories():
    t = np.arange(5) * 0.5
    true = np.zeros((5, 3))
    est = true.copy()
    est[:, 0] = [0.0, 1.0, 1.0, 1.0, 0.0]
    assert iae(t, est, true) == pytest.approx(0.5 * (0.5 + 1 + 1 + 0.5))
    assert ate_rmse(est, true) == pytest.approx(np.sqrt(3 / 5))
    assert final_error(est, true) == 0.0
    assert landmark_map_rmse([[0, 0], [np.nan, np.nan], [3, 4]], [[0, 0], [1, 1], [0, 0]]) == pytest.approx(
        np.sqrt(25 / 2)
    )
    assert landmark_map_rmse([[0, 0], [3, 4]], [[0, 0], [0, 0]], keep=[True, False]) == 0.0
    p, r = gate_precision_recall([True, True, False, False], [True, False, True, True])
    assert (p, r) == (0.5, pytest.approx(1 / 3))
    with pytest.raises(ConfigError):
        iae(t[:3], est, true)


def test_gate_counts_pool_and_match_precision_recall():
    rng = np.random.default_rng(4)
    runs = []
    for n in (500, 300):
        flagged, moving, judged = rng.random(n) < 0.3, rng.random(n) < 0.2, rng.random(n) < 0.9
        runs.append((flagged, moving, judged))
    c = [gate_counts(*r) for r in runs]
    f, m, j = (np.concatenate(parts) for parts in zip(*runs, strict=True))
    pooled = GateCounts.pooled(c)
    assert pooled == c[0] + c[1] == gate_counts(f, m, j)
    assert pooled.tp + pooled.fp + pooled.fn + pooled.tn == int(j.sum())
    assert (pooled.precision, pooled.recall) == gate_precision_recall(f, m, j)
    assert pooled.recall == np.sum(f & m & j) / np.sum(m & j)  # pooled counts, not a mean of per-run ratios
    assert pooled.false_positive_rate == np.sum(f & ~m & j) / np.sum(~m & j)
    assert GateCounts.pooled([]) == GateCounts() and np.isnan(GateCounts().recall)


def test_evaluate_gates_pools_the_gate_counts_of_its_seeds(monkeypatch):
    from mapping.commands import evaluate_gates as eg

    rng = np.random.default_rng(8)
    truth = {s: rng.integers(-1, 3, size=(40, 30)) for s in range(3)}  # NO_RETURN -1, static 0, movers 1..2
    flags = {s: rng.random((40, 30)) < 0.4 for s in range(3)}

    def fake_seed(job):
        _, seed, _, gates = job
        c = gate_counts(flags[seed], truth[seed] > 0, judged=truth[seed] >= 0)
        return {
            g: {"ate_rmse_m": 0.1 + seed, "gate_counts": c, "ms_per_scan_median": 1.0, "ms_stage_median": [1.0] * 3}
            for g in gates
        }

    monkeypatch.setattr(eg, "_one_seed", fake_seed)
    summary = eg.evaluate("lab.png", 3, 5.0, 30, 1, 1.0, "random_walk", ("euclidean",), workers=1)
    f = np.concatenate([flags[s].ravel() for s in range(3)])
    t = np.concatenate([truth[s].ravel() for s in range(3)])
    # the figures evaluate-gates prints: pooled recall of mover beams and false-positive rate of static beams
    assert summary["euclidean"]["recall"] == gate_precision_recall(f, t > 0, judged=t >= 0)[1]
    assert summary["euclidean"]["recall"] == np.sum(f & (t > 0)) / np.sum(t > 0)
    assert summary["euclidean"]["false_positive_rate"] == np.sum(f & (t == 0)) / np.sum(t == 0)
    assert summary["euclidean"]["ate_rmse_m_per_seed"] == [0.1, 1.1, 2.1]


def test_dataset_command_round_trip(tmp_path):
    out = tmp_path / "ds"
    rc = main(["dataset", "--out", str(out), "--trials", "2", "--waypoints", "5", "--landmarks", "4", "--moving", "1"])
    assert rc == 0
    files = sorted(out.glob("trial_*.npz"))
    assert len(files) == 2
    tr = load_trial(files[1])
    assert tr.config.n_landmarks == 4 and tr.moving.sum() == 1
    assert (out / "dataset.json").exists()


def test_dataset_command_rejects_bad_parameters(tmp_path, capsys):
    assert main(["dataset", "--out", str(tmp_path), "--trials", "1", "--landmarks", "2", "--moving", "3"]) == 2
    err = capsys.readouterr().err.strip()
    assert "n_moving" in err and "\n" not in err
    assert main(["dataset", "--out", str(tmp_path), "--trials", "1", "--sigma-range", "-1"]) == 2
    assert main(["dataset", "--out", str(tmp_path), "--trials", "1", "--waypoints", "0"]) == 2


def test_experiments_command_writes_outputs(tmp_path):
    out = tmp_path / "exp"
    rc = main(
        ["experiments", "--out", str(out), "--trials", "2", "--jobs", "1", "--max-points", "2",
         "--experiments", "E1", "E4", "--circling-seeds", "1"]
    )  # fmt: skip
    assert rc == 0
    with open(out / "summary.csv") as fh:
        rows = list(csv.DictReader(fh))
    methods = {"conventional", "chi2", "proposed", "adaptive", "ekf"}
    assert {r["method"] for r in rows if r["experiment"] == "E1"} == methods
    assert {"mean_iae", "ci95_iae", "mean_ate_m", "win_rate_vs_conventional", "mean_ms_per_step"} <= set(rows[0])
    for name in ("E1.png", "E4.png", "report.md", "trials.csv", "config.json"):
        assert (out / name).stat().st_size > 0
    text = (out / "report.md").read_text()
    assert "Fig. 3" in text and "Acceptance" in text
