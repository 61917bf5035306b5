"""A changing world: scenarios, beam classes, the final layout, forgetting, and the per-class gate scores."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from floorplans.floorplan import OCCUPIED, footprint_mask
from floorplans.loader import load_floorplan
from mapping.core.errors import ConfigError
from mapping.estimation.gate import GateConfig
from mapping.estimation.mapper import Mapper, MapperConfig
from mapping.estimation.occupancy import logit
from mapping.evaluation.dynamics import (
    ForgetTracker,
    LeaveEvent,
    final_layout,
    gate_label_scores,
    ghost_mask,
    leave_events,
    observable_walls,
)
from sim_lidar.lidar import LidarConfig, beam_angles
from sim_lidar.movers import MoverConfig, MoverTracks
from sim_lidar.raycast import MoverShapes, Raycaster
from sim_lidar.run import SimulatedRun, SimulationConfig, simulate
from sim_lidar.scenarios import (
    CLASS_MOVING,
    CLASS_SEMI_STATIC,
    CLASS_STATIC,
    SCENARIOS,
    SceneryConfig,
    scenario_overrides,
)
from tests.conftest import box_world

DT = 0.1


def _stand_then_walk(stand_s: float, after_s: float):
    """Robot pacing slowly in a 10 m x 8 m room; a person walks in, stands ``stand_s`` at (6.5, 5),
    walks on to (8.5, 1.5) and stays there ``after_s``. Returns the plan, poses, person track and
    the step at which the person walks on."""
    plan = box_world(200, 160, boxes=((60, 100, 80, 120),))
    walk_in = np.linspace([8.5, 6.5], [6.5, 5.0], 25)
    stand = np.repeat([[6.5, 5.0]], round(stand_s / DT), axis=0)
    walk_on = np.linspace([6.5, 5.0], [8.5, 1.5], 40)[1:]
    stay = np.repeat([[8.5, 1.5]], round(after_s / DT), axis=0)
    person = np.vstack([walk_in, stand, walk_on, stay])
    T = person.shape[0]
    t = np.arange(T) * DT
    x = 2.5 + 0.5 * np.sin(2 * math.pi * t / 20.0)  # +-0.5 m along x, 20 s period
    poses = np.column_stack([x, np.full(T, 3.0), np.zeros(T)])
    return plan, poses, person, walk_in.shape[0] + stand.shape[0]


@pytest.mark.parametrize("gate", ["none", "adaptive"])
def test_a_person_who_stood_20_s_leaves_no_ghost_10_s_after_walking_on(gate: str) -> None:
    plan, poses, person, leave = _stand_then_walk(20.0, 10.0)
    caster = Raycaster(plan)
    angles = beam_angles(LidarConfig())
    rng = np.random.default_rng(4)
    mapper = Mapper(MapperConfig(gate=GateConfig(name=gate)), plan, poses[0])
    spot = footprint_mask(plan, [[6.5, 5.0]], [[0.5, 0.5]], [False], [0.0])
    spot = np.asarray(np.nonzero(spot)).T
    thr = logit(mapper.grid.config.occupied_thresh)
    held_while_standing = 0
    for k in range(poses.shape[0]):
        shapes = MoverShapes(discs=[[*person[k], 0.25]], disc_ids=[0])
        r, _ = caster.cast(poses[k, :2], angles + poses[k, 2], 12.0, shapes)
        r = r + rng.normal(0.0, 0.01, r.shape)
        inc = np.zeros(3) if k == 0 else np.array([poses[k, 0] - poses[k - 1, 0], 0.0, 0.0])
        mapper.step(r, angles, inc, None)
        L = mapper.grid.log_odds[spot[:, 0], spot[:, 1]]
        if k == leave - 1:
            held_while_standing = int((L > thr).sum())
    L = mapper.grid.log_odds[spot[:, 0], spot[:, 1]]
    # the last scan is 10 s after the person walked on: nothing of it is left in the map
    assert poses.shape[0] - leave >= round(10.0 / DT)
    assert int((L > thr).sum()) == 0
    if gate == "none":
        assert held_while_standing > 0  # it was in the map while it stood (so the map did forget it)


@pytest.mark.parametrize("walk_in_from", [(8.5, 6.5), (7.0, 5.5)], ids=["walks-1-m-s", "creeps-0.3-m-s"])
def test_a_person_seen_walking_to_their_place_stays_out_of_the_map_while_standing(walk_in_from) -> None:
    # the adaptive gate's track persistence (GateConfig.hold_scans, default 600): the person walked
    # in view, then stood 20 s; one scan's geometry cannot tell them from furniture, which the gate
    # keeps once it has stood 1 s in one place (accept_persistent_scans); the track can
    plan, poses, person, leave = _stand_then_walk(20.0, 10.0)
    person[:25] = np.linspace(walk_in_from, [6.5, 5.0], 25)
    caster = Raycaster(plan)
    angles = beam_angles(LidarConfig())
    rng = np.random.default_rng(4)
    mapper = Mapper(MapperConfig(gate=GateConfig(name="adaptive")), plan, poses[0])
    spot = footprint_mask(plan, [[6.5, 5.0]], [[0.5, 0.5]], [False], [0.0])
    spot = np.asarray(np.nonzero(spot)).T
    thr = logit(mapper.grid.config.occupied_thresh)
    most = 0
    for k in range(leave):
        shapes = MoverShapes(discs=[[*person[k], 0.25]], disc_ids=[0])
        r, _ = caster.cast(poses[k, :2], angles + poses[k, 2], 12.0, shapes)
        r = r + rng.normal(0.0, 0.01, r.shape)
        inc = np.zeros(3) if k == 0 else np.array([poses[k, 0] - poses[k - 1, 0], 0.0, 0.0])
        mapper.step(r, angles, inc, None)
        most = max(most, int((mapper.grid.log_odds[spot[:, 0], spot[:, 1]] > thr).sum()))
    if walk_in_from[0] > 8.0:
        assert most == 0  # never in the map while it stood
    else:
        # too slow for the scan-to-scan test: no track, and after 1 s in one place it is a new object
        assert most > 0


def test_forget_tracker_times_the_clearing() -> None:
    plan, poses, person, leave = _stand_then_walk(20.0, 10.0)
    T = poses.shape[0]
    run = _fake_run(plan, poses, person)
    events = leave_events(plan, run)
    assert [e.step for e in events] == [leave]
    caster = Raycaster(plan)
    angles = beam_angles(LidarConfig())
    mapper = Mapper(MapperConfig(gate=GateConfig(name="none")), plan, poses[0])
    tracker = ForgetTracker(events, DT)
    for k in range(T):
        r, _ = caster.cast(poses[k, :2], angles, 12.0, MoverShapes(discs=[[*person[k], 0.25]], disc_ids=[0]))
        inc = np.zeros(3) if k == 0 else np.array([poses[k, 0] - poses[k - 1, 0], 0.0, 0.0])
        mapper.step(r, angles, inc, None)
        tracker.step(k, mapper.grid)
    s = tracker.summary()
    assert s["events"] == 1 and s["mapped"] == 1 and s["forgotten"] == 1
    # clamped at logit(0.97) = 3.5, misses of logit(0.4) each: about 8 scans once the beams cross
    # it, and the person needs a second or two to get out of the line of sight; a cell at the
    # footprint's edge waits for a beam to cross it as the robot drives on (noise-free ranges:
    # 4.2 s with the estimate within 1.4 mm of the truth, 2.4 s when it wandered by 6 mm)
    assert 0.5 < s["forget_s_median"] <= 5.0


def _fake_run(plan, poses, person) -> SimulatedRun:
    T = poses.shape[0]
    return SimulatedRun(
        config={},
        plan_name=plan.name,
        plan_source="",
        times=np.arange(T) * DT,
        poses=poses,
        controls=np.zeros((T, 2)),
        odometry=np.zeros((T, 3)),
        compass=np.full(T, np.nan),
        angles=beam_angles(LidarConfig()),
        ranges=np.full((T, 360), np.nan),
        labels=np.full((T, 360), -1, dtype=np.int16),
        mover_positions=person[:, None, :],
        mover_headings=np.zeros((T, 1)),
        mover_shape="disc",
        mover_radius=0.25,
        mover_box_size=(0.6, 0.4),
        waypoints=np.zeros((0, 2)),
    )


@pytest.fixture(scope="module")
def lab():
    return load_floorplan("lab.png")


def _short(name: str, seed: int = 0, steps: int = 400) -> SimulationConfig:
    d = scenario_overrides(name)
    d["trajectory"] = {"steps": steps}
    d["seed"] = seed
    return SimulationConfig.from_dict(d)


@pytest.mark.parametrize("name", ["stop_and_go", "crowd"])
def test_mover_scenarios(lab, name: str) -> None:
    run = simulate(lab, _short(name, steps=200 if name == "crowd" else 600))
    n = run.mover_positions.shape[1]
    moved = np.linalg.norm(np.diff(run.mover_positions, axis=0), axis=2) > 1e-9
    if name == "crowd":
        assert n >= 10
        # at least one pair walks together: a near-constant distance below 1 m most of the run
        d = np.linalg.norm(run.mover_positions[:, :, None] - run.mover_positions[:, None], axis=3)
        close = (d < 1.0).mean(axis=0)
        np.fill_diagonal(close, 0.0)
        assert close.max() >= 0.7
    else:
        # someone stands at least 5 s (stand times are drawn in [5, 30] s) and walks again
        longest = 0
        for i in range(n):
            run_len = 0
            for k in range(moved.shape[0]):
                run_len = 0 if moved[k, i] else run_len + 1
                longest = max(longest, run_len)
        assert 5.0 / DT <= longest <= 30.0 / DT + 1
    assert (run.classes == CLASS_MOVING).any()
    assert ((run.classes == CLASS_MOVING) <= (run.labels > 0)).all()


def test_doors_open_and_close_and_are_semi_static(lab) -> None:
    run = simulate(lab, _short("doors", steps=900))
    fix = np.flatnonzero(run.object_fixture)
    assert fix.size >= 1
    present = run.object_present[:, fix]
    assert (present.any(axis=0) & ~present.all(axis=0)).any()  # some door changes state
    door_beams = (run.labels - 1)[:, :, None] == fix[None, None, :]
    hit = door_beams.any(axis=2)
    assert hit.any()
    assert set(np.unique(run.classes[hit])) <= {CLASS_MOVING, CLASS_SEMI_STATIC}
    # the robot never passes a closed door: no pose inside a present door's box
    for j, i in enumerate(fix):
        cx, cy = run.mover_positions[0, i]
        yaw = run.mover_headings[0, i]
        u = np.cos(yaw) * (run.poses[:, 0] - cx) + np.sin(yaw) * (run.poses[:, 1] - cy)
        v = -np.sin(yaw) * (run.poses[:, 0] - cx) + np.cos(yaw) * (run.poses[:, 1] - cy)
        inside = (np.abs(u) < run.object_sizes[i, 0] / 2 + 0.2) & (np.abs(v) < run.object_sizes[i, 1] / 2 + 0.2)
        assert not (inside & present[:, j]).any()


def test_moved_furniture_changes_place_once_after_the_pass(lab) -> None:
    run = simulate(lab, SimulationConfig.from_dict({**scenario_overrides("moved_furniture"), "seed": 1}))
    fix = np.flatnonzero(run.object_fixture)
    assert fix.size >= 1
    for i in fix:
        p = run.mover_positions[:, i]
        jumps = np.flatnonzero(np.linalg.norm(np.diff(p, axis=0), axis=1) > 0)
        assert jumps.size == 1
        k = jumps[0] + 1
        assert 1.0 <= np.linalg.norm(p[k] - p[0]) <= 3.0
        d = np.linalg.norm(run.poses[: k + 1, :2] - p[0], axis=1)
        assert d.min() <= 3.0 and d[-1] > 5.0  # the robot came by and went on before it moved
    layout = final_layout(lab, run)
    assert layout.occupied.sum() > lab.occupied.sum()
    obs = observable_walls(layout, run)
    assert (obs & ~lab.occupied).any()  # furniture in its final place was seen


def test_default_run_has_no_fixtures_and_static_walls(lab) -> None:
    run = simulate(lab, SimulationConfig.from_dict({"trajectory": {"steps": 100}}))
    assert not run.object_fixture.any()
    assert final_layout(lab, run) is lab
    assert ((run.classes == CLASS_STATIC) == (run.labels == 0)).all()


def test_version_1_runs_still_load(tmp_path, lab) -> None:
    run = simulate(lab, SimulationConfig.from_dict({"trajectory": {"steps": 20}}))
    path = run.save(tmp_path / "run.npz")
    # write a version-1 file: the same arrays without the version 2 ones
    import json

    with np.load(path) as data:
        meta = json.loads(str(data["meta"][()]))
        arrays = {k: data[k] for k in data.files if k not in ("meta", "classes") and not k.startswith("object_")}
    meta["version"] = 1
    old = tmp_path / "old.npz"
    np.savez_compressed(old, meta=np.array(json.dumps(meta)), **arrays)
    back = SimulatedRun.load(old)
    assert ((back.classes == CLASS_MOVING) == (back.labels > 0)).all()
    np.testing.assert_array_equal(back.ranges, run.ranges)


def test_gate_label_scores() -> None:
    classes = np.array([[0, 0, 1, 1, 2, 2, -1]])
    gate = np.array([[0, 1, 1, 0, 0, 1, 3]])  # MOVING = 1
    s = gate_label_scores(gate, classes)
    assert s["moving"]["recall"] == pytest.approx(0.5)
    assert s["moving"]["precision"] == pytest.approx(1 / 3)
    assert s["static"]["recall"] == pytest.approx(0.5)
    assert s["semi_static"]["flagged_fraction"] == pytest.approx(0.5)
    assert s["static"]["precision"] == pytest.approx(2 / 3)  # kept: static, semi-static, moving


def test_scenario_presets_and_errors() -> None:
    assert set(SCENARIOS) >= {"random_walk", "crossing", "circling", "stop_and_go", "crowd", "doors", "moved_furniture"}
    with pytest.raises(ConfigError):
        scenario_overrides("stampede")
    with pytest.raises(ConfigError):
        MoverConfig(stand_min_s=10.0, stand_max_s=5.0)
    with pytest.raises(ConfigError):
        MoverConfig(group_max=7)
    with pytest.raises(ConfigError):
        SceneryConfig(doors=-1)
    t = MoverTracks(np.zeros((3, 2, 2)), np.zeros((3, 2)), present=np.array([[1, 0]] * 3, dtype=bool))
    assert len(t.shapes_at(0)) == 1


# ---------------------------------------------------------------------- a simulator no kinder than the world
def test_systematic_odometry_and_compass_errors() -> None:
    from sim_lidar.odometry import OdometryConfig, compass_readings, corrupt_odometry

    T = 50
    poses = np.column_stack([np.arange(T) * 0.1, np.zeros(T), np.zeros(T)])
    exact = dict(alpha1=0, alpha2=0, alpha3=0, alpha4=0, rot_floor=0, trans_floor=0, compass_sigma_deg=0)
    odo = corrupt_odometry(
        poses,
        OdometryConfig(**exact, wheel_scale_error=0.015, heading_drift_deg_per_m=0.5),
        rng=np.random.default_rng(0),
    )
    np.testing.assert_allclose(odo[1:, 0], 0.1 * 1.015)
    np.testing.assert_allclose(odo[1:, 2], math.radians(0.5) * 0.1)
    c = compass_readings(poses, OdometryConfig(**exact, compass_bias_deg=2.0), np.random.default_rng(0))
    np.testing.assert_allclose(c, math.radians(2.0))
    drift = compass_readings(poses, OdometryConfig(**exact, compass_drift_deg_per_sqrt_s=0.1), np.random.default_rng(0))
    assert np.all(np.diff(drift) != 0) and np.abs(drift).max() < math.radians(0.1) * math.sqrt(T * 0.1) * 5
    # the default draws are untouched by the new keys: same white noise either way
    a = compass_readings(poses, OdometryConfig(), np.random.default_rng(3))
    b = compass_readings(poses, OdometryConfig(compass_bias_deg=1.0), np.random.default_rng(3))
    np.testing.assert_allclose(b - a, math.radians(1.0), atol=1e-12)


def test_surface_faults_mixed_pixels_and_dark_dropouts() -> None:
    from sim_lidar.lidar import surface_faults

    r = np.array([2.0, 2.0, 2.0, 5.0, 5.0, 5.0])
    lab = np.zeros(6, dtype=np.int16)
    cfg = LidarConfig(mixed_pixel_prob=1.0, dark_dropout=1.0)
    out, out_lab = surface_faults(
        r, lab, np.array([0, 0, 0, 0, 0, 1], bool), cfg, np.random.default_rng(1), full_turn=False
    )
    assert 2.0 <= out[2] <= 5.0 and out[2] not in (2.0, 5.0)  # the beam at the edge mixes the two
    np.testing.assert_array_equal(out[[0, 1, 3, 4]], r[[0, 1, 3, 4]])
    assert np.isnan(out[5]) and out_lab[5] == -1
    off, _ = surface_faults(r, lab, None, LidarConfig(), np.random.default_rng(1))
    np.testing.assert_array_equal(off, r)


def test_dark_surfaces_from_yaml_and_colour(tmp_path) -> None:
    from PIL import Image

    img = np.full((40, 60, 3), 255, np.uint8)
    img[:3, :], img[-3:, :], img[:, :3], img[:, -3:] = 0, 0, 0, 0
    img[10:30, 30:33] = (0, 0, 255)  # a blue stroke: a glass wall
    Image.fromarray(img).save(tmp_path / "glass.png")
    plan = load_floorplan(tmp_path / "glass.png")
    assert plan.dark is not None and plan.dark.sum() == 20 * 3 and plan.occupied[plan.dark].all()
    lab = load_floorplan("lab.png")  # lab.yaml marks a glass wall with dark_regions
    assert lab.dark is not None and lab.dark.any() and lab.occupied[lab.dark].all()


def test_veiled_points_drop_mixed_pixels_not_walls() -> None:
    from mapping.estimation.mapper import veiled_points

    a = np.radians(np.arange(-10.0, 11.0))
    r = 2.0 / np.cos(a)  # a wall 2 m ahead, seen head-on
    assert not veiled_points(r, a, 10.0).any()
    r2 = r.copy()
    r2[11:] += 3.0  # a depth edge at beam 11 ...
    r2[10] = 3.5  # ... and a mixed pixel between the surfaces
    v = veiled_points(r2, a, 10.0)
    assert v[10] and not v[:9].any() and not v[12:].any()
    assert not veiled_points(r2, a, 0.0).any()


def test_realistic_and_no_compass_options_set_only_the_simulator() -> None:
    import argparse

    from mapping.commands import map_floorplan
    from mapping.commands import simulate as sim_cmd

    p = argparse.ArgumentParser()
    sim_cmd.add_arguments(p)
    args = p.parse_args(["lab.png", "--out", "x.npz", "--scenario", "crowd", "--realistic", "--no-compass"])
    cfg = sim_cmd.build_config(args)
    assert cfg.movers.mode == "crowd" and cfg.movers.count >= 10
    assert cfg.odometry.compass is False and 0.01 <= cfg.odometry.wheel_scale_error <= 0.02
    assert cfg.lidar.angular_jitter_deg > 0 and cfg.lidar.mixed_pixel_prob > 0 and cfg.lidar.dark_dropout > 0
    p = argparse.ArgumentParser()
    map_floorplan.add_arguments(p)
    run_cfg = map_floorplan.build_config(p.parse_args(["lab.png", "--realistic", "--scenario", "doors"]))
    assert run_cfg.simulation.scenery.doors == 3 and run_cfg.simulation.odometry.compass_bias_deg > 0
    assert run_cfg.mapper.noise == MapperConfig().noise  # the filter's assumed noise is its own


def test_generated_plans_are_seeded_and_load(tmp_path) -> None:
    from floorplans.generate import KINDS, generate_plans, write_plans

    a, b = generate_plans(4, 7), generate_plans(4, 7)
    assert [p.name.split("_")[-1] for p in a] == list(KINDS)
    for p, q in zip(a, b, strict=True):
        np.testing.assert_array_equal(p.occupancy, q.occupancy)
        assert p.free.mean() > 0.3 and p.largest_free_region().sum() > 0.5 * p.free.sum()
    assert not np.array_equal(a[0].occupancy, generate_plans(1, 8)[0].occupancy)
    paths = write_plans(tmp_path, 2, 7)
    back = load_floorplan(paths[1])
    np.testing.assert_array_equal(back.occupancy, a[1].occupancy)


def test_evaluate_gates_study_over_plans_and_scenarios(tmp_path) -> None:
    import json

    from mapping.cli import main

    out = tmp_path / "study"
    code = main(
        [
            "evaluate-gates", "lab.png", "--scenario", "doors,stop_and_go", "--seeds", "1", "--distance", "2",
            "--gates", "none,adaptive", "--workers", "1", "--out", str(out), "--json", str(tmp_path / "s.json"),
        ]
    )  # fmt: skip
    assert code == 0
    summary = json.loads((tmp_path / "s.json").read_text())
    assert set(summary) == {"doors", "stop_and_go"}
    for per_gate in summary.values():
        assert set(per_gate) == {"none", "adaptive"}
        for e in per_gate.values():
            for key in ("ghost_cells_mean", "map_f1_mean", "ate_rmse_m_mean", "recall", "false_positive_rate"):
                assert key in e
            assert 0.0 <= e["map_f1_mean"] <= 1.0 and e["runs"] == 1
            assert set(e["gate_per_label"]) == {"static", "moving", "semi_static"}
    for name in ("summary.json", "runs.csv", "table.md", "gates_doors.png", "gates_stop_and_go.png"):
        assert (out / name).is_file()
    assert main(["evaluate-gates", "lab.png", "--scenario", "stampede", "--seeds", "1"]) == 2


def test_a_person_standing_at_the_end_is_part_of_the_final_layout() -> None:
    plan = box_world(boxes=())
    T = 40
    pos = np.zeros((T, 2, 2))
    pos[:, 0] = (1.0, 1.0)  # stands the whole run
    pos[:, 1, 0] = 2.0 + 0.02 * np.arange(T)  # walks until the end, to (2.78, 1.5)
    pos[:, 1, 1] = 1.5
    run = SimpleNamespace(
        mover_positions=pos,
        mover_headings=np.zeros((T, 2)),
        object_present=np.ones((T, 2), dtype=bool),
        object_fixture=np.zeros(2, dtype=bool),
        object_sizes=np.full((2, 2), 0.25),
        object_is_box=np.zeros(2, dtype=bool),
        times=np.arange(T) * DT,
    )
    layout = final_layout(plan, run)
    assert layout.occupied[20, 20]  # the cell of (1.0, 1.0)
    assert not layout.occupied[30, 55]  # the walker's last place stays free
    # a map holding the standing person has no ghost there; holding the walker's place is one
    trinary = plan.occupancy.copy()
    trinary[19:22, 19:22] = OCCUPIED
    trinary[29:32, 54:57] = OCCUPIED
    mask = ghost_mask(trinary, layout)
    assert not mask[19:22, 19:22].any() and mask[29:32, 54:57].all()


def test_forget_tracker_counts_cells_no_beam_crossed_after_the_departure() -> None:
    cells = np.array([[5, 5], [5, 6], [5, 7]])
    tracker = ForgetTracker([LeaveEvent(0, 2, cells)], DT)
    p = np.full((10, 10), 0.9)
    for k in range(6):
        if k >= 3:
            p[5, 5] -= 0.05  # crossed: a miss each scan, still occupied
            p[5, 6] = 0.2  # crossed and cleared
        tracker.step_probability(k, p.copy(), 0.65)
    # [5, 7] kept its value since the departure at step 2: never seen again
    assert tracker.unseen_cells(0.65).tolist() == [[5, 7]]
    assert tracker.summary()["forgotten"] == 0


def test_a_departure_watches_the_cells_its_surface_returns_land_in() -> None:
    # a door 1 m x 0.1 m whose long faces lie on cell boundaries (y = 1.5 and 1.6 m): returns from
    # its faces land in the rows just outside the cells whose centres it covers
    plan = box_world(80, 60, boxes=())
    T = 30
    pos = np.tile([[[2.0, 1.55]]], (T, 1, 1))
    present = np.ones((T, 1), dtype=bool)
    present[20:] = False  # the door opens at step 20
    run = SimpleNamespace(
        mover_positions=pos,
        object_present=present,
        times=np.arange(T) * DT,
        object_sizes=np.array([[1.0, 0.1]]),
        object_is_box=np.array([True]),
        mover_headings=np.zeros((T, 1)),
    )
    (event,) = leave_events(plan, run)
    assert event.step == 20
    covered = footprint_mask(plan, pos[0], run.object_sizes, run.object_is_box, np.zeros(1))
    rows = sorted(set(event.cells[:, 0].tolist()))
    covered_rows = sorted(set(np.argwhere(covered)[:, 0].tolist()))
    # the footprint's rows and one row on either side (where the faces' returns land)
    assert rows == list(range(covered_rows[0] - 1, covered_rows[-1] + 2))
    assert event.cells.shape[0] == (covered.sum(axis=1).max() + 2) * len(rows)


def test_evaluate_gates_reads_the_mapper_section_of_its_config() -> None:
    from mapping.commands.evaluate_gates import mapper_config

    cfg = mapper_config({"mapper": {"occupancy": {"p_miss_far": 0.3}}})
    assert cfg.occupancy.p_miss_far == 0.3 and cfg.occupancy.p_miss == 0.4
    assert mapper_config({}) == MapperConfig()
    with pytest.raises(ConfigError, match="only a mapper"):
        mapper_config({"simulation": {"seed": 1}})
    with pytest.raises(ConfigError):
        mapper_config({"mapper": {"occupancy": {"p_miss_far": 0.45}}})  # above p_miss


def test_a_box_old_place_counts_as_seen_again_only_through_a_clear_line_of_sight() -> None:
    from floorplans.floorplan import FREE, Floorplan
    from sim_lidar.scenarios import _old_place_seen_again

    occ = np.full((100, 100), FREE, dtype=np.int8)
    occ[:, 50] = OCCUPIED  # a wall at x = 2.5 m, the full height
    plan = Floorplan(occupancy=occ, resolution=0.05, origin=(0.0, 0.0, 0.0), name="wall")
    caster = Raycaster(plan)
    cells = np.array([[1.0, 2.0], [1.05, 2.0], [1.0, 2.05]])  # the old place, left of the wall
    same_side = np.array([[1.0, 0.5], [1.5, 0.5]])
    other_side = np.array([[4.0, 2.0], [4.0, 3.0]])
    no_boxes = np.zeros((0, 5))
    assert _old_place_seen_again(caster, cells, np.repeat(same_side, 5, axis=0), no_boxes)
    assert not _old_place_seen_again(caster, cells, np.repeat(other_side, 5, axis=0), no_boxes)
    # the box in its new place right behind the old one hides it from the pose below
    below = np.repeat(np.array([[1.0, 0.2]]), 5, axis=0)
    box = np.array([[1.0, 1.4, 0.4, 0.25, 0.0]])
    assert not _old_place_seen_again(caster, cells, below, box)
    assert _old_place_seen_again(caster, cells, below, no_boxes)


def test_moved_furniture_old_places_are_looked_through_after_the_move(lab) -> None:
    from sim_lidar.scenarios import _old_place_seen_again

    run = simulate(lab, SimulationConfig.from_dict({**scenario_overrides("moved_furniture"), "seed": 1}))
    fix = np.flatnonzero(run.object_fixture)
    pos = np.asarray(run.mover_positions)
    yaw = np.asarray(run.mover_headings)
    final = np.array([[*pos[-1, i], *(0.5 * np.asarray(run.object_sizes)[i]), yaw[-1, i]] for i in fix])
    caster = Raycaster(lab)
    for i in fix:
        k = int(np.flatnonzero(np.linalg.norm(np.diff(pos[:, i], axis=0), axis=1) > 0)[0]) + 1
        mask = footprint_mask(lab, pos[0, i][None], np.asarray(run.object_sizes)[i][None], [True], [yaw[0, i]])
        cells = lab.cell_to_world(np.argwhere(mask)[:, ::-1])
        assert _old_place_seen_again(caster, cells, run.poses[k:, :2], final)
