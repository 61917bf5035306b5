"""Mapping a real recording: read it, choose its motion input, run the scan loop, score it, write it.

The library half of ``euclid-slam map-log`` and ``euclid-slam bench-logs``: both call
:func:`read_lidar_log`, :func:`map_log` and :func:`write_log_outputs`, so neither drives the other
through its command line. The scores use the log's own references only (a ``.gfs`` log's
GMapping particle, a corrected log's poses), never ground truth.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapping.config import LogRunConfig
from mapping.core.errors import DataFormatError
from mapping.core.fileio import write_json
from mapping.core.se2 import align_se2, apply_transform
from mapping.outputs.configio import write_yaml_config
from mapping.pipeline import ScanRunResult, grid_spec, run_scans, run_slam
from mapping.sources.scan_source import ScanSource

__all__ = [
    "LogRun",
    "MotionInput",
    "evaluate_log",
    "kiss_baseline",
    "map_log",
    "map_scans",
    "motion_input",
    "read_lidar_log",
    "reference_distance",
    "write_log_outputs",
]


@dataclass
class MotionInput:
    """The motion input of one run: increments per scan (row 0 zero), or None for ``none``."""

    increments: NDArray[np.float64] | None  # (S, 3) or None (constant velocity, computed online)
    poses: NDArray[np.float64] | None  # (S, 3) their dead reckoning (KISS-ICP: its poses), or None
    seconds: float  # wall time to compute them


@dataclass
class LogRun:
    """One mapped log: the loop's result, the motion input, the KISS-ICP baseline (or None) and the scores."""

    result: ScanRunResult
    motion: MotionInput
    kiss: tuple[NDArray[np.float64], float] | None
    metrics: dict[str, Any]


def read_lidar_log(
    path: Path,
    config: LogRunConfig,
    lenient: bool = False,
    scan_topic: str | None = None,
    odom_topic: str | None = None,
    odom_frame: str | None = None,
):
    """Read a CARMEN or ``.gfs`` log, a ROS bag or MCAP file, or a simulated ``.npz`` run into a ``LidarLog``."""
    from mapping.sources.logreader import read_log
    from mapping.sources.rosbag import is_bag, read_bag
    from mapping.sources.simulated import read_simulated_log

    if is_bag(path):
        need_odometry = config.odometry in ("log", "perturbed")
        lidar_log = read_bag(path, scan_topic, odom_topic, odom_frame, config.max_range, need_odometry)
    elif path.suffix == ".npz":
        lidar_log = read_simulated_log(path)
    else:
        lidar_log = read_log(path, lenient=lenient, max_range=config.max_range)
    if len(lidar_log.scans) < 2:
        raise DataFormatError(f"{path}: the log has {len(lidar_log.scans)} scan; mapping needs at least 2")
    return lidar_log


def motion_input(scans, config: LogRunConfig) -> MotionInput:
    """The increments the mapper is given, for ``config.odometry`` (see the module docstring)."""
    from mapping.core.se2 import integrate
    from mapping.estimation.kiss_odometry import perturb_increments, pose_increments, run_kiss_odometry

    t0 = time.perf_counter()
    start = scans.poses[0]
    mode = config.odometry
    if mode == "none":
        return MotionInput(None, None, 0.0)
    if mode == "kiss-icp":
        poses = run_kiss_odometry(scans.ranges, scans.angles, config.kiss, None, initial_pose=start)
        return MotionInput(pose_increments(poses), poses, time.perf_counter() - t0)
    u = pose_increments(scans.poses)
    if mode == "perturbed":
        p = config.perturbation
        u = perturb_increments(
            u,
            np.random.default_rng(config.seed),
            p.trans_frac,
            p.rot_deg_per_m,
            p.rot_frac,
            p.scale_error,
            p.drift_deg_per_m,
        )
        u[0] = 0.0
    return MotionInput(u, integrate(start, u), time.perf_counter() - t0)


def map_scans(
    scans, motion: MotionInput, config: LogRunConfig, recorder, name: str, progress: Callable[[int], Any] | None = None
) -> ScanRunResult:
    """The scan loop over the log's scans with the run's motion input and front end (lidar SLAM or the filter)."""
    g = config.grid
    source = ScanSource.from_scans(scans, motion.increments, name=name)
    if config.uses_slam():
        result, _ = run_slam(source, config.slam, config.mapper, g.resolution, g.margin_m, recorder, progress)
        return result
    result = run_scans(
        source,
        config.mapper,
        grid_spec(scans.poses, scans.ranges, g.resolution, g.margin_m),
        recorder,
        front_end=config.front_end(),
        progress=progress,
    )
    return result


def kiss_baseline(scans, motion: MotionInput, config: LogRunConfig) -> tuple[NDArray[np.float64], float]:
    """KISS-ICP on the same scans with the run's motion input as initial guess (None: constant velocity)."""
    from mapping.estimation.kiss_odometry import run_kiss_odometry

    if config.odometry == "kiss-icp" and motion.poses is not None:
        return motion.poses, motion.seconds
    t0 = time.perf_counter()
    poses = run_kiss_odometry(scans.ranges, scans.angles, config.kiss, motion.increments, initial_pose=scans.poses[0])
    return poses, time.perf_counter() - t0


def reference_distance(times: NDArray[np.float64], poses: NDArray[np.float64], reference) -> dict[str, float | int]:
    """Position distance between a trajectory at the scan times and the log's GMapping reference.

    The reference lives in GMapping's own frame, so the trajectory is first moved onto it by the
    best rigid motion (:func:`align_se2`); ``first_*`` anchor the two at the first scan instead.
    Only reference poses whose time equals a scan time (within 1 ms) are compared.
    """
    from mapping.estimation.kiss_odometry import compose
    from mapping.evaluation.relations import relative_motion

    idx = np.searchsorted(times, reference.times)
    idx = np.clip(idx, 0, len(times) - 1)
    prev = np.clip(idx - 1, 0, len(times) - 1)
    idx = np.where(np.abs(times[prev] - reference.times) < np.abs(times[idx] - reference.times), prev, idx)
    ok = np.abs(times[idx] - reference.times) <= 1e-3
    est, ref = poses[idx[ok]], reference.poses[ok]
    if est.shape[0] < 2:
        return {"count": int(est.shape[0])}
    aligned = apply_transform(align_se2(est[:, :2], ref[:, :2]), est)
    d = np.hypot(*(aligned[:, :2] - ref[:, :2]).T)
    heading = np.degrees(np.abs(np.angle(np.exp(1j * (aligned[:, 2] - ref[:, 2])))))
    rel = relative_motion(np.repeat(est[:1], len(est), axis=0), est)  # poses in the frame of the first
    anchored = np.array([compose(ref[0], r) for r in rel])
    d0 = np.hypot(*(anchored[:, :2] - ref[:, :2]).T)
    return {
        "mean_m": float(d.mean()),
        "max_m": float(d.max()),
        "rmse_m": float(np.sqrt(np.mean(d * d))),
        "heading_mean_deg": float(heading.mean()),
        "first_mean_m": float(d0.mean()),
        "first_max_m": float(d0.max()),
        "count": int(d.shape[0]),
    }


def evaluate_log(lidar_log, motion: MotionInput, result: ScanRunResult, config: LogRunConfig, kiss) -> dict[str, Any]:
    from mapping.estimation.gate import MOVING, NO_RETURN, STATIC, UNCONFIRMED

    scans = lidar_log.scans
    steps = np.hypot(*np.diff(result.poses[:, :2], axis=0).T)
    lab = result.gate_labels
    metrics: dict[str, Any] = {
        "log": str(lidar_log.path),
        "format": lidar_log.format,
        "laser": scans.kind,
        "odometry": config.odometry,
        "seed": int(config.seed) if config.odometry == "perturbed" else None,
        "gate": config.slam.gate if result.slam is not None else config.mapper.gate.name,
        "scans": len(scans),
        "beams": int(scans.ranges.shape[1]),
        "returns": int(np.count_nonzero(np.isfinite(scans.ranges))),
        "max_range_m": float(scans.max_range),
        "skipped_lines": int(lidar_log.skipped),
        "distance_m": float(steps.sum()),
        "duration_s": float(scans.times.max() - scans.times.min()),
        "gate_labels": {
            "static": int(np.count_nonzero(lab == STATIC)),
            "moving": int(np.count_nonzero(lab == MOVING)),
            "unconfirmed": int(np.count_nonzero(lab == UNCONFIRMED)),
            "no_return": int(np.count_nonzero(lab == NO_RETURN)),
        },
        "points_used_median": float(np.median(result.points_used[1:])) if len(result.points_used) > 1 else 0.0,
        "ms_per_scan": {
            "median": float(np.median(result.total_ms)),
            "p95": float(np.percentile(result.total_ms, 95)),
            **{f"{k}_median": float(np.median(v)) for k, v in result.stage_ms.items()},
        },
        "mapper_s": float(result.total_ms.sum() / 1e3),
        "motion_input_s": float(motion.seconds),
        "static_points": int(result.mapper.static_points().shape[0]),
    }
    slam = result.slam
    if slam is not None:
        metrics["backend"] = "slam"
        metrics["slam"] = {
            "front_end_ms_per_scan": float(slam.front_ms.mean()),
            "back_end_ms_per_scan": float(slam.back_ms.mean()),
            "submaps": len(slam.submaps),
            "loop_closures_accepted": len(slam.loops),
            "loop_searches_rejected": int(slam.rejected),
            "loop_matches_unconfirmed": int(slam.unconfirmed),
            "loop_residual_max_sigma": float(slam.loop_residuals.max()) if slam.loop_residuals.size else 0.0,
            "match_score_min": float(slam.scores[1:].min()) if len(slam.scores) > 1 else 1.0,
        }
    else:
        metrics["backend"] = "filter"
    if kiss is not None:
        metrics["kiss_icp_s"] = float(kiss[1])
    if lidar_log.reference is not None:
        order = np.argsort(scans.times, kind="stable")
        t = scans.times[order]
        ref = {"estimate": reference_distance(t, result.poses[order], lidar_log.reference)}
        ref["log_poses"] = reference_distance(t, scans.poses[order], lidar_log.reference)
        if motion.poses is not None:
            ref["motion_input"] = reference_distance(t, motion.poses[order], lidar_log.reference)
        if kiss is not None:
            ref["kiss_icp"] = reference_distance(t, kiss[0][order], lidar_log.reference)
        metrics["reference"] = ref
    return metrics


def write_log_outputs(
    out: Path, lidar_log, motion: MotionInput, result: ScanRunResult, metrics: dict, config, kiss
) -> list[Path]:
    from mapping.outputs.export import write_map, write_map_png, write_point_cloud, write_tum
    from mapping.sources.rosbag import base_poses

    scans = lidar_log.scans
    grid = result.mapper.occupancy_grid()
    written: list[Path] = []
    written += list(write_map(out / "map", grid))
    written.append(write_map_png(out / "map.png", grid))
    written.append(write_point_cloud(out / "points.ply", result.mapper.static_points()))
    written.append(write_tum(out / "estimate.tum", scans.times, base_poses(result.poses, lidar_log.mount)))
    if motion.poses is not None:
        written.append(write_tum(out / "odometry.tum", scans.times, motion.poses))
    if kiss is not None:
        written.append(write_tum(out / "kiss_icp.tum", scans.times, kiss[0]))
    if lidar_log.reference is not None:
        written.append(write_tum(out / "reference.tum", lidar_log.reference.times, lidar_log.reference.poses))
    write_json(out / "metrics.json", metrics)
    written.append(out / "metrics.json")
    write_yaml_config(out / "config.yaml", config)
    written.append(out / "config.yaml")
    return written


def map_log(
    lidar_log,
    config: LogRunConfig,
    recorder,
    name: str,
    with_kiss: bool = False,
    progress: Callable[[int], Any] | None = None,
) -> LogRun:
    """Map a read log with ``config`` (after :func:`mapping.config.sparse_log`) and score it.

    The recorder gets every scan and, at the end, the final map; ``with_kiss`` adds the KISS-ICP
    baseline on the same scans (always run for ``--odometry kiss-icp``, whose motion input it is).
    """
    from mapping.outputs.export import map_image

    scans = lidar_log.scans
    motion = motion_input(scans, config)
    result = map_scans(scans, motion, config, recorder, name, progress)
    grid = result.mapper.occupancy_grid()
    recorder.log_final(
        map_image(grid, probability=False), grid.resolution, grid.origin, result.mapper.static_points(), None
    )
    kiss = kiss_baseline(scans, motion, config) if with_kiss or config.odometry == "kiss-icp" else None
    return LogRun(result, motion, kiss, evaluate_log(lidar_log, motion, result, config, kiss))
