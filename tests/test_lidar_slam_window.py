"""The lidar SLAM front end's window that follows the motion (LidarSlamConfig: window_per_step,
clip_follows_steps, narrow_*; docs/real_logs.md, "Front-end window that follows the motion (session 13, window)")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.core.errors import ConfigError
from mapping.core.se2 import relative
from mapping.estimation.lidar_slam import LidarSlam, LidarSlamConfig
from tests.test_lidar_slam import _ROOM_WALLS, _ray_cast, _run_front_end


def _corridor_walls() -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """A 2 m wide, 60 m long corridor with 0.6 m deep recesses at irregular places on both sides (so a
    position along it is observable) and closed ends."""
    walls = [((0.0, 0.0), (0.0, 2.0)), ((60.0, 0.0), (60.0, 2.0))]
    for y, side, doors in (
        (0.0, -1.0, (3.0, 8.5, 12.0, 19.5, 24.0, 33.0, 41.5, 47.0, 55.0)),
        (2.0, 1.0, (5.5, 10.0, 16.0, 22.5, 29.0, 36.0, 39.0, 50.5, 57.0)),
    ):
        x = 0.0
        for d in doors:  # the wall up to the recess, then its three sides (1.2 m wide, 0.6 m deep)
            walls.append(((x, y), (d, y)))
            walls.append(((d, y), (d, y + 0.6 * side)))
            walls.append(((d, y + 0.6 * side), (d + 1.2, y + 0.6 * side)))
            walls.append(((d + 1.2, y + 0.6 * side), (d + 1.2, y)))
            x = d + 1.2
        walls.append(((x, y), (60.0, y)))
    return walls


_ROOM = _ROOM_WALLS  # the irregular room of the lidar SLAM tests: no turn but the true one fits a scan of it


def _run(walls, poses, config):
    return _run_front_end(poses, config, walls)


def _step_errors(got, poses):
    """Per step, the distance (m) between the front end's step and the true one."""
    out = []
    for k in range(1, len(poses)):
        a, b = relative(got[k - 1], got[k]), relative(poses[k - 1], poses[k])
        out.append(math.hypot(a[0] - b[0], a[1] - b[1]))
    return np.array(out)


def test_windows_follow_the_largest_recent_step_and_the_clip_leaves_out_the_last():
    cfg = LidarSlamConfig()
    slam = LidarSlam(cfg, np.zeros(3))
    assert slam._windows() == (cfg.linear_window_m, None) and slam._clip() == cfg.max_step_m
    slam._steps = [(4.0, 0.1)] * 3 + [(0.05, 1.2)]  # steps of 4 m, then a turn on the spot
    full, narrow = slam._windows()
    assert full == 1.5 * 4.0 and narrow is None  # the next step may be 4 m again, from a prediction of 0
    assert slam._clip() == 4.0  # the steps before the last one
    slam._steps = [(1.0, 0.0)] * 12 + [(3.0, 0.0)]  # one long step (a dropped scan) after steps of 1 m
    assert slam._clip() == cfg.max_step_m and slam._windows()[0] == 4.5
    slam._steps = [(12.0, 0.0)]
    assert slam._windows()[0] == cfg.linear_window_max_m
    # small recent motion: a narrow first window, three times the largest step and turn plus the margins
    slam._steps = [(0.05, math.radians(2.0))] * 9
    assert slam._windows()[1] is None  # fewer than motion_recent_scans steps known
    slam._steps.append((0.06, math.radians(1.0)))
    full, (lin, ang) = slam._windows()
    assert full == cfg.linear_window_m
    assert math.isclose(lin, 3.0 * 0.06 + 0.25) and math.isclose(ang, 3.0 * 2.0 + 10.0)
    slam._steps = [(0.95, 0.0)] * 10  # the shared logs' steps: the narrow window would not be narrower
    assert slam._windows()[1] is None
    off = LidarSlam(LidarSlamConfig(window_per_step=0.0, clip_follows_steps=False, narrow_per_step=0.0), np.zeros(3))
    off._steps = [(4.0, 0.0)] * 3 + [(0.05, 0.0)]
    assert off._windows() == (off.config.linear_window_m, None) and off._clip() == off.config.max_step_m


def test_front_end_follows_steps_of_four_metres_after_a_stop():
    # a corridor robot logging every 3.5-4.5 m (its first step 2.5 m), with a stop: after it the prediction is
    # the stop's 5 cm and the next step of 4.5 m lies beyond the +-3 m window; the window of 1.5 times the
    # largest recent step covers it, so every step is matched to a few millimetres, and without it the front end
    # takes the stop's 4.5 m step as none
    xs = [1.0, 3.5, 7.0, 10.5, 10.55, 15.05, 19.05, 23.55]
    poses = [np.array([x, 1.0, 0.0]) for x in xs]
    walls = _corridor_walls()
    got, _ = _run(walls, poses, LidarSlamConfig(loop_closure=False))
    assert _step_errors(got, poses).max() < 0.05
    off, _ = _run(walls, poses, LidarSlamConfig(loop_closure=False, window_per_step=0.0, clip_follows_steps=False))
    assert _step_errors(off, poses).max() > 1.0


def test_small_motion_searches_a_narrow_window_and_falls_back_on_a_sudden_turn():
    # 14 steps of 5 cm and 0.6 deg (a log at the sensor's rate), then a turn of 60 deg while moving 0.3 m: the
    # small steps are searched over +-0.4 m and +-11.7 deg first; the turn lies outside that window, fits
    # poorly there (0.07 against a recent median near 0.6) and is searched again over the full window, which
    # matches it. The small steps' best poses lie inside the narrow window, so the run is the full window's
    poses = [np.array([2.0 + 0.05 * k, 3.0, 0.01 * k]) for k in range(15)]
    poses.append(poses[-1] + np.array([0.3, 0.0, math.radians(60.0)]))
    got, slam = _run(_ROOM, poses, LidarSlamConfig(loop_closure=False))
    assert _step_errors(got, poses).max() < 0.02
    assert abs(math.degrees(relative(got[-2], got[-1])[2]) - 60.0) < 0.5
    assert slam.narrow_searches == 5 and slam.narrow_fallbacks == 1  # scans 11-15, once ten steps are known
    full, slam_full = _run(_ROOM, poses, LidarSlamConfig(loop_closure=False, narrow_per_step=0.0))
    assert slam_full.narrow_searches == 0 and np.array_equal(got, full)


def _run_held(config, rng):
    """11 steps of 1 m along the corridor, 10 scans standing (1 cm range noise each), then 1 m twice."""
    xs = [1.0 + k for k in range(12)] + [12.0] * 10 + [13.0, 14.0]
    poses = [np.array([x, 1.0, 0.0]) for x in xs]
    angles = np.radians(np.arange(-180.0, 180.0, 0.5))
    slam = LidarSlam(config, poses[0])
    walls = _corridor_walls()
    for k, p in enumerate(poses):
        r = _ray_cast(p, angles, walls)
        if 12 <= k < 22:
            r = r + rng.normal(0.0, 0.01, r.shape)
        slam.step(r, angles)
    return _step_errors(np.array(slam.local), poses), slam


def test_a_stop_in_a_log_of_metre_steps_keeps_the_full_window():
    # the standing scans' steps (their match's noise: millimetres) are left out of the recent steps, so the
    # window after the stop still follows the 1 m steps (no narrow window of centimetres, which could hold the
    # robot where it stood: CSAIL with stops) and every step is matched; counted, they open the narrow window
    err, slam = _run_held(LidarSlamConfig(loop_closure=False), np.random.default_rng(0))
    assert slam.narrow_searches == 0 and len(slam._steps) == 13  # the 11 + 2 steps that moved
    assert err.max() < 0.05
    _, counted = _run_held(
        LidarSlamConfig(loop_closure=False, standing_step_m=1e-9, standing_turn_deg=1e-9), np.random.default_rng(0)
    )
    assert counted.narrow_searches >= 1


@pytest.mark.parametrize(
    "change",
    [
        {"narrow_fallback": "none"},
        {"clip_quantile": 1.5},
        {"linear_window_max_m": 2.0},
        {"motion_recent_scans": 0},
        {"standing_step_m": -0.01},
        {"narrow_margin_m": -0.1},
    ],
)
def test_window_settings_out_of_range_are_config_errors(change):
    with pytest.raises(ConfigError):
        LidarSlamConfig(**change)
