"""Score every moving-point gate on the same simulated runs.

For each seed one run is simulated (the bundled lab by default, one mover at 1 m/s, the default
noise, a run of ``--distance`` metres) and mapped once per gate (``none``, ``euclidean``,
``adaptive``). Per gate the command prints the ATE RMSE (mean and worst over the seeds), the
recall of mover points (fraction of the simulator's mover beams labelled moving), the static
false-positive rate (fraction of static beams labelled moving) and the median milliseconds per
scan of gate + pose update + occupancy update. The filter gets only the simulated measurements
and its configured noise levels; the simulator's truth only scores.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from typing import Any

import numpy as np

from floorplans.loader import load_floorplan
from mapping.core.errors import ConfigError
from mapping.core.fileio import atomic_write
from mapping.estimation.gate import GATES, MOVING, GateConfig
from mapping.estimation.mapper import Mapper, MapperConfig
from mapping.estimation.scan_filter import FilterNoise
from mapping.evaluation.dynamics import (
    CLASS_MOVING,
    CLASS_STATIC,
    ForgetTracker,
    final_layout,
    gate_label_scores,
    leave_events,
    observable_walls,
)
from mapping.evaluation.map_compare import compare_maps
from mapping.evaluation.trajectory_metrics import GateCounts, ate_rmse, gate_counts

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``euclid-slam evaluate-gates``."""
    parser.add_argument("plan", metavar="PLAN", help="floor plan (image, map_server YAML or a bundled plan name)")
    parser.add_argument("--seeds", type=int, default=10, help="number of simulated runs (seeds 0..N-1)")
    parser.add_argument("--distance", type=float, default=100.0, help="metres driven per run")
    parser.add_argument("--beams", type=int, default=360, help="lidar beams per 360-degree scan")
    parser.add_argument("--movers", type=int, default=1, help="number of movers")
    parser.add_argument("--mover-speed", type=float, default=1.0, help="mover speed, m/s")
    parser.add_argument(
        "--mover-mode", default="random_walk", help="mover behaviour: random_walk, crossing or circling"
    )
    parser.add_argument("--gates", default=",".join(GATES), help="comma-separated gates to score")
    parser.add_argument("--workers", type=int, default=2, help="processes (1 = in this process)")
    parser.add_argument("--json", metavar="FILE", default=None, help="write the per-gate summary as JSON here")


def map_run(plan: Any, run: Any, gate: str, noise: FilterNoise, config: MapperConfig | None = None) -> dict[str, Any]:
    """Map one simulated run with one gate and score it against the simulator's truth.

    The map is scored against the final true layout (:mod:`mapping.evaluation.dynamics`): ghost
    cells, F1 on the observable walls, the forget times of objects that left; the gate per beam
    class, and ``gate_counts`` over moving (positive) and static beams (semi-static beams aside).
    """
    base = config or MapperConfig()
    cfg = replace(base, gate=replace(base.gate, name=gate), noise=noise)
    mapper = Mapper(cfg, plan, run.poses[0])
    layout = final_layout(plan, run)
    dt = float(run.times[1] - run.times[0]) if run.times.shape[0] > 1 else 0.1
    tracker = ForgetTracker(leave_events(layout, run), dt)
    T = run.poses.shape[0]
    est = np.empty((T, 3))
    labels = np.empty(run.ranges.shape, dtype=np.int8)
    total = np.empty(T)
    parts = np.empty((T, 3))
    angles = np.ascontiguousarray(run.angles, dtype=np.float64)
    for k in range(T):
        res = mapper.step(run.ranges[k], angles, run.odometry[k], run.compass[k])
        est[k] = res.pose
        labels[k] = res.labels
        total[k] = res.total_ms
        parts[k] = (res.gate_ms, res.update_ms, res.occupancy_ms)
        tracker.step(k, mapper.grid)
    cmp_ = compare_maps(
        mapper.occupancy_grid().to_floorplan("constructed"), layout, tolerance_cells=2, observed=observable_walls(layout, run)
    )
    classes = run.classes
    return {
        "ate_rmse_m": ate_rmse(est, run.poses),
        # returned beams of objects moving now (positive) and of static walls; semi-static aside
        "gate_counts": gate_counts(
            labels == MOVING, classes == CLASS_MOVING, judged=(classes == CLASS_MOVING) | (classes == CLASS_STATIC)
        ),
        "gate_per_label": gate_label_scores(labels, classes),
        "map_f1": cmp_.f1,
        "ghost_cells": cmp_.ghost_cells,
        "forget": tracker.summary(),
        "ms_per_scan_median": float(np.median(total[1:])),
        "ms_stage_median": [float(v) for v in np.median(parts[1:], axis=0)],
        "scans": T,
    }


def _one_seed(job: tuple[str, int, dict[str, Any], tuple[str, ...]]) -> dict[str, dict[str, Any]]:
    from sim_lidar.run import SimulationConfig, simulate

    plan_source, seed, sim_kwargs, gates = job
    plan = load_floorplan(plan_source)
    sim_cfg = SimulationConfig.from_dict({**sim_kwargs, "seed": seed})
    t0 = time.perf_counter()
    run = simulate(plan, sim_cfg)
    log.info("seed %d: simulated %d scans in %.1f s", seed, run.poses.shape[0], time.perf_counter() - t0)
    noise = FilterNoise()
    return {g: map_run(plan, run, g, noise) for g in gates}


def evaluate(
    plan_source: str,
    seeds: int,
    distance: float,
    beams: int,
    movers: int,
    mover_speed: float,
    mover_mode: str,
    gates: tuple[str, ...],
    workers: int,
) -> dict[str, dict[str, Any]]:
    """Simulate ``seeds`` runs, map each with every gate; the per-gate summary and per-seed results."""
    sim_kwargs = {
        "trajectory": {"distance_m": float(distance)},
        "lidar": {"beams": int(beams)},
        "movers": {"count": int(movers), "speed": float(mover_speed), "mode": mover_mode},
    }
    jobs = [(plan_source, s, sim_kwargs, gates) for s in range(seeds)]
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            per_seed = list(pool.map(_one_seed, jobs))
    else:
        per_seed = [_one_seed(j) for j in jobs]
    summary: dict[str, dict[str, Any]] = {}
    for g in gates:
        ate = np.array([r[g]["ate_rmse_m"] for r in per_seed])
        counts = GateCounts.pooled(r[g]["gate_counts"] for r in per_seed)
        entry: dict[str, Any] = {
            "ate_rmse_m_mean": float(ate.mean()),
            "ate_rmse_m_max": float(ate.max()),
            "recall": counts.recall,
            "false_positive_rate": counts.false_positive_rate,
            "ms_per_scan_median": float(np.median([r[g]["ms_per_scan_median"] for r in per_seed])),
            "ms_stage_median": [float(v) for v in np.median([r[g]["ms_stage_median"] for r in per_seed], axis=0)],
            "ate_rmse_m_per_seed": [float(v) for v in ate],
        }
        if "none" in gates:
            base = np.array([r["none"]["ate_rmse_m"] for r in per_seed])
            entry["beats_none_in_all_seeds"] = bool(g != "none" and np.all(ate < base))
        summary[g] = entry
    return summary


def run(args: argparse.Namespace) -> int:
    """Entry point of ``euclid-slam evaluate-gates``."""
    gates = tuple(g.strip() for g in args.gates.split(",") if g.strip())
    for g in gates:
        GateConfig(name=g)  # validates the name
    if args.seeds < 1:
        raise ConfigError(f"--seeds={args.seeds}: give at least 1 seed")
    if args.workers < 1:
        raise ConfigError(f"--workers={args.workers}: give at least 1 process")
    t0 = time.perf_counter()
    summary = evaluate(
        args.plan,
        args.seeds,
        args.distance,
        args.beams,
        args.movers,
        args.mover_speed,
        args.mover_mode,
        gates,
        min(args.workers, args.seeds),
    )
    print(
        f"{args.seeds} seeds, {args.distance:g} m per run, {args.beams} beams, "
        f"{args.movers} mover(s) at {args.mover_speed:g} m/s ({args.mover_mode}); {time.perf_counter() - t0:.0f} s"
    )
    header = (
        f"{'gate':<10} {'ATE mean m':>10} {'ATE max m':>10} {'recall':>7} {'FP rate':>8} {'ms/scan':>8}  beats none"
    )
    print(header)
    for g, e in summary.items():
        beats = "-" if g == "none" or "beats_none_in_all_seeds" not in e else str(e["beats_none_in_all_seeds"])
        print(
            f"{g:<10} {e['ate_rmse_m_mean']:>10.4f} {e['ate_rmse_m_max']:>10.4f} {e['recall']:>7.3f} "
            f"{e['false_positive_rate']:>8.4f} {e['ms_per_scan_median']:>8.3f}  {beats}"
        )
    if args.json:
        with atomic_write(args.json) as fh:
            json.dump(summary, fh, indent=2)
        print(f"wrote {args.json}")
    return 0
