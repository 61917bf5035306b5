"""Convert a CARMEN log or a GMapping ``.gfs`` file into a ROS bag (``euclid-slam convert LOG --bag DIR``).

The bag (:mod:`mapping.outputs.rosbag_writer`) holds one ``/scan`` per laser record, stamped with
the record's logger time, and ``/odom`` and ``/tf`` ``odom -> base_link`` at each scan's stamp
holding the pose the record attaches to the scan (the pose ``map-log --odometry log`` uses; for
CARMEN the laser's pose, so the laser is mounted at ``base_link``'s origin). The receive times
follow the log's record order where its stamps run backwards (four scans of the Intel log), so
the bag plays in the log's order. The log's separate ``ODOM`` records are not written.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mapping.core.errors import DataFormatError
from mapping.outputs.rosbag_writer import BAG_FORMATS, DEFAULT_BAG_FORMAT, BagContent, check_bag_path, write_bag
from mapping.sources.logreader import read_log


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``euclid-slam convert``."""
    parser.add_argument("log", metavar="LOG", type=Path, help="CARMEN log or GMapping .gfs file (plain or gzip)")
    parser.add_argument("--bag", type=Path, required=True, metavar="DIR", help="the bag to write")
    parser.add_argument(
        "--bag-format",
        choices=BAG_FORMATS,
        default=DEFAULT_BAG_FORMAT,
        help="ROS 2 bag with mcap storage (a name ending in .mcap: one plain MCAP file), ROS 2 sqlite3, or ROS 1 .bag",
    )
    parser.add_argument("--lenient", action="store_true", help="skip and count malformed log lines instead of failing")


def log_content(lidar_log) -> BagContent:
    """A log's scans and scan poses as bag content (no truth, no movers, no map)."""
    scans = lidar_log.scans
    a = scans.angles
    if len(a) > 1 and not np.allclose(np.diff(a), a[1] - a[0], rtol=1e-9, atol=1e-12):
        raise DataFormatError(f"{lidar_log.path}: the beam angles are not evenly spaced; a LaserScan cannot hold them")
    dt = float(np.median(np.abs(np.diff(scans.times)))) if len(scans) > 1 else 0.0
    return BagContent(
        times=scans.times,
        ranges=scans.ranges,
        angles=a,
        range_min=0.0,
        range_max=float(scans.max_range),
        odom_poses=scans.poses,
        scan_time=dt,
    )


def run(args: argparse.Namespace) -> int:
    """Read the log and write the bag."""
    check_bag_path(args.bag, args.bag_format)
    lidar_log = read_log(args.log, lenient=args.lenient)
    path = write_bag(args.bag, log_content(lidar_log), args.bag_format)
    scans = lidar_log.scans
    print(f"{args.log}: {len(scans)} {scans.kind} scans of {scans.ranges.shape[1]} beams")
    print(f"wrote {path} ({args.bag_format})")
    return 0
