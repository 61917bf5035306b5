"""The log-odds occupancy grid: inverse sensor model, ray tracing, clamping, exports."""

from __future__ import annotations

import math

import numpy as np
import pytest

from floorplans.floorplan import FREE, OCCUPIED, UNKNOWN
from mapping.core.errors import ConfigError, DataFormatError
from mapping.estimation.occupancy import BLOCK, OccupancyConfig, OccupancyGrid, logit
from tests.conftest import box_world

RES = 0.05
ROW = 50  # the sensor sits at the centre of cell (20, 50)
SENSOR = np.array([20.5 * RES, ROW * RES + 0.5 * RES, 0.0])


def make_grid(**config) -> OccupancyGrid:
    return OccupancyGrid((100, 100), RES, (0.0, 0.0, 0.0), OccupancyConfig(**config))


def one_beam(grid: OccupancyGrid, r: float, occupied: bool = True, angle: float = 0.0, pose=SENSOR) -> None:
    grid.update(pose, np.array([r]), np.array([angle]), np.array([occupied]))


def test_hit_cell_occupied_ray_free_and_cells_behind_unknown():
    grid = make_grid()
    cfg = grid.config
    one_beam(grid, 1.0)  # endpoint x = 2.025 m -> cell 40
    row = grid.log_odds[ROW]
    assert row[40] == pytest.approx(logit(0.7))
    np.testing.assert_allclose(row[20:40], logit(0.4))
    assert not row[41:].any() and not row[:20].any()
    # nothing off the beam's row is touched
    assert np.count_nonzero(grid.log_odds) == 21
    trinary = grid.to_trinary()
    assert trinary[ROW, 40] == OCCUPIED
    assert (trinary[ROW, 41:] == UNKNOWN).all()
    # one miss (p = 0.4) is not yet free at free_thresh 0.25; three are (p = 0.229)
    assert (trinary[ROW, 20:40] == UNKNOWN).all()
    one_beam(grid, 1.0)
    one_beam(grid, 1.0)
    trinary = grid.to_trinary()
    assert (trinary[ROW, 20:40] == FREE).all()
    assert (trinary[ROW, 41:] == UNKNOWN).all()
    assert grid.probability()[ROW, 40] == pytest.approx(1.0 - 1.0 / (1.0 + math.exp(min(3 * cfg.l_hit, 3.5))))
    obs = grid.observed()
    assert obs[ROW, 20:41].all() and not obs[ROW, 41:].any() and obs.sum() == 21


def test_a_ray_stride_traces_the_free_space_of_its_phase_and_marks_every_endpoint():
    """Stride 2 (the mapper's free_space_stride): phase 0 traces beam 0's ray, phase 1 beam 1's, and
    both mark both endpoints; each traced ray's cells take the misses a full scan gives them, and the
    two phases change the cells one full scan changes."""
    angles = np.array([0.0, math.pi / 2])  # along +x (endpoint cell (40, ROW)) and +y (cell (20, ROW + 20))
    r = np.array([1.0, 1.0])
    hit = np.ones(2, dtype=bool)
    full = make_grid()
    full.update(SENSOR, r, angles, hit)
    rays = ((slice(ROW, ROW + 1), slice(21, 40)), (slice(ROW + 1, ROW + 20), slice(20, 21)))  # past the sensor's cell
    changed = np.zeros((100, 100), dtype=bool)
    for phase in (0, 1):
        grid = make_grid()
        grid._integrate(SENSOR, r, angles, hit, grid._begin_scan(), 2, phase)
        L = grid.log_odds
        assert L[ROW, 40] == L[ROW + 20, 20] == pytest.approx(logit(0.7))
        assert (L[rays[phase]] < 0.0).all()
        np.testing.assert_array_equal(L[rays[phase]], full.log_odds[rays[phase]])
        assert not L[rays[1 - phase]].any()
        changed |= L != 0.0
    np.testing.assert_array_equal(changed, full.log_odds != 0.0)


def test_moving_endpoint_clears_free_space_but_is_not_marked():
    grid = make_grid()
    one_beam(grid, 1.0, occupied=False)
    row = grid.log_odds[ROW]
    assert row[40] == 0.0
    np.testing.assert_allclose(row[20:40], logit(0.4))
    assert np.count_nonzero(grid.log_odds) == 20
    assert len(grid.occupied_points()) == 0


def test_no_return_clears_up_to_configured_distance():
    grid = make_grid(no_return_clear_m=0.5)
    one_beam(grid, math.nan)  # cleared to x = 1.525 m -> cell 30, inclusive
    row = grid.log_odds[ROW]
    np.testing.assert_allclose(row[20:31], logit(0.4))
    assert not row[31:].any()
    assert np.count_nonzero(grid.log_odds) == 11
    grid_inf = make_grid(no_return_clear_m=0.5)
    one_beam(grid_inf, math.inf)
    np.testing.assert_array_equal(grid_inf.log_odds, grid.log_odds)
    off = make_grid(no_return_clear_m=0.0)
    one_beam(off, math.nan)
    assert not off.log_odds.any() and not off.observed().any()


def test_clamping_holds():
    grid = make_grid(clamp_min=-1.5, clamp_max=2.0)
    for _ in range(40):
        one_beam(grid, 1.0)
    row = grid.log_odds[ROW]
    assert row[40] == 2.0
    np.testing.assert_array_equal(row[20:40], -1.5)
    assert grid.log_odds.min() == -1.5 and grid.log_odds.max() == 2.0


def test_once_per_scan_and_hit_beats_miss_across_slot_cycles():
    # clamp far away so sums are visible; 300 scans run through the 127-scan mark cycle twice
    grid = make_grid(clamp_min=-1000.0, clamp_max=1000.0)
    ranges = np.array([1.0, 1.5, 1.5])  # beam 2 and 3 cross the hit cell of beam 1 and repeat each other
    angles = np.zeros(3)
    occupied = np.array([True, True, True])
    n = 300
    for _ in range(n):
        grid.update(SENSOR, ranges, angles, occupied)
    row = grid.log_odds[ROW]
    np.testing.assert_allclose(row[20:40], n * logit(0.4), rtol=1e-9)
    assert row[40] == pytest.approx(n * logit(0.7))  # hit only, never missed
    np.testing.assert_allclose(row[41:50], n * logit(0.4), rtol=1e-9)
    assert row[50] == pytest.approx(n * logit(0.7))  # hit once per scan although two beams end there


def test_rays_leaving_the_grid_are_clipped():
    grid = make_grid()
    one_beam(grid, 50.0)  # far beyond the east edge: free to the border, no hit
    row = grid.log_odds[ROW]
    np.testing.assert_allclose(row[20:], logit(0.4))
    assert grid.log_odds.max() == 0.0
    # sensor outside the grid, west of it: the ray enters at column 0 and hits at x = 1.0 m
    outside = make_grid()
    one_beam(outside, 2.0, pose=np.array([-1.0, SENSOR[1], 0.0]))
    row = outside.log_odds[ROW]
    np.testing.assert_allclose(row[:20], logit(0.4))
    assert row[20] == pytest.approx(logit(0.7))
    assert np.count_nonzero(outside.log_odds) == 21
    # a ray that never meets the grid changes nothing
    away = make_grid()
    one_beam(away, 3.0, angle=math.pi, pose=np.array([-1.0, SENSOR[1], 0.0]))
    assert not away.log_odds.any()


def test_free_cells_never_pass_the_hit(rng):
    grid_size = 100
    for _ in range(60):
        grid = make_grid()
        pose = np.array([*rng.uniform(1.0, 4.0, 2), rng.uniform(-math.pi, math.pi)])
        r = float(rng.uniform(0.2, 3.0))
        a = float(rng.uniform(-math.pi, math.pi))
        one_beam(grid, r, angle=a, pose=pose)
        end = pose[:2] + r * np.array([math.cos(pose[2] + a), math.sin(pose[2] + a)])
        eix, eiy = np.floor(end / RES).astype(int)
        iy, ix = np.nonzero(grid.log_odds < 0)
        centres = (np.column_stack([ix, iy]) + 0.5) * RES
        # every free cell lies between sensor and endpoint (within a cell diagonal of the segment)
        along = (centres - pose[:2]) @ (end - pose[:2]) / r
        assert along.max() <= r + RES * math.sqrt(0.5) + 1e-12
        # every free cell is one the true ray passes through: its centre within the square's half
        # width 0.5 (|cos| + |sin|) of the ray (not Bresenham's line between the cells' centres)
        u = (end - pose[:2]) / r
        off = (centres - pose[:2]) @ np.array([-u[1], u[0]])
        assert np.all(np.abs(off) <= 0.5 * RES * (abs(u[0]) + abs(u[1])) + 1e-12)
        if 0 <= eix < grid_size and 0 <= eiy < grid_size:
            # one free cell per column (row) of the ray's major axis, the endpoint's excluded
            major = 0 if abs(u[0]) >= abs(u[1]) else 1
            assert len(ix) == abs((eix, eiy)[major] - int(pose[major] / RES))
            assert grid.log_odds[eiy, eix] == pytest.approx(logit(0.7))
            assert (grid.log_odds > 0).sum() == 1


def test_rays_skip_clamped_blocks_without_changing_the_map(rng):
    """Scans that clamp most of a room: the grid that skips blocks of clamped cells equals, bit for
    bit, one that visits every cell, and each block's count is its number of cells above the clamp."""
    cfg = OccupancyConfig()
    shape = (77, 93)  # blocks cut at both borders
    fast = OccupancyGrid(shape, RES, (0.0, 0.0, 0.0), cfg)
    slow = OccupancyGrid(shape, RES, (0.0, 0.0, 0.0), cfg)
    slow._open[:] = 1 << 30  # never 0: the reference visits every cell
    angles = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    for _ in range(300):
        pose = np.array([*rng.uniform([0.5, 0.5], [4.1, 3.4]), rng.uniform(-math.pi, math.pi)])
        r = rng.uniform(0.1, 6.0, angles.size)
        r[rng.random(angles.size) < 0.05] = np.nan  # no returns: the dimmed clearing
        hit = rng.random(angles.size) < 0.9
        for grid in (fast, slow):
            grid.update(pose, r, angles, hit)
    L = fast.log_odds
    assert (L == cfg.clamp_min).mean() > 0.3  # the case the skip is for
    np.testing.assert_array_equal(L, slow.log_odds)
    np.testing.assert_array_equal(fast.observed(), slow.observed())
    above = np.zeros(fast._open.shape, dtype=np.int64)
    iy, ix = np.nonzero(L != cfg.clamp_min)
    np.add.at(above, (iy // BLOCK, ix // BLOCK), 1)
    np.testing.assert_array_equal(fast._open, above)
    with pytest.raises(ValueError):
        fast.log_odds[0, 0] = 1.0  # only update() writes the log odds (the counts stay right)


def test_trinary_floorplan_and_points():
    plan = box_world(origin=(-1.0, 2.0, 0.0))
    grid = OccupancyGrid.like(plan)
    assert grid.shape == plan.occupancy.shape and grid.resolution == plan.resolution
    assert grid.origin == plan.origin
    empty = grid.to_floorplan("empty")
    assert (empty.occupancy == UNKNOWN).all() and empty.origin == plan.origin
    pose = np.array([1.0, 3.5, 0.0])  # world; cell (40, 30)
    for _ in range(3):
        grid.update(pose, np.array([0.5, 0.5]), np.array([0.0, math.pi / 2]), np.array([True, False]))
    pts = grid.occupied_points()
    np.testing.assert_allclose(pts, [[1.525, 3.525]])
    fp = grid.to_floorplan("built")
    assert fp.name == "built" and fp.occupancy.dtype == np.int8
    assert fp.value_at(np.array([[1.525, 3.525]]))[0] == OCCUPIED
    assert fp.value_at(np.array([[1.3, 3.525]]))[0] == FREE
    assert fp.value_at(np.array([[1.025, 3.8]]))[0] == FREE  # in front of the moving point
    assert fp.value_at(np.array([[1.025, 4.025]]))[0] == UNKNOWN  # the moving point's own cell


@pytest.mark.parametrize(
    "bad",
    [
        {"p_hit": 0.5},
        {"p_miss": 0.6},
        {"clamp_min": 0.0},
        {"clamp_max": math.inf},
        {"occupied_thresh": 0.4},
        {"free_thresh": 0.5},
        {"no_return_clear_m": -1.0},
        {"surface_jump_abs_m": -0.1},
        {"surface_jump_rel": math.nan},
    ],
)
def test_config_rejects_impossible_values(bad):
    with pytest.raises(ConfigError, match=next(iter(bad))):
        OccupancyConfig(**bad)


def test_bad_inputs_raise_project_errors():
    with pytest.raises(ConfigError):
        OccupancyGrid((0, 10), RES)
    with pytest.raises(ConfigError):
        OccupancyGrid((10, 10), RES, (0.0, 0.0, 0.3))
    grid = make_grid()
    with pytest.raises(DataFormatError):
        grid.update(SENSOR, np.ones(3), np.zeros(2), np.ones(3, bool))
    with pytest.raises(DataFormatError):
        grid.update(np.array([math.nan, 0.0, 0.0]), np.ones(1), np.zeros(1), np.ones(1, bool))


def march_ranges(plan, pose, angles, max_range=8.0, disc=None):
    """Exact-enough test ranges: first occupied cell along each beam (5 mm steps), or a disc mover.

    Returns ranges (NaN beyond ``max_range``) and whether each beam ended on the disc."""
    t = np.arange(0.0, max_range, 0.005)
    phi = pose[2] + angles
    u = np.column_stack([np.cos(phi), np.sin(phi)])
    pts = pose[:2] + t[None, :, None] * u[:, None, :]  # (B, S, 2)
    vals = plan.value_at(pts.reshape(-1, 2)).reshape(len(angles), len(t))
    wall = vals == OCCUPIED
    r = np.where(wall.any(axis=1), t[np.argmax(wall, axis=1)], np.nan)
    on_disc = np.zeros(len(angles), dtype=bool)
    if disc is not None:
        centre, radius = np.asarray(disc[0]), disc[1]
        w = pose[:2] - centre
        b = u @ w
        disc_c = w @ w - radius**2
        disc_term = b * b - disc_c
        t_disc = np.where(disc_term >= 0, -b - np.sqrt(np.maximum(disc_term, 0.0)), np.inf)
        t_disc = np.where(t_disc > 0, t_disc, np.inf)
        on_disc = t_disc < np.nan_to_num(r, nan=np.inf)
        r = np.where(on_disc, t_disc, r)
    return r, on_disc


def test_map_of_exact_scans_matches_the_plan_and_movers_leave_no_ghost():
    from mapping.evaluation.map_compare import compare_maps

    plan = box_world(width=100, height=80, boxes=((30, 20, 45, 35), (65, 45, 75, 60)))
    angles = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    poses = [
        np.array([1.0, 1.0, 0.0]),
        np.array([3.9, 3.0, 1.0]),
        np.array([1.0, 3.2, -0.5]),
        np.array([4.2, 1.0, 2.0]),
    ]
    disc = ((2.6, 2.0), 0.15)  # a person standing in free space during every scan

    def build(label_mover_static: bool) -> OccupancyGrid:
        grid = OccupancyGrid.like(plan)
        for pose in poses:
            for _ in range(3):
                r, on_disc = march_ranges(plan, pose, angles, disc=disc)
                occupied = np.isfinite(r) & (label_mover_static | ~on_disc)
                grid.update(pose, r, angles, occupied)
        return grid

    grid = build(label_mover_static=False)
    built = grid.to_floorplan()
    result = compare_maps(built, plan, tolerance_cells=1, observed=grid.observed())
    assert result.ghost_cells == 0
    assert result.precision > 0.98 and result.recall > 0.9
    assert result.chamfer_constructed_to_true_m < 0.03
    # the cells in front of the person are free, the person's own cells were never marked
    assert built.value_at(np.array([[2.2, 2.0]]))[0] == FREE
    assert (built.value_at(np.array([[2.6, 2.0], [2.48, 2.0]])) != OCCUPIED).all()
    # had the gate let the person through as static, it would have left a ghost
    ghosted = compare_maps(build(label_mover_static=True).to_floorplan(), plan, tolerance_cells=1)
    assert ghosted.ghost_cells > 5


def _grazing_wall(config: OccupancyConfig) -> tuple[np.ndarray, np.ndarray]:
    """The trinary map after 50 scans along a wall (row 20, y in [1.0, 1.05) m) from 0.26 m above
    it, 1-degree beams meeting it at 2-30 degrees; and the cell centres' x."""
    grid = OccupancyGrid((60, 240), 0.05, config=config)
    angles = np.deg2rad(np.arange(-30.0, -1.9, 1.0))
    for k in range(50):
        sy = 1.3
        ranges = (sy - 1.04) / np.sin(-angles)  # exact returns from the wall's face inside row 20
        grid.update([0.5 + 0.02 * k, sy, 0.0], ranges, angles, np.ones_like(ranges, dtype=bool))
    xs = (np.arange(240) + 0.5) * 0.05
    return grid.to_trinary(), xs


def test_a_wall_seen_at_grazing_incidence_is_not_cleared_by_its_own_scan():
    # incidence 5-30 degrees on x in [1.0, 3.4] m: a ray ending farther along runs in front of the
    # wall's face, and neither its cells (the true ray's) nor the spared surface clear the wall
    trinary, xs = _grazing_wall(OccupancyConfig())
    seen = (xs > 1.0) & (xs < 3.4)
    assert np.all(trinary[20, seen] == OCCUPIED)
    # the free side is still cleared, and nothing off the wall is marked
    assert np.all(trinary[21:25, seen] == FREE)
    assert not (trinary[21:] == OCCUPIED).any()
    # the traversal alone keeps the wall (Bresenham's line between the cells' centres, which dips
    # into the wall's row for 0.5 / tan(alpha) cells before the endpoint, left under 85 % of it)
    off, _ = _grazing_wall(OccupancyConfig(surface_jump_abs_m=0.0, surface_jump_rel=0.0))
    assert np.all(off[20, seen] == OCCUPIED)


def test_a_ray_along_a_wall_face_on_a_cell_boundary_misses_none_of_the_wall_cells():
    # a wall filling rows 0-19, its face on the cell boundary y = 1.0 m, seen at 3-7 degrees from
    # 0.5 m above it: each ray stays in front of the face (row 20 and above) until its endpoint
    grid = OccupancyGrid((60, 400), 0.05)
    sy = 1.0 + 0.5
    for deg in (3.0, 4.0, 5.0, 7.0):
        a = -math.radians(deg)
        r = 0.5 / math.sin(-a) + 0.002  # 2 mm into the wall: the endpoint lies in row 19
        grid.update([0.3, sy, 0.0], np.array([r]), np.array([a]), np.array([True]))
    # no wall cell (row 19 and below) got a miss: the only row-19 cells changed are endpoints
    row = grid.log_odds[19]
    assert np.all(row >= 0.0)
    assert int((row > 0.0).sum()) == 4
    assert not (grid.log_odds[:19] != 0.0).any()
    # the free row above the face is cleared up to the endpoints
    assert (grid.log_odds[20] < 0.0).sum() > 50


def _wall_scan(grid: OccupancyGrid, x_wall: float = 4.0, beams: int = 7) -> None:
    """One scan from SENSOR of a wall across the row at ``x_wall`` (perpendicular incidence)."""
    angles = np.radians(np.linspace(-3.0, 3.0, beams))
    grid.update(SENSOR, (x_wall - SENSOR[0]) / np.cos(angles), angles, np.ones(beams, dtype=bool))


def test_a_miss_in_open_space_is_stronger_than_one_next_to_the_surface():
    cfg = OccupancyConfig(p_miss_far=0.2, miss_near_m=0.2)  # the centre beam runs along cell centres
    grid = OccupancyGrid((100, 100), RES, (0.0, 0.0, 0.0), cfg)
    _wall_scan(grid)  # the centre beam ends in cell 80 of the sensor's row
    row = grid.log_odds[ROW]
    assert row[80] == pytest.approx(logit(0.7))
    # from cell 50 on only the centre beam crosses the row, through the cells' centres
    d = (80 - np.arange(50, 80)) * RES  # metres from each crossed cell to the endpoint's cell
    np.testing.assert_allclose(row[50:80], cfg.miss_log_odds(d), atol=1e-9)
    # next to the wall the miss is nearly the weak one, 1.5 m before it nearly the strong one
    assert row[79] > logit(0.4) - 0.1 * (logit(0.4) - logit(0.2))
    assert row[50] < logit(0.4) + 0.95 * (logit(0.2) - logit(0.4))
    assert np.all(np.diff(row[50:80]) > 0.0)
    # always between the two log odds
    assert np.all((row[21:80] <= logit(0.4) + 1e-12) & (row[21:80] >= logit(0.2) - 1e-12))
    # p_miss_far = p_miss is the plain hit/miss model
    plain = make_grid(p_miss_far=0.4)
    _wall_scan(plain)
    np.testing.assert_array_equal(plain.log_odds[ROW, 21:80], logit(0.4))


def test_miss_weight_is_smooth_zero_at_the_endpoint_and_half_at_near():
    from mapping.estimation.occupancy import miss_weight

    w = miss_weight(np.array([0.0, 0.1, 0.2, 0.6, 100.0]), 0.2)
    np.testing.assert_allclose(w, [0.0, 0.2, 0.5, 0.9, 1.0], atol=1e-5)


def test_a_grazing_wall_is_not_cleared_by_strong_misses():
    # with the strong open-space miss on, a ray grazing the wall runs in its row for 1 / tan(alpha)
    # cells: those misses stay weak, and the wall stays as it is with the plain model
    trinary, xs = _grazing_wall(OccupancyConfig(p_miss_far=0.2))
    seen = (xs > 1.0) & (xs < 3.4)
    assert np.all(trinary[20, seen] == OCCUPIED)
    assert np.all(trinary[21:25, seen] == FREE)


def test_a_person_seen_again_clears_in_fewer_scans_with_strong_open_space_misses():
    counts = {}
    for p_far in (0.4, 0.2):
        grid = make_grid(p_miss_far=p_far)
        for _ in range(30):  # a person stands 1 m in front of the sensor: the cell saturates
            one_beam(grid, 1.0)
        n = 0
        while grid.to_trinary()[ROW, 40] == OCCUPIED:  # the person has left: the wall 2 m behind
            _wall_scan(grid, x_wall=SENSOR[0] + 3.0)
            n += 1
        counts[p_far] = n
    # from the clamp 3.5 the weak miss needs ceil((3.5 - logit 0.65) / 0.405) = 8 scans
    assert counts[0.4] == 8
    assert counts[0.2] <= 3


def _three_beam_scan(grid: OccupancyGrid, angles, ranges) -> None:
    grid.update(SENSOR, np.array(ranges), np.radians(angles), np.ones(3, dtype=bool))


def test_a_surface_known_only_beyond_the_endpoint_does_not_weaken_the_misses_before_it():
    # beam 1 runs along the sensor's row and ends in cell 50; beam 0 (1 degree below) ends 0.25 m
    # farther, on the same surface (range jump within 0.1 m + 0.2 r): the surface leaves the
    # endpoint away from the sensor. Beam 2's range jumps (a nearer object, not the surface).
    cfg = OccupancyConfig(miss_near_m=0.2)
    strong_half = cfg.l_miss + 0.5 * (cfg.l_miss_far - cfg.l_miss)
    away = OccupancyGrid((100, 100), RES, (0.0, 0.0, 0.0), cfg)
    _three_beam_scan(away, [-1.0, 0.0, 1.0], [1.75, 1.5, 0.5])
    row = away.log_odds[ROW]
    assert row[50] == pytest.approx(cfg.l_hit)
    # no surface runs beside beam 1 before its endpoint: only the distance to the endpoint weakens
    # its misses (the cells 0.3-0.5 m before it get more than half the strong miss; the chord of
    # the two endpoints, at 7 degrees to the beam, called them weak: 1 / tan(7 deg) = 8 cells)
    d = (50 - np.arange(40, 45)) * RES
    np.testing.assert_allclose(row[40:45], cfg.miss_log_odds(d), atol=1e-9)
    assert np.all(row[40:45] < strong_half)
    # the same beam with its neighbour on the surface 0.25 m nearer (the surface runs back along
    # the beam, at 7 degrees to it): those cells keep the weak miss a grazing surface needs
    toward = OccupancyGrid((100, 100), RES, (0.0, 0.0, 0.0), cfg)
    _three_beam_scan(toward, [-1.0, 0.0, 1.0], [0.5, 1.5, 1.25])
    assert np.all(toward.log_odds[ROW, 40:45] > strong_half)
    assert np.all(toward.log_odds[ROW, 40:45] < 0.0)


def test_the_centre_offset_is_measured_against_the_cells_extent_across_the_ray():
    # a ray at 45 degrees crossing each cell 0.32 cells off its centre passes well inside the cell
    # (its half extent across the ray is 0.71 cells, not 0.5): far from its endpoint it gives the
    # cell more than half the strong miss. Beams 0 and 2 (at right angles, same range) put beam 1's
    # surface head on; their own rays cross other cells.
    cfg = OccupancyConfig(miss_near_m=0.2)
    grid = OccupancyGrid((100, 100), RES, (0.0, 0.0, 0.0), cfg)
    pose = np.array([20.5 * RES, 20.05 * RES, 0.0])  # sx - sy = 0.45 cells
    r = 2.5
    grid.update(pose, np.full(3, r), np.radians([135.0, 45.0, -45.0]), np.ones(3, dtype=bool))
    u = np.array([1.0, 1.0]) / math.sqrt(2.0)
    offs, misses = [], []
    for ix in range(24, 40):  # cells 0.6-1.5 m before the endpoint
        cx = ix + 0.5
        iy = math.floor(20.05 + (cx - 20.5))  # the cell the ray crosses at the column's centre
        centre = np.array([cx, iy + 0.5]) * RES - pose[:2]
        offs.append(abs(centre @ np.array([-u[1], u[0]])) / RES)
        misses.append(grid.log_odds[iy, ix])
    np.testing.assert_allclose(offs, 0.45 / math.sqrt(2.0), atol=1e-9)
    strong_half = cfg.l_miss + 0.5 * (cfg.l_miss_far - cfg.l_miss)
    assert np.all(np.array(misses) < strong_half)
