"""Exact 2D ray casting against a floor plan's cells and analytic mover shapes.

Geometry
--------
The static world is the plan's *occupied* cells, each a closed square of side ``resolution``
in the frame documented in :mod:`floorplans.floorplan` (cell ``(ix, iy)`` spans
``[ox + ix r, ox + (ix + 1) r] x [oy + iy r, oy + (iy + 1) r]``; the origin's yaw is ignored, as
map_server does). A beam's range is the exact distance from its origin to the first point where it
meets the boundary of an occupied cell, up to floating-point rounding: the grid traversal of
Amanatides & Woo (1987) visits the cells a ray passes through in order, and the hit distance is the
ray parameter of the cell boundary it crosses, computed from the ray's own origin (no accumulated
steps).

- **Unknown cells do not block beams.** A real map is surrounded by unknown cells (the area
  outside its walls that the mapping robot never saw); a beam through a gap in a wall passes them.
- **Leaving the grid ends a beam as a no-return**, as does travelling ``max_range`` without a hit.
  A beam whose origin lies outside the grid is a no-return too.
- **A beam starting inside an occupied cell** (or inside a mover) has range 0.
- **Corners:** a beam passing through a cell corner (to within 1e-9 cells) touches the two cells
  beside it and stops there if either is occupied, so a 45-degree beam from a cell centre, which
  meets corner after corner, neither slips past a box's corner nor through a diagonal wall by
  rounding. (A beam running exactly along a cell edge sees the cells on the side that rounding
  puts it on.)
- **Movers** are discs and oriented boxes intersected analytically (ray-circle and slab
  intersection in the box frame); the nearest surface, static or mover, wins (a static surface
  at exactly the same distance wins the tie). Movers are hit wherever they are within
  ``max_range`` (even outside the grid) unless a static hit is nearer.

Threads: :meth:`Raycaster.cast` runs on the calling thread (a single scan is too short to gain
from starting threads); :meth:`Raycaster.cast_batch` spreads scans over numba's threads from
50 000 rays on.

Free space is skipped with a distance transform: from any point of a cell whose centre lies
``d`` cells from the nearest occupied cell's centre, no occupied cell is closer than
``d - sqrt(2)`` cells (each cell lies within ``sqrt(2)/2`` of its centre), so the ray can jump that
far (rounded down to whole cells, at most 254, stored in one byte per cell) and restart the
traversal there without missing a cell. The jump only changes the speed, not
the result: the final hit is still the exact boundary crossing.

Labels (int16): :data:`NO_RETURN` = -1, :data:`STATIC` = 0, and mover ``k`` (0-based) is ``k + 1``.

References
----------
J. Amanatides and A. Woo, "A Fast Voxel Traversal Algorithm for Ray Tracing", Eurographics 1987.
T. L. Kay and J. T. Kajiya, "Ray Tracing Complex Scenes", SIGGRAPH 1986 (slab intersection).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit, parallel_chunksize, prange
from numpy.typing import ArrayLike, NDArray

from floorplans.floorplan import Floorplan
from mapping.core.errors import ConfigError
from mapping.core.jit_cache import drop_stale_kernels
from sim_lidar.grid_search import distance_transform

NO_RETURN: int = -1
STATIC: int = 0

# Skip-field values (uint8): 255 marks an occupied cell; a free or unknown cell holds the whole
# number of cells a ray may jump from anywhere inside it, or 0 where stepping cell by cell is cheaper.
_OCCUPIED_MARK = 255
_MAX_JUMP = 254  # cells; longer open stretches take several jumps
_SKIP_MIN = 2.0  # cells; shorter jumps cost more than the cell steps they save
_SKIP_MARGIN = 0.01  # cells; keeps a landing point strictly clear of occupied cells
_CORNER_TOL = 1.0e-9  # cells; boundary crossings this close together are a pass through a corner
# cast_batch uses threads from this many rays on; for fewer, starting them costs more than it saves.
_PARALLEL_MIN_RAYS = 50_000
_CHUNK_SCANS = 8  # scans per chunk of cast_batch's parallel loop


@dataclass
class MoverShapes:
    """Analytic shapes of the moving obstacles at one instant, in world coordinates (metres).

    Parameters
    ----------
    discs
        ``(K, 3)`` rows ``(cx, cy, r)``.
    disc_ids
        ``(K,)`` 0-based mover index of each disc; a beam hitting it gets label ``id + 1``.
    boxes
        ``(J, 5)`` rows ``(cx, cy, half_x, half_y, yaw)``: centre, half extents along the box's own
        axes, and the box's heading in radians.
    box_ids
        ``(J,)`` 0-based mover index of each box.
    """

    discs: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    disc_ids: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    boxes: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 5)))
    box_ids: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __post_init__(self) -> None:
        self.discs = np.ascontiguousarray(np.asarray(self.discs, dtype=np.float64).reshape(-1, 3))
        self.boxes = np.ascontiguousarray(np.asarray(self.boxes, dtype=np.float64).reshape(-1, 5))
        self.disc_ids = np.ascontiguousarray(np.asarray(self.disc_ids, dtype=np.int64).reshape(-1))
        self.box_ids = np.ascontiguousarray(np.asarray(self.box_ids, dtype=np.int64).reshape(-1))
        if self.disc_ids.shape[0] != self.discs.shape[0]:
            raise ConfigError(
                f"MoverShapes.disc_ids has {self.disc_ids.shape[0]} entries for {self.discs.shape[0]} discs; give one id per disc"
            )
        if self.box_ids.shape[0] != self.boxes.shape[0]:
            raise ConfigError(
                f"MoverShapes.box_ids has {self.box_ids.shape[0]} entries for {self.boxes.shape[0]} boxes; give one id per box"
            )
        if not (np.isfinite(self.discs).all() and np.isfinite(self.boxes).all()):
            raise ConfigError("MoverShapes holds a non-finite coordinate; give finite disc and box parameters")
        if (self.discs[:, 2] < 0).any() or (self.boxes[:, 2:4] < 0).any():
            raise ConfigError("MoverShapes holds a negative radius or half extent; give sizes >= 0")
        if (self.disc_ids < 0).any() or (self.box_ids < 0).any():
            raise ConfigError("MoverShapes ids must be 0-based mover indices >= 0")

    @classmethod
    def empty(cls) -> MoverShapes:
        """No movers."""
        return cls()

    def __len__(self) -> int:
        """Number of shapes (discs plus boxes)."""
        return int(self.discs.shape[0] + self.boxes.shape[0])


# ---------------------------------------------------------------------------------- kernels
@njit(cache=True, fastmath=False)
def _trace(skip, gx, gy, dx, dy, tmax):  # pragma: no cover - compiled
    """Ray parameter (cells) of the first occupied-cell boundary on the ray ``g + t d``, or NaN.

    ``skip`` is the skip field, ``(gx, gy)`` the origin in cell units relative to the grid's
    corner, ``(dx, dy)`` a unit direction and ``tmax`` the range limit in cells. Amanatides & Woo
    (1987) traversal with distance-transform jumps through open space.
    """
    height, width = skip.shape
    fx = math.floor(gx)
    fy = math.floor(gy)
    if fx < 0 or fy < 0 or fx >= width or fy >= height:
        return np.nan
    ix = int(fx)
    iy = int(fy)
    if dx > 0.0:
        step_x = 1
        inv_x = 1.0 / dx
        t_next_x = (ix + 1 - gx) * inv_x
    elif dx < 0.0:
        step_x = -1
        inv_x = 1.0 / dx
        t_next_x = (ix - gx) * inv_x
    else:
        step_x = 0
        inv_x = 0.0
        t_next_x = np.inf
    if dy > 0.0:
        step_y = 1
        inv_y = 1.0 / dy
        t_next_y = (iy + 1 - gy) * inv_y
    elif dy < 0.0:
        step_y = -1
        inv_y = 1.0 / dy
        t_next_y = (iy - gy) * inv_y
    else:
        step_y = 0
        inv_y = 0.0
        t_next_y = np.inf
    t = 0.0
    while True:
        s = skip[iy, ix]
        if s == _OCCUPIED_MARK:
            return t
        if s != 0:
            # Jump through open space and restart the traversal at the landing cell.
            t += s
            if t > tmax:
                return np.nan
            fx = math.floor(gx + t * dx)
            fy = math.floor(gy + t * dy)
            if fx < 0 or fy < 0 or fx >= width or fy >= height:
                return np.nan
            ix = int(fx)
            iy = int(fy)
            if step_x > 0:
                t_next_x = (ix + 1 - gx) * inv_x
            elif step_x < 0:
                t_next_x = (ix - gx) * inv_x
            if step_y > 0:
                t_next_y = (iy + 1 - gy) * inv_y
            elif step_y < 0:
                t_next_y = (iy - gy) * inv_y
            continue
        gap = t_next_x - t_next_y
        if gap < -_CORNER_TOL:
            t = t_next_x
            ix += step_x
            if ix < 0 or ix >= width:
                return np.nan
            t_next_x = (ix + (step_x > 0) - gx) * inv_x
        elif gap > _CORNER_TOL:
            t = t_next_y
            iy += step_y
            if iy < 0 or iy >= height:
                return np.nan
            t_next_y = (iy + (step_y > 0) - gy) * inv_y
        else:
            # Through a cell corner (to rounding): the ray touches both side cells, which count
            # as hit (closed squares), then continues in the diagonal cell.
            t = min(t_next_x, t_next_y)
            if t > tmax:
                return np.nan
            nx = ix + step_x
            ny = iy + step_y
            x_inside = 0 <= nx < width
            y_inside = 0 <= ny < height
            if x_inside and skip[iy, nx] == _OCCUPIED_MARK:
                return t_next_x
            if y_inside and skip[ny, ix] == _OCCUPIED_MARK:
                return t_next_y
            if not (x_inside and y_inside):
                return np.nan
            ix = nx
            iy = ny
            t_next_x = (ix + (step_x > 0) - gx) * inv_x
            t_next_y = (iy + (step_y > 0) - gy) * inv_y
        if t > tmax:
            return np.nan


@njit(cache=True, fastmath=False)
def _hit_movers(
    x, y, cos_a, sin_a, max_range, discs, disc_ids, boxes, box_ids, ranges, labels
):  # pragma: no cover - compiled
    """Overwrite each beam's range and label where a mover surface is nearer than what it holds.

    Beams start at ``(x, y)`` with unit directions ``(cos_a, sin_a)``. Discs: the smaller root
    of ``|o + t d - c|^2 = r^2``. Boxes: slab intersection in the box frame (Kay & Kajiya 1986).
    An origin inside a shape gives 0.
    """
    n_beams = cos_a.shape[0]
    for k in range(discs.shape[0]):
        fx = x - discs[k, 0]
        fy = y - discs[k, 1]
        c = fx * fx + fy * fy - discs[k, 2] * discs[k, 2]
        label = disc_ids[k] + 1
        for b in range(n_beams):
            if c <= 0.0:
                t = 0.0  # origin inside the disc
            else:
                half_b = fx * cos_a[b] + fy * sin_a[b]
                disc = half_b * half_b - c
                if half_b >= 0.0 or disc < 0.0:
                    continue  # disc behind the origin, or missed
                t = -half_b - math.sqrt(disc)
            if t <= max_range and (labels[b] == NO_RETURN or t < ranges[b]):
                ranges[b] = t
                labels[b] = label
    for j in range(boxes.shape[0]):
        cs = math.cos(boxes[j, 4])
        sn = math.sin(boxes[j, 4])
        # Origin in the box frame.
        px = cs * (x - boxes[j, 0]) + sn * (y - boxes[j, 1])
        py = -sn * (x - boxes[j, 0]) + cs * (y - boxes[j, 1])
        hx = boxes[j, 2]
        hy = boxes[j, 3]
        label = box_ids[j] + 1
        for b in range(n_beams):
            qx = cs * cos_a[b] + sn * sin_a[b]
            qy = -sn * cos_a[b] + cs * sin_a[b]
            t_in = 0.0
            t_out = np.inf
            if qx != 0.0:
                t1 = (-hx - px) / qx
                t2 = (hx - px) / qx
                t_in = max(t_in, min(t1, t2))
                t_out = min(t_out, max(t1, t2))
            elif abs(px) > hx:
                continue
            if qy != 0.0:
                t1 = (-hy - py) / qy
                t2 = (hy - py) / qy
                t_in = max(t_in, min(t1, t2))
                t_out = min(t_out, max(t1, t2))
            elif abs(py) > hy:
                continue
            if t_in <= t_out and t_in <= max_range and (labels[b] == NO_RETURN or t_in < ranges[b]):
                ranges[b] = t_in
                labels[b] = label


@njit(cache=True, fastmath=False)
def _scan_static(skip, gx, gy, cos_a, sin_a, ch, sh, tmax, resolution, out):  # pragma: no cover - compiled
    """Static ranges (m, NaN for none) of one scan from grid point ``(gx, gy)``; beam ``b`` points
    along ``(cos_a[b], sin_a[b])`` turned by the heading whose cosine and sine are ``(ch, sh)``."""
    max_range = tmax * resolution
    for b in range(cos_a.shape[0]):
        # Direction of angle + heading by the angle-sum identities.
        dx = cos_a[b] * ch - sin_a[b] * sh
        dy = sin_a[b] * ch + cos_a[b] * sh
        r = _trace(skip, gx, gy, dx, dy, tmax) * resolution
        out[b] = r if r <= max_range else np.nan


@njit(cache=True, fastmath=False)
def _cast_scan(
    skip, corner, resolution, origin, angles, max_range, discs, disc_ids, boxes, box_ids, ranges, labels
):  # pragma: no cover - compiled
    """One scan against the plan and the movers; False (nothing cast) if an angle is not finite."""
    n_beams = angles.shape[0]
    cos_a = np.empty(n_beams)
    sin_a = np.empty(n_beams)
    for b in range(n_beams):
        if not math.isfinite(angles[b]):
            return False
        cos_a[b] = math.cos(angles[b])
        sin_a[b] = math.sin(angles[b])
    gx = (origin[0] - corner[0]) / resolution
    gy = (origin[1] - corner[1]) / resolution
    _scan_static(skip, gx, gy, cos_a, sin_a, 1.0, 0.0, max_range / resolution, resolution, ranges)
    for b in range(n_beams):
        labels[b] = STATIC if ranges[b] == ranges[b] else NO_RETURN
    if discs.shape[0] + boxes.shape[0] > 0:
        _hit_movers(origin[0], origin[1], cos_a, sin_a, max_range, discs, disc_ids, boxes, box_ids, ranges, labels)
    return True


@njit(cache=True, fastmath=False, parallel=True)
def _cast_many(skip, corner, resolution, origins, angles, headings, max_range, out):  # pragma: no cover - compiled
    """Static scans from many poses, in parallel over scans."""
    cos_a = np.cos(angles)
    sin_a = np.sin(angles)
    for i in prange(origins.shape[0]):
        gx = (origins[i, 0] - corner[0]) / resolution
        gy = (origins[i, 1] - corner[1]) / resolution
        ch = math.cos(headings[i])
        sh = math.sin(headings[i])
        _scan_static(skip, gx, gy, cos_a, sin_a, ch, sh, max_range / resolution, resolution, out[i])


@njit(cache=True, fastmath=False)
def _cast_many_serial(
    skip, corner, resolution, origins, angles, headings, max_range, out
):  # pragma: no cover - compiled
    """:func:`_cast_many` on the calling thread (cheaper for small batches)."""
    cos_a = np.cos(angles)
    sin_a = np.sin(angles)
    for i in range(origins.shape[0]):
        gx = (origins[i, 0] - corner[0]) / resolution
        gy = (origins[i, 1] - corner[1]) / resolution
        ch = math.cos(headings[i])
        sh = math.sin(headings[i])
        _scan_static(skip, gx, gy, cos_a, sin_a, ch, sh, max_range / resolution, resolution, out[i])


# ---------------------------------------------------------------------------------- API
def _skip_field(plan: Floorplan) -> NDArray[np.uint8]:
    """Per-cell jump length in whole cells (see the module docstring); 255 marks occupied cells.

    One byte per cell keeps the field of a 1000 x 1000 plan (1 MB) in the processor's cache.
    """
    occupied = plan.occupied
    if not occupied.any():
        return np.full(occupied.shape, _MAX_JUMP, dtype=np.uint8)
    # Distance from each cell centre to the nearest occupied cell centre, in cells (exact EDT).
    d = distance_transform(occupied)
    jump = np.floor(np.minimum(d - math.sqrt(2.0) - _SKIP_MARGIN, _MAX_JUMP))
    jump[jump < _SKIP_MIN] = 0
    out = jump.astype(np.uint8)
    out[occupied] = _OCCUPIED_MARK
    return np.ascontiguousarray(out)


def _check_range(max_range: float) -> float:
    value = float(max_range)
    if not (math.isfinite(value) and value > 0.0):
        raise ConfigError(f"max_range must be a finite distance > 0 m (got {max_range!r})")
    return value


def _float_array(values: ArrayLike, shape_tail: tuple[int, ...], name: str) -> NDArray[np.float64]:
    a = np.ascontiguousarray(values, dtype=np.float64)
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail:
        want = "(N" + "".join(f", {n}" for n in shape_tail) + ")"
        raise ConfigError(f"{name} must have shape {want} (got {a.shape}); pass a float array of that shape")
    if not np.isfinite(a).all():
        raise ConfigError(f"{name} holds a non-finite value; pass finite numbers")
    return a


class Raycaster:
    """Exact ray caster for one floor plan (see the module docstring for the geometry).

    Parameters
    ----------
    plan
        The floor plan; its occupied cells block beams, free and unknown cells do not.

    The skip field (a distance transform of the occupied cells) is computed once here.
    """

    def __init__(self, plan: Floorplan) -> None:
        self.plan = plan
        self.resolution = float(plan.resolution)
        self._corner = np.array(plan.origin[:2], dtype=np.float64)
        self._skip = _skip_field(plan)

    def cast(
        self,
        origin: ArrayLike,
        angles: ArrayLike,
        max_range: float,
        movers: MoverShapes | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.int16]]:
        """Cast beams from one origin against the plan and the movers.

        Parameters
        ----------
        origin
            ``(2,)`` world position of the sensor in metres.
        angles
            ``(B,)`` beam directions in the *world* frame, radians counter-clockwise from +x
            (a robot-frame scan is ``beam_angles + heading``).
        max_range
            Range limit in metres; beams without a hit within it are no-returns.
        movers
            Mover shapes at this instant, or None for the static plan only.

        Returns
        -------
        ranges
            ``(B,)`` float64 distances in metres, NaN for no return.
        labels
            ``(B,)`` int16: :data:`NO_RETURN`, :data:`STATIC`, or mover index + 1.
        """
        o = np.asarray(origin, dtype=np.float64)
        if o.shape != (2,) or not (math.isfinite(o[0]) and math.isfinite(o[1])):
            raise ConfigError(f"origin must be a finite (2,) position in metres (got {origin!r})")
        a = np.asarray(angles, dtype=np.float64)
        if a.ndim != 1:
            raise ConfigError(f"angles must have shape (B,) (got {a.shape}); pass a 1-D float array")
        r_max = _check_range(max_range)
        m = movers if movers is not None else _EMPTY
        ranges = np.empty(a.shape[0], dtype=np.float64)
        labels = np.empty(a.shape[0], dtype=np.int16)
        done = _cast_scan(
            self._skip,
            self._corner,
            self.resolution,
            np.ascontiguousarray(o),
            np.ascontiguousarray(a),
            r_max,
            m.discs,
            m.disc_ids,
            m.boxes,
            m.box_ids,
            ranges,
            labels,
        )
        if not done:
            raise ConfigError("angles holds a non-finite value; pass finite beam directions in radians")
        return ranges, labels

    def cast_batch(
        self,
        origins: ArrayLike,
        angles: ArrayLike,
        headings: ArrayLike,
        max_range: float,
    ) -> NDArray[np.float64]:
        """Cast many scans against the static plan (no movers), in parallel over scans.

        Parameters
        ----------
        origins
            ``(N, 2)`` world sensor positions in metres.
        angles
            ``(B,)`` beam angles in the robot frame, radians.
        headings
            ``(N,)`` robot headings in radians; scan ``i`` casts ``angles + headings[i]``.
        max_range
            Range limit in metres.

        Returns
        -------
        ``(N, B)`` float64 ranges in metres, NaN for no return.
        """
        o = _float_array(origins, (2,), "origins")
        a = _float_array(angles, (), "angles")
        h = _float_array(headings, (), "headings")
        if h.shape[0] != o.shape[0]:
            raise ConfigError(
                f"headings has {h.shape[0]} entries for {o.shape[0]} origins; give one heading per origin"
            )
        r_max = _check_range(max_range)
        out = np.empty((o.shape[0], a.shape[0]), dtype=np.float64)
        kernel = _cast_many if o.shape[0] > 1 and out.size >= _PARALLEL_MIN_RAYS else _cast_many_serial
        # Small chunks of scans are handed out on demand, so a thread that the OS holds back
        # (other processes on the cores) does not leave the others waiting at the end.
        with parallel_chunksize(_CHUNK_SCANS):
            kernel(self._skip, self._corner, self.resolution, o, a, h, r_max, out)
        return out


_EMPTY = MoverShapes.empty()


def throughput(
    raycaster: Raycaster,
    origins: ArrayLike,
    angles: ArrayLike,
    headings: ArrayLike,
    max_range: float,
    movers: MoverShapes | None = None,
    repeats: int = 3,
) -> float:
    """Median rays per second of casting every scan ``repeats`` times (after one warm-up pass).

    Without movers the scans go through :meth:`Raycaster.cast_batch` in one call; with movers
    each scan is a separate :meth:`Raycaster.cast` call (``angles + headings[i]``), as a simulator
    stepping movers does.
    """
    o = np.ascontiguousarray(origins, dtype=np.float64).reshape(-1, 2)
    a = np.ascontiguousarray(angles, dtype=np.float64).reshape(-1)
    h = np.ascontiguousarray(headings, dtype=np.float64).reshape(-1)
    if repeats < 1:
        raise ConfigError(f"repeats must be >= 1 (got {repeats})")

    def run() -> None:
        if movers is None:
            raycaster.cast_batch(o, a, h, max_range)
        else:
            for i in range(o.shape[0]):
                raycaster.cast(o[i], a + h[i], max_range, movers)

    run()
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        rates.append(o.shape[0] * a.shape[0] / (time.perf_counter() - t0))
    return float(np.median(rates))


drop_stale_kernels(__name__)  # cached kernels compile in other modules' kernels: mapping.core.jit_cache
