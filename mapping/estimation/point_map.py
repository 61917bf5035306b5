"""The static point map of the scan-to-map filter: one running-mean point per voxel of a fixed grid.

Insertion and lookup are linear in the number of points and need no tree rebuild: a query
searches the rings of voxels around its own. A soft association target (:func:`_soft_nearest_one`)
blends the nearest map points within a voxel's window of the nearest, so that the target slides
along a surface as the query moves instead of jumping from one map point to the next. Scans are
inserted densified along their surfaces (:func:`densified_scan_points`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from mapping.core.errors import ConfigError
from mapping.core.jit_cache import drop_stale_kernels
from mapping.core.se2 import cos_sin

if TYPE_CHECKING:
    from mapping.estimation.scan_filter import ScanFilterConfig

__all__ = ["PointMap", "densified_scan_points", "scan_to_world"]

Array = NDArray[np.float64]

# the along-surface window of a soft association target, in voxels (:func:`_soft_nearest_one`)
SOFT_WINDOW_VOXELS = 1.0


@njit(cache=True, nogil=True)
def _insert(px, py, ox, oy, inv, index, sums, counts, cells, means, born, stamp, n):  # pragma: no cover - compiled
    H, W = index.shape
    cap = counts.shape[0]
    for i in range(px.shape[0]):
        ix = math.floor((px[i] - ox) * inv)
        iy = math.floor((py[i] - oy) * inv)
        if ix < 0 or iy < 0 or ix >= W or iy >= H:
            continue
        j = index[iy, ix]
        if j < 0:
            if n >= cap:
                return n
            j = n
            n += 1
            index[iy, ix] = j
            cells[j, 0] = iy
            cells[j, 1] = ix
            born[j] = stamp
            sums[j, 0] = 0.0
            sums[j, 1] = 0.0
            counts[j] = 0.0
        sums[j, 0] += px[i]
        sums[j, 1] += py[i]
        counts[j] += 1.0
        means[j, 0] = sums[j, 0] / counts[j]
        means[j, 1] = sums[j, 1] / counts[j]
    return n


@njit(cache=True, nogil=True)
def _nearest_one(x, y, ox, oy, inv, voxel, index, means, max_dist):  # pragma: no cover - compiled
    """Index of the nearest map mean to ``(x, y)`` within ``max_dist``, -1 if none, and its squared distance.

    Rings of voxels around the query's voxel, nearest ring first; the search stops once the next
    ring's nearest possible point, ``(ring - 1) voxel`` away, is no closer than the best so far.
    Of equally distant means the last one visited is returned.
    """
    H, W = index.shape
    rings = math.ceil(max_dist * inv) + 1
    cx = math.floor((x - ox) * inv)
    cy = math.floor((y - oy) * inv)
    best = max_dist * max_dist
    bj = -1
    for ring in range(rings + 1):
        if bj >= 0 and (ring - 1) * voxel > 0.0 and ((ring - 1) * voxel) ** 2 >= best:
            break
        for dy in range(-ring, ring + 1):
            iy = cy + dy
            if iy < 0 or iy >= H:
                continue
            step = 1 if (dy == -ring or dy == ring or ring == 0) else 2 * ring
            dx = -ring
            while dx <= ring:
                ix = cx + dx
                if 0 <= ix < W:
                    j = index[iy, ix]
                    if j >= 0:
                        ex = means[j, 0] - x
                        ey = means[j, 1] - y
                        d2 = ex * ex + ey * ey
                        if d2 <= best:
                            best = d2
                            bj = j
                dx += step
    return bj, best


@njit(cache=True, nogil=True)
def _soft_nearest_one(x, y, ox, oy, inv, voxel, index, means, max_dist):  # pragma: no cover - compiled
    """A target on the map near ``(x, y)`` that moves continuously with the query.

    Returns ``(found, tx, ty, d2)``: ``d2`` the squared distance of the nearest map mean (within
    ``max_dist``) and ``(tx, ty)`` the mean of the map means ``j`` whose squared distance
    ``d2_j`` exceeds ``d2`` by less than ``h^2`` (``h`` = :data:`SOFT_WINDOW_VOXELS` voxels),
    weighted by ``(1 - (d2_j - d2) / h^2)^2``. The nearest mean has weight 1, and a mean that
    ties with it weighs 1 as well, so where the nearest neighbour switches the target does not
    jump: it is a smooth interpolation along the surface, where the nearest mean alone would
    move in steps of the map's spacing (the knife-edge of nearest-neighbour association).
    """
    j0, d2 = _nearest_one(x, y, ox, oy, inv, voxel, index, means, max_dist)
    if j0 < 0:
        return False, 0.0, 0.0, d2
    h2 = (SOFT_WINDOW_VOXELS * voxel) ** 2
    reach2 = d2 + h2
    H, W = index.shape
    # the voxels that can hold a mean within the window's reach (a mean lies in its own voxel): the
    # cells overlapping the square of half-side reach around the query, widened by a margin far above
    # the rounding of the means and of the test below, so every mean that passes the test is visited,
    # in the same row-major order as any larger box would visit it (so the sums are the same bits)
    reach = math.sqrt(reach2) * (1.0 + 1e-9) + 1e-9
    x0 = max(math.floor((x - reach - ox) * inv), 0)
    x1 = min(math.floor((x + reach - ox) * inv) + 1, W)
    sw = 0.0
    sx = 0.0
    sy = 0.0
    for iy in range(max(math.floor((y - reach - oy) * inv), 0), min(math.floor((y + reach - oy) * inv) + 1, H)):
        for ix in range(x0, x1):
            j = index[iy, ix]
            if j >= 0:
                ex = means[j, 0] - x
                ey = means[j, 1] - y
                e = (ex * ex + ey * ey - d2) / h2
                if e < 1.0:
                    w = (1.0 - max(e, 0.0)) ** 2
                    sw += w
                    sx += w * means[j, 0]
                    sy += w * means[j, 1]
    return True, sx / sw, sy / sw, d2


@njit(cache=True, nogil=True)
def _soft_nearest(px, py, ox, oy, inv, voxel, index, means, max_dist, out, out_dist):  # pragma: no cover - compiled
    """:func:`_soft_nearest_one` of each query point (target NaN and distance inf where none is in reach)."""
    for i in range(px.shape[0]):
        out[i, 0] = np.nan
        out[i, 1] = np.nan
        out_dist[i] = np.inf
        if not (math.isfinite(px[i]) and math.isfinite(py[i])):
            continue
        found, tx, ty, d2 = _soft_nearest_one(px[i], py[i], ox, oy, inv, voxel, index, means, max_dist)
        if found:
            out[i, 0] = tx
            out[i, 1] = ty
            out_dist[i] = math.sqrt(d2)


@njit(cache=True, nogil=True)
def _nearest(px, py, ox, oy, inv, voxel, index, means, max_dist, out_idx, out_dist):  # pragma: no cover - compiled
    """:func:`_nearest_one` of each query point (index -1 and distance inf where none is in reach)."""
    for i in range(px.shape[0]):
        x = px[i]
        y = py[i]
        out_idx[i] = -1
        out_dist[i] = np.inf
        if not (math.isfinite(x) and math.isfinite(y)):
            continue
        bj, best = _nearest_one(x, y, ox, oy, inv, voxel, index, means, max_dist)
        if bj >= 0:
            out_idx[i] = bj
            out_dist[i] = math.sqrt(best)


class PointMap:
    """The static point map: one running-mean point per voxel of a fixed metric grid.

    Parameters
    ----------
    bounds : tuple of float
        ``(xmin, xmax, ymin, ymax)`` in metres; points outside are ignored.
    voxel_size : float
        Voxel side in metres.
    """

    def __init__(self, bounds: tuple[float, float, float, float], voxel_size: float) -> None:
        xmin, xmax, ymin, ymax = (float(v) for v in bounds)
        if not (xmax > xmin and ymax > ymin and voxel_size > 0.0):
            raise ConfigError(
                f"PointMap bounds {bounds} / voxel {voxel_size}: need xmax > xmin, ymax > ymin, voxel > 0"
            )
        self.voxel_size = float(voxel_size)
        self.origin = (xmin, ymin)
        W = math.ceil((xmax - xmin) / voxel_size)
        H = math.ceil((ymax - ymin) / voxel_size)
        self._index = np.full((H, W), -1, dtype=np.int32)
        cap = 4096
        self._sums = np.zeros((cap, 2))
        self._counts = np.zeros(cap)
        self._cells = np.zeros((cap, 2), dtype=np.int64)
        self._means = np.zeros((cap, 2))
        self._born = np.zeros(cap, dtype=np.int64)
        self._n = 0  # voxel slots used (live or removed)
        self._live = 0  # live voxels

    def __len__(self) -> int:
        return self._live

    def insert(self, points: ArrayLike, stamp: int = 0) -> None:
        """Add ``(N, 2)`` world points (metres) to the voxels' running means.

        ``stamp`` (e.g. the scan number) is recorded as the birth of the voxels this creates.
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        self.reserve(p.shape[0])
        n = _insert(
            np.ascontiguousarray(p[:, 0]),
            np.ascontiguousarray(p[:, 1]),
            self.origin[0],
            self.origin[1],
            1.0 / self.voxel_size,
            self._index,
            self._sums,
            self._counts,
            self._cells,
            self._means,
            self._born,
            int(stamp),
            self._n,
        )
        self._live += n - self._n
        self._n = n

    def reserve(self, extra: int) -> None:
        """Make room for ``extra`` more voxels.

        Removed voxels leave unused slots behind; when they are a quarter of the capacity or more
        the live voxels are moved down over them, in order (so :meth:`points` keeps its order and
        the memory stays bounded by the live map on a run of any length). Otherwise the arrays
        double until ``extra`` fits.
        """
        cap = self._counts.shape[0]
        if self._n + extra <= cap:
            return
        if self._n - self._live >= cap // 4:
            self._compact()
        while self._n + extra > self._counts.shape[0]:
            self._grow()

    def _compact(self) -> None:
        n = self._n
        live = np.flatnonzero(self._counts[:n] > 0)
        k = live.size
        for name in ("_sums", "_counts", "_cells", "_means", "_born"):
            arr = getattr(self, name)
            arr[:k] = arr[live]
            arr[k:n] = 0
        self._index[self._cells[:k, 0], self._cells[:k, 1]] = np.arange(k, dtype=self._index.dtype)
        self._n = k
        self._live = k

    def _grow(self) -> None:
        cap = 2 * self._counts.shape[0]
        for name in ("_sums", "_counts", "_cells", "_means", "_born"):
            old = getattr(self, name)
            new = np.zeros((cap, *old.shape[1:]), dtype=old.dtype)
            new[: old.shape[0]] = old
            setattr(self, name, new)

    def _query_args(self, p: Array, max_dist: float) -> tuple:
        """The lookup kernels' arguments for the ``(N, 2)`` queries ``p`` (coordinates, grid, reach)."""
        return (
            np.ascontiguousarray(p[:, 0]),
            np.ascontiguousarray(p[:, 1]),
            self.origin[0],
            self.origin[1],
            1.0 / self.voxel_size,
            self.voxel_size,
            self._index,
            self._means,
            float(max_dist),
        )

    def nearest(self, points: ArrayLike, max_dist: float) -> tuple[NDArray[np.int64], Array]:
        """Nearest map point of each ``(N, 2)`` query within ``max_dist`` metres.

        Returns ``(index (N,), distance (N,))``; index -1 and distance inf where none is in reach.
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        idx = np.empty(p.shape[0], dtype=np.int64)
        dist = np.empty(p.shape[0])
        _nearest(*self._query_args(p, max_dist), idx, dist)
        return idx, dist

    def soft_nearest(self, points: ArrayLike, max_dist: float) -> tuple[Array, Array]:
        """Soft association targets of ``(N, 2)`` queries (:func:`_soft_nearest_one`) within ``max_dist``.

        Returns ``(targets (N, 2), distance (N,))``, ``distance`` that of the nearest map mean;
        NaN targets and distance inf where no map mean is in reach.
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        out = np.empty((p.shape[0], 2))
        dist = np.empty(p.shape[0])
        _soft_nearest(*self._query_args(p, max_dist), out, dist)
        return out, dist

    def means(self, index: NDArray[np.int64]) -> Array:
        """The mean points of voxels ``index``, ``(N, 2)``."""
        return self._means[index]

    def counts(self, index: NDArray[np.int64]) -> Array:
        """How many points voxels ``index`` have averaged, ``(N,)`` (0 for a removed voxel)."""
        return self._counts[index]

    def born(self, index: NDArray[np.int64]) -> NDArray[np.int64]:
        """The ``stamp`` at which voxels ``index`` were created, ``(N,)``."""
        return self._born[index]

    def _clear(self, gone: NDArray[np.int64]) -> int:
        """Empty the live voxels ``gone`` (distinct slot numbers); returns how many."""
        if gone.size:
            cells = self._cells[gone]
            self._index[cells[:, 0], cells[:, 1]] = -1
            self._counts[gone] = 0.0
            self._sums[gone] = 0.0
            self._live -= int(gone.size)
        return int(gone.size)

    def remove(self, index: NDArray[np.int64]) -> int:
        """Remove voxels by their ``index`` (as returned by :meth:`nearest`); returns how many."""
        gone = np.unique(np.asarray(index, dtype=np.int64))
        gone = gone[(gone >= 0) & (gone < self._n)]
        gone = gone[self._counts[gone] > 0]
        return self._clear(gone)

    def points(self) -> Array:
        """``(M, 2)`` the map's points (one per live voxel), metres."""
        live = self._counts[: self._n] > 0
        return self._means[: self._n][live].copy()

    def remove_where(self, drop: NDArray[np.bool_]) -> int:
        """Remove the voxels ``j`` with ``drop[j]`` (``drop`` in the order of :meth:`points`). Returns the count."""
        live = np.flatnonzero(self._counts[: self._n] > 0)
        gone = live[np.asarray(drop, dtype=bool)]
        return self._clear(gone)


@njit(cache=True, nogil=True)
def _surface_gaps(r, ca, sa, jump_abs, jump_rel, gaps):  # pragma: no cover - compiled
    """``gaps[i]``: the distance between the points of beams ``i`` and ``i + 1`` where both returned and
    their ranges differ by at most ``jump_abs + jump_rel * min`` (one surface, densified); -1 elsewhere.

    ``ca, sa`` are the cosines and sines of the beam angles. Computed once a scan: the capacity bound
    (:func:`mapping.estimation.compiled_step._densify_bound`) and the densified insertion read it.
    """
    B = r.shape[0]
    for i in range(B - 1):
        gaps[i] = -1.0
        if (
            math.isfinite(r[i])
            and math.isfinite(r[i + 1])
            and abs(r[i] - r[i + 1]) <= jump_abs + jump_rel * min(r[i], r[i + 1])
        ):
            gaps[i] = math.hypot(r[i + 1] * ca[i + 1] - r[i] * ca[i], r[i + 1] * sa[i + 1] - r[i] * sa[i])
    if B > 0:
        gaps[B - 1] = -1.0


@njit(cache=True, nogil=True)
def _densified_points(x, y, th, r, ca, sa, keep, spacing, jump_abs, jump_rel):  # pragma: no cover - compiled
    """World points of the kept returns plus points every ``spacing`` between surface neighbours.

    ``ca, sa`` are the cosines and sines of the beam angles (:func:`mapping.core.se2.cos_sin`).
    """
    gaps = np.empty(r.shape[0])
    _surface_gaps(r, ca, sa, jump_abs, jump_rel, gaps)
    return _densify(x, y, th, r, ca, sa, keep, gaps, spacing)


@njit(cache=True, nogil=True)
def _densify(x, y, th, r, ca, sa, keep, gaps, spacing):  # pragma: no cover - compiled
    """:func:`_densified_points` with the scan's :func:`_surface_gaps` given (``keep`` implies a return)."""
    B = r.shape[0]
    n_extra = 0
    for i in range(B - 1):
        if keep[i] and keep[i + 1] and gaps[i] >= 0.0:
            n_extra += max(int(gaps[i] / spacing), 0)
    out = np.empty((B + n_extra, 2))
    c = math.cos(th)
    s = math.sin(th)
    m = 0
    for i in range(B):
        if not keep[i]:
            continue
        px = r[i] * ca[i]
        py = r[i] * sa[i]
        out[m, 0] = x + c * px - s * py
        out[m, 1] = y + s * px + c * py
        m += 1
        if i + 1 < B and keep[i + 1] and gaps[i] >= 0.0:
            qx = r[i + 1] * ca[i + 1]
            qy = r[i + 1] * sa[i + 1]
            k = max(int(gaps[i] / spacing), 0)
            for t in range(1, k + 1):
                f = t / (k + 1.0)
                ux = px + f * (qx - px)
                uy = py + f * (qy - py)
                out[m, 0] = x + c * ux - s * uy
                out[m, 1] = y + s * ux + c * uy
                m += 1
    return out[:m]


def densified_scan_points(
    pose: ArrayLike, ranges: ArrayLike, angles: ArrayLike, mask: ArrayLike, config: ScanFilterConfig
) -> Array:
    """``(N, 2)`` world points of a scan's ``mask`` returns seen from ``pose``, densified as :meth:`mapping.estimation.scan_filter.ScanPoseFilter.insert`."""
    x = np.asarray(pose, dtype=np.float64)
    r = np.ascontiguousarray(ranges, dtype=np.float64)
    a = np.ascontiguousarray(angles, dtype=np.float64)
    keep = np.ascontiguousarray(np.asarray(mask, dtype=bool) & np.isfinite(r))
    c = config
    ca, sa = cos_sin(a)
    return _densified_points(
        x[0], x[1], x[2], r, ca, sa, keep, c.densify_spacing * c.voxel_size, c.densify_jump_abs, c.densify_jump_rel
    )


def scan_to_world(pose: ArrayLike, ranges: ArrayLike, angles: ArrayLike) -> Array:
    """``(N, 2)`` world points of a scan's returns seen from ``pose`` (metres)."""
    x = np.asarray(pose, dtype=np.float64)
    r = np.asarray(ranges, dtype=np.float64)
    h = x[2] + np.asarray(angles, dtype=np.float64)
    return np.column_stack([x[0] + r * np.cos(h), x[1] + r * np.sin(h)])


drop_stale_kernels(__name__)  # cached kernels compile in other modules' kernels: mapping.core.jit_cache
