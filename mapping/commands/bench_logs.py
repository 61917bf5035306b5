"""Reproduce the real-log tables of BENCHMARKS.md, "Real logs (issue 7)": Intel and CSAIL through map-log.

Maps, through the library that ``euclid-slam map-log`` uses (:mod:`mapping.log_mapping`), the Intel log (``--odometry perturbed`` for each seed,
``none`` and ``kiss-icp``, each with ``--kiss-baseline``) and on the CSAIL log (``log``), scores
every Intel trajectory with the Freiburg relations metric (:func:`mapping.evaluation.relations.relations_error`)
and scores CSAIL by its distance to GMapping's best particle. ``--sweep`` adds
the sensitivity sweep of ``--odometry none`` (local map length x prior width). Each run's outputs go
under ``--out``; the table is printed and, with ``--json``, written. The runs
go one after the other in this process (``--workers 1``, the default: the wall times of BENCHMARKS.md),
on a process pool or on Dask (``--backend dask``; remote workers need ``--data`` and ``--out`` at the
same paths, docs/cluster.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Any

from mapping.commands.argtypes import add_backend_options, positive_int
from mapping.core.errors import ConfigError
from mapping.core.fileio import ensure_dir, write_json
from mapping.evaluation.relations import INTEL_TIME_OFFSET
from mapping.study.backend import map_trials

INTEL, INTEL_RELATIONS, CSAIL = "intel.gfs.log", "intel.relations", "csail.corrected.gfs"
SWEEP_LOCAL_SCANS = (10, 20, 30, 40)  # --sweep: local map lengths (scans)
SWEEP_PRIOR_M = (2.0, 3.0, 6.0)  # --sweep: prior sigma of the correlative search (m)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``euclid-slam bench-logs``."""
    parser.add_argument(
        "--data",
        type=Path,
        default=Path("../shared/data/lidar"),
        help=f"folder holding {INTEL}, {INTEL_RELATIONS} and {CSAIL}",
    )
    parser.add_argument("--out", type=Path, default=Path("out/bench_logs"), help="folder for every run's outputs")
    parser.add_argument(
        "--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5], metavar="S", help="seeds of --odometry perturbed"
    )
    parser.add_argument("--sweep", action="store_true", help="also the sensitivity sweep of --odometry none")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the table as JSON")
    parser.add_argument(
        "--workers",
        type=positive_int,
        default=1,
        help="map-log runs at a time, local or in the Dask LocalCluster (not --slam)",
    )
    add_backend_options(parser)
    parser.add_argument(
        "--slam",
        action="store_true",
        help="instead, lidar SLAM (submaps, loop closure, pose graph) with its one default on every shared log",
    )
    parser.add_argument(
        "--slam-stability",
        action="store_true",
        help="instead, lidar SLAM on the whole Intel log as read, with 1e-9 m added to every range and with float32 ranges",
    )
    parser.add_argument(
        "--variant",
        choices=sorted(SLAM_VARIANTS),
        help="with --slam: every log made into a recording of another robot first (see SLAM_VARIANTS)",
    )


def _none_profile(local_scans: int, prior_sigma_m: float) -> dict[str, Any]:
    """A --config giving the none profile of map_log with another local map length and prior."""
    return {
        "prealign": {
            "cutoffs_m": [1.0, 0.5, 0.3, 0.2, 0.12, 0.08, 0.06],
            "prior_weight": 0.0,
            "point_to_line_m": 0.12,
            "local_scans": local_scans,
            "correlative": {"enabled": True, "prior_sigma_m": prior_sigma_m},
        }
    }


def plan_runs(data: Path, seeds: list[int], sweep: bool) -> list[tuple[str, Path, dict[str, Any], dict | None]]:
    """``(name, log, map-log options, config or None)`` of every run, in order.

    The options are ``odometry``, ``seed`` and ``kiss_baseline``, as ``map-log`` takes them; the
    config is a ``--config`` mapping merged over the mode's defaults.
    """
    intel, csail = data / INTEL, data / CSAIL
    runs: list[tuple[str, Path, dict[str, Any], dict | None]] = [
        (f"intel_perturbed_s{s}", intel, {"odometry": "perturbed", "seed": s, "kiss_baseline": True}, None)
        for s in seeds
    ]
    runs.append(("intel_none", intel, {"odometry": "none", "kiss_baseline": True}, None))
    runs.append(("intel_kiss_icp", intel, {"odometry": "kiss-icp"}, None))
    runs.append(("csail_log", csail, {"odometry": "log", "kiss_baseline": True}, None))
    if sweep:
        for n in SWEEP_LOCAL_SCANS:
            for sigma in SWEEP_PRIOR_M:
                runs.append((f"intel_none_n{n}_s{sigma:g}", intel, {"odometry": "none"}, _none_profile(n, sigma)))
    return runs


def _options_text(opts: dict[str, Any]) -> str:
    """The map-log options of a run as they would be typed (for the table)."""
    words = [f"--odometry {opts['odometry']}"]
    if "seed" in opts:
        words.append(f"--seed {opts['seed']}")
    if opts.get("kiss_baseline"):
        words.append("--kiss-baseline")
    return " ".join(words)


def _map_log(log: Path, opts: dict[str, Any], out: Path, user: dict | None) -> tuple[float, dict[str, Any]]:
    """One map-log run in this process through the library, its outputs under ``out``: wall time and metrics."""
    from mapping.config import log_run_config, sparse_log
    from mapping.log_mapping import map_log, read_lidar_log, write_log_outputs
    from mapping.outputs.recorder import NullRecorder

    ensure_dir(out)
    t0 = time.perf_counter()
    config = log_run_config(opts["odometry"], user, seed=opts.get("seed"))
    lidar_log = read_lidar_log(log, config)
    config = sparse_log(config, lidar_log.scans.times)
    mapped = map_log(lidar_log, config, NullRecorder(), str(log), with_kiss=bool(opts.get("kiss_baseline")))
    mapped.metrics["wall_time_s"] = time.perf_counter() - t0
    write_log_outputs(out, lidar_log, mapped.motion, mapped.result, mapped.metrics, config, mapped.kiss)
    return time.perf_counter() - t0, mapped.metrics


def _relations(tum: Path, relations) -> dict[str, float]:
    from mapping.evaluation.relations import relations_error
    from mapping.outputs.export import read_tum

    times, poses = read_tum(tum)
    res = relations_error(times, poses, relations, time_offset=INTEL_TIME_OFFSET)
    return {k: v for k, v in res.to_dict().items() if k != "skipped"}


def _bench_run(job: tuple[str, Path, dict[str, Any], dict | None, Path, Path]) -> dict[str, Any]:
    """One row of the table: run map-log into ``out`` and score it (in whichever worker runs it)."""
    from mapping.sources.logreader import read_relations

    name, log, opts, config, out, relations_path = job
    wall, metrics = _map_log(log, opts, out, config)
    row: dict[str, Any] = {"run": name, "args": _options_text(opts), "wall_s": wall}
    if config is not None:
        row["config"] = config
    if log.name == INTEL:
        relations = read_relations(relations_path)
        row["estimate"] = _relations(out / "estimate.tum", relations)
        kiss = out / "kiss_icp.tum"
        if kiss.is_file():
            row["kiss_icp"] = _relations(kiss, relations)
    else:
        reference = metrics["reference"]
        row.update({k: reference[k] for k in ("estimate", "log_poses", "kiss_icp") if k in reference})
    return row


def run(args: argparse.Namespace) -> int:
    """Run every map-log variant, score it, print the table and write the JSON if asked."""
    from mapping.sources.logreader import read_relations

    if args.variant is not None and not args.slam:
        raise ConfigError("--variant changes the logs of the lidar SLAM table: give it with --slam")
    if args.slam_stability:
        return _run_slam_stability(args)
    if args.slam:
        return _run_slam_table(args)
    for name in (INTEL, INTEL_RELATIONS, CSAIL):
        if not (args.data / name).is_file():
            raise ConfigError(f"{args.data / name}: not found; give --data the folder of the real logs")
    read_relations(args.data / INTEL_RELATIONS)  # a malformed file stops here, before any run
    out = ensure_dir(args.out)
    jobs = [
        (name, log, opts, config, out / name, args.data / INTEL_RELATIONS)
        for name, log, opts, config in plan_runs(args.data, list(args.seeds), args.sweep)
    ]
    rows = map_trials(
        _bench_run,
        jobs,
        backend=args.backend,
        scheduler=args.scheduler,
        workers=args.workers,
        on_result=lambda _i, row: print(_line(row), flush=True),
    )
    if args.json:
        write_json(args.json, rows)
        print(f"wrote {args.json}")
    return 0


def _line(row: dict[str, Any]) -> str:
    """One printed row: relations error (Intel) or distance to the best particle (CSAIL), ours then KISS-ICP."""
    parts = [f"{row['run']:<24}"]
    for key in ("estimate", "kiss_icp", "log_poses"):
        r = row.get(key)
        if r is None:
            continue
        label = {"estimate": "ours", "kiss_icp": "KISS-ICP", "log_poses": "raw odometry"}[key]
        if "trans_mean_m" in r:
            parts.append(
                f"{label} {r['trans_mean_m']:.4f} +- {r['trans_std_m']:.4f} m (max {r['trans_max_m']:.3f}), "
                f"{r['rot_mean_deg']:.2f} deg"
            )
        else:
            parts.append(f"{label} {r['mean_m']:.3f} m (max {r['max_m']:.3f})")
    parts.append(f"{row['wall_s']:.1f} s")
    return " | ".join(parts)


# ---------------------------------------------------------------------- lidar SLAM on every shared log
# (log, motion input, metric, target): the lidar alone everywhere, and CSAIL also with its raw odometry
SLAM_RUNS = (
    (INTEL, "none", "relations_mean_m", 0.126),
    (CSAIL, "none", "gmapping_mean_m", 0.30),
    (CSAIL, "log", "gmapping_mean_m", 0.15),
    ("seattle-corrected.log.gz", "none", "aligned_rmse_m", 0.10),
    ("orebro-corrected.log.gz", "none", "aligned_rmse_m", 0.10),
    ("belgioioso-corrected.log.gz", "none", "aligned_rmse_m", 0.10),
    ("fhw-corrected.log.gz", "none", "aligned_rmse_m", 0.10),
    ("acapulco-corrected.log.gz", "none", "aligned_rmse_m", 0.10),
)


# --variant: each shared log made into what another robot would have recorded in the same building,
# to see whether the one default holds beyond these seven files (docs/real_logs.md, "Other robots")
SLAM_VARIANTS = {
    "every-2nd-scan": "every second scan only: half the scan rate, twice the motion between scans",
    "range-10m": "returns beyond 10 m dropped: a shorter-range lidar",
    "noise-2cm": "2 cm std of Gaussian noise added to every range (seeded): a noisier lidar",
    "stops": "every 20th scan held for 10 more scans, each with 1 cm of fresh range noise (seeded), at its time: a robot that stops",
}
VARIANT_SEED = 0  # numpy Generator seed of the noise-2cm and stops variants
STOP_EVERY, STOP_SCANS = 20, 10  # stops: every STOP_EVERY-th scan is held for STOP_SCANS more scans


def variant_scans(scans, variant: str | None):
    """The log's scans as the robot of ``variant`` (:data:`SLAM_VARIANTS`) would have recorded them.

    The reference poses stay the log's own at the scans kept, so every variant is scored the way
    the log as read is.
    """
    import numpy as np

    if variant is None:
        return scans
    if variant == "every-2nd-scan":
        keep = np.arange(0, len(scans), 2)
        return _scans_at(scans, keep, scans.ranges[keep])
    if variant == "range-10m":
        ranges = np.where(scans.ranges > 10.0, np.nan, scans.ranges)
        return dataclasses.replace(scans, ranges=ranges, max_range=min(scans.max_range, 10.0))
    if variant == "stops":
        rng = np.random.default_rng(VARIANT_SEED)
        held = STOP_SCANS * (np.arange(len(scans)) % STOP_EVERY == STOP_EVERY - 1) + 1
        keep = np.repeat(np.arange(len(scans)), held)
        first = np.concatenate([[0], np.cumsum(held)[:-1]])  # where each scan of the log starts in the output
        rep = np.arange(keep.shape[0]) - first[keep]  # 0: the scan as logged, 1..STOP_SCANS: held
        ranges = scans.ranges[keep].copy()
        ranges[rep > 0] += rng.normal(0.0, 0.01, ranges[rep > 0].shape)
        # the held scans keep the time of the scan they hold: a metric that looks poses up by time (the
        # relations, GMapping's particles) then scores the scan as logged, not a stop the robot never made
        return _scans_at(scans, keep, np.where(ranges > 0.0, ranges, np.nan))
    if variant == "noise-2cm":
        rng = np.random.default_rng(VARIANT_SEED)
        noisy = scans.ranges + rng.normal(0.0, 0.02, scans.ranges.shape)
        return dataclasses.replace(scans, ranges=np.where(noisy > 0.0, noisy, np.nan))
    raise ConfigError(f"--variant {variant!r}: use one of {', '.join(sorted(SLAM_VARIANTS))}")


def _scans_at(scans, keep, ranges):
    """Scans ``keep`` (indices, in order, repeats allowed) of ``scans``, with ``ranges`` for them."""
    return dataclasses.replace(
        scans, times=scans.times[keep], ranges=ranges, poses=scans.poses[keep], odom_poses=scans.odom_poses[keep]
    )


def slam_log_row(
    path: Path, odometry: str, metric: str, relations=None, nudge=None, variant: str | None = None
) -> dict[str, Any]:
    """Map one log with :class:`~mapping.estimation.lidar_slam.LidarSlam` (its default) and score it.

    Intel: the Freiburg relations; a ``.gfs`` log: the aligned mean distance to GMapping's best
    particle at its ``SM_UPDATE`` times; a corrected Radish log: the aligned RMSE against its own
    corrected poses, paired in scan order. Every accepted loop closure is checked against the
    reference's relative pose where the log's poses are a corrected trajectory.
    """
    import numpy as np

    from mapping.estimation.kiss_odometry import pose_increments
    from mapping.estimation.lidar_slam import LidarSlam, LidarSlamConfig
    from mapping.evaluation.relations import relations_error
    from mapping.evaluation.trajectory_metrics import aligned_ate, pair_by_time
    from mapping.sources.logreader import read_log

    lidar_log = read_log(path)
    scans = variant_scans(lidar_log.scans, variant)
    u = pose_increments(scans.poses) if odometry == "log" else None
    ranges = scans.ranges if nudge is None else nudge(scans.ranges)
    t0 = time.perf_counter()
    slam = LidarSlam(LidarSlamConfig(), scans.poses[0])
    for k in range(len(scans)):
        slam.step(ranges[k], scans.angles, u[k] if (u is not None and k) else None)
    res = slam.finish()
    wall = time.perf_counter() - t0
    row: dict[str, Any] = {"log": path.name, "odometry": odometry, "scans": len(scans), "wall_s": wall}
    if metric == "relations_mean_m":
        r = relations_error(scans.times, res.poses, relations, time_offset=INTEL_TIME_OFFSET)
        row.update(value=r.trans_mean_m, max_m=r.trans_max_m)
    elif metric == "gmapping_mean_m":
        e, g = pair_by_time(scans.times, res.poses, lidar_log.reference.times, lidar_log.reference.poses)
        a = aligned_ate(e, g)
        row.update(value=a["mean_m"], max_m=a["max_m"])
    else:
        a = aligned_ate(res.poses, scans.poses)
        row.update(value=a["rmse_m"], max_m=a["max_m"])
    off = []
    if lidar_log.format == "carmen":
        from mapping.core.se2 import relative

        for e in res.loops:
            expect = relative(scans.poses[e.i], scans.poses[e.j])
            off.append(float(np.hypot(*(e.relative[:2] - expect[:2]))))
    row.update(
        metric=metric,
        loops=len(res.loops),
        rejected=int(res.rejected),
        unconfirmed=int(res.unconfirmed),
        closures_over_0_5m=int(sum(d > 0.5 for d in off)) if off or lidar_log.format == "carmen" else None,
        front_ms=float(res.front_ms.mean()),
        back_ms=float(res.back_ms.mean()),
        poses=res.poses,
    )
    return row


def _run_slam_stability(args: argparse.Namespace) -> int:
    """The chaos check of lidar SLAM on the whole Intel log: a last-bit change of the ranges, the figure and the poses."""
    import numpy as np

    from mapping.sources.logreader import read_relations

    relations = read_relations(args.data / INTEL_RELATIONS)
    variants = (
        ("as read", None),
        ("+1e-9 m", lambda r: r + 1e-9),
        ("float32", lambda r: r.astype(np.float32).astype(np.float64)),
    )
    rows, base = [], None
    print(f"{'ranges':<10}{'relations mean':>16}{'max':>8}{'loops':>7}{'max |dp| to as read':>21}{'wall s':>8}")
    for name, nudge in variants:
        row = slam_log_row(args.data / INTEL, "none", "relations_mean_m", relations, nudge)
        poses = row.pop("poses")
        base = poses if base is None else base
        row.update(ranges=name, max_shift_m=float(np.max(np.hypot(*(poses[:, :2] - base[:, :2]).T))))
        rows.append(row)
        print(
            f"{name:<10}{row['value']:16.4f}{row['max_m']:8.3f}{row['loops']:7d}{row['max_shift_m']:21.4f}{row['wall_s']:8.1f}",
            flush=True,
        )
    if args.json:
        write_json(args.json, rows)
        print(f"wrote {args.json}")
    return 0


def _run_slam_table(args: argparse.Namespace) -> int:
    from mapping.sources.logreader import read_relations

    for name in {r[0] for r in SLAM_RUNS} | {INTEL_RELATIONS}:
        if not (args.data / name).is_file():
            raise ConfigError(f"{args.data / name}: not found; give --data the folder of the real logs")
    relations = read_relations(args.data / INTEL_RELATIONS)
    rows = []
    print(
        f"{'log':<30}{'odometry':>9}{'metric':>18}{'value':>9}{'target':>8}{'max':>8}"
        f"{'loops':>7}{'rej.':>7}{'unc.':>6}{'>0.5m':>6}{'front ms':>9}{'back ms':>8}{'wall s':>8}"
    )
    for name, odometry, metric, target in SLAM_RUNS:
        row = slam_log_row(args.data / name, odometry, metric, relations, variant=args.variant)
        row.pop("poses")
        row.update(target=target, variant=args.variant)
        rows.append(row)
        bad = "-" if row["closures_over_0_5m"] is None else str(row["closures_over_0_5m"])
        print(
            f"{name:<30}{odometry:>9}{metric:>18}{row['value']:9.4f}{target:8.3f}{row['max_m']:8.3f}"
            f"{row['loops']:7d}{row['rejected']:7d}{row['unconfirmed']:6d}{bad:>6}{row['front_ms']:9.1f}{row['back_ms']:8.1f}{row['wall_s']:8.1f}",
            flush=True,
        )
    if args.json:
        write_json(args.json, rows)
        print(f"wrote {args.json}")
    return 0
