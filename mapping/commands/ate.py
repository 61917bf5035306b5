"""``euclid-slam ate EST REF``: the SE(2)-aligned absolute trajectory error of an estimate.

The estimate is a TUM file; the reference a TUM file or a log, whose own poses are used (the
corrected Radish logs carry a SLAM-corrected trajectory; a ``.gfs`` log its GMapping reference),
or a simulated run (``euclid-slam simulate`` ``.npz``), whose true poses are ground truth.
Poses are paired by time within ``--tolerance``; when the times cannot pair them (logs whose
time stamps are all equal) and both have the same number of poses, they are paired in order.
The estimate is moved onto the reference by the rigid motion that minimises the squared
position errors (Umeyama 1991 without scale, :func:`mapping.evaluation.trajectory_metrics.aligned_ate`,
as ``evo_ape -a``). The reference is a SLAM result, not ground truth.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from mapping.core.errors import ConfigError, DataFormatError
from mapping.evaluation.trajectory_metrics import aligned_ate, pair_by_time
from mapping.outputs.export import read_tum


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``euclid-slam ate``."""
    parser.add_argument("estimate", metavar="EST", type=Path, help="estimated trajectory (TUM)")
    parser.add_argument(
        "reference", metavar="REF", type=Path, help="reference trajectory: a TUM file, a log or a simulated run (.npz)"
    )
    parser.add_argument("--tolerance", type=float, default=1e-3, help="s; largest time difference of a pair")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON (rmse_m, max_m, count)")


def _reference(path: Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    if path.suffix == ".tum":
        return read_tum(path)
    if path.suffix == ".npz":  # a simulated run: its true poses score the estimate (the mapping never read them)
        from sim_lidar.run import SimulatedRun

        run = SimulatedRun.load(path)
        return np.asarray(run.times, dtype=np.float64), np.asarray(run.poses, dtype=np.float64)
    from mapping.sources.logreader import read_log

    lidar_log = read_log(path)
    if lidar_log.reference is not None:
        return lidar_log.reference.times, lidar_log.reference.poses
    return lidar_log.scans.times, lidar_log.scans.poses


def run(args: argparse.Namespace) -> int:
    """Pair, align, print; returns the exit code."""
    if not args.tolerance >= 0.0:
        raise ConfigError(f"--tolerance={args.tolerance}: give seconds >= 0")
    t_est, est = read_tum(args.estimate)
    t_ref, ref = _reference(args.reference)
    e, r = pair_by_time(t_est, est, t_ref, ref, args.tolerance)
    if e.shape[0] < 2:
        raise DataFormatError(
            f"{args.estimate} and {args.reference}: {e.shape[0]} poses pair by time; "
            "check that both use the log's clock, or raise --tolerance"
        )
    res = aligned_ate(e, r)
    out = {"rmse_m": res["rmse_m"], "max_m": res["max_m"], "mean_m": res["mean_m"], "count": res["count"]}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"aligned ATE of {args.estimate} against {args.reference} ({out['count']} poses)")
        print(f"  rmse {out['rmse_m']:.4f} m, mean {out['mean_m']:.4f} m, max {out['max_m']:.4f} m")
    return 0
