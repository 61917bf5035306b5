"""Which trajectory is the more consistent where it revisits a place: an estimate or the log's own corrected poses?

An aligned RMSE against a corrected Radish log measures the distance to another SLAM's result, not
to the truth. This check needs no ground truth: it takes the pairs of scans at least
``--min-separation`` scans apart in order and less than ``--radius`` apart in both trajectories
(at most ``--pairs``, drawn by a seeded generator), and in each pair the fraction of the later
scan's returns within ``--within`` of the earlier scan's, with the later scan placed by each
trajectory's relative pose. The trajectory that places revisits better is the more consistent
one there (docs/real_logs.md, "Accuracy (session 6)").

    .venv/bin/euclid-slam map-log ../shared/data/lidar/fhw-corrected.log.gz --odometry none \
        --no-record --out /tmp/fhw -q
    .venv/bin/python scripts/revisit_overlap.py ../shared/data/lidar/fhw-corrected.log.gz /tmp/fhw/estimate.tum
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from mapping.core.se2 import relative
from mapping.outputs.export import read_tum
from mapping.sources.logreader import read_log


def _points(ranges: NDArray[np.float64], angles: NDArray[np.float64], max_range: float) -> NDArray[np.float64]:
    r = np.asarray(ranges, dtype=np.float64)
    ok = np.isfinite(r) & (r > 0.1) & (r < max_range)
    return np.column_stack([r[ok] * np.cos(angles[ok]), r[ok] * np.sin(angles[ok])])


def _placed(pose: NDArray[np.float64], pts: NDArray[np.float64]) -> NDArray[np.float64]:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.column_stack([pose[0] + c * pts[:, 0] - s * pts[:, 1], pose[1] + s * pts[:, 0] + c * pts[:, 1]])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path, help="a corrected Radish log (its poses are the reference)")
    ap.add_argument("estimate", type=Path, help="the estimate, TUM, one pose per scan in scan order")
    ap.add_argument("--min-separation", type=int, default=60, help="scans apart in order (default 60)")
    ap.add_argument("--radius", type=float, default=2.0, help="m apart in both trajectories (default 2)")
    ap.add_argument("--within", type=float, default=0.1, help="m; a return this near counts (default 0.1)")
    ap.add_argument("--max-range", type=float, default=30.0, help="m; farther returns are left out (default 30)")
    ap.add_argument("--pairs", type=int, default=400, help="at most this many pairs (default 400)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--by-segment", type=int, default=0, metavar="N", help="also print the figures per N scans of the later scan"
    )
    args = ap.parse_args(argv)
    scans = read_log(args.log).scans
    ref = scans.poses
    _, est = read_tum(args.estimate)
    if est.shape[0] != ref.shape[0]:
        print(f"error: {args.estimate} has {est.shape[0]} poses, the log {ref.shape[0]} scans", file=sys.stderr)
        return 2
    n = ref.shape[0]
    pairs = [
        (a, b)
        for a in range(n)
        for b in range(a + args.min_separation, n)
        if math.hypot(*(ref[a, :2] - ref[b, :2])) < args.radius and math.hypot(*(est[a, :2] - est[b, :2])) < args.radius
    ]
    if len(pairs) > args.pairs:
        pick = np.sort(np.random.default_rng(args.seed).choice(len(pairs), args.pairs, replace=False))
        pairs = [pairs[i] for i in pick]
    if not pairs:
        print("no revisits")
        return 0
    f_ref, f_est = [], []
    for a, b in pairs:
        pa, pb = (
            _points(scans.ranges[a], scans.angles, args.max_range),
            _points(scans.ranges[b], scans.angles, args.max_range),
        )
        tree = cKDTree(pa)
        f_ref.append(np.mean(tree.query(_placed(relative(ref[a], ref[b]), pb))[0] < args.within))
        f_est.append(np.mean(tree.query(_placed(relative(est[a], est[b]), pb))[0] < args.within))
    fr, fe = np.array(f_ref), np.array(f_est)
    print(
        f"{len(pairs)} revisit pairs; returns within {args.within} m: reference {fr.mean():.3f}, estimate {fe.mean():.3f}; "
        f"estimate better by 0.02 in {np.mean(fe > fr + 0.02):.2f} of the pairs, worse in {np.mean(fe < fr - 0.02):.2f}"
    )
    if args.by_segment > 0:
        later = np.array([b for _, b in pairs])
        for start in range(0, n, args.by_segment):
            m = (later >= start) & (later < start + args.by_segment)
            if m.any():
                print(
                    f"  scans {start}-{start + args.by_segment - 1}: {int(m.sum())} pairs, reference {fr[m].mean():.3f}, "
                    f"estimate {fe[m].mean():.3f}, better in {np.mean(fe[m] > fr[m] + 0.02):.2f}, "
                    f"worse in {np.mean(fe[m] < fr[m] - 0.02):.2f}"
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
