"""Tests of mapping.study.landmark_slam: equality with the generic UKF, convergence, the gates, Fig. 3."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.core.errors import ConfigError
from mapping.core.se2 import wrap_angle
from mapping.estimation.gate import MOVING, STATIC, euclidean_landmark_test
from mapping.estimation.ukf import MerweScaledSigmaPoints, UnscentedKalmanFilter, make_mean_fn, make_residual_fn
from mapping.study import landmark_slam as ls
from mapping.study.landmark_slam import METHODS, LandmarkSlam, SlamConfig, run_filter
from sim_lidar.landmarks import LandmarkDatasetConfig, generate_circling_trial, generate_trial


def _random_state(rng, n_lm):
    n = 3 + 2 * n_lm
    x = np.concatenate([[1.0, 2.0, np.pi - 0.05], rng.uniform(0, 5, 2 * n_lm)])
    A = rng.normal(size=(n, n)) * 0.05
    P = A @ A.T + 1e-3 * np.eye(n)
    return x, P


@pytest.mark.parametrize(("alpha", "kappa"), [(1e-2, None), (0.5, 0.0)])
def test_kernels_equal_the_generic_ukf(rng, alpha, kappa):
    n_lm = 4
    x, P = _random_state(rng, n_lm)
    n = x.size
    odo = np.array([0.05, 0.0, 0.15])
    Q = np.diag([1e-4, 2e-4, 3e-4])
    kap = np.nan if kappa is None else kappa
    pts = MerweScaledSigmaPoints(alpha, 2.0) if kappa is None else MerweScaledSigmaPoints(alpha, 2.0, kappa)

    def fx(s):
        out = s.copy()
        out[:, 0] = s[:, 0] + odo[0] * np.cos(s[:, 2])
        out[:, 1] = s[:, 1] + odo[0] * np.sin(s[:, 2])
        out[:, 2] = s[:, 2] + odo[2]
        return out

    Qn = np.zeros((n, n))
    Qn[:3, :3] = Q
    ref = UnscentedKalmanFilter(x, P, points=pts, x_mean_fn=make_mean_fn((2,)), x_residual_fn=make_residual_fn((2,)))
    ref.predict(fx, Qn)

    xk, Pk = x.copy(), P.copy()
    L = np.zeros((n, n))
    assert ls._ukf_predict(xk, Pk, n, odo, Q, alpha, 2.0, kap, L)
    np.testing.assert_allclose(xk, ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(Pk, ref.P, rtol=0, atol=1e-9)

    cols = np.array([3 + 2 * 1, 3 + 2 * 3], dtype=np.int64)  # landmarks 1 and 3 observed
    R = np.diag([0.02**2, 0.03**2])

    def hx(s):
        out = []
        for a in cols:
            d = s[:, a : a + 2] - s[:, :2]
            out += [np.hypot(d[:, 0], d[:, 1]), wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - s[:, 2])]
        return np.column_stack(out)

    z = hx(ref.x[None])[0] + np.array([0.03, -0.02, -0.01, 0.04])
    Rn = np.kron(np.eye(2), R)
    ref.update(z, hx, Rn, z_mean_fn=make_mean_fn((1, 3)), z_residual_fn=make_residual_fn((1, 3)))
    m = 4
    zhat, S, Pxz = np.empty(m), np.empty((m, m)), np.empty((n, m))
    assert ls._ukf_measure(xk, Pk, n, cols, 2, alpha, 2.0, kap, R, zhat, S, Pxz, L)
    np.testing.assert_allclose(S, ref.S, rtol=0, atol=1e-9)
    np.testing.assert_allclose(Pxz, ref.Pxz, rtol=0, atol=1e-9)
    assert ls._apply_update(xk, Pk, n, z, zhat, S, Pxz, np.arange(m), m)
    np.testing.assert_allclose(wrap_angle(xk - ref.x), 0.0, atol=1e-9)
    np.testing.assert_allclose(Pk, ref.P, rtol=0, atol=1e-9)


def test_new_landmark_uses_linearised_augmentation():
    cfg = SlamConfig()
    P0 = np.diag([0.01, 0.02, 0.003])
    slam = LandmarkSlam(2, "conventional", x0=np.array([1.0, -1.0, 0.3]), P0=P0, config=cfg)
    r, b = 2.0, 0.4
    slam.step(np.zeros(3), np.array([r, np.nan]), np.array([b, np.nan]))
    x, P = slam.state
    phi = 0.3 + b
    np.testing.assert_allclose(x[3:], [1.0 + r * np.cos(phi), -1.0 + r * np.sin(phi)])
    Gx = np.array([[1, 0, -r * np.sin(phi)], [0, 1, r * np.cos(phi)]])
    Gz = np.array([[np.cos(phi), -r * np.sin(phi)], [np.sin(phi), r * np.cos(phi)]])
    R = np.diag([cfg.sigma_range**2, cfg.sigma_bearing**2])
    np.testing.assert_allclose(P[3:, 3:], Gx @ P0 @ Gx.T + Gz @ R @ Gz.T, atol=1e-15)
    np.testing.assert_allclose(P[3:, :3], Gx @ P0, atol=1e-15)
    np.testing.assert_allclose(P, P.T)


@pytest.fixture(scope="module")
def clean_trial():
    cfg = LandmarkDatasetConfig(
        n_waypoints=6, n_landmarks=6, n_moving=0, sigma_x=0, sigma_y=0, sigma_theta=0, sigma_range=0, sigma_bearing=0
    )
    return generate_trial(cfg, np.random.default_rng(5))


@pytest.mark.parametrize("method", METHODS)
def test_no_noise_no_movers_converges_to_truth(clean_trial, method):
    tr = clean_trial
    # the filter's noise model matches the (nearly) noise-free data; with the default Q the UKF's
    # mean would carry the genuine second-order bias of an uncertain heading (about dx sigma^2 / 2)
    cfg = SlamConfig(sigma_x=1e-6, sigma_y=1e-6, sigma_theta=1e-6, sigma_range=1e-5, sigma_bearing=1e-5)
    run = run_filter(tr.odometry, tr.ranges, tr.bearings, method, tr.poses[0], cfg)
    assert run.failed_step == -1
    np.testing.assert_allclose(run.poses[:, :2], tr.poses[:, :2], atol=1e-6)
    np.testing.assert_allclose(wrap_angle(run.poses[:, 2] - tr.poses[:, 2]), 0.0, atol=1e-6)
    seen = np.isfinite(tr.ranges).any(axis=0)
    kept = np.all(np.isfinite(run.landmarks), axis=1)
    assert kept[seen].mean() > 0.5
    np.testing.assert_allclose(run.landmarks[kept], tr.landmarks[-1][kept], atol=1e-6)


@pytest.fixture(scope="module")
def mover_trial():
    cfg = LandmarkDatasetConfig(n_waypoints=10, n_landmarks=10, n_moving=3)
    return generate_trial(cfg, np.random.default_rng(21))


def test_proposed_flags_the_movers_and_beats_conventional(mover_trial):
    tr = mover_trial
    runs = {m: run_filter(tr.odometry, tr.ranges, tr.bearings, m, tr.poses[0]) for m in ("conventional", "proposed")}
    lab = runs["proposed"].labels
    judged = (lab == STATIC) | (lab == MOVING)
    mv = np.broadcast_to(tr.moving, lab.shape)
    recall = np.sum((lab == MOVING) & mv & judged) / np.sum(mv & judged)
    precision = np.sum((lab == MOVING) & mv & judged) / np.sum((lab == MOVING) & judged)
    assert recall > 0.8
    assert precision > 0.9
    used = runs["proposed"].used
    seen = np.isfinite(tr.ranges)
    assert used[seen & mv].mean() < 0.05
    assert used[seen & ~mv].mean() > 0.5
    err = {m: np.linalg.norm(r.poses[:, :2] - tr.poses[:, :2], axis=1).mean() for m, r in runs.items()}
    assert err["proposed"] < 0.5 * err["conventional"]
    # the conventional filter uses every observation, movers included
    assert runs["conventional"].used[seen].mean() > 0.95


def test_chi2_gate_leaves_mover_measurements_out_and_keeps_them_in_the_state(mover_trial):
    tr = mover_trial
    cfg = SlamConfig()
    runs = {m: run_filter(tr.odometry, tr.ranges, tr.bearings, m, tr.poses[0], cfg) for m in ("conventional", "chi2")}
    chi2 = runs["chi2"]
    seen = np.isfinite(tr.ranges)
    mv = np.broadcast_to(tr.moving, seen.shape)
    flagged = chi2.labels == MOVING
    # a rejected measurement is the gate's 'moving' label and never enters the update; the others
    # do, apart from each landmark's first sighting, which adds it to the state
    used = chi2.used.astype(bool)
    assert not np.any(used & flagged)
    first = seen & (np.cumsum(seen, axis=0) == 1)
    np.testing.assert_array_equal(used[seen & ~first], ~flagged[seen & ~first])
    assert flagged[seen & mv].mean() > 0.9
    assert flagged[seen & ~mv].mean() < 0.05
    # the validation gate drops measurements, not landmarks: every landmark seen is still in the state
    kept = np.all(np.isfinite(chi2.landmarks), axis=1)
    np.testing.assert_array_equal(kept, seen.any(axis=0))
    err = {m: np.linalg.norm(r.poses[:, :2] - tr.poses[:, :2], axis=1).mean() for m, r in runs.items()}
    assert err["chi2"] < 0.5 * err["conventional"]


def test_chi2_with_an_open_gate_is_the_conventional_filter(mover_trial):
    tr = mover_trial
    cfg = SlamConfig(chi2_gate=1e300)
    a = run_filter(tr.odometry, tr.ranges, tr.bearings, "chi2", tr.poses[0], cfg)
    b = run_filter(tr.odometry, tr.ranges, tr.bearings, "conventional", tr.poses[0], cfg)
    np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_array_equal(a.landmarks, b.landmarks)
    np.testing.assert_array_equal(a.used, b.used)


def test_kernel_gate_matches_mapping_gate(mover_trial):
    tr = mover_trial
    cfg = SlamConfig()
    run = run_filter(tr.odometry, tr.ranges, tr.bearings, "proposed", tr.poses[0], cfg)
    both = np.isfinite(tr.ranges[1:]) & np.isfinite(tr.ranges[:-1])
    d_s = np.hypot(tr.odometry[1:, 0], tr.odometry[1:, 1])[:, None]
    keep = euclidean_landmark_test(tr.ranges[:-1], tr.ranges[1:], d_s, tr.bearings[:-1], cfg.effective_epsilon)
    lab = run.labels[1:]
    np.testing.assert_array_equal(lab[both] == STATIC, keep[both])
    np.testing.assert_array_equal(lab[both] == MOVING, ~keep[both])


def test_step_api_keeps_state_bookkeeping_consistent(mover_trial):
    tr = mover_trial
    slam = LandmarkSlam(tr.ranges.shape[1], "proposed", x0=tr.poses[0])
    removed = 0
    for k in range(tr.poses.shape[0]):
        before = slam.in_state()
        slam.step(tr.odometry[k], tr.ranges[k], tr.bearings[k])
        now = slam.in_state()
        removed += int(np.sum(before & ~now))
        assert slam.n == 3 + 2 * now.sum()
        assert not now[slam.labels == MOVING].any()  # a failed landmark leaves the state
    assert removed > 0
    _x, P = slam.state
    np.testing.assert_allclose(P, P.T, atol=1e-12)
    assert np.linalg.eigvalsh(P).min() > -1e-12
    run = run_filter(tr.odometry, tr.ranges, tr.bearings, "proposed", tr.poses[0])
    np.testing.assert_allclose(run.poses[-1], slam.pose)


def test_fig3_circling_landmark_kept_by_euclidean_dropped_by_adaptive():
    cfg = LandmarkDatasetConfig(n_waypoints=8, n_landmarks=6, n_moving=0)
    tr = generate_circling_trial(cfg, np.random.default_rng(3))
    j = tr.ranges.shape[1] - 1
    seen = np.isfinite(tr.ranges[:, j])
    assert seen.mean() > 0.9
    runs = {m: run_filter(tr.odometry, tr.ranges, tr.bearings, m, tr.poses[0]) for m in ("proposed", "adaptive")}
    assert runs["proposed"].used[seen, j].mean() > 0.9  # passes the Euclidean test and corrupts the pose
    assert runs["adaptive"].used[seen, j].mean() < 0.02  # the chi-square gate catches it
    err = {m: np.linalg.norm(r.poses[:, :2] - tr.poses[:, :2], axis=1).mean() for m, r in runs.items()}
    assert err["adaptive"] < 0.2 * err["proposed"]


def test_invalid_config_and_method():
    with pytest.raises(ConfigError, match="sigma_range"):
        SlamConfig(sigma_range=-1.0)
    with pytest.raises(ConfigError, match="method"):
        LandmarkSlam(3, "magic")
    assert SlamConfig().effective_epsilon == pytest.approx(0.0862, abs=1e-4)


def test_ekf_step_matches_the_textbook_equations():
    from mapping.study.ekf_slam import EkfSlam

    cfg = SlamConfig()
    P0 = np.diag([0.01, 0.02, 0.003])
    x0 = np.array([1.0, -1.0, 0.3])
    slam = EkfSlam(1, x0=x0, P0=P0, config=cfg)
    slam.step(np.zeros(3), np.array([2.0]), np.array([0.4]))  # initialise the landmark
    x, P = slam.state
    odo = np.array([0.05, 0.0, 0.1])
    # prediction (Thrun et al. 2005, Table 10.1)
    th = x[2]
    G = np.eye(5)
    G[0, 2] = -odo[0] * np.sin(th)
    G[1, 2] = odo[0] * np.cos(th)
    xp = x.copy()
    xp[:3] = [x[0] + odo[0] * np.cos(th), x[1] + odo[0] * np.sin(th), th + odo[2]]
    Q = np.zeros((5, 5))
    Q[:3, :3] = np.diag([cfg.sigma_x**2, cfg.sigma_y**2, cfg.sigma_theta**2])
    Pp = G @ P @ G.T + Q
    # correction with one range-bearing measurement
    d = xp[3:] - xp[:2]
    q = d @ d
    r = np.sqrt(q)
    zhat = np.array([r, wrap_angle(np.arctan2(d[1], d[0]) - xp[2])])
    H = np.array([[-d[0] / r, -d[1] / r, 0, d[0] / r, d[1] / r], [d[1] / q, -d[0] / q, -1, -d[1] / q, d[0] / q]])
    R = np.diag([cfg.sigma_range**2, cfg.sigma_bearing**2])
    S = H @ Pp @ H.T + R
    K = Pp @ H.T @ np.linalg.inv(S)
    z = zhat + np.array([0.01, -0.02])
    x_ref = xp + K @ (z - zhat)
    P_ref = Pp - K @ S @ K.T
    slam.step(odo, z[:1], z[1:])
    x_new, P_new = slam.state
    np.testing.assert_allclose(x_new, x_ref, atol=1e-12)
    np.testing.assert_allclose(P_new, P_ref, atol=1e-12)
