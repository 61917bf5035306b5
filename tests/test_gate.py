"""Tests of mapping.estimation.gate: the paper's Euclidean test and the dense-scan gates."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapping.core.errors import ConfigError
from mapping.estimation import gate
from mapping.estimation.gate import (
    default_epsilon,
    euclidean_landmark_test,
    law_of_cosines_distance,
)

pytestmark = pytest.mark.simd  # re-run with numpy's AVX-512 paths off (scripts/run_tests.sh)

finite = dict(allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(
    robot=st.tuples(st.floats(-20, 20, **finite), st.floats(-20, 20, **finite)),
    heading=st.floats(-np.pi, np.pi, **finite),
    step=st.floats(0.0, 2.0, **finite),
    landmark=st.tuples(st.floats(-20, 20, **finite), st.floats(-20, 20, **finite)),
)
def test_law_of_cosines_equals_direct_geometry(robot, heading, step, landmark):
    r0 = np.array(robot)
    r1 = r0 + step * np.array([np.cos(heading), np.sin(heading)])
    lm = np.array(landmark)
    d_k = np.hypot(*(lm - r0))
    bearing = np.arctan2(lm[1] - r0[1], lm[0] - r0[0])
    alpha = bearing - heading
    d_hat = law_of_cosines_distance(d_k, step, alpha)
    assert d_hat == pytest.approx(np.hypot(*(lm - r1)), abs=1e-9)


def test_euclidean_test_keeps_static_and_flags_mover():
    # Robot at origin moves 1 m along x; landmark at (3, 4): d_k = 5, d_hat = sqrt(4 + 16).
    d_k = np.array([5.0, 5.0, np.nan])
    alpha = np.array([np.arctan2(4, 3)] * 3)
    d_next = np.array([np.sqrt(20.0) + 0.05, np.sqrt(20.0) + 0.2, 3.0])
    keep = euclidean_landmark_test(d_k, d_next, 1.0, alpha, epsilon=0.1)
    assert keep.tolist() == [True, False, False]


def test_default_epsilon_authors_value():
    assert default_epsilon(0.01, 0.02) == pytest.approx(0.08621, abs=1e-4)
    with pytest.raises(ConfigError):
        default_epsilon(-0.01, 0.02)


def test_label_constants():
    assert (gate.STATIC, gate.MOVING, gate.UNCONFIRMED, gate.NO_RETURN) == (0, 1, 2, 3)
    assert gate.GATES == ("none", "euclidean", "adaptive")


# ---------------------------------------------------------------------------------- dense scans
ANGLES = -np.pi + 2 * np.pi * np.arange(360) / 360


def _room():
    from tests.conftest import box_world

    return box_world(width=120, height=100, boxes=((30, 30, 45, 40), (80, 60, 95, 80)))


def _scan(caster, pose, rng, mover=None, sigma=0.01, radius=0.25):
    from sim_lidar.raycast import MoverShapes

    movers = None
    if mover is not None:
        movers = MoverShapes(discs=np.array([[mover[0], mover[1], radius]]), disc_ids=np.array([0]))
    r, lab = caster.cast(pose[:2], ANGLES + pose[2], 12.0, movers)
    return r + rng.normal(0.0, sigma, r.shape), lab


def _motion(a, b):
    c, s = np.cos(a[2]), np.sin(a[2])
    d = np.asarray(b) - np.asarray(a)
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])


def test_static_world_flags_at_most_the_expected_rate(rng):
    from sim_lidar.raycast import Raycaster

    caster = Raycaster(_room())
    sigma, eps = 0.01, default_epsilon(0.005, 0.01)  # 0.043 m, 3 sigma of the 2-scan difference
    flagged = total = 0
    pose = np.array([0.6, 0.7, 0.2])
    r_prev, _ = _scan(caster, pose, rng, sigma=sigma)
    labels_prev = np.zeros(360, dtype=np.int8)
    for _ in range(30):
        nxt = pose + np.array([0.05, 0.01, 0.02])
        r, _ = _scan(caster, nxt, rng, sigma=sigma)
        u = _motion(pose, nxt) + rng.normal(0, [0.002, 0.002, 0.001])  # the robot's own estimate
        pred = gate.predict_scan(r_prev, labels_prev, u, ANGLES, r)
        labels = gate.euclidean_labels(r, pred, eps)
        flagged += np.count_nonzero(labels == gate.MOVING)
        total += np.count_nonzero(np.isfinite(r))
        pose, r_prev, labels_prev = nxt, r, labels
    # Gaussian tail of |N(0, 2 sigma^2)| > 0.043 m is 0.2 %; edges and odometry error add a little
    assert flagged / total < 0.01


def test_law_of_cosines_is_what_the_dense_prediction_uses(rng):
    """A lone point (splatted, no neighbours) is predicted at exactly law_of_cosines_distance."""
    r_prev = np.full(360, np.nan)
    r_prev[100] = 4.0
    u = np.array([0.3, 0.1, 0.05])
    # the current beam on which the point lands
    phi = ANGLES[100]
    q = np.array([4.0 * np.cos(phi) - u[0], 4.0 * np.sin(phi) - u[1]])
    bearing = np.arctan2(q[1], q[0]) - u[2]
    j = int(np.argmin(np.abs(np.angle(np.exp(1j * (ANGLES - bearing))))))
    r_now = np.full(360, np.nan)
    r_now[j] = 3.9
    pred = gate.predict_scan(r_prev, np.zeros(360), u, ANGLES, r_now)
    d_s = np.hypot(u[0], u[1])
    alpha = phi - np.arctan2(u[1], u[0])
    assert pred.d_hat[j] == pytest.approx(law_of_cosines_distance(4.0, d_s, alpha), abs=1e-12)
    assert np.count_nonzero(np.isfinite(pred.d_hat)) == 1


def test_mover_walking_straight_at_robot_is_flagged(rng):
    from sim_lidar.raycast import Raycaster

    caster = Raycaster(_room())
    pose = np.array([1.0, 2.5, 0.0])
    mover = np.array([4.5, 2.5])
    r_prev, _ = _scan(caster, pose, rng, mover)
    labels_prev = np.zeros(360, dtype=np.int8)
    hits = total = 0
    for _ in range(10):
        nxt = pose + np.array([0.05, 0.0, 0.0])
        mover = mover - np.array([0.1, 0.0])  # 1 m/s towards the robot, dt 0.1 s
        r, lab = _scan(caster, nxt, rng, mover)
        pred = gate.predict_scan(r_prev, labels_prev, _motion(pose, nxt), ANGLES, r)
        labels = gate.euclidean_labels(r, pred, default_epsilon(0.005, 0.01))
        on_mover = lab == 1
        hits += np.count_nonzero(labels[on_mover] == gate.MOVING)
        total += np.count_nonzero(on_mover)
        pose, r_prev, labels_prev = nxt, r, labels
    assert total > 50
    assert hits / total > 0.9


def _circling_run(gate_name, rng, steps=60):
    from mapping.estimation.mapper import Mapper, MapperConfig
    from sim_lidar.raycast import Raycaster

    plan = _room()
    caster = Raycaster(plan)
    mapper = Mapper(MapperConfig(gate=gate.GateConfig(name=gate_name)), plan, [3.0, 2.5, 0.0])
    centre = np.array([3.0, 2.5])
    hits = static = total = 0
    for k in range(steps):
        phase = -0.02 * k  # a 0.4 m disc on a 1.5 m circle around the robot, 0.3 m/s
        mover = centre + 1.5 * np.array([np.cos(phase), np.sin(phase)])
        r, lab = _scan(caster, np.array([3.0, 2.5, 0.0]), rng, mover, radius=0.4)
        res = mapper.step(r, ANGLES, np.zeros(3), None)
        if k >= 20:  # after the robot has seen the room's free space
            on_mover = lab == 1
            hits += np.count_nonzero(res.labels[on_mover] == gate.MOVING)
            static += np.count_nonzero(res.labels[on_mover] == gate.STATIC)
            total += np.count_nonzero(on_mover)
    return hits / total, static / total


def test_circling_mover_passes_euclidean_and_is_caught_by_adaptive(rng):
    _, static_e = _circling_run("euclidean", rng)
    recall_a, _ = _circling_run("adaptive", rng)
    assert static_e > 0.5  # the paper's blind spot (Fig. 3): constant distance passes the test
    assert recall_a > 0.9


def test_gate_config_validation():
    with pytest.raises(ConfigError):
        gate.GateConfig(name="bogus")
    with pytest.raises(ConfigError):
        gate.GateConfig(epsilon=-1.0)
    with pytest.raises(ConfigError):
        gate.GateConfig(map_near=0.3, map_far=0.2)


def test_propagate_to_objects_spreads_within_small_objects_only():
    r = np.full(360, np.nan)
    r[10:30] = 1.5  # an object ~0.5 m wide at 1.5 m
    r[100:250] = 3.0  # a long wall
    labels = np.where(np.isfinite(r), gate.STATIC, gate.NO_RETURN).astype(np.int8)
    labels[[12, 13]] = gate.MOVING
    labels[[150, 151, 152]] = gate.MOVING
    out = gate.propagate_to_objects(r, ANGLES, labels, max_extent=1.2, min_fraction=0.1)
    assert np.all(out[10:30] == gate.MOVING)
    np.testing.assert_array_equal(out[100:250], labels[100:250])
    assert np.all(out[np.isnan(r)] == gate.NO_RETURN)


# ---------------------------------------------------------------------------------- tracked objects
def _room_scan(obj_range: float | None, obj_bearing: float = 0.0):
    """A full-circle 360-beam scan of a round room (radius 4 m) with, optionally, a 0.4 m wide
    object at ``obj_range`` metres and bearing ``obj_bearing`` radians (a person)."""
    angles = np.deg2rad(np.arange(360.0) - 180.0)
    r = np.full(360, 4.0)
    if obj_range is not None:
        half = 0.2 / obj_range  # half the angular width
        on = np.abs(np.angle(np.exp(1j * (angles - obj_bearing)))) <= half
        r[on] = obj_range
    return angles, r, on if obj_range is not None else np.zeros(360, bool)


def _hold(r, angles, labels, motion, moved_at, flag_at, now, config):
    B = r.shape[0]
    return gate.hold_tracked(
        r,
        angles,
        [0.0, 0.0, 0.0],
        labels,
        motion,
        np.full(B, np.inf),
        np.zeros(B, bool),
        moved_at,
        flag_at,
        (-5.0, -5.0),
        0.05,
        now,
        config,
        log_odds=np.zeros(moved_at.shape),
        range_sigma=0.02,
    )


def test_an_object_seen_moving_stays_moving_while_it_stands_until_the_hold_expires():
    config = gate.GateConfig(hold_scans=50)
    moved_at, flag_at = gate.track_memory((200, 200))
    static = np.zeros(360, np.int8)
    # scans 0-4: the person walks in (0.1 m a scan) and fails the scan-to-scan test on a few
    # points: the whole object is moving
    for now in range(5):
        angles, r, person = _room_scan(2.0 - 0.1 * (4 - now))
        motion = person & (np.cumsum(person) <= 3)
        out = _hold(r, angles, static, motion, moved_at, flag_at, now, config)
        assert (out[person] == gate.MOVING).all() and (out[~person] == gate.STATIC).all()
    # it stands: no motion evidence, every point passes the test; the track keeps it moving
    for now in (5, 25, 54):
        out = _hold(r, angles, static, np.zeros(360, bool), moved_at, flag_at, now, config)
        assert (out[person] == gate.MOVING).all() and (out[~person] == gate.STATIC).all()
    # standing longer than hold_scans after it last moved: static (furniture, or a person who stays)
    out = _hold(r, angles, static, np.zeros(360, bool), moved_at, flag_at, 55, config)
    assert (out == gate.STATIC).all()


def test_a_wall_with_motion_evidence_is_neither_tracked_nor_held():
    config = gate.GateConfig(hold_scans=50)
    moved_at, flag_at = gate.track_memory((200, 200))
    angles, r, _ = _room_scan(None)
    motion = np.zeros(360, bool)
    motion[100:110] = True  # false alarms on the wall: a long segment, not an object
    _hold(r, angles, np.zeros(360, np.int8), motion, moved_at, flag_at, 0, config)
    assert not np.isfinite(moved_at).any()
    # an object tracked elsewhere does not hold the wall either
    for now in range(1, 6):
        angles, r2, person = _room_scan(2.0 - 0.1 * (5 - now))
        _hold(r2, angles, np.zeros(360, np.int8), person, moved_at, flag_at, now, config)
    out = _hold(r2, angles, np.zeros(360, np.int8), np.zeros(360, bool), moved_at, flag_at, 6, config)
    assert (out[person] == gate.MOVING).all() and (out[~person] == gate.STATIC).all()


def test_an_untracked_object_flagged_in_one_place_is_kept_after_the_persistence_time():
    config = gate.GateConfig(hold_scans=50, accept_persistent_scans=10)
    moved_at, flag_at = gate.track_memory((200, 200))
    angles, r, box = _room_scan(2.0)
    flagged = np.where(box, gate.MOVING, gate.STATIC).astype(np.int8)  # in known free space
    for now in range(10):
        out = _hold(r, angles, flagged, np.zeros(360, bool), moved_at, flag_at, now, config)
        assert (out[box] == gate.MOVING).all()
    out = _hold(r, angles, flagged, np.zeros(360, bool), moved_at, flag_at, 10, config)
    assert (out == gate.STATIC).all()  # flagged in the same cells for 10 scans: a new static object
    # one that moves on (0.3 m a scan, across the robot's view) is never kept
    moved_at, flag_at = gate.track_memory((200, 200))
    for now in range(30):
        angles, r, obj = _room_scan(2.0, -1.0 + 0.15 * now)
        flagged = np.where(obj, gate.MOVING, gate.STATIC).astype(np.int8)
        out = _hold(r, angles, flagged, np.zeros(360, bool), moved_at, flag_at, now, config)
        assert (out[obj] == gate.MOVING).all()


def test_an_admitted_object_that_starts_to_move_withdraws_its_occupancy_evidence():
    # a person first seen standing is admitted by persistent evidence; when it walks off where no
    # track was, the cells it was admitted in drop to unknown; a wall cell elsewhere keeps its value
    config = gate.GateConfig(hold_scans=50, accept_persistent_scans=10)
    moved_at, flag_at = gate.track_memory((200, 200))
    L = np.zeros((200, 200))
    angles, r, person = _room_scan(2.0)
    flagged = np.where(person, gate.MOVING, gate.STATIC).astype(np.int8)
    B = r.shape[0]

    def hold(labels, motion, now):
        return gate.hold_tracked(
            r, angles, [0.0, 0.0, 0.0], labels, motion, np.full(B, np.inf), np.zeros(B, bool),
            moved_at, flag_at, (-5.0, -5.0), 0.05, now, config, log_odds=L, range_sigma=0.02,
        )  # fmt: skip

    for now in range(11):
        out = hold(flagged, np.zeros(B, bool), now)
    assert (out == gate.STATIC).all()
    admitted = np.isfinite(flag_at[2])
    assert admitted.any()
    L[admitted] = 3.5  # the map took the admitted points in
    L[0, 0] = 3.5  # a wall far away
    # it starts to move (motion evidence on its points, no track near): the evidence is withdrawn
    hold(np.zeros(B, np.int8), person, 11)
    assert (L[admitted] == 0.0).all() and L[0, 0] == 3.5
    assert not np.isfinite(flag_at[2]).any()


def test_a_tracked_walker_passing_an_admitted_object_withdraws_nothing():
    config = gate.GateConfig(hold_scans=50, accept_persistent_scans=10)
    moved_at, flag_at = gate.track_memory((200, 200))
    L = np.zeros((200, 200))
    angles, r, box = _room_scan(2.0)
    flagged = np.where(box, gate.MOVING, gate.STATIC).astype(np.int8)
    B = r.shape[0]

    def hold(r, labels, motion, now):
        return gate.hold_tracked(
            r, angles, [0.0, 0.0, 0.0], labels, motion, np.full(B, np.inf), np.zeros(B, bool),
            moved_at, flag_at, (-5.0, -5.0), 0.05, now, config, log_odds=L, range_sigma=0.02,
        )  # fmt: skip

    for now in range(11):
        hold(r, flagged, np.zeros(B, bool), now)
    admitted = np.isfinite(flag_at[2])
    L[admitted] = 3.5
    # a walker, tracked for several scans, comes up to the box's side (0.25 m from it at the end)
    for i, now in enumerate(range(11, 16)):
        bearing = 0.6 - 0.1 * i
        _, r_w, walker = _room_scan(2.0, bearing)
        rr = np.where(box, r, r_w)
        hold(rr, np.where(walker & ~box, gate.MOVING, gate.STATIC).astype(np.int8), walker & ~box, now)
    assert (L[admitted] == 3.5).all()


def _ray_disc(ca, sa, cx, cy, radius):
    """Range of each beam ``(ca, sa)`` from the origin to a disc (``inf`` where it misses)."""
    t = ca * cx + sa * cy
    q = radius**2 - (cx**2 + cy**2 - t**2)
    with np.errstate(invalid="ignore"):
        d = t - np.sqrt(q)
    return np.where((q > 0.0) & (d > 0.0), d, np.inf)


def _ray_box(ca, sa, cx, cy, length, width, yaw):
    """Range of each beam to a ``length`` x ``width`` box centred at ``(cx, cy)``, heading ``yaw``
    (slab intersection in the box's frame; ``inf`` where it misses)."""
    c, s = np.cos(yaw), np.sin(yaw)
    ox, oy = c * -cx + s * -cy, -s * -cx + c * -cy  # the sensor in the box's frame
    vx, vy = c * ca + s * sa, -s * ca + c * sa
    t_near = np.full(ca.shape, -np.inf)
    t_far = np.full(ca.shape, np.inf)
    for o, v, h in ((ox, vx, 0.5 * length), (oy, vy, 0.5 * width)):
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-h - o) / v, (h - o) / v
        t_near = np.maximum(t_near, np.where(v != 0.0, np.minimum(t1, t2), -np.inf))
        t_far = np.minimum(t_far, np.where(v != 0.0, np.maximum(t1, t2), np.inf))
    return np.where((t_near < t_far) & (t_near > 0.0), t_near, np.inf)


def _shape_scan(rng, shape: str | None, obj_range: float = 2.0, bearing: float = 0.0, sigma: float = 0.01):
    """A 360-beam scan (range noise ``sigma``) of a round room (radius 4 m) with a person (a disc of
    radius 0.25 m, the simulator's walker) or a box (0.8 x 0.5 m, the simulator's furniture, turned
    0.5 rad from the line of sight so that a corner and two faces show) at ``obj_range``, ``bearing``."""
    angles = np.deg2rad(np.arange(360.0) - 180.0)
    ca, sa = np.cos(angles), np.sin(angles)
    cx, cy = obj_range * np.cos(bearing), obj_range * np.sin(bearing)
    if shape == "person":
        d = _ray_disc(ca, sa, cx, cy, 0.25)
    elif shape == "box":
        d = _ray_box(ca, sa, cx, cy, 0.8, 0.5, bearing + 0.5)
    else:
        d = np.full(360, np.inf)
    on = np.isfinite(d)
    r = np.where(on, d, 4.0) + rng.normal(0.0, sigma, 360)
    return angles, r, on


def _segment_points(rng, shape: str, obj_range: float, sigma: float = 0.01):
    angles, r, on = _shape_scan(rng, shape, obj_range, sigma=sigma)
    return np.column_stack([r * np.cos(angles), r * np.sin(angles)])[on]


def test_segment_shape_tells_a_persons_arc_from_a_flat_face_and_a_box_corner():
    rng = np.random.default_rng(7)
    config = gate.GateConfig()
    sigma = 0.02  # the filter's assumed range noise
    for noise in (0.01, 0.02):  # the simulator's range noise, and as much as the filter assumes
        persons = 0
        for obj_range in (1.5, 2.5, 3.5):
            for _ in range(50):
                arc = _segment_points(rng, "person", obj_range, noise)
                width, line_rms, corner_rms, circle_rms, radius = gate.segment_shape(arc)
                assert width < 0.55 and abs(radius - 0.25) < 0.08 and circle_rms < 1.5 * noise and line_rms > 0.03
                persons += gate.person_like(arc, sigma, config)
                corner = _segment_points(rng, "box", obj_range, noise)
                assert corner.shape[0] >= config.person_min_points
                _, line_rms, corner_rms, circle_rms, radius = gate.segment_shape(corner)
                assert corner_rms < 1.5 * noise and circle_rms > 2.0 * corner_rms
                assert not gate.person_like(corner, sigma, config)
                x = np.linspace(-0.25, 0.25, 12)  # a flat face 0.5 m wide
                face = np.column_stack([x, np.full(12, obj_range) + rng.normal(0.0, noise, 12)])
                assert gate.segment_shape(face)[1] < 2.0 * noise
                assert not gate.person_like(face, sigma, config)
        # noise flips few arcs: at most 2 % at the simulator's noise, 10 % at the assumed noise
        assert persons >= (147 if noise == 0.01 else 135)
    # a person 6 m away (5 returns at 1 degree a beam) cannot be told from a corner, but it is narrow
    # and curved: it may be a person; a flat face of 5 returns is not, and 2 returns have no shape
    far = _segment_points(rng, "person", 6.0)
    assert far.shape[0] < config.person_min_points and gate.person_like(far, sigma, config)
    x = np.linspace(-0.2, 0.2, 5)
    assert not gate.person_like(np.column_stack([x, 6.0 + rng.normal(0.0, 0.01, 5)]), sigma, config)
    assert not gate.person_like(far[:2], sigma, config)
    with pytest.raises(ValueError):
        gate.segment_shape(far[:2])


def _walk_vanish_reappear(config, offset_rad: float, shape: str = "person"):
    """A person walks 1 m (tracked, displaced), is out of view for 30 scans, then ``shape`` (the person
    standing, or a box put down) stands at ``offset_rad`` further along its path (2 m range): the labels
    of its points over the 40 scans it stands."""
    rng = np.random.default_rng(3)
    moved_at, flag_at = gate.track_memory((200, 200))
    for now in range(10):  # 0.1 m a scan across the view, with motion evidence
        angles, r, person = _shape_scan(rng, "person", 2.0, -1.0 + 0.05 * now)
        labels = np.where(person, gate.MOVING, gate.STATIC).astype(np.int8)
        _hold(r, angles, labels, person, moved_at, flag_at, now, config)
    for now in range(10, 40):  # behind an obstacle: no return from it
        angles, r, _ = _shape_scan(rng, None)
        _hold(r, angles, np.zeros(360, np.int8), np.zeros(360, bool), moved_at, flag_at, now, config)
    out = []
    for now in range(40, 80):  # back in view, standing: flagged in free space, motion evidence on appearing
        angles, r, obj = _shape_scan(rng, shape, 2.0, -1.0 + 0.05 * 9 + offset_rad)
        labels = np.where(obj, gate.MOVING, gate.STATIC).astype(np.int8)
        motion = obj if now == 40 else np.zeros(360, bool)
        out.append(_hold(r, angles, labels, motion, moved_at, flag_at, now, config)[obj])
    return out


def test_a_walker_who_reappears_standing_near_where_it_went_out_of_view_is_still_held():
    config = gate.GateConfig(hold_scans=600, accept_persistent_scans=10)
    # 1 m on (0.5 rad at 2 m) after 30 scans out of view: the same track, still held
    assert all((o == gate.MOVING).all() for o in _walk_vanish_reappear(config, 0.5))
    # without coasting it is an object that appeared and stands still: continued for the persistence
    # time, then flagged in one place for as long again, then admitted
    off = _walk_vanish_reappear(dataclasses.replace(config, hold_coast_scans=0), 0.5)
    assert all((o == gate.MOVING).all() for o in off[:20]) and all((o == gate.STATIC).all() for o in off[20:])
    # 3 m away (1.5 rad) is another object: admitted as well
    far = _walk_vanish_reappear(config, 1.5)
    assert all((o == gate.MOVING).all() for o in far[:20]) and all((o == gate.STATIC).all() for o in far[20:])


def test_a_box_that_appears_where_a_walker_went_out_of_view_is_kept():
    # the same place and time as the walker above, but a box's faces and corner: it does not coast,
    # and the persistent-evidence rule admits it (the furniture of moved_furniture)
    config = gate.GateConfig(hold_scans=600, accept_persistent_scans=10)
    box = _walk_vanish_reappear(config, 0.5, "box")
    assert all((o == gate.MOVING).all() for o in box[:20]) and all((o == gate.STATIC).all() for o in box[20:])
