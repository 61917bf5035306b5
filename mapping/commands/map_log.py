"""Map a real 2D lidar log (CARMEN or GMapping .gfs) with the same mapper as map_floorplan.

The pipeline, as a flat list of named steps: ``_read`` the log, ``_motion_input`` (the odometry
increments the mapper is given, per ``--odometry``), ``_run_mapper`` scan by scan with the recorder
injected, ``_evaluate`` (run figures and, for a ``.gfs`` log, the distance to GMapping's best
particle; never ground truth), ``_write_outputs``. Every file is written atomically.

Odometry modes (the motion input of the UKF prediction and of the Euclidean gate):

- ``log``: the increments of the poses the log attaches to its scans, as they are (CARMEN: the
  laser pose, which in the Intel log is GMapping's corrected pose; ``.gfs``: the raw odometry).
- ``none``: no odometry; a constant-velocity prediction (the previous estimated increment) and
  scan matching only, with a larger assumed motion noise. On sparse logs the prediction starts
  a correlative search (:mod:`mapping.estimation.correlative`) on a local map of the last scans
  (:class:`LocalMap`) before the ICP.
- ``perturbed``: the log's increments corrupted by documented noise
  (:func:`mapping.estimation.kiss_odometry.perturb_increments`: std ``trans_frac`` of the step length on dx
  and dy, ``rot_deg_per_m`` degrees per metre and ``rot_frac`` of the turn on dtheta; defaults 5 %,
  2 deg/m and 5 %), plus a systematic wheel-scale error (1 %) and heading drift (0.2 deg/m), with
  ``--seed``. The log's own poses are SLAM-corrected: ``log`` and ``perturbed`` start from
  near-perfect motion.
- ``kiss-icp``: KISS-ICP lidar odometry run on the scans themselves (its own constant-velocity
  prediction, no wheel odometry), whose increments are the motion input.

Before each mapper step the scan is pre-aligned to the static map built so far, coarse to fine
(:func:`prealign`, :class:`PrealignConfig`, off with ``--no-prealign``), starting from the previous
estimate composed with the motion input; the increment to the aligned pose is what the mapper is
given. The mapper's own association has one cut-off, which cannot both capture the errors of
scans far apart (Intel: 3.35 s, 0.67 m and 22 deg between scans) and stay precise.

Each mode has its own assumed motion noise (:func:`mode_defaults`). Logs whose scans are more
than ``sparse_interval_s`` (2 s) apart get the gate ``sparse_gate`` and the pre-alignment
``sparse_prealign`` instead (:func:`sparse_log`; Intel, 3.35 s); a ``--config`` YAML can
override any option.
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapping.commands.argtypes import add_bag_arguments, float_in, nonneg_int
from mapping.commands.common import add_output_arguments, progress_bar, write_json
from mapping.config import (
    BACKENDS,
    DEFAULT_ODOMETRY,
    ODOMETRY_MODES,
    LogRunConfig,
    PerturbationConfig,
    mode_defaults,
    sparse_log,
)
from mapping.core.errors import ConfigError, DataFormatError
from mapping.core.fileio import ensure_dir
from mapping.core.se2 import align_se2, apply_transform
from mapping.estimation import gate as gate_mod
from mapping.estimation.gate import GateConfig
from mapping.outputs.configio import from_dict, merge, read_yaml_config, to_dict, write_yaml_config
from mapping.pipeline import ScanRunResult, grid_spec, run_scans, run_slam
from mapping.sources.scan_source import ScanSource

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------- arguments
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``map_log.py`` / ``euclid-slam map-log``."""
    parser.add_argument(
        "log",
        metavar="LOG",
        type=Path,
        help="CARMEN log, GMapping .gfs file (plain or gzip), ROS bag or simulated .npz",
    )
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: out/<log stem>_<odometry>/)")
    parser.add_argument(
        "--gate",
        choices=gate_mod.GATES,
        default=None,
        help=f"moving-point gate (default: {GateConfig().name}, none for scans over 2 s apart, or the --config file's)",
    )
    parser.add_argument(
        "--odometry",
        choices=ODOMETRY_MODES,
        default=DEFAULT_ODOMETRY,
        help="motion input: the log's increments, none (constant velocity), the log's increments perturbed "
        "(5 %% of distance, 2 deg/m), or KISS-ICP lidar odometry",
    )
    parser.add_argument("--seed", type=nonneg_int, default=None, help="seed of the perturbation noise (default 0)")
    parser.add_argument(
        "--resolution", type=float_in(0, 10, True), default=None, help="m per occupancy cell (default 0.05)"
    )
    parser.add_argument(
        "--max-range",
        type=float_in(0, 1000, True),
        default=None,
        help="m; readings at or beyond are no returns (default: the log's own, else 80)",
    )
    parser.add_argument(
        "--no-prealign",
        action="store_true",
        help="give the mapper the motion input as it is, without the coarse-to-fine scan-to-map pre-alignment",
    )
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default=None,
        help="estimator: slam (submaps, loop closure, pose graph), filter (the UKF mapper), or auto: slam "
        "with --odometry none, the filter otherwise (default auto)",
    )
    parser.add_argument("--lenient", action="store_true", help="skip and count malformed log lines instead of failing")
    parser.add_argument(
        "--kiss-baseline",
        action="store_true",
        help="also run KISS-ICP on the same scans with the same motion input as initial guess (kiss_icp.tum)",
    )
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        help="YAML file of options (keys: odometry, seed, max_range, perturbation, kiss, grid, prealign, mapper, "
        "recording, sparse_interval_s, sparse_gate, sparse_prealign)",
    )
    add_bag_arguments(parser)
    add_output_arguments(parser)


def build_config(args: argparse.Namespace) -> LogRunConfig:
    """Mode defaults <- ``--config`` YAML <- command-line options."""
    user = read_yaml_config(args.config) if args.config is not None else {}
    odometry = args.odometry if args.odometry != DEFAULT_ODOMETRY or "odometry" not in user else user["odometry"]
    if odometry not in ODOMETRY_MODES:
        raise ConfigError(f"odometry={odometry!r}: choose one of {', '.join(ODOMETRY_MODES)}")
    perturbation = from_dict(PerturbationConfig, user.get("perturbation") or {}, "perturbation")
    data = to_dict(LogRunConfig(odometry=odometry, mapper=mode_defaults(odometry, perturbation)))
    data = merge(data, user)
    data["odometry"] = odometry
    if args.seed is not None:
        data["seed"] = args.seed
    if getattr(args, "backend", None) is not None:
        data["backend"] = args.backend
    if args.max_range is not None:
        data["max_range"] = args.max_range
    if args.resolution is not None:
        data["grid"]["resolution"] = args.resolution
    if args.no_prealign:
        data["prealign"]["enabled"] = False
    if args.gate is not None:
        data["mapper"]["gate"]["name"] = args.gate
    if args.gate is not None or "name" in ((user.get("mapper") or {}).get("gate") or {}):
        data["sparse_gate"] = None  # a gate chosen by the user is kept whatever the scan interval
    if user.get("prealign"):
        data["sparse_prealign"] = data["sparse_none_prealign"] = None  # and so are pre-alignment options
    if "velocity_factor" in user:
        data["sparse_none_velocity_factor"] = None
    return from_dict(LogRunConfig, data)


# ---------------------------------------------------------------------- pipeline steps
@dataclass
class MotionInput:
    """The motion input of one run: increments per scan (row 0 zero), or None for ``none``."""

    increments: NDArray[np.float64] | None  # (S, 3) or None (constant velocity, computed online)
    poses: NDArray[np.float64] | None  # (S, 3) their dead reckoning (KISS-ICP: its poses), or None
    seconds: float  # wall time to compute them


def _read(args: argparse.Namespace, config: LogRunConfig):
    from mapping.sources.logreader import read_log
    from mapping.sources.rosbag import is_bag, read_bag
    from mapping.sources.simulated import read_simulated_log

    if is_bag(args.log):
        need_odometry = config.odometry in ("log", "perturbed")
        lidar_log = read_bag(
            args.log, args.scan_topic, args.odom_topic, args.odom_frame, config.max_range, need_odometry
        )
    elif args.log.suffix == ".npz":
        lidar_log = read_simulated_log(args.log)
    else:
        lidar_log = read_log(args.log, lenient=args.lenient, max_range=config.max_range)
    if len(lidar_log.scans) < 2:
        raise DataFormatError(f"{args.log}: the log has {len(lidar_log.scans)} scan; mapping needs at least 2")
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


def _run_mapper(scans, motion: MotionInput, config: LogRunConfig, recorder, args: argparse.Namespace) -> ScanRunResult:
    """The scan loop over the log's scans with the run's motion input and front end."""
    g = config.grid
    source = ScanSource.from_scans(scans, motion.increments, name=str(args.log))
    bar = progress_bar(len(source), f"mapping {scans.kind} ({config.odometry})", args)
    if config.uses_slam():
        result, _ = run_slam(source, config.slam, config.mapper, g.resolution, g.margin_m, recorder, bar.update)
        bar.close()
        return result
    result = run_scans(
        source,
        config.mapper,
        grid_spec(scans.poses, scans.ranges, g.resolution, g.margin_m),
        recorder,
        front_end=config.front_end(),
        progress=bar.update,
    )
    bar.close()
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


def _evaluate(lidar_log, motion: MotionInput, result: ScanRunResult, config: LogRunConfig, kiss) -> dict[str, Any]:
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
        "gate": config.mapper.gate.name,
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


def _write_outputs(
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


def _summary(metrics: dict) -> str:
    t, g = metrics["ms_per_scan"], metrics["gate_labels"]
    rows = [
        ("log", f"{metrics['log']} ({metrics['format']}, {metrics['laser']})"),
        ("scans", f"{metrics['scans']} ({metrics['beams']} beams), {metrics['distance_m']:.1f} m estimated"),
        ("odometry", f"{metrics['odometry']}" + (f" (seed {metrics['seed']})" if metrics["seed"] is not None else "")),
        (
            "gate labels",
            f"static {g['static']}, moving {g['moving']}, unconfirmed {g['unconfirmed']}, no return {g['no_return']}",
        ),
        ("time per scan", f"median {t['median']:.2f} ms, p95 {t['p95']:.2f} ms"),
    ]
    for name, d in metrics.get("reference", {}).items():
        if "mean_m" in d:
            rows.append((f"vs GMapping ({name})", f"mean {d['mean_m']:.3f} m, max {d['max_m']:.3f} m (aligned)"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def run(args: argparse.Namespace) -> int:
    """Map one log; returns the exit code."""
    from mapping.outputs.export import map_image
    from mapping.outputs.recorder import NullRecorder
    from mapping.outputs.recording import RerunRecorder

    t_start = time.perf_counter()
    config = build_config(args)
    lidar_log = _read(args, config)
    scans = lidar_log.scans
    config = sparse_log(config, scans.times)
    default_out = Path("out") / f"{Path(args.log).name.split('.')[0]}_{config.odometry}"
    out = ensure_dir(args.out if args.out is not None else default_out)
    print(
        f"{args.log}: {lidar_log.format} log, {len(scans)} {scans.kind} scans of {scans.ranges.shape[1]} beams"
        + (f", {lidar_log.skipped} malformed lines skipped" if lidar_log.skipped else "")
    )
    motion = motion_input(scans, config)
    record = config.recording.enabled and not args.no_record
    dt = float(np.median(np.abs(np.diff(scans.times)))) or 1.0
    every = max(1, round(config.recording.occupancy_every_s / dt))
    recorder = (
        RerunRecorder(
            out / "recording.rrd",
            recording_name=f"{Path(args.log).name} ({config.odometry}, {config.mapper.gate.name})",
            occupancy_every=every,
            spawn=args.spawn,
            full_detail_scans=config.recording.full_detail_scans,
            thin_every=config.recording.thin_every,
        )
        if record
        else NullRecorder()
    )
    with recorder:
        result = _run_mapper(scans, motion, config, recorder, args)
        grid = result.mapper.occupancy_grid()
        recorder.log_final(
            map_image(grid, probability=False), grid.resolution, grid.origin, result.mapper.static_points(), None
        )
    kiss = kiss_baseline(scans, motion, config) if args.kiss_baseline or config.odometry == "kiss-icp" else None
    metrics = _evaluate(lidar_log, motion, result, config, kiss)
    metrics["wall_time_s"] = time.perf_counter() - t_start
    written = _write_outputs(out, lidar_log, motion, result, metrics, config, kiss)
    if record:
        written.append(out / "recording.rrd")
    print(_summary(metrics))
    print(f"wall time {metrics['wall_time_s']:.1f} s; files written to {out}:")
    for p in written:
        print(f"  {p}")
    return 0


__all__ = ["add_arguments", "build_config", "motion_input", "reference_distance", "run"]
