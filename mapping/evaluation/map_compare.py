"""Comparing a constructed occupancy map with the true floor plan (no input/output).

The constructed map is resampled onto the true map's grid (nearest cell, then every constructed
occupied cell is also splatted onto the true cell holding its centre, so a thin wall of a finer
map survives), optionally after a rigid registration. Wall metrics use distance transforms
(OpenCV's exact Euclidean transform, ``cv2.DIST_MASK_PRECISE``) measured between cell centres in
the true map's cells:

- precision: constructed occupied cells within ``tolerance_cells`` of a true wall, over all
  constructed occupied cells; recall: true wall cells within tolerance of a constructed wall,
  over the true wall cells (only those inside ``observed`` when given); F1 their harmonic mean
  (the tolerance-matched boundary F-measure of Martin, Fowlkes and Malik, PAMI 2004);
- coverage: recall against all true walls;
- IoU of the occupied cells (exact cells, no tolerance);
- chamfer distance between the two sets of wall cell centres (metres, exact nearest neighbours,
  :func:`nearest_distances`);
- ghost cells: constructed occupied cells farther than the tolerance from any true wall and lying
  in true free space -- what a mover that entered the map leaves behind;
- unexplored fraction: true free cells that the constructed map leaves unknown.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np
from numba import njit
from numpy.typing import NDArray

from floorplans.floorplan import OCCUPIED, UNKNOWN, Floorplan
from mapping.core.errors import ConfigError, DataFormatError
from mapping.core.jit_cache import drop_stale_kernels

# Colours of comparison_image (RGB), in drawing order (later entries win).
LEGEND: dict[str, tuple[int, int, int]] = {
    "outside the true map (true unknown)": (96, 96, 96),
    "true free space, unknown in the constructed map": (200, 200, 200),
    "true free space, free in the constructed map": (255, 255, 255),
    "missed wall (true wall, no constructed wall within tolerance)": (220, 40, 40),
    "wall interior (true wall deeper than the tolerance from free space: no lidar sees it)": (95, 105, 150),
    "matched wall (within tolerance of both maps)": (0, 150, 0),
    "spurious wall outside true free space": (255, 150, 0),
    "ghost (constructed wall in true free space, beyond tolerance)": (200, 0, 200),
}

# Short names of the LEGEND entries, for a legend drawn beside the image (same order).
LEGEND_SHORT: dict[str, str] = dict(
    zip(
        LEGEND,
        (
            "outside the plan",
            "free, unexplored",
            "free, mapped",
            "missed wall",
            "wall interior",
            "matched wall",
            "wall off free space",
            "ghost",
        ),
        strict=True,
    )
)

# rotations tried before ICP, smallest first so that ties (symmetric rooms) keep the smaller motion
_COARSE_ROTATIONS_DEG = sorted(np.arange(-10.0, 10.01, 2.0), key=abs)
_COARSE_SHIFT_M = 1.0  # half-width of the square of translations tried before ICP
_MAX_COARSE_POINTS = 1000


@dataclass
class MapComparison:
    """Scores of a constructed map against the true one (see the module docstring)."""

    precision: float  # fraction of constructed wall cells near a true wall
    recall: float  # fraction of (observed) true wall cells near a constructed wall
    f1: float  # harmonic mean of precision and recall
    coverage: float  # fraction of all true wall cells near a constructed wall
    iou: float  # intersection over union of the occupied cells
    chamfer_mean_m: float  # m; mean of the two directed mean nearest-wall distances
    chamfer_p95_m: float  # m; 95th percentile of the nearest-wall distances, both directions pooled
    chamfer_constructed_to_true_m: float  # m; mean distance of constructed walls to the true ones
    chamfer_true_to_constructed_m: float  # m; mean distance of (observed) true walls to constructed ones
    ghost_cells: int  # constructed walls in true free space, beyond tolerance
    ghost_area_m2: float  # m^2; ghost_cells times the cell area
    unexplored_fraction: float  # fraction of true free cells unknown in the constructed map
    constructed_wall_cells: int  # occupied cells of the resampled constructed map
    true_wall_cells: int  # occupied cells of the true map
    tolerance_cells: float  # cells of the true map
    resolution: float  # m; cell size of the true map, the comparison grid
    aligned: bool  # whether a registration was run
    transform: tuple[float, float, float] = (0.0, 0.0, 0.0)  # (dx m, dy m, dtheta rad): constructed -> true
    icp_fitness: float = math.nan  # fraction of source points with a correspondence (aligned only)
    icp_rmse_m: float = math.nan  # m; RMS of the ICP correspondences (aligned only)
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        """A JSON-ready dict; NaN and infinite values become None."""
        out = asdict(self)
        for key, value in out.items():
            if isinstance(value, float) and not math.isfinite(value):
                out[key] = None
        out["transform"] = list(self.transform)
        return out


# ---------------------------------------------------------------------- public API
def compare_maps(
    constructed: Floorplan,
    true: Floorplan,
    tolerance_cells: float = 2,
    observed: NDArray[np.bool_] | None = None,
    align: bool = False,
) -> MapComparison:
    """Score a constructed map against the true floor plan.

    Parameters
    ----------
    constructed
        The map built by the mapper (any resolution and origin).
    true
        The ground-truth plan; its grid is the comparison grid.
    tolerance_cells
        Distance, in cells of ``true``, within which a wall counts as matched (>= 0).
    observed
        Optional ``(H, W)`` bool mask on ``true``'s grid (row 0 at the bottom) of the cells the
        sensor saw; recall and the true-to-constructed chamfer then only count true walls in it.
    align
        Register the constructed wall points onto the true ones first (a coarse search over
        rotations and translations, then open3d point-to-point ICP) instead of trusting the
        origins.

    Returns
    -------
    MapComparison
    """
    tol = _check_tolerance(tolerance_cells)
    obs = _check_observed(observed, true)
    notes: list[str] = []
    fitness = rmse = math.nan
    transform = (0.0, 0.0, 0.0)
    if align:
        transform, fitness, rmse = register_walls(constructed, true, tol)
    state = _ComparisonState(constructed, true, tol, transform)

    C, T = state.C, state.T
    n_c, n_t = int(C.sum()), int(T.sum())
    if n_c == 0:
        notes.append("the constructed map has no occupied cells")
    outside = int((~true.in_bounds(true.world_to_cell(state.con_points))).sum())
    if outside:
        notes.append(f"{outside} constructed wall cells lie outside the true map and are not scored")
    near_true = state.d_true <= tol
    near_con = state.d_con <= tol
    precision = _ratio((C & near_true).sum(), n_c)
    T_obs = T if obs is None else T & obs
    recall = _ratio((T_obs & near_con).sum(), T_obs.sum())
    coverage = _ratio((T & near_con).sum(), n_t)
    f1 = 0.0 if precision + recall == 0 else 2.0 * precision * recall / (precision + recall)
    iou = _ratio((C & T).sum(), (C | T).sum())
    ghost = int(state.ghost.sum())
    true_free = true.free
    unexplored = _ratio((true_free & (state.con == UNKNOWN)).sum(), true_free.sum())

    true_pts = true.cell_to_world(np.argwhere(T_obs)[:, ::-1])
    c2t, t2c = _directed_distances(state.con_points, true_pts)
    pooled = np.concatenate([c2t, t2c])
    both = len(c2t) > 0 and len(t2c) > 0
    return MapComparison(
        precision=precision,
        recall=recall,
        f1=f1,
        coverage=coverage,
        iou=iou,
        chamfer_mean_m=0.5 * (float(c2t.mean()) + float(t2c.mean())) if both else math.nan,
        chamfer_p95_m=float(np.percentile(pooled, 95)) if both else math.nan,
        chamfer_constructed_to_true_m=float(c2t.mean()) if both else math.nan,
        chamfer_true_to_constructed_m=float(t2c.mean()) if both else math.nan,
        ghost_cells=ghost,
        ghost_area_m2=ghost * true.resolution**2,
        unexplored_fraction=unexplored,
        constructed_wall_cells=n_c,
        true_wall_cells=n_t,
        tolerance_cells=tol,
        resolution=true.resolution,
        aligned=bool(align),
        transform=transform,
        icp_fitness=fitness,
        icp_rmse_m=rmse,
        notes=notes,
    )


def comparison_image(
    constructed: Floorplan,
    true: Floorplan,
    tolerance_cells: float = 2,
    transform: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> NDArray[np.uint8]:
    """A colour-coded ``(H, W, 3)`` uint8 RGB picture of the comparison on ``true``'s grid.

    The image is top row first (the top of the map at the top, as in image files). Colours are in
    :data:`LEGEND`: matched walls green, missed true walls red, ghosts magenta, constructed walls
    off true free space orange, free space white, true free space still unknown light grey,
    outside the true map dark grey. The inside of a solid obstacle (a true wall cell more than
    ``tolerance_cells + 1`` cells from true free space, with no constructed wall near it) is drawn
    near-black as "wall interior": a lidar only ever sees a wall's surface, so those cells are not
    a failure of the map. ``transform`` (constructed -> true, as found by
    ``compare_maps(..., align=True).transform``) is applied first.
    """
    tol = _check_tolerance(tolerance_cells)
    state = _ComparisonState(constructed, true, tol, transform)
    C, T = state.C, state.T
    near_true = state.d_true <= tol
    near_con = state.d_con <= tol
    # a surface wall cell is 1 cell from free space; a constructed wall on the surface matches
    # true cells up to tol + 1 cells deep
    interior = T & ~near_con & (_distance_to(true.free) > tol + 1.0)
    layers = (
        true.unknown,
        true.free & (state.con == UNKNOWN),
        true.free & (state.con != UNKNOWN),
        T & ~near_con & ~interior,
        interior,
        (C & near_true) | (T & near_con),
        C & ~near_true & ~true.free,
        state.ghost,
    )
    img = np.zeros((*true.occupancy.shape, 3), dtype=np.uint8)
    for mask, colour in zip(layers, LEGEND.values(), strict=True):
        img[mask] = colour
    return np.ascontiguousarray(img[::-1])


def register_walls(
    constructed: Floorplan, true: Floorplan, tolerance_cells: float = 2
) -> tuple[tuple[float, float, float], float, float]:
    """Rigid transform taking the constructed map's walls onto the true ones.

    A coarse search (:func:`_coarse_alignment`: rotations of +-10 deg, translations of +-1 m
    around zero and around the centroid difference, then a finer local search) scores candidates
    by the mean capped distance of up to 1000 moved wall points to the true walls; open3d point-to-point ICP (Besl and McKay, PAMI 1992) on 2D points with z = 0
    then refines the best candidate, with correspondences up to ``max(3, tolerance + 1)`` cells and
    then 1.5 cells.

    Returns
    -------
    transform
        ``(dx, dy, dtheta)``: a constructed point ``p`` maps to ``R(dtheta) p + (dx, dy)``.
    fitness
        Fraction of constructed wall points with a correspondence in the final ICP.
    rmse
        RMS distance of those correspondences, metres.
    """
    import open3d as o3d

    src = constructed.cell_to_world(np.argwhere(constructed.occupied)[:, ::-1])
    dst = true.cell_to_world(np.argwhere(true.occupied)[:, ::-1])
    if len(src) < 3 or len(dst) < 3:
        raise DataFormatError(
            f"cannot align: the constructed map has {len(src)} and the true map {len(dst)} wall cells; need 3 or more"
        )
    init = _coarse_alignment(src, true)
    reg = o3d.pipelines.registration
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.column_stack([src, np.zeros(len(src))])))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.column_stack([dst, np.zeros(len(dst))])))
    M = _se2_matrix(*init)
    res = true.resolution
    result = None
    for max_dist in (max(3.0, tolerance_cells + 1.0) * res, 1.5 * res):
        result = reg.registration_icp(
            source,
            target,
            max_dist,
            M,
            reg.TransformationEstimationPointToPoint(),
            reg.ICPConvergenceCriteria(max_iteration=50),
        )
        if result.fitness > 0.0:
            M = np.asarray(result.transformation)
    yaw = math.atan2(M[1, 0], M[0, 0])
    transform = (float(M[0, 3]), float(M[1, 3]), yaw)
    assert result is not None
    return transform, float(result.fitness), float(result.inlier_rmse)


# ---------------------------------------------------------------------- internals
class _ComparisonState:
    """The constructed map on the true grid and the two wall distance transforms (in true cells)."""

    def __init__(
        self, constructed: Floorplan, true: Floorplan, tol: float, transform: tuple[float, float, float]
    ) -> None:
        self.con, self.con_points = _resample(constructed, true, transform)
        self.C = self.con == OCCUPIED
        self.T = true.occupied
        self.d_true = _distance_to(self.T)
        self.d_con = _distance_to(self.C)
        self.ghost = self.C & (self.d_true > tol) & true.free


def _check_tolerance(tolerance_cells: float) -> float:
    tol = float(tolerance_cells)
    if not (math.isfinite(tol) and tol >= 0.0):
        raise ConfigError(f"tolerance_cells = {tolerance_cells!r}: must be a finite number of cells >= 0")
    return tol


def _check_observed(observed: NDArray[np.bool_] | None, true: Floorplan) -> NDArray[np.bool_] | None:
    if observed is None:
        return None
    obs = np.asarray(observed)
    if obs.shape != true.occupancy.shape:
        raise DataFormatError(
            f"the observed mask has shape {obs.shape} but the true map {true.occupancy.shape}; give a mask on the true grid"
        )
    return obs.astype(bool)


def _ratio(num: float, den: float) -> float:
    return float(num) / float(den) if den > 0 else 0.0


def _distance_to(mask: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Euclidean distance, in cells, from every cell centre to the nearest True cell centre (inf if none)."""
    if not mask.any():
        return np.full(mask.shape, np.inf)
    src = np.where(mask, 0, 1).astype(np.uint8)
    return cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float64)


def _rotation(theta: float) -> NDArray[np.float64]:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _se2_matrix(dx: float, dy: float, theta: float) -> NDArray[np.float64]:
    M = np.eye(4)
    M[:2, :2] = _rotation(theta)
    M[:2, 3] = (dx, dy)
    return M


def _resample(
    constructed: Floorplan, true: Floorplan, transform: tuple[float, float, float]
) -> tuple[NDArray[np.int8], NDArray[np.float64]]:
    """The constructed map on the true grid, and its wall cell centres in the true frame.

    Each true cell takes the value of the constructed cell under its centre (inverse-transformed);
    then each constructed occupied cell marks the true cell under its transformed centre occupied.
    """
    dx, dy, theta = transform
    R = _rotation(theta)
    t = np.array([dx, dy])
    H, W = true.occupancy.shape
    if theta == 0.0:
        # axis-aligned: the nearest constructed column and row of every true column and row
        xs = true.origin[0] + (np.arange(W) + 0.5) * true.resolution - dx
        ys = true.origin[1] + (np.arange(H) + 0.5) * true.resolution - dy
        cx = np.floor((xs - constructed.origin[0]) / constructed.resolution).astype(np.int64)
        cy = np.floor((ys - constructed.origin[1]) / constructed.resolution).astype(np.int64)
        okx = (cx >= 0) & (cx < constructed.width)
        oky = (cy >= 0) & (cy < constructed.height)
        out = np.full((H, W), UNKNOWN, dtype=np.int8)
        out[np.ix_(oky, okx)] = constructed.occupancy[np.ix_(cy[oky], cx[okx])]
    else:
        iy, ix = np.mgrid[0:H, 0:W]
        centres = true.cell_to_world(np.stack([ix.ravel(), iy.ravel()], axis=1))
        back = (centres - t) @ R  # R^T (q - t), row-vector form
        out = constructed.value_at(back).reshape(H, W)
    con_pts = constructed.cell_to_world(np.argwhere(constructed.occupied)[:, ::-1]) @ R.T + t
    cells = true.world_to_cell(con_pts)
    inside = true.in_bounds(cells)
    out[cells[inside, 1], cells[inside, 0]] = OCCUPIED
    return out, con_pts


def _directed_distances(a: NDArray[np.float64], b: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    """Nearest-neighbour distances a -> b and b -> a (empty arrays when either set is empty)."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0), np.zeros(0)
    return nearest_distances(a, b), nearest_distances(b, a)


def nearest_distances(queries: NDArray[np.float64], points: NDArray[np.float64]) -> NDArray[np.float64]:
    """Euclidean distance from each of ``queries`` ``(Q, 2)`` to the nearest of ``points`` ``(P, 2)``, P >= 1.

    Exact nearest neighbours by a sweep over the points sorted by x (:func:`_sweep_nearest`): each
    query looks outward in x from its place among them until the x gap alone exceeds the best
    distance found. The distance is ``sqrt(dx^2 + dy^2)`` summed as ``scipy.spatial.cKDTree.query``
    sums it, so the values are that search's, bit for bit, without loading ``scipy.spatial`` (with
    the ``scipy.linalg``, ``sparse`` and ``special`` it imports, 23 MB in the demo's process).
    """
    q = np.ascontiguousarray(np.asarray(queries, dtype=np.float64).reshape(-1, 2))
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    order = np.argsort(p[:, 0], kind="stable")
    px = np.ascontiguousarray(p[order, 0])
    py = np.ascontiguousarray(p[order, 1])
    out = np.empty(q.shape[0])
    _sweep_nearest(q[:, 0].copy(), q[:, 1].copy(), px, py, out)
    return out


@njit(cache=True, nogil=True)
def _sweep_nearest(qx, qy, px, py, out):  # pragma: no cover - compiled
    """For each query ``(qx, qy)`` the distance to the nearest point of ``(px, py)`` (sorted by x).

    The squared distance of a candidate is ``dx * dx + dy * dy`` and a candidate is given up once
    ``dx * dx`` alone is above the best squared distance (it cannot be nearer: ``dy * dy >= 0``); the
    result is the square root of the smallest squared distance, as ``cKDTree.query`` returns it.
    """
    for i in range(qx.shape[0]):
        x = qx[i]
        y = qy[i]
        right = np.searchsorted(px, x)
        best = _sweep_side(x, y, px, py, right - 1, -1, np.inf)  # leftwards, then rightwards from the same best
        best = _sweep_side(x, y, px, py, right, 1, best)
        out[i] = math.sqrt(best)


@njit(cache=True, nogil=True)
def _sweep_side(x, y, px, py, j, step, best):  # pragma: no cover - compiled
    """The smallest of ``best`` and the squared distances from ``(x, y)`` to the points ``j, j + step, ...``
    of ``(px, py)`` (sorted by x), stopping at the first whose ``dx * dx`` alone is above it."""
    n = px.shape[0]
    while 0 <= j < n:
        dx = x - px[j]
        d2x = dx * dx
        if d2x > best:
            break
        dy = y - py[j]
        d2 = d2x + dy * dy
        if d2 < best:
            best = d2
        j += step
    return best


def _coarse_alignment(src: NDArray[np.float64], true: Floorplan) -> tuple[float, float, float]:
    """Best (dx, dy, dtheta) of a two-stage grid search scored on the true walls' distance transform.

    Stage 1 tries the rotations of ``_COARSE_ROTATIONS_DEG`` about the points' centroid and whole-cell
    translations every 2 cells within +-``_COARSE_SHIFT_M`` around zero and around the centroid
    difference; stage 2 tries rotations within +-1.5 deg (0.5 deg steps) and every cell within +-2
    cells of the stage-1 winner. The score is the mean distance (capped at 10 cells) from the
    moved points to the nearest true wall.
    """
    res = true.resolution
    cap = 10.0  # cells; distances beyond count as this much, so outliers do not dominate
    stride = max(1, len(src) // _MAX_COARSE_POINTS)
    pts = src[::stride]
    c = pts.mean(axis=0)
    true_pts = true.cell_to_world(np.argwhere(true.occupied)[:, ::-1])
    reach = max(1, round(_COARSE_SHIFT_M / res))
    centre_shift = np.rint((true_pts.mean(axis=0) - c) / res).astype(np.int64)
    margin = reach + int(np.abs(centre_shift).max()) + 2  # largest shift tried, plus slack
    pad = 2 * margin
    # distance field padded with ``cap`` so that every shifted index stays inside the array
    dist = np.pad(np.minimum(_distance_to(true.occupied), cap), pad, constant_values=cap)
    Hp, Wp = dist.shape
    o = np.asarray(true.origin[:2])

    def offsets(half: int, step: int, around: NDArray[np.int64]) -> NDArray[np.int64]:
        k = np.arange(-half, half + 1, step)
        grid = np.stack(np.meshgrid(k, k), axis=-1).reshape(-1, 2)
        grid = grid[np.argsort(np.hypot(grid[:, 0], grid[:, 1]), kind="stable")]  # small motions win ties
        return grid + around

    def search(thetas, candidates, best):
        for theta in thetas:
            R = _rotation(theta)
            cells = np.floor(((pts - c) @ R.T + c - o) / res).astype(np.int64) + pad
            # points far outside are clipped into the padding, where any allowed shift keeps them
            ix = np.clip(cells[:, 0], margin, Wp - 1 - margin)
            iy = np.clip(cells[:, 1], margin, Hp - 1 - margin)
            for shifts in candidates:
                score = dist[iy[None, :] + shifts[:, 1:2], ix[None, :] + shifts[:, 0:1]].mean(axis=1)
                k = int(np.argmin(score))
                if score[k] < best[0] - 1e-9:
                    best = (float(score[k]), theta, shifts[k].copy())
        return best

    zero = np.zeros(2, dtype=np.int64)
    stage1 = [offsets(reach, 2, zero), offsets(reach, 2, centre_shift)]
    best = search([math.radians(float(d)) for d in _COARSE_ROTATIONS_DEG], stage1, (math.inf, 0.0, zero))
    thetas = best[1] + np.radians(sorted(np.arange(-1.5, 1.51, 0.5), key=abs))
    best = search(thetas, [offsets(2, 1, best[2])], best)
    _, theta, cells_shift = best
    shift = cells_shift * res + c - _rotation(theta) @ c  # p -> R p + shift
    return float(shift[0]), float(shift[1]), float(theta)


def bordering_walls(plan: Floorplan) -> NDArray[np.bool_]:
    """The plan's wall cells that touch its free space (8-neighbourhood): the walls a sensor inside can see.

    Solid interiors (the inside of a thick wall or of a piece of furniture drawn filled) and walls
    that only face unknown space are left out, so a map made from inside the plan can reach a
    recall of 1. The mask is on ``plan``'s grid, row 0 at the bottom, for ``compare_maps(observed=...)``.
    """
    free = (plan.occupancy == 0).astype(np.uint8)
    near_free = cv2.dilate(free, np.ones((3, 3), np.uint8)).astype(bool)
    return near_free & (plan.occupancy == OCCUPIED)


drop_stale_kernels(__name__)  # cached kernels compile in other modules' kernels: mapping.core.jit_cache
