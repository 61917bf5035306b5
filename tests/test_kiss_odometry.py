"""KISS-ICP 2D odometry: motion recovered in an analytic room, initial guesses, SE(2) helpers."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.core.errors import ConfigError, DataFormatError
from mapping.estimation.kiss_odometry import (
    MIN_POINTS,
    KissOdometry,
    KissOdometryConfig,
    compose,
    perturb_increments,
    pose_increments,
    run_kiss_odometry,
    scan_points,
)
from mapping.evaluation.relations import relative_motion

pytestmark = pytest.mark.simd  # re-run with numpy's AVX-512 paths off (scripts/run_tests.sh)

# A 10 m x 7 m room with a 1 m x 0.6 m pillar and a short wall stub, as segments (x0, y0, x1, y1).
ROOM = np.array(
    [
        [0.0, 0.0, 10.0, 0.0],
        [10.0, 0.0, 10.0, 7.0],
        [10.0, 7.0, 0.0, 7.0],
        [0.0, 7.0, 0.0, 0.0],
        [6.0, 2.0, 7.0, 2.0],
        [7.0, 2.0, 7.0, 2.6],
        [7.0, 2.6, 6.0, 2.6],
        [6.0, 2.6, 6.0, 2.0],
        [2.0, 7.0, 2.0, 5.5],
    ]
)


def cast(pose: np.ndarray, angles: np.ndarray, walls: np.ndarray = ROOM, max_range: float = 20.0) -> np.ndarray:
    """Exact ranges from ``pose`` along ``angles``: the nearest ray-segment intersection, NaN if none."""
    origin = pose[:2]
    d = np.column_stack([np.cos(angles + pose[2]), np.sin(angles + pose[2])])  # (B, 2) ray directions
    a = walls[:, :2]
    e = walls[:, 2:] - a  # (W, 2) segment directions
    # origin + r d = a + s e  ->  solve [d, -e] [r, s]^T = a - origin for every ray and wall
    w = a - origin
    det = d[:, None, 0] * (-e[None, :, 1]) - d[:, None, 1] * (-e[None, :, 0])  # (B, W)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = (w[None, :, 0] * (-e[None, :, 1]) - w[None, :, 1] * (-e[None, :, 0])) / det
        s = (d[:, None, 0] * w[None, :, 1] - d[:, None, 1] * w[None, :, 0]) / det
    hit = (np.abs(det) > 1e-12) & (r > 1e-9) & (s >= 0.0) & (s <= 1.0)
    r = np.where(hit, r, np.inf).min(axis=1)
    return np.where(r <= max_range, r, np.nan)


def room_sequence(steps: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses along an arc through the room and their noise-free 360-beam scans."""
    angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    k = np.arange(steps)
    poses = np.column_stack([2.5 + 0.12 * k, 3.0 + 0.04 * k, 0.3 + np.radians(3.0) * k])
    ranges = np.stack([cast(p, angles) for p in poses])
    return poses, ranges, angles


def test_cast_hits_the_walls_exactly():
    r = cast(np.array([5.0, 3.5, 0.0]), np.array([0.0, np.pi / 2, np.pi, -np.pi / 2]))
    np.testing.assert_allclose(r, [5.0, 3.5, 5.0, 3.5])
    r = cast(np.array([5.0, 2.3, 0.0]), np.array([0.0]))
    np.testing.assert_allclose(r, [1.0])  # the pillar's face at x = 6


# KISS-ICP looks for correspondences only in the 27 voxels around a point, so the voxel must be
# larger than the error of the prediction: the constant-velocity model starts from rest (a 13 cm,
# 3 deg miss on the first step) and needs a coarser voxel than a guess from odometry.
@pytest.mark.parametrize(("guess", "voxel"), [("constant-velocity", 0.2), ("exact", 0.05), ("perturbed", 0.05)])
def test_kiss_recovers_the_motion_in_a_room(guess, voxel):
    poses, ranges, angles = room_sequence()
    u = pose_increments(poses)
    increments = {
        "constant-velocity": None,
        "exact": u,
        # 3 cm and 1.5 deg off per step: KISS-ICP must correct the guess
        "perturbed": u + np.array([0.03, -0.02, np.radians(1.5)]),
    }[guess]
    cfg = KissOdometryConfig(voxel_size=voxel, max_range=20.0)
    est = run_kiss_odometry(ranges, angles, cfg, increments, initial_pose=poses[0])
    np.testing.assert_allclose(est[0], poses[0])
    dxy = np.hypot(*(est[:, :2] - poses[:, :2]).T)
    dth = np.degrees(np.abs(np.angle(np.exp(1j * (est[:, 2] - poses[:, 2])))))
    assert dxy.max() < 0.03, dxy
    assert dth.max() < 0.5, dth
    # the recovered per-step motion as well
    steps = pose_increments(est)[1:] - u[1:]
    assert np.abs(steps[:, :2]).max() < 0.02


def test_register_returns_world_poses_and_skips_sparse_scans():
    poses, ranges, angles = room_sequence(4)
    odo = KissOdometry(KissOdometryConfig(voxel_size=0.05, max_range=20.0), initial_pose=poses[0])
    out = [odo.register(scan_points(ranges[0], angles), initial_guess=np.array([9.0, 9.0, 1.0]))]
    np.testing.assert_allclose(out[0], poses[0])  # the first scan's guess is ignored
    u = pose_increments(poses)
    out.append(odo.register(scan_points(ranges[1], angles), u[1]))
    # too few returns: not registered, the pose is the guess composed onto the last pose
    sparse = scan_points(ranges[2], angles)[: MIN_POINTS - 1]
    out.append(odo.register(sparse, np.array([0.5, 0.0, 0.1])))
    np.testing.assert_allclose(out[2], compose(out[1], [0.5, 0.0, 0.1]), atol=1e-9)
    assert odo.frames == 3
    assert np.hypot(*(out[1][:2] - poses[1][:2])) < 0.02
    with pytest.raises(DataFormatError, match="points_xy"):
        odo.register(np.zeros((5, 3)))


def test_pose_increments_compose_back_to_the_trajectory(rng):
    poses = np.column_stack([rng.normal(size=20), rng.normal(size=20), rng.uniform(-np.pi, np.pi, 20)])
    u = pose_increments(poses)
    np.testing.assert_array_equal(u[0], 0.0)
    rebuilt = [poses[0]]
    for k in range(1, 20):
        rebuilt.append(compose(rebuilt[-1], u[k]))
    np.testing.assert_allclose(np.array(rebuilt), poses, atol=1e-10)
    np.testing.assert_allclose(relative_motion(poses[3], compose(poses[3], u[7])), u[7], atol=1e-12)


def test_perturb_increments_is_seeded_and_proportional_to_distance():
    u = np.tile([0.5, 0.0, 0.2], (20000, 1))
    u[:100] = 0.0
    a = perturb_increments(u, np.random.default_rng(1))
    b = perturb_increments(u, np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a[:100], 0.0)  # no distance, no noise
    e = a[100:] - u[100:]
    assert np.std(e[:, 0]) == pytest.approx(0.05 * 0.5, rel=0.03)
    assert np.std(e[:, 1]) == pytest.approx(0.05 * 0.5, rel=0.03)
    assert np.std(e[:, 2]) == pytest.approx(np.radians(2.0) * 0.5, rel=0.03)
    assert not np.array_equal(a, perturb_increments(u, np.random.default_rng(2)))


def test_scan_points_drop_no_returns():
    p = scan_points(np.array([1.0, np.nan, 2.0]), np.array([0.0, 0.5, np.pi / 2]))
    np.testing.assert_allclose(p, [[1.0, 0.0], [0.0, 2.0]], atol=1e-12)


@pytest.mark.parametrize(
    "kwargs",
    [{"voxel_size": 0.0}, {"max_range": -1.0}, {"min_range": 40.0}, {"fixed_threshold": 0.0}, {"max_num_threads": -1}],
)
def test_config_rejects_impossible_values(kwargs):
    with pytest.raises(ConfigError, match="KissOdometryConfig"):
        KissOdometryConfig(**kwargs)


def test_config_maps_onto_kiss_icp():
    cfg = KissOdometryConfig(voxel_size=0.2, max_range=60.0, fixed_threshold=0.3).to_kiss()
    assert cfg.data.deskew is False
    assert cfg.mapping.voxel_size == 0.2
    assert cfg.data.max_range == 60.0
    assert cfg.adaptive_threshold.fixed_threshold == 0.3
