"""A log-odds occupancy grid built from 2D lidar scans.

The grid follows the binary Bayes filter of Thrun, Burgard and Fox, *Probabilistic Robotics*
(2005), ch. 9 (Table 9.1, ``occupancy_grid_mapping``): each cell stores the log odds

    l = log(p / (1 - p)),

and a scan adds the inverse sensor model's log odds, ``l <- l + inverse_sensor_model - l0``, with
``l0 = 0`` (prior p = 0.5). The inverse sensor model (Table 9.2, simplified to the usual
hit/miss form) gives ``logit(p_hit)`` to the cell holding a beam's endpoint and ``logit(p_miss)``
to every cell the beam crosses before it. Log odds are clamped to ``[clamp_min, clamp_max]`` so
the map can still change when the world does (people walk through, doors open).

Cells follow the :class:`floorplans.Floorplan` convention: ``log_odds[iy, ix]``, row 0 at the
bottom, ``origin`` the world pose of the bottom-left corner of cell (0, 0), yaw 0.

This is an estimator module: no file input/output, no logging in the update loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from floorplans.floorplan import FREE, OCCUPIED, UNKNOWN, Floorplan
from mapping.core.errors import ConfigError, DataFormatError
from mapping.core.jit_cache import drop_stale_kernels
from mapping.core.se2 import cos_sin


def logit(p: float) -> float:
    """Log odds ``log(p / (1 - p))`` of a probability ``p`` in (0, 1) (Thrun et al. 2005, sec. 4.2)."""
    return math.log(p / (1.0 - p))


@dataclass
class OccupancyConfig:
    """Parameters of the occupancy grid's inverse sensor model and of its trinary export.

    The clamping defaults are Cartographer's (probabilities 0.12 and 0.97); the export thresholds
    are ROS map_saver's (free below 0.25, occupied above 0.65).
    """

    p_hit: float = 0.7  # probability that the cell of a beam's endpoint is occupied, in (0.5, 1)
    p_miss: float = 0.4  # probability that a cell a beam crosses next to its endpoint is occupied, in (0, 0.5)
    p_miss_far: float = 0.12  # the same for a cell far before the endpoint (the free clamp's p), in (0, p_miss]
    miss_near_m: float = 0.1  # m; distance before the endpoint at which a miss is halfway to p_miss_far, > 0
    # (a cell and the range noise: the traversal visits only cells the ray passes through)
    clamp_min: float = -2.0  # lower bound of a cell's log odds (p = 0.12), < 0
    clamp_max: float = 3.5  # upper bound of a cell's log odds (p = 0.97), > 0
    occupied_thresh: float = 0.65  # export: probability above which a cell is OCCUPIED, in (0.5, 1)
    free_thresh: float = 0.25  # export: probability below which a cell is FREE, in (0, 0.5)
    no_return_clear_m: float = 4.0  # m; free space cleared along a no-return beam (0 disables)
    surface_jump_abs_m: float = 0.1  # m; neighbouring returns closer in range than this + surface_jump_rel
    surface_jump_rel: float = 0.2  # * range are one surface, whose cells the scan does not clear (0, 0: off)

    def __post_init__(self) -> None:
        checks = (
            ("p_hit", 0.5 < self.p_hit < 1.0, "a probability in (0.5, 1)"),
            ("p_miss", 0.0 < self.p_miss < 0.5, "a probability in (0, 0.5)"),
            ("p_miss_far", 0.0 < self.p_miss_far <= self.p_miss, "a probability in (0, p_miss]"),
            (
                "miss_near_m",
                math.isfinite(self.miss_near_m) and self.miss_near_m > 0.0,
                "a finite positive distance in metres",
            ),
            ("clamp_min", math.isfinite(self.clamp_min) and self.clamp_min < 0.0, "a finite negative log odds"),
            ("clamp_max", math.isfinite(self.clamp_max) and self.clamp_max > 0.0, "a finite positive log odds"),
            ("occupied_thresh", 0.5 < self.occupied_thresh < 1.0, "a probability in (0.5, 1)"),
            ("free_thresh", 0.0 < self.free_thresh < 0.5, "a probability in (0, 0.5)"),
            (
                "no_return_clear_m",
                math.isfinite(self.no_return_clear_m) and self.no_return_clear_m >= 0.0,
                "a finite distance >= 0 in metres (0 disables)",
            ),
            (
                "surface_jump_abs_m",
                math.isfinite(self.surface_jump_abs_m) and self.surface_jump_abs_m >= 0.0,
                "a finite distance >= 0 in metres",
            ),
            (
                "surface_jump_rel",
                math.isfinite(self.surface_jump_rel) and self.surface_jump_rel >= 0.0,
                "a finite fraction >= 0",
            ),
        )
        for name, ok, what in checks:
            if not ok:
                raise ConfigError(f"OccupancyConfig.{name} = {getattr(self, name)!r}: must be {what}")

    @property
    def l_hit(self) -> float:
        """Log odds added to an endpoint cell."""
        return logit(self.p_hit)

    @property
    def l_miss(self) -> float:
        """Log odds added to a cell a beam passes through next to its endpoint (negative)."""
        return logit(self.p_miss)

    @property
    def l_miss_far(self) -> float:
        """Log odds added to a cell a beam passes through far before its endpoint (negative)."""
        return logit(self.p_miss_far)

    def miss_log_odds(self, d: ArrayLike) -> NDArray[np.float64]:
        """Log odds of a miss ``d`` metres before the beam's endpoint (:func:`miss_weight`)."""
        w = miss_weight(np.asarray(d, dtype=np.float64), self.miss_near_m)
        return self.l_miss + (self.l_miss_far - self.l_miss) * w


def miss_weight(d: ArrayLike, near: float) -> NDArray[np.float64]:
    """How far a miss ``d`` metres before a beam's endpoint is from the endpoint's own surface, in [0, 1).

    ``w = d^2 / (d^2 + near^2)``: 0 at the endpoint, 1/2 at ``near``, 0.9 at ``3 near``. A crossed
    cell next to the endpoint may hold the surface the beam returned from (the surface lies on a
    cell boundary, or the range noise puts the endpoint a cell deeper), so its miss is weak
    evidence; a cell crossed far before the endpoint was empty when the beam passed (a lidar beam
    does not pass through a solid object), so its miss is strong. The weight is smooth in ``d`` (no
    cut-off). A surface met at a grazing angle lengthens ``near`` by the cells the ray runs beside
    it (:meth:`OccupancyGrid.update`).
    """
    d2 = np.square(np.asarray(d, dtype=np.float64))
    return d2 / (d2 + near * near)


class OccupancyGrid:
    """A log-odds occupancy grid in a fixed metric frame.

    Parameters
    ----------
    shape
        ``(height, width)`` in cells.
    resolution
        Cell side in metres.
    origin
        World pose ``(x, y, yaw)`` of the bottom-left corner of cell (0, 0); yaw must be 0.
    config
        The inverse sensor model and export thresholds (defaults when None). The sensor model is
        read once here; the export thresholds are read at each export.

    Attributes
    ----------
    log_odds
        ``(height, width)`` float64 log odds ``l[iy, ix]``; 0 is the prior p = 0.5. A read-only
        view: only :meth:`update` changes the log odds (it keeps a count per block of cells beside
        them, :data:`BLOCK`).
    scans
        Number of scans integrated.
    """

    def __init__(
        self,
        shape: tuple[int, int],
        resolution: float,
        origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
        config: OccupancyConfig | None = None,
    ) -> None:
        height, width = (int(v) for v in shape)
        if height <= 0 or width <= 0:
            raise ConfigError(f"OccupancyGrid shape {shape!r}: height and width must be positive cell counts")
        if not (math.isfinite(resolution) and resolution > 0.0):
            raise ConfigError(f"OccupancyGrid resolution {resolution!r}: must be a positive number of metres")
        if len(origin) != 3 or not all(math.isfinite(v) for v in origin):
            raise ConfigError(f"OccupancyGrid origin {origin!r}: must be three finite numbers (x, y, yaw)")
        if origin[2] != 0.0:
            raise ConfigError(f"OccupancyGrid origin yaw {origin[2]!r}: only yaw 0 is supported; rotate the world")
        self.config = OccupancyConfig() if config is None else config
        cfg = self.config
        # (clear distance in cells, l_hit, l_miss, clamp_min, clamp_max, surface jump in cells and
        # relative, far miss, near distance in cells), read once from the config
        self._model = (
            cfg.no_return_clear_m / resolution,
            cfg.l_hit,
            cfg.l_miss,
            cfg.clamp_min,
            cfg.clamp_max,
            cfg.surface_jump_abs_m / resolution,
            cfg.surface_jump_rel,
            cfg.l_miss_far,
            cfg.miss_near_m / resolution,
        )
        self.resolution = float(resolution)
        self.origin = (float(origin[0]), float(origin[1]), float(origin[2]))
        self._L = np.zeros((height, width), dtype=np.float64)  # l[iy, ix], 0 = prior p 0.5
        # _open[by, bx]: how many cells of the BLOCK x BLOCK block (by, bx) have log odds above the
        # free clamp; a ray skips the blocks where none has (a miss cannot change a clamped cell)
        self._open = _block_sizes(height, width)
        # _mark[iy, ix]: 0 never observed, 1 observed before the current cycle of slots, 2 j a miss
        # and 2 j + 1 a hit in the scan of slot j (1..127). One byte a cell keeps the per-scan
        # bookkeeping in cache; the slots restart every 127 scans.
        self._mark = np.zeros((height, width), dtype=np.uint8)
        # _miss[iy, ix]: the miss the current scan gave the cell (valid where the mark says missed in
        # this scan; NaN: spared as the scan's own surface), so that the strongest beam's counts
        self._miss = np.zeros((height, width), dtype=np.float64)
        self._slot = 0
        self.scans = 0

    @classmethod
    def like(cls, plan: Floorplan, config: OccupancyConfig | None = None) -> OccupancyGrid:
        """An empty grid with the frame, shape and resolution of ``plan``."""
        return cls(plan.occupancy.shape, plan.resolution, plan.origin, config)

    # ------------------------------------------------------------------ geometry
    @property
    def log_odds(self) -> NDArray[np.float64]:
        """``(height, width)`` float64 log odds ``l[iy, ix]`` (a read-only view)."""
        view = self._L.view()
        view.flags.writeable = False
        return view

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)`` in cells."""
        return self._L.shape  # type: ignore[return-value]

    @property
    def height(self) -> int:
        return int(self._L.shape[0])

    @property
    def width(self) -> int:
        return int(self._L.shape[1])

    def cell_to_world(self, ij: ArrayLike) -> NDArray[np.float64]:
        """World coordinates of the centres of cells ``(ix, iy)``, ``(N, 2)`` or ``(2,)``."""
        c = np.asarray(ij, dtype=np.float64)
        return np.asarray(self.origin[:2]) + (c + 0.5) * self.resolution

    # ------------------------------------------------------------------ update
    def update(self, pose: ArrayLike, ranges: ArrayLike, angles: ArrayLike, occupied: ArrayLike) -> None:
        """Integrate one scan (Thrun et al. 2005, Table 9.1, with the hit/miss inverse sensor model).

        Parameters
        ----------
        pose
            ``(3,)`` sensor pose ``(x, y, theta)`` in the world, metres and radians.
        ranges
            ``(B,)`` ranges in metres; NaN (or inf) for a beam with no return.
        angles
            ``(B,)`` beam angles in the robot frame, radians, counter-clockwise.
        occupied
            ``(B,)`` bool; True marks the endpoint cell occupied. Beams with False (moving points)
            still clear the cells in front of their endpoint, but not the endpoint cell itself.

        Notes
        -----
        Every finite beam adds a miss to the cells strictly before its endpoint cell, and an
        ``occupied`` beam adds ``logit(p_hit)`` to its endpoint cell. The miss of a cell ``d`` metres
        before the endpoint is ``l_miss + (l_miss_far - l_miss) * w(d)`` (:func:`miss_weight`): weak
        next to the surface the beam returned from, strong in the open space before it. A no-return
        beam adds ``logit(p_miss)`` to every cell up to ``no_return_clear_m`` (its surface, if any, is
        unknown: a dark or glass wall may lie anywhere along it), scaled down by each cell the map
        already holds as a surface: a cell of log odds ``l > 0`` passes on ``2 / (1 + exp(4 l))``
        of the miss, to itself and to the cells behind it (0.07 after one hit: the beam may have
        died on that surface, and a glass wall that returns only some beams is not cleared by the
        others). Within one scan a cell gets at
        most one hit and at most one miss (the strongest its beams give), and a hit cancels the miss. Rays are clipped to the grid.

        Cells on the scan's own surface get no miss from it: two neighbouring ``occupied`` beams
        whose ranges differ by at most ``surface_jump_abs_m + surface_jump_rel * range`` see one
        surface, and the cells on the segment between their endpoints are spared. A beam that meets
        a wall at a grazing angle ``alpha`` runs within a cell of the wall's face for about
        ``1 / tan(alpha)`` cells before its endpoint; a small pose or range error puts the ray
        inside the wall's row of cells there, and without the spared segment those misses
        outnumber the one hit a wall cell gets from a sparse grazing scan.

        The strong miss is weakened where the crossed cell may hold the beam's own surface or may
        have held an object beside the ray (Thrun et al. 2005, sec. 9.2: the inverse sensor model
        of a cell the beam passes through). With ``d`` cells to the endpoint, the miss is
        ``l_miss + (l_miss_far - l_miss) * c * d^2 / (d^2 + (near + g)^2)``: ``near`` is
        ``miss_near_m`` in cells; ``g`` the cells before its endpoint along which the ray runs
        within a cell of its surface, known only between the endpoints of the neighbouring beams on
        it: ``1 / tan(alpha)`` for the segment to a nearer neighbour that runs back along the beam,
        0 when the surface is known only beyond the endpoint (it continues away from the sensor, or
        the beam meets it head on); -1 (weak misses only) when no neighbour lies on it.
        ``c = (1 - (off / h)^2)^2``, with ``off`` the true ray's distance from the cell's centre and
        ``h = 0.5 (|cos phi| + |sin phi|)`` the cell's half extent across a ray of direction
        ``phi``: a ray through the middle of a cell cannot pass an object filling it, one near its
        corner may pass beside one.

        The cells a beam crosses are those of the true ray (from the sensor's position to the
        endpoint), one per column of cells along the ray's major axis: the cell the ray crosses at
        the column's centre line (Amanatides & Woo 1987 visit every cell the ray touches; this
        digital differential analyser visits the cells it passes through most centrally). Bresenham's
        line between the first and the last cell's centres runs up to half a cell beside the ray,
        and a ray ending on a wall face at a grazing angle ``alpha`` would cross the wall's own cells
        for up to ``0.5 / tan(alpha)`` cells before its endpoint although the ray stays in front of
        the face until it ends there.
        """
        x = np.asarray(pose, dtype=np.float64).reshape(-1)
        r = np.ascontiguousarray(ranges, dtype=np.float64).reshape(-1)
        a = np.ascontiguousarray(angles, dtype=np.float64).reshape(-1)
        hit = np.ascontiguousarray(occupied, dtype=np.bool_).reshape(-1)
        if x.shape != (3,):
            raise DataFormatError(f"OccupancyGrid.update: pose must have shape (3,), got {np.shape(pose)}")
        if not (r.shape == a.shape == hit.shape):
            raise DataFormatError(
                f"OccupancyGrid.update: ranges {r.shape}, angles {a.shape} and occupied {hit.shape} must have equal shapes"
            )
        px, py, ptheta = float(x[0]), float(x[1]), float(x[2])
        if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(ptheta)):
            raise DataFormatError("OccupancyGrid.update: the pose is not finite; skip the scan or fix the estimate")
        self._integrate(x, r, a, hit, self._begin_scan())

    def _begin_scan(self) -> int:
        """Count a scan and return its mark slot (the marks restart every ``_MAX_SLOT`` scans)."""
        self.scans += 1
        self._slot += 1
        if self._slot > _MAX_SLOT:
            np.minimum(self._mark, 1, out=self._mark)
            self._slot = 1
        return self._slot

    def _integrate(
        self,
        x: NDArray[np.float64],
        r: NDArray[np.float64],
        a: NDArray[np.float64],
        hit: NDArray[np.bool_],
        slot: int,
        stride: int = 1,
        phase: int = 0,
        beam_cs: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
    ) -> None:
        """The compiled update of :meth:`update` for checked, contiguous inputs and the scan's ``slot``;
        the free space of beams ``phase, phase + stride, ...`` only. ``beam_cs``: the cosines and
        sines of the beam angles ``a``, rotated by the heading in the kernel (the mapper's form);
        None: the directions ``cos(theta + a), sin(theta + a)`` (:func:`_integrate_scan`)."""
        inv_res = 1.0 / self.resolution
        _integrate_scan(
            self._L,
            self._open,
            self._mark,
            self._miss,
            slot,
            (float(x[0]) - self.origin[0]) * inv_res,
            (float(x[1]) - self.origin[1]) * inv_res,
            float(x[2]),
            np.ascontiguousarray(r, dtype=np.float64),
            *(cos_sin(float(x[2]) + np.ascontiguousarray(a, dtype=np.float64)) if beam_cs is None else beam_cs),
            beam_cs is not None,
            np.ascontiguousarray(hit, dtype=np.bool_),
            inv_res,
            *self._model,
            stride,
            phase,
        )

    # ------------------------------------------------------------------ read-out
    def probability(self) -> NDArray[np.float64]:
        """Occupancy probability of every cell, ``p = 1 - 1 / (1 + exp(l))`` (Thrun et al. 2005, sec. 9.2)."""
        return 1.0 - 1.0 / (1.0 + np.exp(self._L))

    def observed(self) -> NDArray[np.bool_]:
        """Cells that at least one beam has hit or crossed."""
        return self._mark > 0

    def to_trinary(self) -> NDArray[np.int8]:
        """``(height, width)`` int8: :data:`OCCUPIED` above ``occupied_thresh``, :data:`FREE` below
        ``free_thresh``, :data:`UNKNOWN` otherwise (row 0 at the bottom)."""
        out = np.full(self.shape, UNKNOWN, dtype=np.int8)
        out[self._L < logit(self.config.free_thresh)] = FREE
        out[self._L > logit(self.config.occupied_thresh)] = OCCUPIED
        return out

    def to_floorplan(self, name: str = "constructed") -> Floorplan:
        """The trinary map as a :class:`Floorplan` in the grid's frame (possibly without walls)."""
        return Floorplan(occupancy=self.to_trinary(), resolution=self.resolution, origin=self.origin, name=name)

    def occupied_points(self) -> NDArray[np.float64]:
        """``(N, 2)`` world coordinates of the centres of the occupied cells, metres."""
        iy, ix = np.nonzero(self._L > logit(self.config.occupied_thresh))
        return self.cell_to_world(np.column_stack([ix, iy]))

    def __repr__(self) -> str:
        return (
            f"OccupancyGrid({self.width} x {self.height} cells at {self.resolution:g} m, "
            f"origin ({self.origin[0]:g}, {self.origin[1]:g}), {self.scans} scans)"
        )


# ---------------------------------------------------------------------- compiled kernel
_MAX_SLOT = 127  # 2 * 127 + 1 = 255 is the largest uint8 mark
_BLOCK_SHIFT = 3
BLOCK = 1 << _BLOCK_SHIFT  # cells on a side of the blocks whose cells above the free clamp are counted
_NO_RETURN_INV_TAU = 4.0  # 1 / tau: a surface of log odds l passes on 2 / (1 + exp(4 l)) of a no-return miss
_NO_RETURN_TRACE = 1e-3  # a no-return beam stops where less than this fraction of its miss is left


def _block_sizes(height: int, width: int) -> NDArray[np.int32]:
    """``(ceil(H / BLOCK), ceil(W / BLOCK))`` the number of cells of each block (all above the free clamp at 0 log odds)."""
    rows = np.minimum(BLOCK, height - BLOCK * np.arange(-(-height // BLOCK)))
    cols = np.minimum(BLOCK, width - BLOCK * np.arange(-(-width // BLOCK)))
    return np.ascontiguousarray(np.outer(rows, cols), dtype=np.int32)


@njit(cache=True, nogil=True)
def _store(L, open_, iy, ix, old, new, lmin):  # pragma: no cover - compiled
    """``L[iy, ix] = new`` (its value was ``old``), keeping the block's count of cells above ``lmin``."""
    L[iy, ix] = new
    if old == lmin:
        if new != lmin:
            open_[iy >> _BLOCK_SHIFT, ix >> _BLOCK_SHIFT] += 1
    elif new == lmin:
        open_[iy >> _BLOCK_SHIFT, ix >> _BLOCK_SHIFT] -= 1


@njit(cache=True, nogil=True)
def _block_exit(m, n, fx, fy, gx, gy, x_major):  # pragma: no cover - compiled
    """The first step after ``m`` (at most ``n + 1``) at which the ray's cell leaves the block of step ``m``.

    Cell ``int(f + m g)`` on each axis is monotone in ``m``, so the steps inside one block are
    consecutive. On the major axis (``|g| = 1``, exact) the exit is counted; on the other it is
    found by bisection with the traversal's own expression.
    """
    cx = int(fx + m * gx)
    cy = int(fy + m * gy)
    bx = cx >> _BLOCK_SHIFT
    by = cy >> _BLOCK_SHIFT
    if x_major:
        e = m + (BLOCK * (bx + 1) - cx if gx > 0.0 else cx - BLOCK * bx + 1)
    else:
        e = m + (BLOCK * (by + 1) - cy if gy > 0.0 else cy - BLOCK * by + 1)
    if e > n + 1:
        e = n + 1
    # the minor axis: the last step before e still in the block, by bisection on (m, e]
    f, g, b = (fy, gy, by) if x_major else (fx, gx, bx)
    if int(f + (e - 1) * g) >> _BLOCK_SHIFT == b:
        return e
    lo = m  # inside
    hi = e  # first step known to be outside, or n + 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if int(f + mid * g) >> _BLOCK_SHIFT == b:
            lo = mid
        else:
            hi = mid
    return hi


@njit(cache=True, nogil=True)
def _clip_segment(x0, y0, x1, y1, W, H):  # pragma: no cover - compiled
    """Liang-Barsky clipping of the segment p0 -> p1 to [0, W] x [0, H]; returns (t0, t1), t0 > t1 if outside."""
    t0 = 0.0
    t1 = 1.0
    dx = x1 - x0
    dy = y1 - y0
    for k in range(4):
        if k == 0:
            p, q = -dx, x0
        elif k == 1:
            p, q = dx, W - x0
        elif k == 2:
            p, q = -dy, y0
        else:
            p, q = dy, H - y0
        if p == 0.0:
            if q < 0.0:
                return 1.0, 0.0
        else:
            t = q / p
            if p < 0.0:
                if t > t0:
                    t0 = t
            elif t < t1:
                t1 = t
    return t0, t1


@njit(cache=True, nogil=True)
def _grazing_run(b, ranges, ux, uy, inv_res, jump_abs, jump_rel):  # pragma: no cover - compiled
    """Cells before its endpoint along which beam ``b`` runs within one cell of the surface it returned from.

    The surface is known only between the endpoints of neighbouring beams on it (range jump at
    most ``jump_abs + jump_rel * range``, cells): the segments the scan spares. A segment from the
    endpoint ``e_b`` to a neighbour's endpoint ``e_j`` runs back along the beam, towards the
    sensor, for ``along = (e_b - e_j) . u_b`` and stays ``perp = |(e_b - e_j) x u_b|`` beside it,
    so the beam runs within one cell of it for ``along / perp = 1 / tan(alpha)`` cells (``alpha``
    the incidence on that segment). A segment that leaves the endpoint away from the sensor
    (``along <= 0``: the surface continues beyond the endpoint, or meets the beam head on) runs
    beside no cell the beam crossed: 0. The larger of the two neighbours' runs; -1 when no
    neighbour lies on the surface (an isolated return, or a surface so oblique that the
    neighbours' ranges jump): the incidence is unknown, and every miss of the beam stays weak.
    """
    B = ranges.shape[0]
    rb = ranges[b] * inv_res
    ex = rb * ux[b]
    ey = rb * uy[b]
    run = -1.0
    for j in (b - 1, b + 1):
        if j < 0 or j >= B:
            continue
        rj = ranges[j] * inv_res
        if not (np.isfinite(rj) and rj > 0.0) or abs(rj - rb) > jump_abs + jump_rel * min(rj, rb):
            continue
        tx = ex - rj * ux[j]
        ty = ey - rj * uy[j]
        t = math.sqrt(tx * tx + ty * ty)
        if t == 0.0:
            continue  # the same point: no direction
        along = tx * ux[b] + ty * uy[b]
        perp = max(abs(tx * uy[b] - ty * ux[b]), 1e-3 * t)
        g = along / perp if along > 0.0 else 0.0
        if g > run:
            run = g
    return run


@njit(cache=True, nogil=True)
def _minor_axis(s_minor, s_major, slope, c0, sign, n, size):  # pragma: no cover - compiled
    """Start and step on the minor axis of the true ray at the major-axis cell centres ``c0 + m sign``, m = 0..n.

    ``slope`` is d minor / d major of the ray from the sensor ``(s_major, s_minor)``; the two ends are
    kept inside ``[0, size)`` (the half cell before the first and after the last centre may lie
    beyond the grid's edge), so every step's cell is on the grid.
    """
    hi = size * (1.0 - 1e-12)
    f0 = min(max(s_minor + (c0 - s_major) * slope, 0.0), hi)
    f1 = min(max(s_minor + (c0 + n * sign - s_major) * slope, 0.0), hi)
    return f0, (f1 - f0) / n


@njit(cache=True, nogil=True)
def _integrate_scan(
    L,
    open_,
    mark,
    miss,
    k,
    sx,
    sy,
    theta,
    ranges,
    ca,
    sa,
    rotate,
    hit,
    inv_res,
    clear,
    l_hit,
    l_miss,
    lmin,
    lmax,
    jump_abs,
    jump_rel,
    l_far,
    near,
    stride=1,
    phase=0,
):  # pragma: no cover - compiled
    """Apply one scan to the log odds ``L`` in place.

    With ``rotate``, ``ca, sa`` are the cosines and sines of the beam angles ``a`` in the robot frame
    (:func:`mapping.core.se2.cos_sin`, computed once per beam layout) and a beam's direction in the
    grid frame is theirs rotated by ``theta``: ``cos(theta + a) = cos theta cos a - sin theta sin a``,
    ``sin(theta + a) = sin theta cos a + cos theta sin a`` (two products a beam instead of a cosine
    and a sine; equal to them within a few units in the last place). Without, they are the
    directions in the grid frame, ``cos(theta + a)`` and ``sin(theta + a)``. Coordinates are continuous cell units: ``sx, sy`` the sensor, ``clear`` the no-return
    clearing distance and ``jump_abs`` the surface jump; ``ranges`` are metres, scaled by
    ``inv_res`` (cells per metre). Pass 1 adds ``l_hit`` to the endpoint cell of every ``hit``
    beam; pass 1b marks the cells between the endpoints of neighbouring ``hit`` beams on one
    surface (range jump at most ``jump_abs + jump_rel * range``) as missed without changing them,
    so that no ray of this scan clears them; pass 2 traverses every ray (the cells of the true
    ray at the centre lines of its major axis' columns, :func:`_minor_axis`) and adds a miss to each crossed cell not hit in this scan, once per scan: the
    strongest of the misses its beams give it (mark ``2k+1`` = hit, ``2k`` = missed in slot ``k``,
    ``miss`` the miss applied; NaN for the spared surface, which no comparison replaces). The miss of a cell ``d`` cells
    before a finite endpoint is ``l_miss + (l_far - l_miss) c d^2 / (d^2 + (near + g)^2)``
    (:meth:`OccupancyGrid.update`: ``near`` in cells, ``g`` from :func:`_grazing_run`, ``c`` the
    centre offset); no-return beams add ``l_miss`` times ``2 / (1 + exp(4 l))`` of each cell crossed so
    far with log odds ``l > 0``.

    ``open_`` counts, per block of ``BLOCK x BLOCK`` cells, the cells above the free clamp
    ``lmin``, and every change of ``L`` keeps it. A miss cannot change a cell at ``lmin`` (every
    miss is negative), so a ray leaves such a cell alone and jumps over the blocks whose count is 0.
    """
    H, W = L.shape
    B = ranges.shape[0]
    hit_mark = 2 * k + 1
    miss_mark = 2 * k
    # pass 1: beam directions in the grid frame (the beam's cosine and sine rotated by theta) and endpoint hits
    ux = np.empty(B)
    uy = np.empty(B)
    ct = math.cos(theta)
    st = math.sin(theta)
    for b in range(B):
        if rotate:
            ux[b] = ct * ca[b] - st * sa[b]
            uy[b] = st * ca[b] + ct * sa[b]
        else:
            ux[b] = ca[b]
            uy[b] = sa[b]
        rb = ranges[b] * inv_res
        if not hit[b] or not np.isfinite(rb) or rb <= 0.0:
            continue
        ix = int(np.floor(sx + rb * ux[b]))
        iy = int(np.floor(sy + rb * uy[b]))
        if ix < 0 or iy < 0 or ix >= W or iy >= H:
            continue
        if mark[iy, ix] != hit_mark:
            mark[iy, ix] = hit_mark
            lc = L[iy, ix]
            v = lc + l_hit
            _store(L, open_, iy, ix, lc, lmax if v > lmax else v, lmin)
    # pass 1b: the surface between neighbouring endpoints is spared by this scan's misses
    if jump_abs > 0.0 or jump_rel > 0.0:
        for b in range(B - 1):
            r0 = ranges[b] * inv_res
            r1 = ranges[b + 1] * inv_res
            if not (hit[b] and hit[b + 1] and np.isfinite(r0) and np.isfinite(r1) and r0 > 0.0 and r1 > 0.0):
                continue
            if abs(r0 - r1) > jump_abs + jump_rel * min(r0, r1):
                continue
            ix = int(np.floor(sx + r0 * ux[b]))
            iy = int(np.floor(sy + r0 * uy[b]))
            jx = int(np.floor(sx + r1 * ux[b + 1]))
            jy = int(np.floor(sy + r1 * uy[b + 1]))
            n = max(abs(jx - ix), abs(jy - iy))
            gx = (jx - ix) / n if n > 0 else 0.0
            gy = (jy - iy) / n if n > 0 else 0.0
            for m in range(1, n):
                cx = int(ix + 0.5 + m * gx)
                cy = int(iy + 0.5 + m * gy)
                if cx >= 0 and cy >= 0 and cx < W and cy < H and mark[cy, cx] < miss_mark:
                    mark[cy, cx] = miss_mark
                    miss[cy, cx] = np.nan
    # pass 2: free space along each ray (of this scan's phase)
    for b in range(phase, B, stride):
        rb = ranges[b] * inv_res
        include_end = False
        returned = True
        if np.isfinite(rb):
            if rb <= 0.0:
                continue
        else:
            if clear <= 0.0:
                continue
            rb = clear
            include_end = True
            returned = False
        ex = sx + rb * ux[b]
        ey = sy + rb * uy[b]
        t0, t1 = _clip_segment(sx, sy, ex, ey, W, H)
        if t0 > t1:
            continue
        if t1 < 1.0:
            include_end = True  # the endpoint lies outside: every cell up to the border is crossed
        dx = ex - sx
        dy = ey - sy
        ix = min(max(int(np.floor(sx + t0 * dx)), 0), W - 1)
        iy = min(max(int(np.floor(sy + t0 * dy)), 0), H - 1)
        jx = min(max(int(np.floor(sx + t1 * dx)), 0), W - 1)
        jy = min(max(int(np.floor(sy + t1 * dy)), 0), H - 1)
        # the cells of the true ray, one per step along the major axis (a digital differential
        # analyser, no data-dependent branches): on each column (row) of cells, the cell the ray
        # crosses at the column's centre line (OccupancyGrid.update says why not Bresenham's line)
        x_major = abs(dx) >= abs(dy)
        n = abs(jx - ix) if x_major else abs(jy - iy)
        if n == 0:
            if include_end and mark[iy, ix] < miss_mark:
                mark[iy, ix] = miss_mark
                miss[iy, ix] = l_miss
                lc = L[iy, ix]
                v = lc + l_miss
                _store(L, open_, iy, ix, lc, lmin if v < lmin else v, lmin)
            continue
        if x_major:
            gx = 1.0 if jx > ix else -1.0  # cell step per iteration: +-1 on the major axis
            fx = ix + 0.5
            fy, gy = _minor_axis(sy, sx, dy / dx, ix + 0.5, gx, n, H)  # |gy| <= 1
        else:
            gy = 1.0 if jy > iy else -1.0
            fy = iy + 0.5
            fx, gx = _minor_axis(sx, sy, dx / dy, iy + 0.5, gy, n, W)
        # distance (cells) from step m to the endpoint: (n - m) steps of length |g| plus the part of
        # the ray beyond the grid; no-return beams keep the weak miss throughout
        step = math.sqrt(gx * gx + gy * gy)
        beyond = (1.0 - t1) * rb
        run = _grazing_run(b, ranges, ux, uy, inv_res, jump_abs, jump_rel) if returned else -1.0
        dl = l_far - l_miss if run >= 0.0 else 0.0  # no return or unknown incidence: weak misses only
        near2 = (near + run) * (near + run)
        inv_h = 2.0 / (abs(ux[b]) + abs(uy[b]))  # 1 / the cell's half extent across the ray
        n_end = n
        if not include_end:
            n -= 1  # stop before the endpoint cell
        through = 1.0  # no-return beam: how much of its miss is left after the cells it crossed
        m = 0
        while m <= n:
            cx = int(fx + m * gx)
            cy = int(fy + m * gy)
            if open_[cy >> _BLOCK_SHIFT, cx >> _BLOCK_SHIFT] == 0:
                # every cell of the block is clamped at the free limit, where no miss changes it (and a
                # no-return beam passes it undimmed): on to the ray's first cell outside the block
                m = _block_exit(m, n, fx, fy, gx, gy, x_major)
                continue
            k_m = m
            m += 1
            mk = mark[cy, cx]
            lc = L[cy, cx]
            if not returned:
                # a cell that holds a surface (log odds l > 0) may be the dark or glass wall that gave
                # no return: it and the cells behind it keep a fraction 2 / (1 + exp(l / tau)) of the miss
                if lc > 0.0:
                    through *= 2.0 / (1.0 + math.exp(lc * _NO_RETURN_INV_TAU))
                    if through < _NO_RETURN_TRACE:
                        break
            if mk > miss_mark:
                continue  # hit in this scan
            if lc == lmin:
                # clamped at the free limit: every miss is negative, so the cell stays at lmin whatever
                # this scan's misses are (its mark and miss are left: they are read only while L > lmin)
                continue
            lm = l_miss * through
            if dl != 0.0:
                d = (n_end - k_m) * step + beyond
                d2 = d * d
                # the true ray's distance from the cell's centre, against the cell's half extent across
                # the ray: a ray through the middle of a cell cannot pass an object filling it, one
                # near its edge may pass beside one
                off = (cx + 0.5 - sx) * uy[b] - (cy + 0.5 - sy) * ux[b]
                c = off * inv_h
                c = 1.0 - c * c
                c = c * c if c > 0.0 else 0.0
                lm = l_miss + dl * c * (d2 / (d2 + near2))
            if mk < miss_mark:
                mark[cy, cx] = miss_mark
                miss[cy, cx] = lm
                v = lc + lm
                _store(L, open_, cy, cx, lc, lmin if v < lmin else v, lmin)
            elif lm < miss[cy, cx]:  # missed before in this scan, more weakly: the stronger miss counts
                v = lc + (lm - miss[cy, cx])
                miss[cy, cx] = lm
                _store(L, open_, cy, cx, lc, lmin if v < lmin else v, lmin)


drop_stale_kernels(__name__)  # cached kernels compile in other modules' kernels: mapping.core.jit_cache
