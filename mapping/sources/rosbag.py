"""Read 2D laser scans and odometry from ROS bags into a :class:`~mapping.sources.logreader.LidarLog`.

Formats (all through ``rosbags``, pure Python, no ROS install): ROS 1 ``.bag`` files, ROS 2 bag
folders (a ``metadata.yaml`` beside sqlite3 ``.db3`` or ``.mcap`` storage) and plain ``.mcap`` or
``.db3`` files. :func:`is_bag` tells a bag path from a CARMEN log.

Messages read
-------------
- Scans: ``sensor_msgs/LaserScan``, or the first echo of each beam of ``sensor_msgs/MultiEchoLaserScan``.
  With one scan topic in the bag it is used; with several, ``scan_topic`` must name one.
- Motion (the robot's odometry, ``odom -> base``): the ``tf2_msgs/TFMessage`` transforms on ``/tf``
  from ``odom_frame`` to the frame the laser hangs below; else the one ``nav_msgs/Odometry`` topic.
  ``odom_topic`` picks an Odometry topic explicitly. Without either, the log has no odometry.
- Mount (``base -> laser``): the chain of ``/tf_static`` transforms from the base frame down to
  the scan's ``header.frame_id``.

Conventions
-----------
- Times are the messages' header stamps (seconds), never the bag's receive times. Scans are kept
  in the bag's order (the order a player delivers them); the odometry is interpolated at each
  scan's stamp (linear in x, y and unwrapped heading). Scans stamped outside the odometry's time
  span are dropped (logged).
- Ranges outside ``range_min .. range_max``, ``<= 0``, NaN or inf are no returns (NaN), as are
  readings at or beyond ``max_range`` when one is given.
- Beam angles are counter-clockwise in the laser's upright 2D frame, ascending: a negative
  ``angle_increment`` is reordered, and a laser mounted upside down (its z axis pointing down in
  the base frame) has its angles negated. A laser tilted out of the plane is refused.
- The laser's mount is carried, not folded into the beams: ``Scans.angles`` stay the scanner's
  own fixed beam layout, ``Scans.poses`` are the laser's poses ``odom->base (+) mount`` (as a
  CARMEN ``FLASER`` line carries the laser pose), ``Scans.odom_poses`` the base poses, and
  ``LidarLog.mount`` the laser's ``(x, y, theta)`` in the base frame, so that a trajectory estimated
  for the laser is the base's after ``(+) mount^-1`` (:func:`base_poses`). Converting each beam
  to a range and angle about the base origin instead would give every scan its own angles and,
  for a laser off the centre, rays that no longer start at one point.
- Deskew: when ``time_increment`` is not zero, beam ``i`` was measured at
  ``stamp + i * time_increment``; each return is moved into the laser's frame at the stamp with
  the odometry interpolated over the sweep, ``q_i = L(t_0)^-1 L(t_i) p_i`` (the motion
  compensation of a rotating scanner, e.g. Zhang and Singh, LOAM, RSS 2014, sec. V-A), and the
  scan is resampled at its own beam angles: each beam's ray is cut with the segment joining the
  two moved returns on either side of it (exact on a flat surface), or takes the nearer return
  across a range jump, so ``Scans.angles`` stay one layout for all scans.

Any failure of the bag library while opening or reading (a truncated or corrupt file) is a
:class:`~mapping.core.errors.DataFormatError`: one line naming the bag.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapping.core.errors import DataFormatError, EuclidSlamError
from mapping.core.se2 import compose, relative, wrap_angle
from mapping.sources.logreader import LidarLog, Scans, Trajectory

__all__ = [
    "DEFAULT_ODOM_FRAME",
    "LASER_TYPES",
    "ODOMETRY_TYPE",
    "TF_TYPE",
    "bag_format",
    "base_poses",
    "is_bag",
    "occupancy_from_message",
    "read_bag",
    "yaw_from_quaternion",
]

log = logging.getLogger(__name__)

DEFAULT_ODOM_FRAME = "odom"
LASER_TYPES = ("sensor_msgs/msg/LaserScan", "sensor_msgs/msg/MultiEchoLaserScan")
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
TF_TYPE = "tf2_msgs/msg/TFMessage"
_BAG_SUFFIXES = (".bag", ".mcap", ".db3")
_RANGE_JUMP_M = 0.1  # deskew resampling: neighbours further apart in range (m, or 5 %) are not one surface
_RANGE_JUMP_FRAC = 0.05


def is_bag(path: str | Path) -> bool:
    """Whether ``path`` names a ROS bag: a folder with ``metadata.yaml`` or .mcap/.db3 files, or such a file."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file() or any(f.suffix in (".mcap", ".db3") for f in p.iterdir())
    return p.suffix.lower() in _BAG_SUFFIXES


def bag_format(path: str | Path) -> str:
    """``ros1``, ``ros2-mcap``, ``ros2-sqlite3`` or ``mcap`` (a plain MCAP file) for a bag path."""
    p = Path(path)
    if p.is_dir():
        return "ros2-mcap" if any(p.glob("*.mcap")) else "ros2-sqlite3"
    return {".bag": "ros1", ".mcap": "mcap", ".db3": "ros2-sqlite3"}.get(p.suffix.lower(), "unknown")


def yaw_from_quaternion(x: Any, y: Any, z: Any, w: Any) -> NDArray[np.float64]:
    """The heading (rotation about z) of unit quaternions: ``atan2(2 (w z + x y), 1 - 2 (y^2 + z^2))``."""
    x, y, z, w = (np.asarray(v, dtype=np.float64) for v in (x, y, z, w))
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _rotation(q: tuple[float, float, float, float]) -> NDArray[np.float64]:
    """The rotation matrix of a quaternion ``(x, y, z, w)`` (normalised first)."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / (np.linalg.norm(q) or 1.0)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def base_poses(laser_poses: NDArray[np.float64], mount: NDArray[np.float64]) -> NDArray[np.float64]:
    """The base's poses from the laser's: ``laser (+) mount^-1``, with ``mount`` the laser's pose in the base frame."""
    mount = np.asarray(mount, dtype=np.float64)
    if not np.any(mount):
        return np.asarray(laser_poses, dtype=np.float64)
    inverse = relative(mount, np.zeros(3))
    return compose(laser_poses, np.broadcast_to(inverse, np.shape(laser_poses)))


@dataclass
class _RawScan:
    stamp: float
    frame: str
    angle_min: float
    angle_increment: float
    time_increment: float
    range_min: float
    range_max: float
    ranges: NDArray[np.float64]


@dataclass
class _Edge:
    """The transforms of one TF edge ``parent -> child``: times and 3D poses (translation, quaternion)."""

    parent: str
    times: list[float]
    values: list[tuple[float, ...]]


def _stamp(header: Any) -> float:
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


def _first_echo(msg: Any) -> NDArray[np.float64]:
    return np.array([e.echoes[0] if len(e.echoes) else np.nan for e in msg.ranges], dtype=np.float64)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or exc.__class__.__name__
    return text if len(text) <= 160 else text[:157] + "..."


def _open(path: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    return AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))


def _choose_scan_topic(connections, scan_topic: str | None, path: Path) -> tuple[str, str]:
    scans = sorted({(c.topic, c.msgtype) for c in connections if c.msgtype in LASER_TYPES})
    if scan_topic is not None:
        match = [s for s in scans if s[0] == scan_topic]
        if not match:
            have = ", ".join(t for t, _ in scans) or "none"
            raise DataFormatError(f"{path}: no LaserScan topic {scan_topic!r} in the bag (scan topics: {have})")
        return match[0]
    if not scans:
        topics = ", ".join(sorted({f"{c.topic} ({c.msgtype})" for c in connections})) or "none"
        raise DataFormatError(
            f"{path}: the bag holds no sensor_msgs/LaserScan or MultiEchoLaserScan topic (topics: {topics})"
        )
    if len(scans) > 1:
        raise DataFormatError(
            f"{path}: the bag holds {len(scans)} scan topics ({', '.join(t for t, _ in scans)}); "
            "choose one with --scan-topic"
        )
    return scans[0]


def _read_messages(path: Path, scan_topic: str | None, odom_topic: str | None, odom_frame: str):
    """The scan messages, the TF edges and, when the motion is not on ``/tf``, one Odometry topic.

    The Odometry messages are read in a second pass, and only when the ``/tf`` transforms do not
    give ``odom_frame -> base`` (or ``odom_topic`` asks for them): most bags carry the same motion
    twice and the first pass costs half as much without them.
    """
    scans: list[_RawScan] = []
    dynamic: dict[str, _Edge] = {}
    static: dict[str, tuple[str, tuple[float, ...]]] = {}
    with _open(path) as reader:
        topic, msgtype = _choose_scan_topic(reader.connections, scan_topic, path)
        odom_topics = sorted({c.topic for c in reader.connections if c.msgtype == ODOMETRY_TYPE})
        if odom_topic is not None and odom_topic not in odom_topics:
            raise DataFormatError(
                f"{path}: no nav_msgs/Odometry topic {odom_topic!r} in the bag "
                f"(Odometry topics: {', '.join(odom_topics) or 'none'})"
            )
        wanted = [
            c
            for c in reader.connections
            if c.topic == topic or (c.msgtype == TF_TYPE and c.topic in ("/tf", "/tf_static"))
        ]
        multi = msgtype.endswith("MultiEchoLaserScan")
        for conn, _t, raw in reader.messages(connections=wanted):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == topic:
                ranges = _first_echo(msg) if multi else np.asarray(msg.ranges, dtype=np.float64)
                scans.append(
                    _RawScan(
                        _stamp(msg.header),
                        msg.header.frame_id.lstrip("/"),
                        float(msg.angle_min),
                        float(msg.angle_increment),
                        float(msg.time_increment),
                        float(msg.range_min),
                        float(msg.range_max),
                        ranges,
                    )
                )
            else:
                for tf in msg.transforms:
                    t, r = tf.transform.translation, tf.transform.rotation
                    child, parent = tf.child_frame_id.lstrip("/"), tf.header.frame_id.lstrip("/")
                    value = (t.x, t.y, t.z, r.x, r.y, r.z, r.w)
                    if conn.topic == "/tf_static":
                        static[child] = (parent, value)
                    else:
                        edge = dynamic.setdefault(child, _Edge(parent, [], []))
                        edge.times.append(_stamp(tf.header))
                        edge.values.append(value)
        laser = scans[0].frame if scans else ""
        chain = _static_chain(laser, static)
        top = chain[-1][0]
        tf_motion = odom_topic is None and top in dynamic and dynamic[top].parent == odom_frame
        odometry: dict[str, tuple[list[float], NDArray[np.float64], str]] = {}
        if not tf_motion and (odom_topic is not None or len(odom_topics) == 1):
            chosen = odom_topic if odom_topic is not None else odom_topics[0]
            times: list[float] = []
            values: list[tuple[float, ...]] = []
            child = ""
            conns = [c for c in reader.connections if c.topic == chosen]
            for conn, _t, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                p, q = msg.pose.pose.position, msg.pose.pose.orientation
                times.append(_stamp(msg.header))
                values.append((p.x, p.y, q.x, q.y, q.z, q.w))
                child = msg.child_frame_id.lstrip("/")
            v = np.asarray(values, dtype=np.float64).reshape(-1, 6)
            poses = np.column_stack([v[:, 0], v[:, 1], yaw_from_quaternion(v[:, 2], v[:, 3], v[:, 4], v[:, 5])])
            odometry[chosen] = (times, poses, child)
        else:
            odometry = {name: ([], np.zeros((0, 3)), "") for name in odom_topics}  # named in messages only
    return topic, msgtype, scans, odometry, dynamic, static


def _static_chain(laser: str, static: dict[str, tuple[str, tuple[float, ...]]]) -> list[tuple[str, NDArray]]:
    """``[(frame, T_frame_laser)]`` from the laser up its ``/tf_static`` parents (4x4 transforms)."""
    chain = [(laser, np.eye(4))]
    seen = {laser}
    frame, T = laser, np.eye(4)
    while frame in static:
        parent, v = static[frame]
        if parent in seen:
            break
        E = np.eye(4)
        E[:3, :3] = _rotation(v[3:7])
        E[:3, 3] = v[:3]
        T = E @ T
        frame = parent
        seen.add(frame)
        chain.append((frame, T))
    return chain


def _mount_2d(T: NDArray[np.float64], laser: str, path: Path) -> tuple[NDArray[np.float64], float]:
    """The laser's planar pose in the base frame and the sign of its beam angles (-1: upside down)."""
    z = float(T[2, 2])
    if abs(z) < math.cos(math.radians(5.0)):
        raise DataFormatError(
            f"{path}: the laser frame {laser!r} is tilted {math.degrees(math.acos(min(1.0, abs(z)))):.1f} deg out "
            "of the base's plane in /tf_static; a 2D mapper needs a level laser"
        )
    return np.array([T[0, 3], T[1, 3], math.atan2(T[1, 0], T[0, 0])]), (1.0 if z > 0 else -1.0)


def _sorted_track(times: list[float], poses: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    """Samples sorted by time, the last of equal stamps kept."""
    t = np.asarray(times, dtype=np.float64)
    x = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    order = np.argsort(t, kind="stable")
    t, x = t[order], x[order]
    keep = np.append(t[1:] != t[:-1], True)
    return t[keep], x[keep].copy()


def _interpolate(t: NDArray, x: NDArray, at: NDArray) -> NDArray[np.float64]:
    """Linear interpolation of the track ``(t, x)`` at times ``at`` (inside its span); a sample time gives the sample.

    Positions are interpolated linearly and the heading along the shorter turn between the two
    samples, so samples must be closer in time than half a turn of the robot.
    """
    at = np.asarray(at, dtype=np.float64)
    if len(t) == 1:
        return np.broadcast_to(x[0], (*at.shape, 3)).copy()
    i = np.clip(np.searchsorted(t, at, side="right") - 1, 0, len(t) - 2)
    w = ((at - t[i]) / (t[i + 1] - t[i]))[..., None]
    step = x[i + 1] - x[i]
    step[..., 2] = wrap_angle(step[..., 2])  # the heading turns the short way between samples
    out = x[i] + w * step
    for j in (i, i + 1):  # a sample's own time gives the sample, bit for bit
        exact = at == t[j]
        out[exact] = x[j[exact]]
    theta = out[..., 2]
    out[..., 2] = np.where(np.abs(theta) <= math.pi, theta, wrap_angle(theta))  # headings in range stay as they are
    return out


def _motion(odometry, dynamic, static, laser: str, odom_topic, odom_frame: str, path: Path):
    """The base frame's odometry track, the laser's 2D mount and angle sign, and where the motion came from."""
    chain = _static_chain(laser, static)
    frames = [f for f, _ in chain]
    top = frames[-1]
    use_tf = odom_topic is None and top in dynamic and dynamic[top].parent == odom_frame
    if not use_tf and odom_topic is None and top in dynamic and len(odometry) != 1:
        raise DataFormatError(
            f"{path}: the laser's base frame {top!r} moves relative to {dynamic[top].parent!r} in /tf, not "
            f"{odom_frame!r}; name the odometry frame with --odom-frame {dynamic[top].parent}"
        )
    if use_tf:
        edge = dynamic[top]
        v = np.asarray(edge.values)
        poses = np.column_stack([v[:, 0], v[:, 1], yaw_from_quaternion(v[:, 3], v[:, 4], v[:, 5], v[:, 6])])
        mount, sign = _mount_2d(chain[-1][1], laser, path)
        return _sorted_track(edge.times, poses), mount, sign, f"/tf {odom_frame} -> {top}"
    if odom_topic is None:
        if len(odometry) > 1:
            raise DataFormatError(
                f"{path}: the bag holds {len(odometry)} Odometry topics ({', '.join(sorted(odometry))}) and no "
                f"/tf {odom_frame} -> base; choose one with --odom-topic (or the TF frame with --odom-frame)"
            )
        odom_topic = next(iter(odometry), None)
    if odom_topic is None:
        mount, sign = _mount_2d(chain[-1][1], laser, path)
        return None, mount, sign, "none"
    times, poses, child = odometry[odom_topic]
    if child in frames:
        T = chain[frames.index(child)][1]
    else:
        if child and child != laser:
            log.warning(
                "%s: the laser frame %r is not below the odometry's frame %r in /tf_static; "
                "taking the laser at the odometry frame's origin",
                path,
                laser,
                child,
            )
        T = np.eye(4)
    mount, sign = _mount_2d(T, laser, path)
    return _sorted_track(times, np.asarray(poses)), mount, sign, odom_topic


def _layout(scans: list[_RawScan], sign: float, path: Path) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """The ascending beam angles in the upright laser frame and the order that puts the ranges in it."""
    first = scans[0]
    n = first.ranges.shape[0]
    for k, s in enumerate(scans):
        if (s.ranges.shape[0], s.angle_min, s.angle_increment) != (n, first.angle_min, first.angle_increment):
            raise DataFormatError(
                f"{path}: scan {k} has {s.ranges.shape[0]} beams from {s.angle_min} rad by {s.angle_increment} rad, "
                f"scan 0 {n} from {first.angle_min} by {first.angle_increment}; one bag must hold one beam layout"
            )
    if n < 1 or not (math.isfinite(first.angle_min) and math.isfinite(first.angle_increment)):
        raise DataFormatError(f"{path}: the scans have no beams or a non-finite angle layout")
    if first.angle_increment == 0.0 and n > 1:
        raise DataFormatError(f"{path}: the scans' angle_increment is 0; the beam angles are unknown")
    angles = sign * (first.angle_min + first.angle_increment * np.arange(n, dtype=np.float64))
    order = np.argsort(angles, kind="stable")
    return angles[order], order


def _no_returns(s: _RawScan, max_range: float | None) -> NDArray[np.float64]:
    r = s.ranges.copy()
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(r) | (r < s.range_min) | (r > s.range_max) | (r <= 0.0)
        if max_range is not None:
            bad |= r >= max_range
    r[bad] = np.nan
    return r


def _deskew(
    r: NDArray[np.float64],
    angles: NDArray[np.float64],
    beam_times: NDArray[np.float64],
    track: tuple[NDArray, NDArray],
    mount: NDArray[np.float64],
    stamp: float,
) -> NDArray[np.float64]:
    """Move each return into the laser frame at ``stamp`` and resample at ``angles`` (see the module docstring)."""
    t, x = track
    at = np.clip(beam_times, t[0], t[-1])
    L0 = compose(_interpolate(t, x, np.array([np.clip(stamp, t[0], t[-1])]))[0], mount)
    Li = compose(_interpolate(t, x, at), np.broadcast_to(mount, (len(at), 3)))
    D = relative(np.broadcast_to(L0, Li.shape), Li)  # each beam's laser pose in the frame at the stamp
    c, s = np.cos(D[:, 2] + angles), np.sin(D[:, 2] + angles)
    ok = np.isfinite(r)
    qx = D[:, 0] + np.where(ok, r, 1.0) * c
    qy = D[:, 1] + np.where(ok, r, 1.0) * s
    phi = np.where(ok, np.arctan2(qy, qx), angles + D[:, 2])
    rho = np.where(ok, np.hypot(qx, qy), np.nan)
    order = np.argsort(phi, kind="stable")
    phi, rho, qx, qy = phi[order], rho[order], qx[order], qy[order]
    j = np.clip(np.searchsorted(phi, angles), 1, len(phi) - 1)
    lo, hi = j - 1, j
    near = np.where(np.abs(angles - phi[lo]) <= np.abs(phi[hi] - angles), lo, hi)
    out = rho[near]
    # between two returns of one surface: where the beam's ray crosses the segment joining them,
    # rho = (q_lo x d) / (u x d) with d = q_hi - q_lo and u the beam's direction (exact on a wall)
    both = np.isfinite(rho[lo]) & np.isfinite(rho[hi])
    jump = np.abs(rho[hi] - rho[lo]) > np.maximum(_RANGE_JUMP_M, _RANGE_JUMP_FRAC * np.fmin(rho[lo], rho[hi]))
    inside = (phi[lo] <= angles) & (angles <= phi[hi])
    dx, dy = qx[hi] - qx[lo], qy[hi] - qy[lo]
    ux, uy = np.cos(angles), np.sin(angles)
    den = ux * dy - uy * dx
    with np.errstate(divide="ignore", invalid="ignore"):
        cross = (qx[lo] * dy - qy[lo] * dx) / den
    blend = both & ~jump & inside & (np.abs(den) > 1e-12) & (cross > 0)
    out[blend] = cross[blend]
    return out


def read_bag(
    path: str | Path,
    scan_topic: str | None = None,
    odom_topic: str | None = None,
    odom_frame: str = DEFAULT_ODOM_FRAME,
    max_range: float | None = None,
    need_odometry: bool = True,
) -> LidarLog:
    """Read a ROS 1 bag, a ROS 2 bag folder or a plain MCAP/sqlite3 file (see the module docstring).

    Parameters
    ----------
    path : str or Path
        The bag.
    scan_topic : str, optional
        The LaserScan (or MultiEchoLaserScan) topic; needed when the bag holds several.
    odom_topic : str, optional
        A nav_msgs/Odometry topic to take the motion from, instead of ``/tf``.
    odom_frame : str
        The odometry frame of the ``/tf`` transforms ``odom_frame -> base``.
    max_range : float, optional
        Readings at or beyond this range (m) are no returns, besides those outside the message's
        ``range_min .. range_max``.
    need_odometry : bool
        Raise a :class:`DataFormatError` when the bag holds no odometry.

    Returns
    -------
    LidarLog
        ``format`` from :func:`bag_format`; ``scans.kind`` the message type name; ``odometry`` the
        base's odometry samples (empty without odometry, when ``scans.poses`` are zeros);
        ``params`` the topics and frames used.
    """
    path = Path(path)
    if not path.exists():
        raise DataFormatError(f"{path}: no such bag; check the path")
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        raise DataFormatError(
            f"{path}: a ROS 2 bag folder without its metadata.yaml; pass the .mcap or .db3 file inside it instead"
        )
    try:
        topic, msgtype, raw, odometry, dynamic, static = _read_messages(path, scan_topic, odom_topic, odom_frame)
    except EuclidSlamError:
        raise
    except Exception as exc:  # the bag library's errors for damaged files are of many kinds
        raise DataFormatError(
            f"{path}: cannot read the bag ({exc.__class__.__name__}: {_one_line(exc)}); "
            "check that it is complete (a bag still being recorded, or cut short, cannot be read)"
        ) from None
    if not raw:
        raise DataFormatError(f"{path}: the scan topic {topic} holds no message")
    frames = sorted({s.frame for s in raw})
    if len(frames) > 1:
        raise DataFormatError(f"{path}: the scans on {topic} come from several frames ({', '.join(frames)})")
    laser = frames[0]
    track, mount, sign, source = _motion(odometry, dynamic, static, laser, odom_topic, odom_frame, path)
    if track is None and need_odometry:
        raise DataFormatError(
            f"{path}: the bag holds no odometry (no nav_msgs/Odometry topic, no /tf {odom_frame} -> base); "
            "map it with --odometry none or kiss-icp, or name the odometry with --odom-topic / --odom-frame"
        )
    angles, order = _layout(raw, sign, path)
    stamps = np.array([s.stamp for s in raw])
    keep = np.ones(len(raw), dtype=bool)
    if track is not None:
        t = track[0]
        keep = (stamps >= t[0]) & (stamps <= t[-1])
        if not keep.any():
            raise DataFormatError(
                f"{path}: no scan is stamped within the odometry's time span ({t[0]:.3f} .. {t[-1]:.3f} s, "
                f"{source}); map it with --odometry none"
            )
        if not keep.all():
            log.info("%s: %d scans outside the odometry's time span dropped", path, int((~keep).sum()))
    ranges = np.empty((int(keep.sum()), angles.shape[0]))
    deskewed = 0
    for row, k in enumerate(np.flatnonzero(keep)):
        s = raw[k]
        r = _no_returns(s, max_range)
        if track is not None and s.time_increment != 0.0:
            beam_times = s.stamp + s.time_increment * np.arange(r.shape[0], dtype=np.float64)
            r = _deskew(r[order], angles, beam_times[order], track, mount, s.stamp)
            deskewed += 1
        else:
            r = r[order]
        ranges[row] = r
    times = stamps[keep]
    if track is not None:
        base = _interpolate(track[0], track[1], times)
        laser_poses = compose(base, np.broadcast_to(mount, base.shape))
        odometry_log = Trajectory(times=track[0], poses=track[1])
    else:
        base = laser_poses = np.zeros((len(times), 3))
        odometry_log = Trajectory(times=np.zeros(0), poses=np.zeros((0, 3)))
    scans = Scans(
        times=times,
        ranges=ranges,
        angles=angles,
        poses=laser_poses,
        odom_poses=base,
        max_range=float(max_range if max_range is not None else raw[0].range_max),
        kind=msgtype.rsplit("/", 1)[-1],
    )
    params = {
        "scan_topic": topic,
        "laser_frame": laser,
        "odometry": source,
        "mount": f"{mount[0]:g} {mount[1]:g} {mount[2]:g}" + (" upside-down" if sign < 0 else ""),
        "deskewed_scans": str(deskewed),
    }
    log.info(
        "%s: %d %s scans of %d beams on %s, odometry from %s, mount %s, %d deskewed",
        path,
        len(scans),
        scans.kind,
        angles.shape[0],
        topic,
        source,
        params["mount"],
        deskewed,
    )
    return LidarLog(
        path=path,
        format=bag_format(path),
        scans=scans,
        odometry=odometry_log,
        reference=None,
        skipped=0,
        params=params,
        mount=mount,
    )


def occupancy_from_message(msg: Any) -> tuple[NDArray[np.int8], float, tuple[float, float, float]]:
    """A ``nav_msgs/OccupancyGrid`` as ``(occupancy (H, W) int8, resolution, origin)``, row 0 at the bottom.

    The values stay the message's (0 free, 100 occupied, -1 unknown; intermediate values as they
    are), which are :class:`floorplans.floorplan.Floorplan`'s conventions.
    """
    info = msg.info
    data = np.asarray(msg.data, dtype=np.int8).reshape(int(info.height), int(info.width))
    o, q = info.origin.position, info.origin.orientation
    yaw = float(yaw_from_quaternion(q.x, q.y, q.z, q.w))
    return data, float(info.resolution), (float(o.x), float(o.y), yaw)
