"""Does ``map_closures`` (place recognition on density maps) find loops the lidar SLAM misses?

Issue 13 asks to try a place-recognition library for loops beyond the loop search's window and to
keep it only if it helps. ``map_closures`` (Gupta et al., ICRA 2024: ORB features on bird's-eye
density images of local maps, matched with a binary search tree, verified with RANSAC) cannot be a
dependency of the project as it stands: its 2.2.0 wheel pins ``numpy<2.3``, and the lock has
numpy 2.4. So the trial runs in two interpreters:

1. ``dump`` (the project's ``.venv``): maps each shared CARMEN log with the default lidar SLAM
   (``LidarSlam``) and writes, per submap, its points in the frame of its first scan (the front
   end's poses, as the submap holds them), the log's corrected pose of that scan (the reference,
   used only to score), and the scan pairs of the closures the SLAM accepted.
2. ``score`` (any Python with ``map_closures`` installed): feeds the submaps to ``MapClosures`` in
   order, as its own pipeline feeds local maps, and scores every candidate against the reference:
   correct when its relative pose is within ``--tol-m`` and ``--tol-deg`` of the reference's, and
   *new* when no accepted closure of the SLAM joins the two submaps' scans.

A candidate that is correct and new is a loop the SLAM missed; wrong candidates are what a back end
would have to reject. The result and the commands are in docs/real_logs.md, "Place recognition".

Usage::

    .venv/bin/python scripts/place_recognition_trial.py dump --out /tmp/pr
    python3 -m venv /tmp/mc && /tmp/mc/bin/pip install map_closures
    /tmp/mc/bin/python scripts/place_recognition_trial.py score /tmp/pr
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

LOGS = (
    "intel.gfs.log",
    "seattle-corrected.log.gz",
    "orebro-corrected.log.gz",
    "belgioioso-corrected.log.gz",
    "fhw-corrected.log.gz",
    "acapulco-corrected.log.gz",
)


def _se2_relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a^-1 * b`` for SE(2) poses ``(x, y, theta)`` (``mapping.core.se2.relative``, which ``score`` cannot import:
    its interpreter has map_closures and numpy, not numba)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, math.atan2(math.sin(b[2] - a[2]), math.cos(b[2] - a[2]))])


def dump(data: Path, out: Path, logs: list[str]) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from mapping.core.se2 import relative
    from mapping.estimation.lidar_slam import LidarSlam, LidarSlamConfig
    from mapping.estimation.point_map import scan_to_world
    from mapping.sources.logreader import read_log

    out.mkdir(parents=True, exist_ok=True)
    for name in logs:
        path = data / name
        if not path.exists():
            print(f"{name}: not found, skipped")
            continue
        log = read_log(path)
        scans = log.scans
        cfg = LidarSlamConfig()
        slam = LidarSlam(cfg, scans.poses[0])
        for k in range(len(scans)):
            slam.step(scans.ranges[k], scans.angles, None)
        res = slam.finish()
        fe = res.front_end_poses
        maps, anchors, spans = [], [], []
        for sm in res.submaps:
            idx = np.asarray(sm.scans, dtype=np.int64)
            pts = []
            for k in idx:
                r = scans.ranges[k]
                ok = np.isfinite(r) & (r >= cfg.min_range_m) & (r <= cfg.max_range_m)
                pts.append(scan_to_world(relative(fe[sm.anchor], fe[k]), r[ok], scans.angles[ok]))
            maps.append(np.concatenate(pts, axis=0))
            anchors.append(sm.anchor)
            spans.append((int(idx.min()), int(idx.max())))
        loops = np.array([(e.i, e.j) for e in res.loops], dtype=np.int64).reshape(-1, 2)
        np.savez_compressed(
            out / f"{name}.npz",
            counts=np.array([m.shape[0] for m in maps]),
            points=np.concatenate(maps, axis=0),
            anchors=np.array(anchors),
            spans=np.array(spans),
            reference=scans.poses[np.array(anchors)],
            loops=loops,
        )
        print(f"{name}: {len(maps)} submaps, {len(loops)} accepted closures")
    return 0


def score(folder: Path, tol_m: float, tol_deg: float, resolution: float, min_inliers: int) -> int:
    from map_closures.config import MapClosuresConfig
    from map_closures.map_closures import MapClosures

    print(
        f"density_map_resolution {resolution} m, candidates with more than {min_inliers} inliers; "
        f"correct = within {tol_m} m and {tol_deg} deg of the reference"
    )
    print("| log | submaps | candidates | correct | wrong | correct and new (no SLAM closure between the two) |")
    print("|---|---|---|---|---|---|")
    for name in LOGS:
        f = folder / f"{name}.npz"
        if not f.exists():
            continue
        d = np.load(f)
        maps = np.split(d["points"], np.cumsum(d["counts"])[:-1])
        spans, ref, loops = d["spans"], d["reference"], d["loops"]
        mc = MapClosures(MapClosuresConfig(density_map_resolution=resolution))
        cands = []
        for q, pts in enumerate(maps):
            xyz = np.column_stack([pts, np.zeros(len(pts))]).astype(np.float64)
            for c in mc.get_closures(q, xyz):
                if c.number_of_inliers > min_inliers:
                    cands.append((int(c.source_id), int(c.target_id), np.asarray(c.pose)))
        correct = wrong = new = 0
        for i, j, T in cands:
            # T is the pose of map i's (the older map's) anchor in the frame of map j's (the query's)
            est = np.array([T[0, 3], T[1, 3], math.atan2(T[1, 0], T[0, 0])])
            expect = _se2_relative(ref[j], ref[i])
            turn = math.atan2(math.sin(est[2] - expect[2]), math.cos(est[2] - expect[2]))
            if math.hypot(*(est[:2] - expect[:2])) <= tol_m and abs(math.degrees(turn)) <= tol_deg:
                correct += 1
                (a0, a1), (b0, b1) = spans[i], spans[j]
                in_a = (loops >= a0) & (loops <= a1)
                in_b = (loops >= b0) & (loops <= b1)
                joined = ((in_a[:, 0] & in_b[:, 1]) | (in_b[:, 0] & in_a[:, 1])).any()
                new += int(not joined)
            else:
                wrong += 1
        print(f"| {name} | {len(maps)} | {len(cands)} | {correct} | {wrong} | {new} |")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("dump", help="map the shared logs and write their submaps (project .venv)")
    a.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data" / "lidar")
    a.add_argument("--out", type=Path, required=True)
    a.add_argument("--logs", nargs="+", default=list(LOGS), help="file names in --data")
    b = sub.add_parser("score", help="run map_closures on the dumped submaps and score its candidates")
    b.add_argument("folder", type=Path)
    b.add_argument("--tol-m", type=float, default=0.5)
    b.add_argument("--tol-deg", type=float, default=5.0)
    b.add_argument("--resolution", type=float, default=0.5, help="density_map_resolution, m")
    b.add_argument("--min-inliers", type=int, default=5, help="keep candidates with more inliers (map_closures: 5)")
    args = ap.parse_args()
    try:
        if args.cmd == "dump":
            return dump(args.data, args.out, args.logs)
        return score(args.folder, args.tol_m, args.tol_deg, args.resolution, args.min_inliers)
    except ImportError as e:
        print(f"place_recognition_trial: {e}; see the usage in this script's docstring", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
