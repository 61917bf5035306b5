"""Submaps for lidar SLAM, and the continuous scan-to-submap refinement.

A submap is a fixed number of consecutive scans placed with the front end's poses (Hess, Kohler,
Rapp and Andor, "Real-time loop closure in 2D LIDAR SLAM", ICRA 2016, Sec. IV). It is matched
through two smooth fields made of the same points, splatted bilinearly onto a grid and blurred by
a Gaussian of std ``sigma``:

- the search field (:func:`smooth_field`): each cell's occupancy saturated before the blur and
  the blurred grid clipped at one wall's worth, so that a lone far return counts as much as a
  dense near wall when the correlative search picks a basin;
- the refinement field (:func:`surface_field`): the blurred point density itself, compressed by
  the strictly increasing ``D / (D + D_half)``. An increasing function of the density keeps the
  density's ridge, which lies on a surface of uniform weight; the saturation and the clip of the
  search field move the ridge to a cell centre or flatten it, which biases each converged match
  by millimetres.

Every step (splatting, blur, saturation, the bicubic interpolation of :func:`refine_pose`) is a
continuous function of the points and of the query, so a last-bit change of a range moves the
fields, and the converged match, by a last bit; a field made of hard cell occupancy or distance
cut-offs would flip whole cells instead.

No input/output happens here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit
from numpy.typing import NDArray

from mapping.core.jit_cache import drop_stale_kernels
from mapping.estimation.correlative import (
    FieldPyramid,
    FreeSpace,
    LikelihoodField,
    _block_max,
    cast_free_space,
    field_pyramid,
    raise_pyramid,
)

FIELD_CEILING = 1.0  # the field is linear in the blurred occupancy up to one wall's worth, then flat

__all__ = [
    "SmoothField",
    "Submap",
    "SurfaceField",
    "field_values",
    "refine_pose",
    "smooth_field",
    "surface_field",
    "surface_points",
]


@dataclass
class SmoothField:
    """A smooth matching field ``M`` on a grid (row = y, column = x; cell centres at ``origin + (i + 0.5) res``)."""

    M: NDArray[np.float64]  # (H, W) in [0, 1)
    origin: tuple[float, float]  # m, world position of the corner of cell (0, 0)
    resolution: float  # m per cell

    def likelihood_field(self, coarse_factor: int) -> LikelihoodField:
        """The same field for the correlative search (:func:`mapping.estimation.correlative.correlative_match`)."""
        L = self.M.astype(np.float32)
        return LikelihoodField(L, _block_max(L, int(coarse_factor)), self.origin, self.resolution, int(coarse_factor))


def smooth_field(
    points: NDArray[np.float64],
    resolution: float,
    sigma: float,
    margin: float,
    weights: NDArray[np.float64] | None = None,
    buffers: BufferPool | None = None,
) -> SmoothField:
    """The smooth field ``M = min(D, FIELD_CEILING) / FIELD_CEILING`` of the points ``m_j`` ``(N, 2)`` with splat ``weights``, sampled.

    Each cell's occupancy is ``o = 1 - exp(-n)`` of the points splatted bilinearly on it (``n``,
    weighted); ``D`` is ``o`` blurred by a Gaussian of std ``sigma`` and scaled so that a wall (a
    line of full cells) peaks at 1 (Thrun, Burgard and Fox, *Probabilistic Robotics*, 2005,
    Sec. 6.4, the likelihood field, here as a blur instead of the distance to the nearest point so
    that it is continuous in the points). The grid covers the points' extent plus ``margin`` metres.

    ``buffers`` (optional): a :class:`BufferPool` whose free arrays the grids are written into
    instead of new ones (:func:`_take`); the values are the same either way.
    """
    res = float(resolution)
    grid = _splatted(points, res, margin, weights, buffers)
    if grid is None:
        return SmoothField(np.zeros((1, 1)), (0.0, 0.0), res)
    n, origin = grid
    _occupancy(n)  # per cell, in place: 1 - exp(-n), about 0.63 for one point, towards 1 for many
    D = _blurred(n, res, sigma, _take(buffers, "M", n.shape, np.float64, zero=False))  # a wall peaks at 1
    _give(buffers, "n", n)  # the splat grid is not part of the field: kept for the next one
    # saturated at one wall's worth: a lone far return counts as much as a dense near wall (which picks
    # the right basin among sparse returns); the refinement uses surface_field, whose ridge is not moved
    _saturate(D, FIELD_CEILING)
    return SmoothField(D, origin, res)


@njit(cache=True)
def _occupancy(n):  # pragma: no cover - compiled
    # n <- 1 - exp(-n) per cell (an empty cell stays 0: exp(-0) = 1)
    H, W = n.shape
    for j in range(H):
        for i in range(W):
            if n[j, i] != 0.0:
                n[j, i] = 1.0 - math.exp(-n[j, i])


@njit(cache=True)
def _saturate(D, ceiling):  # pragma: no cover - compiled
    # D <- min(D, ceiling) / ceiling per cell
    H, W = D.shape
    for j in range(H):
        for i in range(W):
            D[j, i] = min(D[j, i], ceiling) / ceiling


def _grid_points(
    points: NDArray[np.float64], resolution: float, margin: float, weights: NDArray[np.float64] | None
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], float, float, int, int] | None:
    """The finite points as ``x, y`` columns with their weights, and the grid over their extent plus
    ``margin``: its origin ``ox, oy`` (a whole number of cells) and size ``W, H``; None without points."""
    res = float(resolution)
    pts = np.asarray(points, dtype=np.float64)
    w = np.ones(pts.shape[0]) if weights is None else np.ascontiguousarray(weights, dtype=np.float64)
    px, py = np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1])
    finite, x0, y0, x1, y1 = _extent(px, py)
    if not finite:
        ok = np.isfinite(px) & np.isfinite(py)
        px, py, w = px[ok], py[ok], w[ok]
        finite, x0, y0, x1, y1 = _extent(px, py)
    if px.shape[0] == 0:
        return None
    io, jo, W, H = _grid_of(x0, y0, x1, y1, res, margin)
    return px, py, w, io, jo, W, H


def _grid_of(x0: float, y0: float, x1: float, y1: float, res: float, margin: float) -> tuple[int, int, int, int]:
    """The grid over the extent ``[x0, x1] x [y0, y1]`` plus ``margin``: its origin ``(io res, jo res)`` (whole
    cells of the lattice every grid shares) and size ``W, H``."""
    io = math.floor((x0 - margin) / res)
    jo = math.floor((y0 - margin) / res)
    W = math.ceil((x1 + margin - io * res) / res) + 1
    H = math.ceil((y1 + margin - jo * res) / res) + 1
    return int(io), int(jo), int(W), int(H)


@njit(cache=True)
def _extent(px, py):  # pragma: no cover - compiled
    # (every point finite, min x, min y, max x, max y) over the finite points
    finite = True
    x0, y0, x1, y1 = np.inf, np.inf, -np.inf, -np.inf
    for p in range(px.shape[0]):
        x, y = px[p], py[p]
        if not (math.isfinite(x) and math.isfinite(y)):
            finite = False
            continue
        x0, x1 = min(x0, x), max(x1, x)
        y0, y1 = min(y0, y), max(y1, y)
    return finite, x0, y0, x1, y1


class BufferPool:
    """Free arrays to build fields into, shared by the submaps of one run.

    A field is rebuilt after every insertion, and every new submap builds fields of about the
    size of the last one's; writing into arrays whose pages are already mapped saves the page
    faults of fresh allocations of tens of megabytes (about a fifth of the CPU time on acapulco).
    An array is taken by the first ``prod(shape)`` elements of a free array at least that large
    (a view, reshaped), so arrays of a different shape serve too, and a new one is made with room
    to spare; every element a build reads is
    written first (or zeroed by :func:`_take`), so the fields are the same as in new arrays. At
    most ``per_key`` free arrays are kept per key, so the pool holds a bounded amount whatever the
    run's length.
    """

    def __init__(self, per_key: int = 2, headroom: float = 1.25) -> None:
        self.per_key = int(per_key)
        self.headroom = float(headroom)  # a new array holds this many times what is asked (the next grid may be larger)
        self._free: dict[str, list[NDArray]] = {}

    def take(self, key: str, shape: tuple[int, ...], dtype: type, zero: bool = False) -> NDArray:
        """An array of ``shape`` (zeroed when ``zero``): the first ``prod(shape)`` elements of the smallest free array
        that holds them, or of a new one with ``headroom`` (its pages past what is written are never touched)."""
        a, blank = self.take_blank(key, shape, dtype)
        if zero and not blank:
            a.fill(0)
        return a

    def take_blank(self, key: str, shape: tuple[int, ...], dtype: type) -> tuple[NDArray, bool]:
        """As :meth:`take`, and whether the array is a new one, all zeros (the system's zeroed pages, mapped only
        when first written: the cells a caller never writes cost no memory)."""
        need = math.prod(shape)
        free = self._free.get(key, [])
        fits = [i for i, a in enumerate(free) if a.dtype == dtype and a.size >= need]
        if fits:
            a, blank = free.pop(min(fits, key=lambda i: free[i].size)), False
        else:
            a, blank = np.zeros(int(need * self.headroom) + 1, dtype=dtype), True
        return a.reshape(-1)[:need].reshape(shape), blank

    def give(self, key: str, array: NDArray | None, keep: int | None = None) -> None:
        """Return an array no field uses any more (the memory it views is kept for the next :meth:`take`);
        at most ``keep`` (default ``per_key``) free arrays stay under ``key``, the largest."""
        if array is None:
            return
        owner = array if array.base is None else array.base
        if not (isinstance(owner, np.ndarray) and owner.flags.c_contiguous):
            return
        free = self._free.setdefault(key, [])
        if any(a is owner for a in free):
            return
        free.append(owner)
        while len(free) > (self.per_key if keep is None else max(int(keep), 0)):
            del free[min(range(len(free)), key=lambda i: free[i].size)]

    def clear(self) -> None:
        """Let go of every free array."""
        self._free.clear()

    def nbytes(self) -> int:
        """Bytes held by the free arrays."""
        return sum(a.nbytes for free in self._free.values() for a in free)


def _take(buffers: BufferPool | None, key: str, shape: tuple[int, ...], dtype: type, zero: bool = True) -> NDArray:
    """An array of ``shape`` from the pool ``buffers`` (a new one without a pool), zeroed when ``zero``."""
    if buffers is None:
        return np.zeros(shape, dtype=dtype) if zero else np.empty(shape, dtype=dtype)
    return buffers.take(key, tuple(shape), dtype, zero)


def _give(buffers: BufferPool | None, key: str, array: NDArray) -> None:
    # an array no field uses any more, back to the pool
    if buffers is not None:
        buffers.give(key, array)


def _splatted(
    points: NDArray[np.float64],
    resolution: float,
    margin: float,
    weights: NDArray[np.float64] | None,
    buffers: BufferPool | None = None,
) -> tuple[NDArray[np.float64], tuple[float, float]] | None:
    """The points' weights splatted bilinearly on a grid covering their extent plus ``margin``, and its origin."""
    res = float(resolution)
    grid = _grid_points(points, res, margin, weights)
    if grid is None:
        return None
    px, py, w, io, jo, W, H = grid
    n = _take(buffers, "n", (H, W), np.float64)
    _splat(px, py, w, io, jo, res, n)
    return n, (io * res, jo * res)


def _blurred(
    grid: NDArray[np.float64], resolution: float, sigma: float, out: NDArray[np.float64] | None = None
) -> NDArray[np.float64]:
    """``grid`` convolved with a Gaussian of std ``sigma`` (m) and multiplied by its width ``sqrt(2 pi) sigma / res``
    (into ``out`` when given, of ``grid``'s shape).

    The factor makes a straight line of cells holding ``lambda`` each peak at ``lambda`` across it.
    """
    s, k, scale = _blur_kernel(resolution, sigma)
    out = cv2.GaussianBlur(grid, (k, k), s, dst=out, borderType=cv2.BORDER_CONSTANT)
    out *= scale
    return out


def _blur_kernel(resolution: float, sigma: float) -> tuple[float, int, float]:
    """The blur of :func:`_blurred`: its std in cells, its kernel's side (to 4 std) and its width factor."""
    s = sigma / resolution
    return s, 2 * math.ceil(4.0 * s) + 1, math.sqrt(2.0 * math.pi) * s


SURFACE_SUPPORT = 9.0  # squared Mahalanobis radius (3 std) where a cell's Gaussian is tapered to zero


@dataclass
class SurfaceField:
    """The refinement field: per cell (row = y, column = x) the Gaussian of the points binned softly on it.

    ``K[j, i]`` is the cell's peak factor (0 for an empty cell) and ``G[j, i] = (mx, my, A11, A12, A22)``
    the weighted mean of its points (world, m) and the inverse of their covariance plus ``sigma^2 I``
    (1/m^2). ``reach`` is how many cells around a query can hold a Gaussian whose support covers it.
    """

    K: NDArray[np.float64]  # (H, W)
    G: NDArray[np.float64]  # (H, W, 5)
    origin: tuple[float, float]  # m, world position of the corner of cell (0, 0)
    resolution: float  # m per cell
    half_weight: float  # weight per metre of surface at which the field is one half
    reach: int  # cells


def surface_field(
    points: NDArray[np.float64],
    resolution: float,
    sigma: float,
    margin: float,
    half_weight: float,
    weights: NDArray[np.float64] | None = None,
    buffers: BufferPool | None = None,
) -> SurfaceField:
    """The refinement field ``M = D / (D + half_weight)`` of the points ``m_j`` ``(N, 2)`` with weights ``w_j``.

    Each point is binned bilinearly on the grid's cells (as the splat of :func:`smooth_field`), and
    each cell keeps the weighted mean ``mu_c`` and covariance ``Sigma_c`` of what it received: the
    cell's Gaussian ``N(x; mu_c, Sigma_c + sigma^2 I)`` (the normal distributions transform of
    Biber and Strasser, IROS 2003, with the points' own blur ``sigma`` added), weighted by the
    cell's total weight and tapered to zero at :data:`SURFACE_SUPPORT`. ``D`` is their sum, scaled
    so that a straight surface carrying ``lambda`` weight per metre peaks at 0.82 ``lambda`` (the taper
    takes the rest; weight per metre of surface). A cell's mean and covariance are those of the points, not of
    the grid: on a straight surface every cell's Gaussian is centred on it and flat across it, so
    the ridge of ``D`` lies on the surface wherever it crosses the cells (a field sampled at cell
    centres and interpolated moves it towards them, by up to 8 mm with 5 cm cells and sigma 4 cm). ``M`` is strictly
    increasing in ``D``, so the ridge stays, and it is never flat: a surface seen by many scans
    saturates towards 1 smoothly (the likelihood field of Thrun, Burgard and Fox, *Probabilistic
    Robotics*, 2005, Sec. 6.4, with a density instead of a distance). The binning weights, means
    and covariances are continuous in the points, so the field is too.
    """
    res = float(resolution)
    grid = _grid_points(points, res, margin, weights)
    if grid is None:
        return SurfaceField(np.zeros((1, 1)), np.zeros((1, 1, 5)), (0.0, 0.0), res, float(half_weight), 0)
    px, py, w, io, jo, W, H = grid
    K = _take(buffers, "K", (H, W), np.float64)  # apart from G: the empty test reads K alone
    G = _take(buffers, "G", (H, W, 5), np.float64, zero=False)  # a cell's moments are zeroed at its first point
    _bin_moments(px, py, w, io, jo, res, K, G)
    widest = _cell_gaussians(K, G, io, jo, res, float(sigma))
    # a cell's mean lies within a cell of its centre, its support within sqrt(Q * widest variance) of its mean
    reach = math.ceil((res + math.sqrt(SURFACE_SUPPORT * widest)) / res) + 1
    return SurfaceField(K, G, (io * res, jo * res), res, float(half_weight), reach)


@njit(cache=True)
def _bilinear_corner(x, y, io, jo, res):  # pragma: no cover - compiled
    """The lower-left of the four cells whose centres surround ``(x, y)`` on the grid whose cell (0, 0) is the
    lattice's ``(io, jo)``, and the point's fractions ``ax, ay`` past their centres (bilinear weights ``1 - ax, ax``
    along x and ``1 - ay, ay`` along y).

    The fractions are taken on the lattice every grid shares (cell centres at ``(g + 0.5) res``), not from the
    grid's corner, so a point's terms are the same floats on every grid that holds it: a grid can grow on any
    side by copying its cells."""
    gx = x / res - 0.5
    gy = y / res - 0.5
    gi = math.floor(gx)
    gj = math.floor(gy)
    return gi - io, gj - jo, gx - gi, gy - gj


@njit(cache=True, inline="always")
def _add_moments(K, G, j, i, b, dx, dy):  # pragma: no cover - compiled
    """Add weight ``b`` at offset ``(dx, dy)`` from cell ``(i, j)``'s centre to the cell's weight ``K`` and its first
    and second moments ``G``. ``G`` is not zeroed beforehand (only ``K`` is): a cell's moments start at its first
    point with weight (while ``K`` is 0, every earlier term was 0 too, so this is the same sum)."""
    if K[j, i] == 0.0:
        for c in range(5):
            G[j, i, c] = 0.0
    K[j, i] += b
    G[j, i, 0] += b * dx
    G[j, i, 1] += b * dy
    G[j, i, 2] += b * dx * dx
    G[j, i, 3] += b * dx * dy
    G[j, i, 4] += b * dy * dy


@njit(cache=True)
def _bin_moments(px, py, w, io, jo, res, K, G):  # pragma: no cover - compiled
    """Accumulate per cell the bilinear weight (``K``, zeroed) and its first and second moments about the cell's
    centre (``G``, whose cells are zeroed here: only the cells a point reaches are ever read)."""
    H, W = K.shape[0], K.shape[1]
    for p in range(px.shape[0]):
        i0, j0, ax, ay = _bilinear_corner(px[p], py[p], io, jo, res)
        for dj in range(2):
            for di in range(2):
                i = i0 + di
                j = j0 + dj
                if 0 <= i < W and 0 <= j < H:
                    b = w[p] * (ax if di else 1.0 - ax) * (ay if dj else 1.0 - ay)
                    _add_moments(K, G, j, i, b, px[p] - ((i + io) + 0.5) * res, py[p] - ((j + jo) + 0.5) * res)


@njit(cache=True)
def _cell_gaussians(K, G, io, jo, res, sigma):  # pragma: no cover - compiled
    """Turn the moments into ``(k, mx, my, A11, A12, A22)`` in place; returns the largest variance of a cell's Gaussian."""
    H, W = K.shape[0], K.shape[1]
    s2 = sigma * sigma
    widest = s2
    line = math.sqrt(2.0 * math.pi) * sigma  # a line's peak, times this, is its weight per metre
    for j in range(H):
        for i in range(W):
            # in place: _cell_gaussian reads the cell's moments before it writes the cell
            widest = max(widest, _cell_gaussian(K, G, K, G, j, i, io, jo, res, s2, line))
    return widest


@njit(cache=True)
def _surface_eval(K, G, ox, oy, res, reach, half, x, y, out):  # pragma: no cover - compiled
    """``M = D / (D + half)`` and its gradient (per metre) at world points; 0 where no cell reaches.

    With six columns in ``out``, also the Hessian ``(M_xx, M_xy, M_yy)`` (per m^2): each cell's term
    ``phi(q) = k exp(-q / 2) (1 - q / Q)^2`` of ``q = d^T A d`` has gradient ``2 phi'(q) A d`` and Hessian
    ``4 phi''(q) (A d)(A d)^T + 2 phi'(q) A``, and ``M = D / (D + half)`` adds ``f'(D) grad D grad D^T``.
    """
    H, W = K.shape
    Q = SURFACE_SUPPORT
    second = out.shape[1] >= 6
    for p in range(x.shape[0]):
        ic = math.floor((x[p] - ox) / res)
        jc = math.floor((y[p] - oy) / res)
        D = 0.0
        gx = 0.0
        gy = 0.0
        hxx = 0.0
        hxy = 0.0
        hyy = 0.0
        for j in range(max(jc - reach, 0), min(jc + reach + 1, H)):
            for i in range(max(ic - reach, 0), min(ic + reach + 1, W)):
                k = K[j, i]
                if k == 0.0:
                    continue
                dx = x[p] - G[j, i, 0]
                dy = y[p] - G[j, i, 1]
                ax = G[j, i, 2] * dx + G[j, i, 3] * dy  # A d
                ay = G[j, i, 3] * dx + G[j, i, 4] * dy
                q = dx * ax + dy * ay
                if q >= Q:
                    continue
                t = 1.0 - q / Q
                e = k * math.exp(-0.5 * q)
                D += e * t * t
                dq = -e * (0.5 * t * t + 2.0 * t / Q)  # d(value)/dq
                gx += 2.0 * dq * ax
                gy += 2.0 * dq * ay
                if second:
                    d2q = e * (0.25 * t * t + 2.0 * t / Q + 2.0 / (Q * Q))  # d2(value)/dq2
                    hxx += 4.0 * d2q * ax * ax + 2.0 * dq * G[j, i, 2]
                    hxy += 4.0 * d2q * ax * ay + 2.0 * dq * G[j, i, 3]
                    hyy += 4.0 * d2q * ay * ay + 2.0 * dq * G[j, i, 4]
        f = half / ((D + half) * (D + half))  # dM/dD
        out[p, 0] = D / (D + half)
        out[p, 1] = f * gx
        out[p, 2] = f * gy
        if second:
            f2 = -2.0 * f / (D + half)  # d2M/dD2
            out[p, 3] = f * hxx + f2 * gx * gx
            out[p, 4] = f * hxy + f2 * gx * gy
            out[p, 5] = f * hyy + f2 * gy * gy


@njit(cache=True)
def _residuals(v, px, py, sw, c, s, r, J):  # pragma: no cover - compiled
    """Residuals ``sw (1 - M)`` and their Jacobian in ``(x, y, theta)`` from the field's values ``v``; the weighted mean of M."""
    score = 0.0
    for p in range(px.shape[0]):
        r[p] = (1.0 - v[p, 0]) * sw[p]
        dtx = -s * px[p] - c * py[p]
        dty = c * px[p] - s * py[p]
        J[p, 0] = -v[p, 1] * sw[p]
        J[p, 1] = -v[p, 2] * sw[p]
        J[p, 2] = -(v[p, 1] * dtx + v[p, 2] * dty) * sw[p]
        score += sw[p] * sw[p] * v[p, 0]
    return score


@njit(cache=True)
def _splat(px, py, w, io, jo, res, D):  # pragma: no cover - compiled
    H, W = D.shape
    for p in range(px.shape[0]):
        i0, j0, ax, ay = _bilinear_corner(px[p], py[p], io, jo, res)
        for dj in range(2):
            for di in range(2):
                i = i0 + di
                j = j0 + dj
                if 0 <= i < W and 0 <= j < H:
                    D[j, i] += w[p] * (ax if di else 1.0 - ax) * (ay if dj else 1.0 - ay)


def surface_points(
    ranges: NDArray[np.float64],
    angles: NDArray[np.float64],
    keep: NDArray[np.bool_],
    spacing: float,
    jump_abs: float,
    jump_rel: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A scan's kept returns (robot frame) and points along the surfaces between beam neighbours, with weights.

    Two neighbouring returns are one surface when their ranges differ by less than
    ``jump = jump_abs + jump_rel * min(r_i, r_i+1)``; the points between them are weighted so that
    a segment carries ``gap / spacing`` in total whatever the number of points, and the weight
    fades linearly to 0 as the range difference goes from ``0.8 jump`` to ``jump``. Both keep the
    field continuous in the ranges (a hard count or a hard surface test would add or drop points
    at a threshold). Each return has weight 1.
    """
    r = np.ascontiguousarray(ranges, dtype=np.float64)
    a = np.ascontiguousarray(angles, dtype=np.float64)
    k = np.ascontiguousarray(np.asarray(keep, dtype=np.bool_) & np.isfinite(r))
    return _surface_points(r, a, k, float(spacing), float(jump_abs), float(jump_rel))


@njit(cache=True)
def _surface_points(r, a, keep, spacing, jump_abs, jump_rel):  # pragma: no cover - compiled
    B = r.shape[0]
    cap = 0
    for i in range(B):
        if keep[i]:
            cap += 1
            if i + 1 < B and keep[i + 1]:
                gap = math.hypot(
                    r[i + 1] * math.cos(a[i + 1]) - r[i] * math.cos(a[i]),
                    r[i + 1] * math.sin(a[i + 1]) - r[i] * math.sin(a[i]),
                )
                cap += int(gap / spacing) + 1
    out = np.empty((cap, 2))
    w = np.empty(cap)
    m = 0
    for i in range(B):
        if not keep[i]:
            continue
        px = r[i] * math.cos(a[i])
        py = r[i] * math.sin(a[i])
        out[m, 0] = px
        out[m, 1] = py
        w[m] = 1.0
        m += 1
        if i + 1 >= B or not keep[i + 1]:
            continue
        jump = jump_abs + jump_rel * min(r[i], r[i + 1])
        fade = min(max((jump - abs(r[i] - r[i + 1])) / (0.2 * jump), 0.0), 1.0)
        if fade <= 0.0:
            continue
        qx = r[i + 1] * math.cos(a[i + 1])
        qy = r[i + 1] * math.sin(a[i + 1])
        gap = math.hypot(qx - px, qy - py)
        n = int(gap / spacing)
        if n < 1:
            continue
        # n points between the two returns carry (gap / spacing - 1) in all: with the returns, gap / spacing
        wt = fade * (gap / spacing - 1.0) / n
        for t in range(1, n + 1):
            f = t / (n + 1.0)
            out[m, 0] = px + f * (qx - px)
            out[m, 1] = py + f * (qy - py)
            w[m] = wt
            m += 1
    return out[:m], w[:m]


@njit(cache=True)
def _cubic_weights(t, w, dw):  # pragma: no cover - compiled
    # Keys' cubic convolution (a = -0.5, Catmull-Rom): C1, exact on quadratics
    t2 = t * t
    t3 = t2 * t
    w[0] = -0.5 * t3 + t2 - 0.5 * t
    w[1] = 1.5 * t3 - 2.5 * t2 + 1.0
    w[2] = -1.5 * t3 + 2.0 * t2 + 0.5 * t
    w[3] = 0.5 * t3 - 0.5 * t2
    dw[0] = -1.5 * t2 + 2.0 * t - 0.5
    dw[1] = 4.5 * t2 - 5.0 * t
    dw[2] = -4.5 * t2 + 4.0 * t + 0.5
    dw[3] = 1.5 * t2 - t


@njit(cache=True)
def _interp(M, ox, oy, res, x, y, out):  # pragma: no cover - compiled
    """Bicubic value and gradient (per metre) of the field at world points; 0 outside.

    With six columns in ``out``, also the Hessian ``(M_xx, M_xy, M_yy)`` (per m^2) of the
    interpolant, from the weights' second derivatives (piecewise linear: the interpolant is C1).
    """
    H, W = M.shape
    second = out.shape[1] >= 6
    wx = np.empty(4)
    wy = np.empty(4)
    dwx = np.empty(4)
    dwy = np.empty(4)
    ddx = np.empty(4)
    ddy = np.empty(4)
    for p in range(x.shape[0]):
        fx = (x[p] - ox) / res - 0.5
        fy = (y[p] - oy) / res - 0.5
        i0 = math.floor(fx)
        j0 = math.floor(fy)
        _cubic_weights(fx - i0, wx, dwx)
        _cubic_weights(fy - j0, wy, dwy)
        _cubic_second(fx - i0, ddx)
        _cubic_second(fy - j0, ddy)
        v = 0.0
        gx = 0.0
        gy = 0.0
        hxx = 0.0
        hxy = 0.0
        hyy = 0.0
        for b in range(4):
            j = j0 - 1 + b
            if j < 0 or j >= H:
                continue
            for a in range(4):
                i = i0 - 1 + a
                if i < 0 or i >= W:
                    continue
                m = M[j, i]
                v += wx[a] * wy[b] * m
                gx += dwx[a] * wy[b] * m
                gy += wx[a] * dwy[b] * m
                if second:
                    hxx += ddx[a] * wy[b] * m
                    hxy += dwx[a] * dwy[b] * m
                    hyy += wx[a] * ddy[b] * m
        out[p, 0] = v
        out[p, 1] = gx / res
        out[p, 2] = gy / res
        if second:
            out[p, 3] = hxx / (res * res)
            out[p, 4] = hxy / (res * res)
            out[p, 5] = hyy / (res * res)


@njit(cache=True)
def _cubic_second(t, ddw):  # pragma: no cover - compiled
    # the second derivatives of _cubic_weights' weights in t
    ddw[0] = -3.0 * t + 2.0
    ddw[1] = 9.0 * t - 5.0
    ddw[2] = -9.0 * t + 4.0
    ddw[3] = 3.0 * t - 1.0


def field_values(
    field: SmoothField | SurfaceField, xy: NDArray[np.float64], second: bool = False
) -> NDArray[np.float64]:
    """``(N, 3)``: the value of the field and its gradient (per metre) at world points ``(N, 2)`` (bicubic on a grid).

    With ``second``, ``(N, 6)``: also the Hessian ``(M_xx, M_xy, M_yy)``, per m^2.
    """
    x, y = xy[:, 0].copy(), xy[:, 1].copy()
    out = np.empty((xy.shape[0], 6 if second else 3))
    if isinstance(field, SurfaceField):
        f = field
        _surface_eval(f.K, f.G, f.origin[0], f.origin[1], f.resolution, f.reach, f.half_weight, x, y, out)
    else:
        _interp(field.M, field.origin[0], field.origin[1], field.resolution, x, y, out)
    return out


def refine_pose(
    field: SmoothField | SurfaceField,
    pose: NDArray[np.float64],
    points_xy: NDArray[np.float64],
    prior_pose: NDArray[np.float64] | None = None,
    translation_weight: float = 0.0,
    rotation_weight: float = 0.0,
    max_iterations: int = 100,
    tolerance: float = 1e-7,
    weights: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], float, NDArray[np.float64]]:
    """The pose near ``pose`` that minimises ``sum_i w_i (1 - M(T p_i))^2 / sum w`` plus a prior, by Levenberg-Marquardt.

    The objective is Cartographer's scan-to-submap cost (Hess et al. 2016, Sec. IV-B, eq. (CS)):
    the squared misfit of each point on the bicubic-interpolated field, plus
    ``translation_weight^2 |t - t_0|^2 + rotation_weight^2 (theta - theta_0)^2`` towards ``prior_pose``
    (the motion prediction). The iteration runs until the step is below ``tolerance`` (m and
    rad), so the result is the converged local minimum, a continuous function of the inputs,
    not of an iteration count. Each step is a damped Newton step on the whole Hessian of the
    cost (:func:`_levenberg_marquardt`), which converges quadratically (a median of 6
    iterations on Intel's front-end matches). The loop runs compiled, in one call.

    Returns
    -------
    (pose, score, H)
        The refined pose, the (weighted) mean field value of the points there (in [0, 1)), and
        the Gauss-Newton information matrix ``J^T J`` of the misfit term (a weighted mean over
        the points, 3 x 3).
    """
    x = np.array(pose, dtype=np.float64)
    pts = np.asarray(points_xy, dtype=np.float64)
    n = pts.shape[0]
    if n < 3:
        return x, 0.0, np.zeros((3, 3))
    prior = x.copy() if prior_pose is None else np.asarray(prior_pose, dtype=np.float64)
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    sw = np.sqrt(w / w.sum())  # residuals of a weighted mean
    px, py = np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1])
    H = np.empty((3, 3))
    if isinstance(field, SurfaceField):
        f = field
        M, K, G, reach, half, surface = _NO_GRID, f.K, f.G, f.reach, f.half_weight, True
    else:
        M, K, G, reach, half, surface = field.M, _NO_GRID, _NO_MOMENTS, 0, 0.0, False
    score = _levenberg_marquardt(
        surface,
        M,
        K,
        G,
        field.origin[0],
        field.origin[1],
        field.resolution,
        reach,
        half,
        px,
        py,
        sw,
        x,
        prior.astype(np.float64),
        float(translation_weight),
        float(rotation_weight),
        int(max_iterations),
        float(tolerance),
        H,
    )
    return x, float(score), H


_NO_GRID = np.zeros((1, 1))  # the unused field's arrays in _levenberg_marquardt
_NO_MOMENTS = np.zeros((1, 1, 5))


@njit(cache=True)
def _field_misfit(
    surface, M, K, G, ox, oy, res, reach, half, px, py, sw, x, wx, wy, v, r, J
):  # pragma: no cover - compiled
    """Residuals ``sw (1 - M(T p))`` and their Jacobian in ``(x, y, theta)`` at pose ``x`` on either field, into
    ``r`` and ``J`` (``wx, wy, v``: work buffers); returns the weighted mean of M."""
    c = math.cos(x[2])
    s = math.sin(x[2])
    for p in range(px.shape[0]):
        wx[p] = x[0] + c * px[p] - s * py[p]
        wy[p] = x[1] + s * px[p] + c * py[p]
    if surface:
        _surface_eval(K, G, ox, oy, res, reach, half, wx, wy, v)
    else:
        _interp(M, ox, oy, res, wx, wy, v)
    return _residuals(v, px, py, sw, c, s, r, J)


@njit(cache=True)
def _curvature(v, px, py, sw, r, c, s, S):  # pragma: no cover - compiled
    """``S = sum_p r_p Hess(r_p)``, the second-order part of the misfit's Hessian in ``(x, y, theta)``.

    ``r_p = sw_p (1 - M(T p))``, so ``Hess(r_p) = -sw_p (J_T^T Hess(M) J_T + (grad M . d2(T p)/d theta2) e_theta e_theta^T)``
    with ``J_T`` the point's Jacobian in the pose and ``d2(T p)/d theta2 = -R p`` (Nocedal and Wright,
    *Numerical Optimization*, 2006, eq. 10.5: the Hessian of a least-squares sum is ``J^T J + sum r_p Hess(r_p)``).
    """
    for a in range(3):
        for b in range(3):
            S[a, b] = 0.0
    for p in range(px.shape[0]):
        dtx = -s * px[p] - c * py[p]
        dty = c * px[p] - s * py[p]
        mxx, mxy, myy = v[p, 3], v[p, 4], v[p, 5]
        u = -sw[p] * r[p]
        S[0, 0] += u * mxx
        S[0, 1] += u * mxy
        S[1, 1] += u * myy
        S[0, 2] += u * (mxx * dtx + mxy * dty)
        S[1, 2] += u * (mxy * dtx + myy * dty)
        S[2, 2] += u * (dtx * dtx * mxx + 2.0 * dtx * dty * mxy + dty * dty * myy - v[p, 1] * dty + v[p, 2] * dtx)
    S[1, 0] = S[0, 1]
    S[2, 0] = S[0, 2]
    S[2, 1] = S[1, 2]


@njit(cache=True)
def _prior_residual(x, prior, wt, wr, rp):  # pragma: no cover - compiled
    # the prior's residuals (wt (t - t0), wr wrap(theta - theta0)) into rp
    dth = math.atan2(math.sin(x[2] - prior[2]), math.cos(x[2] - prior[2]))
    rp[0] = wt * (x[0] - prior[0])
    rp[1] = wt * (x[1] - prior[1])
    rp[2] = wr * dth


@njit(cache=True)
def _gram(J, out):  # pragma: no cover - compiled
    # out = J^T J (3 x 3), summed over the rows in order
    for a in range(3):
        for b in range(a, 3):
            t = 0.0
            for p in range(J.shape[0]):
                t += J[p, a] * J[p, b]
            out[a, b] = t
            out[b, a] = t


@njit(cache=True)
def _solve3(A, b, out):  # pragma: no cover - compiled
    # out = A^-1 b for a 3 x 3 A: Gaussian elimination with partial pivoting (A and b are overwritten)
    for c in range(3):
        q = c
        for rr in range(c + 1, 3):
            if abs(A[rr, c]) > abs(A[q, c]):
                q = rr
        if q != c:
            for cc in range(3):
                A[c, cc], A[q, cc] = A[q, cc], A[c, cc]
            b[c], b[q] = b[q], b[c]
        for rr in range(c + 1, 3):
            f = A[rr, c] / A[c, c]
            for cc in range(c, 3):
                A[rr, cc] -= f * A[c, cc]
            b[rr] -= f * b[c]
    for c in range(2, -1, -1):
        t = b[c]
        for cc in range(c + 1, 3):
            t -= A[c, cc] * out[cc]
        out[c] = t / A[c, c]


@njit(cache=True)
def _levenberg_marquardt(
    surface, M, K, G, ox, oy, res, reach, half, px, py, sw, x, prior, wt, wr, max_iterations, tolerance, H_out
):  # pragma: no cover - compiled
    """The iteration of :func:`refine_pose` in place on ``x``; ``J^T J`` of the misfit at the result into ``H_out``;
    returns the weighted mean field value there.

    Each step is Newton's, damped: the system is the whole Hessian ``J^T J + S``
    (:func:`_curvature`) plus ``lam (diag(J^T J) + 1e-12)``. Gauss-Newton's ``J^T J``
    alone misses the field's curvature across a surface, which is several times larger where the
    residuals ``1 - M`` are far from zero, so its steps overshoot and the damping alternates
    between two values, each accepted step a tenth of the one needed: about 90 iterations per
    match, and the step test then stops it short of the minimum. With the curvature the
    iteration converges quadratically to the same stationary point of the same cost.
    """
    n = px.shape[0]
    wx = np.empty(n)
    wy = np.empty(n)
    v = np.empty((n, 6))
    v2 = np.empty_like(v)
    # (r, J, v): the misfit, its Jacobian and the field's values at the accepted pose; (r2, J2, v2): at the
    # trial pose, swapped in when the step is accepted, so a rejected step leaves them at the accepted pose
    r = np.empty(n)
    r2 = np.empty(n)
    J = np.empty((n, 3))
    J2 = np.empty((n, 3))
    rp = np.empty(3)
    rp2 = np.empty(3)
    jp = np.array([wt, wt, wr])  # the prior's Jacobian is diag(jp), its information diag(jp^2) at every pose
    H = np.empty((3, 3))
    S = np.zeros((3, 3))
    A = np.empty((3, 3))
    g = np.empty(3)
    step = np.empty(3)
    x_new = np.empty(3)
    lam = 1e-3
    score = _field_misfit(surface, M, K, G, ox, oy, res, reach, half, px, py, sw, x, wx, wy, v, r, J)
    _prior_residual(x, prior, wt, wr, rp)
    cost = 0.0
    for p in range(n):
        cost += r[p] * r[p]
    cost += rp[0] * rp[0] + rp[1] * rp[1] + rp[2] * rp[2]
    fresh = True  # S is due at the accepted pose
    for _ in range(max_iterations):
        _gram(J, H)
        if fresh:
            _curvature(v, px, py, sw, r, math.cos(x[2]), math.sin(x[2]), S)
            fresh = False
        for a in range(3):
            H[a, a] += jp[a] * jp[a]
            t = 0.0
            for p in range(n):
                t += J[p, a] * r[p]
            g[a] = -(t + jp[a] * rp[a])
        for a in range(3):
            for b in range(3):
                A[a, b] = H[a, b] + S[a, b]
            A[a, a] += lam * (H[a, a] + 1e-12)  # (H + S) + lam (diag(H) + 1e-12)
        _solve3(A, g, step)
        for a in range(3):
            x_new[a] = x[a] + step[a]
        score2 = _field_misfit(surface, M, K, G, ox, oy, res, reach, half, px, py, sw, x_new, wx, wy, v2, r2, J2)
        _prior_residual(x_new, prior, wt, wr, rp2)
        cost2 = 0.0
        for p in range(n):
            cost2 += r2[p] * r2[p]
        cost2 += rp2[0] * rp2[0] + rp2[1] * rp2[1] + rp2[2] * rp2[2]
        if cost2 <= cost:
            x[:] = x_new
            score, cost = score2, cost2
            r, r2 = r2, r
            J, J2 = J2, J
            v, v2 = v2, v
            rp, rp2 = rp2, rp
            fresh = True
            lam = max(lam / 10.0, 1e-9)
            if abs(step[0]) < tolerance and abs(step[1]) < tolerance and abs(step[2]) < tolerance:
                break
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    x[2] = math.atan2(math.sin(x[2]), math.cos(x[2]))
    _gram(J, H_out)
    return score


# ---------------------------------------------------------------------------------------------------------
# The active submap's fields, kept up to date by insertion
#
# Every field above is a sum over the points in insertion order (the splat, the moments) followed by a per-cell
# function (the occupancy, the cell's Gaussian), a blur of finite reach and a per-cell function again (the
# saturation), and the pyramid's block maxima. A point's terms are taken on the lattice every grid shares
# (_bilinear_corner), so they are the same floats on any grid that holds the point. Adding a scan's points to
# the sums of the cells they reach gives the same floats as summing every point again (the same additions in
# the same order); the per-cell functions change only where the sums did, the blur only within its reach of
# those cells (cv2's row filter gives a cell the same bits wherever a call starts, except in the last SIMD lanes
# of a row, which are the grid's empty margin or more than a chunk from the call's end), and the pyramid's
# maxima only above cells that rose (the field only grows: every weight is >= 0 and every step is monotone).
# So the fields are brought up to date there and only there, and equal a rebuild to the last bit, cell by
# cell of the lattice (tests/test_submaps_incremental.py).

BLUR_BAND = 64  # rows per band of the incremental blur (one cv2 call per run of changed chunks in a band)
BLUR_CHUNK = 16  # columns per chunk: a multiple of every SIMD width, so each cell meets the same arithmetic
BLUR_GAP = 2  # chunks; runs of changed chunks this close are blurred in one call


@njit(cache=True)
def _insert_points(px, py, w, io, jo, res, n, K, G, mark, tick, ti, tj):  # pragma: no cover - compiled
    """Splat the points into ``n`` (as :func:`_splat`) and bin their moments into ``K, G`` (as :func:`_bin_moments`),
    point after point: every cell receives the same terms in the same order as from those two. The cells
    reached (``mark`` set to ``tick`` at the first one) go into ``ti, tj``; returns how many."""
    H, W = n.shape
    m = 0
    for p in range(px.shape[0]):
        i0, j0, ax, ay = _bilinear_corner(px[p], py[p], io, jo, res)
        for dj in range(2):
            for di in range(2):
                i = i0 + di
                j = j0 + dj
                if 0 <= i < W and 0 <= j < H:
                    b = w[p] * (ax if di else 1.0 - ax) * (ay if dj else 1.0 - ay)
                    n[j, i] += b
                    _add_moments(K, G, j, i, b, px[p] - ((i + io) + 0.5) * res, py[p] - ((j + jo) + 0.5) * res)
                    if mark[j, i] != tick:
                        mark[j, i] = tick
                        ti[m] = i
                        tj[m] = j
                        m += 1
    return m


@njit(cache=True)
def _cell_gaussian(Kr, Gr, K, G, j, i, io, jo, res, s2, line):  # pragma: no cover - compiled
    """Cell ``(j, i)``'s Gaussian from its moments ``Kr, Gr`` into ``K, G`` (the expressions of
    :func:`_cell_gaussians`); returns its largest variance, 0 for an empty cell."""
    S0 = Kr[j, i]
    if S0 <= 0.0:
        K[j, i] = 0.0
        return 0.0
    mx = Gr[j, i, 0] / S0
    my = Gr[j, i, 1] / S0
    sxx = max(Gr[j, i, 2] / S0 - mx * mx, 0.0) + s2
    syy = max(Gr[j, i, 4] / S0 - my * my, 0.0) + s2
    sxy = Gr[j, i, 3] / S0 - mx * my
    det = sxx * syy - sxy * sxy
    half_tr = 0.5 * (sxx + syy)
    wide = half_tr + math.sqrt(max(half_tr * half_tr - det, 0.0))
    K[j, i] = S0 * line / (2.0 * math.pi * math.sqrt(det))
    G[j, i, 0] = ((i + io) + 0.5) * res + mx
    G[j, i, 1] = ((j + jo) + 0.5) * res + my
    G[j, i, 2] = syy / det
    G[j, i, 3] = -sxy / det
    G[j, i, 4] = sxx / det
    return wide


@njit(cache=True)
def _all_cell_gaussians(Kr, Gr, K, G, wid, io, jo, res, sigma):  # pragma: no cover - compiled
    # every cell's Gaussian and largest variance (into wid); returns the largest, at least sigma^2
    s2 = sigma * sigma
    line = math.sqrt(2.0 * math.pi) * sigma
    widest = s2
    for j in range(K.shape[0]):
        for i in range(K.shape[1]):
            wid[j, i] = _cell_gaussian(Kr, Gr, K, G, j, i, io, jo, res, s2, line)
            widest = max(widest, wid[j, i])
    return widest


@njit(cache=True)
def _touch_cells(n, o, Kr, Gr, K, G, wid, ti, tj, m, io, jo, res, sigma, widest):  # pragma: no cover - compiled
    """The occupancy and the Gaussian of the ``m`` cells ``(tj, ti)`` whose sums changed; returns the largest
    new variance among them and whether one of them held the old largest ``widest`` and fell below it."""
    s2 = sigma * sigma
    line = math.sqrt(2.0 * math.pi) * sigma
    top = 0.0
    fell = False
    for q in range(m):
        i, j = ti[q], tj[q]
        v = n[j, i]
        o[j, i] = 1.0 - math.exp(-v) if v != 0.0 else v  # as _occupancy
        old = wid[j, i]
        new = _cell_gaussian(Kr, Gr, K, G, j, i, io, jo, res, s2, line)
        wid[j, i] = new
        top = max(top, new)
        if old == widest and new < old:
            fell = True
    return top, fell


@njit(cache=True)
def _blur_chunks(ti, tj, m, H, W, reach, band, chunk):  # pragma: no cover - compiled
    # per band of rows and chunk of columns: whether it holds a cell within `reach` of a changed one
    out = np.zeros(((H + band - 1) // band, (W + chunk - 1) // chunk), dtype=np.bool_)
    for q in range(m):
        j, i = tj[q], ti[q]
        for b in range(max(j - reach, 0) // band, min(j + reach, H - 1) // band + 1):
            for c in range(max(i - reach, 0) // chunk, min(i + reach, W - 1) // chunk + 1):
                out[b, c] = True
    return out


@njit(cache=True)
def _field_region(B, a0, b0, r0, r1, c0, c1, scale, ceiling, M, P0, pad, cr, cc, m):  # pragma: no cover - compiled
    """The search field's cells ``[r0, r1) x [c0, c1)`` from their blurred occupancy ``B`` (whose cell (0, 0) is
    the grid's ``(a0, b0)``): scaled and saturated as :func:`smooth_field` does, into ``M``; with a pyramid
    (``P0`` its level 0, padded by ``pad``), every cell whose float32 value changed is written there and
    listed in ``cr, cc`` from ``m`` on. Returns the new count, or -1 when a value fell (the caller rebuilds)."""
    fell = False
    has_p = P0.shape[0] > 1
    for j in range(r0, r1):
        for i in range(c0, c1):
            d = B[j - a0, i - b0] * scale
            v = min(d, ceiling) / ceiling
            M[j, i] = v
            if has_p:
                f = np.float32(v)
                if f != P0[j + pad, i + pad]:
                    if f < P0[j + pad, i + pad]:
                        fell = True
                    P0[j + pad, i + pad] = f
                    cr[m] = j + pad
                    cc[m] = i + pad
                    m += 1
    return -1 if fell else m


_NO_LEVEL = np.zeros((1, 1), dtype=np.float32)  # _field_region without a pyramid


def _regrown(pool: BufferPool, key: str, old: NDArray, shape: tuple[int, ...], di: int, dj: int) -> NDArray:
    """An array of ``shape`` holding ``old`` with its cell (0, 0) at ``(dj, di)`` and zeros elsewhere (``old``
    goes to the pool); the grid's axes are the first two, or the last two for a pyramid's levels."""
    new, blank = pool.take_blank(key, shape, old.dtype)
    lead = (slice(None),) if key == "lP" else ()  # a pyramid's levels: the grid's axes are the last two
    h, w = old.shape[len(lead)], old.shape[len(lead) + 1]
    if not blank:  # zeros around the old cells only (a new array is zeros already)
        new[(*lead, slice(0, dj))] = 0
        new[(*lead, slice(dj + h, None))] = 0
        new[(*lead, slice(dj, dj + h), slice(0, di))] = 0
        new[(*lead, slice(dj, dj + h), slice(di + w, None))] = 0
    new[(*lead, slice(dj, dj + h), slice(di, di + w))] = old
    pool.give(key, old)
    return new


# cells; an active submap's grid reaches at least this far (or an eighth of its side) past the points' grid
GRID_ROOM = 64


def _room(cells: int, part: int = 8) -> int:
    # the room past a side of a grid side of `cells` (the grid is regrown only when its points outgrow it)
    return max(GRID_ROOM, cells // part)


class _LiveFields:
    """The search field, its pyramid and the refinement field of an active submap, brought up to date by insertion.

    The same fields, cell by cell of the lattice and to the last bit, as :func:`smooth_field`,
    :func:`surface_field` and :func:`~mapping.estimation.correlative.field_pyramid` give for the same
    points (see the note above :data:`BLUR_BAND`), on a grid holding theirs (the points' extent plus
    the margin) with room around it (:data:`GRID_ROOM`), where every field is zero. The grid is
    built once, when first asked for; when the points outgrow it, a larger one is made (room past
    the side they grew to) and the old cells are copied into it. A search or a refinement reads the
    zeros as it reads cells off a grid (a term ``w * 0`` leaves a sum unchanged, a cell without
    points is skipped); only the grid's corner, from which the search and the refinement place
    their points, differs from a rebuild's, which moves a match by a last bit. Kept besides the
    fields: the raw splat ``n``, the occupancy ``o``, the raw moments ``Kr, Gr``, each cell's largest
    variance ``wid`` and a mark per cell.
    """

    _KEYS = ("ln", "lo", "lM", "lKr", "lGr", "lK", "lG", "lwid", "lmark")

    def __init__(self, resolution: float, sigma: float, margin: float, half_weight: float, pool: BufferPool):
        self.res = float(resolution)
        self.sigma = float(sigma)
        self.margin = float(margin)
        self.half_weight = float(half_weight)
        self.pool = pool
        self.count = 0  # points applied
        self.extent: tuple[float, float, float, float] | None = None  # of the finite points applied
        self.origin = (0.0, 0.0)
        self.cell0 = (0, 0)  # the lattice cell of the grid's cell (0, 0): origin = cell0 * res
        self.arrays: dict[str, NDArray] = {}
        self.widest = 0.0
        self.tick = 0
        self.pyramid: FieldPyramid | None = None
        self.builds = self.grows = self.adds = 0  # how each sync went (whole builds, grown grids, added scans)
        self.blur_std, self.ksize, self.scale = _blur_kernel(self.res, self.sigma)  # in cells

    def release(self) -> None:
        """Every array back to the pool."""
        for key, a in self.arrays.items():
            self.pool.give(key, a)
        self.arrays = {}
        if self.pyramid is not None:
            self.pool.give("lP", self.pyramid.levels)
        self.pyramid = None
        self.count = 0
        self.extent = None

    def sync(self, xy: NDArray[np.float64], w: NDArray[np.float64], count: int) -> bool:
        """Apply the points ``count`` and before not applied yet; False when no point is finite (no grid)."""
        px, py, ww = (
            np.ascontiguousarray(xy[self.count : count, 0]),
            np.ascontiguousarray(xy[self.count : count, 1]),
            w[self.count : count],
        )
        finite, x0, y0, x1, y1 = _extent(px, py)
        if not finite:
            ok = np.isfinite(px) & np.isfinite(py)
            px, py, ww = px[ok], py[ok], ww[ok]
            finite, x0, y0, x1, y1 = _extent(px, py)
        if self.extent is not None:
            e = self.extent
            x0, y0, x1, y1 = min(e[0], x0), min(e[1], y0), max(e[2], x1), max(e[3], y1)
        if not x0 <= x1:
            return False  # no finite point yet
        if not self.arrays:
            self._build(xy[:count], w[:count])
        else:
            self.extent = (x0, y0, x1, y1)
            it, jt, Wt, Ht = _grid_of(x0, y0, x1, y1, self.res, self.margin)  # the points' grid
            io, jo = self.cell0
            Hc, Wc = self.arrays["ln"].shape
            if it < io or jt < jo or it + Wt > io + Wc or jt + Ht > jo + Hc:
                # the points grow on the side they moved to: that side gets room for as much again
                i0 = it - _room(Wt, 4) if it < io else io
                j0 = jt - _room(Ht, 4) if jt < jo else jo
                i1 = it + Wt + _room(Wt, 4) if it + Wt > io + Wc else io + Wc
                j1 = jt + Ht + _room(Ht, 4) if jt + Ht > jo + Hc else jo + Hc
                self._grow(i0, j0, i1 - i0, j1 - j0)
            if px.shape[0]:
                self._add(px, py, np.ascontiguousarray(ww, dtype=np.float64))
        self.count = count
        return True

    def _build(self, xy: NDArray[np.float64], w: NDArray[np.float64]) -> None:
        # every field from all the points, by the functions a rebuild uses, on the points' grid with room around
        depth = None if self.pyramid is None else self.pyramid.levels.shape[0] - 1
        self.release()
        self.builds += 1
        pool, a = self.pool, self.arrays
        grid = _grid_points(xy, self.res, self.margin, w)
        assert grid is not None
        px, py, ww, it, jt, Wt, Ht = grid
        io, jo = it - _room(Wt), jt - _room(Ht)
        W, H = Wt + 2 * _room(Wt), Ht + 2 * _room(Ht)
        self.cell0 = (io, jo)
        self.origin = (io * self.res, jo * self.res)
        a["ln"] = _take(pool, "ln", (H, W), np.float64)
        _splat(px, py, ww, io, jo, self.res, a["ln"])
        a["lo"] = _take(pool, "lo", (H, W), np.float64, zero=False)
        np.copyto(a["lo"], a["ln"])
        _occupancy(a["lo"])
        a["lM"] = _blurred(a["lo"], self.res, self.sigma, _take(pool, "lM", (H, W), np.float64, zero=False))
        _saturate(a["lM"], FIELD_CEILING)
        a["lKr"] = _take(pool, "lKr", (H, W), np.float64)
        a["lGr"] = _take(pool, "lGr", (H, W, 5), np.float64, zero=False)
        _bin_moments(px, py, ww, io, jo, self.res, a["lKr"], a["lGr"])
        a["lK"] = _take(pool, "lK", (H, W), np.float64, zero=False)
        a["lG"] = _take(pool, "lG", (H, W, 5), np.float64, zero=False)
        a["lwid"] = _take(pool, "lwid", (H, W), np.float64, zero=False)
        self.widest = _all_cell_gaussians(a["lKr"], a["lGr"], a["lK"], a["lG"], a["lwid"], io, jo, self.res, self.sigma)
        a["lmark"] = _take(pool, "lmark", (H, W), np.int32)
        self.tick = 0
        self.extent = (float(px.min()), float(py.min()), float(px.max()), float(py.max()))
        if depth is not None:
            self.build_pyramid(depth)

    def _grow(self, io: int, jo: int, W: int, H: int) -> None:
        # the points outgrew the grid: a larger one with its cell (0, 0) at the lattice's (io, jo); the old
        # cells keep their values (every term is the same on any grid), the new ones are empty
        self.grows += 1
        di, dj = self.cell0[0] - io, self.cell0[1] - jo
        for key in self._KEYS:
            old = self.arrays[key]
            self.arrays[key] = _regrown(self.pool, key, old, (H, W, *old.shape[2:]), di, dj)
        self.cell0 = (io, jo)
        self.origin = (io * self.res, jo * self.res)
        if self.pyramid is not None:
            # a block overlapping the old grid starts at most one top block before it, within the old levels
            lv = self.pyramid.levels
            depth = lv.shape[0] - 1
            pad = 1 << depth
            levels = _regrown(self.pool, "lP", lv, (depth + 1, H + pad, W + pad), di, dj)
            origin = (float(self.origin[0]) - pad * self.res, float(self.origin[1]) - pad * self.res)
            self.pyramid = FieldPyramid(levels, origin, self.res)

    def _add(self, px: NDArray[np.float64], py: NDArray[np.float64], w: NDArray[np.float64]) -> None:
        # the new points' terms, and every field where they changed it
        a = self.arrays
        n, o, M = a["ln"], a["lo"], a["lM"]
        H, W = n.shape
        io, jo = self.cell0
        self.tick += 1
        self.adds += 1
        ti = np.empty(4 * px.shape[0], dtype=np.int64)
        tj = np.empty(4 * px.shape[0], dtype=np.int64)
        m = _insert_points(px, py, w, io, jo, self.res, n, a["lKr"], a["lGr"], a["lmark"], self.tick, ti, tj)
        if m == 0:
            return
        top, fell = _touch_cells(
            n, o, a["lKr"], a["lGr"], a["lK"], a["lG"], a["lwid"], ti, tj, m, io, jo, self.res, self.sigma, self.widest
        )
        if fell:
            self.widest = max(self.sigma * self.sigma, float(a["lwid"].max()))
        else:
            self.widest = max(self.widest, top)
        # the blur reaches ksize // 2 cells: the search field changes within that of the changed cells
        reach = self.ksize // 2
        chunks = _blur_chunks(ti, tj, m, H, W, reach, BLUR_BAND, BLUR_CHUNK)
        regions = []
        for b in np.flatnonzero(chunks.any(axis=1)):
            cols = np.flatnonzero(chunks[b])
            cut = np.flatnonzero(np.diff(cols) > BLUR_GAP + 1)
            for cs, ce in zip(cols[np.r_[0, cut + 1]], cols[np.r_[cut, cols.shape[0] - 1]] + 1, strict=True):
                regions.append(
                    (
                        int(b) * BLUR_BAND,
                        min((int(b) + 1) * BLUR_BAND, H),
                        int(cs) * BLUR_CHUNK,
                        min(int(ce) * BLUR_CHUNK, W),
                    )
                )
        lv = self.pyramid.levels if self.pyramid is not None else None
        P0, pad = (lv[0], lv.shape[1] - H) if lv is not None else (_NO_LEVEL, 0)
        total = sum((r1 - r0) * (c1 - c0) for r0, r1, c0, c1 in regions) if lv is not None else 1
        cr = np.empty(total, dtype=np.int64)
        cc = np.empty(total, dtype=np.int64)
        k = 0
        fell = False
        for r0, r1, c0, c1 in regions:
            # the blur's input: the region plus its reach in rows and a whole chunk in columns (the row filter's
            # lanes start where a whole grid's do; a cell a chunk from the call's end is never in its tail)
            a0, a1 = max(r0 - reach, 0), min(r1 + reach, H)
            b0, b1 = max(c0 - BLUR_CHUNK, 0), min(c1 + BLUR_CHUNK, W)
            B = cv2.GaussianBlur(
                o[a0:a1, b0:b1], (self.ksize, self.ksize), self.blur_std, borderType=cv2.BORDER_CONSTANT
            )
            k = _field_region(B, a0, b0, r0, r1, c0, c1, self.scale, FIELD_CEILING, M, P0, pad, cr, cc, k)
            if k < 0:  # every region is still written into M; the list is of no use any more
                fell, k = True, 0
        if lv is None:
            return
        if fell:  # a value fell (the field only grows, so not seen), so the maxima are taken again
            self.build_pyramid(lv.shape[0] - 1)
        else:
            raise_pyramid(lv, cr, cc, k)

    def build_pyramid(self, depth: int) -> FieldPyramid:
        """The search field's pyramid of ``depth`` levels, built from the field (:func:`~mapping.estimation.correlative.field_pyramid`)."""
        M = self.arrays["lM"]
        if self.pyramid is not None:
            self.pool.give("lP", self.pyramid.levels)
        pad = 1 << int(depth)
        out = self.pool.take("lP", (int(depth) + 1, M.shape[0] + pad, M.shape[1] + pad), np.float32)
        self.pyramid = field_pyramid(M, self.origin, self.res, int(depth), out)
        return self.pyramid

    def smooth(self) -> SmoothField:
        return SmoothField(self.arrays["lM"], self.origin, self.res)

    def surface(self) -> SurfaceField:
        reach = math.ceil((self.res + math.sqrt(SURFACE_SUPPORT * self.widest)) / self.res) + 1
        return SurfaceField(self.arrays["lK"], self.arrays["lG"], self.origin, self.res, self.half_weight, reach)


class Submap:
    """A fixed number of scans, their points in the front end's frame, and the smooth fields made of them.

    ``anchor`` is the index of the submap's first scan: its pose node in the pose graph stands for
    the submap's frame (the points are rigid relative to it). While the submap takes scans, its
    fields are kept up to date by insertion (:class:`_LiveFields`: the same fields as a rebuild,
    to the last bit), lazily: when next asked for after an insertion; a finished one builds them
    from its points when asked. ``half_weight`` (weight per metre of surface) is the refinement
    field's half-value density (:func:`surface_field`).
    """

    def __init__(
        self,
        index: int,
        anchor: int,
        anchor_pose: NDArray[np.float64],
        resolution: float,
        sigma: float,
        half_weight: float,
        pool: BufferPool | None = None,
    ):
        self.index = int(index)
        self.anchor = int(anchor)
        self.anchor_pose = np.array(anchor_pose, dtype=np.float64)  # front-end pose of the anchor scan
        self.resolution = float(resolution)
        self.sigma = float(sigma)
        self.half_weight = float(half_weight)
        self.scans: list[int] = []
        # every inserted point and its weight, in insertion order, in arrays grown by doubling (the first
        # _count rows hold them): appending a scan copies only its own points
        self._xy = np.empty((0, 2))
        self._w = np.empty(0)
        self._count = 0
        self._field: SmoothField | None = None
        self._surface: SurfaceField | None = None
        self._pyramid: FieldPyramid | None = None
        self._centre: NDArray[np.float64] | None = None
        self._pool = BufferPool() if pool is None else pool  # arrays the fields are built into
        self._live: _LiveFields | None = None  # the fields while the submap takes scans, once asked for
        self._free: FreeSpace | None = None  # the free space its scans' beams crossed (while active)
        self.finished = False

    def __len__(self) -> int:
        return len(self.scans)

    def insert(
        self,
        scan: int,
        points_world: NDArray[np.float64],
        weights: NDArray[np.float64],
        sensor: tuple[NDArray[np.float64], NDArray[np.float64], float] | None = None,
    ) -> None:
        """Add scan ``scan``'s points (front end's frame) with their splat weights. ``sensor``: the scan's pose,
        its returns (robot frame) and a clearance (m), whose beams' free stretches go into :meth:`free_space`."""
        if sensor is not None and not self.finished:
            pose, returns, clearance = sensor
            self._free = cast_free_space(self._free, pose, returns, clearance, self.resolution)
        pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 2)
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        self.scans.append(int(scan))
        end = self._count + pts.shape[0]
        if end > self._xy.shape[0]:
            cap = max(end, 2 * self._xy.shape[0], 1024)
            xy, ww = np.empty((cap, 2)), np.empty(cap)
            xy[: self._count] = self._xy[: self._count]
            ww[: self._count] = self._w[: self._count]
            self._xy, self._w = xy, ww
        self._xy[self._count : end] = pts
        self._w[self._count : end] = w
        self._count = end
        # the fields are stale (nothing outside the submap keeps a field past an insertion: the front end
        # reads them within one scan); a finished submap's arrays go to the pool for the next build, an
        # active one's fields are brought up to date when next asked for
        if self._live is None:
            self._release_fields()
        self._field = None
        self._surface = None
        self._pyramid = None
        self._centre = None

    def _synced(self) -> _LiveFields | None:
        # the active submap's fields up to the last insertion; None when finished or without a finite point
        if self.finished:
            return None
        if self._live is None:
            self._release_fields()
            self._live = _LiveFields(self.resolution, self.sigma, self._margin(), self.half_weight, self._pool)
        if not self._live.sync(self._xy, self._w, self._count):
            return None
        return self._live

    def _release_fields(self) -> None:
        # the fields' arrays back to the pool; the fields are built again when next asked for
        if self._live is not None:  # the fields are views of its arrays
            self._live.release()
            self._live = None
        else:
            if self._field is not None:
                self._pool.give("M", self._field.M)
            if self._surface is not None:
                self._pool.give("K", self._surface.K)
                self._pool.give("G", self._surface.G)
            if self._pyramid is not None:
                self._pool.give("P", self._pyramid.levels)
        self._field = None
        self._surface = None
        self._pyramid = None

    def finish(self) -> None:
        """Mark the submap finished (no more insertions) and release its fields.

        A finished submap keeps only its points (the map) and their centre: its search field and
        pyramid are built again from the points when a loop search needs them, the same to every
        bit (the same points through the same functions), and released by :meth:`drop_fields`;
        the refinement field is only the front end's. So a run holds the fields of the active
        submaps and of the few that loop searches keep, whatever its length.
        """
        self.finished = True
        self._free = None  # only the front end, which matches against active submaps, reads it
        self._release_fields()
        self._xy = self._xy[: self._count].copy()  # no spare capacity
        self._w = self._w[: self._count].copy()

    def points(self) -> NDArray[np.float64]:
        """``(N, 2)`` every inserted point, front end's frame (a view, valid until the next insertion)."""
        return self._xy[: self._count]

    def _stack(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        # every inserted point and its weight
        return self._xy[: self._count], self._w[: self._count]

    def _margin(self) -> float:
        return 4.0 * self.sigma + 1.0  # m; the fields reach past the points by the blur and a metre

    def field(self) -> SmoothField:
        """The search field of the submap's points (:func:`smooth_field`; cached until the next insertion)."""
        if self._field is None:
            live = self._synced()
            if live is not None:
                self._field = live.smooth()
            else:
                pts, w = self._stack()
                self._field = smooth_field(pts, self.resolution, self.sigma, self._margin(), w, self._pool)
        return self._field

    def surface_field(self) -> SurfaceField:
        """The refinement field of the submap's points (:func:`surface_field`; cached until the next insertion)."""
        if self._surface is None and self._synced() is not None:
            self._surface = self._live.surface()
        if self._surface is None:
            pts, w = self._stack()
            self._surface = surface_field(
                pts, self.resolution, self.sigma, self._margin(), self.half_weight, w, self._pool
            )
        return self._surface

    def drop_pyramid(self) -> None:
        """Release the cached pyramid (it holds several copies of the field)."""
        if self._live is not None:
            if self._live.pyramid is not None:
                self._pool.give("lP", self._live.pyramid.levels)
            self._live.pyramid = None
        elif self._pyramid is not None:
            self._pool.give("P", self._pyramid.levels)
        self._pyramid = None

    def drop_fields(self) -> None:
        """Release every field and the pyramid (a finished submap builds them again when asked)."""
        self._release_fields()

    def pyramid(self, depth: int) -> FieldPyramid:
        """The field's :class:`~mapping.estimation.correlative.FieldPyramid` of ``depth`` levels above it (cached with the field)."""
        if self._pyramid is not None and self._pyramid.levels.shape[0] - 1 == int(depth):
            return self._pyramid
        live = self._synced()
        if live is not None:  # kept up to date with the field
            if live.pyramid is None or live.pyramid.levels.shape[0] - 1 != int(depth):
                live.build_pyramid(int(depth))
            self._pyramid = live.pyramid
            return self._pyramid
        if self._pyramid is None or self._pyramid.levels.shape[0] - 1 != int(depth):
            self.drop_pyramid()
            f = self.field()
            pad = 1 << int(depth)
            shape = (int(depth) + 1, f.M.shape[0] + pad, f.M.shape[1] + pad)
            out = self._pool.take("P", shape, np.float32)
            self._pyramid = field_pyramid(f.M, f.origin, f.resolution, int(depth), out)
        return self._pyramid

    def free_space(self) -> FreeSpace | None:
        """The free space the beams of the scans inserted with a ``sensor`` crossed (None before any; dropped when finished)."""
        return self._free

    def centre(self) -> NDArray[np.float64]:
        """The mean position of the submap's scans' points, front end's frame (``(2,)``; cached until the next insertion)."""
        if self._centre is None:
            pts = self.points()
            self._centre = pts.mean(axis=0) if pts.shape[0] else self.anchor_pose[:2].copy()
        return self._centre.copy()


drop_stale_kernels(__name__)  # cached kernels compile in other modules' kernels: mapping.core.jit_cache
