"""Lidar SLAM on chosen shared logs with some of LidarSlamConfig's defaults changed: the sweep driver of
docs/real_logs.md, "Front end for larger motion (session 12, wide)".

Each row is :func:`mapping.commands.bench_logs.slam_log_row`, as ``euclid-slam bench-logs --slam [--variant V]``
runs it, with ``LidarSlamConfig(**SET)`` instead of the default. Prints the figure, the closures, the front
end's mean ms per scan (wall), the run's CPU seconds and the second (wide) searches run and kept; with
``--save PREFIX`` writes each run's front-end poses, optimised poses, scores and reference poses to
``PREFIX_LOG.npz``.

    python scripts/slam_sweep.py --variant every-2nd-scan --logs seattle,belgioioso \
        --set '{"wide_trigger_ratio": 0.0}'
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import mapping.estimation.lidar_slam as lidar_slam
from mapping.commands import bench_logs
from mapping.sources.logreader import read_log, read_relations

NAMES = ("intel", "csail", "csailraw", "seattle", "orebro", "belgioioso", "fhw", "acapulco")  # bench_logs.SLAM_RUNS


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=Path("../shared/data/lidar"))
    p.add_argument("--logs", default=",".join(NAMES), help=f"comma-separated, of {', '.join(NAMES)}")
    p.add_argument("--variant", default=None, choices=sorted(bench_logs.SLAM_VARIANTS))
    p.add_argument("--set", default="{}", help="JSON: LidarSlamConfig fields to change")
    p.add_argument("--save", default=None, metavar="PREFIX")
    args = p.parse_args()
    changes = json.loads(args.set)
    base = lidar_slam.LidarSlamConfig
    base(**changes)  # a misspelt field stops here
    runs = {}
    original_finish = lidar_slam.LidarSlam.finish

    def finish(self):
        res = original_finish(self)
        runs["last"] = (res, self.wide_searches, self.wide_taken)
        return res

    lidar_slam.LidarSlamConfig = lambda: base(**changes)  # what slam_log_row builds
    lidar_slam.LidarSlam.finish = finish
    relations = read_relations(args.data / bench_logs.INTEL_RELATIONS)
    print(f"set {changes} variant {args.variant}")
    for name in args.logs.split(","):
        log, odometry, metric, _ = bench_logs.SLAM_RUNS[NAMES.index(name)]
        c0 = time.process_time()
        row = bench_logs.slam_log_row(args.data / log, odometry, metric, relations, variant=args.variant)
        cpu = time.process_time() - c0
        res, searched, kept = runs["last"]
        print(
            f"{name:<11} {row['value']:.4f} max {row['max_m']:.3f} loops {row['loops']} >0.5 m "
            f"{row['closures_over_0_5m']} front {row['front_ms']:.1f} ms cpu {cpu:.1f} s wide {searched}/{kept}",
            flush=True,
        )
        if args.save:
            scans = bench_logs.variant_scans(read_log(args.data / log).scans, args.variant)
            np.savez(
                f"{args.save}_{name}.npz", fe=res.front_end_poses, poses=res.poses, scores=res.scores, ref=scans.poses
            )


if __name__ == "__main__":
    main()
