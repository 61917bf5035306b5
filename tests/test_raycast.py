"""Ray casting: exact ranges against analytic references, labels, unknown cells, movers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from floorplans.floorplan import FREE, OCCUPIED, UNKNOWN, Floorplan
from mapping.core.errors import ConfigError
from sim_lidar.raycast import NO_RETURN, STATIC, MoverShapes, Raycaster, throughput
from tests.conftest import box_world, with_unknown_border

BOXES = ((30, 20, 40, 30), (60, 70, 63, 120), (100, 10, 150, 14), (120, 100, 121, 101), (170, 40, 180, 90))
WIDTH, HEIGHT, WALL = 200, 150, 2


def _rects_of(plan: Floorplan, cells) -> np.ndarray:
    """World rectangles ``(x0, y0, x1, y1)`` of cell ranges ``(ix0, iy0, ix1, iy1)``."""
    ox, oy = plan.origin[:2]
    r = plan.resolution
    return np.array([[ox + a * r, oy + b * r, ox + c * r, oy + d * r] for a, b, c, d in cells], dtype=np.float64)


def _slab_reference(rects: np.ndarray, origin: np.ndarray, angles: np.ndarray, touch: float = 1e-10) -> np.ndarray:
    """Distance along each ray to the nearest closed rectangle (Kay & Kajiya slabs); inf if none.

    A ray passing within ``touch`` metres of a corner touches the rectangle (rounding decides
    otherwise which side of an exact corner a 45-degree beam from a cell centre passes)."""
    d = np.stack([np.cos(angles), np.sin(angles)], axis=1)[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (rects[None, :, 0:2] - origin) / d
        t2 = (rects[None, :, 2:4] - origin) / d
    t_in = np.minimum(t1, t2).max(axis=2)
    t_out = np.maximum(t1, t2).min(axis=2)
    hit = (t_in <= t_out + touch) & (t_out >= 0.0)
    return np.where(hit, np.maximum(t_in, 0.0), np.inf).min(axis=1)


def _random_free_points(plan: Floorplan, n: int, rng: np.random.Generator) -> np.ndarray:
    xmin, xmax, ymin, ymax = plan.extent
    out = []
    while len(out) < n:
        p = rng.uniform([xmin, ymin], [xmax, ymax])
        if plan.value_at(p) == FREE:
            out.append(p)
    return np.array(out)


@pytest.fixture(scope="module")
def world() -> tuple[Floorplan, np.ndarray]:
    plan = box_world(width=WIDTH, height=HEIGHT, origin=(-1.3, 0.7, 0.0), boxes=BOXES, wall=WALL)
    walls = (
        (0, 0, WIDTH, WALL),
        (0, HEIGHT - WALL, WIDTH, HEIGHT),
        (0, 0, WALL, HEIGHT),
        (WIDTH - WALL, 0, WIDTH, HEIGHT),
    )
    return plan, _rects_of(plan, walls + BOXES)


def test_box_world_matches_slab_reference(world) -> None:
    plan, rects = world
    rc = Raycaster(plan)
    rng = np.random.default_rng(7)
    origins = _random_free_points(plan, 300, rng)
    worst = 0.0
    for o in origins:
        angles = rng.uniform(-math.pi, math.pi, 64)
        ranges, labels = rc.cast(o, angles, 50.0)
        expected = _slab_reference(rects, o, angles)
        assert np.isfinite(expected).all()  # a closed room: every beam hits
        assert (labels == STATIC).all()
        worst = max(worst, float(np.abs(ranges - expected).max()))
    assert worst < 1e-6


def test_cluttered_grid_matches_brute_force() -> None:
    """Scattered single occupied cells (and unknown ones, which must not block) against slabs on
    every occupied cell; exercises the open-space jumps next to many small obstacles."""
    rng = np.random.default_rng(21)
    occ = np.full((90, 120), FREE, dtype=np.int8)
    occ[rng.random(occ.shape) < 0.01] = OCCUPIED
    occ[rng.random(occ.shape) < 0.05] = UNKNOWN
    plan = Floorplan(occupancy=occ, resolution=0.1, origin=(2.0, -3.0, 0.0))
    iy, ix = np.nonzero(occ == OCCUPIED)
    rects = _rects_of(plan, np.stack([ix, iy, ix + 1, iy + 1], axis=1))
    rc = Raycaster(plan)
    for o in _random_free_points(plan, 60, rng):
        angles = rng.uniform(-math.pi, math.pi, 60)
        ranges, labels = rc.cast(o, angles, 100.0)
        expected = _slab_reference(rects, o, angles)
        hit = np.isfinite(expected)
        assert hit.any() and (~hit).any()
        np.testing.assert_allclose(ranges[hit], expected[hit], atol=1e-6, rtol=0)
        assert np.isnan(ranges[~hit]).all() and (labels[~hit] == NO_RETURN).all()


def test_axis_aligned_and_diagonal_beams(world) -> None:
    """Beams parallel to the grid axes (a zero direction component) and along diagonals."""
    plan, rects = world
    rc = Raycaster(plan)
    angles = np.array([0.0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4, -3 * math.pi / 4])
    for o in _random_free_points(plan, 50, np.random.default_rng(3)):
        ranges, _ = rc.cast(o, angles, 50.0)
        np.testing.assert_allclose(ranges, _slab_reference(rects, o, angles), atol=1e-6, rtol=0)


def test_cell_centre_origins_and_standard_beams(world) -> None:
    """Cell-centre origins with headings on the axes: the 45-degree beams pass exactly through
    cell corners, and a box corner they touch stops them."""
    plan, rects = world
    rc = Raycaster(plan)
    free = np.argwhere(plan.free)[::53]
    origins = plan.cell_to_world(free[:, ::-1])
    angles = -math.pi + 2 * math.pi / 360 * np.arange(360)
    worst = 0.0
    for k, o in enumerate(origins):
        a = angles + (k % 4) * math.pi / 2
        ranges, _ = rc.cast(o, a, 50.0)
        worst = max(worst, float(np.abs(ranges - _slab_reference(rects, o, a)).max()))
    assert len(origins) > 300 and worst < 1e-6


def test_diagonal_wall_does_not_leak() -> None:
    n = 60
    occ = np.full((n, n), FREE, dtype=np.int8)
    k = np.arange(n)
    occ[n - 1 - k, k] = OCCUPIED  # an 8-connected anti-diagonal wall, cells touching at corners
    rc = Raycaster(Floorplan(occupancy=occ, resolution=0.05))
    for i in range(2, 25):
        o = (np.array([i, i]) + 0.5) * 0.05  # cell centres below the wall
        ranges, labels = rc.cast(o, np.array([math.pi / 4]), 10.0)
        # The first corner on the wall is at (n/2, n/2) cells.
        assert labels[0] == STATIC and ranges[0] == pytest.approx(math.sqrt(2) * (n / 2 - i - 0.5) * 0.05, abs=1e-9)


def test_max_range_cuts_to_no_return(world) -> None:
    plan, rects = world
    rc = Raycaster(plan)
    rng = np.random.default_rng(11)
    max_range = 1.5
    for o in _random_free_points(plan, 40, rng):
        angles = rng.uniform(-math.pi, math.pi, 90)
        ranges, labels = rc.cast(o, angles, max_range)
        expected = _slab_reference(rects, o, angles)
        near = expected <= max_range - 1e-9
        far = expected > max_range + 1e-9
        np.testing.assert_allclose(ranges[near], expected[near], atol=1e-6, rtol=0)
        assert np.isnan(ranges[far]).all()
        assert (labels[far] == NO_RETURN).all() and (labels[near] == STATIC).all()


def test_cast_batch_equals_cast(world) -> None:
    plan, _ = world
    rc = Raycaster(plan)
    rng = np.random.default_rng(5)
    origins = _random_free_points(plan, 300, rng)
    headings = rng.uniform(-math.pi, math.pi, 300)
    angles = -math.pi + 2 * math.pi / 180 * np.arange(180)
    batch = rc.cast_batch(origins, angles, headings, 4.0)  # large enough for the threaded kernel
    assert batch.shape == (300, 180)
    assert np.isnan(batch).any() and np.isfinite(batch).any()
    np.testing.assert_array_equal(rc.cast_batch(origins[:20], angles, headings[:20], 4.0), batch[:20])
    for i in range(300):
        single, _ = rc.cast(origins[i], angles + headings[i], 4.0)
        np.testing.assert_array_equal(np.isnan(single), np.isnan(batch[i]))
        np.testing.assert_allclose(batch[i], single, atol=1e-9, rtol=0, equal_nan=True)


def test_rasterised_disc_within_half_a_cell() -> None:
    """Hits on a rasterised disc (cells whose centre is inside) lie within half a cell of the circle
    in the max norm: the hit is on an edge between a cell centred inside and one centred outside."""
    n, res = 160, 0.05
    c, R = np.array([80.2, 79.6]), 31.3  # cells
    iy, ix = np.mgrid[0:n, 0:n]
    occ = np.where(np.hypot(ix + 0.5 - c[0], iy + 0.5 - c[1]) <= R, OCCUPIED, FREE).astype(np.int8)
    rc = Raycaster(Floorplan(occupancy=occ, resolution=res))
    rng = np.random.default_rng(2)
    theta = rng.uniform(-math.pi, math.pi, 400)
    dist = rng.uniform(R + 2, R + 45, 400)
    origins = c + dist[:, None] * np.stack([np.cos(theta), np.sin(theta)], axis=1)
    keep = (origins > 0).all(axis=1) & (origins < n).all(axis=1)
    n_hits = 0
    for o in origins[keep]:
        aim = math.atan2(c[1] - o[1], c[0] - o[0])
        angles = aim + rng.uniform(-0.6, 0.6, 16)
        ranges, _ = rc.cast(o * res, angles, 20.0)
        d = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        # Perpendicular distance from the centre to each ray's line, in cells.
        miss = np.abs((c[0] - o[0]) * d[:, 1] - (c[1] - o[1]) * d[:, 0])
        assert np.isfinite(ranges[miss < R - 1.0]).all()  # clearly through the disc: hit
        assert np.isnan(ranges[miss > R + 1.0]).all()  # clearly past it (the plan has no walls)
        hit = np.isfinite(ranges)
        p = o + ranges[hit, None] / res * d[hit]  # hit points, cells
        ax, ay = np.abs(p[:, 0] - c[0]), np.abs(p[:, 1] - c[1])
        nearest = np.hypot(np.maximum(ax - 0.5, 0.0), np.maximum(ay - 0.5, 0.0))
        farthest = np.hypot(ax + 0.5, ay + 0.5)
        assert (nearest <= R + 1e-9).all() and (farthest >= R - 1e-9).all()
        # Along the beam the error is at most half a cell diagonal.
        assert (np.abs(np.hypot(p[:, 0] - c[0], p[:, 1] - c[1]) - R) <= math.sqrt(0.5) + 1e-9).all()
        n_hits += int(hit.sum())
    assert n_hits > 1000


def _labels_scene() -> Floorplan:
    """A 6 m x 4 m room whose east wall has a 1 m gap; beyond it 1 m of unknown cells, then the grid edge."""
    res = 0.05
    occ = np.full((80, 140), UNKNOWN, dtype=np.int8)
    occ[:, :120] = FREE
    occ[:2, :122] = OCCUPIED
    occ[-2:, :122] = OCCUPIED
    occ[:, :2] = OCCUPIED
    occ[:, 120:122] = OCCUPIED
    occ[30:50, 120:122] = FREE  # the gap, y in [1.5, 2.5) m
    return Floorplan(occupancy=occ, resolution=res, name="labels_scene")


def test_labels_mover_static_no_return() -> None:
    plan = _labels_scene()
    rc = Raycaster(plan)
    origin = np.array([1.0, 1.0])
    # A disc mover (index 2, so label 3) in front of the west wall, 0.6 m from the origin.
    movers = MoverShapes(discs=[[0.4, 1.0, 0.15]], disc_ids=[2])
    angles = np.linspace(-math.pi, math.pi, 721)[:-1]
    ranges, labels = rc.cast(origin, angles, 20.0, movers)
    assert labels.dtype == np.int16
    # Beams within the disc's angular radius hit it, at the analytic distance.
    half_width = math.asin(0.15 / 0.6)
    toward = np.abs(np.angle(np.exp(1j * (angles - math.pi)))) < half_width - 1e-3
    assert toward.sum() >= 20
    assert (labels[toward] == 3).all()
    f = 0.6 * np.cos(angles[toward] - math.pi)
    np.testing.assert_allclose(ranges[toward], f - np.sqrt(0.15**2 - 0.6**2 + f**2), atol=1e-9)
    # Beams through the gap (between the rays to its two edges) leave the grid: no return.
    lo = math.atan2(1.5 - 1.0, 6.0 - 1.0)
    hi = math.atan2(2.5 - 1.0, 6.1 - 1.0)
    through_gap = (angles > lo + 1e-3) & (angles < hi - 1e-3)
    assert through_gap.sum() >= 5
    assert (labels[through_gap] == NO_RETURN).all() and np.isnan(ranges[through_gap]).all()
    # Everything else hits the walls.
    rest = ~toward & ~through_gap & (np.abs(np.angle(np.exp(1j * (angles - math.pi)))) > half_width + 1e-3)
    rest &= ~((angles > lo - 1e-3) & (angles < hi + 1e-3))
    assert (labels[rest] == STATIC).all() and np.isfinite(ranges[rest]).all()
    # The straight-down beam hits the south wall's top edge at y = 0.1 m.
    k = int(np.argmin(np.abs(angles + math.pi / 2)))
    assert ranges[k] == pytest.approx(0.9, abs=1e-9) and labels[k] == STATIC


def test_mover_behind_wall_is_hidden_and_nearest_mover_wins() -> None:
    plan = _labels_scene()
    rc = Raycaster(plan)
    origin = np.array([3.0, 2.0])
    movers = MoverShapes(
        discs=[[3.0, -0.5, 0.3], [4.0, 2.0, 0.2]],  # the first is outside the room, behind the south wall
        disc_ids=[0, 1],
        boxes=[[4.6, 2.0, 0.1, 0.5, 0.0]],  # behind disc 1 along +x
        box_ids=[4],
    )
    ranges, labels = rc.cast(origin, np.array([-math.pi / 2, 0.0, 0.3]), 20.0, movers)
    assert labels[0] == STATIC and ranges[0] == pytest.approx(1.9, abs=1e-9)
    assert labels[1] == 2 and ranges[1] == pytest.approx(0.8, abs=1e-12)
    t_box = (4.5 - 3.0) / math.cos(0.3)
    assert labels[2] == 5 and ranges[2] == pytest.approx(t_box, abs=1e-12)


def test_unknown_cells_do_not_block() -> None:
    base = box_world(width=100, height=60, boxes=())
    occ = base.occupancy.copy()
    occ[:, 40:70] = np.where(occ[:, 40:70] == FREE, UNKNOWN, occ[:, 40:70])  # an unknown band across the room
    plan = Floorplan(occupancy=occ, resolution=0.05)
    rc = Raycaster(plan)
    origin = np.array([1.0, 1.5])
    ranges, labels = rc.cast(origin, np.array([0.0, 0.3]), 20.0)
    # The east wall's inner face is at x = 98 cells = 4.9 m.
    np.testing.assert_allclose(ranges, [3.9, 3.9 / math.cos(0.3)], atol=1e-9)
    assert (labels == STATIC).all()


def test_unknown_border_and_outside_grid() -> None:
    plan = with_unknown_border(box_world(width=60, height=40, boxes=()), cells=6)
    rc = Raycaster(plan)
    # Inside the room the walls still bound every beam.
    ranges, _ = rc.cast([1.0, 1.0], np.linspace(-3, 3, 50), 20.0)
    assert np.isfinite(ranges).all()
    # From the unknown band outside the walls, a beam away from the room leaves the grid.
    ranges, labels = rc.cast([-0.2, 1.0], np.array([math.pi, 0.0]), 20.0)
    assert np.isnan(ranges[0]) and labels[0] == NO_RETURN
    assert ranges[1] == pytest.approx(0.2, abs=1e-9) and labels[1] == STATIC
    # An origin outside the grid: no return, but a mover is still hit.
    movers = MoverShapes(discs=[[-1.0, 1.0, 0.1]], disc_ids=[0])
    ranges, labels = rc.cast([-2.0, 1.0], np.array([0.0, math.pi]), 20.0, movers)
    assert labels.tolist() == [1, NO_RETURN] and ranges[0] == pytest.approx(0.9, abs=1e-12)


def test_start_inside_occupied_or_mover_is_zero() -> None:
    plan = box_world(width=60, height=40, boxes=((20, 10, 30, 20),))
    rc = Raycaster(plan)
    ranges, labels = rc.cast([1.26, 0.76], np.linspace(-3, 3, 7), 10.0)
    assert (ranges == 0.0).all() and (labels == STATIC).all()
    movers = MoverShapes(boxes=[[2.0, 1.5, 0.3, 0.2, 0.7]], box_ids=[0])
    ranges, labels = rc.cast([2.05, 1.52], np.linspace(-3, 3, 7), 10.0, movers)
    assert (ranges == 0.0).all() and (labels == 1).all()


def _polygon_reference(box: np.ndarray, origin: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Distance to an oriented box by intersecting the ray with each of its four edges."""
    cx, cy, hx, hy, yaw = box
    u = np.array([math.cos(yaw), math.sin(yaw)])
    v = np.array([-math.sin(yaw), math.cos(yaw)])
    corners = [np.array([cx, cy]) + sx * hx * u + sy * hy * v for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    out = np.full(angles.shape, np.inf)
    for a, b in zip(corners, corners[1:] + corners[:1], strict=True):
        e = b - a
        for k, ang in enumerate(angles):
            d = np.array([math.cos(ang), math.sin(ang)])
            den = d[0] * (-e[1]) - d[1] * (-e[0])
            if abs(den) < 1e-15:
                continue
            w = a - origin
            t = (w[0] * (-e[1]) - w[1] * (-e[0])) / den
            s = (d[0] * w[1] - d[1] * w[0]) / den
            if t >= 0 and 0 <= s <= 1:
                out[k] = min(out[k], t)
    return out


def test_rotated_boxes_hit_exactly() -> None:
    plan = Floorplan(occupancy=np.zeros((200, 200), dtype=np.int8), resolution=0.05)  # all free: movers only
    rc = Raycaster(plan)
    rng = np.random.default_rng(9)
    n_hits = 0
    for _ in range(40):
        box = np.array([*rng.uniform(3.0, 7.0, 2), *rng.uniform(0.1, 0.8, 2), rng.uniform(-math.pi, math.pi)])
        origin = rng.uniform(0.5, 9.5, 2)
        if abs(origin[0] - box[0]) < 1.2 and abs(origin[1] - box[1]) < 1.2:
            continue  # keep the origin outside the box
        aim = math.atan2(box[1] - origin[1], box[0] - origin[0])
        angles = aim + rng.uniform(-0.5, 0.5, 50)
        ranges, labels = rc.cast(origin, angles, 30.0, MoverShapes(boxes=[box], box_ids=[6]))
        expected = _polygon_reference(box, origin, angles)
        hit = np.isfinite(expected)
        np.testing.assert_allclose(ranges[hit], expected[hit], atol=1e-9, rtol=0)
        assert (labels[hit] == 7).all()
        assert np.isnan(ranges[~hit]).all() and (labels[~hit] == NO_RETURN).all()
        n_hits += int(hit.sum())
    assert n_hits > 300
    # A 2 x 2 box turned 45 degrees is a diamond: hit at its vertex, sqrt(2) short of the centre.
    diamond = MoverShapes(boxes=[[5.0, 5.0, 1.0, 1.0, math.pi / 4]], box_ids=[0])
    ranges, _ = rc.cast([1.0, 5.0], np.array([0.0]), 30.0, diamond)
    assert ranges[0] == pytest.approx(4.0 - math.sqrt(2.0), abs=1e-12)


def test_disc_movers_match_analytic() -> None:
    plan = Floorplan(occupancy=np.zeros((100, 100), dtype=np.int8), resolution=0.1)
    rc = Raycaster(plan)
    movers = MoverShapes(discs=[[6.0, 5.0, 0.5], [3.0, 8.0, 0.25]], disc_ids=[0, 1])
    ranges, labels = rc.cast([2.0, 5.0], np.array([0.0, math.atan2(3.0, 1.0), math.pi]), 30.0, movers)
    assert ranges[0] == pytest.approx(3.5, abs=1e-12) and labels[0] == 1
    assert ranges[1] == pytest.approx(math.hypot(1.0, 3.0) - 0.25, abs=1e-12) and labels[1] == 2
    assert np.isnan(ranges[2]) and labels[2] == NO_RETURN


def test_invalid_inputs_raise_config_error(world) -> None:
    plan, _ = world
    rc = Raycaster(plan)
    with pytest.raises(ConfigError, match="max_range"):
        rc.cast([1.0, 1.0], np.zeros(3), 0.0)
    with pytest.raises(ConfigError, match="origin"):
        rc.cast([1.0, np.nan], np.zeros(3), 5.0)
    with pytest.raises(ConfigError, match="angles"):
        rc.cast([1.0, 1.0], np.array([0.0, np.inf]), 5.0)
    with pytest.raises(ConfigError, match="angles"):
        rc.cast_batch(np.ones((2, 2)), np.array([np.nan]), np.zeros(2), 5.0)
    with pytest.raises(ConfigError, match="headings"):
        rc.cast_batch(np.ones((3, 2)), np.zeros(4), np.zeros(2), 5.0)
    with pytest.raises(ConfigError, match="disc_ids"):
        MoverShapes(discs=[[0.0, 0.0, 1.0]], disc_ids=[])
    with pytest.raises(ConfigError, match="negative"):
        MoverShapes(boxes=[[0.0, 0.0, -1.0, 1.0, 0.0]], box_ids=[0])
    assert len(MoverShapes.empty()) == 0


def test_throughput_counts_rays(world) -> None:
    plan, _ = world
    rc = Raycaster(plan)
    origins = _random_free_points(plan, 8, np.random.default_rng(1))
    rate = throughput(rc, origins, np.linspace(-3, 3, 30), np.zeros(8), 5.0, repeats=1)
    rate_movers = throughput(
        rc, origins, np.linspace(-3, 3, 30), np.zeros(8), 5.0, movers=MoverShapes(discs=[[2, 2, 0.2]], disc_ids=[0])
    )
    assert math.isfinite(rate) and rate > 0 and math.isfinite(rate_movers) and rate_movers > 0
