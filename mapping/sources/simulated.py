"""A simulated run (``euclid-slam simulate`` ``.npz``) seen as a real log: what the robot measured, no truth.

:func:`read_simulated_log` gives the scans and the odometry of a
:class:`~sim_lidar.run.SimulatedRun` as a :class:`~mapping.sources.logreader.LidarLog`, so that
``euclid-slam map-log RUN.npz`` maps it with the real-log pipeline (and gives what the same run
exported as a ROS bag gives). The scan poses are the odometry dead-reckoned from the known start
pose; the true poses, labels and movers are not read.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapping.core.se2 import integrate
from mapping.sources.logreader import LidarLog, Scans, Trajectory
from sim_lidar.run import SimulatedRun

__all__ = ["read_simulated_log"]


def read_simulated_log(path: str | Path) -> LidarLog:
    """The robot's view of a simulated run: ranges, beam angles and dead-reckoned odometry poses."""
    run = SimulatedRun.load(path)
    poses = integrate(run.poses[0], run.odometry)
    lidar = run.config.get("lidar", {}) if isinstance(run.config, dict) else {}
    max_range = float(lidar.get("max_range", np.nanmax(run.ranges)))
    scans = Scans(
        times=np.asarray(run.times, dtype=np.float64),
        ranges=np.asarray(run.ranges, dtype=np.float64),
        angles=np.asarray(run.angles, dtype=np.float64),
        poses=poses,
        odom_poses=poses,
        max_range=max_range,
        kind="simulated",
    )
    return LidarLog(
        path=Path(path),
        format="simulated",
        scans=scans,
        odometry=Trajectory(times=scans.times, poses=poses),
        reference=None,
        skipped=0,
    )
