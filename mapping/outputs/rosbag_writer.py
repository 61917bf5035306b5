"""Write a run (scans, odometry, truth, movers, the true map) as a ROS 1 bag, a ROS 2 bag or a plain MCAP file.

Written with ``rosbags`` (pure Python). Formats (:data:`BAG_FORMATS`): ``mcap`` (a ROS 2 bag
folder with MCAP storage, the default; a path ending in ``.mcap`` gets the single MCAP file),
``ros2-sqlite3`` (a ROS 2 bag folder with sqlite3 storage) and ``ros1`` (one ``.bag`` file).

Topics (every stamp is the scan's time; a bag's receive times are the stamps too, except that
they never run backwards, so a player delivers the messages in the run's order):

=================== ============================== ==================================================
topic               type                           content
=================== ============================== ==================================================
``/scan``           sensor_msgs/LaserScan          one per scan, frame ``laser``; no return as +inf
``/scan_labels``    std_msgs/Int16MultiArray       one per scan, in ``/scan``'s beam order and at its
                                                   receive time: -1 no return, 0 static, k + 1 mover k
``/odom``           nav_msgs/Odometry              the robot's odometry ``odom -> base_link`` with its
                                                   pose covariance (x, y, yaw) and the twist between
                                                   scans
``/tf``             tf2_msgs/TFMessage             ``odom -> base_link``, the same poses as ``/odom``
``/tf_static``      tf2_msgs/TFMessage             ``base_link -> laser`` (the mount), once, latched
``/ground_truth``   nav_msgs/Odometry              the true pose of ``base_link`` in ``map``
``/movers``         visualization_msgs/MarkerArray one per scan: a cylinder (disc movers) or cube
                                                   (box movers) per mover, frame ``map``
``/map``            nav_msgs/OccupancyGrid         the true map, once, transient local (ROS 2
                                                   ``offered_qos_profiles``) or latched (ROS 1)
=================== ============================== ==================================================

No ``map -> odom`` transform is written: that is the SLAM system's output. The odometry starts
at the true start pose, so ``odom`` and ``map`` coincide at the first scan.

The bag is written into a temporary folder beside the destination and renamed into place, so an
interrupted write leaves nothing under the final name.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapping.core.errors import ConfigError, OutputError

__all__ = ["BAG_FORMATS", "DEFAULT_BAG_FORMAT", "BagContent", "check_bag_path", "odometry_covariance", "write_bag"]

BAG_FORMATS = ("mcap", "ros2-sqlite3", "ros1")
DEFAULT_BAG_FORMAT = "mcap"
ODOM_FRAME, BASE_FRAME, LASER_FRAME, MAP_FRAME = "odom", "base_link", "laser", "map"
_TF2_MSG = "geometry_msgs/TransformStamped[] transforms"


@dataclass
class BagContent:
    """What :func:`write_bag` writes. Arrays are per scan ``k`` of ``S``; ``None`` leaves a topic out.

    ``angles`` are the beam angles in the laser's upright frame, ascending and evenly spaced;
    ``mount`` is the laser's pose in ``base_link`` as ``(x, y, z, roll, pitch, yaw)`` (metres,
    radians). A laser upside down (roll pi) is written as such a scanner reports: its own
    angles, ``-angles``, with a negative ``angle_increment``.
    """

    times: NDArray[np.float64]  # (S,) s
    ranges: NDArray[np.float64]  # (S, B) m, NaN for no return
    angles: NDArray[np.float64]  # (B,) rad
    range_min: float  # m
    range_max: float  # m
    odom_poses: NDArray[np.float64] | None  # (S, 3) odom -> base_link
    odom_covariance: NDArray[np.float64] | None = None  # (S, 3, 3) of (x, y, yaw); None: zeros
    truth_poses: NDArray[np.float64] | None = None  # (S, 3) map -> base_link
    labels: NDArray[np.int16] | None = None  # (S, B)
    mover_positions: NDArray[np.float64] | None = None  # (S, N, 2) m, map frame
    mover_headings: NDArray[np.float64] | None = None  # (S, N) rad
    mover_shape: str = "disc"  # 'disc' or 'box'
    mover_size: tuple[float, float] = (0.5, 0.5)  # m: disc diameter twice, or box length and width
    plan: tuple[NDArray[np.int8], float, tuple[float, float, float]] | None = None  # occupancy, resolution, origin
    mount: tuple[float, float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    scan_time: float = 0.0  # s between scans (LaserScan.scan_time)
    # s between beams (LaserScan.time_increment), in the written beam order; the ranges are written as
    # given, so non-zero only for ranges measured along a sweep (0: every beam at the stamp)
    time_increment: float = 0.0


def odometry_covariance(
    increments: NDArray[np.float64], alpha: tuple[float, float, float, float], floors: tuple[float, float]
) -> NDArray[np.float64]:
    """The dead-reckoning covariance of ``(x, y, yaw)`` after each increment, first order.

    Per step the odometry motion model's variances (Thrun, Burgard and Fox 2005, Table 5.6) are
    ``sigma_rot^2 = alpha1 |dtheta|^2 + alpha2 d^2 + rot_floor^2`` and
    ``sigma_trans^2 = alpha3 d^2 + alpha4 |dtheta|^2 + trans_floor^2``; the pose covariance is
    propagated with the Jacobians of ``x (+) u``: ``P' = F P F^T + G diag(s_t^2, s_t^2, s_r^2) G^T``
    (translation noise taken isotropic in the robot frame).

    Parameters
    ----------
    increments : (S, 3) array
        ``(dx, dy, dtheta)`` per step, row 0 zero.
    alpha : 4 floats
        ``alpha1 .. alpha4``.
    floors : 2 floats
        ``rot_floor`` (rad) and ``trans_floor`` (m) standard deviations.

    Returns
    -------
    (S, 3, 3) array
    """
    u = np.asarray(increments, dtype=np.float64)
    a1, a2, a3, a4 = alpha
    rf, tf = floors
    out = np.zeros((len(u), 3, 3))
    P = np.zeros((3, 3))
    theta = 0.0
    for k in range(1, len(u)):
        dx, dy, dth = u[k]
        d2, r2 = dx * dx + dy * dy, dth * dth
        s_r = a1 * r2 + a2 * d2 + rf * rf
        s_t = a3 * d2 + a4 * r2 + tf * tf
        c, s = math.cos(theta), math.sin(theta)
        F = np.array([[1.0, 0.0, -s * dx - c * dy], [0.0, 1.0, c * dx - s * dy], [0.0, 0.0, 1.0]])
        G = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        P = F @ P @ F.T + G @ np.diag([s_t, s_t, s_r]) @ G.T
        theta += dth
        out[k] = P
    return out


# ---------------------------------------------------------------------- message building
class _Messages:
    """Message constructors of one typestore (ROS 1 headers carry a ``seq``)."""

    def __init__(self, ros1: bool) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.ros1 = ros1
        self.store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        if ros1:  # tf2_msgs is not among rosbags' bundled ROS 1 types; its one message, as in ROS
            from rosbags.typesys import get_types_from_msg

            self.store.register(get_types_from_msg(_TF2_MSG, "tf2_msgs/msg/TFMessage"))
        self.t = self.store.types

    def serialize(self, msg: Any) -> bytes:
        typ = msg.__msgtype__
        return bytes(self.store.serialize_ros1(msg, typ) if self.ros1 else self.store.serialize_cdr(msg, typ))

    def time(self, t: float) -> Any:
        ns = round(t * 1e9)
        return self.t["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def header(self, t: float, frame: str, seq: int = 0) -> Any:
        H = self.t["std_msgs/msg/Header"]
        if self.ros1:
            return H(seq=seq, stamp=self.time(t), frame_id=frame)
        return H(stamp=self.time(t), frame_id=frame)

    def quaternion(self, roll: float, pitch: float, yaw: float) -> Any:
        cr, sr = math.cos(roll / 2), math.sin(roll / 2)
        cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
        cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
        return self.t["geometry_msgs/msg/Quaternion"](
            x=sr * cp * cy - cr * sp * sy,
            y=cr * sp * cy + sr * cp * sy,
            z=cr * cp * sy - sr * sp * cy,
            w=cr * cp * cy + sr * sp * sy,
        )

    def pose(self, x: float, y: float, yaw: float, z: float = 0.0, roll: float = 0.0, pitch: float = 0.0) -> Any:
        point = self.t["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=float(z))
        return self.t["geometry_msgs/msg/Pose"](position=point, orientation=self.quaternion(roll, pitch, float(yaw)))

    def transform(self, t: float, parent: str, child: str, x, y, yaw, z=0.0, roll=0.0, pitch=0.0) -> Any:
        T = self.t
        v = T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))
        tr = T["geometry_msgs/msg/Transform"](translation=v, rotation=self.quaternion(roll, pitch, float(yaw)))
        return T["geometry_msgs/msg/TransformStamped"](
            header=self.header(t, parent), child_frame_id=child, transform=tr
        )

    def odometry(self, t: float, frame: str, child: str, pose, cov, twist, seq: int) -> Any:
        T = self.t
        c6 = np.zeros((6, 6))
        if cov is not None:
            idx = [0, 1, 5]
            c6[np.ix_(idx, idx)] = cov
        pwc = T["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(*pose), covariance=c6.reshape(-1))
        v = T["geometry_msgs/msg/Vector3"]
        tw = T["geometry_msgs/msg/Twist"](linear=v(x=twist[0], y=twist[1], z=0.0), angular=v(x=0.0, y=0.0, z=twist[2]))
        twc = T["geometry_msgs/msg/TwistWithCovariance"](twist=tw, covariance=np.zeros(36))
        return T["nav_msgs/msg/Odometry"](header=self.header(t, frame, seq), child_frame_id=child, pose=pwc, twist=twc)


def _qos(transient_local: bool):
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    zero = QosTime(sec=0, nsec=0)
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=1 if transient_local else 10,
        reliability=QosReliability.RELIABLE,
        durability=QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
        deadline=zero,
        lifespan=zero,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=zero,
        avoid_ros_namespace_conventions=False,
    )


class _Writer:
    """One interface over the ROS 1 and ROS 2 writers of rosbags."""

    def __init__(self, path: Path, fmt: str, m: _Messages) -> None:
        if fmt == "ros1":
            from rosbags.rosbag1 import Writer

            self.writer = Writer(path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
            self.writer = Writer(path, version=Writer.VERSION_LATEST, storage_plugin=plugin)
        self.ros1 = fmt == "ros1"
        self.m = m
        self.connections: dict[str, Any] = {}

    def __enter__(self) -> _Writer:
        self.writer.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.writer.close()

    def add(self, topic: str, msgtype: str, latched: bool = False) -> None:
        if self.ros1:
            conn = self.writer.add_connection(topic, msgtype, typestore=self.m.store, latching=1 if latched else None)
        else:
            conn = self.writer.add_connection(
                topic, msgtype, typestore=self.m.store, offered_qos_profiles=[_qos(latched)]
            )
        self.connections[topic] = conn

    def write(self, topic: str, t_ns: int, msg: Any) -> None:
        self.writer.write(self.connections[topic], t_ns, self.m.serialize(msg))


def _receive_times(times: NDArray[np.float64]) -> NDArray[np.int64]:
    """Receive times in ns: the stamps, made to run forwards (1 us after the previous where a stamp goes back)."""
    ns = np.round(np.asarray(times, dtype=np.float64) * 1e9).astype(np.int64)
    out = ns.copy()
    for k in range(1, len(out)):
        out[k] = max(out[k], out[k - 1] + 1000)
    return out


def _check(content: BagContent) -> None:
    S, B = np.shape(content.ranges)
    a = np.asarray(content.angles, dtype=np.float64)
    if a.shape != (B,) or np.shape(content.times) != (S,):
        raise ConfigError(f"write_bag: times {np.shape(content.times)}, angles {a.shape} and ranges {(S, B)} disagree")
    if B > 1:
        step = np.diff(a)
        if not (np.all(step > 0) and np.allclose(step, step[0], rtol=1e-6, atol=1e-9)):
            raise ConfigError("write_bag: a LaserScan needs ascending, evenly spaced beam angles")
    for name in ("odom_poses", "truth_poses"):
        v = getattr(content, name)
        if v is not None and np.shape(v) != (S, 3):
            raise ConfigError(f"write_bag: {name} is {np.shape(v)}, expected ({S}, 3)")


def _write_messages(w: _Writer, m: _Messages, c: BagContent) -> None:
    T = m.t
    S, B = np.shape(c.ranges)
    t = np.asarray(c.times, dtype=np.float64)
    recv = _receive_times(t)
    roll = c.mount[3]
    upside_down = math.cos(roll) * math.cos(c.mount[4]) < 0.0
    angles = np.asarray(c.angles, dtype=np.float64)
    inc = float(angles[1] - angles[0]) if B > 1 else 0.0
    angle_min, angle_inc = (-angles[0], -inc) if upside_down else (angles[0], inc)
    w.add("/scan", "sensor_msgs/msg/LaserScan")
    w.add("/tf_static", "tf2_msgs/msg/TFMessage", latched=True)
    if c.odom_poses is not None:
        w.add("/odom", "nav_msgs/msg/Odometry")
        w.add("/tf", "tf2_msgs/msg/TFMessage")
    if c.truth_poses is not None:
        w.add("/ground_truth", "nav_msgs/msg/Odometry")
    if c.labels is not None:
        w.add("/scan_labels", "std_msgs/msg/Int16MultiArray")
    if c.mover_positions is not None:
        w.add("/movers", "visualization_msgs/msg/MarkerArray")
    if c.plan is not None:
        w.add("/map", "nav_msgs/msg/OccupancyGrid", latched=True)

    x, y, z, r_, p_, yaw = c.mount
    tf_static = T["tf2_msgs/msg/TFMessage"](
        transforms=[m.transform(t[0], BASE_FRAME, LASER_FRAME, x, y, yaw, z, r_, p_)]
    )
    w.write("/tf_static", int(recv[0]), tf_static)
    if c.plan is not None:
        occ, res, origin = c.plan
        occ = np.asarray(occ, dtype=np.int8)
        info = T["nav_msgs/msg/MapMetaData"](
            map_load_time=m.time(t[0]),
            resolution=float(res),
            width=int(occ.shape[1]),
            height=int(occ.shape[0]),
            origin=m.pose(origin[0], origin[1], origin[2]),
        )
        grid = T["nav_msgs/msg/OccupancyGrid"](header=m.header(t[0], MAP_FRAME), info=info, data=occ.reshape(-1))
        w.write("/map", int(recv[0]), grid)

    ranges32 = np.where(np.isfinite(c.ranges), c.ranges, np.inf).astype(np.float32)
    empty32 = np.zeros(0, dtype=np.float32)
    dim = T["std_msgs/msg/MultiArrayDimension"](label="beams", size=B, stride=B)
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[dim], data_offset=0)
    if c.mover_positions is not None:
        mover_pos = np.asarray(c.mover_positions, dtype=np.float64)
        heads = np.zeros(mover_pos.shape[:2]) if c.mover_headings is None else np.asarray(c.mover_headings, np.float64)
        Marker = T["visualization_msgs/msg/Marker"]
        color = T["std_msgs/msg/ColorRGBA"](r=1.0, g=0.3, b=0.1, a=0.9)
        scale = T["geometry_msgs/msg/Vector3"](x=float(c.mover_size[0]), y=float(c.mover_size[1]), z=1.7)
        shape = Marker.CYLINDER if c.mover_shape == "disc" else Marker.CUBE
    for k in range(S):
        tk, rk = float(t[k]), int(recv[k])
        scan = T["sensor_msgs/msg/LaserScan"](
            header=m.header(tk, LASER_FRAME, k),
            angle_min=float(angle_min),
            angle_max=float(angle_min + angle_inc * (B - 1)),
            angle_increment=float(angle_inc),
            time_increment=float(c.time_increment),
            scan_time=float(c.scan_time),
            range_min=float(c.range_min),
            range_max=float(c.range_max),
            ranges=ranges32[k],
            intensities=empty32,
        )
        w.write("/scan", rk, scan)
        if c.labels is not None:
            labels = T["std_msgs/msg/Int16MultiArray"](layout=layout, data=np.asarray(c.labels[k], dtype=np.int16))
            w.write("/scan_labels", rk, labels)
        if c.odom_poses is not None:
            pose = c.odom_poses[k]
            prev = c.odom_poses[k - 1] if k else pose
            dt = tk - float(t[k - 1]) if k else 0.0
            twist = _twist(prev, pose, dt)
            cov = None if c.odom_covariance is None else c.odom_covariance[k]
            w.write("/odom", rk, m.odometry(tk, ODOM_FRAME, BASE_FRAME, pose, cov, twist, k))
            tf = m.transform(tk, ODOM_FRAME, BASE_FRAME, pose[0], pose[1], pose[2])
            w.write("/tf", rk, T["tf2_msgs/msg/TFMessage"](transforms=[tf]))
        if c.truth_poses is not None:
            w.write("/ground_truth", rk, m.odometry(tk, MAP_FRAME, BASE_FRAME, c.truth_poses[k], None, (0, 0, 0), k))
        if c.mover_positions is not None:
            markers = [
                _marker(m, Marker, tk, j, shape, mover_pos[k, j], heads[k, j], scale, color)
                for j in range(mover_pos.shape[1])
            ]
            w.write("/movers", rk, T["visualization_msgs/msg/MarkerArray"](markers=markers))


def _marker(m: _Messages, Marker: Any, t: float, j: int, shape: int, xy, heading: float, scale, color) -> Any:
    """A mover's marker: its shape, 1.7 m tall, standing on the floor of the map frame."""
    T = m.t
    fields: dict[str, Any] = dict(
        header=m.header(t, MAP_FRAME),
        ns="movers",
        id=j,
        type=shape,
        action=Marker.ADD,
        pose=m.pose(xy[0], xy[1], heading, 0.85),
        scale=scale,
        color=color,
        lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),
        frame_locked=False,
        points=[],
        colors=[],
        text="",
        mesh_resource="",
        mesh_use_embedded_materials=False,
    )
    if not m.ros1:  # ROS 2 markers also carry a texture and a mesh file
        empty = np.zeros(0, dtype=np.uint8)
        fields["texture_resource"] = ""
        fields["texture"] = T["sensor_msgs/msg/CompressedImage"](header=m.header(t, ""), format="", data=empty)
        fields["uv_coordinates"] = []
        fields["mesh_file"] = T["visualization_msgs/msg/MeshFile"](filename="", data=empty)
    return Marker(**fields)


def _twist(prev: NDArray[np.float64], pose: NDArray[np.float64], dt: float) -> tuple[float, float, float]:
    """The body-frame velocity from ``prev`` to ``pose`` over ``dt`` seconds (zero for ``dt <= 0``)."""
    if dt <= 0.0:
        return 0.0, 0.0, 0.0
    c, s = math.cos(prev[2]), math.sin(prev[2])
    dx, dy = pose[0] - prev[0], pose[1] - prev[1]
    dth = math.atan2(math.sin(pose[2] - prev[2]), math.cos(pose[2] - prev[2]))
    return (c * dx + s * dy) / dt, (-s * dx + c * dy) / dt, dth / dt


def _replace(tmp: Path, final: Path) -> None:
    """Move the finished bag ``tmp`` to ``final``, replacing an earlier bag there (never another folder)."""
    if final.is_dir():
        if not (final / "metadata.yaml").is_file() and any(final.iterdir()):
            raise OutputError(f"{final}: a folder that is not a ROS 2 bag is in the way; choose another --bag")
        old = final.with_name(f".{final.name}.old-{os.getpid()}")
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)


def check_bag_path(path: str | Path, fmt: str) -> Path:
    """``path`` as a bag of format ``fmt`` can be named (a ConfigError says why not), before any work is done."""
    final = Path(path)
    if fmt not in BAG_FORMATS:
        raise ConfigError(f"bag format {fmt!r}: choose one of {', '.join(BAG_FORMATS)}")
    if fmt == "ros1" and final.suffix != ".bag":
        raise ConfigError(f"{final}: a ROS 1 bag is one file; give a name ending in .bag")
    if fmt != "mcap" and final.suffix == ".mcap":
        raise ConfigError(f"{final}: a name ending in .mcap is a plain MCAP file; use --bag-format mcap")
    if final.is_dir() and not (final / "metadata.yaml").is_file() and any(final.iterdir()):
        raise ConfigError(f"{final}: a folder that is not a ROS 2 bag is in the way; choose another --bag")
    return final


def write_bag(path: str | Path, content: BagContent, fmt: str = DEFAULT_BAG_FORMAT) -> Path:
    """Write ``content`` as a bag at ``path`` (see the module docstring), atomically.

    Parameters
    ----------
    path : str or Path
        The bag: a folder for ``mcap`` and ``ros2-sqlite3`` (for ``mcap``, a name ending in
        ``.mcap`` gets one plain MCAP file instead), a file ending in ``.bag`` for ``ros1``.
    content : BagContent
        The run.
    fmt : str
        One of :data:`BAG_FORMATS`.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    ConfigError
        An unknown format, a ROS 1 name without ``.bag``, or content whose shapes disagree.
    OutputError
        The destination cannot be written.
    """
    final = check_bag_path(path, fmt)
    _check(content)
    plain_mcap = fmt == "mcap" and final.suffix == ".mcap"
    parent = final.parent if str(final.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        work = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=parent))
    except OSError as exc:
        raise OutputError(f"{final}: cannot write here ({exc.strerror}); choose another --bag") from None
    try:
        inner = work / (final.stem if plain_mcap else final.name)
        m = _Messages(ros1=fmt == "ros1")
        try:
            with _Writer(inner, fmt, m) as w:
                _write_messages(w, m, content)
        except OSError as exc:
            raise OutputError(f"{final}: cannot write the bag ({exc.strerror}); check free disk space") from None
        if plain_mcap:
            files = list(inner.glob("*.mcap"))
            if len(files) != 1:
                raise OutputError(f"{final}: the MCAP writer made {len(files)} files, expected 1")
            inner = files[0]
        try:
            _replace(inner, final)
        except OSError as exc:
            raise OutputError(f"{final}: cannot write the bag ({exc.strerror}); check free disk space") from None
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return final
