"""The simulated robot's path: waypoints, a geodesic TSP tour, and a unicycle that drives it.

Steps (:func:`plan_trajectory`):

1. **Navigation grid** (:class:`NavigationGrid`): the cells of the plan's largest free region whose
   clearance (``Floorplan.clearance``: metres to the nearest non-free cell, so unknown cells count
   as blocked) is at least ``robot_radius + clearance_margin``; of those, the largest 8-connected
   component. This is the configuration space of a disc robot, inflated by the margin.
2. **Waypoints**: ``waypoints`` cells drawn by dart throwing (a random order of the grid's cells,
   each kept when it lies at least the spacing from every waypoint kept so far), so they spread
   over the whole free space. An explicit count raises :class:`~mapping.core.errors.ConfigError`
   when it does not fit; ``"auto"`` (the default) takes 20, or, where 20 do not fit, the first of
   14, 9, 6, 4, 3 (each ``max(3, int(0.7 n))`` of the one before) that does, on the same random
   order of cells (:func:`auto_waypoint_counts`).
3. **Geodesic distances and paths**: Dijkstra's algorithm on the 8-connected grid graph (edge
   length ``resolution`` or ``sqrt(2) resolution``) from every waypoint, with
   :func:`sim_lidar.grid_search.dijkstra` (compiled code; the ties of ``scipy.sparse.csgraph``),
   each search stopping once every waypoint is settled. This is A* with a zero heuristic: one search
   per waypoint gives the distances to *all* other waypoints (the TSP matrix) and the predecessor
   tree that yields every shortest path, where A* would need one search per pair.
4. **Tour**: :func:`sim_lidar.tsp.tsp_tour` on the geodesic matrix.
5. **Path**: each leg's cell path is shortcut (a vertex is dropped when the straight segment that
   skips it stays on the grid, i.e. has line of sight on the inflated grid), densified, then the
   closed path is smoothed by constrained Laplacian smoothing (a point moves towards the mean of
   its neighbours only where it stays on the grid).
6. **Driving**: a pure-pursuit controller (Coulter 1992) steers a unicycle along the path. The
   speed target comes from a profile that respects ``omega_max`` (``v <= omega / kappa``), the
   lateral acceleration ``a_max`` (``v <= sqrt(a / kappa)``) and braking distance (forward and
   backward passes with ``a_max``), so the robot slows before sharp turns. Every command is then
   clipped to ``|v| <= v_max``, ``|omega| <= omega_max``, ``|dv| <= a_max dt`` and
   ``|domega| <= alpha_max dt``. The unicycle integrates as NOTES.md erratum 3 writes the
   system model: ``x_k = x_{k-1} + v_k cos(theta_{k-1}) dt``, ``y_k = y_{k-1} + v_k sin(theta_{k-1}) dt``,
   ``theta_k = theta_{k-1} + omega_k dt``.
7. **Check**: every executed pose is verified against ``Floorplan.wall_clearance`` (a lower bound
   half a cell diagonal below the cell-centre value). If a pose comes closer to a wall than
   ``robot_radius`` the path is driven again at 60 % and then 35 % of the speed profile, and
   :class:`~mapping.core.errors.EstimationError` is raised if that does not help either. With the
   default margin the tracking error stays below about 7 cm and the first drive passes on the
   bundled plans and the shared real maps.

References
----------
E. W. Dijkstra, "A note on two problems in connexion with graphs", Numerische Mathematik 1, 1959.
R. C. Coulter, "Implementation of the pure pursuit path tracking algorithm", CMU-RI-TR-92-01, 1992.
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from floorplans.floorplan import Floorplan
from mapping.core.cpu import usable_cores
from mapping.core.errors import ConfigError, EstimationError
from mapping.core.jit_cache import drop_stale_kernels
from mapping.core.se2 import wrap_angle
from sim_lidar.grid_search import dijkstra, grid_graph_csr, nearest_cells
from sim_lidar.tsp import tsp_tour

log = logging.getLogger(__name__)

_SQRT2 = math.sqrt(2.0)
AUTO_WAYPOINTS = 20  # TrajectoryConfig.waypoints="auto": this many, or fewer where they do not fit
MIN_AUTO_WAYPOINTS = 3  # ... but never fewer than this


# ---------------------------------------------------------------------- configuration
@dataclass
class TrajectoryConfig:
    """Robot path and motion limits. Validation raises :class:`~mapping.core.errors.ConfigError`."""

    # waypoints of the closed tour, >= 2; "auto" = 20, or as many as fit (at least 3; auto_waypoint_counts)
    waypoints: int | Literal["auto"] = "auto"
    robot_radius: float = 0.2  # m, radius of the disc robot
    clearance_margin: float | None = (
        None  # m, planning clearance beyond robot_radius; None = 0.08 + half a cell diagonal
    )
    waypoint_spacing: float | None = None  # m, minimum distance between waypoints; None = automatic
    dt: float = 0.1  # s, control and scan period
    v_max: float = 0.6  # m/s, top speed
    omega_max: float = 1.2  # rad/s, top turn rate
    a_max: float = 0.5  # m/s^2, linear (and lateral) acceleration limit
    alpha_max: float = 2.0  # rad/s^2, angular acceleration limit
    lookahead: float = 0.2  # m, pure-pursuit look-ahead distance at rest (grows with speed)
    steps: int | None = None  # number of poses to simulate; None = until distance_m or one tour
    distance_m: float | None = None  # m, stop after this much travel; None = one full closed tour

    def __post_init__(self) -> None:
        w = self.waypoints
        if not (isinstance(w, str) and w == "auto"):
            if isinstance(w, bool) or not isinstance(w, (int, np.integer)) or w < 2:
                raise ConfigError(f"TrajectoryConfig.waypoints must be an integer >= 2 or 'auto' (got {w!r})")
            self.waypoints = int(w)
        for name in ("robot_radius", "dt", "v_max", "omega_max", "a_max", "alpha_max", "lookahead"):
            value = _number(self, name)
            if value <= 0.0:
                raise ConfigError(f"TrajectoryConfig.{name} must be > 0 (got {value!r})")
        if self.clearance_margin is not None and _number(self, "clearance_margin") < 0.0:
            raise ConfigError(f"TrajectoryConfig.clearance_margin must be >= 0 m (got {self.clearance_margin!r})")
        if self.waypoint_spacing is not None and _number(self, "waypoint_spacing") <= 0.0:
            raise ConfigError(
                f"TrajectoryConfig.waypoint_spacing must be > 0 m or None (got {self.waypoint_spacing!r})"
            )
        if self.steps is not None:
            if isinstance(self.steps, bool) or not isinstance(self.steps, (int, np.integer)) or self.steps < 1:
                raise ConfigError(f"TrajectoryConfig.steps must be an integer >= 1 or None (got {self.steps!r})")
            self.steps = int(self.steps)
        if self.distance_m is not None and _number(self, "distance_m") <= 0.0:
            raise ConfigError(f"TrajectoryConfig.distance_m must be > 0 m or None (got {self.distance_m!r})")


def _number(cfg: object, name: str) -> float:
    value = getattr(cfg, name)
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{type(cfg).__name__}.{name} must be a number (got {value!r})") from None
    if not math.isfinite(value):
        raise ConfigError(f"{type(cfg).__name__}.{name} must be finite (got {value!r})")
    setattr(cfg, name, value)
    return value


# ---------------------------------------------------------------------- navigation grid
class NavigationGrid:
    """Cells a disc of a given clearance may occupy, as an 8-connected graph.

    Parameters
    ----------
    plan
        The floor plan.
    min_clearance
        Metres: a cell is navigable when it lies in the plan's largest free region and its
        ``plan.clearance`` (distance to the nearest non-free cell, unknown counting as blocked) is
        at least this. Of the navigable cells the largest 8-connected component is kept.
    what
        Names the user of the grid in error messages (``"the robot"``, ``"a mover"``).

    Raises
    ------
    ConfigError
        When no cell has that clearance.
    """

    def __init__(self, plan: Floorplan, min_clearance: float, what: str = "the robot") -> None:
        self.plan = plan
        self.resolution = float(plan.resolution)
        self.min_clearance = float(min_clearance)
        self._origin = np.asarray(plan.origin[:2], dtype=np.float64)
        ok = plan.largest_free_region() & (plan.clearance >= self.min_clearance)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(ok.astype(np.uint8), connectivity=8)
        if n <= 1:
            raise ConfigError(
                f"plan '{plan.name}' has no free cell with {self.min_clearance:.2f} m clearance for {what}; "
                "use a smaller radius or margin"
            )
        biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        self.mask: NDArray[np.bool_] = labels == biggest  # (H, W), indexed [iy, ix]
        iy, ix = np.nonzero(self.mask)
        self.cells: NDArray[np.int64] = np.stack([ix, iy], axis=1).astype(np.int64)  # (N, 2) (ix, iy)
        self.index = np.full(self.mask.shape, -1, dtype=np.int64)
        self.index[iy, ix] = np.arange(iy.size)
        self.points = plan.cell_to_world(self.cells)  # (N, 2) cell centres, metres
        self._padded = np.pad(self.mask, 1, constant_values=False)  # so out-of-grid lookups read False
        self._clip_max = np.array([self.mask.shape[1] + 1, self.mask.shape[0] + 1])
        # (indptr, indices, weights): the 8-connected graph, edge lengths in metres, both directions stored
        self.graph = grid_graph_csr(self.mask, self.index, self.resolution)

    @property
    def size(self) -> int:
        """Number of navigable cells."""
        return int(self.cells.shape[0])

    @property
    def area(self) -> float:
        """Navigable area in square metres."""
        return self.size * self.resolution**2

    def contains(self, xy: ArrayLike) -> NDArray[np.bool_]:
        """Whether world points ``(..., 2)`` lie in navigable cells."""
        ij = np.floor((np.asarray(xy, dtype=np.float64) - self._origin) * (1.0 / self.resolution)).astype(np.int64)
        np.clip(ij + 1, 0, self._clip_max, out=ij)
        return self._padded[ij[..., 1], ij[..., 0]]

    def node_of(self, xy: ArrayLike) -> NDArray[np.int64]:
        """Graph node of the navigable cell nearest to each world point ``(N, 2)`` (points off the grid
        are first clamped to its edge; :func:`sim_lidar.grid_search.nearest_cells`)."""
        p = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        ij = np.floor((p - self._origin) / self.resolution).astype(np.int64)
        h, w = self.mask.shape
        ix = np.clip(ij[:, 0], 0, w - 1)
        iy = np.clip(ij[:, 1], 0, h - 1)
        ny, nx = nearest_cells(self.mask, iy, ix)
        return self.index[ny, nx]

    def shortest_paths(
        self, sources: ArrayLike, limit: float = np.inf, targets: ArrayLike | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.int32]]:
        """Dijkstra from graph nodes ``sources`` (:func:`sim_lidar.grid_search.dijkstra`, compiled).

        With ``targets``, each search stops once those of them it reaches are settled: their
        distances and paths are those of the full search, other nodes may be left unreached.

        Returns
        -------
        dist
            ``(S, N)`` geodesic distances in metres (inf beyond ``limit`` or unreachable).
        pred
            ``(S, N)`` predecessor of each node on its shortest path (-9999 for none).
        """
        return dijkstra(self.graph, sources, limit, targets)

    def path_points(self, pred_row: NDArray[np.int32], source: int, target: int) -> NDArray[np.float64]:
        """Cell-centre points ``(P, 2)`` of the shortest path from ``source`` to ``target``."""
        nodes = [int(target)]
        while nodes[-1] != source:
            prev = int(pred_row[nodes[-1]])
            if prev < 0:
                raise EstimationError(f"no path between grid nodes {source} and {target}; the grid is not connected")
            nodes.append(prev)
        return self.points[np.array(nodes[::-1])]

    def line_of_sight(self, p: ArrayLike, q: ArrayLike) -> bool:
        """Whether the segment from ``p`` to ``q`` stays in navigable cells (sampled every quarter cell)."""
        a = np.asarray(p, dtype=np.float64)
        b = np.asarray(q, dtype=np.float64)
        n = max(2, math.ceil(float(np.hypot(*(b - a))) / (0.25 * self.resolution)) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        return bool(self.contains(a + t * (b - a)).all())

    def shortcut(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """Drop vertices of a polyline while the skipping segment has line of sight (endpoints kept).

        From each kept vertex the farthest visible vertex is found by doubling then bisection.
        """
        n = points.shape[0]
        if n <= 2:
            return points.copy()
        keep = [0]
        i = 0
        while i < n - 1:
            good, probe, bad = i + 1, 1, None
            while good < n - 1:
                j = min(good + probe, n - 1)
                if self.line_of_sight(points[i], points[j]):
                    good, probe = j, 2 * probe
                else:
                    bad = j
                    break
            if bad is not None:
                lo, hi = good, bad
                while hi - lo > 1:
                    mid = (lo + hi) // 2
                    if self.line_of_sight(points[i], points[mid]):
                        lo = mid
                    else:
                        hi = mid
                good = lo
            keep.append(good)
            i = good
        return points[np.array(keep)]


def densify(points: NDArray[np.float64], spacing: float) -> NDArray[np.float64]:
    """Insert points along a polyline ``(P, 2)`` so that consecutive points are at most ``spacing`` apart."""
    out = [points[:1]]
    for a, b in itertools.pairwise(points):
        n = max(1, math.ceil(float(np.hypot(*(b - a))) / spacing))
        t = np.arange(1, n + 1, dtype=np.float64)[:, None] / n
        out.append(a + t * (b - a))
    return np.concatenate(out, axis=0)


def smooth_closed(grid: NavigationGrid, points: NDArray[np.float64], iterations: int = 150) -> NDArray[np.float64]:
    """Constrained Laplacian smoothing of a closed polyline: each point moves half-way towards the mean
    of its two neighbours, and only where the new position is navigable.

    Every sweep computes each point's move from the points before the sweep (Jacobi iterations), then
    takes the moves whose new position, and the midpoints towards both old neighbours, lie on the
    grid (:meth:`NavigationGrid.contains`); compiled (:func:`_smooth_sweeps`), the same arithmetic
    as the array version, 150 sweeps of a lab tour in ms instead of 0.15-0.25 s.
    """
    p = np.array(points, dtype=np.float64, order="C")
    if p.shape[0]:
        inv = 1.0 / grid.resolution  # contains() scales by this factor
        _smooth_sweeps(
            p,
            int(iterations),
            grid._padded,
            float(grid._origin[0]),
            float(grid._origin[1]),
            inv,
            int(grid._clip_max[0]),
            int(grid._clip_max[1]),
        )
    return p


@njit(cache=True, nogil=True)
def _on_grid(x: float, y: float, padded, ox: float, oy: float, inv: float, cx: int, cy: int) -> bool:
    """:meth:`NavigationGrid.contains` of one point: its cell, shifted into the padded mask and clipped."""
    ix = min(max(int(np.floor((x - ox) * inv)) + 1, 0), cx)
    iy = min(max(int(np.floor((y - oy) * inv)) + 1, 0), cy)
    return padded[iy, ix]


@njit(cache=True, nogil=True)
def _smooth_sweeps(p, iterations, padded, ox, oy, inv, cx, cy) -> None:
    """The sweeps of :func:`smooth_closed` on ``p`` ``(P, 2)`` in place."""
    n = p.shape[0]
    q = np.empty_like(p)
    ok = np.empty(n, dtype=np.bool_)
    for _ in range(iterations):
        for i in range(n):
            a, b = (i - 1) % n, (i + 1) % n  # np.roll(p, 1)[i] and np.roll(p, -1)[i]
            qx = p[i, 0] + 0.5 * (0.5 * (p[a, 0] + p[b, 0]) - p[i, 0])
            qy = p[i, 1] + 0.5 * (0.5 * (p[a, 1] + p[b, 1]) - p[i, 1])
            q[i, 0], q[i, 1] = qx, qy
            ok[i] = (
                _on_grid(qx, qy, padded, ox, oy, inv, cx, cy)
                and _on_grid(0.5 * (qx + p[a, 0]), 0.5 * (qy + p[a, 1]), padded, ox, oy, inv, cx, cy)
                and _on_grid(0.5 * (qx + p[b, 0]), 0.5 * (qy + p[b, 1]), padded, ox, oy, inv, cx, cy)
            )
        for i in range(n):
            if ok[i]:
                p[i, 0], p[i, 1] = q[i, 0], q[i, 1]


def resample_closed(points: NDArray[np.float64], spacing: float) -> tuple[NDArray[np.float64], float]:
    """Resample a closed polyline at (nearly) equal arc-length ``spacing``; returns the points and the length."""
    loop = np.vstack([points, points[:1]])
    seg = np.hypot(*np.diff(loop, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    length = float(s[-1])
    n = max(8, round(length / spacing))
    t = np.arange(n) * (length / n)
    out = np.stack([np.interp(t, s, loop[:, 0]), np.interp(t, s, loop[:, 1])], axis=1)
    return out, length


# ---------------------------------------------------------------------- waypoints
def auto_waypoint_counts() -> tuple[int, ...]:
    """The counts ``waypoints="auto"`` tries in turn: 20, then ``max(3, int(0.7 n))`` down to 3.

    Returns
    -------
    tuple of int
        ``(20, 14, 9, 6, 4, 3)``.
    """
    counts = [AUTO_WAYPOINTS]
    while counts[-1] > MIN_AUTO_WAYPOINTS:
        counts.append(max(MIN_AUTO_WAYPOINTS, int(counts[-1] * 0.7)))
    return tuple(counts)


def _throw_darts(
    grid: NavigationGrid, cells: NDArray[np.int64], count: int, spacing: float | None
) -> tuple[list[int], float]:
    """Indices into ``cells`` of up to ``count`` cells pairwise at least the spacing apart, and the
    last spacing tried (``count`` of them on success)."""
    if spacing is not None:
        tries = [float(spacing)]
    else:
        tries = [max(1.0, 0.8 * math.sqrt(grid.area / count))]
        while tries[-1] > 1.0:
            tries.append(max(1.0, 0.8 * tries[-1]))
    h, w = grid.mask.shape
    chosen: list[int] = []
    for s in tries:
        # a raster of cells closer than s to a kept waypoint (cell-centre distances, so this is exact)
        r = math.ceil(s / grid.resolution)
        off = np.arange(-r, r + 1)
        disc = (off[:, None] ** 2 + off[None, :] ** 2) * grid.resolution**2 < s * s  # [dy, dx]
        near = np.zeros((h + 2 * r, w + 2 * r), dtype=bool)
        chosen = []
        for k in range(cells.shape[0]):
            ix, iy = cells[k]
            if near[iy + r, ix + r]:
                continue
            chosen.append(k)
            if len(chosen) == count:
                return chosen, s
            near[iy : iy + 2 * r + 1, ix : ix + 2 * r + 1] |= disc
    return chosen, tries[-1]


def sample_waypoints(
    grid: NavigationGrid, count: int | Literal["auto"], spacing: float | None, rng: np.random.Generator
) -> NDArray[np.int64]:
    """Draw ``count`` well-spread navigable cells (graph nodes) by dart throwing.

    Parameters
    ----------
    grid
        The robot's navigation grid.
    count
        Number of waypoints, or ``"auto"``: the first of :func:`auto_waypoint_counts` that fits,
        every count thrown on the same random order of cells.
    spacing
        Minimum Euclidean distance between waypoints in metres; None tries
        ``max(1, 0.8 sqrt(area / count))`` first, then 0.8 times that, and so on down to 1 m.
    rng
        Source of the random order of candidate cells (one permutation).

    Returns
    -------
    nodes : (M,) int64 array
        Node indices of the waypoints; ``M`` is the count that fitted.

    Raises
    ------
    ConfigError
        When ``count`` waypoints (``"auto"``: 3) at that spacing do not fit.
    """
    auto = isinstance(count, str) and count == "auto"
    counts = auto_waypoint_counts() if auto else (int(count),)
    order = rng.permutation(grid.size)
    cells = grid.cells[order]  # (N, 2) (ix, iy) in the same random order
    for n in counts:
        chosen, s = _throw_darts(grid, cells, n, spacing)
        if len(chosen) == n:
            if n != counts[0]:
                log.info("plan '%s': %d waypoints do not fit; using %d", grid.plan.name, counts[0], n)
            return order[np.array(chosen)]
    if auto:
        raise ConfigError(
            f"TrajectoryConfig.waypoints='auto': not even {n} waypoints {s:g} m apart fit in the {grid.area:.0f} m^2 "
            f"of free space of plan '{grid.plan.name}'; give a smaller waypoint_spacing or a larger plan"
        )
    raise ConfigError(
        f"TrajectoryConfig.waypoints={n}: only {len(chosen)} waypoints {s:g} m apart fit in the "
        f"{grid.area:.0f} m^2 of free space of plan '{grid.plan.name}'; ask for fewer waypoints, 'auto' or a smaller waypoint_spacing"
    )


# ---------------------------------------------------------------------- trajectory
@dataclass
class Trajectory:
    """An executed robot run.

    Attributes
    ----------
    times
        ``(T,)`` seconds, ``k dt``.
    poses
        ``(T, 3)`` true poses ``(x, y, theta)``.
    controls
        ``(T, 2)`` ``(v, omega)`` in m/s and rad/s; row ``k`` is the command that moved pose
        ``k - 1`` to pose ``k`` (row 0 is zero).
    waypoints
        ``(M, 2)`` waypoints in tour order.
    distance
        Metres travelled, ``sum(v dt)``.
    path
        ``(P, 2)`` the smoothed closed path that was followed.
    min_wall_clearance
        Smallest lower bound on the distance from a pose to a wall, metres.
    """

    times: NDArray[np.float64]
    poses: NDArray[np.float64]
    controls: NDArray[np.float64]
    waypoints: NDArray[np.float64]
    distance: float
    path: NDArray[np.float64]
    min_wall_clearance: float


def wall_clearance_at(plan: Floorplan, xy: ArrayLike) -> NDArray[np.float64]:
    """Lower bound of the distance (metres) from world points ``(N, 2)`` to the nearest occupied cell.

    ``plan.wall_clearance`` is measured from cell centres; a point lies within half a cell diagonal
    of its cell's centre, so that much is subtracted. Points outside the grid get 0.
    """
    p = np.atleast_2d(np.asarray(xy, dtype=np.float64))
    ij = plan.world_to_cell(p)
    inside = plan.in_bounds(ij)
    out = np.zeros(p.shape[0])
    out[inside] = plan.wall_clearance[ij[inside, 1], ij[inside, 0]] - 0.5 * _SQRT2 * plan.resolution
    return out


def planning_margin(plan: Floorplan, cfg: TrajectoryConfig) -> float:
    """Clearance margin in metres: ``cfg.clearance_margin``, or 0.08 m of tracking allowance plus
    half a cell diagonal (a pose lies that far from the cell centre its clearance is measured at)."""
    if cfg.clearance_margin is not None:
        return float(cfg.clearance_margin)
    return 0.08 + 0.5 * _SQRT2 * plan.resolution


def plan_tour(
    plan: Floorplan, cfg: TrajectoryConfig, rng: np.random.Generator
) -> tuple[NavigationGrid, NDArray[np.float64], NDArray[np.float64], float]:
    """Waypoints, geodesic TSP tour and the smoothed closed path (steps 1-5 of the module docstring).

    Returns
    -------
    grid
        The robot's navigation grid.
    waypoints
        ``(M, 2)`` in tour order.
    path
        ``(P, 2)`` closed path resampled every 5 cm (the last point connects back to the first).
    length
        Path length in metres.
    """
    grid = NavigationGrid(plan, cfg.robot_radius + planning_margin(plan, cfg), "the robot")
    nodes = sample_waypoints(grid, cfg.waypoints, cfg.waypoint_spacing, rng)
    dist, pred = _tour_searches(grid, nodes)
    D = dist[:, nodes]  # (M, M) geodesic distances between waypoints
    order = tsp_tour(D)
    nodes = nodes[order]
    dist, pred = dist[order], pred[order]
    legs = []
    m = nodes.size
    for i in range(m):
        a, b = int(nodes[i]), int(nodes[(i + 1) % m])
        cells = grid.path_points(pred[i], a, b)
        cells[0] = grid.points[a]
        legs.append(grid.shortcut(cells)[:-1])
    polyline = np.concatenate(legs, axis=0)
    dense = densify(np.vstack([polyline, polyline[:1]]), 0.5 * grid.resolution)[:-1]
    smooth = smooth_closed(grid, dense)
    path, length = resample_closed(smooth, 0.05)
    log.info(
        "plan '%s': %d waypoints, geodesic tour %.1f m, smoothed path %.1f m",
        plan.name,
        m,
        float(D[order, np.roll(order, -1)].sum()),
        length,
    )
    return grid, grid.points[nodes], path, length


def _tour_searches(grid: NavigationGrid, nodes: NDArray[np.int64]) -> tuple[NDArray[np.float64], NDArray[np.int32]]:
    """:meth:`NavigationGrid.shortest_paths` from every waypoint, stopping at the waypoints.

    The searches are independent and the compiled search releases the GIL, so with two cores or
    more the waypoints are split in two halves searched by two threads (the same rows as one call:
    each row is its own search); this is most of the tour's time (0.3-0.45 s of a lab run)."""
    cores = usable_cores()
    if cores < 2 or nodes.size < 4:
        return grid.shortest_paths(nodes, targets=nodes)
    from concurrent.futures import ThreadPoolExecutor

    half = nodes.size // 2
    with ThreadPoolExecutor(max_workers=2) as pool:
        parts = list(pool.map(lambda part: grid.shortest_paths(part, targets=nodes), (nodes[:half], nodes[half:])))
    return np.vstack([parts[0][0], parts[1][0]]), np.vstack([parts[0][1], parts[1][1]])


def _speed_profile(path: NDArray[np.float64], length: float, cfg: TrajectoryConfig) -> NDArray[np.float64]:
    """Target speed at each path point of a closed path: curvature and braking limits."""
    n = path.shape[0]
    ds = length / n
    heading = np.arctan2(*(np.roll(path, -1, axis=0) - path)[:, ::-1].T)
    dtheta = np.abs(wrap_angle(heading - np.roll(heading, 1)))
    # curvature over a window of +-0.15 m, so a single kink does not dominate
    w = max(1, round(0.15 / ds))
    kernel = np.ones(2 * w + 1) / ((2 * w + 1) * ds)
    kappa = np.convolve(np.concatenate([dtheta[-w:], dtheta, dtheta[:w]]), kernel, mode="valid")
    # rate of change of curvature: omega changes by v^2 dkappa/ds, which alpha_max bounds
    dkappa = np.abs(np.roll(kappa, -w) - np.roll(kappa, w)) / (2 * w * ds)
    with np.errstate(divide="ignore"):
        v = np.minimum.reduce(
            [
                np.full(n, cfg.v_max),
                0.8 * cfg.omega_max / kappa,
                np.sqrt(0.8 * cfg.a_max / kappa),
                np.sqrt(0.5 * cfg.alpha_max / dkappa),
            ]
        )
    # braking/acceleration passes (v_{i+1}^2 <= v_i^2 + 2 a ds) over three laps for periodicity
    a = 0.8 * cfg.a_max
    v3 = np.tile(v, 3)
    for i in range(1, v3.size):
        v3[i] = min(v3[i], math.sqrt(v3[i - 1] ** 2 + 2 * a * ds))
    for i in range(v3.size - 2, -1, -1):
        v3[i] = min(v3[i], math.sqrt(v3[i + 1] ** 2 + 2 * a * ds))
    return v3[n : 2 * n]


def drive(
    path: NDArray[np.float64], length: float, cfg: TrajectoryConfig, speed_scale: float = 1.0
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Follow a closed path with a pure-pursuit unicycle (step 6 of the module docstring).

    Parameters
    ----------
    path
        ``(P, 2)`` closed path, points evenly spaced by arc length.
    length
        Its length in metres (including the closing segment).
    cfg
        Motion limits, look-ahead and when to stop (``steps``, ``distance_m`` or one tour).
    speed_scale
        Factor on the target speed profile (a slower second try when a pose came too close to a wall).

    Returns
    -------
    poses
        ``(T, 3)``.
    controls
        ``(T, 2)`` ``(v, omega)``, row 0 zero.
    """
    n = path.shape[0]
    ds = length / n
    profile = _speed_profile(path, length, cfg) * speed_scale
    dt = cfg.dt
    tour_end = cfg.steps is None and cfg.distance_m is None
    end_s = length if tour_end else np.inf
    max_steps = (
        cfg.steps if cfg.steps is not None else int(20 * max(length, cfg.distance_m or 0.0) / (cfg.v_max * dt)) + 2000
    )
    d0 = path[1] - path[0]
    pose = np.array([path[0, 0], path[0, 1], math.atan2(d0[1], d0[0])])
    poses = [pose.copy()]
    controls = [np.zeros(2)]
    v = omega = 0.0
    s_near = 0.0
    travelled = 0.0
    window = np.arange(-4, int(1.0 / ds) + 1)
    for _ in range(max_steps - 1 if cfg.steps is not None else max_steps):
        # progress: nearest path point in a window ahead of the last one
        i0 = round(s_near / ds)
        idx = i0 + window
        pts = path[idx % n]
        d2 = np.sum((pts - pose[:2]) ** 2, axis=1)
        k = int(np.argmin(d2))
        e_lat = math.sqrt(float(d2[k]))  # m, distance from the path
        s_near = max(s_near, float(idx[k]) * ds)
        if tour_end and s_near >= end_s - 0.05 and v < 0.05:
            break
        if cfg.distance_m is not None and travelled >= cfg.distance_m:
            break
        look = cfg.lookahead + 0.2 * v
        s_t = min(s_near + look, end_s)
        i_t = round(s_t / ds)
        target = path[i_t % n]
        to = target - pose[:2]
        alpha = float(wrap_angle(math.atan2(to[1], to[0]) - pose[2]))
        dist_t = max(float(np.hypot(*to)), 1e-6)
        v_ref = float(profile[i0 % n])
        if tour_end:
            v_ref = min(v_ref, math.sqrt(max(0.0, 2.0 * 0.8 * cfg.a_max * (end_s - s_near))))
        # drive only roughly towards the target, and slow down when off the path
        v_cmd = v_ref * max(0.0, 1.0 - abs(alpha) / (math.pi / 4)) * min(1.0, max(0.2, 1.0 - (e_lat - 0.03) / 0.1))
        omega_cmd = 2.0 * max(v_cmd, 0.25) * math.sin(alpha) / dist_t
        v_new = min(max(v_cmd, v - cfg.a_max * dt, 0.0), v + cfg.a_max * dt, cfg.v_max)
        omega_new = min(
            max(omega_cmd, omega - cfg.alpha_max * dt, -cfg.omega_max), omega + cfg.alpha_max * dt, cfg.omega_max
        )
        v, omega = v_new, omega_new
        pose = np.array(
            [
                pose[0] + v * math.cos(pose[2]) * dt,
                pose[1] + v * math.sin(pose[2]) * dt,
                float(wrap_angle(pose[2] + omega * dt)),
            ]
        )
        travelled += v * dt
        poses.append(pose)
        controls.append(np.array([v, omega]))
    return np.array(poses), np.array(controls)


def plan_trajectory(plan: Floorplan, cfg: TrajectoryConfig, rng: np.random.Generator) -> Trajectory:
    """Plan a closed tour through random waypoints and drive it (see the module docstring).

    Parameters
    ----------
    plan
        The floor plan.
    cfg
        Path and motion parameters.
    rng
        Source of the waypoint draws.

    Returns
    -------
    Trajectory

    Raises
    ------
    ConfigError
        When the robot or the waypoints do not fit in the plan.
    EstimationError
        When the executed path comes closer to a wall than ``robot_radius`` (should not happen).
    """
    _, waypoints, path, length = plan_tour(plan, cfg, rng)
    for scale in (1.0, 0.6, 0.35):
        poses, controls = drive(path, length, cfg, speed_scale=scale)
        clearance = float(wall_clearance_at(plan, poses[:, :2]).min())
        if clearance >= cfg.robot_radius:
            break
        log.warning("executed path came %.3f m from a wall at %.0f %% speed; driving it slower", clearance, 100 * scale)
    else:
        raise EstimationError(
            f"the robot's executed path comes {clearance:.3f} m from a wall of '{plan.name}' (radius "
            f"{cfg.robot_radius} m); raise TrajectoryConfig.clearance_margin"
        )
    times = np.arange(poses.shape[0]) * cfg.dt
    return Trajectory(
        times=times,
        poses=poses,
        controls=controls,
        waypoints=waypoints,
        distance=float(np.sum(controls[:, 0]) * cfg.dt),
        path=path,
        min_wall_clearance=clearance,
    )


drop_stale_kernels(__name__)  # cached kernels compile in other modules' kernels: mapping.core.jit_cache
