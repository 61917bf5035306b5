"""The SE(2)-aligned ATE against an independent SVD Umeyama alignment."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.core.errors import ConfigError
from mapping.evaluation.trajectory_metrics import aligned_ate, ate_rmse


def _svd_umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Umeyama (1991) eqs. 38-42 without scale, through the SVD of the cross covariance."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    sigma = (dst - mu_d).T @ (src - mu_s) / len(src)
    U, _, Vt = np.linalg.svd(sigma)
    S = np.diag([1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ S @ Vt
    return R, mu_d - R @ mu_s


def test_aligned_ate_matches_an_svd_umeyama_on_a_moved_noisy_trajectory() -> None:
    rng = np.random.default_rng(4)
    ref = np.column_stack([np.cumsum(rng.normal(0.3, 0.1, 200)), np.cumsum(rng.normal(0, 0.2, 200)), np.zeros(200)])
    ref[:, 2] = rng.uniform(-np.pi, np.pi, 200)
    th = 2.1
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    est = ref.copy()
    est[:, :2] = (ref[:, :2] - [3.0, -1.0]) @ R + rng.normal(0, 0.02, (200, 2))
    est[:, 2] = ref[:, 2] - th
    out = aligned_ate(est, ref)
    R2, t2 = _svd_umeyama(est[:, :2], ref[:, :2])
    d = np.linalg.norm(est[:, :2] @ R2.T + t2 - ref[:, :2], axis=1)
    assert out["rmse_m"] == pytest.approx(np.sqrt(np.mean(d * d)), abs=1e-12)
    assert out["max_m"] == pytest.approx(d.max(), abs=1e-12)
    assert out["count"] == 200
    assert out["transform"][2] == pytest.approx(np.arctan2(R2[1, 0], R2[0, 0]), abs=1e-12)
    # the noise is 0.02 m per axis, so the aligned error is about 0.028 m; unaligned it is metres
    assert 0.02 < out["rmse_m"] < 0.04 < ate_rmse(est, ref)


def test_aligned_ate_never_exceeds_the_unaligned_one_and_needs_two_poses() -> None:
    rng = np.random.default_rng(1)
    ref = rng.normal(0, 1, (50, 3))
    est = ref + rng.normal(0, 0.1, (50, 3))
    assert aligned_ate(est, ref)["rmse_m"] <= ate_rmse(est, ref) + 1e-15
    with pytest.raises(ConfigError):
        aligned_ate(est[:1], ref[:1])
