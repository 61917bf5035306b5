"""The mapper beside KISS-ICP: the simulated lab runs, our cost per scan by stage and ATE through
the one scan loop (the default configuration of ``euclid-slam map``, no recorder), and KISS-ICP on
the same runs at every voxel size."""

from __future__ import annotations

import time
from functools import partial
from typing import Any

import numpy as np

from floorplans import Floorplan
from mapping.benchmarks.common import KISS_VOXELS, Sizes, append_run, spread, timed


def _run_config(simulation: dict[str, Any]):
    """The default RunConfig of ``euclid-slam map`` with ``simulation`` options merged in."""
    from mapping.config import RunConfig
    from mapping.outputs.configio import from_dict, merge, to_dict

    return from_dict(RunConfig, merge(to_dict(RunConfig()), {"simulation": simulation}))


def simulated_runs(plan: Floorplan, sizes: Sizes) -> dict[str, tuple[Any, Any]]:
    """The simulated lab runs: key -> (RunConfig, SimulatedRun)."""
    import dataclasses

    from sim_lidar.run import simulate

    trajectory = {} if sizes.steps is None else {"trajectory": {"steps": sizes.steps}}
    out = {}
    for key, beams, movers in (("360_mover", 360, 1), ("1080_mover", 1080, 1), ("360_static", 360, 0)):
        config = _run_config({"lidar": {"beams": beams}, "movers": {"count": movers}, **trajectory})
        out[key] = (config, simulate(plan, config.simulation))
    # The same run with the compass readings removed: KISS-ICP has no compass, so this is ours on
    # KISS-ICP's information (odometry and scans only).
    config, sim = out["360_mover"]
    out["360_mover_no_compass"] = (config, dataclasses.replace(sim, compass=np.full(sim.steps, np.nan)))
    return out


def _ours(plan: Floorplan, config, sim) -> tuple[dict[str, float], float]:
    """One mapper pass: per-stage median ms per scan, mean CPU ms per scan, and the ATE RMSE."""
    from mapping.evaluation.trajectory_metrics import ate_rmse
    from mapping.outputs.recorder import NullRecorder
    from mapping.pipeline import run_scans
    from mapping.sources.scan_source import ScanSource

    out: list = []
    source = ScanSource.from_simulated_run(sim)
    _, cpu = timed(partial(append_run, out, run_scans, source, config.mapper, plan, NullRecorder()))
    res = out[0]
    ms = {f"{k}_ms": float(np.median(v)) for k, v in res.stage_ms.items()}
    ms["cpu_ms"] = 1e3 * cpu / sim.steps
    ms["total_ms"] = float(np.median(res.total_ms))
    ms["total_p95_ms"] = float(np.percentile(res.total_ms, 95))
    return ms, ate_rmse(res.poses, sim.poses)


def _kiss(sim, voxel_size: float) -> tuple[float, float, float]:
    """One KISS-ICP pass with our odometry as initial guess: median ms per frame, mean CPU ms per
    frame and the ATE RMSE."""
    from mapping.estimation.kiss_odometry import KissOdometry, KissOdometryConfig, scan_points
    from mapping.evaluation.trajectory_metrics import ate_rmse

    odometry = KissOdometry(KissOdometryConfig(voxel_size=voxel_size), initial_pose=sim.poses[0])
    poses = np.empty((sim.steps, 3))
    ms = np.empty(sim.steps)
    c0 = time.process_time()
    for k in range(sim.steps):
        t0 = time.perf_counter()
        poses[k] = odometry.register(scan_points(sim.ranges[k], sim.angles), sim.odometry[k])
        ms[k] = 1e3 * (time.perf_counter() - t0)
    cpu_ms = 1e3 * (time.process_time() - c0) / sim.steps
    return float(np.median(ms)), cpu_ms, ate_rmse(poses, sim.poses)


_PER_STEP = (
    "times",
    "poses",
    "controls",
    "odometry",
    "compass",
    "ranges",
    "labels",
    "mover_positions",
    "mover_headings",
)


def warm_up(plan: Floorplan, runs: dict[str, tuple[Any, Any]]) -> None:
    """A few scans through each pipeline so compilation and first-call costs stay out of the figures."""
    import dataclasses

    for config, sim in runs.values():
        short = dataclasses.replace(sim, **{n: getattr(sim, n)[:15] for n in _PER_STEP})
        _ours(plan, config, short)
        _kiss(short, 0.05)


def bench_mapper(plan: Floorplan, runs: dict[str, tuple[Any, Any]], sizes: Sizes) -> dict[str, Any]:
    """The mapper's ms per scan by stage (and ATE), on every simulated run, over repeats."""
    out: dict[str, Any] = {}
    for key, (config, sim) in runs.items():
        per_run: dict[str, list[float]] = {}
        ate = []
        for _ in range(sizes.run_repeats):
            ms, a = _ours(plan, config, sim)
            for k, v in ms.items():
                per_run.setdefault(k, []).append(v)
            ate.append(a)
        out[key] = {
            "scans": sim.steps,
            "beams": int(sim.ranges.shape[1]),
            "movers": int(config.simulation.movers.count),
            "compass": bool(np.isfinite(sim.compass).any()),
            "gate": config.mapper.gate.name,
            "ate_m": spread(ate),
            **{k: spread(v) for k, v in per_run.items()},
        }
    return out


def bench_kiss(runs: dict[str, tuple[Any, Any]], sizes: Sizes, voxel_size: float) -> dict[str, Any]:
    """KISS-ICP ms per frame and ATE on the 360-beam runs with and without a mover (and, for
    reference, the ATE of dead reckoning on the odometry both methods are given)."""
    from mapping.core.se2 import integrate
    from mapping.evaluation.trajectory_metrics import ate_rmse

    out = {}
    for key in ("360_mover", "360_static"):
        _, sim = runs[key]
        dead_reckoning = ate_rmse(integrate(sim.poses[0], sim.odometry), sim.poses)
        ms, cpu, ate = [], [], []
        for _ in range(sizes.run_repeats):
            m, c, a = _kiss(sim, voxel_size)
            ms.append(m)
            cpu.append(c)
            ate.append(a)
        out[key] = {
            "scans": sim.steps,
            "voxel_size_m": voxel_size,
            "ms_per_frame": spread(ms),
            "cpu_ms_per_frame": spread(cpu),
            "ate_m": spread(ate),
            "odometry_only_ate_m": dead_reckoning,
            "voxel_sweep": [_kiss_row(voxel_size, spread(ms)["median"], spread(cpu)["median"], ate[0])],
        }
        for v in KISS_VOXELS:
            if v != voxel_size:
                out[key]["voxel_sweep"].append(_kiss_row(v, *_kiss(sim, v)))
        out[key]["voxel_sweep"].sort(key=lambda r: r["voxel_size_m"])
    return out


def _kiss_row(voxel: float, ms: float, cpu: float, ate: float) -> dict[str, float]:
    return {"voxel_size_m": voxel, "ms_per_frame": ms, "cpu_ms_per_frame": cpu, "ate_m": ate}
