"""The Mapper: gate, scan-to-map UKF and occupancy grid, one lidar scan at a time.

Per scan (:meth:`Mapper.step`):

1. predict the pose with the odometry increment, less the odometry's estimated scale and heading
   drift (:class:`~mapping.estimation.scan_filter.OdometryBias`, learnt from the posteriors after
   each step), and correct the heading with the compass;
2. gate the scan (:mod:`mapping.estimation.gate`) with the robot's own motion estimate from the previous
   posterior to this prediction, and for the adaptive gate the static map seen from the
   predicted pose;
3. correct the pose with the gated points against the static point map
   (:class:`mapping.estimation.scan_filter.ScanPoseFilter`), then add the static points to that map;
4. integrate the scan into the occupancy grid: static and unconfirmed points mark their cell
   occupied, moving points only clear the free space in front of them.

Mixed pixels (:func:`mixed_pixels`) and, when configured, veiled points (:func:`veiled_points`)
enter neither map nor the update.

The first scan is taken at the known start pose and initialises both maps with every return.
No input/output happens here; the caller owns files, terminals and viewers.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from floorplans.floorplan import Floorplan
from mapping.core.errors import ConfigError, DataFormatError, EstimationError
from mapping.core.jit_cache import drop_stale_kernels
from mapping.core.se2 import angle_residual, cos_sin
from mapping.estimation.compiled_step import (
    DIVERGED,
    FALLBACK_PREDICT,
    FALLBACK_UPDATE,
    GATE_CODES,
    NEED_CAPACITY,
    NEW_LAYOUT,
    StepBuffers,
    StepParams,
    free_at,
    map_evidence,
    mapper_step,
    mixed_pixel_beams,
    pack_params,
    veiled_beams,
)
from mapping.estimation.gate import (
    MOVING,
    NO_RETURN,
    STATIC,
    UNCONFIRMED,
    GateConfig,
    adaptive_labels,
    adaptive_threshold,
    beam_layout,
    default_epsilon,
    euclidean_labels,
    hold_tracked,
    predict_scan,
    propagate_to_objects,
    spans_full_turn,
    track_memory,
)
from mapping.estimation.occupancy import OccupancyConfig, OccupancyGrid
from mapping.estimation.scan_filter import FilterNoise, ScanFilterConfig, ScanPoseFilter

__all__ = ["GridSpec", "Mapper", "MapperConfig", "StepResult"]


@dataclass
class MapperConfig:
    """The mapper's stages and the noise levels its filter assumes.

    Notes
    -----
    Two defaults trade a little accuracy for half the cost of a scan (BENCHMARKS.md, "The mapper's
    step against KISS-ICP (session 13, mapper)", has the measurements).

    *The scan update's points* (``filter.max_points`` 90, ``filter.iterations`` 2). The update is
    the UKF's ``x = x_pred + K (z - z_hat)`` (Woodbury form, :func:`~mapping.estimation.scan_filter._iterated_update`)
    over the gated points, 90 of them evenly spread in beam order (``numpy.linspace`` over the
    selected returns), after one coarse pass with every third of them (30) that only moves the
    point where the map is searched. The pose has 3 degrees of freedom; the information of
    ``N`` points grows as ``N`` only while their errors are independent, and neighbouring returns
    on one wall share the error of the map's voxel means and of the pose, so most of what 360
    points add is repeated: on the lab run the ATE grows from 2.1 to 3.2 mm (KISS-ICP at its best
    voxel: 24 mm), less than the ``sqrt(360 / 90) = 2`` of independent errors. The passes are a
    fixed number (no early stop), so the estimate stays a continuous function of the input.

    *The free space of every third ray* (``free_space_stride`` 3). Scan ``k`` traces the free
    space of beams ``j = k (mod 3)`` and marks every endpoint. At 10 Hz the robot moves about
    4 cm between scans (a 5 cm cell), so consecutive scans' rays cross nearly the same cells; a
    cell takes at most one miss a scan, and the far miss ``logit(p_miss_far)`` = -2.0 is the free
    clamp, so one traversal clears it: each direction traced once in three scans (0.3 s) clears the
    same free space, and a ray over clamped cells costs almost nothing (the block counts of
    :mod:`~mapping.estimation.occupancy`).
    """

    gate: GateConfig = field(default_factory=GateConfig)
    # the scan update's points and passes: 90 points of the gated scan, evenly spread in beam order, and one
    # coarse pass (30 points) before the final one; MapperConfig says why (BENCHMARKS.md, session 13, mapper)
    filter: ScanFilterConfig = field(default_factory=lambda: ScanFilterConfig(max_points=90, iterations=2))
    occupancy: OccupancyConfig = field(default_factory=OccupancyConfig)
    noise: FilterNoise = field(default_factory=FilterNoise)
    use_unconfirmed: bool = False  # let unconfirmed points (no counterpart yet) into the pose update
    prune_every: int = 10  # scans between removals of static-map points in known free space (0: never)
    veil_angle_deg: float = 0.0  # degrees; drop veiled points (see veiled_points) from the maps and update (0: keep)
    mixed_pixel_sigmas: float = 6.0  # drop mixed pixels (see mixed_pixels) off their neighbours' surfaces by
    # more than this many noise.range_sigma (0: keep)
    # rays whose free space a scan traces in the occupancy grid: every free_space_stride-th beam, starting at
    # the scan number modulo the stride (1: every ray; every scan still marks all its endpoints)
    free_space_stride: int = 3

    def __post_init__(self) -> None:
        if int(self.free_space_stride) < 1:
            raise ConfigError(f"MapperConfig.free_space_stride={self.free_space_stride}: use 1 (every ray) or more")
        if int(self.prune_every) < 0:
            raise ConfigError(f"MapperConfig.prune_every={self.prune_every}: use 0 (never) or a positive scan count")
        if not 0.0 <= float(self.veil_angle_deg) < 90.0:
            raise ConfigError(f"MapperConfig.veil_angle_deg={self.veil_angle_deg}: use an angle in [0, 90) degrees")
        if not (math.isfinite(float(self.mixed_pixel_sigmas)) and float(self.mixed_pixel_sigmas) >= 0.0):
            raise ConfigError(
                f"MapperConfig.mixed_pixel_sigmas={self.mixed_pixel_sigmas}: use a number of range sigmas >= 0 (0: off)"
            )


def veiled_points(ranges: ArrayLike, angles: ArrayLike, veil_angle_deg: float) -> NDArray[np.bool_]:
    """Beams whose point is *veiled*: the segment to a neighbouring beam's point lies within
    ``veil_angle_deg`` of the beam's own line.

    This is the shadow-point test of laser filtering (the ``ScanShadowsFilter`` of ROS
    ``laser_filters``; Tuley, Vandapel & Hebert, "Analysis and removal of artifacts in 3-D LADAR
    data", ICRA 2005): a mixed pixel at a depth edge lies on its beam between the near and the far
    surface, so the lines to both neighbours run almost along the beam; the edge points of both
    surfaces and points on a surface seen at a grazing incidence below the angle go too.
    Neighbours wrap round when the beams span a full turn
    (:func:`~mapping.estimation.compiled_step.veiled_beams`, the kernel the compiled step runs).

    Parameters
    ----------
    ranges : array_like, shape (B,)
        Metres, NaN for no return.
    angles : array_like, shape (B,)
        Beam angles in the robot frame, radians, in scan order.
    veil_angle_deg : float
        The angle; 0 veils nothing.

    Returns
    -------
    ``(B,)`` bool.
    """
    r, a, out = _scan_and_mask(ranges, angles)
    if veil_angle_deg <= 0.0 or r.shape[0] < 3:
        return out
    veiled_beams(r, *cos_sin(a), math.cos(math.radians(veil_angle_deg)), _full_turn(a), out)
    return out


def mixed_pixels(ranges: ArrayLike, angles: ArrayLike, tol: float) -> NDArray[np.bool_]:
    """Beams whose point lies on neither neighbouring surface: a mixed pixel at a depth edge.

    A beam that falls on a depth edge returns a range between the near and the far surface (Hebert
    & Krotkov 1992; Tuley, Vandapel & Hebert, ICRA 2005): a
    point in free space. Beam ``j`` is one when its range lies between its neighbours' ranges,
    more than ``tol`` from each, and its point lies more than ``tol`` from the line continued
    through the two points before it (``j-2, j-1``) and from the line through the two after it
    (``j+1, j+2``). A point of a surface lies on at least one of the two lines (an object's edge
    point on its own side's), a thin object's point is nearer than both neighbours, and a point
    seen at a grazing incidence lies on both lines: all of them stay. Neighbours wrap round when
    the beams span a full turn (:func:`~mapping.estimation.compiled_step.mixed_pixel_beams`).

    Parameters
    ----------
    ranges : array_like, shape (B,)
        Metres, NaN for no return.
    angles : array_like, shape (B,)
        Beam angles in the robot frame, radians, in scan order.
    tol : float
        Metres; 0 finds none.

    Returns
    -------
    ``(B,)`` bool.
    """
    r, a, out = _scan_and_mask(ranges, angles)
    if tol <= 0.0:
        return out
    mixed_pixel_beams(r, *cos_sin(a), float(tol), _full_turn(a), out)
    return out


def _scan_and_mask(
    ranges: ArrayLike, angles: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """The scan as flat float64 arrays and an all-False mask of its beams, for the beam tests above."""
    r = np.ascontiguousarray(ranges, dtype=np.float64).reshape(-1)
    a = np.ascontiguousarray(angles, dtype=np.float64).reshape(-1)
    return r, a, np.zeros(r.shape[0], dtype=bool)


def _full_turn(a: NDArray[np.float64]) -> bool:
    """The beams ``a`` (radians, in scan order) span a full turn: the last neighbours the first."""
    if a.shape[0] < 2:
        return False
    return spans_full_turn(float(a[-1] - a[0]), float(np.median(np.abs(np.diff(a)))))


@dataclass(frozen=True)
class GridSpec:
    """The frame of the maps when no floor plan is given: cells, resolution and origin."""

    shape: tuple[int, int]  # (height, width) cells
    resolution: float  # m per cell
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)  # world pose of cell (0, 0)'s corner


@dataclass
class StepResult:
    """What one :meth:`Mapper.step` produced.

    ``labels`` are the gate labels of the scan's beams (:data:`~mapping.estimation.gate.STATIC`, ...);
    times are wall-clock milliseconds per stage: ``gate_ms`` the gate, ``update_ms`` the UKF
    (prediction, compass, scan update) and the static-map insertion, ``occupancy_ms`` the
    occupancy grid, ``total_ms`` the whole step.
    """

    pose: NDArray[np.float64]  # (3,) posterior pose
    covariance: NDArray[np.float64]  # (3, 3)
    labels: NDArray[np.int8]  # (B,)
    gate_ms: float
    update_ms: float
    occupancy_ms: float
    total_ms: float
    points_used: int = 0


class Mapper:
    """Online mapping of one lidar run in a dynamic world.

    Parameters
    ----------
    config : MapperConfig
    grid_like : Floorplan or GridSpec
        The frame, size and resolution of the occupancy grid (and the extent of the point map).
        A floor plan is used for its frame only, never for its contents.
    start_pose : array_like, shape (3,)
        The known start pose ``(x, y, theta)``.
    compiled : bool
        Run each scan after the first as one compiled call (the default), or stage by stage from
        Python (the reference the tests compare it with; same operations, same bits).
    """

    def __init__(
        self, config: MapperConfig, grid_like: Floorplan | GridSpec, start_pose: ArrayLike, compiled: bool = True
    ) -> None:
        self.config = config
        if isinstance(grid_like, Floorplan):
            self.grid = OccupancyGrid.like(grid_like, config.occupancy)
        elif isinstance(grid_like, GridSpec):
            self.grid = OccupancyGrid(grid_like.shape, grid_like.resolution, grid_like.origin, config.occupancy)
        else:
            raise ConfigError("Mapper grid_like must be a Floorplan or a GridSpec; pass the plan or the grid frame")
        ox, oy, _ = self.grid.origin
        h, w = self.grid.shape
        res = self.grid.resolution
        bounds = (ox, ox + w * res, oy, oy + h * res)
        self.filter = ScanPoseFilter(config.filter, config.noise, start_pose, bounds)
        self.gate = config.gate
        self._prev: tuple[NDArray[np.float64], NDArray[np.int8], NDArray[np.float64]] | None = None
        self._x_prev = self.filter.x.copy()
        self._P_prev = self.filter.P.copy()
        self._layout: tuple[float, float, bool] | None = None
        self.steps = 0
        self.compiled = bool(compiled)
        self._buf: StepBuffers | None = None
        self._buf_angles = np.empty(0)
        self._params: tuple[NDArray[np.float64], NDArray[np.int64]] | None = None
        self._times = np.zeros(5, dtype=np.int64)
        self._info = np.zeros(4, dtype=np.int64)
        self._nl = np.zeros(2, dtype=np.int64)
        # the adaptive gate's track memory: the last scan a moving object covered each grid cell
        self._moved_at, self._flag_at = track_memory(self.grid.shape)

    # -------------------------------------------------------------- accessors
    @property
    def pose(self) -> NDArray[np.float64]:
        """The current pose estimate ``(x, y, theta)``."""
        return self.filter.x.copy()

    def occupancy_grid(self) -> OccupancyGrid:
        """The occupancy grid built so far."""
        return self.grid

    def static_points(self) -> NDArray[np.float64]:
        """``(M, 2)`` the static point map (one mean point per voxel), metres."""
        return self.filter.map.points()

    def epsilon(self, Q: ArrayLike) -> float:
        """The Euclidean gate's threshold for a step with motion covariance ``Q``.

        ``GateConfig.epsilon`` if set, else :func:`~mapping.estimation.gate.default_epsilon` with
        ``sigma_X`` the larger position std of ``Q`` (from the configured odometry noise) and
        ``sigma_M`` the configured range noise.
        """
        if self.gate.epsilon is not None:
            return float(self.gate.epsilon)
        Q = np.asarray(Q)
        sigma_x = math.sqrt(max(Q[0, 0], Q[1, 1], 0.0))
        return default_epsilon(sigma_x, self.config.noise.range_sigma)

    # -------------------------------------------------------------- one scan
    def step(
        self,
        ranges: ArrayLike,
        angles: ArrayLike,
        odometry_increment: ArrayLike,
        compass: float | None = None,
    ) -> StepResult:
        """Process one scan.

        Parameters
        ----------
        ranges : array_like, shape (B,)
            Ranges in metres, NaN for no return.
        angles : array_like, shape (B,)
            Beam angles in the robot frame, radians (evenly spaced for the dense gates).
        odometry_increment : array_like, shape (3,)
            Measured ``(dx, dy, dtheta)`` since the previous scan, in the previous robot frame
            (ignored for the first scan).
        compass : float, optional
            Measured absolute heading, radians; None or NaN for none.

        Returns
        -------
        StepResult
        """
        t0 = time.perf_counter()
        r = np.ascontiguousarray(ranges, dtype=np.float64).reshape(-1)
        a = np.ascontiguousarray(angles, dtype=np.float64).reshape(-1)
        if r.shape != a.shape:
            raise DataFormatError(f"Mapper.step: {r.shape[0]} ranges for {a.shape[0]} angles; give one angle per beam")
        bias = self.filter.bias
        if self._prev is None:
            res = self._first(r, a, t0)
        else:
            u = np.asarray(odometry_increment, dtype=np.float64).reshape(3)
            u_fix = u if bias is None else bias.correct(u)
            if self.compiled:
                res = self._step_compiled(r, a, u_fix, compass, t0)
            else:
                res = self._step_staged(r, a, u_fix, compass, t0, self.grid._begin_scan())
            if bias is not None:
                bias.update(u, self._x_prev, self._P_prev, self.filter.x, self.filter.P)
        self._x_prev = self.filter.x.copy()
        self._P_prev = self.filter.P.copy()
        self.steps += 1
        return res

    def _first(self, r: NDArray[np.float64], a: NDArray[np.float64], t0: float) -> StepResult:
        """The first scan, at the known start pose: every return initialises both maps (compiled: the
        same kernel as every later scan, so that no other kernel is loaded for it)."""
        if self.compiled:
            return self._step_compiled(r, a, np.zeros(3), None, t0, first=True)
        flt = self.filter
        finite = np.isfinite(r)
        labels = np.where(finite, STATIC, NO_RETURN).astype(np.int8)
        t1 = time.perf_counter()
        veiled = self._dropped(r, a)
        flt.insert(r, a, finite & ~veiled, self.steps)
        t2 = time.perf_counter()
        # every ray, the beam directions rotated by the heading as in the compiled step
        self.grid._integrate(
            flt.x, np.where(veiled, 0.0, r), a, finite & ~veiled, self.grid._begin_scan(), 1, 0, cos_sin(a)
        )
        t3 = time.perf_counter()
        self._remember(r, labels, a)
        return StepResult(
            pose=flt.x.copy(),
            covariance=flt.P.copy(),
            labels=labels,
            gate_ms=0.0,
            update_ms=1e3 * (t2 - t1),
            occupancy_ms=1e3 * (t3 - t2),
            total_ms=1e3 * (t3 - t0),
            points_used=0,
        )

    def _remember(self, r: NDArray[np.float64], labels: NDArray[np.int8], a: NDArray[np.float64]) -> None:
        """Keep a copy of this scan for the next scan's gate."""
        self._prev = (r.copy(), labels.copy(), a)

    def _check_layout(self, a: NDArray[np.float64]) -> None:
        prev_a = self._prev[2]
        if prev_a is not a and (prev_a.shape != a.shape or not np.array_equal(prev_a, a)):
            raise DataFormatError("Mapper.step: the beam angles changed between scans; the dense gate needs one layout")
        if self._layout is None:
            self._layout = beam_layout(a)

    def _step_staged(
        self,
        r: NDArray[np.float64],
        a: NDArray[np.float64],
        odometry_increment: ArrayLike,
        compass: float | None,
        t0: float,
        slot: int,
    ) -> StepResult:
        """A scan after the first, stage by stage from Python (the reference of :meth:`_step_compiled`)."""
        flt = self.filter
        flt.predict(odometry_increment)
        if compass is not None:
            flt.update_compass(float(compass))
        tp = time.perf_counter()
        labels = self._gate(r, a)
        t1 = time.perf_counter()
        used, t2 = self._update_and_integrate(r, a, labels, slot)
        t3 = time.perf_counter()
        self._remember(r, labels, a)
        return StepResult(
            pose=flt.x.copy(),
            covariance=flt.P.copy(),
            labels=labels,
            gate_ms=1e3 * (t1 - tp),
            update_ms=1e3 * ((tp - t0) + (t2 - t1)),
            occupancy_ms=1e3 * (t3 - t2),
            total_ms=1e3 * (t3 - t0),
            points_used=used,
        )

    def _dropped(self, r: NDArray[np.float64], a: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Beams that enter neither map nor the update: veiled points and mixed pixels."""
        out = veiled_points(r, a, self.config.veil_angle_deg)
        if self.config.mixed_pixel_sigmas > 0.0 and r.shape[0] >= 5:
            tol = self.config.mixed_pixel_sigmas * self.config.noise.range_sigma
            mixed_pixel_beams(r, *cos_sin(a), tol, _full_turn(a), out)
        return out

    def _update_and_integrate(
        self, r: NDArray[np.float64], a: NDArray[np.float64], labels: NDArray[np.int8], slot: int
    ) -> tuple[int, float]:
        """The scan update, insertion and prune, then the occupancy update; points used and the
        clock between the two. A veiled point enters neither map nor the update, and neither
        marks nor clears cells (range 0)."""
        veiled = self._dropped(r, a)
        if veiled.any():
            used = self._update_insert_prune(r, a, np.where(veiled, NO_RETURN, labels).astype(np.int8))
            t2 = time.perf_counter()
            keep = np.isfinite(r) & (labels != MOVING) & ~veiled
            self.grid._integrate(self.filter.x, np.where(veiled, 0.0, r), a, keep, slot, *self._rays(), cos_sin(a))
        else:
            used = self._update_insert_prune(r, a, labels)
            t2 = time.perf_counter()
            self.grid._integrate(
                self.filter.x, r, a, np.isfinite(r) & (labels != MOVING), slot, *self._rays(), cos_sin(a)
            )
        return used, t2

    def _rays(self) -> tuple[int, int]:
        """The stride and phase of the rays this scan traces in the occupancy grid (``free_space_stride``)."""
        stride = int(self.config.free_space_stride)
        return stride, self.steps % stride

    def _update_insert_prune(self, r: NDArray[np.float64], a: NDArray[np.float64], labels: NDArray[np.int8]) -> int:
        """The scan update with the gated points, their insertion and the periodic prune; points used."""
        flt = self.filter
        use = labels == STATIC
        if self.config.use_unconfirmed:
            use |= labels == UNCONFIRMED
        info = flt.update_scan(r, a, use)
        self._check_finite()
        flt.insert(r, a, labels == STATIC, self.steps)
        if self.config.prune_every and self.steps % self.config.prune_every == 0:
            self._prune()
        return info.used

    def _check_finite(self) -> None:
        flt = self.filter
        if not (np.isfinite(flt.x).all() and np.isfinite(flt.P).all()):
            raise EstimationError(
                f"the pose estimate diverged at scan {self.steps} (non-finite); "
                "check the odometry input and the assumed noise levels"
            )

    def _step_compiled(
        self,
        r: NDArray[np.float64],
        a: NDArray[np.float64],
        odometry_increment: ArrayLike,
        compass: float | None,
        t0: float,
        first: bool = False,
    ) -> StepResult:
        """A scan in one compiled call (:func:`~mapping.estimation.compiled_step.mapper_step`); ``first``:
        the run's first scan (:meth:`_first`)."""
        if self._buf is None:
            self._new_layout(a)
        B = r.shape[0]
        flt, pm, grid = self.filter, self.filter.map, self.grid
        for name in ("x", "P"):  # the kernel updates them in place
            v = getattr(flt, name)
            if not (v.flags.c_contiguous and v.flags.writeable and v.dtype == np.float64):
                setattr(flt, name, np.array(v, dtype=np.float64))
        if not flt.Q.flags.writeable:
            flt.Q = flt.Q.copy()
        u = np.ascontiguousarray(odometry_increment, dtype=np.float64).reshape(3)
        heading = math.nan if compass is None else float(compass)
        labels = np.empty(B, dtype=np.int8)
        prev_r, prev_labels, _ = (r, labels, a) if first else self._prev
        x_prev = flt.x if first else self._x_prev
        times = self._times
        info = self._info
        nl = self._nl
        slot = grid._begin_scan()
        Wm, Wc = flt._weights
        while True:
            buf = self._buf
            nl[0], nl[1] = pm._n, pm._live
            status = mapper_step(
                *self._params,
                flt.x,
                flt.P,
                flt.Q,
                x_prev,
                r,
                a,
                u,
                heading,
                first,
                prev_r,
                prev_labels,
                self.steps,
                pm._index,
                pm._sums,
                pm._counts,
                pm._cells,
                pm._means,
                pm._born,
                nl,
                grid._L,
                grid._open,
                self._moved_at,
                self._flag_at,
                grid._mark,
                grid._miss,
                slot,
                Wm,
                Wc,
                buf.fb,
                buf.bb,
                buf.ib,
                buf.lab0,
                labels,
                times,
                info,
            )
            pm._n, pm._live = nl.tolist()
            if status == NEED_CAPACITY:
                pm.reserve(int(info[3]))
            elif status == NEW_LAYOUT:  # the kernel checks the angles against the buffers' on every scan
                self._new_layout(a)
            else:
                break
        if status == FALLBACK_PREDICT:  # P needs the repaired Cholesky factor: this scan goes stage by stage
            return self._step_staged(r, a, u, compass, t0, slot)
        if status == DIVERGED:
            self._check_finite()
        tk = times.tolist()  # Python ints: numpy scalar arithmetic would cost microseconds a scan
        if status == FALLBACK_UPDATE:
            tu = time.perf_counter()
            used, t2 = self._update_and_integrate(r, a, labels, slot)
            t3 = time.perf_counter()
            gate_ms = 1e-6 * (tk[2] - tk[1])
            update_ms = 1e-6 * (tk[1] - tk[0]) + 1e3 * (t2 - tu)
            occupancy_ms = 1e3 * (t3 - t2)
        else:
            used = info.item(1)
            gate_ms = 1e-6 * (tk[2] - tk[1])
            update_ms = 1e-6 * ((tk[1] - tk[0]) + (tk[3] - tk[2]))
            occupancy_ms = 1e-6 * (tk[4] - tk[3])
        self._remember(r, labels, a)
        return StepResult(
            pose=flt.x.copy(),
            covariance=flt.P.copy(),
            labels=labels,
            gate_ms=gate_ms,
            update_ms=update_ms,
            occupancy_ms=occupancy_ms,
            total_ms=1e3 * (time.perf_counter() - t0),
            points_used=used,
        )

    def _new_layout(self, a: NDArray[np.float64]) -> None:
        """Buffers and constants of the compiled step for the beam angles ``a`` (checked against the
        previous scan's for the dense gates)."""
        if self.gate.name != "none":
            if self._prev is not None:
                self._check_layout(a)
            elif self._layout is None:  # the first scan: the layout the next scans are checked against
                self._layout = beam_layout(a)
        self._buf = StepBuffers(a)
        self._buf_angles = self._buf.angles
        self._params = pack_params(self._step_params())

    def _step_params(self) -> StepParams:
        """The constants of :func:`~mapping.estimation.compiled_step.mapper_step`, from the configs."""
        cfg, g, flt, grid = self.config, self.gate, self.filter, self.grid
        n, fc, pm = flt.noise, flt.config, flt.map
        a0, da, full = self._layout if self._layout is not None else (0.0, 1.0, False)
        clear, l_hit, l_miss, l_min, l_max, surface_jump, surface_jump_rel, l_miss_far, miss_near = grid._model
        return StepParams(
            alpha1=float(n.alpha1),
            alpha2=float(n.alpha2),
            alpha3=float(n.alpha3),
            alpha4=float(n.alpha4),
            rot_var0=float(n.rot_floor**2),
            trans_var0=float(n.trans_floor**2),
            sigma_scale=float(flt._scale),
            compass_var=float(n.compass_sigma**2),
            use_compass=bool(fc.use_compass),
            gate=GATE_CODES[g.name],
            epsilon=math.nan if g.epsilon is None else float(g.epsilon),
            eps_c4=float(4.0 * np.sqrt((4.0 - np.pi) / 2.0)),
            eps_range3=float(3.0 * n.range_sigma),
            jump_abs=float(g.jump_abs),
            jump_rel=float(g.jump_rel),
            max_span=int(g.max_span_beams),
            a0=float(a0),
            da=float(da),
            full=bool(full),
            threshold_var0=float(2.0 * n.range_sigma**2 + g.sigma_model**2),
            chi2=float(g.chi2),
            map_near=float(g.map_near),
            map_far=float(g.map_far),
            free_logodds=float(g.free_logodds),
            free_logodds_strict=float(g.free_logodds_strict),
            map_established=float(g.map_established),
            map_age=int(g.map_age),
            object_extent=float(g.object_extent),
            object_fraction=float(g.object_fraction),
            hold_scans=float(g.hold_scans),
            hold_gap=float(g.hold_gap_scans),
            accept_persistent=float(g.accept_persistent_scans),
            hold_jump_rel=float(g.hold_jump_rel),
            hold_reach=round(g.hold_reach_m / grid.resolution),
            hold_coast=float(g.hold_coast_scans),
            hold_coast_reach=round(g.hold_coast_m / grid.resolution),
            person_points=int(g.person_min_points),
            person_width=float(g.person_width_m),
            person_radius=float(g.person_radius_m),
            person_line=float(g.person_line_sigmas * n.range_sigma),
            person_corner_ratio=float(g.person_corner_ratio),
            use_unconfirmed=bool(cfg.use_unconfirmed),
            max_points=int(fc.max_points),
            var_r=float(fc.r_inflation * (n.range_sigma**2 + flt._map_var)),
            r_inflation=float(fc.r_inflation),
            bearing_var=float(n.bearing_sigma**2),
            map_var=float(flt._map_var),
            max_correspondence=float(fc.max_correspondence),
            iterations=int(fc.iterations),
            huber_k=float(fc.huber_k),
            chi2_cut=float(fc.chi2_cut),
            coarse_stride=int(fc.coarse_stride),
            pm_ox=float(pm.origin[0]),
            pm_oy=float(pm.origin[1]),
            pm_inv=float(1.0 / pm.voxel_size),
            pm_voxel=float(pm.voxel_size),
            densify_spacing=float(fc.densify_spacing * fc.voxel_size),
            densify_jump_abs=float(fc.densify_jump_abs),
            densify_jump_rel=float(fc.densify_jump_rel),
            prune_every=int(cfg.prune_every),
            ray_stride=int(cfg.free_space_stride),
            g_ox=float(grid.origin[0]),
            g_oy=float(grid.origin[1]),
            g_inv=float(1.0 / grid.resolution),
            g_res=float(grid.resolution),
            clear=float(clear),
            l_hit=float(l_hit),
            l_miss=float(l_miss),
            l_min=float(l_min),
            l_max=float(l_max),
            surface_jump=float(surface_jump),
            surface_jump_rel=float(surface_jump_rel),
            l_miss_far=float(l_miss_far),
            miss_near=float(miss_near),
            veil=cfg.veil_angle_deg > 0.0,
            veil_cos=math.cos(math.radians(cfg.veil_angle_deg)),
            mixed=cfg.mixed_pixel_sigmas > 0.0,
            mixed_tol=float(cfg.mixed_pixel_sigmas * n.range_sigma),
            veil_full=_full_turn(self._buf_angles),
        )

    def _gate(self, r: NDArray[np.float64], a: NDArray[np.float64]) -> NDArray[np.int8]:
        finite = np.isfinite(r)
        name = self.gate.name
        if name == "none":
            return np.where(finite, STATIC, NO_RETURN).astype(np.int8)
        self._check_layout(a)
        prev_r, prev_labels, _ = self._prev
        flt = self.filter
        motion = _relative(self._x_prev, flt.x)
        g = self.gate
        pred = predict_scan(prev_r, prev_labels, motion, a, r, g.jump_abs, g.jump_rel, g.max_span_beams, self._layout)
        if name == "euclidean":
            return euclidean_labels(r, pred, self.epsilon(flt.Q))
        # adaptive: per-point chi-square threshold and the test against the maps built so far
        Q_rel = _rotate_cov(flt.Q, -self._x_prev[2])
        thr = adaptive_threshold(r, a, pred, Q_rel, self.config.noise.range_sigma, g.sigma_model, g.chi2)
        pm = flt.map
        grid = self.grid
        dist = np.empty(r.shape[0])
        established = np.empty(r.shape[0], dtype=np.bool_)
        free = np.empty(r.shape[0], dtype=np.bool_)
        stale = np.full(r.shape[0], -1, dtype=np.int64)
        map_evidence(
            flt.x,
            r,
            *cos_sin(a),
            pm.origin[0],
            pm.origin[1],
            1.0 / pm.voxel_size,
            pm.voxel_size,
            pm._index,
            pm._means,
            pm._counts,
            pm._born,
            grid._L,
            grid.origin[0],
            grid.origin[1],
            1.0 / grid.resolution,
            float(g.map_far),
            float(g.free_logodds),
            float(g.free_logodds_strict),
            float(g.map_established),
            int(self.steps - g.map_age),
            dist,
            established,
            free,
            stale,
        )
        if (stale >= 0).any():  # map points in known free space: a mover once taken for static
            pm.remove(stale[stale >= 0])
        labels = adaptive_labels(r, pred, thr, dist, free, g.map_near, g.map_far, established)
        labels = propagate_to_objects(
            r, a, labels, g.jump_abs, g.jump_rel, g.object_extent, g.object_fraction, self._layout
        )
        if g.hold_scans > 0:
            motion = (euclidean_labels(r, pred, thr) == MOVING) & ~(established & (dist <= g.map_near))
            labels = hold_tracked(
                r,
                a,
                flt.x,
                labels,
                motion,
                dist,
                established,
                self._moved_at,
                self._flag_at,
                (grid.origin[0], grid.origin[1]),
                grid.resolution,
                self.steps,
                g,
                self._layout,
                log_odds=grid._L,
                range_sigma=self.config.noise.range_sigma,
            )
        return labels

    def _in_free_space(self, pts: NDArray[np.float64], reach: int = 1, below: float | None = None) -> NDArray[np.bool_]:
        """Points whose grid cell and the cells within ``reach`` cells of it have log odds below
        ``below`` (default ``free_logodds``): space the beams have crossed freely."""
        below = self.gate.free_logodds if below is None else below
        grid = self.grid
        L = grid._L
        out = np.empty(pts.shape[0], dtype=np.bool_)
        px, py = np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1])
        _free_mask(L, px, py, grid.origin[0], grid.origin[1], grid.resolution, int(reach), float(below), out)
        return out

    def _prune(self) -> None:
        """Drop static-map points that now lie in known free space (a mover taken for static)."""
        pts = self.filter.map.points()
        if pts.shape[0] == 0:
            return
        drop = self._in_free_space(pts, reach=1)
        self.filter.map.remove_where(drop)


@njit(cache=True, nogil=True)
def _free_mask(L, px, py, ox, oy, res, reach, below, out):  # pragma: no cover - compiled
    """``out[i]``: point ``i`` lies in free space (:func:`_free_at` at its cell)."""
    for i in range(px.shape[0]):
        out[i] = free_at(L, (px[i] - ox) / res, (py[i] - oy) / res, reach, below)


def _relative(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """The increment from pose ``a`` to pose ``b`` in the frame of ``a``."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, float(angle_residual(b[2], a[2]))])


def _rotate_cov(Q: NDArray[np.float64], angle: float) -> NDArray[np.float64]:
    """A pose covariance expressed in a frame rotated by ``angle`` (the position block rotates)."""
    c, s = math.cos(angle), math.sin(angle)
    Rm = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Rm @ Q @ Rm.T


drop_stale_kernels(__name__)  # cached kernels compile in other modules' kernels: mapping.core.jit_cache
