"""The active submap's fields kept up to date by insertion equal a rebuild from all its points, to the last bit."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.estimation.correlative import field_pyramid, raise_pyramid
from mapping.estimation.lidar_slam import LidarSlam, LidarSlamConfig
from mapping.estimation.submaps import BufferPool, Submap, field_values, smooth_field, surface_field
from mapping.sources.logreader import read_log


def _assert_same_as_rebuild(sm: Submap, depth: int, rng: np.random.Generator) -> None:
    # the live fields against smooth_field / surface_field / field_pyramid of every point so far
    pts, w = sm.points(), sm._w[: sm._count]
    f, P, s = sm.field(), sm.pyramid(depth), sm.surface_field()
    f2 = smooth_field(pts, sm.resolution, sm.sigma, sm._margin(), w)
    s2 = surface_field(pts, sm.resolution, sm.sigma, sm._margin(), sm.half_weight, w)
    P2 = field_pyramid(f2.M, f2.origin, f2.resolution, depth)
    # the live grid holds the rebuild's grid (the same cells of the lattice every grid shares) with room around
    # it, where every field is zero
    H, W = f2.M.shape
    di = round(f2.origin[0] / sm.resolution) - round(f.origin[0] / sm.resolution)
    dj = round(f2.origin[1] / sm.resolution) - round(f.origin[1] / sm.resolution)
    assert di >= 0 and dj >= 0 and f.M.shape[0] >= dj + H and f.M.shape[1] >= di + W
    inner = (slice(dj, dj + H), slice(di, di + W))
    assert np.array_equal(f.M[inner], f2.M) and _zero_outside(f.M, inner)
    pad = 1 << depth
    levels = (slice(None), slice(dj, dj + H + pad), slice(di, di + W + pad))
    assert np.array_equal(P.levels[levels], P2.levels)
    assert _zero_outside(P.levels, levels)
    assert P.origin[0] == f.origin[0] - pad * sm.resolution and P.origin[1] == f.origin[1] - pad * sm.resolution
    assert s.reach == s2.reach and np.array_equal(s.K[inner], s2.K) and _zero_outside(s.K, inner)
    reached = s2.K > 0.0  # G is only defined (and read) where a point reached the cell
    assert np.array_equal(s.G[inner][reached], s2.G[reached])
    lo, hi = pts[np.isfinite(pts).all(axis=1)].min(axis=0) - 1.0, pts[np.isfinite(pts).all(axis=1)].max(axis=0) + 1.0
    xy = rng.uniform(lo, hi, (300, 2))
    assert np.array_equal(field_values(s, xy, second=True), field_values(s2, xy, second=True))


def _zero_outside(a: np.ndarray, inside: tuple[slice, ...]) -> bool:
    # every element of `a` outside the block `inside` is zero
    out = a.copy()
    out[inside] = 0
    return not out.any()


def _walk_scans(rng: np.random.Generator, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    # a robot walking +x, then back past its start (the grid grows on its high side, then on its low side),
    # seeing the walls of a 3 m wide corridor and a few posts; some points not finite, some weights zero
    out = []
    for k in range(count):
        x = 1.5 * k if k < count // 2 else 1.5 * (count - k) - 8.0
        t = rng.uniform(-6.0, 6.0, 400)
        xy = np.column_stack([x + t, np.where(rng.random(400) < 0.5, -1.5, 1.5)])
        posts = np.column_stack([x + rng.integers(-3, 4, 40) * 1.7, rng.normal(0.0, 0.05, 40)])
        xy = np.vstack([xy, posts]) + rng.normal(0.0, 0.01, (440, 2))
        w = rng.uniform(0.0, 2.0, 440)
        w[rng.random(440) < 0.05] = 0.0
        xy[rng.integers(0, 440, 3), rng.integers(0, 2, 3)] = np.nan
        out.append((xy, w))
    return out


def test_live_fields_equal_a_rebuild_after_every_insertion(rng):
    pool = BufferPool()
    for key in ("ln", "lo", "lM", "lKr", "lGr", "lK", "lG", "lwid", "lP"):  # garbage in the pool's arrays
        pool.give(key, np.full(2_000_000, np.nan, dtype=np.float32 if key == "lP" else np.float64))
    sm = Submap(0, 0, np.zeros(3), 0.05, 0.04, 200.0, pool)
    origins = set()
    for k, (xy, w) in enumerate(_walk_scans(rng, 16)):
        sm.insert(k, xy, w)
        _assert_same_as_rebuild(sm, 5, rng)
        origins.add(sm.field().origin)
    live = sm._live
    # one build, then every scan added in place, the grid grown on both its high and its low sides (the
    # origin moved) by copying its cells
    assert live.builds == 1 and live.adds == 15 and live.grows >= 2 and len(origins) >= 2


def test_live_fields_catch_up_on_several_insertions_and_a_new_depth(rng):
    sm = Submap(0, 0, np.zeros(3), 0.05, 0.04, 200.0)
    scans = _walk_scans(rng, 10)
    for k, (xy, w) in enumerate(scans[:4]):
        sm.insert(k, xy, w)
    _assert_same_as_rebuild(sm, 5, rng)
    for k, (xy, w) in enumerate(scans[4:7]):  # three scans between two requests
        sm.insert(4 + k, xy, w)
    _assert_same_as_rebuild(sm, 6, rng)  # and another depth
    sm.drop_pyramid()
    _assert_same_as_rebuild(sm, 6, rng)
    sm.finish()  # a finished submap builds its fields from the points, the same ones
    assert sm._live is None
    f = smooth_field(sm.points(), 0.05, 0.04, sm._margin(), sm._w)
    assert np.array_equal(sm.field().M, f.M)


@pytest.mark.parametrize("shape", [(37, 50), (64, 64), (90, 41)])
def test_raised_pyramid_equals_the_pyramid_of_the_raised_field(rng, shape):
    depth = 5
    L = (rng.random(shape) * (rng.random(shape) < 0.3)).astype(np.float32)
    P = field_pyramid(L, (0.0, 0.0), 0.05, depth)
    for _ in range(5):
        rows = rng.integers(0, shape[0], 40)
        cols = rng.integers(0, shape[1], 40)
        new = L.copy()
        new[rows, cols] = np.maximum(new[rows, cols], rng.random(40).astype(np.float32))
        pad = 1 << depth
        risen = np.argwhere(new != L) + pad
        P.levels[0, pad:, pad:] = new
        raise_pyramid(P.levels, risen[:, 0], risen[:, 1], risen.shape[0])
        assert np.array_equal(P.levels, field_pyramid(new, (0.0, 0.0), 0.05, depth).levels)
        L = new


def test_intel_front_end_fields_equal_a_rebuild_at_every_scan(shared_lidar, rng):
    # the fields the front end matches against, on a real log's first 60 scans (grids growing, origins moving)
    scans = read_log(shared_lidar / "intel.gfs.log").scans
    slam = LidarSlam(LidarSlamConfig(), scans.poses[0])
    adds = {}
    for k in range(60):
        slam.step(scans.ranges[k], scans.angles)
        _assert_same_as_rebuild(slam.active[0], 7, rng)
        adds[slam.active[0].index] = slam.active[0]._live.adds
    assert sum(adds.values()) >= 20  # most scans were added in place
