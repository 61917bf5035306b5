"""The front end's match score: the observed free space of a submap, and the search that uses it (issue 13, session 12)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.core.se2 import relative
from mapping.estimation.correlative import (
    CorrelativeConfig,
    FreeSpace,
    cast_free_space,
    field_pyramid,
    pyramid_depth,
    pyramid_match,
)
from mapping.estimation.lidar_slam import LidarSlam, LidarSlamConfig
from tests.search_oracle import exhaustive_match

pytestmark = pytest.mark.simd


def test_free_space_marks_a_beams_free_stretch_and_neither_the_surface_nor_what_lies_beyond():
    res = 0.05
    one = 1.0 - math.exp(-1.0)
    # one beam from (1, 2.5) along +x to its return at x = 5.01 m, 0.3 m clearance: free to x = 4.71 m
    free = cast_free_space(None, np.array([1.0, 2.5, 0.0]), np.array([[4.01, 0.0]]), 0.3, res)
    i0, j0 = free.cell0
    row = 50 - j0  # the lattice row of y = 2.5 m
    col = (np.arange(free.E.shape[1]) + i0 + 0.5) * res  # cell centres, m
    crossed = (col > 1.0) & (col < 4.75)  # from the sensor's cell to 0.3 m short of the return
    np.testing.assert_allclose(free.E[row, crossed], one, rtol=1e-6)
    assert np.all(free.E[row, col > 4.75] == 0.0)  # the clearance, the return and beyond: not seen free
    assert np.all(free.E[row, col < 0.95] == 0.0)  # behind the sensor
    assert np.count_nonzero(free.E) == np.count_nonzero(crossed)  # only the beam's own cells
    # the same beam again: twice the evidence, 1 - exp(-2); a beam to the other side grows the grid and keeps
    # what the grid held, cell for cell of the lattice
    free = cast_free_space(free, np.array([1.0, 2.5, 0.0]), np.array([[4.01, 0.0]]), 0.3, res)
    np.testing.assert_allclose(free.E[row, crossed], 1.0 - math.exp(-2.0), rtol=1e-6)
    grown = cast_free_space(free, np.array([1.0, 2.5, math.pi]), np.array([[6.0, 0.0]]), 0.3, res)
    di, dj = i0 - grown.cell0[0], j0 - grown.cell0[1]
    assert di > 0 and dj >= 0
    back = grown.E[row + dj, di : di + free.E.shape[1]]
    np.testing.assert_allclose(back[crossed][1:], 1.0 - math.exp(-2.0), rtol=1e-6)
    assert back[crossed][0] == pytest.approx(1.0 - math.exp(-3.0), rel=1e-6)  # the sensor's cell: all three beams
    lcol = (np.arange(grown.E.shape[1]) + grown.cell0[0] + 0.5) * res
    np.testing.assert_allclose(grown.E[row + dj, (lcol > -4.65) & (lcol < 0.95)], one, rtol=1e-6)


def test_the_score_keeps_the_share_of_returns_the_free_space_does_not_contradict():
    # a beam's free stretch along y = 2.5 m, and a surface across it at x = 3 m (seen later: a door that
    # closed); three returns on the surface and a fourth: on the surface it costs nothing (a surface's cells
    # carry no evidence), in the free stretch it costs its evidence, in space no beam crossed nothing
    res = 0.05
    L = np.zeros((100, 160), np.float32)
    L[40:61, 60] = 1.0  # x = 3.0 m, y = 2.0-3.05 m
    pyr = field_pyramid(L, (0.0, 0.0), res, 3)
    free = cast_free_space(None, np.array([1.0, 2.5, 0.0]), np.array([[6.0, 0.0]]), 0.3, res)
    cfg = CorrelativeConfig(
        enabled=True, linear_window_m=0.05, angular_window_deg=0.0, resolution_m=res, max_points=10, min_score=0.0
    )
    one = 1.0 - math.exp(-1.0)
    wall = [[3.02, 2.02], [3.02, 2.52], [3.02, 3.02]]
    for fourth, expect in (([3.02, 2.62], 1.0), ([4.02, 2.52], 0.75 * (1.0 - 0.5 * one / 4)), ([4.02, 0.52], 0.75)):
        pts = np.array([*wall, fourth])
        got, score = pyramid_match(pyr, np.zeros(3), pts, cfg, free=free, free_weight=0.5)
        assert np.array_equal(got, np.zeros(3))  # every other cell of the window moves the three off the surface
        assert score == pytest.approx(expect, rel=1e-6)


@pytest.mark.parametrize("free_weight", [0.3, 1.0])
def test_pyramid_search_with_observed_free_space_finds_the_exhaustive_best_pose(rng, free_weight):
    # a random field and a random free-space grid: the penalty, applied at the leaves only, must leave
    # the search exact (the bounds of the positive points stay bounds of the lowered score)
    res = 0.05
    L = rng.random((100, 110)).astype(np.float32) ** 3
    Er = rng.random((100, 110)).astype(np.float32)
    pts = rng.uniform(-1.5, 1.5, (70, 2))
    w = np.where(np.arange(70) % 3 == 0, -0.4, rng.uniform(0.5, 2.0, 70))  # the returns weighted unequally
    cfg = CorrelativeConfig(
        enabled=True,
        linear_window_m=0.5,
        angular_window_deg=6.0,
        angular_step_deg=2.0,
        resolution_m=res,
        prior_sigma_m=1.5,
        prior_sigma_deg=20.0,
        max_points=1000,
        min_score=0.0,
    )
    pose = np.array([2.6, 2.5, 0.25])
    pyr = field_pyramid(L, (0.0, 0.0), res, pyramid_depth(0.5, res))
    # the evidence on a grid of its own, offset from the field's by whole cells (as a submap's is)
    E = np.zeros((130, 120), np.float32)
    E[7:107, 3:113] = Er
    free = FreeSpace(E, (-3, -7), res)
    _, plain = pyramid_match(pyr, pose, pts, cfg, w)
    _, score = pyramid_match(pyr, pose, pts, cfg, w, free=free, free_weight=free_weight)
    expect, _ = exhaustive_match(L, Er, free_weight, res, pose, pts, w, cfg, cfg.prior_sigma_m)
    assert expect > 0.0 and score == pytest.approx(expect, rel=1e-9)
    assert score < plain  # the evidence is positive wherever the points fall: the penalty is felt
    _, off = pyramid_match(pyr, pose, pts, cfg, w, free=free, free_weight=0.0)
    assert off == plain


def _front_end_to(scans, k_last: int, config: LidarSlamConfig) -> tuple[np.ndarray, np.ndarray]:
    """The front end's step into scan ``k_last`` and the reference's (no loop closure: the front end alone)."""
    slam = LidarSlam(config, scans.poses[0])
    for k in range(k_last + 1):
        slam.step(scans.ranges[k], scans.angles, None)
    return relative(slam.local[k_last - 1], slam.local[k_last]), relative(scans.poses[k_last - 1], scans.poses[k_last])


def test_orebro_with_range_noise_takes_scan_216_the_reference_way_only_with_the_observed_free_space(shared_lidar):
    # orebro with 2 cm of range noise (bench-logs --variant noise-2cm, seed 0): at scan 216 the robot enters a
    # room the submap has seen only through a door; without the test of the submap's free space the search
    # puts the scan 1.3 m and 14 deg off, its returns in the stretch between the door and the far wall that
    # the submap's beams crossed (docs/real_logs.md, "Match score under range noise (session 12, score)")
    from mapping.commands.bench_logs import variant_scans
    from mapping.sources.logreader import read_log

    scans = variant_scans(read_log(shared_lidar / "orebro-corrected.log.gz").scans, "noise-2cm")
    off = {"loop_closure": False}
    got, ref = _front_end_to(scans, 216, LidarSlamConfig(observed_free_weight=1.0, **off))
    e = relative(ref, got)
    assert math.hypot(e[0], e[1]) < 0.1 and abs(math.degrees(e[2])) < 1.0
    got, ref = _front_end_to(scans, 216, LidarSlamConfig(observed_free_weight=0.0, **off))
    e = relative(ref, got)
    assert math.hypot(e[0], e[1]) > 1.0 and abs(math.degrees(e[2])) > 10.0
