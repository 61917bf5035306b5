"""Lidar SLAM's search (the multi-level branch and bound) and its closure consistency check."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.core.se2 import compose, relative
from mapping.estimation.correlative import (
    CorrelativeConfig,
    LikelihoodField,
    _block_max,
    _box_prior_q,
    correlative_match,
    field_pyramid,
    pyramid_depth,
    pyramid_match,
)
from mapping.estimation.lidar_slam import LidarSlam, LidarSlamConfig
from mapping.estimation.pose_graph import LoopEdge
from tests.search_oracle import exhaustive_match

pytestmark = pytest.mark.simd


def test_pyramid_levels_are_block_maxima_and_see_blocks_that_start_before_the_field(rng):
    L = rng.random((13, 19)).astype(np.float32)
    P = field_pyramid(L, (1.0, -2.0), 0.1, 3)
    pad = 8
    assert P.levels.shape == (4, 13 + pad, 19 + pad)
    assert P.origin == pytest.approx((1.0 - pad * 0.1, -2.0 - pad * 0.1))
    padded = np.zeros((13 + pad, 19 + pad), np.float32)
    padded[pad:, pad:] = L
    for h in range(4):
        assert np.array_equal(P.levels[h], _block_max(padded, 1 << h))


def _random_search(rng, window_m: float):
    """A random field (no structure: the bound is as loose as it gets), 60 points with some negative
    weights, the search's settings and the predicted pose."""
    L = rng.random((120, 140)).astype(np.float32) ** 4
    res = 0.05
    pts = rng.uniform(-2.0, 2.0, (60, 2))
    w = np.where(rng.random(60) < 0.2, -0.5, 1.0)
    cfg = CorrelativeConfig(
        enabled=True,
        linear_window_m=window_m,
        angular_window_deg=6.0,
        angular_step_deg=2.0,
        resolution_m=res,
        prior_sigma_m=1.5,
        prior_sigma_deg=20.0,
        max_points=1000,
        min_score=0.0,
    )
    return L, res, pts, w, cfg, np.array([3.5, 3.0, 0.3])


@pytest.mark.parametrize("window_m", [0.3, 1.0, 2.5])
def test_pyramid_search_finds_the_exhaustive_best_pose(rng, window_m):
    # a random field (no structure: the bound is as loose as it gets) and points with some
    # negative weights; the best-first search must return the best score of the whole window
    L, res, pts, w, cfg, pose = _random_search(rng, window_m)
    got, score = pyramid_match(field_pyramid(L, (0.0, 0.0), res, pyramid_depth(window_m, res)), pose, pts, cfg, w)
    two_level, s2 = correlative_match(LikelihoodField(L, _block_max(L, 8), (0.0, 0.0), res, 8), pose, pts, cfg, w)
    assert score == pytest.approx(s2, abs=1e-12)
    np.testing.assert_allclose(got, two_level, atol=1e-12)
    # and by brute force over every rotation and cell of the window, with the isotropic prior and
    # with the anisotropic one (0.4 m across the heading)
    pyramid = field_pyramid(L, (0.0, 0.0), res, pyramid_depth(window_m, res))
    _, aniso = pyramid_match(pyramid, pose, pts, cfg, w, across_sigma_m=0.4)
    assert score == pytest.approx(exhaustive_match(L, None, 0.0, res, pose, pts, w, cfg, 1.5)[0], rel=1e-9)
    assert aniso == pytest.approx(exhaustive_match(L, None, 0.0, res, pose, pts, w, cfg, 0.4)[0], rel=1e-9)


@pytest.mark.parametrize("negative", [-0.2, -1.0])
def test_pyramid_search_with_many_free_space_samples_finds_the_exhaustive_best_pose(rng, negative):
    # half the points with negative weights (the free-space samples): the search cuts a pose on its
    # positive points before it sums the negative ones, which must not change the best score
    L = rng.random((100, 100)).astype(np.float32) ** 2
    res = 0.05
    pts = rng.uniform(-1.5, 1.5, (80, 2))
    w = np.where(np.arange(80) % 2 == 0, 1.0, negative)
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
    pose = np.array([2.5, 2.4, -0.2])
    pyramid = field_pyramid(L, (0.0, 0.0), res, pyramid_depth(0.5, res))
    got, score = pyramid_match(pyramid, pose, pts, cfg, w, across_sigma_m=0.6)
    assert score == pytest.approx(exhaustive_match(L, None, 0.0, res, pose, pts, w, cfg, 0.6)[0], rel=1e-12)
    # the pose returned scores what the search says it does
    n = math.ceil(0.5 / res)
    i, j = round((got[0] - pose[0]) / res) + n, round((got[1] - pose[1]) / res) + n
    assert 0 <= i <= 2 * n and 0 <= j <= 2 * n


def test_pyramid_search_keeps_the_prediction_when_no_pose_scores_above_zero(rng):
    # an empty field: every pose of the window scores 0 (a tie), and the search returns the prediction
    res = 0.05
    cfg = CorrelativeConfig(enabled=True, linear_window_m=1.0, angular_window_deg=10.0, resolution_m=res, min_score=0.0)
    pose = np.array([2.0, 2.5, 0.4])
    pyramid = field_pyramid(np.zeros((90, 100), np.float32), (0.0, 0.0), res, pyramid_depth(1.0, res))
    got, score = pyramid_match(pyramid, pose, rng.uniform(-1.0, 1.0, (40, 2)), cfg)
    assert score == 0.0
    assert np.array_equal(got, pose)


def test_two_closures_agree_only_when_they_fit_the_front_ends_motion_between_them():
    slam = LidarSlam(LidarSlamConfig(), np.zeros(3))
    # a front end's poses: a straight line, 1 m a scan, with a turn
    slam.local = [np.array([float(k), 0.0, 0.02 * k]) for k in range(80)]
    slam._rank = list(range(80))  # every scan inserted
    truth = slam.local

    def edge(i, j, shift=(0.0, 0.0, 0.0)):
        return LoopEdge(i, j, compose(relative(truth[i], truth[j]), np.array(shift)), np.eye(3), 0.9)

    assert slam._agree(edge(0, 70), edge(15, 72))
    assert slam._agree(edge(0, 70), edge(0, 74, (0.05, -0.05, 0.01)))
    assert not slam._agree(edge(0, 70), edge(15, 72, (0.4, 0.0, 0.0)))
    assert not slam._agree(edge(0, 70), edge(15, 72, (0.0, 0.0, math.radians(5.0))))
    # a lone closure waits; the second that agrees brings both into the graph, a wrong one does not
    for k in range(80):
        slam.graph.add_node(truth[k])
    assert not slam._confirm(edge(0, 70))
    assert not slam._confirm(edge(15, 71, (0.6, 0.0, 0.0)))
    assert slam._confirm(edge(15, 72))
    assert sorted((e.i, e.j) for e in slam.graph.loops) == [(0, 70), (15, 72)]


@pytest.mark.parametrize("turn_deg", [90.0, -90.0])
def test_arc_prior_takes_the_copy_of_the_scene_on_the_chord_of_the_turn(rng, turn_deg):
    # the scene twice, 0.4 m from the last pose at 45 and 135 deg, each as the scan sees it after
    # a turn on the spot of turn_deg: the prior across the heading scores both alike, and the arc
    # prior takes the one along the chord of the turn (at half the turn), not the one across it
    res = 0.05
    scan = rng.uniform(-2.0, 2.0, (80, 2))  # no self-similar structure: each copy fits at one pose only
    th = math.radians(turn_deg)
    c, s = math.cos(th), math.sin(th)
    turned = scan @ np.array([[c, s], [-s, c]])
    copies = [0.4 * np.array([math.cos(a), math.sin(a)]) for a in (math.pi / 4, 3 * math.pi / 4)]
    world = np.vstack([turned + d for d in copies])
    centres = -4.0 + res * (np.arange(160) + 0.5)
    gy, gx = np.meshgrid(centres, centres, indexing="ij")  # the field's rows are y, its columns x
    d2 = np.min((gx[..., None] - world[:, 0]) ** 2 + (gy[..., None] - world[:, 1]) ** 2, axis=2)
    L = np.exp(-0.5 * d2 / 0.04**2).astype(np.float32)
    cfg = CorrelativeConfig(
        enabled=True,
        linear_window_m=1.0,
        angular_window_deg=100.0,
        angular_step_deg=1.0,
        resolution_m=res,
        prior_sigma_m=6.0,
        prior_sigma_deg=180.0,
        max_points=1000,
        min_score=0.0,
    )
    pyr = field_pyramid(L, (-4.0, -4.0), res, pyramid_depth(1.0, res))
    got, _ = pyramid_match(pyr, np.zeros(3), scan, cfg, None, 1.0, (0.0, 0.0, 0.0, 0.3, 0.5))
    on_chord = copies[0] if turn_deg > 0 else copies[1]
    assert np.hypot(*(got[:2] - on_chord)) < 0.05  # the copies lie between the cells
    assert abs(math.degrees(got[2]) - turn_deg) < 1.5


def _prior_q(ox, oy, wt, wc, ch, sh, arc, k_turn):
    # the exact exponent of a translation's prior in _best_first's leaves (without the rotation's part)
    al, ac = ch * ox + sh * oy, -sh * ox + ch * oy
    q = 0.5 * (wt * al * al + wc * ac * ac)
    if arc[3] > 0.0:
        cv, sv = math.cos(arc[2]), math.sin(arc[2])
        tx, ty = arc[0] + cv * al - sv * ac, arc[1] + sv * al + cv * ac
        phi = 0.5 * (arc[2] + k_turn)
        along = math.cos(phi) * tx + math.sin(phi) * ty
        across = -math.sin(phi) * tx + math.cos(phi) * ty
        q += 0.5 * across**2 / (arc[3] + arc[4] * abs(along)) ** 2
    return q


@pytest.mark.parametrize("use_arc", [False, True])
def test_box_prior_bound_is_below_the_prior_at_every_translation_of_the_box(rng, use_arc):
    # the block bound's exponent never exceeds the exact one at any translation of the block (else the
    # search could cut the best pose), and it is the exact minimum when the arc is off
    arc = np.array([0.4, 0.1, 0.3, 0.3, 0.5]) if use_arc else np.zeros(5)
    for _ in range(300):
        x0, y0 = rng.uniform(-3.0, 3.0, 2)
        x1, y1 = x0 + rng.uniform(0.0, 1.5), y0 + rng.uniform(0.0, 1.5)
        th = rng.uniform(-math.pi, math.pi)
        wt, wc = 1.0 / rng.uniform(0.5, 6.0) ** 2, 1.0 / rng.uniform(0.3, 1.0) ** 2
        k_turn = rng.uniform(-1.5, 1.5)
        phi = 0.5 * (arc[2] + k_turn)
        ch, sh = math.cos(th), math.sin(th)
        args = (wt, wc, ch, sh, use_arc, arc, math.cos(phi), math.sin(phi), math.cos(arc[2]), math.sin(arc[2]))
        bound = _box_prior_q(x0, x1, y0, y1, *args)
        gx, gy = np.meshgrid(np.linspace(x0, x1, 41), np.linspace(y0, y1, 41))
        exact = [_prior_q(a, b, wt, wc, ch, sh, arc, k_turn) for a, b in zip(gx.ravel(), gy.ravel(), strict=True)]
        assert bound <= min(exact) + 1e-12
        if not use_arc:
            # the box's minimum, which the 41 x 41 grid's misses by at most 0.5 * 11 m^-2 * (1.5 m / 40)^2 = 0.008
            assert min(exact) - 0.01 <= bound


def test_pyramid_search_with_the_arc_prior_finds_the_exhaustive_best_pose(rng):
    # the tighter block bound (anisotropic prior and arc) keeps the search exact: its best score is the
    # brute-force maximum over every rotation and cell of the window
    window_m = 1.0
    L, res, pts, w, cfg, pose = _random_search(rng, window_m)
    arc = (0.3, 0.05, 0.02, 0.3, 0.5)
    _, score = pyramid_match(
        field_pyramid(L, (0.0, 0.0), res, pyramid_depth(window_m, res)), pose, pts, cfg, w, 0.4, arc
    )
    best = exhaustive_match(L, None, 0.0, res, pose, pts, w, cfg, 0.4, arc)[0]
    assert score == pytest.approx(best, rel=1e-9)


@pytest.mark.parametrize("behind", [0.3, 0.8])
def test_pyramid_search_with_a_tighter_prior_behind_the_prediction_finds_the_exhaustive_best_pose(rng, behind):
    # the split prior (behind_sigma_m along the heading behind the prediction, prior_sigma_m ahead): the
    # blocks' bounds take the smaller weight, and the search still returns the window's brute-force best
    window_m = 1.0
    L, res, pts, w, cfg, pose = _random_search(rng, window_m)
    pyramid = field_pyramid(L, (0.0, 0.0), res, pyramid_depth(window_m, res))
    _, score = pyramid_match(pyramid, pose, pts, cfg, w, 0.6, None, behind)
    assert score == pytest.approx(
        exhaustive_match(L, None, 0.0, res, pose, pts, w, cfg, 0.6, None, behind)[0], rel=1e-9
    )
    _, symmetric = pyramid_match(pyramid, pose, pts, cfg, w, 0.6)
    assert score <= symmetric  # the prior is nowhere larger than the symmetric one


def test_prior_behind_the_prediction_takes_the_step_ahead_over_a_better_fit_behind(rng):
    # the scene twice along the heading: 1.8 m behind the prediction at full strength, 0.2 m ahead of it
    # at 0.92 of that (a scan whose true pose sees beyond the submap's surfaces fits there less). With the
    # 6 m prior on both sides the copy behind wins; with 3.5 m behind (1.5 m + 1 m per m of a 2 m step,
    # LidarSlamConfig's default) the one ahead: exp(-0.5 (1.8 / 3.5)^2) = 0.88 < 0.92
    res = 0.05
    scan = rng.uniform(-2.0, 2.0, (80, 2))
    centres_x = -6.0 + res * (np.arange(240) + 0.5)
    centres_y = -4.0 + res * (np.arange(160) + 0.5)
    gy, gx = np.meshgrid(centres_y, centres_x, indexing="ij")
    L = np.zeros(gx.shape, np.float32)
    for shift, height in ((-1.8, 1.0), (0.2, 0.92)):
        d2 = np.min((gx[..., None] - scan[:, 0] - shift) ** 2 + (gy[..., None] - scan[:, 1]) ** 2, axis=2)
        L = np.maximum(L, (height * np.exp(-0.5 * d2 / 0.04**2)).astype(np.float32))
    cfg = CorrelativeConfig(
        enabled=True,
        linear_window_m=3.0,
        angular_window_deg=4.0,
        angular_step_deg=1.0,
        resolution_m=res,
        prior_sigma_m=6.0,
        prior_sigma_deg=180.0,
        max_points=1000,
        min_score=0.0,
    )
    pyr = field_pyramid(L, (-6.0, -4.0), res, pyramid_depth(3.0, res))
    pred = np.zeros(3)
    flat, _ = pyramid_match(pyr, pred, scan, cfg, None, 1.0)
    split, _ = pyramid_match(pyr, pred, scan, cfg, None, 1.0, None, 1.5 + 1.0 * 2.0)
    assert abs(flat[0] + 1.8) < 0.05 and abs(split[0] - 0.2) < 0.05
    assert abs(flat[1]) < 0.05 and abs(split[1]) < 0.05
