"""Correlative scan matching: an exhaustive search of a pose window on a likelihood field.

For scans whose motion is unknown (``--odometry none``) or known only roughly, and far apart: the
pose is searched over a whole window around the prediction (translations on the grid's cells,
rotations in steps) instead of followed down from the prediction, as ICP does. Each candidate
pose is scored by the mean likelihood of the scan's points on a field made from the static point
map, times a weak Gaussian prior around the prediction. The search is exact and fast by branch
and bound on two levels: a coarse grid holds the maximum of the fine field over each block of
``coarse_factor`` x ``coarse_factor`` cells, so one look-up bounds a whole block of translations.

References: E. Olson, "Real-time correlative scan matching", ICRA 2009 (the likelihood field,
the search and the multi-resolution bound); W. Hess, D. Kohler, H. Rapp and D. Andor, "Real-time
loop closure in 2D LIDAR SLAM", ICRA 2016, Sec. V (the bound as a sliding-window maximum).
No input/output happens here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit
from numpy.typing import NDArray

from mapping.core.errors import ConfigError
from mapping.core.jit_cache import drop_stale_kernels

__all__ = [
    "CorrelativeConfig",
    "FieldPyramid",
    "FreeSpace",
    "LikelihoodField",
    "cast_free_space",
    "correlative_match",
    "field_pyramid",
    "likelihood_field",
    "pyramid_match",
    "raise_pyramid",
]


@dataclass
class CorrelativeConfig:
    """The search window, the likelihood field and the prior of :func:`correlative_match`.

    The defaults cover the Intel log's motion between scans 3.35 s apart around a
    constant-velocity prediction (at most 1.11 m along, 0.65 m across and 56 deg of turn from the
    previous increment, measured on GMapping's poses; see BENCHMARKS.md, "Real logs (issue 7)").
    The angular step is coarser than Olson's one cell at the longest range (0.1 deg at 25 m): the
    search only has to land in the basin of the ICP refinement that follows it. The prior on the
    distance from the prediction decides along a featureless corridor; too firm, and it also
    overrules the scan when the robot stops or starts (the Intel log, sigma 2 m: 0.40-0.44 m of
    relations error, against 0.13-0.49 m at 3 m and divergence at 10 m).
    """

    enabled: bool = False
    linear_window_m: float = 1.2  # m; translations within +- this of the prediction, on each axis
    angular_window_deg: float = 60.0  # deg; rotations within +- this of the prediction
    angular_step_deg: float = 0.5  # deg between the rotations tried
    resolution_m: float = 0.05  # m; cell of the likelihood field, and the translation step
    sigma_m: float = 0.1  # m; width of the likelihood of a point at distance d from the map: exp(-d^2 / 2 sigma^2)
    coarse_factor: int = 8  # cells per side of the coarse blocks that bound the search (branch and bound)
    prior_sigma_m: float = 3.0  # m; Gaussian prior on the distance from the prediction
    prior_sigma_deg: float = 180.0  # deg; and on the turn from it (180: next to none)
    max_points: int = 400  # the scan is subsampled in beam order to at most this many points
    max_range_m: float = 40.0  # m; farther points are left out of the search (they set the field's size)
    min_score: float = 0.2  # best mean likelihood below this: keep the prediction

    def __post_init__(self) -> None:
        positive = (
            "linear_window_m",
            "angular_step_deg",
            "resolution_m",
            "sigma_m",
            "prior_sigma_m",
            "prior_sigma_deg",
            "max_range_m",
        )
        for name in positive:
            value = float(getattr(self, name))
            if not (value > 0.0 and not math.isnan(value)):
                raise ConfigError(f"correlative.{name}={value!r}: must be a positive number")
        if not (0.0 <= self.angular_window_deg <= 180.0):
            raise ConfigError(f"correlative.angular_window_deg={self.angular_window_deg!r}: use 0..180 deg")
        if not math.isfinite(self.max_range_m):
            raise ConfigError(f"correlative.max_range_m={self.max_range_m!r}: give a finite range in m")
        if not (math.isfinite(self.linear_window_m) and self.linear_window_m <= 20.0):
            raise ConfigError(f"correlative.linear_window_m={self.linear_window_m!r}: use at most 20 m")
        if self.linear_window_m / self.resolution_m > 2000:
            raise ConfigError(
                "correlative: linear_window_m / resolution_m exceeds 2000 cells; use a coarser resolution"
            )
        side = 2.0 * (self.max_range_m + self.linear_window_m) / self.resolution_m
        if side * side > 1e8:
            raise ConfigError(
                f"correlative: a field of {side:.0f} x {side:.0f} cells; use a coarser resolution_m or a shorter max_range_m"
            )
        if self.angular_window_deg / self.angular_step_deg > 3600:
            raise ConfigError(
                "correlative: angular_window_deg / angular_step_deg exceeds 3600 steps; use a coarser step"
            )
        if not 1 <= int(self.coarse_factor) <= 64:
            raise ConfigError(f"correlative.coarse_factor={self.coarse_factor}: use 1..64 cells")
        if int(self.max_points) < 3:
            raise ConfigError(f"correlative.max_points={self.max_points}: use at least 3 points")
        if not (0.0 <= self.min_score <= 1.0):
            raise ConfigError(f"correlative.min_score={self.min_score!r}: use a mean likelihood in [0, 1]")


@dataclass
class LikelihoodField:
    """A likelihood field on a grid, and its coarse bound (row = y, column = x, cell corner at ``origin``)."""

    L: NDArray[np.float32]  # (H, W) likelihood of a point in each cell
    C: NDArray[np.float32]  # (H, W) max of L over the block of coarse_factor cells starting at each cell
    origin: tuple[float, float]  # m, world position of the corner of cell (0, 0)
    resolution: float  # m per cell
    coarse_factor: int


def likelihood_field(
    map_xy: NDArray[np.float64],
    bounds: tuple[float, float, float, float],
    resolution: float,
    sigma: float,
    coarse_factor: int,
) -> LikelihoodField:
    """The likelihood field of the map points ``(M, 2)`` over ``bounds = (xmin, ymin, xmax, ymax)``.

    A point at distance d from the nearest map point (cell centres, by the exact Euclidean
    distance transform) has likelihood ``exp(-d^2 / (2 sigma^2))`` (Thrun, Burgard and Fox,
    *Probabilistic Robotics*, 2005, Sec. 6.4, the likelihood field model, without its random and
    max-range terms); the field is cut to zero beyond 3 sigma. The coarse grid ``C`` holds at
    each cell the maximum of ``L`` over the ``coarse_factor`` x ``coarse_factor`` cells from it
    upwards in row and column (the precomputed grids of Hess et al. 2016, Sec. V), so that ``C`` at a point's cell bounds
    the field over a whole block of translations.
    """
    xmin, ymin, xmax, ymax = bounds
    W = max(1, math.ceil((xmax - xmin) / resolution))
    H = max(1, math.ceil((ymax - ymin) / resolution))
    occupied = np.zeros((H, W), dtype=bool)
    if map_xy.shape[0]:
        ix = np.floor((map_xy[:, 0] - xmin) / resolution).astype(np.int64)
        iy = np.floor((map_xy[:, 1] - ymin) / resolution).astype(np.int64)
        ok = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
        occupied[iy[ok], ix[ok]] = True
    if occupied.any():
        # exact Euclidean distance to the nearest occupied cell (Felzenszwalb-Huttenlocher in OpenCV)
        d = cv2.distanceTransform((~occupied).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        d *= np.float32(resolution / sigma)
        L = np.exp(np.float32(-0.5) * d * d)
        L[d > 3.0] = 0.0
    else:
        L = np.zeros((H, W), dtype=np.float32)
    f = int(coarse_factor)
    C = _block_max(L, f)
    return LikelihoodField(L, C, (float(xmin), float(ymin)), float(resolution), f)


def _block_max(L: NDArray[np.float32], f: int) -> NDArray[np.float32]:
    """``C[r, c] = max L[r : r + f, c : c + f]`` (cells past the edge count as 0)."""
    if f == 1:
        return L.copy()
    # a dilation's window with its anchor at (0, 0) spans the cell and the f - 1 cells after it
    C = cv2.dilate(L, np.ones((f, f), np.uint8), anchor=(0, 0), borderType=cv2.BORDER_CONSTANT, borderValue=0.0)
    return C


def _search_points(
    points_xy: NDArray[np.float64], weights: NDArray[np.float64] | None, cfg: CorrelativeConfig
) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """A search's points and weights: the finite points, subsampled in order to ``cfg.max_points``,
    the positive weights first (the bounds sum only those), normalised by the positive sum (the
    score is the weighted mean likelihood); None with fewer than 3 points or no positive weight."""
    pts = np.asarray(points_xy, dtype=np.float64)
    w = np.ones(pts.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    ok = np.all(np.isfinite(pts), axis=1)
    pts, w = pts[ok], w[ok]
    if pts.shape[0] > cfg.max_points:
        sel = np.linspace(0, pts.shape[0] - 1, int(cfg.max_points)).round().astype(np.int64)
        pts, w = pts[sel], w[sel]
    order = np.argsort(w <= 0.0, kind="stable")
    pts, w = pts[order], w[order]
    positive = np.maximum(w, 0.0).sum()
    if pts.shape[0] < 3 or not positive > 0.0:
        return None
    return pts, w / positive


def _window(
    pose: NDArray[np.float64], cfg: CorrelativeConfig, res: float, origin: NDArray[np.float64]
) -> tuple[int, int, float, NDArray[np.float64], float, float]:
    """The search window around ``pose``: ``(n, m, step, thetas, base_x, base_y)``, translations
    ``-n..n`` cells and rotations ``thetas`` (``-m..m`` steps of ``step`` rad), and the field
    coordinates of the window's lowest translation (cells ``(-n, -n)``)."""
    n = math.ceil(cfg.linear_window_m / res)
    step = math.radians(cfg.angular_step_deg)
    m = math.floor(math.radians(cfg.angular_window_deg) / step + 1e-9)
    thetas = pose[2] + step * np.arange(-m, m + 1)
    return n, m, step, thetas, pose[0] - n * res - origin[0], pose[1] - n * res - origin[1]


def _window_pose(
    pose: NDArray[np.float64], res: float, n: int, thetas: NDArray[np.float64], k: int, i: int, j: int
) -> NDArray[np.float64]:
    """The pose of the window's cell ``(i, j)`` and rotation ``k``, heading wrapped."""
    out = np.array([pose[0] + (i - n) * res, pose[1] + (j - n) * res, thetas[int(k)]])
    out[2] = math.atan2(math.sin(out[2]), math.cos(out[2]))
    return out


def correlative_match(
    field: LikelihoodField,
    pose: NDArray[np.float64],
    points_xy: NDArray[np.float64],
    cfg: CorrelativeConfig,
    weights: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], float]:
    """The pose in the window around ``pose`` that best explains the scan points (robot frame).

    ``weights`` (one per point, default equal) make the score a weighted mean instead; negative
    weights (points that must *not* lie on the map, such as samples along a beam before its return)
    subtract, and the bound counts only the positive ones (a field is never negative, so the
    bound stays an upper bound). The weights are normalised by the sum of the positive ones.

    Maximises ``s(x) = mean_i L(T_x p_i) * exp(-|t - t0|^2 / 2 sigma_t^2 - (theta - theta0)^2 / 2 sigma_r^2)``
    over translations on the field's cells within ``linear_window_m`` and rotations in
    ``angular_step_deg`` steps within ``angular_window_deg`` (Olson 2009; the prior stands for
    his motion-model term). Exact by branch and bound: every block of translations is first
    scored on the coarse grid, an upper bound, and blocks are opened best first until no bound
    beats the best pose found (Olson's multi-resolution search; Hess et al. 2016, Sec. V, on two
    levels).

    Returns
    -------
    (pose, score)
        The best pose and its score; ``pose`` unchanged (with the best score) when that score is
        below ``cfg.min_score``, and with score 0 when the scan has fewer than 3 points.
    """
    pose = np.asarray(pose, dtype=np.float64)
    prepared = _search_points(points_xy, weights, cfg)
    if prepared is None:
        return pose, 0.0
    pts, w = prepared
    res = field.resolution
    n, m, step, thetas, base_x, base_y = _window(pose, cfg, res, field.origin)
    best = _search(
        field.L,
        field.C,
        field.coarse_factor,
        pts[:, 0].copy(),
        pts[:, 1].copy(),
        w,
        int(np.count_nonzero(w > 0.0)),
        thetas,
        base_x,
        base_y,
        res,
        n,
        m,
        step,
        1.0 / cfg.prior_sigma_m**2,
        1.0 / math.radians(cfg.prior_sigma_deg) ** 2,
    )
    score, k, i, j = best
    if score < cfg.min_score:
        return pose, float(score)
    return _window_pose(pose, res, n, thetas, k, i, j), float(score)


@njit(cache=True)
def _cells(px, py, theta, base_x, base_y, res, ix, iy):  # pragma: no cover - compiled
    c, s = math.cos(theta), math.sin(theta)
    for p in range(px.shape[0]):
        ix[p] = math.floor((base_x + c * px[p] - s * py[p]) / res)
        iy[p] = math.floor((base_y + s * px[p] + c * py[p]) / res)


@njit(cache=True)
def _cells_range(px, py, theta, base_x, base_y, res, ix, iy, lo, hi):  # pragma: no cover - compiled
    # as _cells, for the points lo..hi - 1 only
    c, s = math.cos(theta), math.sin(theta)
    for p in range(lo, hi):
        ix[p] = math.floor((base_x + c * px[p] - s * py[p]) / res)
        iy[p] = math.floor((base_y + s * px[p] + c * py[p]) / res)


@njit(cache=True)
def _sum(G, ix, iy, w, di, dj):  # pragma: no cover - compiled
    # the weighted sum of G over every point shifted by (di, dj) cells
    return _continue_sum(G, ix, iy, w, 0, ix.shape[0], di, dj, 0.0)


@njit(cache=True)
def _search(L, C, f, px, py, w, n_pos, thetas, base_x, base_y, res, n, m, step, wt, wr):  # pragma: no cover - compiled
    N = px.shape[0]
    K = thetas.shape[0]
    span = 2 * n + 1
    nb = (span + f - 1) // f
    ix_all = np.empty((K, N), dtype=np.int64)
    iy_all = np.empty((K, N), dtype=np.int64)
    bounds = np.empty(K * nb * nb)
    for k in range(K):
        _cells(px, py, thetas[k], base_x, base_y, res, ix_all[k], iy_all[k])
        dr = (k - m) * step
        rot_prior = 0.5 * wr * dr * dr
        for a in range(nb):
            # the translation in the block nearest the prediction (cell n), for the prior's bound
            lo, hi = a * f, min(a * f + f - 1, span - 1)
            ex = 0.0 if lo <= n <= hi else min(abs(lo - n), abs(hi - n)) * res
            for b in range(nb):
                lo2, hi2 = b * f, min(b * f + f - 1, span - 1)
                ey = 0.0 if lo2 <= n <= hi2 else min(abs(lo2 - n), abs(hi2 - n)) * res
                prior = math.exp(-rot_prior - 0.5 * wt * (ex * ex + ey * ey))
                bounds[(k * nb + a) * nb + b] = _sum(C, ix_all[k][:n_pos], iy_all[k][:n_pos], w, a * f, b * f) * prior
    order = np.argsort(-bounds)
    best = -1.0
    bk, bi, bj = m, n, n
    for q in range(order.shape[0]):
        idx = order[q]
        if bounds[idx] <= best:
            break
        k = idx // (nb * nb)
        a = (idx // nb) % nb
        b = idx % nb
        dr = (k - m) * step
        rot_prior = 0.5 * wr * dr * dr
        for i in range(a * f, min(a * f + f, span)):
            ex = (i - n) * res
            for j in range(b * f, min(b * f + f, span)):
                ey = (j - n) * res
                prior = math.exp(-rot_prior - 0.5 * wt * (ex * ex + ey * ey))
                s = _sum(L, ix_all[k], iy_all[k], w, i, j) * prior
                if s > best:
                    best, bk, bi, bj = s, k, i, j
    return best, bk, bi, bj


@dataclass
class FieldPyramid:
    """A field and its block maxima at every power of two (Hess et al. 2016, Sec. V-C, the precomputation grids).

    ``levels[h][r, c]`` is the maximum of ``levels[0]`` over the ``2^h`` x ``2^h`` cells from
    ``(r, c)`` upwards in row and column (cells past the edge count as 0), so one look-up bounds
    the score of a whole ``2^h`` x ``2^h`` block of translations.
    """

    levels: NDArray[np.float32]  # (H + 1, rows, cols)
    origin: tuple[float, float]  # m, world position of the corner of cell (0, 0)
    resolution: float  # m per cell


def field_pyramid(
    L: NDArray[np.floating],
    origin: tuple[float, float],
    resolution: float,
    depth: int,
    out: NDArray[np.float32] | None = None,
) -> FieldPyramid:
    """The :class:`FieldPyramid` of the field ``L`` (corner of cell (0, 0) at ``origin``) with ``depth + 1`` levels (level 0 is ``L``).

    ``out``: an earlier pyramid's levels to overwrite when they have the shape this one needs
    (every cell is written, so the result is the same as in a new array; it saves the page faults).
    """
    # padded by one top block of zeros below and left: a block that starts before the field's first
    # cell still overlaps it, and its bound must see the cells it overlaps
    pad = 1 << int(depth)
    src = np.asarray(L)
    shape = (int(depth) + 1, src.shape[0] + pad, src.shape[1] + pad)
    if out is None or out.shape != shape or out.dtype != np.float32:
        out = np.empty(shape, dtype=np.float32)
    out[0, :pad] = 0.0
    out[0, pad:, :pad] = 0.0
    out[0, pad:, pad:] = src  # to float32 in the copy
    _pyramid_levels(out)
    return FieldPyramid(
        out, (float(origin[0]) - pad * resolution, float(origin[1]) - pad * resolution), float(resolution)
    )


@njit(cache=True)
def _max_into(a, b, out, n):  # pragma: no cover - compiled
    # out[:n] = the elementwise maximum of a[:n] and b[:n] (contiguous rows: one vectorised loop)
    for c in range(n):
        x, y = a[c], b[c]
        out[c] = x if x >= y else y


@njit(cache=True)
def _pyramid_levels(out):  # pragma: no cover - compiled
    # level h from level h - 1: the maximum over the 2 x 2 blocks of 2^(h-1) cells, row by row
    # (rows r and r + s into a buffer, then columns c and c + s of it; past the edge a cell keeps its own)
    R, W = out.shape[1], out.shape[2]
    tmp = np.empty(W, dtype=out.dtype)
    for h in range(1, out.shape[0]):
        s = 1 << (h - 1)
        prev = out[h - 1]
        cur = out[h]
        e = max(W - s, 0)
        for r in range(R):
            if r + s < R:
                _max_into(prev[r], prev[r + s], tmp, W)
            else:
                tmp[:] = prev[r]
            _max_into(tmp[:e], tmp[s:], cur[r], e)
            cur[r, e:] = tmp[e:]


def raise_pyramid(levels: NDArray[np.float32], rows: NDArray[np.int64], cols: NDArray[np.int64], count: int) -> None:
    """Bring the upper levels of a pyramid up to date after level 0 rose at the ``count`` cells ``(rows, cols)``.

    ``levels`` (padded, as :func:`field_pyramid` leaves them) held the block maxima of the old
    level 0; the caller has written the new values into level 0, every one of them at least the
    old one. Then each upper cell's new maximum is the larger of its old maximum and the new
    values of those of its four children that rose (a maximum over a set is the maximum of any
    split of it), so only the cells above a rise are visited, level by level, and only those
    whose value rose carry on up (the search field of an active submap only grows: Hess et al.
    2016, Sec. V-C's precomputation grids, kept up to date instead of computed again). Maxima are
    exact, so the levels equal :func:`field_pyramid`'s of the new level 0 to the last bit.
    """
    _raise_levels(
        levels, np.ascontiguousarray(rows, dtype=np.int64), np.ascontiguousarray(cols, dtype=np.int64), int(count)
    )


@njit(cache=True)
def _raise_levels(P, cr, cc, m):  # pragma: no cover - compiled
    # level h's cell (r, c) is the maximum of level h - 1 at (r, c), (r + s, c), (r, c + s), (r + s, c + s), s = 2^(h-1)
    # (those within the grid): a risen child (r', c') can raise the cells (r' - a s, c' - b s), a, b in {0, 1}
    for h in range(1, P.shape[0]):
        s = 1 << (h - 1)
        prev = P[h - 1]
        cur = P[h]
        nr = np.empty(4 * m, dtype=np.int64)
        nc = np.empty(4 * m, dtype=np.int64)
        k = 0
        for q in range(m):
            r, c = cr[q], cc[q]
            v = prev[r, c]
            for a in range(2):
                rr = r - a * s
                if rr < 0:
                    continue
                for b in range(2):
                    c2 = c - b * s
                    if c2 < 0:
                        continue
                    if v > cur[rr, c2]:
                        cur[rr, c2] = v
                        nr[k] = rr
                        nc[k] = c2
                        k += 1
        cr, cc, m = nr, nc, k
        if m == 0:
            break


# the rotation groups of _best_first (speed only: the result is the same with any of these): the range (a quantile of
# the positive points') whose displacement over a group sets the groups' widths; that displacement as a share of half
# a block at the start and when a group is split; the groups split into their rotations at once; the finest level of
# a group; the fewest rotations of a window with groups (narrower loop searches are faster one rotation at a time);
# the levels below the top where the groups start
GROUP_RANGE_QUANTILE = 0.75
GROUP_REACH_START = 1.0
GROUP_REACH_SPLIT = 1.0
GROUP_WHOLE = 8
GROUP_LOWEST_LEVEL = 3
GROUP_MIN_ROTATIONS = 181
GROUP_START_BELOW_TOP = 2


def _group_range(pts: NDArray[np.float64], w: NDArray[np.float64]) -> float:
    """The range (m) of the positive points at :data:`GROUP_RANGE_QUANTILE` (the groups' widths are set for it)."""
    r = np.hypot(pts[:, 0], pts[:, 1])[w > 0.0]
    return float(np.quantile(r, GROUP_RANGE_QUANTILE)) if r.size else 0.0


def pyramid_depth(linear_window_m: float, resolution_m: float) -> int:
    """The number of levels above the field that make one block cover the whole translation window."""
    span = 2 * math.ceil(linear_window_m / resolution_m) + 1
    return max(1, math.ceil(math.log2(span)))


def pyramid_match(
    pyramid: FieldPyramid,
    pose: NDArray[np.float64],
    points_xy: NDArray[np.float64],
    cfg: CorrelativeConfig,
    weights: NDArray[np.float64] | None = None,
    across_sigma_m: float | None = None,
    arc: tuple[float, float, float, float, float] | None = None,
    behind_sigma_m: float | None = None,
    free: FreeSpace | None = None,
    free_weight: float = 0.0,
) -> tuple[NDArray[np.float64], float]:
    """The same search as :func:`correlative_match` (same score, window and prior), by best-first branch and bound on every level.

    With ``behind_sigma_m`` the prior along the predicted heading has that std for offsets behind
    the prediction (a step shorter than predicted) and ``cfg.prior_sigma_m`` ahead of it (a
    split Gaussian); the blocks' bounds use the smaller of the two weights, so they stay bounds.

    With ``arc = (vx, vy, vtheta, sigma0, sigma_per_m)`` (``pose`` being the last pose composed
    with the predicted step ``(vx, vy, vtheta)``) each translation's prior also has the factor
    ``exp(-c^2 / 2 s^2)``, ``c`` the candidate motion's offset from the last pose across the chord
    of its turn (the direction at half the turn: a wheeled robot moves along an arc, and a turn on
    the spot moves it little) and ``s = sigma0 + sigma_per_m |a|`` with ``a`` its length along the
    chord. The factor is at most 1, so the blocks' bounds stay bounds.

    With ``free`` (the map's observed free space, :func:`cast_free_space`) and ``free_weight > 0``
    the score is multiplied by ``1 - free_weight * f``, ``f`` the weighted mean over the returns
    (the positive points, their weights as in the field's term) of ``E(x_i) (1 - L(x_i))``: ``E``
    the evidence that the return's cell is free (the map's beams crossed it) and ``L`` the field.
    A return where the map has seen free space, away from its surfaces, contradicts the map; one
    in space the map has not seen costs nothing (Thrun, Burgard and Fox, *Probabilistic
    Robotics*, 2005, Sec. 9.2, the misses of an occupancy grid). ``1 - f`` is the share of the
    scan the map's free space does not contradict, so the factor scales with the fit instead of
    competing with it: a pose that fits well and has some returns on a door that closed since the
    map saw through it keeps most of its score, where a subtracted term of the same weight would
    drop it below a poorer fit (docs/real_logs.md, "Match score under range noise (session 12,
    score)"). The factor lies in [0, 1] for ``free_weight <= 1`` and only lowers a pose's score
    (a negative score is never the best), so it is applied at the leaves, as the negative weights
    are, and the bounds stay bounds.

    With ``across_sigma_m`` the prior on the translation is anisotropic: ``cfg.prior_sigma_m``
    along the predicted heading and ``across_sigma_m`` (at most that) across it, i.e.
    ``exp(-a^2 / 2 sigma_along^2 - c^2 / 2 sigma_across^2)`` for the offset ``(a, c)`` from
    ``pose`` in its own frame (a wheeled robot moves sideways only by turning while it drives).
    The blocks' bounds keep the isotropic prior of ``sigma_along``, which is never smaller, so the
    search stays exact.

    Each rotation starts from blocks that cover the window; a block's bound is the weighted sum
    of its level's block maxima at the points (the positive weights only) times the prior's value
    at the block's nearest translation (Hess et al. 2016, Sec. V-C). The open blocks of every
    rotation and level wait in one priority queue, and the block of highest bound is split next
    into its four children; a single translation is scored exactly, and the search stops when no
    open bound beats the best score found (best-first branch and bound, Land and Doig 1960; the
    order of Olson 2009's multi-resolution search). It opens only the blocks whose bound beats
    the window's best score, which every branch and bound must open; a depth-first search (Hess
    et al. 2016, Algorithm 3) also opens those that its first, poorer leaves fail to cut. The
    result is exact: the best pose of the window, as the exhaustive search would give it (up to
    exact ties); the prediction's cell, with score 0, when no pose scores above 0. Its cost grows
    with the window far less than the two-level search's, which is what lets the window cover a
    whole step of a log whose scans are a metre or more apart.

    In a window of :data:`GROUP_MIN_ROTATIONS` rotations or more the coarse blocks are bounded for groups of
    adjacent rotations at once (docs/real_logs.md, "Branch and bound over rotation groups (session 13, bnb)"):
    over the rotations within ``delta`` of a group's middle one a point at range ``r`` moves by at most the chord
    ``r delta``, so the block maxima of a coarser level, shifted to centre the block's footprint, at the middle
    rotation's points bound every rotation of the group (:func:`_group_bound`), and the prior's bound is taken
    over the group's rotations (:func:`_group_prior`). A popped group is split into its translations while the
    groups' reach stays within the smaller blocks' margin, else into two halves (into its rotations once it has
    :data:`GROUP_WHOLE` or fewer); a rotation's points are placed only when a group centred on it, or a leaf, is
    first reached. Windows of 361 rotations open about a third of the nodes they open one rotation at a time,
    and the best pose is the same: each bound is an upper bound of every pose below it. Only between two poses of
    exactly the same score can the other order of the pops take the other one; on every search of the Intel and
    acapulco logs the pose and score are those of the search one rotation at a time, and the SLAM poses of all
    seven shared logs are the same.

    Returns
    -------
    (pose, score)
        As :func:`correlative_match` (``cfg.min_score`` keeps the prediction).
    """
    pose = np.asarray(pose, dtype=np.float64)
    prepared = _search_points(points_xy, weights, cfg)
    if prepared is None:
        return pose, 0.0
    pts, w = prepared
    if pyramid.levels.shape[0] < 2:
        raise ValueError("pyramid_match: the pyramid needs at least one level above the field")
    across = cfg.prior_sigma_m if across_sigma_m is None else min(float(across_sigma_m), cfg.prior_sigma_m)
    behind = cfg.prior_sigma_m if behind_sigma_m is None else float(behind_sigma_m)
    res = pyramid.resolution
    n, m, step, thetas, base_x, base_y = _window(pose, cfg, res, pyramid.origin)
    score, k, i, j = _best_first(
        pyramid.levels,
        pts[:, 0].copy(),
        pts[:, 1].copy(),
        w,
        int(np.count_nonzero(w > 0.0)),
        thetas,
        base_x,
        base_y,
        res,
        n,
        m,
        step,
        1.0 / cfg.prior_sigma_m**2,
        1.0 / math.radians(cfg.prior_sigma_deg) ** 2,
        1.0 / across**2,
        math.cos(pose[2]),
        math.sin(pose[2]),
        np.zeros(5) if arc is None else np.asarray(arc, dtype=np.float64),
        1.0 / behind**2,
        *_free_lookup(pyramid, free, free_weight),
        _group_range(pts, w),
        GROUP_REACH_START,
        GROUP_REACH_SPLIT,
        GROUP_WHOLE,
        GROUP_LOWEST_LEVEL,
        GROUP_MIN_ROTATIONS,
        GROUP_START_BELOW_TOP,
    )
    if score < cfg.min_score:
        return pose, float(score)
    return _window_pose(pose, res, n, thetas, k, i, j), float(score)


@dataclass
class FreeSpace:
    """The evidence that each cell is free, from the beams of a map's scans (:func:`cast_free_space`).

    ``E[r, c] = 1 - exp(-n)`` for a cell crossed by ``n`` beams' free stretches (each beam one
    independent observation); 0 where no beam passed (unknown). Cell ``(r, c)`` is the lattice
    cell ``(cell0[0] + c, cell0[1] + r)`` of the grids every field shares (corner at ``cell * res``).
    """

    E: NDArray[np.float32]  # (H, W) in [0, 1)
    cell0: tuple[int, int]  # lattice (column, row) of cell (0, 0)
    resolution: float  # m per cell


def cast_free_space(
    free: FreeSpace | None,
    pose: NDArray[np.float64],
    points_xy: NDArray[np.float64],
    clearance_m: float,
    resolution: float,
) -> FreeSpace:
    """``free`` (or a new grid) with the free stretches of one scan's beams added: the sensor at ``pose``, the
    returns ``points_xy`` (robot frame).

    A return is the first surface along its beam, so the beam's stretch from the sensor to
    ``clearance_m`` short of the return is free (the clearance keeps the range noise and the
    field's blur out of it). Each cell the stretch crosses (sampled every half cell) gets one more
    observation: ``E <- 1 - (1 - E) exp(-1)``.
    The grid grows, by whole cells of the lattice, to hold every stretch.
    """
    pts = np.asarray(points_xy, dtype=np.float64)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    res = float(resolution)
    r = np.hypot(pts[:, 0], pts[:, 1])
    pts = pts[r > clearance_m]
    if free is None:
        free = FreeSpace(np.zeros((1, 1), np.float32), (math.floor(pose[0] / res), math.floor(pose[1] / res)), res)
    if pts.shape[0] == 0:
        return free
    c, s = math.cos(pose[2]), math.sin(pose[2])
    ex = np.concatenate([[pose[0]], pose[0] + c * pts[:, 0] - s * pts[:, 1]])
    ey = np.concatenate([[pose[1]], pose[1] + s * pts[:, 0] + c * pts[:, 1]])
    i0, j0 = math.floor(ex.min() / res) - 1, math.floor(ey.min() / res) - 1
    i1, j1 = math.floor(ex.max() / res) + 2, math.floor(ey.max() / res) + 2
    H, W = free.E.shape
    fi, fj = free.cell0
    if i0 < fi or j0 < fj or i1 > fi + W or j1 > fj + H:
        # grown with room on every side it grew to (a submap's scans move on): as much again as the scan's extent
        mi, mj = i1 - i0, j1 - j0
        ni0 = min(fi, i0 - mi) if i0 < fi else fi
        nj0 = min(fj, j0 - mj) if j0 < fj else fj
        ni1 = max(fi + W, i1 + mi) if i1 > fi + W else fi + W
        nj1 = max(fj + H, j1 + mj) if j1 > fj + H else fj + H
        E = np.zeros((nj1 - nj0, ni1 - ni0), np.float32)
        E[fj - nj0 : fj - nj0 + H, fi - ni0 : fi - ni0 + W] = free.E
        free = FreeSpace(E, (ni0, nj0), res)
    _cast_free(
        free.E,
        np.ascontiguousarray(pts[:, 0]),
        np.ascontiguousarray(pts[:, 1]),
        float(pose[0]),
        float(pose[1]),
        float(pose[2]),
        res,
        free.cell0[0],
        free.cell0[1],
        float(clearance_m),
        0.5 * res,
    )
    return free


@njit(cache=True)
def _cast_free(E, px, py, x0, y0, theta, res, ci, cj, clearance, dt):  # pragma: no cover - compiled
    # one more observation in every cell each beam's free stretch crosses (once per beam and cell)
    H, W = E.shape
    keep = math.exp(-1.0)
    c, s = math.cos(theta), math.sin(theta)
    for b in range(px.shape[0]):
        r = math.sqrt(px[b] * px[b] + py[b] * py[b])
        dx = (c * px[b] - s * py[b]) / r
        dy = (s * px[b] + c * py[b]) / r
        steps = math.floor((r - clearance) / dt)
        last_r, last_c = -1, -1
        for q in range(steps + 1):
            t = q * dt
            col = math.floor((x0 + t * dx) / res) - ci
            row = math.floor((y0 + t * dy) / res) - cj
            if row == last_r and col == last_c:
                continue
            last_r, last_c = row, col
            if 0 <= row < H and 0 <= col < W:
                E[row, col] = 1.0 - (1.0 - E[row, col]) * keep


_NO_FREE = np.zeros((1, 1), dtype=np.float32)  # the unused free-space grid of _best_first


def _free_lookup(
    pyramid: FieldPyramid, free: FreeSpace | None, weight: float
) -> tuple[NDArray[np.float32], int, int, float]:
    """The free-space grid for :func:`_best_first`, the offset of its cells from the pyramid's level 0 (columns,
    rows) and its weight; weight 0 without one."""
    if free is None or weight <= 0.0:
        return _NO_FREE, 0, 0, 0.0
    if abs(free.resolution - pyramid.resolution) > 1e-12 * pyramid.resolution:
        raise ValueError("pyramid_match: the free-space grid and the pyramid have different cells")
    pi = round(pyramid.origin[0] / pyramid.resolution)  # the lattice cell of level 0's cell (0, 0)
    pj = round(pyramid.origin[1] / pyramid.resolution)
    return free.E, pi - free.cell0[0], pj - free.cell0[1], float(weight)


@njit(cache=True)
def _free_sum(L, E, ix, iy, w, n_pos, i, j, di, dj):  # pragma: no cover - compiled
    # the weighted mean over the positive points (their weights sum to 1), shifted by (i, j) cells, of E (1 - L):
    # their free-space evidence
    H, W = L.shape
    HE, WE = E.shape
    total = 0.0
    for p in range(n_pos):
        r = iy[p] + j
        c = ix[p] + i
        re, ce = r + dj, c + di
        if 0 <= re < HE and 0 <= ce < WE:
            e = E[re, ce]
            if e > 0.0:
                v = L[r, c] if (0 <= r < H and 0 <= c < W) else 0.0
                total += w[p] * e * (1.0 - min(v, 1.0))
    return total


@njit(cache=True)
def _block_bound(G, ix, iy, w, n_pos, i, j):  # pragma: no cover - compiled
    # the weighted sum of G over the first n_pos points shifted by (i, j) cells
    return _continue_sum(G, ix, iy, w, 0, n_pos, i, j, 0.0)


@njit(cache=True)
def _continue_sum(G, ix, iy, w, lo, hi, i, j, total):  # pragma: no cover - compiled
    # total plus the weighted sum of G over the points lo..hi - 1 shifted by (i, j) cells, in order: the one
    # loop behind _sum and _block_bound, so a bound carried on from n_pos is the same sum term by term
    H, W = G.shape
    for p in range(lo, hi):
        r = iy[p] + j
        c = ix[p] + i
        if 0 <= r < H and 0 <= c < W:
            total += w[p] * G[r, c]
    return total


@njit(cache=True)
def _heap_push(hb, hn, size, b, k0, k1, h, i, j):  # pragma: no cover - compiled
    # a binary max-heap on hb (the bound) of nodes hn = (first rotation k0, last rotation k1, level h, block corner
    # i, j); returns the new size
    p = size
    while p > 0:
        q = (p - 1) >> 1
        if hb[q] >= b:
            break
        hb[p] = hb[q]
        for c in range(5):
            hn[p, c] = hn[q, c]
        p = q
    hb[p] = b
    hn[p, 0], hn[p, 1], hn[p, 2], hn[p, 3], hn[p, 4] = k0, k1, h, i, j
    return size + 1


@njit(cache=True)
def _heap_pop(hb, hn, size):  # pragma: no cover - compiled
    # removes the root (read by the caller); returns the new size
    size -= 1
    b = hb[size]
    k0, k1, h, i, j = hn[size, 0], hn[size, 1], hn[size, 2], hn[size, 3], hn[size, 4]
    p = 0
    while True:
        c = 2 * p + 1
        if c >= size:
            break
        if c + 1 < size and hb[c + 1] > hb[c]:
            c += 1
        if hb[c] <= b:
            break
        hb[p] = hb[c]
        for q in range(5):
            hn[p, q] = hn[c, q]
        p = c
    hb[p] = b
    hn[p, 0], hn[p, 1], hn[p, 2], hn[p, 3], hn[p, 4] = k0, k1, h, i, j
    return size


@njit(cache=True)
def _grow(hb, hn):  # pragma: no cover - compiled
    # the heap's arrays at twice their length
    n = hb.shape[0]
    return np.concatenate((hb, np.empty(n))), np.concatenate((hn, np.empty((n, 5), dtype=np.int64)))


@njit(cache=True)
def _reach(r, scale):  # pragma: no cover - compiled
    # cells a point at range r can move over a group's rotations: at most r * delta (the chord), scale = delta / res;
    # a floor of a coordinate that moves by d < s cells moves by at most s (1e-6 cells: the rounding of the poses)
    return math.floor(r * scale + 1e-6) + 1


@njit(cache=True)
def _group_bound(P, ix, iy, w, rr, n_pos, h, i, j, scale):  # pragma: no cover - compiled
    """An upper bound of the weighted sum of level 0 over the first ``n_pos`` points at every rotation of a group
    and every translation of the ``2^h`` block from ``(i, j)``; ``ix, iy`` the points' cells at the group's centre
    rotation, ``rr`` their ranges, ``scale`` the group's largest turn from its centre over the cell.

    At a rotation of the group a point at range ``r`` moves by at most ``d = r delta`` (the chord; ``d`` in cells),
    so its cell on each axis by at most ``s`` when ``d < s`` (a floor moves by at most ``floor(d) + 1``): over
    the group and the block it stays in the ``2^h + 2s`` cells from ``s`` before the block's, which a block of
    level ``g > h`` shifted by ``s = (2^g - 2^h) / 2`` holds. Each point takes the finest such level, or, past
    the top, the top level's blocks that tile them (a maximum over a larger set bounds one over a subset:
    Hess et al. 2016, Sec. V-C's precomputation grids)."""
    depth = P.shape[0] - 1
    H, W = P.shape[1], P.shape[2]
    side = 1 << h
    top = 1 << depth
    s1 = side >> 1
    lim = s1 - 1e-6  # the reach below which a point takes the next level (1e-6 cells: the rounding of the poses)
    G1 = P[h + 1]
    total = 0.0
    for p in range(n_pos):
        d = rr[p] * scale
        if d < lim:
            r = iy[p] + j - s1
            c = ix[p] + i - s1
            if 0 <= r < H and 0 <= c < W:
                total += w[p] * G1[r, c]
            continue
        g = h + 1
        s = s1
        while d >= s - 1e-6 and g < depth:
            g += 1
            s = ((1 << g) - side) >> 1
        if d < s - 1e-6:
            r = iy[p] + j - s
            c = ix[p] + i - s
            if 0 <= r < H and 0 <= c < W:
                total += w[p] * P[g, r, c]
        else:
            # the top level's blocks over the 2^h + 2e cells from (i - e, j - e), e = floor(d) + 1; a block from
            # before the grid's first cell lies in its padding (zeros)
            e = math.floor(d + 1e-6) + 1
            n_t = (side + 2 * e + top - 1) // top
            v = 0.0
            for a in range(n_t):
                r = iy[p] + j - e + a * top
                if r < 0 or r >= H:
                    continue
                for b in range(n_t):
                    c = ix[p] + i - e + b * top
                    if 0 <= c < W:
                        v = max(v, P[depth, r, c])
            total += w[p] * v
    return total


@njit(cache=True)
def _group_prior(
    lo, up, lo2, up2, n, res, k0, k1, m, step, wr, tight, wt, wc, ch, sh, use_arc, arc, cv, sv
):  # pragma: no cover - compiled
    """An upper bound of the prior over the block of translation cells ``[lo, up] x [lo2, up2]`` and the rotations
    ``k0..k1`` (the prediction at cell ``n`` and rotation ``m``): :func:`_block_prior`'s at the group's rotation
    nearest the prediction's, and with the arc its bound over the chord directions of the group's turns.

    The arc term's chord direction is at half the turn, so over the group it lies within ``dphi``, a quarter of
    the group's turn, of the one at the group's middle. Rotating the chord by ``dphi`` moves the motion's
    offsets across and along it by at most ``|t| dphi``, ``|t|`` the motion's length (largest at a corner of
    the block: a norm is convex), so the term is at least the one of ``|across| - |t| dphi`` over
    ``|along| + |t| dphi`` at the middle (:func:`_arc_q_min`)."""
    dk = 0 if k0 <= m <= k1 else min(abs(k0 - m), abs(k1 - m))
    dr = dk * step
    rp = 0.5 * wr * dr * dr
    q = 0.0
    if tight:
        x0, x1, y0, y1 = (lo - n) * res, (up - n) * res, (lo2 - n) * res, (up2 - n) * res
        q = _box_prior_q(x0, x1, y0, y1, wt, wc, ch, sh, False, arc, 1.0, 0.0, cv, sv)
        if use_arc:
            phi = 0.5 * (arc[2] + (0.5 * (k0 + k1) - m) * step)
            dphi = 0.25 * (k1 - k0) * step * (1.0 + 1e-9) + 1e-12
            q += _arc_q_min(x0, x1, y0, y1, ch, sh, arc, math.cos(phi), math.sin(phi), cv, sv, dphi) * (1.0 - 1e-9)
        return math.exp(-rp - q)
    ex = 0.0 if lo <= n <= up else min(abs(lo - n), abs(up - n)) * res
    ey = 0.0 if lo2 <= n <= up2 else min(abs(lo2 - n), abs(up2 - n)) * res
    return math.exp(-rp - 0.5 * wt * (ex * ex + ey * ey))


@njit(cache=True)
def _arc_q_min(x0, x1, y0, y1, ch, sh, arc, cph, sph, cv, sv, dphi):  # pragma: no cover - compiled
    # a lower bound of the arc term 0.5 c^2 / (s0 + s1 |a|)^2 over the offsets [x0, x1] x [y0, y1] and the chord
    # directions within dphi of (cph, sph): the corners' extremes (c and a are affine in the offset, as in
    # _box_prior_q), each moved by |t| dphi
    cmin = np.inf
    amax = 0.0
    tmax = 0.0
    pos = False
    neg = False
    for corner in range(4):
        ox = x0 if corner & 1 == 0 else x1
        oy = y0 if corner & 2 == 0 else y1
        al = ch * ox + sh * oy
        ac = -sh * ox + ch * oy
        tx = arc[0] + cv * al - sv * ac
        ty = arc[1] + sv * al + cv * ac
        along = cph * tx + sph * ty
        across = -sph * tx + cph * ty
        pos |= across >= 0.0
        neg |= across <= 0.0
        cmin = min(cmin, abs(across))
        amax = max(amax, abs(along))
        tmax = max(tmax, math.sqrt(tx * tx + ty * ty))
    if pos and neg:
        return 0.0
    c = cmin - tmax * dphi
    if c <= 0.0:
        return 0.0
    sc = arc[3] + arc[4] * (amax + tmax * dphi)
    return 0.5 * c * c / (sc * sc)


@njit(cache=True)
def _edge_min(a, b, c, lo, hi):  # pragma: no cover - compiled
    # the minimum of the convex quadratic a t^2 + 2 b t + c over t in [lo, hi] (a > 0)
    t = min(max(-b / a, lo), hi)
    return (a * t + 2.0 * b) * t + c


@njit(cache=True)
def _block_prior(
    lo, up, lo2, up2, n, res, rp, tight, wt, wc, ch, sh, use_arc, arc, cph, sph, cv, sv
):  # pragma: no cover - compiled
    """An upper bound of the prior over the block of translation cells ``[lo, up] x [lo2, up2]`` (the
    prediction at cell ``n``, ``rp`` the rotation's exponent): :func:`_box_prior_q`'s bound when
    ``tight``, else the isotropic Gaussian at the block's nearest translation to the prediction."""
    if tight:
        q = _box_prior_q(
            (lo - n) * res,
            (up - n) * res,
            (lo2 - n) * res,
            (up2 - n) * res,
            wt,
            wc,
            ch,
            sh,
            use_arc,
            arc,
            cph,
            sph,
            cv,
            sv,
        )
        return math.exp(-rp - q)
    ex = 0.0 if lo <= n <= up else min(abs(lo - n), abs(up - n)) * res
    ey = 0.0 if lo2 <= n <= up2 else min(abs(lo2 - n), abs(up2 - n)) * res
    return math.exp(-rp - 0.5 * wt * (ex * ex + ey * ey))


@njit(cache=True)
def _box_prior_q(x0, x1, y0, y1, wt, wc, ch, sh, use_arc, arc, cph, sph, cv, sv):  # pragma: no cover - compiled
    """A lower bound of the translation prior's exponent ``q`` (the prior is ``exp(-q)``) over the offsets
    ``[x0, x1] x [y0, y1]`` (m) from the prediction: the anisotropic Gaussian's exact minimum over the box
    plus a lower bound of the arc term.

    The Gaussian part ``0.5 (wt al^2 + wc ac^2)`` (``al, ac``: the offset along and across the predicted
    heading) is convex: 0 when the box holds the prediction, else its minimum lies on one of the four
    edges, each a clamped one-dimensional quadratic. The arc term ``0.5 c^2 / (s0 + s1 |a|)^2`` is at
    least ``0.5 min c^2 / (s0 + s1 max |a|)^2`` over the box, and ``c`` and ``a`` are affine in the offset,
    so both extremes lie at the corners (0 for ``c`` when the corners' signs differ). A sum of lower
    bounds bounds the sum, so the block bound stays an upper bound of its translations' scores
    (Land and Doig 1960); a slack of 1e-9 relative keeps rounding from cutting an exact leaf.
    """
    q = 0.0
    if not (x0 <= 0.0 <= x1 and y0 <= 0.0 <= y1):
        # q(ox, oy) = 0.5 (A ox^2 + 2 B ox oy + C oy^2)
        A = wt * ch * ch + wc * sh * sh
        B = (wt - wc) * ch * sh
        C = wt * sh * sh + wc * ch * ch
        m = _edge_min(C, B * x0, A * x0 * x0, y0, y1)  # the edge ox = x0, over oy
        m = min(m, _edge_min(C, B * x1, A * x1 * x1, y0, y1))
        m = min(m, _edge_min(A, B * y0, C * y0 * y0, x0, x1))  # the edge oy = y0, over ox
        m = min(m, _edge_min(A, B * y1, C * y1 * y1, x0, x1))
        q = 0.5 * max(m, 0.0)
    if use_arc:  # the one chord direction (cph, sph): no spread of directions
        q += _arc_q_min(x0, x1, y0, y1, ch, sh, arc, cph, sph, cv, sv, 0.0)
    return q * (1.0 - 1e-9)


@njit(cache=True)
def _best_first(
    P,
    px,
    py,
    w,
    n_pos,
    thetas,
    base_x,
    base_y,
    res,
    n,
    m,
    step,
    wt,
    wr,
    wc,
    ch,
    sh0,
    arc,
    wb,
    E,
    di,
    dj,
    fw,
    rref,
    c_init,
    c_split,
    c_full,
    h_low,
    g_min,
    g_start,
):  # pragma: no cover - compiled
    depth = P.shape[0] - 1
    N = px.shape[0]
    K = thetas.shape[0]
    span = 2 * n + 1
    ix_all = np.empty((K, N), dtype=np.int32)  # 32 bits: half the memory traffic of the look-ups
    iy_all = np.empty((K, N), dtype=np.int32)
    rr = np.empty(n_pos)
    for p in range(n_pos):
        rr[p] = math.sqrt(px[p] * px[p] + py[p] * py[p])
    # the arc prior (arc[3] > 0): per rotation, the direction of the chord of the turn from the last pose
    use_arc = arc[3] > 0.0
    cph = np.empty(K)
    sph = np.empty(K)
    for k in range(K):
        phi = 0.5 * (arc[2] + (k - m) * step)
        cph[k] = math.cos(phi)
        sph[k] = math.sin(phi)
    cv, sv = math.cos(arc[2]), math.sin(arc[2])
    tight = use_arc or wc != wt or wb != wt
    wlo = min(wt, wb)
    # a rotation's points are placed when it is first reached: the positive ones (the bounds), the rest at a leaf
    placed = np.zeros(K, dtype=np.bool_)
    whole = np.zeros(K, dtype=np.bool_)
    # the start: groups of rotations on blocks of level h0, one below the top (whose blocks bound the groups)
    h0 = depth - 1 if depth >= 2 else depth
    grouped = h0 < depth and K >= g_min
    if grouped:
        h0 = max(depth - g_start, 1)  # the top blocks of 3.2 and 6.4 m bound almost every point by a value near 1
    side0 = 1 << h0
    nb = (span + side0 - 1) // side0
    half_g = 0
    if grouped:
        # the widest group whose turn moves a point at range rref by at most c_init times half a block
        while half_g < K and _reach(rref, (half_g + 1) * step * (1.0 + 1e-12) / res) <= c_init * (side0 >> 1):
            half_g += 1
    G = 2 * half_g + 1
    n_groups = (K + G - 1) // G
    cap = 4 * n_groups * nb * nb + 64
    hb = np.empty(cap)
    hn = np.empty((cap, 5), dtype=np.int64)
    size = 0
    for g in range(n_groups):
        k0, k1 = g * G, min(g * G + G - 1, K - 1)
        kc = (k0 + k1) >> 1
        if not placed[kc]:
            _cells_range(px, py, thetas[kc], base_x, base_y, res, ix_all[kc], iy_all[kc], 0, n_pos)
            placed[kc] = True
        scale = max(kc - k0, k1 - kc) * step * (1.0 + 1e-12) / res + 1e-12
        for a in range(nb):
            lo, up = a * side0, min(a * side0 + side0 - 1, span - 1)
            for b in range(nb):
                lo2, up2 = b * side0, min(b * side0 + side0 - 1, span - 1)
                prior = _group_prior(
                    lo, up, lo2, up2, n, res, k0, k1, m, step, wr, tight, wlo, wc, ch, sh0, use_arc, arc, cv, sv
                )
                if k0 == k1:
                    bnd = _block_bound(P[h0], ix_all[kc], iy_all[kc], w, n_pos, lo, lo2) * prior
                else:
                    bnd = _group_bound(P, ix_all[kc], iy_all[kc], w, rr, n_pos, h0, lo, lo2, scale) * prior
                size = _heap_push(hb, hn, size, bnd, k0, k1, h0, lo, lo2)
    # nothing scoring above 0: the prediction's cell
    best = 0.0
    bk, bi, bj = m, n, n
    while size > 0 and hb[0] > best:
        k0, k1, h, i0, j0 = hn[0, 0], hn[0, 1], hn[0, 2], hn[0, 3], hn[0, 4]
        size = _heap_pop(hb, hn, size)
        up0, uj0 = min(i0 + (1 << h) - 1, span - 1), min(j0 + (1 << h) - 1, span - 1)
        if k0 != k1:
            kc = (k0 + k1) >> 1
            scale = max(kc - k0, k1 - kc) * step * (1.0 + 1e-12) / res + 1e-12
            if h - 1 >= h_low and _reach(rref, scale) <= c_split * (1 << (h - 2)):
                # the group still bounds tightly on the blocks below: split the translations, keep the group
                half = 1 << (h - 1)
                for da in range(2):
                    i = i0 + da * half
                    if i >= span:
                        continue
                    up = min(i + half - 1, span - 1)
                    for db in range(2):
                        j = j0 + db * half
                        if j >= span:
                            continue
                        uj = min(j + half - 1, span - 1)
                        prior = _group_prior(
                            i, up, j, uj, n, res, k0, k1, m, step, wr, tight, wlo, wc, ch, sh0, use_arc, arc, cv, sv
                        )
                        bnd = _group_bound(P, ix_all[kc], iy_all[kc], w, rr, n_pos, h - 1, i, j, scale) * prior
                        if bnd > best:
                            if size == hb.shape[0]:
                                hb, hn = _grow(hb, hn)
                            size = _heap_push(hb, hn, size, bnd, k0, k1, h - 1, i, j)
                continue
            # split the rotations: in two halves, each on the same block, or a small group into its rotations
            mid = (k0 + k1) >> 1
            parts = 2 if k1 - k0 + 1 > c_full else k1 - k0 + 1
            for part in range(parts):
                if parts == 2:
                    g0, g1 = (k0, mid) if part == 0 else (mid + 1, k1)
                else:
                    g0 = g1 = k0 + part
                gc = (g0 + g1) >> 1
                if not placed[gc]:
                    _cells_range(px, py, thetas[gc], base_x, base_y, res, ix_all[gc], iy_all[gc], 0, n_pos)
                    placed[gc] = True
                prior = _group_prior(
                    i0, up0, j0, uj0, n, res, g0, g1, m, step, wr, tight, wlo, wc, ch, sh0, use_arc, arc, cv, sv
                )
                if g0 == g1:
                    bnd = _block_bound(P[h], ix_all[gc], iy_all[gc], w, n_pos, i0, j0) * prior
                else:
                    sc = max(gc - g0, g1 - gc) * step * (1.0 + 1e-12) / res + 1e-12
                    bnd = _group_bound(P, ix_all[gc], iy_all[gc], w, rr, n_pos, h, i0, j0, sc) * prior
                if bnd > best:
                    if size == hb.shape[0]:
                        hb, hn = _grow(hb, hn)
                    size = _heap_push(hb, hn, size, bnd, g0, g1, h, i0, j0)
            continue
        k = k0
        dr = (k - m) * step
        rp = 0.5 * wr * dr * dr
        half = 1 << (h - 1)
        for da in range(2):
            i = i0 + da * half
            if i >= span:
                continue
            up = min(i + half - 1, span - 1)
            for db in range(2):
                j = j0 + db * half
                if j >= span:
                    continue
                if h == 1:  # a single translation: its exact score, every point, the exact prior
                    ox, oy = (i - n) * res, (j - n) * res
                    al = ch * ox + sh0 * oy
                    ac = -sh0 * ox + ch * oy
                    q = rp + 0.5 * ((wt if al >= 0.0 else wb) * al * al + wc * ac * ac)
                    if use_arc:
                        # the motion from the last pose (its frame), split along and across the chord
                        tx = arc[0] + cv * al - sv * ac
                        ty = arc[1] + sv * al + cv * ac
                        along = cph[k] * tx + sph[k] * ty
                        across = -sph[k] * tx + cph[k] * ty
                        sc = arc[3] + arc[4] * abs(along)
                        q += 0.5 * across * across / (sc * sc)
                    prior = math.exp(-q)
                    # the positive points first: the negative ones only lower the sum, so a pose whose
                    # positive part does not beat the best is cut without them (the sum is the same one)
                    total = _block_bound(P[0], ix_all[k], iy_all[k], w, n_pos, i, j)
                    if total * prior > best:
                        if not whole[k]:
                            _cells_range(px, py, thetas[k], base_x, base_y, res, ix_all[k], iy_all[k], n_pos, N)
                            whole[k] = True
                        total = _continue_sum(P[0], ix_all[k], iy_all[k], w, n_pos, N, i, j, total)
                        if fw > 0.0 and total * prior > best:
                            # the share of returns the map's free space contradicts: only lowers the score (the bounds stay bounds)
                            total *= 1.0 - fw * _free_sum(P[0], E, ix_all[k], iy_all[k], w, n_pos, i, j, di, dj)
                        if total * prior > best:
                            best, bk, bi, bj = total * prior, k, i, j
                    continue
                uj = min(j + half - 1, span - 1)
                prior = _block_prior(
                    i, up, j, uj, n, res, rp, tight, wlo, wc, ch, sh0, use_arc, arc, cph[k], sph[k], cv, sv
                )
                bnd = _block_bound(P[h - 1], ix_all[k], iy_all[k], w, n_pos, i, j) * prior
                if bnd > best:
                    if size == hb.shape[0]:
                        hb, hn = _grow(hb, hn)
                    size = _heap_push(hb, hn, size, bnd, k, k, h - 1, i, j)
    return best, bk, bi, bj


drop_stale_kernels(__name__)  # cached kernels compile in other modules' kernels: mapping.core.jit_cache
