"""Size of a long recording with every scan and thinned (the ``recording`` config's defaults).

Synthetic 360-beam scans on a circle and a 420 x 320-cell occupancy grid (the lab's) every 10
scans, recorded twice with :class:`mapping.outputs.recording.RerunRecorder`: every scan, and
every scan up to ``full_detail_scans`` then every ``thin_every``-th. Prints the file sizes::

    .venv/bin/python scripts/recording_size.py --scans 40000 --out /tmp/recording_size
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mapping.config import RecordingConfig
from mapping.outputs.recording import RerunRecorder


def record(path: Path, n: int, full_detail_scans: int | None, thin_every: int) -> int:
    """Write ``n`` synthetic scans to ``path``; returns the file size in bytes."""
    rng = np.random.default_rng(0)
    angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    grid = np.full((320, 420), np.nan)
    with RerunRecorder(path, occupancy_every=10, full_detail_scans=full_detail_scans, thin_every=thin_every) as rec:
        for k in range(n):
            th = 1e-3 * k
            pose = np.array([10 + 6 * np.cos(th), 8 + 6 * np.sin(th), th])
            r = 4.0 + 0.01 * rng.standard_normal(360)
            points = pose[:2] + r[:, None] * np.column_stack([np.cos(angles + th), np.sin(angles + th)])
            scalars = {"errors/position_m": 0.01, "errors/heading_rad": 0.001, "timing/ms_per_scan": 0.7}
            rec.log_scan(k, 0.1 * k, points, np.zeros(360, np.int8), pose, 1e-6 * np.eye(3), pose, pose, [], scalars)
            if rec.wants_occupancy(k):
                grid[: 1 + (k // 10) % 320, :] = 0.2  # a growing known area
                rec.log_occupancy(k, 0.1 * k, grid, 0.05, (0.0, 0.0))
    return path.stat().st_size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=40_000)
    parser.add_argument("--out", type=Path, default=Path("/tmp/recording_size"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    cfg = RecordingConfig()
    full = record(args.out / "every_scan.rrd", args.scans, None, 1)
    thin = record(args.out / "thinned.rrd", args.scans, cfg.full_detail_scans, cfg.thin_every)
    for name, size in (("every scan", full), (f"thinned ({cfg.full_detail_scans}, 1 in {cfg.thin_every})", thin)):
        print(f"{name}: {args.scans} scans, {size / 1e6:.1f} MB ({size / args.scans / 1e3:.2f} kB per scan)")
    print(f"thinned / every scan: {thin / full:.3f}")


if __name__ == "__main__":
    main()
