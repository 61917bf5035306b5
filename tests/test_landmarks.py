"""Tests of sim_lidar.landmarks: the benchmark generator, its invariants and its file format."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mapping.core.errors import ConfigError, DataFormatError
from sim_lidar.landmarks import (
    LandmarkDatasetConfig,
    circling_track,
    generate_trial,
    load_trial,
    save_trial,
)


@pytest.fixture(scope="module")
def trial():
    return generate_trial(
        LandmarkDatasetConfig(n_waypoints=8, n_landmarks=6, n_moving=2), np.random.default_rng(7), seed=7
    )


def test_same_seed_same_arrays():
    cfg = LandmarkDatasetConfig(n_waypoints=6, n_landmarks=5, n_moving=2)
    a = generate_trial(cfg, np.random.default_rng(3))
    b = generate_trial(cfg, np.random.default_rng(3))
    for name in ("poses", "odometry", "ranges", "bearings", "landmarks", "moving", "waypoints"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    c = generate_trial(cfg, np.random.default_rng(4))
    assert not np.array_equal(a.poses[:5], c.poses[:5]) or not np.array_equal(a.waypoints, c.waypoints)


def test_route_is_a_closed_tour_with_bounded_controls(trial):
    cfg = trial.config
    # starts on the first waypoint and ends back there
    np.testing.assert_allclose(trial.poses[0, :2], trial.waypoints[0])
    assert np.linalg.norm(trial.poses[-1, :2] - trial.waypoints[0]) <= 2 * cfg.v_max * cfg.dt + 5 * cfg.sigma_x
    # commanded speed and turn rate bounds
    assert np.all(trial.odometry[1:, 0] >= 0)
    assert np.all(trial.odometry[1:, 0] <= cfg.v_max * cfg.dt + 1e-12)
    assert np.all(np.abs(trial.odometry[1:, 2]) <= cfg.omega_max * cfg.dt + 1e-12)
    np.testing.assert_array_equal(trial.odometry[0], 0.0)
    assert np.all(trial.odometry[:, 1] == 0.0)
    # every waypoint is passed closely
    d = np.linalg.norm(trial.poses[:, None, :2] - trial.waypoints[None], axis=2).min(axis=0)
    assert np.all(d <= 2 * cfg.v_max * cfg.dt)
    assert np.all((trial.poses[:, 2] > -np.pi) & (trial.poses[:, 2] <= np.pi))
    np.testing.assert_allclose(np.diff(trial.times), cfg.dt)


def test_noise_free_motion_integrates_odometry():
    cfg = LandmarkDatasetConfig(n_waypoints=5, n_landmarks=3, n_moving=0, sigma_x=0, sigma_y=0, sigma_theta=0)
    tr = generate_trial(cfg, np.random.default_rng(1))
    p = tr.poses
    pred_x = p[:-1, 0] + tr.odometry[1:, 0] * np.cos(p[:-1, 2])
    pred_y = p[:-1, 1] + tr.odometry[1:, 0] * np.sin(p[:-1, 2])
    np.testing.assert_allclose(p[1:, 0], pred_x, atol=1e-12)
    np.testing.assert_allclose(p[1:, 1], pred_y, atol=1e-12)


def test_landmarks_comply_and_movers_move(trial):
    cfg = trial.config
    start = trial.landmarks[0]
    radius = trial.sensing_range  # the default sensing range is the placement radius
    assert np.all((start >= 0) & (start <= cfg.world_size))
    near = np.linalg.norm(start[:, None] - trial.waypoints[None], axis=2).min(axis=1)
    assert np.all(near <= radius + 1e-9)
    sep = np.linalg.norm(start[:, None] - start[None], axis=2) + np.eye(len(start)) * 1e9
    assert sep.min() >= cfg.min_separation
    assert trial.moving.sum() == cfg.n_moving
    steps = np.linalg.norm(np.diff(trial.landmarks, axis=0), axis=2)  # (T, N)
    np.testing.assert_allclose(steps[:, trial.moving], cfg.mover_speed * cfg.dt, atol=1e-12)
    np.testing.assert_array_equal(steps[:, ~trial.moving], 0.0)
    # movers stay near the route (they head back when outside the waypoints' hull)
    lo = trial.waypoints.min(axis=0) - 2 * cfg.mover_speed * cfg.dt
    hi = trial.waypoints.max(axis=0) + 2 * cfg.mover_speed * cfg.dt
    movers = trial.landmarks[:, trial.moving]
    assert np.all((movers >= lo - 1.0) & (movers <= hi + 1.0))


def test_observations_respect_range_and_noise():
    cfg = LandmarkDatasetConfig(n_waypoints=6, n_landmarks=6, n_moving=2, sigma_range=0.0, sigma_bearing=0.0)
    tr = generate_trial(cfg, np.random.default_rng(11))
    d = tr.landmarks - tr.poses[:, None, :2]
    true_r = np.hypot(d[..., 0], d[..., 1])
    visible = true_r <= tr.sensing_range
    np.testing.assert_array_equal(np.isfinite(tr.ranges), visible)
    np.testing.assert_allclose(tr.ranges[visible], true_r[visible], atol=1e-12)
    b = np.arctan2(d[..., 1], d[..., 0]) - tr.poses[:, None, 2]
    np.testing.assert_allclose(np.cos(tr.bearings[visible]), np.cos(b[visible]), atol=1e-12)
    np.testing.assert_allclose(np.sin(tr.bearings[visible]), np.sin(b[visible]), atol=1e-12)


def test_circling_track_keeps_the_stationary_distance(trial):
    start = trial.poses[0, :2] + np.array([0.0, 1.0])
    track = circling_track(trial.poses, start, 0.2)
    d_new = np.linalg.norm(track[1:] - trial.poses[1:, :2], axis=1)
    d_if_static = np.linalg.norm(track[:-1] - trial.poses[1:, :2], axis=1)
    np.testing.assert_allclose(d_new, d_if_static, atol=1e-12)
    assert np.all(np.linalg.norm(np.diff(track, axis=0), axis=1) > 0.05)


def test_save_load_round_trip(tmp_path, trial):
    path = save_trial(tmp_path / "t.npz", trial)
    back = load_trial(path)
    assert back.config == trial.config
    assert back.seed == 7
    assert back.sensing_range == trial.sensing_range
    for name in ("times", "poses", "odometry", "ranges", "bearings", "landmarks", "moving", "waypoints"):
        np.testing.assert_array_equal(getattr(back, name), getattr(trial, name))
    with np.load(path) as npz:  # an open format: config as JSON
        meta = json.loads(str(npz["config_json"]))
    assert meta["config"]["n_landmarks"] == 6
    assert not list(tmp_path.glob(".*tmp*"))


def test_load_rejects_bad_files(tmp_path, trial):
    with pytest.raises(DataFormatError, match="no such"):
        load_trial(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file")
    with pytest.raises(DataFormatError):
        load_trial(junk)
    other = tmp_path / "other.npz"
    np.savez(other, a=np.zeros(3))
    with pytest.raises(DataFormatError, match="not a"):
        load_trial(other)
    good = save_trial(tmp_path / "good.npz", trial)
    with np.load(good) as npz:
        data = {k: npz[k] for k in npz.files}
    data["ranges"] = data["ranges"][:, :2]
    bad = tmp_path / "bad.npz"
    np.savez(bad, **data)
    with pytest.raises(DataFormatError, match="ranges"):
        load_trial(bad)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_landmarks": 3, "n_moving": 4}, "n_moving"),
        ({"sigma_range": -0.1}, "sigma_range"),
        ({"sigma_x": -1.0}, "sigma_x"),
        ({"n_waypoints": 0}, "n_waypoints"),
        ({"dt": 0.0}, "dt"),
        ({"sensing_range": -2.0}, "sensing_range"),
    ],
)
def test_invalid_parameters_one_line_config_error(kwargs, match):
    with pytest.raises(ConfigError, match=match) as info:
        LandmarkDatasetConfig(**kwargs)
    assert "\n" not in str(info.value)


def test_unplaceable_landmarks_raise():
    cfg = LandmarkDatasetConfig(n_waypoints=3, n_landmarks=40, n_moving=0, min_separation=3.0, landmark_radius=3.0)
    with pytest.raises(ConfigError, match="cannot place"):
        generate_trial(cfg, np.random.default_rng(0))


def test_default_radius_follows_the_tour_length():
    tr = generate_trial(LandmarkDatasetConfig(n_waypoints=50, n_landmarks=2, n_moving=0), np.random.default_rng(2))
    L = np.sum(np.linalg.norm(np.diff(np.vstack([tr.waypoints, tr.waypoints[:1]]), axis=0), axis=1))
    assert tr.sensing_range == max(math.ceil(L / 15), 3)
