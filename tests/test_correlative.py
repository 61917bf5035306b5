"""The correlative scan matcher: likelihood field, exact branch and bound, prior, local map."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from mapping.core.errors import ConfigError
from mapping.estimation.correlative import CorrelativeConfig, _block_max, correlative_match, likelihood_field
from mapping.estimation.point_map import PointMap
from mapping.estimation.prealign import PrealignConfig, prealign
from mapping.estimation.scan_filter import ScanFilterConfig

pytestmark = pytest.mark.simd  # re-run with numpy's AVX-512 paths off (scripts/run_tests.sh)


def _segments(*corners: tuple[float, float], spacing: float = 0.02) -> np.ndarray:
    """Points every ``spacing`` metres along the polyline through ``corners``."""
    out = []
    for a, b in itertools.pairwise(corners):
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(2, int(np.hypot(*(b - a)) / spacing))
        t = np.linspace(0.0, 1.0, n, endpoint=False)[:, None]
        out.append(a * (1 - t) + b * t)
    return np.vstack(out)


# an L-shaped room with a box in it (metres)
ROOM = np.vstack(
    [
        _segments((0, 0), (10, 0), (10, 6), (4, 6), (4, 10), (0, 10), (0, 0)),
        _segments((6, 2), (7, 2), (7, 3), (6, 3), (6, 2)),
    ]
)


def _robot_frame(world: np.ndarray, pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The points in front of the robot at ``pose`` (a 180 deg scan, no occlusion), with 1 cm noise."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    d = world - pose[:2]
    q = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
    q = q[q[:, 0] > 0.0]
    return q + rng.normal(0.0, 0.01, q.shape)


def test_block_max_is_the_maximum_over_the_block_after_each_cell(rng):
    L = rng.random((17, 23)).astype(np.float32)
    for f in (1, 2, 3, 8):
        C = _block_max(L, f)
        ref = np.array([[L[r : r + f, c : c + f].max() for c in range(23)] for r in range(17)])
        assert np.array_equal(C, ref)


def test_likelihood_field_is_one_on_the_map_and_falls_off_with_distance():
    field = likelihood_field(np.array([[1.025, 1.025]]), (0.0, 0.0, 2.0, 2.0), 0.05, 0.1, 4)
    assert field.L.shape == (40, 40)
    assert field.L[20, 20] == pytest.approx(1.0)
    assert field.L[20, 22] == pytest.approx(math.exp(-0.5 * (0.1 / 0.1) ** 2), rel=1e-5)  # 2 cells = 0.1 m
    assert field.L[20, 27] == 0.0  # beyond 3 sigma
    assert field.C[17, 17] == pytest.approx(1.0) and field.C[16, 16] < 1.0  # blocks from (17, 17) reach (20, 20)


def test_branch_and_bound_finds_the_exhaustive_optimum_and_recovers_a_large_error(rng):
    truth = np.array([3.0, 3.0, 0.4])
    pts = _robot_frame(ROOM, truth, rng)
    # 0.8 m and 30 deg off: far outside ICP's basin
    guess = truth + np.array([0.8, -0.5, math.radians(30.0)])
    results = []
    for f in (8, 1):  # coarse_factor 1 scores every candidate (no bound)
        cfg = CorrelativeConfig(enabled=True, coarse_factor=f, prior_sigma_m=1e3)
        field = likelihood_field(ROOM, (-2.0, -2.0, 12.0, 12.0), cfg.resolution_m, cfg.sigma_m, f)
        results.append(correlative_match(field, guess, pts, cfg))
    (pose, score), (exhaustive, best) = results
    assert np.array_equal(pose, exhaustive) and score == pytest.approx(best)
    assert score > 0.7
    assert np.hypot(*(pose[:2] - truth[:2])) <= 0.08 and abs(pose[2] - truth[2]) <= math.radians(1.0)


def test_prior_decides_along_a_featureless_corridor(rng):
    corridor = np.vstack([_segments((-20, -1), (20, -1)), _segments((-20, 1), (20, 1))])
    truth = np.array([0.0, 0.2, 0.0])
    pts = _robot_frame(corridor, truth, rng)
    pts = pts[np.hypot(*pts.T) < 8.0]  # the ends are out of reach
    guess = truth + np.array([0.6, 0.3, math.radians(8.0)])
    cfg = CorrelativeConfig(enabled=True)
    field = likelihood_field(corridor, (-12.0, -4.0, 12.0, 4.0), cfg.resolution_m, cfg.sigma_m, cfg.coarse_factor)
    pose, _ = correlative_match(field, guess, pts, cfg)
    # across the corridor and in heading the scan decides; along it the prediction does
    assert abs(pose[1] - truth[1]) <= 0.05 and abs(pose[2] - truth[2]) <= math.radians(1.0)
    assert abs(pose[0] - guess[0]) <= 0.05


def test_no_match_keeps_the_prediction(rng):
    cfg = CorrelativeConfig(enabled=True)
    empty = likelihood_field(np.zeros((0, 2)), (0.0, 0.0, 5.0, 5.0), cfg.resolution_m, cfg.sigma_m, 8)
    guess = np.array([2.0, 2.0, 0.1])
    pose, score = correlative_match(empty, guess, _robot_frame(ROOM, guess, rng), cfg)
    assert np.array_equal(pose, guess) and score == 0.0
    pose, score = correlative_match(empty, guess, np.zeros((2, 2)), cfg)
    assert np.array_equal(pose, guess) and score == 0.0


def test_prealign_with_the_correlative_search_reaches_icp_precision(rng):
    truth = np.array([3.0, 3.0, 0.4])
    pts = _robot_frame(ROOM, truth, rng)
    point_map = PointMap((-2.0, 12.0, -2.0, 12.0), 0.05)
    point_map.insert(ROOM)
    guess = truth + np.array([-0.9, 0.6, math.radians(-40.0)])
    plain, _ = prealign(point_map, guess, pts, PrealignConfig(prior_weight=0.0))
    assert np.hypot(*(plain[:2] - truth[:2])) > 0.1 or abs(plain[2] - truth[2]) > math.radians(2.0)
    cfg = PrealignConfig(prior_weight=0.0, correlative=CorrelativeConfig(enabled=True))
    pose, n = prealign(point_map, guess, pts, cfg)
    assert n > 0.9 * len(pts)
    assert np.hypot(*(pose[:2] - truth[:2])) < 0.01 and abs(pose[2] - truth[2]) < math.radians(0.2)


def test_local_map_keeps_only_the_last_scans():
    from mapping.estimation.prealign import LocalMap

    angles = np.radians(np.arange(-90.0, 90.0))
    local = LocalMap(3, ScanFilterConfig(densify_jump_abs=0.0, densify_jump_rel=0.0))  # no densifying
    for k in range(5):
        ranges = np.full(angles.shape, 2.0 + k)  # scan k: a circle of radius 2 + k around the origin
        local.add(np.zeros(3), ranges, angles, np.arange(angles.size) % 2 == 0)
    radii = np.hypot(*local.point_map().points().T)
    assert len(local.scans) == 3 and set(np.round(radii).astype(int)) == {4, 5, 6}
    assert len(radii) == 3 * 90


@pytest.mark.parametrize(
    ("option", "value", "match"),
    [
        ("linear_window_m", 0.0, "linear_window_m"),
        ("angular_window_deg", 200.0, "angular_window_deg"),
        ("coarse_factor", 0, "coarse_factor"),
        ("sigma_m", float("nan"), "sigma_m"),
        ("min_score", 1.5, "min_score"),
        ("max_points", 2, "max_points"),
        ("resolution_m", 0.001, "coarser resolution_m"),
        ("max_range_m", float("inf"), "max_range_m"),
        ("angular_step_deg", 0.001, "coarser step"),
    ],
)
def test_impossible_options_are_refused(option, value, match):
    with pytest.raises(ConfigError, match=match):
        CorrelativeConfig(**{option: value})
    with pytest.raises(ConfigError, match="local_scans"):
        PrealignConfig(local_scans=-1)
