"""ROS bags in and out: simulated runs and CARMEN logs through bags map as they do directly."""

from __future__ import annotations

import math

import numpy as np
import pytest

from floorplans.loader import load_floorplan
from mapping.cli import main
from mapping.commands.convert import log_content
from mapping.commands.simulate import bag_content
from mapping.core.errors import DataFormatError
from mapping.core.se2 import compose, relative
from mapping.outputs.export import read_tum
from mapping.outputs.rosbag_writer import BagContent, write_bag
from mapping.sources.logreader import read_log
from mapping.sources.rosbag import _deskew, is_bag, occupancy_from_message, read_bag
from sim_lidar.lidar import LidarConfig
from sim_lidar.movers import MoverConfig
from sim_lidar.run import SimulationConfig, simulate
from sim_lidar.trajectory import TrajectoryConfig
from tests.conftest import log_head

FORMATS = ("mcap", "ros2-sqlite3", "ros1")


def _bag_name(tmp_path, stem: str, fmt: str):
    return tmp_path / (f"{stem}.bag" if fmt == "ros1" else stem)


def _map_log(src, out, *extra: str) -> int:
    return main(["map-log", str(src), "--out", str(out), "--no-record", *extra])


def _estimate(out) -> tuple[np.ndarray, np.ndarray]:
    return read_tum(out / "estimate.tum")


@pytest.fixture(scope="module")
def lab_run(tmp_path_factory):
    """A short lab run with one mover, saved as .npz and exported as a ROS 2 mcap bag."""
    d = tmp_path_factory.mktemp("labbag")
    plan = load_floorplan("lab.png")
    config = SimulationConfig(
        trajectory=TrajectoryConfig(steps=30), lidar=LidarConfig(beams=360), movers=MoverConfig(count=1), seed=3
    )
    sim = simulate(plan, config)
    npz = sim.save(d / "run.npz")
    bag = write_bag(d / "run_bag", bag_content(sim, plan, config), "mcap")
    assert _map_log(npz, d / "map_npz") == 0
    assert _map_log(bag, d / "map_bag") == 0
    return {"dir": d, "plan": plan, "config": config, "sim": sim, "npz": npz, "bag": bag}


def _messages(bag):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    out: dict[str, list] = {}
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        qos = {c.topic: getattr(c.ext, "offered_qos_profiles", None) for c in reader.connections}
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, reader.deserialize(raw, conn.msgtype)))
    return out, qos


def _stamp(msg) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def test_exported_lab_run_reads_back_with_rosbags(lab_run):
    sim, plan = lab_run["sim"], lab_run["plan"]
    msgs, qos = _messages(lab_run["bag"])
    S = sim.steps
    assert len(msgs["/scan"]) == S and len(msgs["/scan_labels"]) == S and len(msgs["/movers"]) == S
    scan_t = np.array([_stamp(m) for _, m in msgs["/scan"]])
    np.testing.assert_allclose(scan_t, sim.times, atol=1e-9)
    for topic in ("/odom", "/ground_truth"):
        assert len(msgs[topic]) == S
        np.testing.assert_allclose([_stamp(m) for _, m in msgs[topic]], sim.times, atol=1e-9)
    truth = np.array([(m.pose.pose.position.x, m.pose.pose.position.y) for _, m in msgs["/ground_truth"]])
    np.testing.assert_allclose(truth, sim.poses[:, :2], atol=1e-12)
    cov = msgs["/odom"][-1][1].pose.covariance.reshape(6, 6)
    assert cov[0, 0] > 0 and cov[5, 5] > 0  # the dead-reckoning uncertainty has grown
    first = msgs["/scan"][0][1]
    r = np.where(np.isfinite(sim.ranges[0]), sim.ranges[0], np.inf).astype(np.float32)
    np.testing.assert_array_equal(first.ranges, r)
    np.testing.assert_array_equal(msgs["/scan_labels"][0][1].data, sim.labels[0])
    # the true map: one OccupancyGrid, offered transient-local, that reads back to the plan's grid
    assert len(msgs["/map"]) == 1
    occupancy, resolution, origin = occupancy_from_message(msgs["/map"][0][1])
    np.testing.assert_array_equal(occupancy, plan.occupancy)
    assert resolution == pytest.approx(plan.resolution) and origin == pytest.approx(plan.origin)
    assert qos["/map"][0].durability.name == "TRANSIENT_LOCAL"
    assert qos["/tf_static"][0].durability.name == "TRANSIENT_LOCAL"


@pytest.mark.simd  # rounding-sensitive: re-run with numpy's AVX-512 paths off (scripts/run_tests.sh)
def test_simulated_bag_maps_as_the_npz(lab_run):
    # float32 ranges and angles in the bag must not move the estimate by more than 1 cm
    t0, a = _estimate(lab_run["dir"] / "map_npz")
    t1, b = _estimate(lab_run["dir"] / "map_bag")
    assert len(t0) == lab_run["sim"].steps
    np.testing.assert_allclose(t1, t0, atol=1e-9)
    assert np.max(np.hypot(*(a[:, :2] - b[:, :2]).T)) < 0.01


@pytest.mark.simd  # rounding-sensitive: re-run with numpy's AVX-512 paths off (scripts/run_tests.sh)
def test_laser_ahead_and_upside_down_maps_as_the_plain_one(lab_run, tmp_path):
    sim, plan, config = lab_run["sim"], lab_run["plan"], lab_run["config"]
    plain = bag_content(sim, plan, config)
    # the same scans taken by a laser 0.2 m ahead of base_link and upside down (roll pi): base_link
    # is then 0.2 m behind the laser, and the scanner reports the beams clockwise
    mount2d = np.array([0.2, 0.0, 0.0])
    inverse = relative(mount2d, np.zeros(3))
    odom_base = compose(plain.odom_poses, np.broadcast_to(inverse, plain.odom_poses.shape))
    mounted = BagContent(
        times=plain.times,
        ranges=plain.ranges,
        angles=plain.angles,
        range_min=plain.range_min,
        range_max=plain.range_max,
        odom_poses=odom_base,
        mount=(0.2, 0.0, 0.0, math.pi, 0.0, 0.0),
    )
    bag = write_bag(tmp_path / "mounted.bag", mounted, "ros1")
    lidar = read_bag(bag)
    assert lidar.params["mount"].endswith("upside-down")
    np.testing.assert_allclose(lidar.mount, mount2d, atol=1e-12)
    np.testing.assert_allclose(lidar.scans.angles, sim.angles, atol=1e-6)
    np.testing.assert_allclose(lidar.scans.ranges, sim.ranges, rtol=1e-6, atol=1e-6)
    assert _map_log(bag, tmp_path / "mounted") == 0
    _, est_mounted = _estimate(tmp_path / "mounted")
    _, est_plain = _estimate(lab_run["dir"] / "map_bag")
    expected = compose(est_plain, np.broadcast_to(inverse, est_plain.shape))  # base_link of the plain laser
    assert np.max(np.hypot(*(est_mounted[:, :2] - expected[:, :2]).T)) < 0.01


@pytest.fixture(scope="module")
def intel_slice(tmp_path_factory, shared_lidar_module):
    d = tmp_path_factory.mktemp("intelbag")
    return log_head(shared_lidar_module / "intel.gfs.log", d / "intel_head.log", 700)  # 29 scans


@pytest.fixture(scope="module")
def shared_lidar_module():
    from tests.conftest import SHARED_LIDAR

    if not SHARED_LIDAR.is_dir():
        pytest.skip("../shared/data/lidar is absent")
    return SHARED_LIDAR


@pytest.mark.simd
@pytest.mark.parametrize("odometry", ["log", "none"])
def test_intel_slice_through_each_bag_format_maps_as_the_log(intel_slice, tmp_path, odometry):
    assert _map_log(intel_slice, tmp_path / "carmen", "--odometry", odometry) == 0
    t_ref, ref = _estimate(tmp_path / "carmen")
    assert len(t_ref) == 29
    for fmt in FORMATS:
        bag = _bag_name(tmp_path, f"intel_{fmt}", fmt)
        assert main(["convert", str(intel_slice), "--bag", str(bag), "--bag-format", fmt]) == 0
        assert is_bag(bag)
        assert _map_log(bag, tmp_path / fmt, "--odometry", odometry) == 0
        t, est = _estimate(tmp_path / fmt)
        np.testing.assert_allclose(t, t_ref, atol=1e-6)
        assert np.max(np.hypot(*(est[:, :2] - ref[:, :2]).T)) < 0.01, fmt


def test_plain_mcap_and_sqlite_file_read_like_the_folder(intel_slice, tmp_path):
    carmen = read_log(intel_slice).scans
    write_bag(tmp_path / "intel.mcap", log_content(read_log(intel_slice)), "mcap")
    write_bag(tmp_path / "intel_db", log_content(read_log(intel_slice)), "ros2-sqlite3")
    db3 = next((tmp_path / "intel_db").glob("*.db3"))
    for path in (tmp_path / "intel.mcap", db3):
        scans = read_bag(path).scans
        np.testing.assert_array_equal(np.isnan(scans.ranges), np.isnan(carmen.ranges))
        np.testing.assert_allclose(scans.ranges, carmen.ranges, rtol=1e-6, equal_nan=True)
        np.testing.assert_allclose(scans.poses[:, :2], carmen.poses[:, :2], atol=1e-12)


def _two_topic_bag(path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        for topic in ("/front/scan", "/rear/scan"):
            conn = w.add_connection(topic, "sensor_msgs/msg/LaserScan", typestore=ts)
            for k in range(3):
                hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=k, nanosec=0), frame_id="l")
                msg = T["sensor_msgs/msg/LaserScan"](
                    header=hdr,
                    angle_min=-1.0,
                    angle_max=1.0,
                    angle_increment=0.5,
                    time_increment=0.0,
                    scan_time=0.1,
                    range_min=0.1,
                    range_max=10.0,
                    ranges=np.full(5, 2.0, dtype=np.float32),
                    intensities=np.zeros(0, dtype=np.float32),
                )
                w.write(conn, k * 10**9, ts.serialize_cdr(msg, msg.__msgtype__))
    return path


def test_two_scan_topics_are_one_line_naming_them_and_the_option(tmp_path, capsys):
    bag = _two_topic_bag(tmp_path / "two")
    assert _map_log(bag, tmp_path / "out", "--odometry", "none") == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "/front/scan" in err and "/rear/scan" in err and "--scan-topic" in err
    assert not (tmp_path / "out").exists()
    lidar = read_bag(bag, scan_topic="/rear/scan", need_odometry=False)
    assert len(lidar.scans) == 3 and lidar.params["scan_topic"] == "/rear/scan"


def test_bag_without_odometry(lab_run, tmp_path, capsys):
    plain = bag_content(lab_run["sim"], lab_run["plan"], lab_run["config"])
    content = BagContent(
        times=plain.times[:12],
        ranges=plain.ranges[:12],
        angles=plain.angles,
        range_min=plain.range_min,
        range_max=plain.range_max,
        odom_poses=None,
    )
    bag = write_bag(tmp_path / "noodom", content, "ros2-sqlite3")
    assert _map_log(bag, tmp_path / "log", "--odometry", "log") == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "no odometry" in err and "--odometry none" in err
    assert _map_log(bag, tmp_path / "none", "--odometry", "none") == 0
    t, est = _estimate(tmp_path / "none")
    assert len(t) == 12 and np.all(np.isfinite(est))


def test_ranges_outside_the_limits_are_no_returns(tmp_path):
    ranges = np.array([[0.05, 1.0, np.inf, np.nan, 11.0, 5.0], [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]])
    content = BagContent(
        times=np.array([1.0, 2.0]),
        ranges=ranges,
        angles=np.linspace(-0.5, 0.5, 6),
        range_min=0.1,
        range_max=10.0,
        odom_poses=np.zeros((2, 3)),
    )
    scans = read_bag(write_bag(tmp_path / "limits", content)).scans
    np.testing.assert_array_equal(np.isnan(scans.ranges[0]), [True, False, True, True, True, False])
    assert (
        read_bag(tmp_path / "limits", max_range=4.0).scans.ranges[0, 5]
        != read_bag(tmp_path / "limits").scans.ranges[0, 5]
    )


@pytest.mark.parametrize("fmt", FORMATS)
def test_truncated_bag_is_one_line_exit_2_and_nothing_written(intel_slice, tmp_path, capsys, fmt):
    bag = write_bag(_bag_name(tmp_path, "cut", fmt), log_content(read_log(intel_slice)), fmt)
    data = next(bag.glob("*.*3")) if fmt == "ros2-sqlite3" else (next(bag.glob("*.mcap")) if bag.is_dir() else bag)
    raw = data.read_bytes()
    data.write_bytes(raw[: len(raw) // 2])
    out = tmp_path / "out"
    assert _map_log(bag, out) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("euclid-slam: error:") and "\n" not in err and "Traceback" not in err
    assert not out.exists()
    with pytest.raises(DataFormatError):
        read_bag(bag)


def test_write_is_atomic_and_replaces_an_earlier_bag(lab_run, tmp_path):
    content = bag_content(lab_run["sim"], lab_run["plan"], lab_run["config"])
    short = BagContent(**{**content.__dict__, "times": content.times[:5], "ranges": content.ranges[:5]})
    short.odom_poses, short.truth_poses, short.labels = content.odom_poses[:5], content.truth_poses[:5], None
    short.odom_covariance, short.mover_positions, short.mover_headings = None, None, None
    bag = write_bag(tmp_path / "b", short)
    assert len(read_bag(bag).scans) == 5
    write_bag(tmp_path / "b", short)  # a bag already there is replaced
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b"]  # no temporary folder left beside it
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "keep.txt").write_text("x")
    with pytest.raises(Exception, match="not a ROS 2 bag"):
        write_bag(tmp_path / "folder", short)
    assert (tmp_path / "folder" / "keep.txt").exists()


def test_deskew_puts_a_wall_seen_while_moving_back_in_place():
    # the laser moves at 1 m/s and turns at 1 rad/s during a 0.1 s sweep in front of the wall x = 3
    B = 181
    angles = np.linspace(-1.0, 1.0, B)
    times = 0.1 * np.arange(B) / (B - 1)
    track = (np.array([-1.0, 2.0]), np.array([[-1.0, 0.0, -1.0], [2.0, 0.0, 2.0]]))  # x = t, theta = t
    pose = np.column_stack([times, np.zeros(B), times])
    direction = pose[:, 2] + angles
    r = (3.0 - pose[:, 0]) / np.cos(direction)  # the ray from each beam's pose to the wall
    raw_x = r * np.cos(angles)  # the points without deskew, in the frame at the first beam
    deskewed = _deskew(r, angles, times, track, np.zeros(3), 0.0)
    x = deskewed * np.cos(angles)
    assert np.max(np.abs(raw_x - 3.0)) > 0.1
    assert np.nanmax(np.abs(x[1:-1] - 3.0)) < 1e-3


def _odometry_only_bag(path, poses, times):
    """MultiEchoLaserScan on /multi and two Odometry topics, no TF (a bag slam_toolbox could not use as is)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types

    def header(t, frame):
        ns = round(t * 1e9)
        stamp = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def odom(t, p):
        point = T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=0.0)
        q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(p[2] / 2), w=math.cos(p[2] / 2))
        pose = T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](position=point, orientation=q), covariance=np.zeros(36)
        )
        v = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        twist = T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=v, angular=v), covariance=np.zeros(36)
        )
        return T["nav_msgs/msg/Odometry"](header=header(t, "odom"), child_frame_id="base_link", pose=pose, twist=twist)

    with Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        scan_c = w.add_connection("/multi", "sensor_msgs/msg/MultiEchoLaserScan", typestore=ts)
        odom_c = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        truth_c = w.add_connection("/truth", "nav_msgs/msg/Odometry", typestore=ts)
        for k, t in enumerate(times):
            echoes = [T["sensor_msgs/msg/LaserEcho"](echoes=np.array([1.0 + b, 9.0], np.float32)) for b in range(4)]
            echoes.append(T["sensor_msgs/msg/LaserEcho"](echoes=np.zeros(0, np.float32)))
            msg = T["sensor_msgs/msg/MultiEchoLaserScan"](
                header=header(t + 0.05, "base_link"),
                angle_min=0.5,
                angle_max=-0.5,
                angle_increment=-0.25,
                time_increment=0.0,
                scan_time=0.1,
                range_min=0.1,
                range_max=10.0,
                ranges=echoes,
                intensities=[],
            )
            w.write(scan_c, round(t * 1e9), ts.serialize_cdr(msg, msg.__msgtype__))
            for conn, p in ((odom_c, poses[k]), (truth_c, poses[k] + 1.0)):
                w.write(conn, round(t * 1e9), ts.serialize_cdr(odom(t, p), "nav_msgs/msg/Odometry"))
    return path


def test_multi_echo_scans_with_odometry_topics(tmp_path):
    times = 10.0 + 0.1 * np.arange(6)
    poses = np.column_stack([0.1 * np.arange(6), np.zeros(6), 0.2 * np.arange(6)])
    bag = _odometry_only_bag(tmp_path / "multi", poses, times)
    with pytest.raises(DataFormatError, match="--odom-topic"):
        read_bag(bag)  # two Odometry topics and no /tf: which is the robot's is not guessed
    lidar = read_bag(bag, odom_topic="/odom")
    s = lidar.scans
    assert s.kind == "MultiEchoLaserScan" and lidar.params["odometry"] == "/odom"
    np.testing.assert_allclose(s.angles, [-0.5, -0.25, 0.0, 0.25, 0.5])  # reordered counter-clockwise
    # the first echo of each beam, in the reordered order; the beam without echoes is no return
    np.testing.assert_array_equal(s.ranges[0], [np.nan, 4.0, 3.0, 2.0, 1.0])
    # the header stamps (0.05 s after the receive times), the odometry interpolated there
    np.testing.assert_allclose(s.times, times[:5] + 0.05)
    np.testing.assert_allclose(s.poses[:5, 0], 0.1 * np.arange(5) + 0.05, atol=1e-12)
    np.testing.assert_allclose(s.poses[:5, 2], 0.2 * np.arange(5) + 0.1, atol=1e-12)
    assert len(s) == 5  # the last scan is stamped after the last odometry: dropped


def test_bad_bag_names_fail_before_any_work(tmp_path, capsys):
    npz = tmp_path / "run.npz"
    argv = ["simulate", "lab.png", "--out", str(npz), "--steps", "3", "--bag", str(tmp_path / "run"), "--bag-format"]
    assert main([*argv, "ros1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and ".bag" in err
    assert not npz.exists()
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "a.txt").write_text("keep")
    assert main(["convert", "missing.log", "--bag", str(tmp_path / "notes")]) == 2
    assert "not a ROS 2 bag" in capsys.readouterr().err
    folder = tmp_path / "loose"
    folder.mkdir()
    (folder / "x.db3").write_bytes(b"")
    assert is_bag(folder)
    assert _map_log(folder, tmp_path / "out") == 2
    assert "metadata.yaml" in capsys.readouterr().err


def _room_ranges(pose: np.ndarray, directions: np.ndarray, half: float = 5.0) -> np.ndarray:
    """Ranges from ``pose[:, :2]`` along world ``directions`` to the walls of the square room |x|, |y| <= half."""
    c, s = np.cos(directions), np.sin(directions)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (half - pose[:, 0]) / c, (-half - pose[:, 0]) / c)
        ty = np.where(s > 0, (half - pose[:, 1]) / s, (-half - pose[:, 1]) / s)
    return np.fmin(np.abs(tx), np.abs(ty))


def test_sweeping_scans_are_deskewed_with_the_odometry(tmp_path):
    # a robot turning at 0.8 rad/s while driving at 0.5 m/s; each 360-beam sweep takes 0.1 s
    B, S, dt = 360, 8, 0.1
    angles = -np.pi + 2 * np.pi * np.arange(B) / B
    times = 1.0 + dt * np.arange(S)
    odom = np.column_stack([0.5 * (times - 1), np.zeros(S), 0.8 * (times - 1)])
    inc = dt / B
    swept = np.empty((S, B))
    still = np.empty((S, B))
    for k in range(S):
        tb = (times[k] - 1) + inc * np.arange(B)
        beam_pose = np.column_stack([0.5 * tb, np.zeros(B), 0.8 * tb])
        swept[k] = _room_ranges(beam_pose, beam_pose[:, 2] + angles)
        still[k] = _room_ranges(np.broadcast_to(odom[k], (B, 3)), odom[k, 2] + angles)
    content = BagContent(
        times=times, ranges=swept, angles=angles, range_min=0.1, range_max=30.0, odom_poses=odom, time_increment=inc
    )
    lidar = read_bag(write_bag(tmp_path / "sweep", content))
    assert lidar.params["deskewed_scans"] == str(S)
    # the last sweep runs past the last odometry sample: compare the others
    err = np.abs(lidar.scans.ranges[:-1] - still[:-1])
    raw = np.abs(swept[:-1] - still[:-1])
    assert np.percentile(raw, 95) > 0.1
    assert np.nanpercentile(err, 95) < 1e-3 and np.nanmedian(err) < 1e-5
