"""Coarse-to-fine alignment of a scan to the static point map, before the mapper's UKF step.

Used for real logs whose scans are far apart (the Intel log: 0.67 m and 22 deg between scans),
where the mapper's single association cut-off cannot both capture the prediction error and stay
precise. Point-to-point ICP (Besl and McKay 1992) on the mapper's own voxel point map, each step
the weighted least-squares rigid motion of Umeyama (1991), with a weak pull to the prediction.
No input/output happens here.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from mapping.core.errors import ConfigError
from mapping.core.se2 import align_se2, apply_transform
from mapping.estimation.correlative import CorrelativeConfig, correlative_match, likelihood_field
from mapping.estimation.point_map import PointMap, densified_scan_points
from mapping.estimation.scan_filter import ScanFilterConfig

__all__ = [
    "LocalMap",
    "PrealignConfig",
    "clip_increment",
    "correlative_start",
    "prealign",
    "scan_normals",
    "tukey_weights",
]


KERNELS = ("cut", "tukey")  # the association weights of PrealignConfig.kernel


@dataclass
class PrealignConfig:
    """The coarse-to-fine alignment of each scan to the static map before the mapper's step.

    The mapper associates each point with its nearest map point within one cut-off
    (``mapper.filter.max_correspondence``): a wide cut-off captures large prediction errors but
    lets wrong associations pull the match off; a narrow one is precise but has a narrow basin.
    This stage bridges the two: starting from the prediction, it tries ``headings_deg`` offsets,
    keeps the one with the most points within the first cut-off, then runs point-to-point ICP
    (:func:`align_se2`) with each cut-off of ``cutoffs_m`` in turn, ``iterations`` steps each
    and no early stop. With ``kernel="cut"`` each step pairs every point with its nearest map
    point within the cut-off, weight 1. With ``kernel="tukey"`` (the sparse profile,
    :func:`mapping.config.sparse_log`) it pairs it with its soft association target
    (:meth:`~mapping.estimation.point_map.PointMap.soft_nearest`: the nearest map points
    blended, so the target slides along a surface instead of jumping between map points) and
    weighs it by Tukey's biweight of its distance to the nearest map point at that cut-off
    (:func:`tukey_weights`): no association enters or leaves with a jump and the number of steps
    is fixed, so a last-bit change of the input (float32 ranges) changes the aligned pose by
    about as much, instead of flipping an association or an early stop (BENCHMARKS.md, "Where
    the float32 difference first grows"). On the dense CSAIL log the Tukey kernel loses the
    match (2.37 m mean to GMapping's best particle against 0.22 m with the cut), so the dense
    default keeps the cut.
    The increment from the previous estimate to the aligned pose becomes the motion input.
    Four anchor points 1 m around the robot, placed with the prediction, join every ICP step with
    a total weight of ``prior_weight`` times the points' summed weight: a weak pull towards the
    prediction that keeps the match from sliding along a featureless corridor. At the cut-offs up
    to ``point_to_line_m`` the steps minimise point-to-line distances instead (normals from the
    scan's beam neighbours, :func:`scan_normals`). With several ``forward_m`` / ``lateral_m``
    offsets or ``search_iterations`` > 0, every heading x forward x lateral candidate is first
    moved by that many coarse ICP steps and scored by its points within ``search_cutoff_m``.
    With ``correlative.enabled``, the start of the ICP is instead the best pose of an exhaustive
    correlative search of a window around the prediction (:func:`mapping.estimation.correlative.correlative_match`),
    for scans whose motion is unknown.
    """

    enabled: bool = True
    cutoffs_m: tuple[float, ...] = (1.0, 0.5, 0.25, 0.12)  # m, association cut-offs, coarse to fine
    iterations: int = 6  # ICP iterations per cut-off
    headings_deg: tuple[float, ...] = (0.0,)  # deg, heading offsets tried before ICP
    forward_m: tuple[float, ...] = (0.0,)  # m, offsets along the predicted heading tried before ICP
    lateral_m: tuple[float, ...] = (0.0,)  # m, offsets across it (each combined with every heading)
    search_iterations: int = 0  # coarse ICP iterations per candidate before scoring; 0: score as given
    search_cutoff_m: float = 0.25  # m; with search_iterations > 0, a candidate's score is its points this close
    min_points: int = 20  # fewer associated points: keep the prediction
    prior_weight: float = 0.1  # pull towards the prediction, as a fraction of the associated points
    point_to_line_m: float = 0.0  # m; cut-offs at or below this minimise point-to-line distances; 0: never
    correlative: CorrelativeConfig = field(default_factory=CorrelativeConfig)  # search before ICP (off)
    local_scans: int = 0  # >0: align to the points of the last this many scans (a local map); 0: the static map
    kernel: str = (
        "cut"  # "tukey": soft targets, Tukey weights; "cut": the nearest map point, weight 1 within the cut-off
    )

    def __post_init__(self) -> None:
        if not self.cutoffs_m or not all(math.isfinite(c) and c > 0.0 for c in self.cutoffs_m):
            raise ConfigError(f"prealign.cutoffs_m={self.cutoffs_m!r}: give one or more positive distances in m")
        if not 1 <= int(self.iterations) <= 50:
            raise ConfigError(f"prealign.iterations={self.iterations}: use 1..50 ICP iterations per cut-off")
        if not self.headings_deg or not all(math.isfinite(h) and abs(h) <= 180.0 for h in self.headings_deg):
            raise ConfigError(f"prealign.headings_deg={self.headings_deg!r}: give offsets in [-180, 180] deg")
        if not (math.isfinite(self.prior_weight) and self.prior_weight >= 0.0):
            raise ConfigError(f"prealign.prior_weight={self.prior_weight!r}: must be a finite number >= 0")
        offsets = (*self.forward_m, *self.lateral_m)
        if not self.forward_m or not self.lateral_m or not all(math.isfinite(v) and abs(v) <= 10.0 for v in offsets):
            raise ConfigError("prealign.forward_m and lateral_m: give one or more offsets in [-10, 10] m")
        if not 0 <= int(self.search_iterations) <= 50:
            raise ConfigError(f"prealign.search_iterations={self.search_iterations}: use 0..50")
        if not (math.isfinite(self.search_cutoff_m) and self.search_cutoff_m > 0.0):
            raise ConfigError(f"prealign.search_cutoff_m={self.search_cutoff_m!r}: give a positive distance in m")
        if not (math.isfinite(self.point_to_line_m) and self.point_to_line_m >= 0.0):
            raise ConfigError(f"prealign.point_to_line_m={self.point_to_line_m!r}: give metres >= 0 (0: off)")
        if int(self.min_points) < 3:
            raise ConfigError(f"prealign.min_points={self.min_points}: use at least 3 points")
        if self.kernel not in KERNELS:
            raise ConfigError(f"prealign.kernel={self.kernel!r}: choose one of {', '.join(KERNELS)}")
        if not 0 <= int(self.local_scans) <= 100_000:
            raise ConfigError(f"prealign.local_scans={self.local_scans}: use 0 (the static map) or a scan count")


def clip_increment(u: NDArray[np.float64], max_step_m: float, max_turn_deg: float) -> NDArray[np.float64]:
    """``u = (dx, dy, dtheta)`` with its length clipped to ``max_step_m`` and its turn to ``max_turn_deg``.

    Keeps a constant-velocity prediction from feeding on itself once scan matching has lost track.
    """
    out = np.array(u, dtype=np.float64)
    d = math.hypot(out[0], out[1])
    if d > max_step_m:
        out[:2] *= max_step_m / d
    limit = math.radians(max_turn_deg)
    out[2] = min(max(out[2], -limit), limit)
    return out


def prealign(point_map, pose: NDArray[np.float64], points_xy: NDArray[np.float64], cfg: PrealignConfig):
    """Align a scan's points (robot frame) to the static point map, starting from ``pose``.

    Returns ``(pose, associated)``: the aligned pose and the number of points within the last
    cut-off, or the input pose and 0 when too few points found a neighbour. See
    :class:`PrealignConfig`; each ICP step is the weighted least-squares rigid motion of the
    points and their soft targets (:func:`align_se2`; Besl and McKay, "A method for registration
    of 3-D shapes", IEEE TPAMI 14(2), 1992), an iteratively reweighted least-squares step of
    Tukey's biweight loss (Holland and Welsch 1977).
    """
    if points_xy.shape[0] < cfg.min_points or len(point_map) == 0:
        return pose, 0

    def world(x: NDArray[np.float64]) -> NDArray[np.float64]:
        c, s = math.cos(x[2]), math.sin(x[2])
        return np.column_stack(
            [x[0] + c * points_xy[:, 0] - s * points_xy[:, 1], x[1] + s * points_xy[:, 0] + c * points_xy[:, 1]]
        )

    c0, s0 = math.cos(pose[2]), math.sin(pose[2])
    if cfg.correlative.enabled:
        x = correlative_start(point_map, pose, points_xy, cfg.correlative)
    else:
        x = _offset_search(point_map, world, pose, cfg)
    anchors_robot = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    anchors_target = pose[:2] + anchors_robot @ np.array([[c0, s0], [-s0, c0]])
    n = 0
    normals = None
    for cut in cfg.cutoffs_m:
        for _ in range(int(cfg.iterations)):
            p = world(x)
            if cfg.kernel == "tukey":
                q, d = point_map.soft_nearest(p, cut)
            else:
                idx, d = point_map.nearest(p, cut)
                q = point_map.means(np.maximum(idx, 0))
            ok = np.isfinite(d)
            n = int(np.count_nonzero(ok))
            if n < cfg.min_points:
                return pose, 0
            wp = tukey_weights(d[ok], cut) if cfg.kernel == "tukey" else np.ones(n)
            c, s = math.cos(x[2]), math.sin(x[2])
            anchors = x[:2] + anchors_robot @ np.array([[c, s], [-s, c]])
            w = np.concatenate([wp, np.full(4, cfg.prior_weight * float(wp.sum()) / 4.0)])
            if cut <= cfg.point_to_line_m:
                if normals is None:
                    normals = scan_normals(points_xy)
                nw = normals[ok] @ np.array([[c, s], [-s, c]])  # normals in the world frame
                T = _point_to_line_step(x, p[ok], q[ok], nw, anchors, anchors_target, wp, w[-1])
            else:
                T = align_se2(np.vstack([p[ok], anchors]), np.vstack([q[ok], anchors_target]), w)
            x = apply_transform(T, x[None])[0]
    return x, n


def tukey_weights(d: NDArray[np.float64], c: float) -> NDArray[np.float64]:
    """Tukey's biweight ``(1 - (d / c)^2)^2`` of distances ``d`` below ``c``, 0 beyond (Beaton and Tukey 1974).

    The weight of an association falls smoothly to zero at the cut-off ``c``, so a point that
    crosses it changes the fit by nothing rather than by a whole point.
    """
    t = np.minimum((d / c) ** 2, 1.0)
    return (1.0 - t) ** 2


def _offset_search(point_map, world, pose: NDArray[np.float64], cfg: PrealignConfig) -> NDArray[np.float64]:
    """The best of the ``headings_deg`` x ``forward_m`` x ``lateral_m`` candidates around ``pose``.

    Without ``search_iterations`` a candidate scores its points within the first cut-off; with
    them, it is first moved by :func:`_coarse_fit`. Ties keep the earlier candidate.
    """
    best, best_score = pose, (-1, 0.0)
    c0, s0 = math.cos(pose[2]), math.sin(pose[2])
    for offset in cfg.headings_deg:
        for fwd in cfg.forward_m:
            for lat in cfg.lateral_m:
                x = np.array(
                    [pose[0] + c0 * fwd - s0 * lat, pose[1] + s0 * fwd + c0 * lat, pose[2] + math.radians(offset)]
                )
                if cfg.search_iterations <= 0:
                    idx, _ = point_map.nearest(world(x), cfg.cutoffs_m[0])
                    score = (int(np.count_nonzero(idx >= 0)), 0.0)
                else:
                    x, score = _coarse_fit(point_map, world, x, cfg)
                if score > best_score:
                    best, best_score = x, score
    return best


def correlative_start(
    point_map, pose: NDArray[np.float64], points_xy: NDArray[np.float64], cfg: CorrelativeConfig
) -> NDArray[np.float64]:
    """The best pose of the correlative search around ``pose``, on a field of the map near the robot.

    The field covers the map points within reach of the search: the farthest scan point used
    (at most ``cfg.max_range_m``) plus the window and the field's 3 sigma, around ``pose``.
    """
    r = np.hypot(points_xy[:, 0], points_xy[:, 1])
    keep = np.isfinite(r) & (r <= cfg.max_range_m)
    if np.count_nonzero(keep) < 3:
        return pose
    res = cfg.resolution_m
    margin = 3.0 * cfg.sigma_m + 2.0 * res  # the field is zero farther than 3 sigma from a map point
    reach = float(r[keep].max()) + cfg.linear_window_m + margin
    m = point_map.points()
    lo, hi = pose[:2] - reach, pose[:2] + reach
    m = m[np.all((m >= lo) & (m <= hi), axis=1)]
    if m.shape[0]:  # cut the field to the points' extent, on the same cells
        lo = lo + np.floor(np.maximum(m.min(axis=0) - margin - lo, 0.0) / res) * res
        hi = np.minimum(hi, m.max(axis=0) + margin)
    field_ = likelihood_field(m, (lo[0], lo[1], hi[0], hi[1]), cfg.resolution_m, cfg.sigma_m, cfg.coarse_factor)
    out, _ = correlative_match(field_, pose, points_xy[keep], cfg)
    return out


def _coarse_fit(point_map, world, x: NDArray[np.float64], cfg: PrealignConfig):
    """``search_iterations`` ICP steps at the coarsest cut-off from candidate ``x``, without the prior.

    Returns the moved candidate and its score: (points within ``search_cutoff_m``, minus their
    mean distance), higher is better.
    """
    for _ in range(int(cfg.search_iterations)):
        p = world(x)
        idx, _ = point_map.nearest(p, cfg.cutoffs_m[0])
        ok = idx >= 0
        if np.count_nonzero(ok) < cfg.min_points:
            break
        x = apply_transform(align_se2(p[ok], point_map.means(idx[ok])), x[None])[0]
    _, d = point_map.nearest(world(x), cfg.search_cutoff_m)
    near = np.isfinite(d)
    n = int(np.count_nonzero(near))
    return x, (n, -float(d[near].mean()) if n else 0.0)


def scan_normals(points_xy: NDArray[np.float64], max_gap_m: float = 0.3) -> NDArray[np.float64]:
    """Unit normals ``(N, 2)`` of a scan's points (beam order) from their two neighbours; NaN where none.

    The normal of point i is perpendicular to ``p[i+1] - p[i-1]``, when both neighbours lie
    within ``max_gap_m`` of it (one surface).
    """
    normals = np.full_like(points_xy, np.nan)
    if points_xy.shape[0] < 3:
        return normals
    prev, nxt, mid = points_xy[:-2], points_xy[2:], points_xy[1:-1]
    t = nxt - prev
    ok = (np.hypot(*(nxt - mid).T) < max_gap_m) & (np.hypot(*(mid - prev).T) < max_gap_m)
    length = np.hypot(*t.T)
    ok &= length > 1e-9
    normals[1:-1][ok] = np.column_stack([-t[ok, 1], t[ok, 0]]) / length[ok, None]
    return normals


def _point_to_line_step(x, p, q, nw, anchors, anchors_target, wp, anchor_w: float) -> NDArray[np.float64]:
    """One Gauss-Newton step of point-to-line ICP (Chen and Medioni 1992; Censi 2008, in 2D).

    Minimises sum w_i (n.(p' - q))^2 over the points with a normal (the others count both axes),
    ``w_i`` the points' weights ``wp``, plus the anchors' point-to-point terms of weight ``anchor_w``, for a small rotation
    ``dtheta`` about the robot's position and a translation ``d``; returns the world-frame rigid
    motion of the step.
    """
    v = p - x[:2]
    perp = np.column_stack([-v[:, 1], v[:, 0]])
    has = np.all(np.isfinite(nw), axis=1)
    rows = [np.column_stack([nw[has], np.sum(nw[has] * perp[has], axis=1)])]
    rhs = [-np.sum(nw[has] * (p[has] - q[has]), axis=1)]
    wts = [wp[has]]
    for extra, target, wt in ((p[~has], q[~has], wp[~has]), (anchors, anchors_target, anchor_w)):
        va = extra - x[:2]
        for axis in (0, 1):
            e = np.zeros((extra.shape[0], 2))
            e[:, axis] = 1.0
            rows.append(np.column_stack([e, -va[:, 1] if axis == 0 else va[:, 0]]))
            rhs.append(-(extra[:, axis] - target[:, axis]))
            wts.append(np.broadcast_to(wt, (extra.shape[0],)))
    A, b, w = np.vstack(rows), np.concatenate(rhs), np.concatenate(wts)
    H = (A * w[:, None]).T @ A + 1e-9 * np.eye(3)
    d = np.linalg.solve(H, (A * w[:, None]).T @ b)
    c, s = math.cos(d[2]), math.sin(d[2])
    # rotation dtheta about x[:2], then translation d: as a world-frame motion (t, dtheta)
    t = x[:2] + d[:2] - np.array([[c, -s], [s, c]]) @ x[:2]
    return np.array([t[0], t[1], d[2]])


class LocalMap:
    """The points of the recent scans placed with their estimates: the target of a local pre-alignment.

    Like KISS-ICP's local map: once the trajectory has drifted, a place seen again holds two
    copies of its walls in the static map, and a scan matched to both is pulled between them; a
    map of the recent scans alone holds one. Points are densified along surfaces as the static
    map's (:func:`mapping.estimation.point_map.densified_scan_points`).
    """

    def __init__(self, n: int, config: ScanFilterConfig) -> None:
        self.config = config
        self.scans: deque[NDArray[np.float64]] = deque(maxlen=int(n))

    def add(self, pose, ranges, angles, mask) -> None:
        """Add a scan's ``mask`` returns, seen from ``pose``."""
        self.scans.append(densified_scan_points(pose, ranges, angles, mask, self.config))

    def point_map(self):
        """A :class:`~mapping.estimation.point_map.PointMap` of the stored points (the static map's voxel)."""
        pts = np.vstack(self.scans) if self.scans else np.zeros((0, 2))
        v = self.config.voxel_size
        lo = pts.min(axis=0) - 2 * v if len(pts) else np.zeros(2)
        hi = pts.max(axis=0) + 2 * v if len(pts) else np.ones(2)
        point_map = PointMap((lo[0], hi[0], lo[1], hi[1]), v)
        point_map.insert(pts)
        return point_map
