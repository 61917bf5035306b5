"""The :class:`Floorplan`: a three-state raster in a metric frame.

Conventions (the ROS ``nav_msgs/OccupancyGrid`` ones):

- ``occupancy[iy, ix]`` with row ``iy = 0`` at the *bottom* of the map (smallest y). Image files
  are stored the other way up (row 0 is the top); the loader flips them.
- Values: :data:`FREE` = 0, :data:`OCCUPIED` = 100, :data:`UNKNOWN` = -1.
- ``origin`` = (x, y, yaw) is the world pose of the bottom-left corner of cell (0, 0), in metres
  and radians. Only yaw = 0 is supported for geometry (as in map_server, which ignores it).
- Cells are squares of side ``resolution`` metres; cell (ix, iy) spans
  ``[ox + ix r, ox + (ix + 1) r) x [oy + iy r, oy + (iy + 1) r)``.
- World points are ``(N, 2)`` float64 arrays in metres; cells are ``(N, 2)`` int arrays of
  ``(ix, iy)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

FREE: int = 0
OCCUPIED: int = 100
UNKNOWN: int = -1


@dataclass(frozen=True, eq=False)
class Floorplan:
    """A floor plan: occupied, free and unknown cells with a resolution and an origin.

    Parameters
    ----------
    occupancy
        ``(height, width)`` int8 array of :data:`FREE`, :data:`OCCUPIED`, :data:`UNKNOWN`;
        row 0 is the bottom of the map.
    resolution
        Cell size in metres.
    origin
        World pose ``(x, y, yaw)`` of the bottom-left corner of cell (0, 0).
    name
        A short name (the file stem for loaded plans).
    source
        The file the plan was read from, if any.
    dark
        ``(height, width)`` bool mask of cells whose surface is dark or glass (a lidar often gets
        no return from them), or None for none. Marked by a plan colour or a YAML key
        (:mod:`floorplans.loader`).
    """

    occupancy: NDArray[np.int8]
    resolution: float
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    name: str = "plan"
    source: Path | None = field(default=None)
    dark: NDArray[np.bool_] | None = field(default=None)

    # ------------------------------------------------------------------ shape and masks
    @property
    def height(self) -> int:
        """Number of cell rows (along y)."""
        return int(self.occupancy.shape[0])

    @property
    def width(self) -> int:
        """Number of cell columns (along x)."""
        return int(self.occupancy.shape[1])

    @property
    def size_m(self) -> tuple[float, float]:
        """Extent ``(width, height)`` in metres."""
        return self.width * self.resolution, self.height * self.resolution

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """World bounds ``(xmin, xmax, ymin, ymax)`` in metres."""
        ox, oy = self.origin[0], self.origin[1]
        w, h = self.size_m
        return ox, ox + w, oy, oy + h

    @cached_property
    def occupied(self) -> NDArray[np.bool_]:
        """Boolean mask of occupied cells."""
        return self.occupancy == OCCUPIED

    @cached_property
    def free(self) -> NDArray[np.bool_]:
        """Boolean mask of free cells."""
        return self.occupancy == FREE

    @cached_property
    def unknown(self) -> NDArray[np.bool_]:
        """Boolean mask of unknown cells."""
        return self.occupancy == UNKNOWN

    @property
    def free_fraction(self) -> float:
        """Fraction of all cells that are free."""
        return float(self.free.mean())

    # ------------------------------------------------------------------ frames
    def world_to_cell(self, xy: ArrayLike) -> NDArray[np.int64]:
        """Cell indices ``(ix, iy)`` containing world points.

        Parameters
        ----------
        xy
            ``(N, 2)`` or ``(2,)`` world points in metres.

        Returns
        -------
        ``(N, 2)`` (or ``(2,)``) int64 cell indices; they may lie outside the grid
        (see :meth:`in_bounds`).
        """
        p = np.asarray(xy, dtype=np.float64)
        o = np.asarray(self.origin[:2], dtype=np.float64)
        return np.floor((p - o) / self.resolution).astype(np.int64)

    def cell_to_world(self, ij: ArrayLike) -> NDArray[np.float64]:
        """World coordinates of cell centres.

        Parameters
        ----------
        ij
            ``(N, 2)`` or ``(2,)`` cell indices ``(ix, iy)``.

        Returns
        -------
        ``(N, 2)`` (or ``(2,)``) cell-centre points in metres.
        """
        c = np.asarray(ij, dtype=np.float64)
        o = np.asarray(self.origin[:2], dtype=np.float64)
        return o + (c + 0.5) * self.resolution

    def in_bounds(self, ij: ArrayLike) -> NDArray[np.bool_]:
        """Whether cell indices ``(ix, iy)`` lie inside the grid."""
        c = np.asarray(ij)
        return (c[..., 0] >= 0) & (c[..., 0] < self.width) & (c[..., 1] >= 0) & (c[..., 1] < self.height)

    def value_at(self, xy: ArrayLike) -> NDArray[np.int8]:
        """Occupancy value at world points; points outside the grid read as :data:`UNKNOWN`."""
        ij = self.world_to_cell(xy)
        inside = self.in_bounds(ij)
        out = np.full(inside.shape, UNKNOWN, dtype=np.int8)
        out[inside] = self.occupancy[ij[inside, 1], ij[inside, 0]] if ij.ndim > 1 else self.occupancy[ij[1], ij[0]]
        return out

    # ------------------------------------------------------------------ derived maps
    @cached_property
    def clearance(self) -> NDArray[np.float64]:
        """Distance in metres from each free cell's centre to the nearest non-free cell.

        Non-free cells (occupied and unknown) have clearance 0. Cells beyond the grid edge count as
        non-free. Computed with OpenCV's exact Euclidean distance transform.
        """
        free = np.zeros((self.height + 2, self.width + 2), dtype=np.uint8)
        free[1:-1, 1:-1] = self.free
        dist = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
        # distanceTransform measures centre-to-centre distance to the nearest zero pixel; the
        # obstacle's boundary is half a cell closer.
        return np.where(self.free, (dist.astype(np.float64) - 0.5) * self.resolution, 0.0)

    @cached_property
    def wall_clearance(self) -> NDArray[np.float64]:
        """Distance in metres from each cell's centre to the nearest *occupied* cell's boundary.

        Unknown cells do not count as obstacles here (a beam or a robot is only stopped by walls).
        """
        not_occ = np.ones((self.height, self.width), dtype=np.uint8)
        not_occ[self.occupied] = 0
        if not self.occupied.any():
            return np.full(not_occ.shape, np.inf)
        dist = cv2.distanceTransform(not_occ, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float64)
        return np.where(self.occupied, 0.0, (dist - 0.5) * self.resolution)

    def largest_free_region(self) -> NDArray[np.bool_]:
        """Boolean mask of the largest 4-connected component of free cells."""
        n, labels, stats, _ = cv2.connectedComponentsWithStats(self.free.astype(np.uint8), connectivity=4)
        if n <= 1:
            return np.zeros_like(self.free)
        biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        return labels == biggest

    def to_image(self) -> NDArray[np.uint8]:
        """Trinary map_server image (row 0 at the top): 0 occupied, 254 free, 205 unknown."""
        img = np.full(self.occupancy.shape, 205, dtype=np.uint8)
        img[self.free] = 254
        img[self.occupied] = 0
        return np.ascontiguousarray(img[::-1])

    def __str__(self) -> str:
        w, h = self.size_m
        return (
            f"Floorplan '{self.name}': {self.width} x {self.height} cells at {self.resolution:g} m "
            f"({w:.1f} m x {h:.1f} m), origin ({self.origin[0]:g}, {self.origin[1]:g}), "
            f"free {100 * self.free_fraction:.1f} %, occupied {100 * self.occupied.mean():.1f} %, "
            f"unknown {100 * self.unknown.mean():.1f} %"
        )

    __repr__ = __str__

    def with_occupied(self, mask: ArrayLike, name: str | None = None) -> Floorplan:
        """A copy of the plan with the cells of ``mask`` (``(height, width)`` bool) made occupied."""
        m = np.asarray(mask, dtype=bool)
        if m.shape != self.occupancy.shape:
            raise ValueError(f"mask has shape {m.shape}, the plan {self.occupancy.shape}")
        occ = self.occupancy.copy()
        occ[m] = OCCUPIED
        return Floorplan(occ, self.resolution, self.origin, name or self.name, self.source, self.dark)


def footprint_mask(
    plan: Floorplan,
    centres: ArrayLike,
    sizes: ArrayLike,
    is_box: ArrayLike,
    yaws: ArrayLike,
) -> NDArray[np.bool_]:
    """Cells of ``plan`` whose centre lies inside any of the given discs or oriented boxes.

    Parameters
    ----------
    plan
        The grid to rasterise onto.
    centres
        ``(N, 2)`` shape centres, metres.
    sizes
        ``(N, 2)`` box length (along its yaw) and width, or a disc's diameter twice, metres.
    is_box
        ``(N,)`` True for a box, False for a disc.
    yaws
        ``(N,)`` box headings, radians (ignored for discs).

    Returns
    -------
    ``(height, width)`` bool mask. A shape thinner than a cell still marks the cell holding its centre.
    """
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    sz = np.asarray(sizes, dtype=np.float64).reshape(-1, 2)
    box = np.asarray(is_box, dtype=bool).reshape(-1)
    yaw = np.asarray(yaws, dtype=np.float64).reshape(-1)
    out = np.zeros(plan.occupancy.shape, dtype=bool)
    res = plan.resolution
    for i in range(c.shape[0]):
        reach = 0.5 * float(np.hypot(*sz[i])) + res
        lo = plan.world_to_cell(c[i] - reach)
        hi = plan.world_to_cell(c[i] + reach)
        x0, y0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
        x1, y1 = min(int(hi[0]), plan.width - 1), min(int(hi[1]), plan.height - 1)
        if x1 < x0 or y1 < y0:
            continue
        ix, iy = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
        pts = plan.cell_to_world(np.column_stack([ix.ravel(), iy.ravel()])) - c[i]
        if box[i]:
            cs, sn = math.cos(yaw[i]), math.sin(yaw[i])
            u = cs * pts[:, 0] + sn * pts[:, 1]
            v = -sn * pts[:, 0] + cs * pts[:, 1]
            inside = (np.abs(u) <= max(0.5 * sz[i, 0], 0.5 * res)) & (np.abs(v) <= max(0.5 * sz[i, 1], 0.5 * res))
        else:
            inside = np.hypot(pts[:, 0], pts[:, 1]) <= max(0.5 * sz[i, 0], 0.5 * res)
        out[iy.ravel()[inside], ix.ravel()[inside]] = True
    return out
