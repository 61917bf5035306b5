"""Readers for real 2D laser logs: CARMEN logs and GMapping ``.gfs`` files (an I/O module).

Also the Freiburg relation files of the real-log evaluation (:func:`read_relations`; TUM
trajectories are read by :func:`mapping.outputs.export.read_tum`), and :func:`write_carmen`, which writes a
synthetic CARMEN log (used by the tests).

Records read
------------
CARMEN (Montemerlo, Roy and Thrun, CARMEN toolkit, ``logger/readlog.c``):

- ``ODOM x y theta tv rv accel ipc_timestamp ipc_hostname logger_timestamp``
- ``FLASER`` / ``RLASER n r_1 .. r_n x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname
  logger_timestamp``: ``x y theta`` is the laser's pose, ``odom_*`` the robot's.
- ``ROBOTLASER1 laser_type start_angle fov angular_res max_range accuracy remission_mode n r_1..r_n
  n_rem rem_1..rem_k laser_x laser_y laser_theta robot_x robot_y robot_theta laser_tv laser_rv
  forward_safety_dist side_safety_dist turn_axis ipc_timestamp ipc_hostname logger_timestamp``
- ``PARAM name value`` sets the beam layout and maximum range (below); ``NEFF`` and every other
  record are ignored. Times are the logger timestamps (the last field).

GMapping ``.gfs`` output (a file holding ``LASER_READING`` or ``SM_UPDATE`` records):

- ``ODOM x y theta t`` (the raw odometry)
- ``LASER_READING n r_1..r_n x y theta t`` (the raw odometry pose of the scan)
- ``SM_UPDATE N (x y theta logweight) x N``: GMapping's particles after scan matching. The one
  with the highest log weight is kept, at the time of the scan before it, as the ``reference``
  trajectory: GMapping's estimate, in GMapping's own frame, not ground truth.
- ``PARAM maxrange`` sets the maximum range; ``ODO_UPDATE``, ``FRAME``, ``RESAMPLE``, ``NEFF`` and
  other records are ignored.

Conventions
-----------
- Beam angles (robot frame, counter-clockwise, radians): ``ROBOTLASER1`` gives its own
  ``start_angle + i * angular_res``. For the old records (``FLASER``, ``RLASER``,
  ``LASER_READING``) CARMEN's ``readlog.c`` is followed: the scan starts at ``-fov / 2`` with
  ``fov = 180 deg`` and steps by ``carmen_laser_guess_angle_increment(n)``: 1 deg for 180 or 181
  beams, 0.5 deg for 360 or 361, 0.25 deg for 400 or 401, else ``fov / (n - 1)``. So a 180-beam
  FLASER covers -90 .. +89 deg (a SICK LMS's 181 beams with the last one dropped) and a 361-beam
  scan -90 .. +90 deg. ``PARAM laser_front_laser_fov`` / ``laser_front_laser_resolution`` (degrees;
  ``laser_rear_*`` for RLASER) override the field of view and the step.
- No returns: a reading ``>= max_range``, ``<= 0`` or not finite becomes NaN. ``max_range`` is, in
  order: the ``max_range`` argument, the ROBOTLASER1 field, ``PARAM robot_front_laser_max``
  (``robot_rear_laser_max`` for RLASER, ``maxrange`` in a .gfs), else 80 m (CARMEN's default
  ``maximum_range``). The Intel and CSAIL lasers report no return as 81.83 m and 81.91 m.
- One laser per log: the scans come from the first laser record kind in the file (``FLASER``,
  ``RLASER``, ``ROBOTLASER1`` or ``LASER_READING``); the others are counted in
  :attr:`LidarLog.ignored`. All its scans must have the beam count (and, for ROBOTLASER1, the angle
  layout) of its first scan: a scan that differs is a malformed line.
- Records are kept in file order (the Intel log has a few ODOM lines out of time order);
  consumers that need sorted times sort them (:func:`mapping.evaluation.relations.relations_error` does).

Malformed lines raise :class:`~mapping.core.errors.DataFormatError` naming the file and the line
number, or with ``lenient=True`` are skipped and counted in :attr:`LidarLog.skipped`.
"""

from __future__ import annotations

import gzip
import logging
import math
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapping.core.errors import ConfigError, DataFormatError
from mapping.core.fileio import atomic_write
from mapping.evaluation.relations import Relations

__all__ = [
    "DEFAULT_MAX_RANGE",
    "LidarLog",
    "Scans",
    "Trajectory",
    "read_log",
    "read_relations",
    "write_carmen",
]

log = logging.getLogger(__name__)

#: CARMEN's ``maximum_range`` for logs that do not state one (``readlog.c``), metres.
DEFAULT_MAX_RANGE = 80.0

_LASERS = ("FLASER", "RLASER", "ROBOTLASER1", "LASER_READING")
_GFS_MARKERS = ("LASER_READING", "SM_UPDATE")
_LENIENT_HINT = "fix or delete the line, or read the log leniently (lenient=True) to skip it"


@dataclass(frozen=True)
class Trajectory:
    """Timed poses: ``times (T,)`` seconds, ``poses (T, 3)`` ``(x, y, theta)`` metres, radians."""

    times: NDArray[np.float64]
    poses: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.times.shape[0])


@dataclass(frozen=True)
class Scans:
    """The scans of one laser.

    ``times (S,)`` seconds; ``ranges (S, B)`` metres with NaN for no return; ``angles (B,)``
    radians in the robot frame; ``poses (S, 3)`` the pose the log attaches to each scan (CARMEN:
    the laser pose ``x y theta``; .gfs: the raw odometry pose); ``odom_poses (S, 3)`` the robot
    or odometry pose the record also carries (CARMEN ``odom_*`` / ``robot_*``; .gfs: the same as
    ``poses``); ``max_range`` the threshold used for no returns, metres.
    """

    times: NDArray[np.float64]
    ranges: NDArray[np.float64]
    angles: NDArray[np.float64]
    poses: NDArray[np.float64]
    odom_poses: NDArray[np.float64]
    max_range: float
    kind: str  # the record kind: FLASER, RLASER, ROBOTLASER1 or LASER_READING

    def __len__(self) -> int:
        return int(self.times.shape[0])


@dataclass(frozen=True)
class LidarLog:
    """A real laser log read by :func:`read_log`."""

    path: Path
    format: str  # "carmen" or "gfs"
    scans: Scans
    odometry: Trajectory  # the ODOM records (the Intel log's are GMapping-corrected poses)
    reference: Trajectory | None  # .gfs: GMapping's best particle per SM_UPDATE; else None
    skipped: int  # malformed lines skipped (lenient mode)
    params: dict[str, str] = field(default_factory=dict)  # PARAM name -> value
    ignored: dict[str, int] = field(default_factory=dict)  # record kind -> lines not used
    # the laser's (x, y, theta) in the robot's base frame; scans.poses are the laser's poses and
    # the base's are scans.poses (+) mount^-1 (a ROS bag's /tf_static mount; zero for CARMEN logs,
    # whose laser poses are mapped as the robot's)
    mount: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))


class _MalformedError(Exception):
    """A line that cannot be parsed (message without file and line)."""


def _floats(tokens: Sequence[str], what: str) -> NDArray[np.float64]:
    try:
        return np.array(tokens, dtype=np.float64)
    except ValueError:
        bad = next((t for t in tokens if not _is_float(t)), "?")
        raise _MalformedError(f"{what}: {bad!r} is not a number") from None


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _count(token: str, what: str, noun: str = "beam count", minimum: int = 1) -> int:
    try:
        n = int(token)
    except ValueError:
        raise _MalformedError(f"{what}: the {noun} {token!r} is not an integer") from None
    if n < minimum:
        raise _MalformedError(f"{what}: the {noun} is {n}, it must be >= {minimum}")
    return n


def _pose(values: NDArray[np.float64], what: str) -> NDArray[np.float64]:
    if not np.all(np.isfinite(values)):
        raise _MalformedError(f"{what}: a pose or time field is not finite")
    return values


@dataclass
class _Scan:
    time: float
    ranges: NDArray[np.float64]
    pose: NDArray[np.float64]
    odom_pose: NDArray[np.float64]
    layout: tuple[float, float, float] | None = None  # ROBOTLASER1 (start, res, max_range)


def _parse_flaser(tok: list[str]) -> _Scan:
    kind = tok[0]
    if len(tok) < 2:
        raise _MalformedError(f"{kind} line has no beam count")
    n = _count(tok[1], kind)
    if len(tok) != 2 + n + 9:
        raise _MalformedError(f"{kind} line has {len(tok)} fields, expected 2 + n + 9 = {2 + n + 9} for n = {n} beams")
    ranges = _floats(tok[2 : 2 + n], kind)
    poses = _pose(_floats(tok[2 + n : 2 + n + 7] + tok[-1:], kind), kind)
    return _Scan(time=float(poses[7]), ranges=ranges, pose=poses[0:3], odom_pose=poses[3:6])


def _parse_robotlaser(tok: list[str]) -> _Scan:
    kind = tok[0]
    if len(tok) < 10:
        raise _MalformedError(f"{kind} line has {len(tok)} fields, too few for its header")
    head = _floats(tok[2:7], kind)  # start_angle fov angular_res max_range accuracy
    n = _count(tok[8], kind)
    if len(tok) < 10 + n:
        raise _MalformedError(f"{kind} line has {len(tok)} fields, too few for n = {n} beams")
    k = _count(tok[9 + n], kind, "remission count", minimum=0)
    expected = 24 + n + k
    if len(tok) != expected:
        raise _MalformedError(
            f"{kind} line has {len(tok)} fields, expected {expected} for n = {n} beams, {k} remissions"
        )
    ranges = _floats(tok[9 : 9 + n], kind)
    tail = _pose(_floats(tok[10 + n + k : 10 + n + k + 6] + tok[-1:], kind), kind)
    start, _fov, res, max_range = (float(v) for v in head[:4])
    if not (math.isfinite(start) and math.isfinite(res) and math.isfinite(max_range)) or max_range <= 0:
        raise _MalformedError(f"{kind}: start angle, resolution and max range must be finite, max range > 0")
    return _Scan(
        time=float(tail[6]), ranges=ranges, pose=tail[0:3], odom_pose=tail[3:6], layout=(start, res, max_range)
    )


def _parse_laser_reading(tok: list[str]) -> _Scan:
    kind = tok[0]
    if len(tok) < 2:
        raise _MalformedError(f"{kind} line has no beam count")
    n = _count(tok[1], kind)
    if len(tok) != 2 + n + 4:
        raise _MalformedError(f"{kind} line has {len(tok)} fields, expected 2 + n + 4 = {2 + n + 4} for n = {n} beams")
    ranges = _floats(tok[2 : 2 + n], kind)
    tail = _pose(_floats(tok[2 + n :], kind), kind)
    return _Scan(time=float(tail[3]), ranges=ranges, pose=tail[0:3], odom_pose=tail[0:3])


def _parse_odom(tok: list[str], gfs: bool) -> tuple[float, NDArray[np.float64]]:
    if gfs:
        if len(tok) != 5:
            raise _MalformedError(f"ODOM line has {len(tok)} fields, expected 5 (ODOM x y theta t) in a .gfs file")
        v = _pose(_floats(tok[1:5], "ODOM"), "ODOM")
        return float(v[3]), v[0:3]
    if len(tok) != 10:
        raise _MalformedError(
            f"ODOM line has {len(tok)} fields, expected 10 (ODOM x y theta tv rv accel ipc_time host logger_time)"
        )
    v = _pose(_floats(tok[1:4] + tok[9:10], "ODOM"), "ODOM")
    return float(v[3]), v[0:3]


def _parse_sm_update(tok: list[str]) -> NDArray[np.float64]:
    if len(tok) < 2:
        raise _MalformedError("SM_UPDATE line has no particle count")
    n = _count(tok[1], "SM_UPDATE")
    if len(tok) != 2 + 4 * n:
        raise _MalformedError(
            f"SM_UPDATE line has {len(tok)} fields, expected 2 + 4 N = {2 + 4 * n} for N = {n} particles"
        )
    particles = _floats(tok[2:], "SM_UPDATE").reshape(n, 4)
    if not np.all(np.isfinite(particles[:, :3])):
        raise _MalformedError("SM_UPDATE: a particle pose is not finite")
    w = np.where(np.isnan(particles[:, 3]), -np.inf, particles[:, 3])
    return particles[int(np.argmax(w)), :3]


def _open_lines(path: Path) -> Iterator[str]:
    try:
        with open(path, "rb") as fh:
            gz = fh.read(2) == b"\x1f\x8b"
        opener = gzip.open if gz else open
        with opener(path, "rt", encoding="utf-8", errors="replace") as fh:
            yield from fh
    except FileNotFoundError:
        raise DataFormatError(f"{path}: no such log file; check the path") from None
    except (OSError, EOFError) as exc:
        raise DataFormatError(f"{path}: cannot read the log ({exc}); check that the file is complete") from None


def read_log(path: str | Path, lenient: bool = False, max_range: float | None = None) -> LidarLog:
    """Read a CARMEN log or a GMapping ``.gfs`` file (plain or gzip-compressed).

    Parameters
    ----------
    path : str or Path
        The log file. Gzip files are recognised by their magic bytes, whatever their name.
    lenient : bool
        Skip malformed lines and count them in :attr:`LidarLog.skipped` instead of raising.
    max_range : float, optional
        Readings at or beyond this range (m) are no returns (NaN). Default: from the log (see the
        module docstring), else :data:`DEFAULT_MAX_RANGE`.

    Returns
    -------
    LidarLog

    Raises
    ------
    DataFormatError
        A malformed line (with the file name and line number) unless ``lenient``; a file that
        cannot be read; a log without any scan.
    """
    path = Path(path)
    if max_range is not None and not (math.isfinite(max_range) and max_range > 0):
        raise ConfigError(f"max_range must be a finite number of metres > 0 (got {max_range!r})")
    lines = list(_open_lines(path))
    gfs = any(line.startswith(_GFS_MARKERS) for line in lines)
    fmt = "gfs" if gfs else "carmen"

    params: dict[str, str] = {}
    ignored: Counter[str] = Counter()
    scans: list[_Scan] = []
    scan_lines: list[int] = []
    odom_t: list[float] = []
    odom_x: list[NDArray[np.float64]] = []
    ref_t: list[float] = []
    ref_x: list[NDArray[np.float64]] = []
    laser: str | None = None
    skipped = 0

    def fail(lineno: int, message: str) -> None:
        nonlocal skipped
        if not lenient:
            raise DataFormatError(f"{path}:{lineno}: {message}; {_LENIENT_HINT}")
        skipped += 1
        log.debug("%s:%d: skipped: %s", path, lineno, message)

    for lineno, line in enumerate(lines, start=1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        kind = tok[0]
        try:
            if kind == "PARAM":
                if len(tok) >= 3:
                    params[tok[1]] = tok[2]
            elif kind == "ODOM":
                t, x = _parse_odom(tok, gfs)
                odom_t.append(t)
                odom_x.append(x)
            elif kind in _LASERS:
                if laser is None:
                    laser = kind
                if kind != laser:
                    ignored[kind] += 1
                    continue
                if kind == "ROBOTLASER1":
                    scan = _parse_robotlaser(tok)
                elif kind == "LASER_READING":
                    scan = _parse_laser_reading(tok)
                else:
                    scan = _parse_flaser(tok)
                if scans and scan.ranges.shape != scans[0].ranges.shape:
                    raise _MalformedError(
                        f"{kind} scan has {scan.ranges.shape[0]} beams but the first scan (line {scan_lines[0]}) "
                        f"has {scans[0].ranges.shape[0]}; one log must hold one beam layout"
                    )
                if scans and scan.layout != scans[0].layout:
                    raise _MalformedError(
                        f"{kind} scan has the angle layout (start, step, max range) {scan.layout} but the first "
                        f"scan (line {scan_lines[0]}) has {scans[0].layout}; one log must hold one beam layout"
                    )
                scans.append(scan)
                scan_lines.append(lineno)
            elif kind == "SM_UPDATE":
                best = _parse_sm_update(tok)
                if scans:  # the particles after matching the latest scan
                    ref_t.append(scans[-1].time)
                    ref_x.append(best)
                else:
                    ignored[kind] += 1
            else:
                ignored[kind] += 1
        except _MalformedError as exc:
            fail(lineno, str(exc))

    if not scans:
        what = "is empty" if not any(line.strip() for line in lines) else "holds no scan"
        hint = "; skipped malformed lines: " + str(skipped) if skipped else ""
        raise DataFormatError(
            f"{path}: the log {what} (no FLASER, RLASER, ROBOTLASER1 or LASER_READING line){hint}; "
            "pass a CARMEN log or a GMapping .gfs file"
        )
    assert laser is not None
    angles, threshold = _layout(laser, scans[0], params, max_range, path)
    ranges = np.stack([s.ranges for s in scans])
    with np.errstate(invalid="ignore"):
        no_return = ~np.isfinite(ranges) | (ranges >= threshold) | (ranges <= 0.0)
    ranges[no_return] = np.nan
    scan_data = Scans(
        times=np.array([s.time for s in scans]),
        ranges=ranges,
        angles=angles,
        poses=np.stack([s.pose for s in scans]),
        odom_poses=np.stack([s.odom_pose for s in scans]),
        max_range=threshold,
        kind=laser,
    )
    odometry = Trajectory(
        times=np.array(odom_t, dtype=np.float64),
        poses=np.array(odom_x, dtype=np.float64).reshape(-1, 3),
    )
    reference = Trajectory(times=np.array(ref_t), poses=np.array(ref_x).reshape(-1, 3)) if gfs and ref_t else None
    log.info(
        "%s: %s log, %d %s scans of %d beams, %d odometry poses, %d reference poses, %d lines skipped",
        path,
        fmt,
        len(scan_data),
        laser,
        angles.shape[0],
        len(odometry),
        0 if reference is None else len(reference),
        skipped,
    )
    return LidarLog(
        path=path,
        format=fmt,
        scans=scan_data,
        odometry=odometry,
        reference=reference,
        skipped=skipped,
        params=params,
        ignored=dict(ignored),
    )


def _param_float(params: dict[str, str], name: str, path: Path) -> float | None:
    if name not in params:
        return None
    try:
        value = float(params[name])
    except ValueError:
        raise DataFormatError(f"{path}: PARAM {name} is {params[name]!r}, not a number; fix the PARAM line") from None
    if not math.isfinite(value) or value <= 0:
        raise DataFormatError(f"{path}: PARAM {name} is {value}, it must be > 0; fix the PARAM line")
    return value


def carmen_angle_increment(n: int, fov: float = math.pi) -> float:
    """CARMEN's guess of the beam spacing of an ``n``-beam SICK scan (``readlog.c``), radians.

    1 deg for 180 or 181 beams, 0.5 deg for 360 or 361, 0.25 deg for 400 or 401, else
    ``fov / (n - 1)`` (``fov`` for a single beam).
    """
    if n in (180, 181):
        return math.pi / 180.0
    if n in (360, 361):
        return math.pi / 360.0
    if n in (400, 401):
        return math.pi / 720.0
    return fov / (n - 1) if n > 1 else fov


def _layout(
    laser: str, first: _Scan, params: dict[str, str], max_range: float | None, path: Path
) -> tuple[NDArray[np.float64], float]:
    n = first.ranges.shape[0]
    if first.layout is not None:  # ROBOTLASER1 carries its own layout
        start, res, log_max = first.layout
        angles = start + res * np.arange(n)
        return angles, float(max_range if max_range is not None else log_max)
    if laser == "LASER_READING":
        fov_p = res_p = None
        max_p = _param_float(params, "maxrange", path)
    else:
        side = "front" if laser == "FLASER" else "rear"
        fov_p = _param_float(params, f"laser_{side}_laser_fov", path)
        res_p = _param_float(params, f"laser_{side}_laser_resolution", path)
        max_p = _param_float(params, f"robot_{side}_laser_max", path)
    fov = math.radians(fov_p) if fov_p is not None else math.pi
    res = math.radians(res_p) if res_p is not None else carmen_angle_increment(n, fov)
    angles = -0.5 * fov + res * np.arange(n)
    threshold = max_range if max_range is not None else (max_p if max_p is not None else DEFAULT_MAX_RANGE)
    return angles, float(threshold)


def read_relations(path: str | Path) -> Relations:
    """Read a Freiburg relations file: ``t1 t2 dx dy dz droll dpitch dyaw`` per line.

    Blank lines and lines starting with ``#`` are skipped. The result keeps ``(dx, dy, dyaw)``.

    Raises
    ------
    DataFormatError
        A missing file, a line without 8 numbers (with its line number), or no relation at all.
    """
    path = Path(path)
    t1: list[float] = []
    t2: list[float] = []
    delta: list[tuple[float, float, float]] = []
    try:
        with open(path, encoding="utf-8") as fh:
            for lineno, line in enumerate(fh, start=1):
                tok = line.split()
                if not tok or tok[0].startswith("#"):
                    continue
                if len(tok) != 8:
                    raise DataFormatError(
                        f"{path}:{lineno}: a relation has {len(tok)} fields, expected 8 "
                        "(t1 t2 dx dy dz droll dpitch dyaw); fix or delete the line"
                    )
                try:
                    v = [float(s) for s in tok]
                except ValueError:
                    raise DataFormatError(
                        f"{path}:{lineno}: a relation field is not a number; fix or delete the line"
                    ) from None
                if not all(math.isfinite(x) for x in v):
                    raise DataFormatError(f"{path}:{lineno}: a relation field is not finite; fix or delete the line")
                t1.append(v[0])
                t2.append(v[1])
                delta.append((v[2], v[3], v[7]))
    except FileNotFoundError:
        raise DataFormatError(f"{path}: no such relations file; check the path") from None
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read the relations ({exc.strerror}); check the path") from None
    if not t1:
        raise DataFormatError(f"{path}: the relations file holds no relation; pass a Freiburg .relations file")
    return Relations(t1=np.array(t1), t2=np.array(t2), delta=np.array(delta).reshape(-1, 3))


def write_carmen(
    path: str | Path,
    scan_times: ArrayLike,
    ranges: ArrayLike,
    scan_poses: ArrayLike,
    odom_times: ArrayLike | None = None,
    odom_poses: ArrayLike | None = None,
    max_range: float = DEFAULT_MAX_RANGE,
    params: dict[str, str] | None = None,
    host: str = "euclid-slam",
) -> Path:
    """Write a synthetic CARMEN log (``PARAM``, ``ODOM`` and ``FLASER`` lines in time order), atomically.

    Parameters
    ----------
    path : str or Path
        The log to write; a name ending in ``.gz`` is gzip-compressed.
    scan_times : (S,) array_like
        Scan times, seconds (written as both IPC and logger time).
    ranges : (S, B) array_like
        Ranges in metres; NaN (no return) is written as ``max_range + 1.83``, as the Intel log does.
    scan_poses : (S, 3) array_like
        The pose of each scan, written as both the laser and the odometry pose.
    odom_times, odom_poses : (T,) and (T, 3) array_like, optional
        ``ODOM`` records (zero velocities).
    max_range : float
        Written as ``PARAM robot_front_laser_max``, metres.
    params : dict, optional
        Further ``PARAM`` lines (for example ``laser_front_laser_resolution``).
    host : str
        The IPC host name field.

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    t = np.asarray(scan_times, dtype=np.float64)
    r = np.asarray(ranges, dtype=np.float64)
    x = np.asarray(scan_poses, dtype=np.float64)
    if r.ndim != 2 or t.shape != (r.shape[0],) or x.shape != (r.shape[0], 3):
        raise DataFormatError(
            f"write_carmen: scan_times (S,), ranges (S, B) and scan_poses (S, 3) must agree "
            f"(got {t.shape}, {r.shape}, {x.shape})"
        )
    ot = np.zeros(0) if odom_times is None else np.asarray(odom_times, dtype=np.float64)
    ox = np.zeros((0, 3)) if odom_poses is None else np.asarray(odom_poses, dtype=np.float64)
    if ox.shape != (ot.shape[0], 3):
        raise DataFormatError(
            f"write_carmen: odom_times (T,) and odom_poses (T, 3) must agree (got {ot.shape}, {ox.shape})"
        )
    no_return = f"{max_range + 1.83:.2f}"
    records: list[tuple[float, int, str]] = []
    for k in range(ot.shape[0]):
        px, py, pt = ox[k]
        stamp = f"{ot[k]:.6f}"
        records.append((ot[k], 0, f"ODOM {px:.6f} {py:.6f} {pt:.6f} 0 0 0 {stamp} {host} {stamp}"))
    for k in range(t.shape[0]):
        beams = " ".join(no_return if not np.isfinite(v) else f"{v:.4f}" for v in r[k])
        px, py, pt = x[k]
        pose = f"{px:.6f} {py:.6f} {pt:.6f}"
        stamp = f"{t[k]:.6f}"
        records.append((t[k], 1, f"FLASER {r.shape[1]} {beams} {pose} {pose} {stamp} {host} {stamp}"))
    records.sort(key=lambda rec: (rec[0], rec[1]))
    header = [f"PARAM robot_front_laser_max {max_range:g}"]
    header += [f"PARAM {name} {value}" for name, value in (params or {}).items()]
    text = "\n".join(header + [rec[2] for rec in records]) + "\n"
    if path.name.endswith(".gz"):
        with atomic_write(path, "wb") as fh:
            fh.write(gzip.compress(text.encode("utf-8"), mtime=0))
    else:
        with atomic_write(path) as fh:
            fh.write(text)
    return path
