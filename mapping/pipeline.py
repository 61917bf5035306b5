"""The one scan loop: every command and benchmark maps a run through :func:`run_scans`.

A run is a :class:`~mapping.sources.scan_source.ScanSource` (a simulated run, a CARMEN or
``.gfs`` log, a ROS bag), a mapper configuration, the frame of the maps and a recorder. For each
scan the loop

1. predicts the motion: the source's increment, or without odometry the previous estimated
   increment (constant velocity) clipped to the robot's limits;
2. optionally pre-aligns the scan to the map, coarse to fine, from that prediction
   (:func:`mapping.estimation.prealign.prealign`, on the static map or on a local map of the
   recent scans) and hands the mapper the increment to the aligned pose;
3. runs :meth:`mapping.estimation.mapper.Mapper.step` (gate, UKF update, map insertion, occupancy);
4. hands the recorder what it draws. The recorder is never None: a
   :class:`~mapping.outputs.recording.NullRecorder` when recording is off.

The loop does no file input/output of its own, and the truth of a simulated run
(:class:`~mapping.sources.scan_source.ScanTruth`) only reaches the recorder's error plots.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from mapping.core.errors import ConfigError
from mapping.core.se2 import compose, integrate, relative
from mapping.estimation.gate import MOVING, NO_RETURN, STATIC, UNCONFIRMED
from mapping.estimation.kiss_odometry import scan_points
from mapping.estimation.lidar_slam import LidarSlam, LidarSlamConfig, SlamResult
from mapping.estimation.mapper import GridSpec, Mapper, MapperConfig
from mapping.estimation.occupancy import OccupancyGrid
from mapping.estimation.point_map import PointMap, densified_scan_points
from mapping.estimation.prealign import LocalMap, PrealignConfig, clip_increment, prealign
from mapping.estimation.submaps import Submap
from mapping.evaluation.trajectory_metrics import heading_errors, position_errors
from mapping.outputs.recorder import SCALAR_HEADING_ERROR, SCALAR_MS_PER_SCAN, SCALAR_POSITION_ERROR
from mapping.sources.scan_source import ScanSource, ScanTruth

if TYPE_CHECKING:
    from floorplans.floorplan import Floorplan
    from mapping.outputs.recorder import Recorder

__all__ = [
    "FrontEndConfig",
    "RebuiltMap",
    "ScanRunResult",
    "grid_spec",
    "rebuild_grid",
    "rebuild_maps",
    "run_scans",
    "run_slam",
]


@dataclass
class FrontEndConfig:
    """How the loop predicts each scan's motion before the mapper's update."""

    prealign: PrealignConfig = field(default_factory=lambda: PrealignConfig(enabled=False))
    velocity_factor: float = 1.0  # without odometry, the prediction is this times the previous increment
    max_step_m: float = 2.0  # m; without odometry the predicted step is clipped to this length
    max_turn_deg: float = 60.0  # deg; and its rotation to this angle

    def __post_init__(self) -> None:
        if not (math.isfinite(self.velocity_factor) and 0.0 <= self.velocity_factor <= 1.0):
            raise ConfigError(f"velocity_factor={self.velocity_factor!r}: must be in [0, 1] (1: constant velocity)")
        for name in ("max_step_m", "max_turn_deg"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"{name}={value!r}: must be a positive finite number")


@dataclass
class ScanRunResult:
    """Everything one pass of the loop produced."""

    poses: NDArray[np.float64]  # (S, 3) estimated poses
    covariances: NDArray[np.float64]  # (S, 3, 3)
    gate_labels: NDArray[np.int8]  # (S, B)
    total_ms: NDArray[np.float64]  # (S,) wall time per scan, pre-alignment included
    stage_ms: dict[str, NDArray[np.float64]]  # per-stage wall time per scan: gate, update, occupancy, prealign
    points_used: NDArray[np.int64]  # (S,) scan points in the pose update
    odometry_poses: NDArray[np.float64] | None  # (S, 3) dead reckoning of the motion input, None without one
    mapper: Mapper | RebuiltMap  # holds the occupancy grid and the static point map
    slam: SlamResult | None = None  # the pose graph's run, when mapped by lidar SLAM (run_slam)


def grid_spec(poses: NDArray[np.float64], ranges: NDArray[np.float64], resolution: float, margin_m: float | None):
    """The map frame around ``poses``: their extent plus ``margin_m`` (None: the longest return), on whole cells."""
    margin = margin_m
    if margin is None:
        finite = ranges[np.isfinite(ranges)]
        margin = float(finite.max()) if finite.size else 1.0
    margin += 2.0 * resolution
    lo = poses[:, :2].min(axis=0) - margin
    hi = poses[:, :2].max(axis=0) + margin
    lo = np.floor(lo / resolution) * resolution
    width, height = (int(v) for v in np.ceil((hi - lo) / resolution))
    if width * height > 100_000_000:
        raise ConfigError(
            f"the map would have {width} x {height} cells; use a coarser --resolution or a shorter --max-range"
        )
    return GridSpec(shape=(height, width), resolution=resolution, origin=(float(lo[0]), float(lo[1]), 0.0))


def _scan_world(pose: NDArray[np.float64], r: NDArray[np.float64], cos_a, sin_a) -> NDArray[np.float64]:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.column_stack([pose[0] + r * (c * cos_a - s * sin_a), pose[1] + r * (s * cos_a + c * sin_a)])


def run_scans(
    source: ScanSource,
    mapper_config: MapperConfig,
    grid_like: Floorplan | GridSpec,
    recorder: Recorder,
    front_end: FrontEndConfig | None = None,
    truth: ScanTruth | None = None,
    progress: Callable[[int], Any] | None = None,
) -> ScanRunResult:
    """Map ``source`` scan by scan (the module docstring lists the steps).

    Parameters
    ----------
    source : the scans and the motion input
    mapper_config : the mapper's configuration (gate, filter, occupancy, assumed noise)
    grid_like : the frame of the maps (a floor plan is used for its frame only)
    recorder : where each scan is drawn; a NullRecorder to draw nothing
    front_end : the motion prediction and pre-alignment (default: the source's increments as they are)
    truth : a simulated run's truth, for the recorder's error plots only
    progress : called with 1 after each scan (a progress bar's ``update``)
    """
    fe = front_end if front_end is not None else FrontEndConfig()
    mapper = Mapper(mapper_config, grid_like, source.start_pose)
    S, B = source.ranges.shape
    poses = np.empty((S, 3))
    covs = np.empty((S, 3, 3))
    labels = np.empty((S, B), dtype=np.int8)
    total = np.empty(S)
    used = np.zeros(S, dtype=np.int64)
    stages = {name: np.zeros(S) for name in ("gate", "update", "occupancy", "prealign")}
    angles = source.angles
    cos_a, sin_a = np.cos(angles), np.sin(angles)
    odo = integrate(source.start_pose, source.increments) if source.increments is not None else None
    compass = source.compass
    n_local = int(fe.prealign.local_scans) if fe.prealign.enabled else 0
    local = LocalMap(n_local, mapper_config.filter) if n_local > 0 else None
    no_pose = np.full(3, np.nan)
    no_movers = np.empty((0, 2))
    t0_run = float(source.times[0])
    snapshots = ProbabilitySnapshots(mapper.occupancy_grid())
    for k in range(S):
        ranges = source.ranges[k]
        if source.increments is not None:
            u = source.increments[k]
        elif k >= 2:  # constant velocity: the previous estimated increment, within the robot's limits
            u = clip_increment(
                fe.velocity_factor * relative(poses[k - 2], poses[k - 1]), fe.max_step_m, fe.max_turn_deg
            )
        else:
            u = np.zeros(3)
        if fe.prealign.enabled and k >= 1:
            t0 = time.perf_counter()
            target = mapper.filter.map if local is None else local.point_map()
            aligned, _ = prealign(target, compose(poses[k - 1], u), scan_points(ranges, angles), fe.prealign)
            u = relative(poses[k - 1], aligned)
            stages["prealign"][k] = 1e3 * (time.perf_counter() - t0)
        heading = None
        if compass is not None and np.isfinite(compass[k]):
            heading = compass[k]
        res = mapper.step(ranges, angles, u, heading)
        if local is not None:
            local.add(res.pose, ranges, angles, res.labels != MOVING)
        poses[k], covs[k], labels[k] = res.pose, res.covariance, res.labels
        total[k], used[k] = res.total_ms + stages["prealign"][k], res.points_used
        stages["gate"][k], stages["update"][k], stages["occupancy"][k] = res.gate_ms, res.update_ms, res.occupancy_ms

        if recorder.draws_scans:  # what a NullRecorder would discard is not built
            ok = np.isfinite(ranges)
            lab = res.labels[ok]
            scalars = {
                "counts/static": float(np.count_nonzero(lab == STATIC)),
                "counts/moving": float(np.count_nonzero(lab == MOVING)),
                "counts/unconfirmed": float(np.count_nonzero(lab == UNCONFIRMED)),
                "counts/no_return": float(np.count_nonzero(res.labels == NO_RETURN)),
                "counts/points_used": float(res.points_used),
                SCALAR_MS_PER_SCAN: res.total_ms,
            }
            true_pose, movers = no_pose, no_movers
            if truth is not None:
                true_pose = truth.poses[k]
                movers = truth.mover_positions[k] if truth.mover_positions.size else no_movers
                scalars[SCALAR_POSITION_ERROR] = float(position_errors(res.pose[None], true_pose[None])[0])
                scalars[SCALAR_HEADING_ERROR] = float(heading_errors(res.pose[None], true_pose[None])[0])
            t_k = float(source.times[k]) - t0_run
            recorder.log_scan(
                k,
                t_k,
                _scan_world(res.pose, ranges[ok], cos_a[ok], sin_a[ok]),
                lab,
                res.pose,
                res.covariance,
                true_pose,
                odo[k] if odo is not None else no_pose,
                movers,
                scalars,
            )
        if recorder.wants_occupancy(k):
            grid = mapper.occupancy_grid()
            recorder.log_occupancy(k, float(source.times[k]) - t0_run, snapshots, grid.resolution, grid.origin)
        if progress is not None:
            progress(1)
    return ScanRunResult(poses, covs, labels, total, stages, used, odo, mapper)


def probability_or_nan(grid) -> NDArray[np.float64]:
    """Occupancy probability with never-observed cells as NaN (drawn as unknown).

    The probability of :meth:`OccupancyGrid.probability`, evaluated on the observed cells only
    (the same operations per cell; the exponential is most of a snapshot's cost).
    """
    seen = grid.observed()
    out = np.full(seen.shape, np.nan)
    out[seen] = 1.0 - 1.0 / (1.0 + np.exp(grid.log_odds[seen]))
    return out


class ProbabilitySnapshots:
    """:func:`probability_or_nan` of one grid as it changes during a run, computed incrementally.

    Calling the object returns the grid's probabilities now (a new array). Between two calls
    only the cells whose log odds or observed flag changed are evaluated again (a snapshot
    every second of a lab run changes about a fifth of the cells), by the same formula, so every
    snapshot equals :func:`probability_or_nan` of the grid at that moment, bit for bit.
    """

    def __init__(self, grid: OccupancyGrid) -> None:
        self.grid = grid
        self._log_odds: NDArray[np.float64] | None = None  # the log odds of the last snapshot
        self._seen: NDArray[np.bool_] | None = None
        self._p: NDArray[np.float64] | None = None

    def __call__(self) -> NDArray[np.float64]:
        L, seen = self.grid.log_odds, self.grid.observed()
        if self._p is None or self._p.shape != L.shape:
            self._p = probability_or_nan(self.grid)
            self._log_odds, self._seen = L.copy(), seen
            return self._p.copy()
        changed = (L != self._log_odds) | (seen != self._seen)
        now = changed & seen
        self._p[now] = 1.0 - 1.0 / (1.0 + np.exp(L[now]))
        self._p[changed & ~seen] = np.nan
        np.copyto(self._log_odds, L)
        self._seen = seen
        return self._p.copy()


class RebuiltMap:
    """The occupancy grid and the static point map rebuilt from a run's final (optimised) poses."""

    def __init__(self, grid: OccupancyGrid, points: PointMap) -> None:
        self.grid = grid
        self.points = points

    def occupancy_grid(self) -> OccupancyGrid:
        """The rebuilt occupancy grid."""
        return self.grid

    def static_points(self) -> NDArray[np.float64]:
        """``(M, 2)`` the rebuilt static point map (one mean point per voxel), metres."""
        return self.points.points()


def rebuild_grid(
    poses: NDArray[np.float64],
    source: ScanSource,
    labels: NDArray[np.int8],
    mapper_config: MapperConfig,
    resolution: float,
    margin_m: float | None,
) -> OccupancyGrid:
    """The occupancy grid (Moravec and Elfes' log odds, :class:`OccupancyGrid`) of the first ``len(poses)`` scans
    placed at ``poses``; moving points (gate labels) mark nothing."""
    spec = grid_spec(poses, source.ranges, resolution, margin_m)
    grid = OccupancyGrid(spec.shape, spec.resolution, spec.origin, mapper_config.occupancy)
    for k in range(poses.shape[0]):
        r = source.ranges[k]
        grid.update(poses[k], r, source.angles, np.isfinite(r) & (labels[k] != MOVING))
    return grid


def rebuild_maps(
    poses: NDArray[np.float64],
    source: ScanSource,
    labels: NDArray[np.int8],
    mapper_config: MapperConfig,
    resolution: float,
    margin_m: float | None,
) -> RebuiltMap:
    """The occupancy grid (:func:`rebuild_grid`) and the static point map of every scan placed at ``poses``."""
    grid = rebuild_grid(poses, source, labels, mapper_config, resolution, margin_m)
    ox, oy, _ = grid.origin
    h, w = grid.log_odds.shape
    points = PointMap((ox, ox + w * resolution, oy, oy + h * resolution), mapper_config.filter.voxel_size)
    for k in range(poses.shape[0]):
        r = source.ranges[k]
        points.insert(densified_scan_points(poses[k], r, source.angles, labels[k] == STATIC, mapper_config.filter), k)
    return RebuiltMap(grid, points)


def submap_bounds(submaps: Sequence[Submap], poses: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(K, 4)`` each submap's extent ``(xmin, xmax, ymin, ymax)`` in the map frame, placed by the optimised
    pose of its anchor scan in ``poses`` (the submap's points are rigid relative to it)."""
    out = np.zeros((len(submaps), 4))
    for k, sm in enumerate(submaps):
        pts = sm.points()
        if pts.shape[0] == 0:
            out[k] = (*poses[sm.anchor, :1].repeat(2), *poses[sm.anchor, 1:2].repeat(2))
            continue
        frame = compose(poses[sm.anchor], relative(sm.anchor_pose, np.zeros(3)))
        c, s = math.cos(frame[2]), math.sin(frame[2])
        x = frame[0] + c * pts[:, 0] - s * pts[:, 1]
        y = frame[1] + s * pts[:, 0] + c * pts[:, 1]
        out[k] = (x.min(), x.max(), y.min(), y.max())
    return out


def _log_solved_graph(
    slam: LidarSlam,
    source: ScanSource,
    k: int,
    t: float,
    mapper_config: MapperConfig,
    resolution: float,
    margin_m: float | None,
    recorder: Recorder,
) -> None:
    """After a graph optimisation at scan ``k``: the occupancy grid rebuilt from the optimised poses of scans
    ``0..k`` and the pose graph, so the recording shows the map straighten whenever loops close."""
    poses = np.array(slam.graph.poses).reshape(-1, 3)
    grid = rebuild_grid(poses, source, np.array(slam.labels), mapper_config, resolution, margin_m)
    recorder.log_rebuilt_map(k, t, lambda: probability_or_nan(grid), grid.resolution, grid.origin)
    edges = np.array([(e.i, e.j) for e in slam.graph.loops], dtype=np.int64).reshape(-1, 2)
    recorder.log_pose_graph(k, t, poses, edges, np.array(slam.local).reshape(-1, 3), submap_bounds(slam.submaps, poses))


def run_slam(
    source: ScanSource,
    slam_config: LidarSlamConfig,
    mapper_config: MapperConfig,
    resolution: float,
    margin_m: float | None,
    recorder: Recorder,
    progress: Callable[[int], Any] | None = None,
) -> tuple[ScanRunResult, SlamResult]:
    """Map ``source`` with lidar SLAM on submaps, loop closure and the pose graph (:mod:`mapping.estimation.lidar_slam`).

    The source's increments, when it has them, are the front end's prediction; without them it
    predicts by constant velocity. The recorder draws each scan at its front-end pose; the maps
    are rebuilt from the optimised poses at the end (:func:`rebuild_maps`), and the recorder gets
    the pose graph (``log_pose_graph``): the submaps' extents, the loop edges and the trajectory
    before (the front end's) and after optimisation.
    """
    slam = LidarSlam(slam_config, source.start_pose)
    S = source.ranges.shape[0]
    angles = source.angles
    cos_a, sin_a = np.cos(angles), np.sin(angles)
    odo = integrate(source.start_pose, source.increments) if source.increments is not None else None
    no_pose = np.full(3, np.nan)
    no_movers = np.empty((0, 2))
    t0_run = float(source.times[0])
    solves = 0
    for k in range(S):
        ranges = source.ranges[k]
        u = source.increments[k] if (source.increments is not None and k > 0) else None
        pose = slam.step(ranges, angles, u)
        lab = slam.labels[-1]
        if slam.solves != solves and recorder.draws_scans:
            solves = slam.solves
            _log_solved_graph(
                slam, source, k, float(source.times[k]) - t0_run, mapper_config, resolution, margin_m, recorder
            )
        if recorder.draws_scans:  # what a NullRecorder would discard is not built
            ok = np.isfinite(ranges)
            scalars = {
                "counts/static": float(np.count_nonzero(lab[ok] == STATIC)),
                "counts/moving": float(np.count_nonzero(lab[ok] == MOVING)),
                "slam/match_score": float(slam.scores[-1]),
                "slam/loops": float(len(slam.graph.loops)),
                SCALAR_MS_PER_SCAN: slam.front_ms[-1] + slam.back_ms[-1],
            }
            recorder.log_scan(
                k,
                float(source.times[k]) - t0_run,
                _scan_world(pose, ranges[ok], cos_a[ok], sin_a[ok]),
                lab[ok],
                pose,
                np.zeros((3, 3)),
                no_pose,
                odo[k] if odo is not None else no_pose,
                no_movers,
                scalars,
            )
        if progress is not None:
            progress(1)
    res = slam.finish()
    t0 = time.perf_counter()
    maps = rebuild_maps(res.poses, source, res.labels, mapper_config, resolution, margin_m)
    rebuild_ms = 1e3 * (time.perf_counter() - t0)
    recorder.log_pose_graph(
        S - 1,
        float(source.times[-1]) - t0_run,
        res.poses,
        np.array([(e.i, e.j) for e in res.loops], dtype=np.int64).reshape(-1, 2),
        res.front_end_poses,
        submap_bounds(res.submaps, res.poses),
    )
    total = res.front_ms + res.back_ms
    total[-1] += rebuild_ms
    stages = {"front_end": res.front_ms, "back_end": res.back_ms}
    covs = np.zeros((S, 3, 3))
    used = np.array([np.count_nonzero(row == STATIC) for row in res.labels], dtype=np.int64)
    return ScanRunResult(res.poses, covs, res.labels, total, stages, used, odo, maps, res), res
