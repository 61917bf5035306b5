"""Tests of mapping.estimation.scan_filter: Woodbury update, point map, odometry noise, scan-to-map UKF."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.core.errors import ConfigError
from mapping.estimation.point_map import PointMap, scan_to_world
from mapping.estimation.scan_filter import (
    FilterNoise,
    ScanFilterConfig,
    ScanPoseFilter,
    _woodbury_core,
    _woodbury_small,
    odometry_covariance,
    woodbury_update,
)
from mapping.estimation.ukf import MerweScaledSigmaPoints, UnscentedKalmanFilter, make_mean_fn, make_residual_fn
from sim_lidar.raycast import Raycaster
from tests.conftest import box_world

pytestmark = pytest.mark.simd  # re-run with numpy's AVX-512 paths off (scripts/run_tests.sh)


def _range_bearing(sigmas: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """(k, 2m) interleaved range and bearing of every landmark from every sigma pose."""
    dx = landmarks[None, :, 0] - sigmas[:, None, 0]
    dy = landmarks[None, :, 1] - sigmas[:, None, 1]
    out = np.empty((sigmas.shape[0], 2 * landmarks.shape[0]))
    out[:, 0::2] = np.hypot(dx, dy)
    out[:, 1::2] = np.arctan2(dy, dx) - sigmas[:, 2:3]
    out[:, 1::2] = (out[:, 1::2] + np.pi) % (2 * np.pi) - np.pi
    return out


def _small_case(rng):
    x = np.array([1.0, -0.5, 0.3])
    P = np.diag([0.04, 0.09, 0.02]) + 0.005
    landmarks = rng.uniform(-4, 4, (6, 2))
    truth = x + rng.normal(0, 0.1, 3)
    z = _range_bearing(truth[None, :], landmarks)[0] + rng.normal(0, 0.01, 12)
    R_diag = np.tile([0.02**2, 0.01**2], 6) * rng.uniform(0.5, 2.0, 12)
    return x, P, landmarks, z, R_diag


def test_woodbury_equals_direct_ukf_update(rng):
    x, P, landmarks, z, R_diag = _small_case(rng)
    bearings = tuple(range(1, 12, 2))
    points = MerweScaledSigmaPoints(alpha=0.5, beta=2.0, kappa=0.0)
    ukf = UnscentedKalmanFilter(
        x,
        P,
        points,
        x_mean_fn=make_mean_fn((2,)),
        x_residual_fn=make_residual_fn((2,)),
        z_mean_fn=make_mean_fn(bearings),
        z_residual_fn=make_residual_fn(bearings),
    )
    ukf.update(z, lambda s: _range_bearing(s, landmarks), np.diag(R_diag))

    Wm, Wc = points.weights(3)
    assert Wc[0] < 0.0  # the case the Woodbury core must survive (no Cholesky)
    sigmas = points.sigma_points(x, P)
    Z = _range_bearing(sigmas, landmarks)
    z_hat = make_mean_fn(bearings)(Z, Wm)
    Zc = make_residual_fn(bearings)(Z, z_hat)
    nu = make_residual_fn(bearings)(z, z_hat)
    dx, dP = woodbury_update(x, sigmas, Wc, Zc, nu, R_diag)
    np.testing.assert_allclose(x + dx, ukf.x, atol=1e-9, rtol=0)
    np.testing.assert_allclose(P - dP, ukf.P, atol=1e-9, rtol=0)


def test_compiled_woodbury_core_equals_the_numpy_one(rng):
    """The fused update's loops give the numpy core's ``dx`` and ``dP`` on random cores of every scale."""
    points = MerweScaledSigmaPoints(alpha=0.5, beta=2.0, kappa=0.0)
    _, Wc = (np.array(w) for w in points.weights(3))
    for _ in range(200):
        x = rng.normal(size=3)
        L = rng.normal(size=(3, 3)) * 10 ** rng.uniform(-4, -1)
        Xc = points.sigma_points(x, L @ L.T + 1e-10 * np.eye(3)) - x
        m = int(rng.integers(3, 400))
        Zc = rng.normal(size=(7, m)) * 10 ** rng.uniform(-4, -1)
        Ri = 10 ** rng.uniform(1, 5, m)
        A = (Zc * Ri) @ Zc.T
        g = Zc @ (Ri * rng.normal(scale=1e-3, size=m))
        dx_ref, dP_ref = _woodbury_core(Xc, Wc, A, g)
        dx, dP = np.empty(3), np.empty((3, 3))
        _woodbury_small(Xc, Wc, A, g, dx, dP)
        np.testing.assert_allclose(dx, dx_ref, rtol=0, atol=1e-9 * np.abs(dx_ref).max())
        np.testing.assert_allclose(0.5 * (dP + dP.T), dP_ref, rtol=0, atol=1e-9 * np.abs(dP_ref).max())


def test_fused_scan_update_equals_woodbury(rng):
    """One pass of update_scan is the Woodbury update with the same associations and their weights.

    The residual weights are off (huge ``huber_k`` and ``chi2_cut``); each point keeps its
    association weight, Tukey's biweight of its distance to its map point at ``max_correspondence``.
    """
    # map points far apart so each scan point associates with its own landmark
    landmarks = np.array([[3.0, 0.2], [0.1, 2.5], [-2.7, 0.4], [0.3, -3.1], [2.2, 2.1], [-2.0, -1.9]])
    cfg = ScanFilterConfig(iterations=1, huber_k=1e9, chi2_cut=1e12, max_correspondence=0.5, voxel_size=0.05)
    noise = FilterNoise()
    x0 = np.array([0.02, -0.01, 0.015])
    flt = ScanPoseFilter(cfg, noise, x0, (-5.0, 5.0, -5.0, 5.0))
    flt.P = np.diag([0.01**2, 0.01**2, 0.005**2])
    flt.map.insert(landmarks)
    stored = flt.map.points()
    truth = np.zeros(3)
    z = _range_bearing(truth[None, :], stored)[0] + rng.normal(0, 0.002, 2 * len(stored))
    ranges, angles = z[0::2], z[1::2]
    x_pred, P_pred = flt.x.copy(), flt.P.copy()
    info = flt.update_scan(ranges, angles, np.ones(len(ranges), dtype=bool))
    assert info.used == len(stored) and info.iterations == 1

    Wm, Wc = flt.points.weights(3)
    sigmas = flt.points.sigma_points(x_pred, P_pred)
    # the kernel's measurement: range, and bearing relative to the measured one (wrapped)
    Z = _range_bearing(sigmas, stored)
    Z[:, 1::2] = (Z[:, 1::2] - angles + np.pi) % (2 * np.pi) - np.pi
    z_hat = Wm @ Z
    Zc = Z - z_hat
    nu = np.empty(2 * len(stored))
    nu[0::2] = ranges - z_hat[0::2]
    nu[1::2] = -z_hat[1::2]
    map_var = (cfg.voxel_size / math.sqrt(6.0)) ** 2
    R_diag = np.empty_like(nu)
    R_diag[0::2] = noise.range_sigma**2 + map_var
    R_diag[1::2] = noise.bearing_sigma**2 + map_var / ranges**2
    placed = x_pred[:2] + np.column_stack([ranges * np.cos(x_pred[2] + angles), ranges * np.sin(x_pred[2] + angles)])
    d2 = np.sum((placed - stored) ** 2, axis=1)
    w = (1.0 - d2 / cfg.max_correspondence**2) ** 2
    assert 0.9 < w.min() < 1.0  # the weights are in play
    R_diag /= np.repeat(w, 2)
    dx, dP = woodbury_update(x_pred, sigmas, Wc, Zc, nu, R_diag)
    np.testing.assert_allclose(flt.x, x_pred + dx, atol=1e-9, rtol=0)
    np.testing.assert_allclose(flt.P, P_pred - dP, atol=1e-9, rtol=0)
    # and the update moved the pose towards the truth
    assert np.linalg.norm(flt.x[:2]) < np.linalg.norm(x0[:2])
    assert abs(flt.x[2]) < abs(x0[2])


def test_point_map_nearest_matches_brute_force(rng):
    pm = PointMap((0.0, 10.0, 0.0, 8.0), 0.1)
    pts = rng.uniform([0, 0], [10, 8], (3000, 2))
    pm.insert(pts)
    means = pm.points()
    assert len(pm) == means.shape[0]
    q = rng.uniform([0, 0], [10, 8], (400, 2))
    idx, dist = pm.nearest(q, 0.35)
    d_all = np.linalg.norm(q[:, None, :] - means[None, :, :], axis=2)
    best = d_all.min(axis=1)
    within = best <= 0.35
    np.testing.assert_array_equal(idx >= 0, within)
    np.testing.assert_allclose(dist[within], best[within], atol=1e-12)
    # voxel means: every stored point is the mean of the inserted points in its voxel
    cell = np.floor(pts / 0.1).astype(int)
    c0 = cell[0]
    same = np.all(cell == c0, axis=1)
    expect = pts[same].mean(axis=0)
    assert np.min(np.linalg.norm(means - expect, axis=1)) < 1e-12


def test_point_map_remove():
    pm = PointMap((0.0, 1.0, 0.0, 1.0), 0.1)
    pm.insert(np.array([[0.05, 0.05], [0.55, 0.55]]))
    idx, _ = pm.nearest(np.array([[0.06, 0.06]]), 0.2)
    assert pm.remove(idx) == 1
    assert len(pm) == 1
    idx2, dist2 = pm.nearest(np.array([[0.06, 0.06]]), 0.2)
    assert idx2[0] == -1 and np.isinf(dist2[0])


def test_odometry_covariance_straight_step():
    noise = FilterNoise()
    t = 0.1
    Q = odometry_covariance([0.0, 0.0, 0.0], [t, 0.0, 0.0], noise)
    assert Q[0, 0] == pytest.approx(noise.alpha3 * t**2 + noise.trans_floor**2)
    var_rot = noise.alpha2 * t**2 + noise.rot_floor**2
    assert Q[2, 2] == pytest.approx(2 * var_rot)
    assert Q[1, 1] == pytest.approx(t**2 * var_rot)
    assert np.all(np.linalg.eigvalsh(Q) >= -1e-18)
    # rotated heading: the position block rotates with it
    Q90 = odometry_covariance([0.0, 0.0, math.pi / 2], [t, 0.0, 0.0], noise)
    assert Q90[1, 1] == pytest.approx(Q[0, 0]) and Q90[0, 0] == pytest.approx(Q[1, 1])


def test_filter_tracks_pose_in_static_box(rng):
    """Odometry with a bias; scan updates against the first scan's map keep the pose close."""
    plan = box_world(width=100, height=80, boxes=((30, 20, 40, 35), (60, 50, 75, 58)))
    caster = Raycaster(plan)
    angles = -np.pi + 2 * np.pi * np.arange(360) / 360
    poses = np.array([[0.5 + 0.06 * k, 2.1 + 0.005 * k, 0.01 * k] for k in range(40)])
    flt = ScanPoseFilter(ScanFilterConfig(), FilterNoise(), poses[0], (0.0, 5.0, 0.0, 4.0))

    def scan(p):
        r, _ = caster.cast(p[:2], angles + p[2], 12.0)
        return r + rng.normal(0, 0.01, r.shape)

    r0 = scan(poses[0])
    flt.insert(r0, angles, np.isfinite(r0))
    errors = []
    for k in range(1, len(poses)):
        c, s = math.cos(poses[k - 1, 2]), math.sin(poses[k - 1, 2])
        d = poses[k] - poses[k - 1]
        u = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])
        flt.predict(u * np.array([1.05, 1.0, 1.1]))  # 5 % too long, 10 % too much turn
        r = scan(poses[k])
        flt.update_scan(r, angles, np.isfinite(r))
        flt.insert(r, angles, np.isfinite(r))
        errors.append(np.hypot(*(flt.x[:2] - poses[k, :2])))
    drift_odometry = 0.05 * np.hypot(0.06, 0.005) * 39
    assert max(errors) < 0.02 < drift_odometry
    assert abs(flt.x[2] - poses[-1, 2]) < 0.01 < 0.1 * poses[-1, 2]  # odometry alone: 10 % of the turn


def test_scan_to_world_and_config_errors():
    pts = scan_to_world([1.0, 2.0, math.pi / 2], [1.0, 2.0], [0.0, math.pi / 2])
    np.testing.assert_allclose(pts, [[1.0, 3.0], [-1.0, 2.0]], atol=1e-12)
    with pytest.raises(ConfigError):
        ScanFilterConfig(iterations=0)
    with pytest.raises(ConfigError):
        FilterNoise(range_sigma=0.0)


def test_posterior_covariance_is_kept_positive_definite():
    from mapping.estimation.scan_filter import _keep_positive_definite

    rng = np.random.default_rng(7)
    for _ in range(500):
        A = rng.normal(size=(3, 3))
        P = A @ A.T * rng.uniform(1e-8, 1.0) + np.diag(rng.normal(size=3)) * rng.uniform(0.0, 0.5)
        P = 0.5 * (P + P.T)
        out = _keep_positive_definite(P, np.eye(3))
        if np.all(np.linalg.eigvalsh(P) > 0):
            assert np.array_equal(out, P)  # a valid update is returned unchanged
        else:
            assert np.all(np.linalg.eigvalsh(out) > 0)
            assert np.allclose(out, out.T)


def test_soft_target_slides_where_the_nearest_map_point_jumps():
    # a wall along y = 0 sampled every 5 cm: a query moving along it switches its nearest map
    # point halfway between two samples, where the nearest mean jumps by 5 cm; the soft target
    # moves by about as much as the query
    pm = PointMap((-1.0, 1.0, -1.0, 1.0), 0.05)
    pm.insert(np.column_stack([np.arange(-0.5, 0.5, 0.05) + 0.025, np.zeros(20)]))
    xs = np.linspace(0.02, 0.08, 601)  # crosses the boundary at x = 0.05
    queries = np.column_stack([xs, np.full(xs.shape, 0.04)])
    idx, _ = pm.nearest(queries, 0.15)
    hard = pm.means(idx)
    soft, d = pm.soft_nearest(queries, 0.15)
    assert np.max(np.abs(np.diff(hard[:, 0]))) > 0.04  # the nearest mean jumps
    assert np.max(np.abs(np.diff(soft[:, 0]))) < 5e-4  # 1e-4 m steps of the query
    np.testing.assert_allclose(soft[:, 1], 0.0, atol=1e-12)  # on the wall
    np.testing.assert_allclose(d, np.hypot(hard[:, 0] - xs, 0.04), atol=1e-12)  # the nearest's distance


def test_small_angle_series_equals_atan2_where_it_is_used():
    """The sigma points' bearing offsets by the series agree with atan2 to the rounding of a bearing."""
    from mapping.estimation.scan_filter import _SERIES_TAN, _small_angle

    rng = np.random.default_rng(5)
    d = rng.uniform(1e-3, 30.0, 2000)
    c = d * rng.uniform(-_SERIES_TAN, _SERIES_TAN, 2000)
    series = np.array([_small_angle(ci, di) for ci, di in zip(c, d, strict=True)])
    exact = np.arctan2(c, d)
    assert np.max(np.abs(series - exact)) <= 4e-18  # |angle| <= 0.01 rad: far below a bearing's ulp (4e-16)
    assert _small_angle(0.0, 1.0) == 0.0
