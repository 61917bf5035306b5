"""Tests of mapping.estimation.ukf: weights, sigma points, Cholesky repair, and equality with the KF and filterpy."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.core.errors import ConfigError, EstimationError
from mapping.core.se2 import wrap_angle
from mapping.estimation.ukf import (
    MerweScaledSigmaPoints,
    UnscentedKalmanFilter,
    make_mean_fn,
    make_residual_fn,
    safe_cholesky,
    unscented_transform,
)


@pytest.mark.parametrize("n", [1, 3, 23])
@pytest.mark.parametrize(("alpha", "beta", "kappa"), [(1e-2, 2.0, None), (1e-3, 2.0, 0.0), (0.5, 2.0, 1.0)])
def test_weights_sum_to_one(n, alpha, beta, kappa):
    pts = MerweScaledSigmaPoints(alpha, beta) if kappa is None else MerweScaledSigmaPoints(alpha, beta, kappa)
    Wm, Wc = pts.weights(n)
    assert Wm.shape == Wc.shape == (2 * n + 1,)
    assert Wm.sum() == pytest.approx(1.0, abs=1e-9 * max(1.0, abs(Wm[0])))
    assert Wc.sum() == pytest.approx(2.0 - alpha**2 + beta, abs=1e-9 * max(1.0, abs(Wc[0])))
    lam = pts.lambda_(n)
    np.testing.assert_allclose(Wm[1:], 0.5 / (n + lam))  # not lambda / (2 (n + lambda)): erratum 1
    assert pts.weights(n)[0] is Wm  # cached per dimension


def test_default_weights_negative_centre():
    pts = MerweScaledSigmaPoints()
    Wm, Wc = pts.weights(3)  # kappa = 0, lambda = 3 alpha^2 - 3
    assert Wm[0] < 0 and Wc[0] < 0
    assert pts.lambda_(3) == pytest.approx(3e-4 - 3)


def test_sigma_points_reproduce_mean_and_covariance(rng):
    n = 5
    A = rng.normal(size=(n, n))
    P = A @ A.T + 0.1 * np.eye(n)
    x = rng.normal(size=n)
    pts = MerweScaledSigmaPoints(alpha=0.3, beta=2.0, kappa=0.0)
    sig = pts.sigma_points(x, P)
    assert sig.shape == (2 * n + 1, n)
    Wm, Wc = pts.weights(n)
    m, C = unscented_transform(sig, Wm, Wc)
    np.testing.assert_allclose(m, x, atol=1e-12)
    np.testing.assert_allclose(C, P, atol=1e-10)
    # symmetric pairs: chi_i and chi_{n+i}
    np.testing.assert_allclose(sig[1 : n + 1] + sig[n + 1 :], np.tile(2 * x, (n, 1)), atol=1e-12)


def test_invalid_parameters_raise_config_error():
    with pytest.raises(ConfigError):
        MerweScaledSigmaPoints(alpha=0.0)
    with pytest.raises(ConfigError):
        MerweScaledSigmaPoints(alpha=1.0, kappa=-5.0).weights(3)


def test_safe_cholesky_repairs_rank_deficient():
    v = np.array([1.0, 2.0, -1.0, 0.5])
    P = np.outer(v, v)  # rank 1
    P[0, 1] += 1e-14  # and slightly asymmetric
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(P)
    L = safe_cholesky(P)
    assert np.all(np.isfinite(L))
    np.testing.assert_allclose(np.triu(L, 1), 0.0)
    np.testing.assert_allclose(L @ L.T, 0.5 * (P + P.T), atol=1e-6)


def test_safe_cholesky_clamps_negative_eigenvalue():
    P = np.diag([1.0, 0.5, -1e-3])
    L = safe_cholesky(P)
    R = L @ L.T
    w = np.linalg.eigvalsh(R)
    assert w.min() > 0
    np.testing.assert_allclose(np.diag(R)[:2], [1.0, 0.5], atol=1e-9)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_safe_cholesky_raises_on_nan(bad):
    P = np.eye(3)
    P[1, 1] = bad
    with pytest.raises(EstimationError):
        safe_cholesky(P)


def _kf_reference(x, P, F, Q, H, R, zs):
    out = []
    for z in zs:
        x = F @ x
        P = F @ P @ F.T + Q
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ (z - H @ x)
        P = P - K @ S @ K.T
        out.append((x.copy(), P.copy()))
    return out


@pytest.mark.parametrize("points", [MerweScaledSigmaPoints(), MerweScaledSigmaPoints(0.5, 2.0, 1.0)])
def test_linear_model_equals_kalman_filter(rng, points):
    dt = 0.1
    F = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
    Q = np.diag([1e-3, 1e-3, 1e-2, 1e-2])
    R = np.diag([0.04, 0.09])
    x0 = np.array([0.0, 1.0, 1.0, -0.5])
    P0 = np.diag([1.0, 1.0, 0.5, 0.5])
    zs = [np.array([0.1 * k, 1.0 - 0.05 * k]) + rng.normal(0, 0.2, 2) for k in range(1, 21)]
    ref = _kf_reference(x0, P0, F, Q, H, R, zs)
    ukf = UnscentedKalmanFilter(x0, P0, points=points)
    for z, (xr, Pr) in zip(zs, ref, strict=True):
        ukf.predict(lambda s: s @ F.T, Q)
        ukf.update(z, lambda s: s @ H.T, R)
        np.testing.assert_allclose(ukf.x, xr, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ukf.P, Pr, rtol=0, atol=1e-9)
    assert ukf.K.shape == (4, 2) and ukf.S.shape == (2, 2) and ukf.y.shape == (2,)


LANDMARKS = np.array([[5.0, 5.0], [-3.0, 4.0], [2.0, -6.0]])


def _fx_one(x, dt, v, omega):
    return np.array([x[0] + v * np.cos(x[2]) * dt, x[1] + v * np.sin(x[2]) * dt, x[2] + omega * dt])


def _fx_all(s, dt, v, omega):
    return np.column_stack(
        [s[:, 0] + v * np.cos(s[:, 2]) * dt, s[:, 1] + v * np.sin(s[:, 2]) * dt, s[:, 2] + omega * dt]
    )


def _hx_one(x):
    d = LANDMARKS - x[:2]
    return np.column_stack([np.hypot(d[:, 0], d[:, 1]), wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - x[2])]).ravel()


def _hx_all(s):
    return np.array([_hx_one(row) for row in s])


def test_range_bearing_equals_filterpy(rng):
    filterpy_ukf = pytest.importorskip("filterpy.kalman")
    alpha, beta, kappa = 1e-2, 2.0, 0.0  # kappa = 3 - n for n = 3
    dt = 0.1
    Q = np.diag([1e-4, 1e-4, 1e-4])
    R = np.diag([0.02**2, 0.01**2] * len(LANDMARKS))
    x0 = np.array([0.0, 0.0, np.pi - 0.05])  # heading starts near +pi and crosses it
    P0 = np.diag([0.01, 0.01, 0.01])
    x_mean = make_mean_fn((2,))
    x_res = make_residual_fn((2,))
    z_angles = tuple(range(1, 2 * len(LANDMARKS), 2))
    z_mean = make_mean_fn(z_angles)
    z_res = make_residual_fn(z_angles)

    ref_pts = filterpy_ukf.MerweScaledSigmaPoints(3, alpha=alpha, beta=beta, kappa=kappa)
    ref = filterpy_ukf.UnscentedKalmanFilter(
        dim_x=3, dim_z=2 * len(LANDMARKS), dt=dt, hx=_hx_one, fx=_fx_one, points=ref_pts,
        x_mean_fn=x_mean, z_mean_fn=z_mean, residual_x=x_res, residual_z=z_res,
    )  # fmt: skip
    ref.x = x0.copy()
    ref.P = P0.copy()
    ref.Q = Q
    ref.R = R

    ours = UnscentedKalmanFilter(
        x0, P0, points=MerweScaledSigmaPoints(alpha, beta, kappa), x_mean_fn=x_mean, z_mean_fn=z_mean,
        x_residual_fn=x_res, z_residual_fn=z_res,
    )  # fmt: skip
    truth = x0.copy()
    for _ in range(12):
        v, omega = 1.0, 0.8
        truth = _fx_one(truth, dt, v, omega)
        z = _hx_one(truth) + rng.normal(0, [0.02, 0.01] * len(LANDMARKS))
        ref.predict(v=v, omega=omega)
        ours.predict(_fx_all, Q, dt=dt, v=v, omega=omega)
        np.testing.assert_allclose(ours.x, ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ours.P, ref.P, rtol=0, atol=1e-9)
        # filterpy redraws sigmas_f from the predicted (x, P) at the end of predict
        ours_sig = ours.points.sigma_points(ours.x, ours.P)
        np.testing.assert_allclose(ours_sig, ref.sigmas_f, rtol=0, atol=1e-9)
        ref.update(z)
        ours.update(z, _hx_all, R)
        np.testing.assert_allclose(ours.x, ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ours.P, ref.P, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ours.K, ref.K, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ours.S, ref.S, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ours.y, ref.y, rtol=0, atol=1e-9)
    # the heading went through +-pi during the run
    assert truth[2] > np.pi


def test_heading_near_pi_mean_not_corrupted():
    # A pose whose heading sits on +-pi: sigma points straddle the cut. A plain weighted sum
    # would give a heading near 0; the circular mean keeps it at pi.
    x = np.array([1.0, 2.0, np.pi - 1e-3])
    P = np.diag([0.01, 0.01, 0.05**2])
    pts = MerweScaledSigmaPoints(alpha=0.5, beta=2.0, kappa=0.0)
    sig = pts.sigma_points(x, P)
    sig[:, 2] = wrap_angle(sig[:, 2])  # as a process model that wraps would leave them
    assert sig[:, 2].min() < 0 < sig[:, 2].max()
    Wm, Wc = pts.weights(3)
    m, C = unscented_transform(sig, Wm, Wc, mean_fn=make_mean_fn((2,)), residual_fn=make_residual_fn((2,)))
    assert abs(wrap_angle(m[2] - x[2])) < 1e-9
    assert C[2, 2] == pytest.approx(P[2, 2], rel=1e-6)
    m_bad, C_bad = unscented_transform(sig, Wm, Wc)
    assert abs(wrap_angle(m_bad[2] - x[2])) > 0.1 or C_bad[2, 2] > 100 * P[2, 2]


def test_filter_with_heading_across_pi_tracks_truth(rng):
    x_true = np.array([0.0, 0.0, np.pi - 0.2])
    ukf = UnscentedKalmanFilter(
        x_true, np.diag([1e-4, 1e-4, 1e-4]), x_mean_fn=make_mean_fn((2,)), x_residual_fn=make_residual_fn((2,)),
        z_mean_fn=make_mean_fn((1, 3, 5)), z_residual_fn=make_residual_fn((1, 3, 5)),
        x_normalize_fn=lambda x: np.concatenate([x[:2], [wrap_angle(x[2])]]),
    )  # fmt: skip
    R = np.diag([0.02**2, 0.01**2] * 3)
    for _ in range(20):
        x_true = _fx_one(x_true, 0.1, 1.0, 0.4)
        x_true[2] = wrap_angle(x_true[2])
        z = _hx_one(x_true) + rng.normal(0, [0.02, 0.01] * 3)
        ukf.predict(_fx_all, np.diag([1e-5, 1e-5, 1e-5]), dt=0.1, v=1.0, omega=0.4)
        ukf.update(z, _hx_all, R)
        assert -np.pi < ukf.x[2] <= np.pi
        assert abs(wrap_angle(ukf.x[2] - x_true[2])) < 0.05
        assert np.hypot(*(ukf.x[:2] - x_true[:2])) < 0.1


def test_augment_and_remove_change_dimension():
    ukf = UnscentedKalmanFilter(np.zeros(3), np.eye(3))
    ukf.augment([1.0, 2.0], np.eye(2) * 4.0, np.full((3, 2), 0.1))
    assert ukf.dim_x == 5
    np.testing.assert_allclose(ukf.P[:3, 3:], 0.1)
    np.testing.assert_allclose(ukf.P[3:, :3], 0.1)
    ukf.predict(lambda s: s, np.eye(5) * 1e-3)
    assert ukf.P.shape == (5, 5)
    np.testing.assert_allclose(ukf.x, [0, 0, 0, 1, 2], atol=1e-9)
    ukf.remove([3])
    assert ukf.dim_x == 4
    np.testing.assert_allclose(ukf.x, [0, 0, 0, 2], atol=1e-9)
    ukf.update([2.5], lambda s: s[:, 3:4], np.eye(1))
    # scalar KF: P = 4.001, K = P / (P + 1)
    assert ukf.x[3] == pytest.approx(2.0 + 4.001 / 5.001 * 0.5, abs=1e-9)
