"""The mapper against a simulator no kinder than the world: mixed pixels, dark walls, odometry bias.

The veil test runs inside the compiled step and gives the staged path's bits; a no-return beam
does not clear a surface the map holds (a glass wall that returns only some beams).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from floorplans.loader import load_floorplan
from mapping.estimation.mapper import Mapper, MapperConfig, mixed_pixels, veiled_points
from mapping.estimation.occupancy import OccupancyConfig, OccupancyGrid
from sim_lidar.run import SimulationConfig, simulate


@pytest.fixture(scope="module")
def mixed_run():
    plan = load_floorplan("lab")
    cfg = SimulationConfig.from_dict(
        {"trajectory": {"steps": 60}, "lidar": {"mixed_pixel_prob": 0.5, "dark_dropout": 0.8}, "seed": 2}
    )
    return plan, simulate(plan, cfg)


def _run(plan, run, config: MapperConfig, compiled: bool):
    mapper = Mapper(config, plan, run.poses[0], compiled=compiled)
    res = [mapper.step(run.ranges[k], run.angles, run.odometry[k], run.compass[k]) for k in range(run.steps)]
    return mapper, res


@pytest.mark.parametrize(
    "config",
    [MapperConfig(), MapperConfig(veil_angle_deg=10.0, mixed_pixel_sigmas=0.0)],
    ids=["mixed-pixel-test", "veil"],
)
def test_dropped_points_in_the_compiled_step_give_the_staged_path_bit_for_bit(mixed_run, config):
    plan, run = mixed_run
    fast, a = _run(plan, run, config, compiled=True)
    slow, b = _run(plan, run, config, compiled=False)
    assert sum(int(fast._dropped(r, run.angles).sum()) for r in run.ranges) > 20  # the test drops points
    for ra, rb in zip(a, b, strict=True):
        assert np.array_equal(ra.pose, rb.pose) and np.array_equal(ra.covariance, rb.covariance)
        assert np.array_equal(ra.labels, rb.labels) and ra.points_used == rb.points_used
    assert np.array_equal(fast.static_points(), slow.static_points())
    assert np.array_equal(fast.occupancy_grid().log_odds, slow.occupancy_grid().log_odds)
    off, _ = _run(plan, run, MapperConfig(mixed_pixel_sigmas=0.0), compiled=True)
    assert not np.array_equal(off.occupancy_grid().log_odds, fast.occupancy_grid().log_odds)


def _edge_scan() -> tuple[np.ndarray, np.ndarray]:
    a = np.radians(np.arange(-10.0, 11.0))
    r = 2.0 / np.cos(a)  # a wall 2 m ahead
    r[11:] += 3.0  # a depth edge between beams 10 and 11 ...
    r[10] = 3.5  # ... and beam 10 a mixed pixel between the two surfaces
    return r, a


def test_mixed_pixel_test_drops_the_mixed_pixel_and_keeps_edges_and_thin_objects() -> None:
    r, a = _edge_scan()
    assert np.flatnonzero(mixed_pixels(r, a, 0.06)).tolist() == [10]
    assert np.flatnonzero(veiled_points(r, a, 10.0)).tolist() == [9, 10, 11]  # the veil takes the edges too
    assert not mixed_pixels(r, a, 0.0).any()
    r[10] = 2.0 / math.cos(a[10])  # no mixed pixel: the edge points of both surfaces stay
    assert not mixed_pixels(r, a, 0.06).any()
    r[5] = 1.0  # a thin object in front of the wall
    r[0:5] = 3.0 / np.cos(a[0:5])  # and a surface that slopes away (a grazing wall)
    assert not mixed_pixels(r, a, 0.06).any()
    rng = np.random.default_rng(0)
    wall = 2.0 / np.cos(a) + rng.normal(0.0, 0.01, a.shape[0])  # a noisy wall
    assert not mixed_pixels(wall, a, 0.06).any()


def test_no_return_beams_do_not_clear_a_wall_that_returns_sometimes() -> None:
    # a wall 2.02 m ahead (cell 40) that returns one beam in five; the others give no return
    grid = OccupancyGrid((40, 120), 0.05, (0.0, -1.0, 0.0), OccupancyConfig(no_return_clear_m=4.0))
    a = np.zeros(1)
    for k in range(200):
        r = np.array([2.02]) if k % 5 == 0 else np.array([np.nan])
        grid.update(np.array([0.0, 0.0, 0.0]), r, a, np.ones(1, dtype=bool))
    L = grid.log_odds
    assert L[20, 40] > math.log(0.65 / 0.35)  # the wall stays occupied
    assert np.all(L[20, 5:39] < math.log(0.25 / 0.75))  # the space before it is free
    # without the wall in the map, the same no-return beams clear the wall's cell
    bare = OccupancyGrid((40, 120), 0.05, (0.0, -1.0, 0.0), OccupancyConfig(no_return_clear_m=4.0))
    for _ in range(160):
        bare.update(np.array([0.0, 0.0, 0.0]), np.array([np.nan]), a, np.ones(1, dtype=bool))
    assert bare.log_odds[20, 40] < math.log(0.25 / 0.75)


def test_odometry_bias_converges_to_the_scale_and_drift_from_exact_posteriors() -> None:
    from mapping.core.se2 import compose
    from mapping.estimation.scan_filter import FilterNoise, OdometryBias

    bias = OdometryBias(FilterNoise())
    assert np.allclose(bias.correct([0.05, 0.01, 0.02]), [0.05, 0.01, 0.02])  # the prior corrects nothing
    rng = np.random.default_rng(3)
    scale, drift = 1.02, math.radians(0.5)  # the odometry's distances 2 % long, 0.5 deg/m of turn
    x = np.zeros(3)
    P = np.diag([1e-6, 1e-6, 1e-6])
    for _ in range(2000):
        true = np.array([0.05, 0.0, rng.normal(0.0, 0.05)])
        u = np.array([scale * true[0], scale * true[1], true[2] + drift * 0.05])
        x1 = compose(x, true)  # the scan update put the posterior on the truth
        bias.update(u, x, P, x1, P)
        x = x1
    assert bias.b[0] == pytest.approx(1.0 / scale, abs=1e-3)
    assert bias.b[1] == pytest.approx(drift, abs=math.radians(0.02))
    fixed = bias.correct([0.051, 0.0, 0.0])
    assert fixed[0] == pytest.approx(0.051 / scale, rel=1e-3) and fixed[2] == pytest.approx(-drift * 0.051, rel=0.05)


def test_odometry_bias_takes_a_wheel_scale_error_out_of_the_trajectory() -> None:
    from mapping.estimation.scan_filter import ScanFilterConfig

    plan = load_floorplan("lab")
    cfg = SimulationConfig.from_dict(
        {"trajectory": {"steps": 300}, "odometry": {"wheel_scale_error": 0.03, "compass": False}, "seed": 4}
    )
    run = simulate(plan, cfg)
    err = {}
    for on in (False, True):
        mapper = Mapper(MapperConfig(filter=ScanFilterConfig(odometry_bias=on)), plan, run.poses[0])
        poses = np.array(
            [mapper.step(run.ranges[k], run.angles, run.odometry[k], run.compass[k]).pose for k in range(run.steps)]
        )
        err[on] = float(np.sqrt(np.mean(np.sum((poses[:, :2] - run.poses[:, :2]) ** 2, axis=1))))
        if on:
            assert 1.0 / 1.03 - 0.01 < mapper.filter.bias.b[0] < 0.995  # learnt most of the 3 % scale error
    assert err[True] < err[False]
