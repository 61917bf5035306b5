"""Movers: no overlap with walls, the robot or each other; fixed speed; modes; errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from floorplans.loader import load_floorplan
from mapping.core.errors import ConfigError
from sim_lidar.movers import GAP, MoverConfig, simulate_movers
from sim_lidar.raycast import MoverShapes
from sim_lidar.trajectory import TrajectoryConfig, plan_trajectory, wall_clearance_at
from tests.conftest import box_world

ROBOT_RADIUS = 0.2


@pytest.fixture(scope="module")
def lab_run():
    plan = load_floorplan("lab.png")
    traj = plan_trajectory(plan, TrajectoryConfig(waypoints=8, steps=450), np.random.default_rng(0))
    return plan, traj


def _check_tracks(plan, poses, tracks, cfg: MoverConfig, min_moving: float = 0.5) -> None:
    P = tracks.positions
    T, N, _ = P.shape
    assert N == cfg.count and T == poses.shape[0]
    R = cfg.footprint_radius
    assert tracks.footprint_radius == pytest.approx(R)
    # walls: the cell-centre clearance and the half-diagonal lower bound both keep the footprint
    flat = P.reshape(-1, 2)
    ij = plan.world_to_cell(flat)
    assert plan.in_bounds(ij).all()
    assert plan.wall_clearance[ij[:, 1], ij[:, 0]].min() >= R
    assert wall_clearance_at(plan, flat).min() >= R
    # the robot and the other movers
    d_robot = np.linalg.norm(P - poses[:, None, :2], axis=2)
    assert d_robot.min() >= ROBOT_RADIUS + R + GAP - 1e-9
    if N > 1:
        d = np.linalg.norm(P[:, :, None] - P[:, None], axis=3)
        d[:, np.arange(N), np.arange(N)] = np.inf
        assert d.min() >= 2 * R + GAP - 1e-9
    # fixed speed: never more than speed * dt per step, and most steps at full speed
    step = np.linalg.norm(np.diff(P, axis=0), axis=2)
    assert step.max() <= cfg.speed * 0.1 + 1e-9
    assert np.mean(step > 0.9 * cfg.speed * 0.1) >= min_moving


@pytest.mark.parametrize("mode", ["random_walk", "crossing", "circling"])
@pytest.mark.parametrize("shape", ["disc", "box"])
def test_movers_never_overlap(lab_run, mode: str, shape: str) -> None:
    plan, traj = lab_run
    cfg = MoverConfig(count=3, mode=mode, shape=shape)
    tracks = simulate_movers(plan, traj.poses, traj.times, cfg, np.random.default_rng(11), robot_radius=ROBOT_RADIUS)
    # circling movers in a cluttered plan often wait where walls cut their circle
    _check_tracks(plan, traj.poses, tracks, cfg, min_moving=0.1 if mode == "circling" else 0.5)
    # movers stay near the robot (within a typical lidar range) for most of the run
    d_robot = np.linalg.norm(tracks.positions - traj.poses[:, None, :2], axis=2)
    assert np.mean(d_robot < 8.0) > 0.8


def test_crowded_office_still_never_overlaps() -> None:
    plan = load_floorplan("office.png")
    traj = plan_trajectory(plan, TrajectoryConfig(waypoints=8, steps=500), np.random.default_rng(4))
    cfg = MoverConfig(count=4, mode="random_walk", shape="box")
    tracks = simulate_movers(plan, traj.poses, traj.times, cfg, np.random.default_rng(0))
    _check_tracks(plan, traj.poses, tracks, cfg)


def test_crossing_movers_cross_the_route(lab_run) -> None:
    plan, traj = lab_run
    cfg = MoverConfig(count=1, mode="crossing")
    tracks = simulate_movers(plan, traj.poses, traj.times, cfg, np.random.default_rng(2))
    # side of the robot's heading line the mover is on: it changes many times
    rel = tracks.positions[:, 0] - traj.poses[:, :2]
    th = traj.poses[:, 2]
    side = np.sign(np.cos(th) * rel[:, 1] - np.sin(th) * rel[:, 0])
    assert np.count_nonzero(np.diff(side[side != 0]) != 0) >= 4


def _straight_robot(T: int = 400, speed: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(T) * 0.1
    x = 4.0 + speed * t * (8.0 / (speed * t[-1]))  # 4 m -> 12 m
    poses = np.column_stack([x, np.full(T, 8.0), np.zeros(T)])
    return poses, t


def test_circling_mover_keeps_its_distance() -> None:
    plan = box_world(width=320, height=320, boxes=())  # 16 m x 16 m empty room
    poses, t = _straight_robot()
    cfg = MoverConfig(count=2, mode="circling", circle_radius=1.5)
    tracks = simulate_movers(plan, poses, t, cfg, np.random.default_rng(3))
    d = np.linalg.norm(tracks.positions - poses[:, None, :2], axis=2)
    np.testing.assert_allclose(d, 1.5, atol=1e-9)
    _check_tracks(plan, poses, tracks, cfg, min_moving=0.95)
    # it really goes round: more than one full turn of bearing relative to the robot
    rel = tracks.positions[:, 0] - poses[:, :2]
    bearing = np.unwrap(np.arctan2(rel[:, 1], rel[:, 0]))
    assert abs(bearing[-1] - bearing[0]) > 2 * math.pi


def test_shapes_at(lab_run) -> None:
    plan, traj = lab_run
    for shape in ("disc", "box"):
        cfg = MoverConfig(count=2, shape=shape, box_size=(0.8, 0.5))
        tracks = simulate_movers(plan, traj.poses[:50], traj.times[:50], cfg, np.random.default_rng(0))
        s = tracks.shapes_at(10)
        assert isinstance(s, MoverShapes)
        if shape == "disc":
            np.testing.assert_allclose(s.discs[:, :2], tracks.positions[10])
            np.testing.assert_allclose(s.discs[:, 2], cfg.radius)
            np.testing.assert_array_equal(s.disc_ids, [0, 1])
        else:
            np.testing.assert_allclose(s.boxes[:, :2], tracks.positions[10])
            np.testing.assert_allclose(s.boxes[:, 2:4], [[0.4, 0.25], [0.4, 0.25]])
            np.testing.assert_allclose(s.boxes[:, 4], tracks.headings[10])
            np.testing.assert_array_equal(s.box_ids, [0, 1])


def test_same_seed_same_movers(lab_run) -> None:
    plan, traj = lab_run
    cfg = MoverConfig(count=2)
    a = simulate_movers(plan, traj.poses[:150], traj.times[:150], cfg, np.random.default_rng(5))
    b = simulate_movers(plan, traj.poses[:150], traj.times[:150], cfg, np.random.default_rng(5))
    c = simulate_movers(plan, traj.poses[:150], traj.times[:150], cfg, np.random.default_rng(6))
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.headings, b.headings)
    assert not np.array_equal(a.positions, c.positions)


def test_no_movers(lab_run) -> None:
    plan, traj = lab_run
    tracks = simulate_movers(plan, traj.poses, traj.times, MoverConfig(count=0), np.random.default_rng(0))
    assert tracks.positions.shape == (traj.poses.shape[0], 0, 2)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"count": -1},
        {"shape": "triangle"},
        {"mode": "teleport"},
        {"radius": 0.0},
        {"speed": -1.0},
        {"box_size": (0.5, -0.1)},
        {"box_size": (0.5,)},
        {"circle_radius": float("nan")},
    ],
)
def test_invalid_mover_config(kwargs) -> None:
    with pytest.raises(ConfigError) as exc:
        MoverConfig(**kwargs)
    assert "\n" not in str(exc.value)


def test_movers_that_cannot_fit() -> None:
    plan = box_world(width=80, height=60, boxes=())  # 4 m x 3 m room
    poses = np.array([[2.0, 1.5, 0.0], [2.0, 1.5, 0.0]])
    t = np.array([0.0, 0.1])
    cases = [
        MoverConfig(radius=2.0),  # too big for the room
        MoverConfig(count=200),  # too many
        MoverConfig(mode="circling", circle_radius=0.3),  # inside the robot
    ]
    for cfg in cases:
        with pytest.raises(ConfigError) as exc:
            simulate_movers(plan, poses, t, cfg, np.random.default_rng(0))
        assert "\n" not in str(exc.value)


def test_movers_on_a_coarse_real_map(shared_floorplans) -> None:
    # willow is 0.1 m per cell: the half-cell-diagonal allowance matters there
    plan = load_floorplan(shared_floorplans / "willow-2010-02-18-0.10.yaml")
    traj = plan_trajectory(plan, TrajectoryConfig(waypoints=4, steps=400), np.random.default_rng(1))
    cfg = MoverConfig(count=2, mode="crossing")
    tracks = simulate_movers(plan, traj.poses, traj.times, cfg, np.random.default_rng(0))
    _check_tracks(plan, traj.poses, tracks, cfg)


@pytest.mark.parametrize("mode", ["stop_and_go", "random_walk"])
def test_two_blocked_movers_do_not_side_step_each_other_for_ever(mode) -> None:
    # four walkers on the lab: a mover blocked by another used to detour sideways and step back
    # for hundreds of steps (positions A, B, A, ...); a blocked mover now re-plans its route
    plan = load_floorplan("lab.png")
    traj = plan_trajectory(plan, TrajectoryConfig(waypoints=12, steps=1500), np.random.default_rng(1))
    tracks = simulate_movers(plan, traj.poses, traj.times, MoverConfig(count=4, mode=mode), np.random.default_rng(1))
    p = tracks.positions
    back = np.linalg.norm(p[2:] - p[:-2], axis=2) < 1e-9
    moved = np.linalg.norm(p[2:] - p[1:-1], axis=2) > 1e-9
    assert (back & moved).sum(axis=0).max() <= 0.05 * p.shape[0]
