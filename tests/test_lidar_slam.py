"""Lidar SLAM (submaps, loop closure, pose graph) and the aligned-ATE command."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from mapping.cli import main
from mapping.core.se2 import compose, relative
from mapping.estimation.lidar_slam import LidarSlam, LidarSlamConfig
from mapping.estimation.loop_closure import match_covariance
from mapping.estimation.pose_graph import LoopEdge, PoseGraph
from mapping.estimation.submaps import field_values, refine_pose, smooth_field, surface_field, surface_points
from mapping.outputs.export import write_tum
from mapping.sources.logreader import read_log


def test_refinement_converges_to_the_pose_a_scan_was_placed_with():
    # an L-shaped pair of walls seen from the origin: the field of the points at a known pose,
    # refined from 6 cm and 2 deg off, returns to it (the field is the scan's own)
    a = np.radians(np.arange(-90.0, 90.0, 1.0))
    r = np.minimum(3.0 / np.maximum(np.cos(a), 1e-9), 2.0 / np.maximum(np.abs(np.sin(a)), 1e-9))
    pts, w = surface_points(r, a, np.ones_like(r, dtype=bool), 0.025, 0.1, 0.1)
    truth = np.array([0.3, -0.2, 0.1])
    c, s = math.cos(truth[2]), math.sin(truth[2])
    world = truth[:2] + pts @ np.array([[c, s], [-s, c]])
    field = smooth_field(world, 0.05, 0.04, 1.0, w)
    scan = np.column_stack([r * np.cos(a), r * np.sin(a)])
    got, score, H = refine_pose(field, truth + np.array([0.06, -0.05, math.radians(2.0)]), scan)
    assert np.hypot(*(got[:2] - truth[:2])) < 0.01 and abs(got[2] - truth[2]) < math.radians(0.3)
    assert score > 0.8 and np.all(np.linalg.eigvalsh(H) > 0)


def test_surface_field_refinement_returns_to_the_pose_within_a_millimetre():
    # the same L of walls: on the refinement field the converged pose is the one the points were
    # placed with, to well under the search field's bias (its ridge sits off the walls by millimetres)
    a = np.radians(np.arange(-90.0, 90.0, 1.0))
    r = np.minimum(3.0 / np.maximum(np.cos(a), 1e-9), 2.0 / np.maximum(np.abs(np.sin(a)), 1e-9))
    pts, w = surface_points(r, a, np.ones_like(r, dtype=bool), 0.025, 0.1, 0.1)
    truth = np.array([0.31, -0.217, 0.1])
    c, s = math.cos(truth[2]), math.sin(truth[2])
    world = truth[:2] + pts @ np.array([[c, s], [-s, c]])
    field = surface_field(world, 0.05, 0.04, 1.0, 200.0, w)
    scan = np.column_stack([r * np.cos(a), r * np.sin(a)])
    got, _, H = refine_pose(field, truth + np.array([0.03, -0.02, math.radians(1.0)]), scan)
    assert np.hypot(*(got[:2] - truth[:2])) < 1e-3 and abs(got[2] - truth[2]) < math.radians(0.02)
    assert np.all(np.linalg.eigvalsh(H) > 0)


def _ridge_offset(make, y0: float) -> float:
    """Where across a straight wall at ``y = y0`` the field of ``make`` peaks, minus ``y0`` (m)."""
    x = np.arange(-2.0, 2.0001, 0.025)
    field = make(np.column_stack([x, np.full_like(x, y0)]))
    ys = np.arange(y0 - 0.02, y0 + 0.02, 5e-5)
    v = field_values(field, np.column_stack([np.full_like(ys, 0.013), ys]))[:, 0]
    return float(ys[np.argmax(v)] - y0)


def test_surface_field_ridge_lies_on_a_wall_wherever_it_crosses_the_cells():
    # walls every 2.5 mm across one 5 cm cell: the refinement field peaks on the wall (to the 0.05 mm
    # sampling); the search field, saturated per cell and interpolated from cell centres, by millimetres off
    offsets = np.arange(1.0, 1.05, 0.0025)
    surface = [_ridge_offset(lambda p: surface_field(p, 0.05, 0.04, 1.16, 200.0), y0) for y0 in offsets]
    search = [_ridge_offset(lambda p: smooth_field(p, 0.05, 0.04, 1.16), y0) for y0 in offsets]
    assert np.max(np.abs(surface)) <= 1e-4
    assert np.max(np.abs(search)) > 2e-3


@pytest.mark.parametrize("kind", ["search", "surface"])
def test_field_gradient_is_the_derivative_of_its_value(rng, kind):
    pts = rng.uniform(-2, 2, size=(200, 2))
    field = smooth_field(pts, 0.05, 0.05, 0.5) if kind == "search" else surface_field(pts, 0.05, 0.05, 0.5, 5.0)
    q = rng.uniform(-1.5, 1.5, size=(50, 2))
    v = field_values(field, q)
    h = 1e-6
    gx = (field_values(field, q + np.array([h, 0]))[:, 0] - field_values(field, q - np.array([h, 0]))[:, 0]) / (2 * h)
    gy = (field_values(field, q + np.array([0, h]))[:, 0] - field_values(field, q - np.array([0, h]))[:, 0]) / (2 * h)
    np.testing.assert_allclose(v[:, 1], gx, atol=1e-5)
    np.testing.assert_allclose(v[:, 2], gy, atol=1e-5)


@pytest.mark.parametrize("kind", ["search", "surface"])
def test_field_hessian_is_the_derivative_of_its_gradient(rng, kind):
    # the second derivatives that make the refinement's Newton step, against central differences
    pts = rng.uniform(-2, 2, size=(200, 2))
    field = smooth_field(pts, 0.05, 0.05, 0.5) if kind == "search" else surface_field(pts, 0.05, 0.05, 0.5, 5.0)
    q = rng.uniform(-1.5, 1.5, size=(50, 2))
    v = field_values(field, q, second=True)
    h = 1e-6
    dx = (field_values(field, q + np.array([h, 0]))[:, 1:3] - field_values(field, q - np.array([h, 0]))[:, 1:3]) / (
        2 * h
    )
    dy = (field_values(field, q + np.array([0, h]))[:, 1:3] - field_values(field, q - np.array([0, h]))[:, 1:3]) / (
        2 * h
    )
    scale = np.abs(v[:, 3:]).max()
    assert scale > 1.0  # the queries see curvature
    np.testing.assert_allclose(v[:, 3], dx[:, 0], atol=1e-6 * scale)
    np.testing.assert_allclose(v[:, 4], dx[:, 1], atol=1e-6 * scale)
    np.testing.assert_allclose(v[:, 4], dy[:, 0], atol=1e-6 * scale)
    np.testing.assert_allclose(v[:, 5], dy[:, 1], atol=1e-6 * scale)


def test_surface_refinement_stops_at_the_minimum_not_short_of_it():
    # a scan with range noise on its own field under a prior: the default tolerance ends where a
    # much tighter one does (to 1e-8 m), within a few iterations, and the cost's gradient there is zero
    rng = np.random.default_rng(3)
    a = np.radians(np.arange(-90.0, 90.0, 1.0))
    r = np.minimum(3.0 / np.maximum(np.cos(a), 1e-9), 2.0 / np.maximum(np.abs(np.sin(a)), 1e-9))
    pts, w = surface_points(r, a, np.ones_like(r, dtype=bool), 0.025, 0.1, 0.1)
    field = surface_field(pts, 0.05, 0.04, 1.0, 200.0, w)
    rn = r + rng.normal(0.0, 0.01, r.shape)
    scan = np.column_stack([rn * np.cos(a), rn * np.sin(a)])
    start = np.array([0.04, -0.03, math.radians(1.5)])
    prior = np.array([0.1, 0.0, 0.0])
    got, _, _ = refine_pose(field, start, scan, prior, 0.02, 0.02, max_iterations=15)
    tight, _, _ = refine_pose(field, start, scan, prior, 0.02, 0.02, max_iterations=10000, tolerance=1e-13)
    assert np.abs(got - tight).max() < 1e-8

    def cost(x):
        wx = x[0] + math.cos(x[2]) * scan[:, 0] - math.sin(x[2]) * scan[:, 1]
        wy = x[1] + math.sin(x[2]) * scan[:, 0] + math.cos(x[2]) * scan[:, 1]
        m = field_values(field, np.column_stack([wx, wy]))[:, 0]
        return np.mean((1.0 - m) ** 2) + 0.02**2 * (np.sum((x[:2] - prior[:2]) ** 2) + (x[2] - prior[2]) ** 2)

    h = 1e-6
    grad = [(cost(tight + h * e) - cost(tight - h * e)) / (2 * h) for e in np.eye(3)]
    assert np.abs(grad).max() < 1e-6


def test_pose_graph_loop_edge_pulls_a_drifted_chain_back_and_the_kernel_resists_an_outlier():
    # a square of four 2 m sides driven with 2 deg too much turn per corner; the loop edge
    # says the last pose is the first one: after optimisation the end lies near the start
    g = PoseGraph()
    step = np.array([2.0, 0.0, math.radians(92.0)])
    pose = np.zeros(3)
    g.add_node(pose)
    cov = np.diag([0.02**2, 0.02**2, math.radians(2.0) ** 2])
    for k in range(1, 5):
        pose = compose(pose, step)
        g.add_node(pose)
        g.add_odometry(k - 1, k, step, cov)
    before = np.hypot(*g.poses[4][:2])
    g.add_loop(LoopEdge(0, 4, np.zeros(3), np.diag([0.05**2, 0.05**2, math.radians(1.0) ** 2]), 0.9))
    after = g.optimize()
    assert before > 0.15 and np.hypot(*after[4, :2]) < 0.05
    # a wrong closure 3 m off, under the Cauchy kernel, moves the end by far less than 3 m
    g.add_loop(LoopEdge(0, 4, np.array([3.0, 0.0, 0.0]), np.diag([0.05**2, 0.05**2, 0.02**2]), 0.9))
    moved = g.optimize()
    assert np.hypot(*moved[4, :2]) < 0.5


def test_submap_graph_keeps_consistent_poses_and_a_closure_to_a_submap_moves_the_scans_after_it():
    # eight scans along a bend whose front end over-turns by 1 deg a step; submaps of four scans
    # started every two (as the front end makes them), each with an edge to every scan inserted in it
    step = np.array([1.0, 0.0, math.radians(12.0)])
    drift = np.array([1.0, 0.0, math.radians(13.0)])
    truth, local = [np.zeros(3)], [np.zeros(3)]
    for _ in range(7):
        truth.append(compose(truth[-1], step))
        local.append(compose(local[-1], drift))
    g = PoseGraph()
    cov = np.diag([0.05**2, 0.05**2, math.radians(2.0) ** 2])
    members: dict[int, list[int]] = {}
    for k, p in enumerate(local):
        g.add_node(p)
        if k % 2 == 0:
            members[g.add_submap(p)] = []
        for m in [m for m in members if len(members[m]) < 4]:
            members[m].append(k)
            g.add_submap_edge(m, k, relative(local[m * 2], p), cov)
    assert len(g.submap_edges) == 1 + 2 * 7 - 1  # scan 0 in submap 0 only; the last submap holds scan 6 and 7
    assert not g.odometry
    same = g.optimize()  # the edges agree with each other: the optimum is the front end's trajectory
    assert np.abs(same - np.array(local)).max() < 1e-6
    assert np.abs(np.array(g.submap_poses) - np.array(local)[::2]).max() < 1e-6
    # a closure of scan 7 on submap 0 at its true pose in the submap's frame (the anchor is scan 0)
    loop_cov = np.diag([0.05**2, 0.05**2, math.radians(1.0) ** 2])
    z = relative(truth[0], truth[7])
    edge = LoopEdge(0, 7, z.copy(), loop_cov, 0.9, submap=0, in_submap=z.copy())
    g.add_loop(edge)
    before = np.hypot(*(relative(g.poses[0], g.poses[7])[:2] - z[:2]))
    after = g.optimize()
    miss = np.hypot(*(relative(g.submap_poses[0], after[7])[:2] - z[:2]))
    assert before > 0.3 and miss < 0.03
    assert g.loop_residuals()[0] < 1.0


def _intel_slice(shared_lidar, n=110):
    scans = read_log(shared_lidar / "intel.gfs.log").scans
    return scans.ranges[:n], scans.angles, scans.poses[:n]


def _slam(ranges, angles, start):
    slam = LidarSlam(LidarSlamConfig(), start)
    for k in range(ranges.shape[0]):
        slam.step(ranges[k], angles)
    return slam.finish()


def test_motion_filter_inserts_a_standing_robot_once(shared_lidar):
    # 20 Intel scans, then the 20th held for 40 more (fresh 1 cm noise): the held scans are matched and get
    # their poses and front-end edges, but enter no submap and start no loop search or submap
    ranges, angles, _ = _intel_slice(shared_lidar, n=20)
    rng = np.random.default_rng(0)
    held = ranges[-1] + rng.normal(0.0, 0.01, (40, ranges.shape[1]))
    log = np.vstack([ranges, held])
    slam = LidarSlam(LidarSlamConfig(), np.zeros(3))
    for k in range(log.shape[0]):
        slam.step(log[k], angles)
    assert len(slam.local) == 60 and len(slam.graph.poses) == 60 and len(slam.graph.odometry) == 59
    # the held scans hang off scan 19, the last that entered the submaps: no chain through the stop
    assert [(i, j) for i, j, _, _ in slam.graph.odometry[19:]] == [(19, j) for j in range(20, 60)]
    inserted = sorted({k for sm in slam.submaps for k in sm.scans})
    assert inserted[-1] <= 19 and len(slam.submaps) == 2  # started at scans 0 and 15; none while standing
    stand = np.array(slam.local[20:])
    assert np.abs(stand[:, :2] - slam.local[19][:2]).max() < 0.05  # standing still, to within the noise
    every = LidarSlam(LidarSlamConfig(insert_min_step_m=0.0, insert_min_turn_deg=0.0), np.zeros(3))
    for k in range(log.shape[0]):
        every.step(log[k], angles)
    assert len(every.submaps) == 4 and max(k for sm in every.submaps for k in sm.scans) == 59


def test_loop_searches_count_inserted_scans_so_a_stop_moves_none(shared_lidar, monkeypatch):
    # 130 Intel scans, and the same with scan 50 held for 41 more (fresh 1 cm noise): the loop searches, the
    # submaps they search and the closures they find are the same scans' (by their place in the log), because
    # the schedule (every 2nd), the separation (60) and the confirmation horizon count inserted scans only
    import mapping.estimation.lidar_slam as lidar_slam

    ranges, angles, ref = _intel_slice(shared_lidar, n=130)
    rng = np.random.default_rng(1)
    held = ranges[50] + rng.normal(0.0, 0.01, (41, ranges.shape[1]))
    runs = {}
    real = lidar_slam.match_against_submap
    for name, log, orig in (
        ("plain", ranges, np.arange(130)),
        ("stop", np.vstack([ranges[:51], held, ranges[51:]]), np.r_[np.arange(51), [-1] * 41, np.arange(51, 130)]),
    ):
        searched: list[tuple[int, int]] = []
        current = [0]

        def spy(sm, *args, _orig=orig, _searched=searched, _current=current, **kwargs):
            _searched.append((int(_orig[_current[0]]), sm.index))
            return real(sm, *args, **kwargs)

        monkeypatch.setattr(lidar_slam, "match_against_submap", spy)
        slam = LidarSlam(LidarSlamConfig(), ref[0])
        for k in range(log.shape[0]):
            current[0] = k
            slam.step(log[k], angles)
        res = slam.finish()
        runs[name] = (searched, sorted((int(orig[e.i]), int(orig[e.j])) for e in res.loops))
    assert len(runs["plain"][0]) > 20 and len(runs["plain"][1]) > 0  # the slice closes loops
    assert all(k >= 0 for k, _ in runs["stop"][0])  # no held scan searched
    assert runs["stop"] == runs["plain"]


@pytest.mark.parametrize("edges", ["inserted", "matched"])
def test_submap_nodes_join_each_scan_to_its_submaps_and_agree_with_the_front_end(shared_lidar, edges):
    # 50 Intel scans, loop closure off: the graph with submap nodes holds the front end's poses, each scan
    # joined to every submap it entered (inserted: two once the second submap starts at scan 15) or to the one
    # it was matched on (matched, with consecutive submaps linked), and no edge between consecutive scans
    ranges, angles, ref = _intel_slice(shared_lidar, n=50)
    # every scan inserted (no motion filter): the edge counts below follow from the scan numbers
    cfg = LidarSlamConfig(
        submap_nodes=True, submap_edges=edges, loop_closure=False, insert_min_step_m=0.0, insert_min_turn_deg=0.0
    )
    slam = LidarSlam(cfg, ref[0])
    for k in range(ranges.shape[0]):
        slam.step(ranges[k], angles)
    g = slam.graph
    assert not g.odometry and len(g.submap_poses) == len(slam.submaps) == 4  # started at scans 0, 15, 30, 45
    per_scan = np.bincount([k for _, k, _, _ in g.submap_edges], minlength=50)
    if edges == "inserted":
        assert per_scan[:15].tolist() == [1] * 15 and per_scan[15:].tolist() == [2] * 35
        assert not g.submap_links
    else:
        assert per_scan.tolist() == [1] * 50
        assert [(m, n) for m, n, _, _ in g.submap_links] == [(0, 1), (1, 2), (2, 3)]
        # a link's std grows with the 15 steps it spans: above one step's
        assert all(np.sqrt(cov[2, 2]) > math.radians(cfg.odom_sigma_theta_deg) * 3 for _, _, _, cov in g.submap_links)
    # the edges agree with each other: from guesses 5 cm and 0.5 deg off, the optimum is the front end's trajectory
    rng = np.random.default_rng(3)
    g.poses = g.poses[:1] + [p + rng.normal(0.0, [0.05, 0.05, 0.01]) for p in g.poses[1:]]  # the first holds the frame
    g.submap_poses = [p + rng.normal(0.0, [0.05, 0.05, 0.01]) for p in g.submap_poses]
    poses = g.optimize()
    assert np.abs(poses - np.array(slam.local)).max() < 1e-6


@pytest.mark.simd
def test_intel_slice_is_stable_under_last_bit_changes_of_the_ranges(shared_lidar):
    # chaos check (issue 12): 1e-9 m on every range, or ranges stored as float32 as ROS does,
    # must move the trajectory by less than 1 cm
    ranges, angles, ref = _intel_slice(shared_lidar)
    base = _slam(ranges, angles, ref[0])
    nudged = _slam(ranges + 1e-9, angles, ref[0])
    single = _slam(ranges.astype(np.float32).astype(np.float64), angles, ref[0])
    for other in (nudged, single):
        assert np.max(np.hypot(*(base.poses[:, :2] - other.poses[:, :2]).T)) < 0.01
    # and the run is a good one: every accepted closure agrees with GMapping's poses within 0.5 m
    assert len(base.loops) > 0
    for e in base.loops:
        expect = relative(ref[e.i], ref[e.j])
        assert np.hypot(*(e.relative[:2] - expect[:2])) < 0.5


def _umeyama_svd(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # the textbook SVD form (Umeyama 1991, eqs. 38-41, without scale), independent of align_se2
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    U, _, Vt = np.linalg.svd((b - mb).T @ (a - ma) / len(a))
    S = np.diag([1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ S @ Vt
    return R, mb - R @ ma


def test_ate_command_agrees_with_an_independent_umeyama(tmp_path, rng, capsys):
    t = np.arange(50.0)
    ref = np.column_stack(
        [np.cumsum(rng.normal(0.3, 0.1, 50)), np.cumsum(rng.normal(0, 0.1, 50)), rng.normal(0, 1, 50)]
    )
    c, s = math.cos(0.7), math.sin(0.7)
    est = ref.copy()
    est[:, :2] = ref[:, :2] @ np.array([[c, s], [-s, c]]) + [4.0, -2.0] + rng.normal(0, 0.05, (50, 2))
    est[:, 2] += 0.7
    write_tum(tmp_path / "est.tum", t, est)
    write_tum(tmp_path / "ref.tum", t, ref)
    assert main(["ate", str(tmp_path / "est.tum"), str(tmp_path / "ref.tum"), "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    R, tr = _umeyama_svd(est[:, :2], ref[:, :2])
    d = np.hypot(*((est[:, :2] @ R.T + tr) - ref[:, :2]).T)
    assert got["count"] == 50
    assert got["rmse_m"] == pytest.approx(float(np.sqrt(np.mean(d * d))), abs=1e-9)
    assert got["max_m"] == pytest.approx(float(d.max()), abs=1e-9)


def test_ate_command_with_no_common_times_is_one_line_and_exit_2(tmp_path, capsys):
    write_tum(tmp_path / "a.tum", np.arange(5.0), np.zeros((5, 3)))
    write_tum(tmp_path / "b.tum", np.arange(5.0) + 100.0, np.zeros((6, 3))[:5])
    assert main(["ate", str(tmp_path / "a.tum"), str(tmp_path / "b.tum")]) == 2
    err = capsys.readouterr().err
    assert "pair by time" in err and "Traceback" not in err


def _walls(place):
    # a scan from the origin (returns within 8 m) and the world's surfaces: walls at y = +-1 from
    # x = -20 to 20 m (a corridor longer than the scan sees), or a closed 6 x 4 m room
    a = np.radians(np.arange(-179.0, 180.0, 1.0))
    if place == "corridor":
        r = 1.0 / np.maximum(np.abs(np.sin(a)), 1e-9)
        a, r = a[r <= 8.0], r[r <= 8.0]
        x = np.arange(-20.0, 20.0, 0.025)
        surfaces = np.vstack([np.column_stack([x, np.ones_like(x)]), np.column_stack([x, -np.ones_like(x)])])
    else:
        r = np.minimum(3.0 / np.maximum(np.abs(np.cos(a)), 1e-9), 2.0 / np.maximum(np.abs(np.sin(a)), 1e-9))
        pts, _ = surface_points(r, a, np.ones_like(r, dtype=bool), 0.025, 0.1, 0.1)
        surfaces = pts
    return r, a, surfaces


@pytest.mark.parametrize("place", ["corridor", "room"])
def test_loop_covariance_is_long_along_a_corridor_and_round_in_a_room(place):
    # the match's covariance (mse / n_eff * H^-1): in a corridor the direction along the walls is
    # barely constrained, so its std is many times the across std, with the long axis along the hall
    # (the walls lie along the matched pose's own x axis); in a closed room both are alike
    r, a, surfaces = _walls(place)
    truth = np.array([0.4, -0.1, 0.3])
    c, s = math.cos(truth[2]), math.sin(truth[2])
    world = truth[:2] + surfaces @ np.array([[c, s], [-s, c]])
    field = smooth_field(world, 0.05, 0.04, 1.0)
    scan = np.column_stack([r * np.cos(a), r * np.sin(a)])
    pose, _, H = refine_pose(field, truth + np.array([0.02, -0.01, 0.005]), scan)
    cov = match_covariance(field, pose, scan, None, H, 3.0, np.zeros((3, 3)))
    lam, V = np.linalg.eigh(cov[:2, :2])
    ratio = math.sqrt(lam[1] / lam[0])
    if place == "corridor":
        assert ratio > 5.0
        along = math.atan2(V[1, 1], V[0, 1])  # the long axis, as a line direction
        off = abs(math.atan2(math.sin(2 * along), math.cos(2 * along))) / 2
        assert math.degrees(off) < 5.0
    else:
        assert ratio < 3.0
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_a_closure_is_not_expressed_from_a_scan_the_front_end_placed_badly():
    # five scans of a turn on the spot, all as near the matched pose; the one that fitted the map
    # far worse than the submap's median (a turn taken the wrong way) is not the anchor, and with
    # equal fits the nearest scan is
    slam = LidarSlam(LidarSlamConfig(loop_closure=False), np.zeros(3))
    slam.local = [np.array([0.0, 0.0, 0.5 * q]) for q in range(5)] + [np.array([3.0, 0.0, 0.0])]
    slam.scores = [0.35, 0.33, 0.36, 0.34, 0.10, 0.4]
    sm = SimpleNamespace(scans=[0, 1, 2, 3, 4], anchor_pose=slam.local[0], index=0)
    matched = np.array([0.0, 1.0, 0.2])
    rel = relative(slam.local[0], matched)
    edge = LoopEdge(0, 5, rel.copy(), np.eye(3), 0.8, 0)
    slam.local[4] = np.array([0.0, 0.01, 2.0])  # the badly placed scan is also (by a centimetre) the nearest
    got = slam._nearest_anchor(edge, sm)
    assert got.i != 4
    assert np.allclose(compose(slam.local[got.i], got.relative), matched)
    slam.scores = [0.35] * 6
    got = slam._nearest_anchor(LoopEdge(0, 5, rel.copy(), np.eye(3), 0.8, 0), sm)
    assert got.i == 4


def test_one_scan_matched_on_two_overlapping_submaps_does_not_confirm_itself():
    # submaps offset by half share their scans, so one scan's matches on both carry the same error
    # (Intel: scan 590 against submaps 4 and 5, both 1.25 m off): only another scan's closure that
    # agrees puts them into the graph
    slam = LidarSlam(LidarSlamConfig(loop_closure=False), np.zeros(3))
    slam.local = [np.array([0.1 * k, 0.0, 0.0]) for k in range(130)]
    slam._rank = list(range(130))  # every scan inserted
    truth = np.array([0.5, 2.0, 0.1])  # the matched scans' true pose, in the frame of scan 0

    def closure(i: int, j: int, submap: int) -> LoopEdge:
        # scan j's pose in anchor i's frame: scan j placed by the front end's motion from scan 120
        pose_j = compose(truth, relative(slam.local[120], slam.local[j]))
        return LoopEdge(i, j, relative(slam.local[i], pose_j), np.eye(3), 0.8, submap)

    assert not slam._confirm(closure(0, 120, 0))
    assert not slam._confirm(closure(15, 120, 1))  # the same scan on the overlapping submap: agrees, but no
    assert slam.graph.loops == []
    assert slam._confirm(closure(15, 122, 1))  # another scan agrees: all three go in
    assert sorted((e.i, e.j) for e in slam.graph.loops) == [(0, 120), (15, 120), (15, 122)]


def _submap_scans(rng, count=6):
    # scans of a room (points along its walls, front end's frame) with weights, as Submap.insert takes them
    out = []
    for _ in range(count):
        t = rng.uniform(0.0, 4.0, 300)
        side = rng.integers(0, 4, 300)
        xy = np.where(
            (side % 2 == 0)[:, None],
            np.column_stack([t - 2.0, np.where(side == 0, -1.5, 1.5)]),
            np.column_stack([np.where(side == 1, -2.0, 2.0), 0.75 * t - 1.5]),
        )
        out.append((xy + rng.normal(0.0, 0.01, xy.shape), rng.uniform(0.2, 1.0, 300)))
    return out


def test_fields_built_into_pooled_arrays_equal_fresh_ones(rng):
    # a pool array of another shape, full of garbage, must give the same fields to every bit as new arrays
    from mapping.estimation.submaps import BufferPool

    pts = rng.uniform(-3.0, 3.0, (500, 2))
    w = rng.uniform(0.1, 1.0, 500)
    pool = BufferPool()
    for key, dtype in (("n", np.float64), ("M", np.float64), ("K", np.float64), ("G", np.float64)):
        pool.give(key, np.full(200_000, np.nan, dtype=dtype))
    fresh = smooth_field(pts, 0.05, 0.04, 1.16, w)
    pooled = smooth_field(pts, 0.05, 0.04, 1.16, w, pool)
    assert np.array_equal(fresh.M, pooled.M) and fresh.origin == pooled.origin
    fresh_s = surface_field(pts, 0.05, 0.04, 1.16, 30.0, w)
    pooled_s = surface_field(pts, 0.05, 0.04, 1.16, 30.0, w, pool)
    assert np.array_equal(fresh_s.K, pooled_s.K)
    reached = fresh_s.K > 0.0  # G is only defined (and read) where a point reached the cell
    assert np.array_equal(fresh_s.G[reached], pooled_s.G[reached])
    xy = rng.uniform(-3.0, 3.0, (200, 2))
    assert np.array_equal(field_values(fresh_s, xy, second=True), field_values(pooled_s, xy, second=True))


def test_pool_keeps_a_bounded_number_of_free_arrays():
    from mapping.estimation.submaps import BufferPool

    pool = BufferPool(per_key=2)
    for size in range(1000, 11000, 1000):
        pool.give("M", np.empty(size))
    assert pool.nbytes() == 8 * (10000 + 9000)  # the two largest
    a = pool.take("M", (50, 100), np.float64)  # 5000: the smallest that holds it
    assert a.shape == (50, 100) and pool.nbytes() == 8 * 10000


def test_finished_submap_rebuilds_the_same_search_field_and_pyramid(rng):
    # a finished submap keeps only its points: the field and pyramid a loop search builds again after
    # drop_fields are those of the last insertion, to every bit
    from mapping.estimation.submaps import BufferPool, Submap

    pool = BufferPool()
    sm = Submap(0, 0, np.zeros(3), 0.05, 0.04, 200.0, pool)
    for k, (xy, w) in enumerate(_submap_scans(rng)):
        sm.insert(k, xy, w)
    M = sm.field().M.copy()
    P = sm.pyramid(5).levels.copy()
    live_origin = sm.field().origin
    sm.surface_field()
    sm.finish()
    assert sm._field is None and sm._surface is None and sm._pyramid is None
    # the active submap's grid had room around the points' grid (zeros, tests/test_submaps_incremental.py)
    H, W = sm.field().M.shape
    di = round(sm.field().origin[0] / 0.05) - round(live_origin[0] / 0.05)
    dj = round(sm.field().origin[1] / 0.05) - round(live_origin[1] / 0.05)
    M, P = M[dj : dj + H, di : di + W], P[:, dj : dj + H + 32, di : di + W + 32]
    assert np.array_equal(sm.pyramid(5).levels, P) and np.array_equal(sm.field().M, M)
    sm.drop_fields()
    assert np.array_equal(sm.field().M, M) and np.array_equal(sm.pyramid(5).levels, P)
    assert sm.points().shape == (6 * 300, 2)


# an irregular room (m): an L with a pillar and a notch, so that no turn but the true one fits a scan of it
_ROOM_WALLS = [
    ((0.0, 0.0), (9.0, 0.0)),
    ((9.0, 0.0), (9.0, 5.0)),
    ((9.0, 5.0), (5.0, 5.0)),
    ((5.0, 5.0), (5.0, 8.0)),
    ((5.0, 8.0), (0.0, 8.0)),
    ((0.0, 8.0), (0.0, 0.0)),
    ((6.5, 1.5), (7.3, 1.5)),
    ((7.3, 1.5), (7.3, 2.1)),
    ((7.3, 2.1), (6.5, 2.1)),
    ((6.5, 2.1), (6.5, 1.5)),
    ((1.5, 6.0), (2.7, 6.0)),
    ((2.7, 6.0), (2.7, 6.4)),
]


def _ray_cast(pose, angles, walls=_ROOM_WALLS):
    """The range of each beam of a lidar at ``pose`` to the nearest of ``walls`` (segments; inf: no wall)."""
    th = pose[2] + angles
    dx, dy = np.cos(th), np.sin(th)
    out = np.full(angles.shape, np.inf)
    for (ax, ay), (bx, by) in walls:
        ex, ey = bx - ax, by - ay
        den = dx * ey - dy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((ax - pose[0]) * ey - (ay - pose[1]) * ex) / den
            u = ((ax - pose[0]) * dy - (ay - pose[1]) * dx) / den
        hit = (np.abs(den) > 1e-12) & (t > 0.0) & (u >= 0.0) & (u <= 1.0)
        out = np.where(hit & (t < out), t, out)
    return out


def _run_front_end(poses, config, walls=_ROOM_WALLS):
    angles = np.radians(np.arange(-180.0, 180.0, 0.5))
    slam = LidarSlam(config, poses[0])
    for p in poses:
        slam.step(_ray_cast(p, angles, walls), angles)
    return np.array(slam.local), slam


@pytest.mark.parametrize("turn_deg", [120.0, -135.0])
def test_front_end_matches_a_turn_on_the_spot_beyond_its_window(turn_deg):
    # five scans 0.3 m apart, then a turn on the spot of more than the first search's +-90 deg (a robot
    # that logs less often than the shared logs' ones, whose largest turn between scans is 81 deg): the
    # second search over the whole turn matches it, to half a degree; without it the front end is lost
    poses = [np.array([2.0 + 0.3 * k, 3.0, 0.0]) for k in range(5)]
    poses.append(np.array([3.2, 3.0, math.radians(turn_deg)]))
    got, slam = _run_front_end(poses, LidarSlamConfig(loop_closure=False))
    step = relative(got[4], got[5])
    assert abs(math.degrees(step[2]) - turn_deg) < 0.5 and math.hypot(step[0], step[1]) < 0.05
    assert slam.wide_taken == 1
    off, _ = _run_front_end(poses, LidarSlamConfig(loop_closure=False, wide_trigger_ratio=0.0))
    assert abs(math.degrees(relative(off[4], off[5])[2]) - turn_deg) > 20.0
