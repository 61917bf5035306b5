"""Benchmark reading ROS bags against reading the same scans as a CARMEN log (``euclid-slam bench-rosbag``).

A synthetic run of ``--scans`` scans (``--beams`` beams each, seeded ranges, a smooth path) is
written once as a CARMEN log (:func:`~mapping.sources.logreader.write_carmen`) and once per bag
format (:func:`~mapping.outputs.rosbag_writer.write_bag`: ROS 2 mcap, ROS 2 sqlite3, ROS 1), then
each is read ``--repeats`` times into a :class:`~mapping.sources.logreader.LidarLog`
(:func:`~mapping.sources.logreader.read_log`, :func:`~mapping.sources.rosbag.read_bag`). Printed:
the median, minimum and maximum seconds per read, and the ratio of each bag's median to the
CARMEN reader's median measured in the same run (the figure that survives a loaded machine).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from mapping.commands.argtypes import positive_int
from mapping.outputs.rosbag_writer import BAG_FORMATS, BagContent, write_bag
from mapping.sources.logreader import read_log, write_carmen
from mapping.sources.rosbag import read_bag


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``euclid-slam bench-rosbag``."""
    parser.add_argument("--scans", type=positive_int, default=10_000, help="scans in the run")
    parser.add_argument("--beams", type=positive_int, default=360, help="beams per scan")
    parser.add_argument("--repeats", type=positive_int, default=3, help="timed reads of each file")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic ranges")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")


def synthetic_content(scans: int, beams: int, seed: int) -> BagContent:
    """A run of ``scans`` scans of ``beams`` beams at 10 Hz along a circle, ranges 0.5-20 m with 2 % no returns."""
    rng = np.random.default_rng(seed)
    t = 100.0 + 0.1 * np.arange(scans)
    phase = 0.01 * np.arange(scans)
    poses = np.column_stack([5.0 * np.cos(phase), 5.0 * np.sin(phase), phase + np.pi / 2])
    ranges = rng.uniform(0.5, 20.0, size=(scans, beams))
    ranges[rng.random((scans, beams)) < 0.02] = np.nan
    angles = np.linspace(-np.pi / 2, np.pi / 2, beams)
    return BagContent(times=t, ranges=ranges, angles=angles, range_min=0.0, range_max=30.0, odom_poses=poses)


def _time(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def run(args: argparse.Namespace) -> int:
    """Write the files, time the readers, print the table."""
    content = synthetic_content(args.scans, args.beams, args.seed)
    res = float(content.angles[1] - content.angles[0])
    results: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory(prefix="bench_rosbag_") as tmp:
        work = Path(tmp)
        carmen = write_carmen(
            work / "run.log",
            content.times,
            content.ranges,
            content.odom_poses,
            max_range=30.0,
            params={"laser_front_laser_resolution": f"{np.degrees(res):.12f}"},
        )
        files = {"carmen": carmen}
        for fmt in BAG_FORMATS:
            files[fmt] = write_bag(work / ("run.bag" if fmt == "ros1" else f"run_{fmt}"), content, fmt)
        readers = {"carmen": lambda: read_log(carmen)}
        for fmt in BAG_FORMATS:
            readers[fmt] = lambda p=files[fmt]: read_bag(p)
        for name, fn in readers.items():
            fn()  # warm the page cache and the imports
            times = _time(fn, args.repeats)
            results[name] = {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times)}
    base = results["carmen"]["median_s"]
    print(f"reading {args.scans} scans of {args.beams} beams, median of {args.repeats} reads")
    print(f"  {'reader':<14} {'median s':>9} {'min s':>7} {'max s':>7} {'/ CARMEN':>9}")
    for name, r in results.items():
        r["ratio_to_carmen"] = r["median_s"] / base
        print(f"  {name:<14} {r['median_s']:9.2f} {r['min_s']:7.2f} {r['max_s']:7.2f} {r['ratio_to_carmen']:9.2f}")
    if args.json is not None:
        from mapping.core.fileio import atomic_write

        with atomic_write(args.json) as fh:
            json.dump({"scans": args.scans, "beams": args.beams, "results": results}, fh, indent=2)
    return 0
