"""Writing maps, point clouds and trajectories (an application-layer I/O module).

Every writer is atomic (``mapping.core.fileio``): an interrupted run never leaves a truncated file
under its final name.

- :func:`write_map` -- a ROS map_server trinary PGM + YAML pair, readable by
  :func:`floorplans.load_floorplan` and by ROS ``map_server``.
- :func:`write_map_png` and :func:`write_png` -- PNG images (Pillow).
- :func:`write_point_cloud` -- a ``.ply`` point cloud (open3d), z = 0 for 2D points.
- :func:`write_tum` / :func:`read_tum` -- trajectories in the TUM RGB-D format
  (``timestamp tx ty tz qx qy qz qw`` per line; Sturm et al., IROS 2012), as evo reads them.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from PIL import Image

from floorplans.floorplan import Floorplan
from mapping.core.errors import DataFormatError, OutputError
from mapping.core.fileio import atomic_path, atomic_write, write_map_server
from mapping.estimation.occupancy import OccupancyGrid

# Thresholds written in the YAML of a trinary map. They are ROS map_saver's and they read the
# trinary pixel values back exactly: 0 -> p = 1 (occupied), 254 -> p = 0.004 (free) and
# 205 -> p = 0.19608 (unknown, just above free_thresh). They are not the grid's export
# thresholds, which decided the pixel values already.
MAP_OCCUPIED_THRESH = 0.65
MAP_FREE_THRESH = 0.196

_EMPTY_PLY = (
    b"ply\nformat binary_little_endian 1.0\nelement vertex 0\n"
    b"property double x\nproperty double y\nproperty double z\nend_header\n"
)


def _as_floorplan(source: OccupancyGrid | Floorplan, name: str = "map") -> Floorplan:
    return source.to_floorplan(name) if isinstance(source, OccupancyGrid) else source


def write_map(stem: str | Path, source: OccupancyGrid | Floorplan) -> tuple[Path, Path]:
    """Write a map as a ROS map_server trinary pair ``stem.pgm`` + ``stem.yaml``.

    Pixels are 0 (occupied), 254 (free) and 205 (unknown), the top image row is the top of the
    map, and the YAML gives the resolution, the origin and the thresholds that read the pixels
    back (``occupied_thresh: 0.65``, ``free_thresh: 0.196``).

    Returns
    -------
    The paths of the PGM and the YAML written.
    """
    plan = _as_floorplan(source, Path(stem).stem)
    return write_map_server(
        stem,
        plan.to_image(),
        plan.resolution,
        plan.origin,
        occupied_thresh=MAP_OCCUPIED_THRESH,
        free_thresh=MAP_FREE_THRESH,
    )


def write_png(path: str | Path, image: NDArray[np.uint8]) -> Path:
    """Write an ``(H, W)`` grey or ``(H, W, 3)`` RGB uint8 image (row 0 at the top) as a PNG."""
    img = np.ascontiguousarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)):
        raise OutputError(f"{path}: expected an (H, W) or (H, W, 3|4) uint8 image, got {img.dtype} {img.shape}")
    final = Path(path)
    with atomic_path(final) as tmp:
        Image.fromarray(img).save(tmp, format="PNG")
    return final


def map_image(source: OccupancyGrid | Floorplan, probability: bool = True) -> NDArray[np.uint8]:
    """An ``(H, W)`` uint8 picture of a map, top row first.

    For an :class:`OccupancyGrid` with ``probability=True`` the grey level is ``255 (1 - p)``
    (black = certainly occupied, mid-grey = unknown); otherwise the trinary map_server values
    0 / 254 / 205.
    """
    if isinstance(source, OccupancyGrid) and probability:
        grey = np.rint(255.0 * (1.0 - source.probability())).astype(np.uint8)
        return np.ascontiguousarray(grey[::-1])
    return _as_floorplan(source).to_image()


def write_map_png(path: str | Path, source: OccupancyGrid | Floorplan, probability: bool = True) -> Path:
    """Write :func:`map_image` of a map as a PNG."""
    return write_png(path, map_image(source, probability))


def write_point_cloud(path: str | Path, points: ArrayLike, colors: ArrayLike | None = None) -> Path:
    """Write points as a binary little-endian ``.ply`` point cloud (the format open3d, CloudCompare
    and PCL read: double ``x y z`` and, with colours, uchar ``red green blue`` per vertex).

    Parameters
    ----------
    path
        Output file; must end in ``.ply``.
    points
        ``(N, 2)`` (z = 0 is added) or ``(N, 3)`` points in metres.
    colors
        Optional ``(N, 3)`` RGB colours, floats in [0, 1] or uint8 0..255.

    Notes
    -----
    The PLY header and one packed record per vertex are written with numpy; importing open3d for
    this alone would add about 2 s and 50 MB to every run.
    """
    final = Path(path)
    if final.suffix.lower() != ".ply":
        raise OutputError(f"{final}: point clouds are written as PLY; give a file name ending in .ply")
    xyz = np.asarray(points, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] not in (2, 3):
        raise OutputError(f"{final}: points must have shape (N, 2) or (N, 3), got {xyz.shape}")
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    rgb = None
    if colors is not None:
        rgb = np.asarray(colors)
        if rgb.shape != (len(xyz), 3):
            raise OutputError(f"{final}: colors must have shape ({len(xyz)}, 3), got {rgb.shape}")
        if rgb.dtype != np.uint8:
            rgb = np.round(np.clip(rgb.astype(np.float64), 0.0, 1.0) * 255.0).astype(np.uint8)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if len(xyz) == 0:
        with atomic_write(final, "wb") as fh:
            fh.write(_EMPTY_PLY)
        return final
    record = np.zeros(len(xyz), dtype=fields)
    record["x"], record["y"] = xyz[:, 0], xyz[:, 1]
    if xyz.shape[1] == 3:
        record["z"] = xyz[:, 2]
    if rgb is not None:
        record["red"], record["green"], record["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    kinds = {"<f8": "double", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(xyz)}"]
    header += [f"property {kinds[t]} {name}" for name, t in fields] + ["end_header"]
    with atomic_write(final, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(record.tobytes())
    return final


def yaw_to_quaternion(yaw: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(T, 4)`` quaternions ``(qx, qy, qz, qw)`` of rotations by ``yaw`` about z: ``(0, 0, sin(yaw/2), cos(yaw/2))``."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    zeros = np.zeros_like(half)
    return np.column_stack([zeros, zeros, np.sin(half), np.cos(half)])


def quaternion_to_yaw(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Yaw of ``(T, 4)`` quaternions ``(qx, qy, qz, qw)``: ``atan2(2 (qw qz + qx qy), 1 - 2 (qy^2 + qz^2))``."""
    qx, qy, qz, qw = (q[:, i] for i in range(4))
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def write_tum(path: str | Path, times: ArrayLike, poses: ArrayLike) -> Path:
    """Write a trajectory in the TUM format: ``timestamp tx ty tz qx qy qz qw`` per line, z = 0.

    Parameters
    ----------
    times
        ``(T,)`` timestamps in seconds.
    poses
        ``(T, 3)`` poses ``(x, y, theta)``, metres and radians.
    """
    final = Path(path)
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    x = np.asarray(poses, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) != len(t):
        raise OutputError(f"{final}: need times (T,) and poses (T, 3) of equal length, got {t.shape} and {x.shape}")
    if not (np.isfinite(t).all() and np.isfinite(x).all()):
        raise OutputError(f"{final}: the trajectory has NaN or infinite values; drop those poses before writing")
    q = yaw_to_quaternion(x[:, 2])
    with atomic_write(final) as fh:
        fh.write("# timestamp tx ty tz qx qy qz qw\n")
        for k in range(len(t)):
            fh.write(
                f"{t[k]:.9f} {x[k, 0]:.9f} {x[k, 1]:.9f} 0.000000000 "
                f"{q[k, 0]:.9f} {q[k, 1]:.9f} {q[k, 2]:.9f} {q[k, 3]:.9f}\n"
            )
    return final


def read_tum(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Read a TUM trajectory file.

    Lines starting with ``#`` and blank lines are skipped; fields may be separated by spaces,
    tabs or commas.

    Returns
    -------
    times
        ``(T,)`` seconds.
    poses
        ``(T, 3)`` ``(x, y, theta)`` with theta the yaw of each quaternion, in (-pi, pi].

    Raises
    ------
    DataFormatError
        For a missing file or a line that is not eight numbers.
    """
    src = Path(path)
    try:
        text = src.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFormatError(
            f"{src}: cannot read the TUM trajectory ({exc.__class__.__name__}); check the path"
        ) from None
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.replace(",", " ").split()
        try:
            values = [float(v) for v in fields]
        except ValueError:
            values = []
        if len(values) != 8 or not all(math.isfinite(v) for v in values):
            raise DataFormatError(
                f"{src}: line {number} is not 'timestamp tx ty tz qx qy qz qw' (8 finite numbers); fix or remove it"
            )
        rows.append(values)
    if not rows:
        raise DataFormatError(f"{src}: no poses in the TUM trajectory; expected 'timestamp tx ty tz qx qy qz qw' lines")
    data = np.asarray(rows, dtype=np.float64)
    yaw = quaternion_to_yaw(data[:, 4:8])
    yaw = np.where(yaw <= -math.pi, yaw + 2.0 * math.pi, yaw)
    return data[:, 0].copy(), np.column_stack([data[:, 1], data[:, 2], yaw])


def write_relations(path: str | Path, times: ArrayLike, poses: ArrayLike, gaps: tuple[int, ...] = (1, 10)) -> Path:
    """Write Freiburg relations ``t1 t2 dx dy dz droll dpitch dyaw`` of a true trajectory, atomically.

    For each gap ``g`` and each ``k``, the relative motion from pose ``k`` to pose ``k + g`` in the
    frame of pose ``k`` (``(-)x_k (+) x_{k+g}``, Kümmerle et al., Auton. Robots 27, 2009, eq. 2),
    so that ``euclid-slam relations`` scores an estimate of a simulated run as it scores Intel.
    """
    from mapping.core.se2 import relative

    final = Path(path)
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    x = np.asarray(poses, dtype=np.float64)
    if x.shape != (len(t), 3):
        raise OutputError(f"{final}: need times (T,) and poses (T, 3) of equal length, got {t.shape} and {x.shape}")
    with atomic_write(final) as fh:
        for g in gaps:
            if g < 1 or g >= len(t):
                continue
            d = relative(x[:-g], x[g:])
            for k in range(len(d)):
                fh.write(f"{t[k]:.9f} {t[k + g]:.9f} {d[k, 0]:.9f} {d[k, 1]:.9f} 0 0 0 {d[k, 2]:.9f}\n")
    return final
