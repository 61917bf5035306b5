"""TSP tours, the robot's planned and executed path, odometry and compass noise, SE(2) helpers."""

from __future__ import annotations

import itertools
import logging
import math

import numpy as np
import pytest

from floorplans.loader import load_floorplan
from mapping.core.errors import ConfigError
from mapping.core.se2 import compose, relative, se2_matrix, true_increments
from sim_lidar.odometry import OdometryConfig, compass_readings, corrupt_odometry
from sim_lidar.trajectory import (
    NavigationGrid,
    TrajectoryConfig,
    auto_waypoint_counts,
    plan_trajectory,
    wall_clearance_at,
)
from sim_lidar.tsp import _nearest_neighbour, tour_length, tsp_tour
from tests.conftest import box_world

REAL_MAPS = ("depot.yaml", "tb3_sandbox.yaml", "willow-2010-02-18-0.10.yaml")


def _points_matrix(rng: np.random.Generator, m: int) -> np.ndarray:
    p = rng.random((m, 2)) * 10.0
    return np.linalg.norm(p[:, None] - p[None], axis=2)


# ---------------------------------------------------------------------- TSP
@pytest.mark.parametrize("m", [2, 3, 4, 5, 6, 7, 8])
def test_exact_tour_matches_brute_force(m: int) -> None:
    rng = np.random.default_rng(m)
    for _ in range(4):
        D = _points_matrix(rng, m)
        order = tsp_tour(D)
        assert order[0] == 0 and sorted(order.tolist()) == list(range(m))
        best = min(tour_length(D, (0, *perm)) for perm in itertools.permutations(range(1, m)))
        assert tour_length(D, order) == pytest.approx(best, abs=1e-9)


def test_exact_tour_on_an_asymmetric_matrix() -> None:
    rng = np.random.default_rng(7)
    D = rng.random((6, 6)) * 5.0
    np.fill_diagonal(D, 0.0)
    best = min(tour_length(D, (0, *perm)) for perm in itertools.permutations(range(1, 6)))
    assert tour_length(D, tsp_tour(D)) == pytest.approx(best, abs=1e-12)


@pytest.mark.parametrize("m", [13, 20, 40, 80])
def test_two_opt_is_no_worse_than_nearest_neighbour(m: int) -> None:
    D = _points_matrix(np.random.default_rng(100 + m), m)
    order = tsp_tour(D)
    assert order[0] == 0 and sorted(order.tolist()) == list(range(m))
    assert tour_length(D, order) <= tour_length(D, _nearest_neighbour(D)) + 1e-9
    np.testing.assert_array_equal(order, tsp_tour(D))  # deterministic


def test_two_opt_finds_the_convex_polygon() -> None:
    # points on a circle, shuffled: the optimal tour is the polygon, which 2-opt reaches
    m = 30
    a = np.random.default_rng(3).permutation(np.linspace(0, 2 * np.pi, m, endpoint=False))
    p = np.column_stack([np.cos(a), np.sin(a)])
    D = np.linalg.norm(p[:, None] - p[None], axis=2)
    assert tour_length(D, tsp_tour(D)) == pytest.approx(2 * m * math.sin(math.pi / m), rel=1e-9)


def test_tsp_rejects_bad_matrices() -> None:
    with pytest.raises(ConfigError):
        tsp_tour(np.zeros((3, 4)))
    with pytest.raises(ConfigError):
        tsp_tour(np.array([[0.0, np.inf], [1.0, 0.0]]))


# ---------------------------------------------------------------------- trajectory
def _check_run(plan, cfg: TrajectoryConfig, seed: int = 0):
    traj = plan_trajectory(plan, cfg, np.random.default_rng(seed))
    xy = traj.poses[:, :2]
    # clearance: the cell-centre value and the half-diagonal lower bound both keep the robot radius
    ij = plan.world_to_cell(xy)
    assert plan.in_bounds(ij).all()
    assert plan.wall_clearance[ij[:, 1], ij[:, 0]].min() >= cfg.robot_radius
    assert wall_clearance_at(plan, xy).min() >= cfg.robot_radius
    assert traj.min_wall_clearance >= cfg.robot_radius
    # the robot stays in the largest free region
    assert plan.largest_free_region()[ij[:, 1], ij[:, 0]].all()
    return traj


def test_lab_tour_is_long_closed_and_clear() -> None:
    plan = load_floorplan("lab.png")
    cfg = TrajectoryConfig()
    traj = _check_run(plan, cfg)
    assert traj.waypoints.shape == (20, 2)
    assert 80.0 < traj.distance < 200.0
    assert np.hypot(*(traj.poses[-1, :2] - traj.poses[0, :2])) < 0.3  # back at the start
    assert traj.controls[-1, 0] < 0.05  # and stopped
    np.testing.assert_allclose(traj.times, np.arange(traj.times.size) * cfg.dt)
    # every waypoint is passed within half a metre
    d = np.linalg.norm(traj.poses[None, :, :2] - traj.waypoints[:, None], axis=2).min(axis=1)
    assert d.max() < 0.5


def test_office_tour_keeps_clearance() -> None:
    _check_run(load_floorplan("office.png"), TrajectoryConfig(waypoints=8), seed=3)


@pytest.mark.parametrize("name", REAL_MAPS)
def test_real_maps_keep_clearance(shared_floorplans, name: str) -> None:
    plan = load_floorplan(shared_floorplans / name)
    traj = _check_run(plan, TrajectoryConfig(waypoints=4, steps=1500), seed=1)
    assert traj.distance > 3.0


def test_unicycle_respects_limits_and_integrates_its_controls() -> None:
    cfg = TrajectoryConfig(waypoints=6, v_max=0.5, omega_max=0.9, a_max=0.4, alpha_max=1.5)
    traj = plan_trajectory(load_floorplan("office.png"), cfg, np.random.default_rng(5))
    v, w = traj.controls[:, 0], traj.controls[:, 1]
    eps = 1e-9
    assert v.min() >= 0.0 and v.max() <= cfg.v_max + eps
    assert np.abs(w).max() <= cfg.omega_max + eps
    assert np.abs(np.diff(v)).max() <= cfg.a_max * cfg.dt + eps
    assert np.abs(np.diff(w)).max() <= cfg.alpha_max * cfg.dt + eps
    assert v.max() > 0.9 * cfg.v_max  # it does reach speed
    p = traj.poses
    np.testing.assert_allclose(p[1:, 0], p[:-1, 0] + v[1:] * np.cos(p[:-1, 2]) * cfg.dt, atol=1e-12)
    np.testing.assert_allclose(p[1:, 1], p[:-1, 1] + v[1:] * np.sin(p[:-1, 2]) * cfg.dt, atol=1e-12)
    dtheta = np.angle(np.exp(1j * (p[1:, 2] - p[:-1, 2])))
    np.testing.assert_allclose(dtheta, w[1:] * cfg.dt, atol=1e-12)
    assert traj.distance == pytest.approx(v.sum() * cfg.dt)


def test_steps_and_distance_limits() -> None:
    plan = box_world(width=160, height=120, boxes=((70, 50, 90, 70),))
    traj = plan_trajectory(plan, TrajectoryConfig(waypoints=4, steps=77), np.random.default_rng(0))
    assert traj.poses.shape == (77, 3) and traj.controls.shape == (77, 2)
    traj = plan_trajectory(plan, TrajectoryConfig(waypoints=4, distance_m=30.0), np.random.default_rng(0))
    assert 30.0 <= traj.distance <= 30.0 + 0.6 * 0.1 + 1e-9  # loops the tour until 30 m
    _check_run(plan, TrajectoryConfig(waypoints=4, distance_m=30.0))


def test_same_seed_same_trajectory() -> None:
    plan = load_floorplan("office.png")
    cfg = TrajectoryConfig(waypoints=5)
    a = plan_trajectory(plan, cfg, np.random.default_rng(9))
    b = plan_trajectory(plan, cfg, np.random.default_rng(9))
    c = plan_trajectory(plan, cfg, np.random.default_rng(10))
    np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_array_equal(a.waypoints, b.waypoints)
    assert not np.array_equal(a.waypoints, c.waypoints)


def test_navigation_grid_paths_are_geodesic() -> None:
    # a wall across the room with a gap at the top: the geodesic detours around it
    plan = box_world(width=100, height=60, boxes=((49, 0, 51, 45),))
    grid = NavigationGrid(plan, 0.15)
    a, b = grid.node_of(np.array([[1.0, 0.5], [4.0, 0.5]]))
    dist, pred = grid.shortest_paths([a])
    path = grid.path_points(pred[0], int(a), int(b))
    assert np.allclose(path[0], grid.points[a]) and np.allclose(path[-1], grid.points[b])
    assert grid.contains(path).all()
    steps = np.hypot(*np.diff(path, axis=0).T)
    assert dist[0, b] == pytest.approx(steps.sum())
    assert dist[0, b] > 2 * (45 * 0.05 - 0.5)  # up and over the wall and back down
    short = grid.shortcut(path)
    assert len(short) < len(path) and all(grid.line_of_sight(p, q) for p, q in itertools.pairwise(short))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"waypoints": 1},
        {"waypoints": "many"},
        {"waypoints": 2.5},
        {"waypoints": True},
        {"robot_radius": 0.0},
        {"v_max": -1.0},
        {"omega_max": 0.0},
        {"a_max": float("nan")},
        {"dt": 0.0},
        {"clearance_margin": -0.1},
        {"steps": 0},
        {"distance_m": -5.0},
        {"waypoint_spacing": 0.0},
    ],
)
def test_invalid_trajectory_config(kwargs) -> None:
    with pytest.raises(ConfigError) as exc:
        TrajectoryConfig(**kwargs)
    assert "\n" not in str(exc.value)


def test_too_many_waypoints_and_too_big_robot() -> None:
    plan = load_floorplan("office.png")
    with pytest.raises(ConfigError, match="waypoints") as exc:
        plan_trajectory(plan, TrajectoryConfig(waypoints=500), np.random.default_rng(0))
    assert "\n" not in str(exc.value)
    with pytest.raises(ConfigError, match="clearance") as exc:
        plan_trajectory(plan, TrajectoryConfig(robot_radius=3.0), np.random.default_rng(0))
    assert "\n" not in str(exc.value)


def test_auto_waypoints_take_the_first_count_that_fits(caplog) -> None:
    assert TrajectoryConfig().waypoints == "auto"
    counts = auto_waypoint_counts()
    assert counts == (20, 14, 9, 6, 4, 3)  # each max(3, int(0.7 n)) of the one before
    plan = box_world()  # 4 m x 3 m: 20 waypoints 1 m apart do not fit
    with caplog.at_level(logging.INFO, logger="sim_lidar.trajectory"):
        auto = plan_trajectory(plan, TrajectoryConfig(steps=60), np.random.default_rng(0))
    m = auto.waypoints.shape[0]
    assert m in counts[1:]
    assert f"plan 'box_world': 20 waypoints do not fit; using {m}" in caplog.text
    # the same run as asking for that count: every count is thrown on the same random order of cells
    same = plan_trajectory(plan, TrajectoryConfig(waypoints=m, steps=60), np.random.default_rng(0))
    np.testing.assert_array_equal(auto.waypoints, same.waypoints)
    np.testing.assert_array_equal(auto.poses, same.poses)
    # the count tried before it does not fit: asked for explicitly, that is a one-line ConfigError
    bigger = counts[counts.index(m) - 1]
    with pytest.raises(ConfigError, match=rf"TrajectoryConfig.waypoints={bigger}: only \d+ waypoints") as exc:
        plan_trajectory(plan, TrajectoryConfig(waypoints=bigger), np.random.default_rng(0))
    assert "\n" not in str(exc.value)
    # a plan that fits 20 takes 20 and says nothing
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="sim_lidar.trajectory"):
        lab = plan_trajectory(load_floorplan("lab.png"), TrajectoryConfig(steps=10), np.random.default_rng(0))
    assert lab.waypoints.shape == (20, 2) and "do not fit" not in caplog.text


def test_auto_waypoints_refuse_a_plan_without_room_for_three() -> None:
    plan = box_world(width=30, height=24, boxes=())  # 1.5 m x 1.2 m
    with pytest.raises(ConfigError, match="waypoints='auto': not even 3 waypoints") as exc:
        plan_trajectory(plan, TrajectoryConfig(), np.random.default_rng(0))
    assert "\n" not in str(exc.value)


# ---------------------------------------------------------------------- SE(2)
def test_se2_helpers_agree() -> None:
    rng = np.random.default_rng(1)
    a = np.column_stack([rng.normal(size=(50, 2)), rng.uniform(-np.pi, np.pi, 50)])
    u = np.column_stack([rng.normal(size=(50, 2)), rng.uniform(-np.pi, np.pi, 50)])
    b = compose(a, u)
    np.testing.assert_allclose(relative(a, b), u, atol=1e-12)
    Mb = se2_matrix(a) @ se2_matrix(u)
    np.testing.assert_allclose(Mb, se2_matrix(b), atol=1e-12)
    assert (b[:, 2] > -np.pi).all() and (b[:, 2] <= np.pi).all()
    np.testing.assert_allclose(relative(a, a), 0.0, atol=1e-15)


# ---------------------------------------------------------------------- odometry and compass
def _poses() -> np.ndarray:
    traj = plan_trajectory(load_floorplan("office.png"), TrajectoryConfig(waypoints=4), np.random.default_rng(2))
    return traj.poses


def test_true_increments_rebuild_the_poses() -> None:
    poses = _poses()
    u = true_increments(poses)
    assert np.all(u[0] == 0.0)
    rebuilt = [poses[0]]
    for k in range(1, len(poses)):
        rebuilt.append(compose(rebuilt[-1], u[k]))
    np.testing.assert_allclose(np.array(rebuilt), poses, atol=1e-9)


def test_noise_free_odometry_is_exact() -> None:
    poses = _poses()
    cfg = OdometryConfig(alpha1=0, alpha2=0, alpha3=0, alpha4=0, rot_floor=0, trans_floor=0)
    np.testing.assert_allclose(
        corrupt_odometry(poses, cfg, np.random.default_rng(0)), true_increments(poses), atol=1e-12
    )


def test_odometry_noise_follows_the_motion_model() -> None:
    # a straight 0.1 m step repeated: translation std = sqrt(alpha3) * 0.1, rotation std = sqrt(2 alpha2) * 0.1
    n = 20000
    poses = np.column_stack([0.1 * np.arange(n), np.zeros(n), np.zeros(n)])
    cfg = OdometryConfig(alpha1=0.0, alpha2=0.05**2, alpha3=0.1**2, alpha4=0.0, rot_floor=0.0, trans_floor=0.0)
    u = corrupt_odometry(poses, cfg, np.random.default_rng(4))[1:]
    trans = np.hypot(u[:, 0], u[:, 1])
    assert trans.mean() == pytest.approx(0.1, rel=0.01)
    assert trans.std() == pytest.approx(0.1 * 0.1, rel=0.05)
    assert u[:, 2].std() == pytest.approx(math.sqrt(2) * 0.05 * 0.1, rel=0.05)  # rot1 + rot2


def test_compass() -> None:
    poses = _poses()
    c = compass_readings(poses, OdometryConfig(compass_sigma_deg=2.0), np.random.default_rng(0))
    err = np.angle(np.exp(1j * (c - poses[:, 2])))
    assert np.abs(err.mean()) < 0.01 and err.std() == pytest.approx(math.radians(2.0), rel=0.1)
    assert (c > -np.pi).all() and (c <= np.pi).all()
    assert np.isnan(compass_readings(poses, OdometryConfig(compass=False), np.random.default_rng(0))).all()


@pytest.mark.parametrize(
    "kwargs",
    [{"alpha1": -0.1}, {"alpha3": float("inf")}, {"trans_floor": -1e-3}, {"compass_sigma_deg": -1}, {"compass": "yes"}],
)
def test_invalid_odometry_config(kwargs) -> None:
    with pytest.raises(ConfigError) as exc:
        OdometryConfig(**kwargs)
    assert "\n" not in str(exc.value)
