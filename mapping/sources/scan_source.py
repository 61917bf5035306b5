"""The scan source: what the scan loop (:func:`mapping.pipeline.run_scans`) consumes.

A source holds a run's scans and the robot's own motion input, nothing of the truth. It is made
from a simulated run (:meth:`ScanSource.from_simulated_run`) or from a log's scans and the
increments chosen for it (:meth:`ScanSource.from_scans`); a ROS bag reader makes one the same
way. The truth of a simulated run travels separately (:class:`ScanTruth`) and is used only to
score and to draw, never by the filter.

Conventions (docs/ARCHITECTURE.md): ranges in metres with NaN for no return, beam angles in the
sensor frame counter-clockwise, increments ``(dx, dy, dtheta)`` from scan ``k - 1`` to ``k`` in
the frame of ``k - 1`` with row 0 zero, compass headings in radians with NaN where there is none.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from mapping.core.errors import DataFormatError

if TYPE_CHECKING:
    from mapping.sources.logreader import Scans
    from sim_lidar.run import SimulatedRun

__all__ = ["ScanSource", "ScanTruth"]


@dataclass
class ScanSource:
    """A run's scans and motion input, in the order the filter sees them."""

    name: str  # what the run is, for messages and the recording
    times: NDArray[np.float64]  # (S,) seconds
    ranges: NDArray[np.float64]  # (S, B) metres, NaN for no return
    angles: NDArray[np.float64]  # (B,) radians in the sensor frame
    start_pose: NDArray[np.float64]  # (3,) the pose of scan 0: the map frame is anchored there
    increments: NDArray[np.float64] | None = None  # (S, 3) motion input, row 0 zero; None: none (constant velocity)
    compass: NDArray[np.float64] | None = None  # (S,) absolute headings, NaN or None without a compass
    mount: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))  # (3,) sensor pose in the robot frame

    def __post_init__(self) -> None:
        self.times = np.asarray(self.times, dtype=np.float64)
        self.ranges = np.asarray(self.ranges, dtype=np.float64)
        self.angles = np.asarray(self.angles, dtype=np.float64)
        self.start_pose = np.asarray(self.start_pose, dtype=np.float64).reshape(3)
        self.mount = np.asarray(self.mount, dtype=np.float64).reshape(3)
        if self.ranges.ndim != 2 or self.ranges.shape[0] < 2:
            raise DataFormatError(
                f"{self.name}: {self.ranges.shape[0] if self.ranges.ndim else 0} scans; mapping needs at least 2"
            )
        S, B = self.ranges.shape
        if self.times.shape != (S,) or self.angles.shape != (B,):
            raise DataFormatError(
                f"{self.name}: times {self.times.shape} and angles {self.angles.shape} do not match ranges {self.ranges.shape}"
            )
        if self.increments is not None:
            self.increments = np.asarray(self.increments, dtype=np.float64)
            if self.increments.shape != (S, 3):
                raise DataFormatError(f"{self.name}: increments {self.increments.shape}, expected ({S}, 3)")
        if self.compass is not None:
            self.compass = np.asarray(self.compass, dtype=np.float64)
            if self.compass.shape != (S,):
                raise DataFormatError(f"{self.name}: compass {self.compass.shape}, expected ({S},)")
        if np.any(self.mount != 0.0):
            raise DataFormatError(
                f"{self.name}: the sensor is mounted at {tuple(self.mount)} in the robot frame; the mapper takes scans "
                "in the robot frame: convert the beams to the robot frame when reading them"
            )

    def __len__(self) -> int:
        return int(self.ranges.shape[0])

    @classmethod
    def from_simulated_run(cls, run: SimulatedRun, name: str = "simulation") -> ScanSource:
        """The robot's view of a simulated run: ranges, odometry and compass; the truth stays out."""
        return cls(
            name=name,
            times=run.times,
            ranges=run.ranges,
            angles=run.angles,
            start_pose=run.poses[0],  # the known start pose, as in any SLAM system
            increments=run.odometry,
            compass=run.compass,
        )

    @classmethod
    def from_scans(cls, scans: Scans, increments: NDArray[np.float64] | None, name: str) -> ScanSource:
        """A log's scans with the motion input chosen for them (None: no odometry)."""
        return cls(
            name=name,
            times=scans.times,
            ranges=scans.ranges,
            angles=scans.angles,
            start_pose=scans.poses[0],  # the map frame is the log's frame, anchored at the first scan
            increments=increments,
        )


@dataclass
class ScanTruth:
    """What a simulated run knows and the robot does not: for scoring and drawing only."""

    poses: NDArray[np.float64]  # (S, 3) true poses
    mover_positions: NDArray[np.float64]  # (S, N, 2) mover centres

    @classmethod
    def from_simulated_run(cls, run: SimulatedRun) -> ScanTruth:
        return cls(poses=run.poses, mover_positions=run.mover_positions)
