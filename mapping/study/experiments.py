"""The paper's four landmark experiments (sec. V-D to V-G): definitions, trials and summaries.

No file or terminal I/O here: :mod:`mapping.commands.run_experiments` writes the outputs.

Experiments (:data:`EXPERIMENTS`; every point is ``trials`` independent trials):

- **E1** moving landmarks: ``N = 10``, ``M = 20``, ``N_d = 0..9`` (paper Fig. 6).
- **E2** landmarks: ``N_d = 3``, ``M = 20``, ``N = 4..30`` in steps of 2 (paper Fig. 7).
- **E3** waypoints: ``N = 10``, ``N_d = 3``, ``M = 5..50`` in steps of 5 (paper Fig. 8).
- **E4** time per step: ``N = 10``, ``M = 20``, ``N_d = 0..9``, conventional and proposed only
  (paper Fig. 10). The wall time of each filter's whole loop divided by its number of steps.

Every method runs on the same generated trial; a trial's data comes from
``numpy.random.SeedSequence([seed, experiment, point, trial])``, so results do not depend on the
backend (local process pool or Dask), the number of workers or the order in which trials finish.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from mapping.core.errors import ConfigError
from mapping.estimation.gate import MOVING, STATIC
from mapping.evaluation.trajectory_metrics import ate_rmse, final_error, gate_precision_recall, iae, landmark_map_rmse
from mapping.study.backend import map_trials
from mapping.study.landmark_slam import METHODS, SlamConfig, run_filter
from sim_lidar.landmarks import LandmarkDatasetConfig, LandmarkTrial, generate_trial

__all__ = [
    "EXPERIMENTS",
    "Experiment",
    "TrialTask",
    "acceptance",
    "circling_case",
    "evaluate_trial",
    "point_indices",
    "run_task",
    "run_tasks",
    "summarise",
    "tasks_for",
    "trial_seed",
]


@dataclass(frozen=True)
class Experiment:
    """One experiment: a dataset parameter swept over ``values`` with the others fixed."""

    name: str
    parameter: str  # a LandmarkDatasetConfig field
    values: tuple[int, ...]
    fixed: dict = field(default_factory=dict)  # other LandmarkDatasetConfig fields
    methods: tuple[str, ...] = METHODS
    label: str = ""  # axis label of the swept parameter
    title: str = ""

    def config(self, value: int, base: LandmarkDatasetConfig | None = None) -> LandmarkDatasetConfig:
        """The dataset config of the point ``value``."""
        base = base or LandmarkDatasetConfig()
        return replace(base, **self.fixed, **{self.parameter: value})


EXPERIMENTS: dict[str, Experiment] = {
    "E1": Experiment(
        "E1", "n_moving", tuple(range(0, 10)), {"n_landmarks": 10, "n_waypoints": 20},
        label="moving landmarks N_d", title="E1: error vs moving landmarks (N = 10, M = 20)",
    ),
    "E2": Experiment(
        "E2", "n_landmarks", tuple(range(4, 31, 2)), {"n_moving": 3, "n_waypoints": 20},
        label="landmarks N", title="E2: error vs landmarks (N_d = 3, M = 20)",
    ),
    "E3": Experiment(
        "E3", "n_waypoints", tuple(range(5, 51, 5)), {"n_landmarks": 10, "n_moving": 3},
        label="waypoints M", title="E3: error vs waypoints (N = 10, N_d = 3)",
    ),
    "E4": Experiment(
        "E4", "n_moving", tuple(range(0, 10)), {"n_landmarks": 10, "n_waypoints": 20},
        methods=("conventional", "proposed"), label="moving landmarks N_d",
        title="E4: time per step vs moving landmarks (N = 10, M = 20)",
    ),
}  # fmt: skip
_ORDER = tuple(EXPERIMENTS)


@dataclass(frozen=True)
class TrialTask:
    """One trial of one experiment point."""

    experiment: str
    point: int  # index into Experiment.values
    trial: int
    seed: int = 0  # base seed of the whole study


def trial_seed(experiment: str, point: int, trial: int, seed: int = 0) -> np.random.SeedSequence:
    """The seed sequence of a trial: ``SeedSequence([seed, experiment index, point, trial])``."""
    if experiment not in EXPERIMENTS:
        raise ConfigError(f"experiment={experiment!r}: choose from {', '.join(EXPERIMENTS)}")
    return np.random.SeedSequence([int(seed), _ORDER.index(experiment), int(point), int(trial)])


def point_indices(name: str, max_points: int | None = None) -> list[int]:
    """Indices of the experiment's points, or at most ``max_points`` evenly spaced ones (ends kept)."""
    n = len(EXPERIMENTS[name].values)
    if max_points is None or max_points >= n:
        return list(range(n))
    if max_points < 1:
        raise ConfigError(f"max_points={max_points}: must be at least 1")
    return sorted({round(float(i)) for i in np.linspace(0, n - 1, max_points)})


def tasks_for(names: Sequence[str], trials: int, seed: int = 0, max_points: int | None = None) -> list[TrialTask]:
    """Every trial of the named experiments, in a fixed order (``max_points``: see :func:`point_indices`)."""
    if trials < 1:
        raise ConfigError(f"trials={trials}: must be at least 1")
    out = []
    for name in names:
        if name not in EXPERIMENTS:
            raise ConfigError(f"experiment {name!r}: choose from {', '.join(EXPERIMENTS)}")
        for p in point_indices(name, max_points):
            out.extend(TrialTask(name, p, t, seed) for t in range(trials))
    return out


def _observation_scores(trial: LandmarkTrial, labels: np.ndarray) -> tuple[float, float]:
    """Gate precision/recall on moving landmarks over judged observations (STATIC or MOVING labels)."""
    judged = (labels == STATIC) | (labels == MOVING)
    return gate_precision_recall(labels == MOVING, trial.moving[None, :], judged)


def evaluate_trial(
    trial: LandmarkTrial, methods: Iterable[str] = METHODS, slam: SlamConfig | None = None
) -> list[dict]:
    """Run every method on ``trial`` and score it against the truth.

    Returns one row per method: ``iae`` (m s), ``ate_m``, ``final_m``, ``map_rmse_m`` (final
    estimates of static landmarks in the map), ``movers_in_map`` (moving landmarks in the final
    state), ``gate_precision``, ``gate_recall``, ``ms_per_step``, ``steps``, ``failed_step``.
    """
    slam = slam or SlamConfig(
        sigma_x=trial.config.sigma_x,
        sigma_y=trial.config.sigma_y,
        sigma_theta=trial.config.sigma_theta,
        sigma_range=trial.config.sigma_range,
        sigma_bearing=trial.config.sigma_bearing,
    )
    rows = []
    true_final = trial.landmarks[-1]
    for method in methods:
        run = run_filter(trial.odometry, trial.ranges, trial.bearings, method, trial.poses[0], slam)
        prec, rec = _observation_scores(trial, run.labels)
        in_map = np.all(np.isfinite(run.landmarks), axis=1)
        rows.append(
            {
                "method": method,
                "iae": iae(trial.times, run.poses, trial.poses),
                "ate_m": ate_rmse(run.poses, trial.poses),
                "final_m": final_error(run.poses, trial.poses),
                "map_rmse_m": landmark_map_rmse(run.landmarks, true_final, ~trial.moving),
                "movers_in_map": int(np.sum(in_map & trial.moving)),
                "gate_precision": prec,
                "gate_recall": rec,
                "ms_per_step": run.ms_per_step,
                "steps": trial.n_steps,
                "failed_step": run.failed_step,
            }
        )
    return rows


def run_task(task: TrialTask) -> list[dict]:
    """Generate the task's trial and evaluate the experiment's methods on it."""
    exp = EXPERIMENTS[task.experiment]
    value = exp.values[task.point]
    ss = trial_seed(task.experiment, task.point, task.trial, task.seed)
    trial = generate_trial(exp.config(value), np.random.default_rng(ss), seed=int(ss.generate_state(1)[0]))
    rows = evaluate_trial(trial, exp.methods)
    for r in rows:
        r.update(experiment=task.experiment, parameter=exp.parameter, value=value, trial=task.trial)
    return rows


def _warm_up() -> None:
    """Load the compiled kernels once per worker process (local pool: in the parent, before it forks)."""
    exp = EXPERIMENTS["E1"]
    cfg = replace(exp.config(1), n_waypoints=3, n_landmarks=2)
    trial = generate_trial(cfg, np.random.default_rng(0))
    evaluate_trial(trial)


def run_tasks(
    tasks: Sequence[TrialTask],
    jobs: int | None = None,
    progress: Callable[[int], None] | None = None,
    backend: str = "local",
    scheduler: str | None = None,
) -> list[dict]:
    """Run ``tasks`` on ``backend`` (:func:`mapping.study.backend.map_trials`) and return their rows in task order.

    ``jobs``: worker processes of the local pool or of the Dask LocalCluster (default: all
    cores); ``scheduler``: a Dask scheduler's address. ``progress(n)`` is called with the number
    of tasks just finished. The rows do not depend on the backend or ``jobs`` apart from the
    measured times.
    """
    results = map_trials(
        run_task, tasks, backend=backend, scheduler=scheduler, workers=jobs, progress=progress, setup=_warm_up
    )
    return [r for rows in results for r in rows]


def _ci95(v: np.ndarray) -> float:
    if v.size < 2:
        return float("nan")
    return float(1.96 * np.std(v, ddof=1) / math.sqrt(v.size))


def summarise(rows: Sequence[dict]) -> list[dict]:
    """One summary row per (experiment, value, method).

    ``mean_iae`` and ``ci95_iae`` (normal approximation, 1.96 standard errors) over the trials
    that did not diverge; ``win_rate_vs_conventional`` (``win_rate_vs_chi2``) is the fraction of
    trials in which the method's IAE is below the conventional UKF's (the chi-square gated UKF's)
    on the same data, NaN for the reference itself or where it did not run; ``failures`` counts
    diverged filters.
    """
    by_key: dict[tuple, list[dict]] = {}
    for r in rows:
        by_key.setdefault((r["experiment"], r["value"], r["method"]), []).append(r)
    ref = {
        m: {(r["experiment"], r["value"], r["trial"]): r["iae"] for r in rows if r["method"] == m}
        for m in ("conventional", "chi2")
    }

    def win_rate(rs: list[dict], method: str, against: str) -> float:
        base = ref[against]
        wins = [
            r["iae"] < base[(r["experiment"], r["value"], r["trial"])]
            for r in rs
            if (r["experiment"], r["value"], r["trial"]) in base and np.isfinite(r["iae"])
        ]
        return float(np.mean(wins)) if method != against and wins else float("nan")

    out = []
    for (exp, value, method), rs in by_key.items():
        iae_v = np.array([r["iae"] for r in rs], dtype=float)
        ok = np.isfinite(iae_v)

        def mean(key, rs=rs):
            v = np.array([r[key] for r in rs], dtype=float)
            v = v[np.isfinite(v)]
            return float(v.mean()) if v.size else float("nan")

        ms = np.array([r["ms_per_step"] for r in rs], dtype=float)
        out.append(
            {
                "experiment": exp,
                "parameter": rs[0]["parameter"],
                "value": value,
                "method": method,
                "trials": len(rs),
                "mean_iae": float(iae_v[ok].mean()) if ok.any() else float("nan"),
                "ci95_iae": _ci95(iae_v[ok]),
                "mean_ate_m": mean("ate_m"),
                "mean_final_m": mean("final_m"),
                "win_rate_vs_conventional": win_rate(rs, method, "conventional"),
                "win_rate_vs_chi2": win_rate(rs, method, "chi2"),
                "mean_ms_per_step": float(ms.mean()),
                "median_ms_per_step": float(np.median(ms)),
                "mean_map_rmse_m": mean("map_rmse_m"),
                "mean_movers_in_map": mean("movers_in_map"),
                "gate_precision": mean("gate_precision"),
                "gate_recall": mean("gate_recall"),
                "mean_steps": mean("steps"),
                "failures": int(np.sum(~ok)),
            }
        )
    order = {n: i for i, n in enumerate(_ORDER)}
    morder = {m: i for i, m in enumerate(METHODS)}
    out.sort(key=lambda r: (order[r["experiment"]], r["value"], morder[r["method"]]))
    return out


def acceptance(summary: Sequence[dict]) -> list[dict]:
    """The study's acceptance check: proposed mean IAE below conventional at every E1-E3 point with N_d >= 1.

    Returns one row per checked point with ``passed``.
    """
    idx = {(r["experiment"], r["value"], r["method"]): r for r in summary}
    out = []
    for name in ("E1", "E2", "E3"):
        exp = EXPERIMENTS[name]
        for value in exp.values:
            cfg = exp.config(value)
            if cfg.n_moving < 1:
                continue
            p = idx.get((name, value, "proposed"))
            c = idx.get((name, value, "conventional"))
            if p is None or c is None:
                continue
            out.append(
                {
                    "experiment": name,
                    "value": value,
                    "proposed": p["mean_iae"],
                    "conventional": c["mean_iae"],
                    "passed": bool(p["mean_iae"] < c["mean_iae"]),
                }
            )
    return out


def circling_case(seed: int = 0, n_static: int = 6, steps: int | None = None) -> dict:
    """The paper's Fig. 3 blind spot: one landmark circling the robot, the rest static.

    Returns, per method (proposed, adaptive): the fraction of the circling landmark's
    observations that entered an update (``used_fraction``), the IAE and the ATE.
    """
    from sim_lidar.landmarks import generate_circling_trial

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 99]))
    cfg = LandmarkDatasetConfig(n_landmarks=n_static, n_moving=0)
    trial = generate_circling_trial(cfg, rng)
    if steps is not None:
        trial = trial.head(steps)
    slam = SlamConfig()
    out = {}
    j = int(np.flatnonzero(trial.moving)[0])
    seen = np.isfinite(trial.ranges[:, j])
    for method in ("proposed", "adaptive"):
        run = run_filter(trial.odometry, trial.ranges, trial.bearings, method, trial.poses[0], slam)
        out[method] = {
            "used_fraction": float(run.used[seen, j].mean()),
            "flagged_fraction": float((run.labels[seen, j] == MOVING).mean()),
            "iae": iae(trial.times, run.poses, trial.poses),
            "ate_m": ate_rmse(run.poses, trial.poses),
        }
    return out
