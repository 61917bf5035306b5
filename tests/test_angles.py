"""Tests of mapping.core.se2: wrapping to (-pi, pi], residuals and circular means."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numba import njit

from mapping.core.se2 import angle_residual, circular_mean, wrap_angle, wrap_angle_float, wrap_angle_jit


@njit(cache=False)
def _wrap_each(a):  # wrap_angle_jit inside a kernel, element by element
    out = np.empty_like(a)
    for i in range(a.shape[0]):
        out[i] = wrap_angle_jit(a[i])
    return out


def test_wrap_angle_interval_and_endpoints():
    a = np.array([-np.pi, np.pi, 0.0, 3 * np.pi, -3 * np.pi, 2 * np.pi, 7.0, -7.0])
    w = wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(w[:6], [np.pi, np.pi, 0.0, np.pi, np.pi, 0.0], atol=1e-12)
    np.testing.assert_allclose(w[6:], [7.0 - 2 * np.pi, -7.0 + 2 * np.pi], atol=1e-12)


def test_wrap_angle_preserves_direction_and_shape(rng):
    a = rng.uniform(-50, 50, size=(7, 5))
    w = wrap_angle(a)
    assert w.shape == a.shape
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    assert np.all((w > -np.pi) & (w <= np.pi))


def test_wrap_angle_scalar_returns_float():
    out = wrap_angle(4.0)
    assert isinstance(out, float)
    assert out == pytest.approx(4.0 - 2 * np.pi)


def test_the_scalar_wraps_equal_wrap_angle_bit_for_bit(rng):
    # every multiple of pi up to 3 turns away, with its 30 neighbours on either side, and random angles
    edges = []
    for k in range(-6, 7):
        x = y = k * math.pi
        for _ in range(30):
            edges += [x, y]
            x, y = np.nextafter(x, np.inf), np.nextafter(y, -np.inf)
    a = np.concatenate([edges, [0.0, -0.0, 1e-300, -1e-300, np.nan, np.inf, -np.inf], rng.uniform(-30.0, 30.0, 20000)])
    with np.errstate(invalid="ignore"):
        ref = np.asarray(wrap_angle(a))
    for got in (_wrap_each(a), np.array([wrap_angle_float(float(v)) for v in a])):
        same = (got.view(np.int64) == ref.view(np.int64)) | (np.isnan(got) & np.isnan(ref))
        assert same.all()


def test_angle_residual_across_pi():
    # 179 deg minus -179 deg is -2 deg, not 358 deg.
    r = angle_residual(np.deg2rad(179.0), np.deg2rad(-179.0))
    assert r == pytest.approx(np.deg2rad(-2.0), abs=1e-12)
    r = angle_residual(np.array([np.pi - 0.01, -np.pi + 0.01]), np.array([-np.pi + 0.01, np.pi - 0.01]))
    np.testing.assert_allclose(r, [-0.02, 0.02], atol=1e-12)


def test_circular_mean_near_pi_is_not_zero():
    a = np.array([np.pi - 0.1, -np.pi + 0.1, np.pi - 0.05, -np.pi + 0.05])
    m = circular_mean(a)
    assert abs(abs(m) - np.pi) < 1e-12
    # a plain mean would give about 0
    assert abs(np.mean(a)) < 1e-12


def test_circular_mean_weighted_with_negative_weight():
    # Unscented weights with a negative centre weight still average the unit vectors.
    a = np.array([np.pi - 0.02, np.pi - 0.01, -np.pi + 0.01])
    w = np.array([-1.0, 1.0, 1.0])
    s = w @ np.sin(a)
    c = w @ np.cos(a)
    assert circular_mean(a, w) == pytest.approx(np.arctan2(s, c), abs=1e-14)


def test_circular_mean_axis():
    a = np.array([[0.1, np.pi - 0.1], [0.3, -np.pi + 0.1]])
    m = circular_mean(a, np.array([0.5, 0.5]), axis=0)
    np.testing.assert_allclose(m, [0.2, np.pi], atol=1e-12)
