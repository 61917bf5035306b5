"""The lidar model: configuration checks, beam layout, noise, dropout and the no-return rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.core.errors import ConfigError
from sim_lidar.lidar import LidarConfig, beam_angles, jittered_angles, measure
from sim_lidar.raycast import NO_RETURN, STATIC


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("beams", 0),
        ("beams", 2.5),
        ("beams", True),
        ("fov_deg", 0.0),
        ("fov_deg", 361.0),
        ("fov_deg", math.nan),
        ("min_range", -0.1),
        ("min_range", 12.0),
        ("max_range", math.inf),
        ("max_range", 0.05),
        ("range_noise", -0.01),
        ("angular_jitter_deg", -1.0),
        ("dropout", 1.0),
        ("dropout", -0.1),
        ("dropout", "a lot"),
    ],
)
def test_invalid_config_raises(field: str, value: object) -> None:
    with pytest.raises(ConfigError) as err:
        LidarConfig(**{field: value})
    message = str(err.value)
    assert "\n" not in message and (field in message or "range" in message)


def test_valid_config_is_coerced_to_numbers() -> None:
    cfg = LidarConfig(beams=np.int64(90), fov_deg=270, max_range=30, dropout=0)
    assert isinstance(cfg.beams, int) and cfg.beams == 90
    assert isinstance(cfg.fov_deg, float) and cfg.max_range == 30.0


def test_beam_angles_full_turn() -> None:
    a = beam_angles(LidarConfig(beams=360))
    assert a.shape == (360,) and a.dtype == np.float64
    assert a[0] == -math.pi
    np.testing.assert_allclose(np.diff(a), 2 * math.pi / 360, atol=1e-12)
    assert a[-1] == pytest.approx(math.pi - 2 * math.pi / 360)  # no duplicate of -pi


def test_beam_angles_partial_fov() -> None:
    a = beam_angles(LidarConfig(beams=1081, fov_deg=270.0))
    assert a[0] == pytest.approx(-math.radians(135.0)) and a[-1] == pytest.approx(math.radians(135.0))
    np.testing.assert_allclose(np.diff(a), math.radians(0.25), atol=1e-12)
    assert beam_angles(LidarConfig(beams=1, fov_deg=90.0)).tolist() == [0.0]


def test_measure_is_deterministic_for_a_seed() -> None:
    cfg = LidarConfig(beams=500, range_noise=0.05, dropout=0.2)
    true = np.linspace(0.5, 10.0, 500)
    labels = np.zeros(500, dtype=np.int16)
    r1, l1 = measure(true, labels, cfg, np.random.default_rng(4))
    r2, l2 = measure(true, labels, cfg, np.random.default_rng(4))
    r3, _ = measure(true, labels, cfg, np.random.default_rng(5))
    np.testing.assert_array_equal(r1, r2)
    np.testing.assert_array_equal(l1, l2)
    assert not np.array_equal(r1, r3, equal_nan=True)


def test_measure_noise_std_and_mean() -> None:
    sigma = 0.03
    cfg = LidarConfig(beams=1, range_noise=sigma)
    true = np.full(200_000, 5.0)
    ranges, labels = measure(true, np.zeros(true.shape, dtype=np.int16), cfg, np.random.default_rng(8))
    err = ranges - true
    # Standard errors: sigma / sqrt(n) for the mean, sigma / sqrt(2 n) for the std.
    assert abs(err.mean()) < 5 * sigma / math.sqrt(true.size)
    assert abs(err.std() - sigma) < 5 * sigma / math.sqrt(2 * true.size)
    assert (labels == STATIC).all()


def test_measure_dropout_rate() -> None:
    cfg = LidarConfig(range_noise=0.0, dropout=0.25)
    true = np.full(100_000, 3.0)
    ranges, labels = measure(true, np.ones(true.shape, dtype=np.int16), cfg, np.random.default_rng(2))
    dropped = np.isnan(ranges)
    assert abs(dropped.mean() - 0.25) < 5 * math.sqrt(0.25 * 0.75 / true.size)
    assert (labels[dropped] == NO_RETURN).all() and (labels[~dropped] == 1).all()
    np.testing.assert_array_equal(ranges[~dropped], 3.0)  # no noise: exact


def test_measure_no_return_rule() -> None:
    cfg = LidarConfig(min_range=0.2, max_range=5.0, range_noise=0.1)
    true = np.array([np.nan, 0.1, 0.2, 2.0, 5.0, 5.01, 7.0])
    labels = np.array([NO_RETURN, 0, 0, 1, 0, 2, 0], dtype=np.int16)
    ranges, out = measure(true, labels, cfg, np.random.default_rng(0))
    no_return = np.array([True, True, False, False, False, True, True])
    assert np.isnan(ranges[no_return]).all() and (out[no_return] == NO_RETURN).all()
    assert np.isfinite(ranges[~no_return]).all()
    assert out[~no_return].tolist() == [0, 1, 0]
    # Reported ranges stay inside the sensor's limits (clipped after the noise).
    assert (ranges[~no_return] >= 0.2).all() and (ranges[~no_return] <= 5.0).all()
    assert out.dtype == np.int16
    with pytest.raises(ConfigError, match="labels"):
        measure(true, labels[:3], cfg, np.random.default_rng(0))


def test_jittered_angles_std() -> None:
    cfg = LidarConfig(beams=1, angular_jitter_deg=0.5)
    nominal = np.zeros(100_000)
    a = jittered_angles(nominal, cfg, np.random.default_rng(3))
    sigma = math.radians(0.5)
    assert abs(a.std() - sigma) < 5 * sigma / math.sqrt(2 * a.size)
    assert (nominal == 0.0).all()  # the nominal angles are left alone
    np.testing.assert_array_equal(jittered_angles(np.ones(4), LidarConfig(), np.random.default_rng(3)), np.ones(4))
