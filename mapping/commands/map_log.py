"""Map a real 2D lidar recording (CARMEN, GMapping .gfs, a ROS bag or MCAP) with the same mapper as map_floorplan.

The command parses, builds the config (:func:`mapping.config.log_run_config`) and calls the library
(:mod:`mapping.log_mapping`), as a flat list of named steps: ``read_lidar_log``, ``map_log`` (the
motion input per ``--odometry``, the scan loop with the recorder injected, the scores: run figures
and, for a ``.gfs`` log, the distance to GMapping's best particle; never ground truth), then
``write_log_outputs``. Every file is written atomically.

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
from pathlib import Path

import numpy as np

from mapping.commands.argtypes import add_bag_arguments, float_in, nonneg_int
from mapping.commands.common import add_output_arguments, progress_bar
from mapping.config import (
    BACKENDS,
    DEFAULT_ODOMETRY,
    ODOMETRY_MODES,
    LogRunConfig,
    log_run_config,
    sparse_log,
)
from mapping.core.fileio import ensure_dir
from mapping.core.numba_setup import load_code_generator
from mapping.estimation import gate as gate_mod
from mapping.estimation.gate import GateConfig
from mapping.log_mapping import map_log, read_lidar_log, write_log_outputs
from mapping.outputs.configio import read_yaml_config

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
        "with every --odometry (default auto)",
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
    """Mode defaults <- ``--config`` YAML <- command-line options (:func:`mapping.config.log_run_config`)."""
    user = read_yaml_config(args.config) if args.config is not None else {}
    odometry = args.odometry if args.odometry != DEFAULT_ODOMETRY or "odometry" not in user else user["odometry"]
    return log_run_config(
        odometry,
        user,
        seed=args.seed,
        backend=getattr(args, "backend", None),
        max_range=args.max_range,
        resolution=args.resolution,
        prealign=not args.no_prealign,
        gate=args.gate,
    )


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
    from mapping.outputs.recorder import NullRecorder

    t_start = time.perf_counter()
    config = build_config(args)
    load_code_generator()  # numba's set-up without importing scipy.linalg, which no kernel of the run calls
    lidar_log = read_lidar_log(args.log, config, args.lenient, args.scan_topic, args.odom_topic, args.odom_frame)
    scans = lidar_log.scans
    config = sparse_log(config, scans.times)
    default_out = Path("out") / f"{Path(args.log).name.split('.')[0]}_{config.odometry}"
    out = ensure_dir(args.out if args.out is not None else default_out)
    print(
        f"{args.log}: {lidar_log.format} log, {len(scans)} {scans.kind} scans of {scans.ranges.shape[1]} beams"
        + (f", {lidar_log.skipped} malformed lines skipped" if lidar_log.skipped else "")
    )
    record = config.recording.enabled and not args.no_record
    dt = float(np.median(np.abs(np.diff(scans.times)))) or 1.0
    every = max(1, round(config.recording.occupancy_every_s / dt))
    if record:  # rerun (and pyarrow) load only when a recording is written
        from mapping.outputs.recording import RerunRecorder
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
    bar = progress_bar(len(scans), f"mapping {scans.kind} ({config.odometry})", args)
    with recorder:
        mapped = map_log(lidar_log, config, recorder, str(args.log), args.kiss_baseline, bar.update)
    bar.close()
    metrics = mapped.metrics
    metrics["wall_time_s"] = time.perf_counter() - t_start
    written = write_log_outputs(out, lidar_log, mapped.motion, mapped.result, metrics, config, mapped.kiss)
    if record:
        written.append(out / "recording.rrd")
    print(_summary(metrics))
    print(f"wall time {metrics['wall_time_s']:.1f} s; files written to {out}:")
    for p in written:
        print(f"  {p}")
    return 0


__all__ = ["add_arguments", "build_config", "run"]
