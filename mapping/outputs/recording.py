"""The rerun recording of a mapping run: the only module of the project that calls ``rr.*``.

Two recorders share one set of methods and are chosen once by the caller, so the mapping loop has
no ``if record:`` branches (KISS-ICP does the same with its visualizer and stub)::

    recorder = RerunRecorder(out / "recording.rrd") if record else NullRecorder()
    with recorder:
        recorder.log_plan(plan)
        for k in range(n_scans):
            ...
            recorder.log_scan(k, t, points, labels, x[:3], P[:3, :3], pose_true, pose_odom, movers, scalars)
            recorder.log_occupancy(k, t, lambda: np.where(grid.observed(), grid.probability(), np.nan),
                                   grid.resolution, grid.origin)
        recorder.log_final(map_image, resolution, origin, static_points, comparison)

:class:`RerunRecorder` writes a ``.rrd`` file without a viewer (``spawn=True`` also opens one). The
file is written to a temporary name in the same folder and renamed on :meth:`RerunRecorder.close`;
when the ``with`` body raises, the temporary file is removed and nothing appears under the final
name (:func:`mapping.core.fileio.atomic_path`).

How the map is drawn
--------------------
rerun 0.41's 2D view has its y axis pointing *down* (screen convention) and this SDK version has
no archetype to flip it, so a floor plan drawn there would be mirrored relative to the world. The "map" view is therefore a
3D view of the plane z = 0, looked at from above with +y up on the screen, and every world-frame
primitive is logged as its 3D counterpart at z = 0 (``Points3D``, ``LineStrips3D``, ``Arrows3D``):
metres in, metres shown, x to the right and y up.

The plan, the live occupancy grid and the final map are ``rr.GridMap`` layers: raw 8-bit grey
images with ``cell_size`` = resolution and ``translation`` = the world position of the map's
bottom-left corner. ``GridMap`` draws the image's row 0 at the *top* edge (like a picture seen from
above; the viewer's ``grid_map.rs`` puts texture row 0 at ``(0, height * cell_size)`` of the grid
frame and runs the rows towards -y), while :class:`floorplans.Floorplan` stores row 0 at the bottom, so the rows are flipped
before logging. The layers sit a few millimetres below z = 0 (plan lowest) so that they do not
z-fight with each other or with the points.

Entities and timelines
----------------------
Every entity path is a module constant (``ENTITY_*``); the timelines are :data:`TIMELINE_SCAN`
(sequence, the scan index) and :data:`TIMELINE_TIME` (duration, seconds of simulated time).
Trajectories are appended incrementally: each scan logs only the newest segment (previous pose to
current pose), and the blueprint gives those entities a visible time range from the beginning to
the time cursor, so the viewer accumulates them into the full path.

Scalars
-------
``log_scan(..., scalars={...})`` takes names ``"<group>/<name>"``; the groups :data:`SCALAR_GROUPS`
each have a time-series panel (``errors``, ``counts``, ``timing``), anything else goes to
``plots/other``. The per-label point counts are computed by the recorder from the gate labels.
The standard names are :data:`SCALAR_POSITION_ERROR`, :data:`SCALAR_HEADING_ERROR` and
:data:`SCALAR_MS_PER_SCAN`.

Batching
--------
A single ``rr.log`` call costs 0.1-0.4 ms on the 2-core test machine, and a scan needs about 15
entities, so :meth:`RerunRecorder.log_scan` only buffers numpy arrays; every ``batch_scans`` scans
(and on close) each entity's rows go out in one ``send_columns`` call, on both timelines.

Occupancy cadence
-----------------
The recorder decides: :meth:`RerunRecorder.log_occupancy` may be called after every scan and logs
only when ``step % occupancy_every == 0``. Its ``probability`` argument may be a zero-argument
callable, which is then evaluated only on the scans that are kept; :meth:`wants_occupancy` answers
the same question for callers that prefer to ask.
"""

from __future__ import annotations

import functools
import logging
import math
import time as _time
from collections.abc import Callable, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import ArrayLike, NDArray

from floorplans.floorplan import Floorplan
from mapping.core.errors import ConfigError
from mapping.core.fileio import atomic_path
from mapping.estimation.gate import MOVING, NO_RETURN, STATIC, UNCONFIRMED

__all__ = [
    "APPLICATION_ID",
    "ENTITY_CLOUD",
    "ENTITY_COMPARISON",
    "ENTITY_COUNTS",
    "ENTITY_COVARIANCE",
    "ENTITY_ERRORS",
    "ENTITY_MAP",
    "ENTITY_MOVERS",
    "ENTITY_OCCUPANCY",
    "ENTITY_OTHER",
    "ENTITY_PLAN",
    "ENTITY_POSE_EST",
    "ENTITY_POSE_TRUE",
    "ENTITY_SCAN",
    "ENTITY_TIMING",
    "ENTITY_TRAJ_EST",
    "ENTITY_TRAJ_ODOM",
    "ENTITY_TRAJ_TRUE",
    "ENTITY_WORLD",
    "SCALAR_HEADING_ERROR",
    "SCALAR_MS_PER_SCAN",
    "SCALAR_POSITION_ERROR",
    "TIMELINE_SCAN",
    "TIMELINE_TIME",
    "NullRecorder",
    "Recorder",
    "RerunRecorder",
    "build_blueprint",
    "covariance_ellipse",
    "grid_image",
    "probability_image",
]

logger = logging.getLogger(__name__)

APPLICATION_ID = "euclid-slam"

# ---------------------------------------------------------------------------------------- timelines
TIMELINE_SCAN = "scan"  # sequence: the scan index
TIMELINE_TIME = "time"  # duration: simulated time in seconds

# ---------------------------------------------------------------------------------------- entities
ENTITY_WORLD = "world"  # the map frame: metres, z up, plan in the z = 0 plane
ENTITY_PLAN = "world/plan"  # the true floor plan (static GridMap)
ENTITY_OCCUPANCY = "world/occupancy"  # the live occupancy grid (GridMap every occupancy_every scans)
ENTITY_MAP = "world/map"  # the constructed map (GridMap, at the last scan)
ENTITY_SCAN = "world/scan"  # the scan points in the world frame, class_id = gate label
ENTITY_MOVERS = "world/movers"  # the true mover positions
ENTITY_POSE_EST = "world/robot/estimate"  # the estimated pose (arrow)
ENTITY_POSE_TRUE = "world/robot/truth"  # the true pose (arrow)
ENTITY_COVARIANCE = "world/robot/covariance"  # the 2-sigma xy ellipse of the estimate
ENTITY_TRAJ_TRUE = "world/trajectory/truth"  # one segment per scan
ENTITY_TRAJ_ODOM = "world/trajectory/odometry"  # one segment per scan (dead reckoning)
ENTITY_TRAJ_EST = "world/trajectory/estimate"  # one segment per scan
ENTITY_PLOTS = "plots"
ENTITY_ERRORS = "plots/errors"
ENTITY_COUNTS = "plots/counts"
ENTITY_TIMING = "plots/timing"
ENTITY_OTHER = "plots/other"
ENTITY_CLOUD = "cloud/static_points"  # the final static point cloud (Points3D, z = 0)
ENTITY_COMPARISON = "comparison"  # the map comparison image

TRAJECTORY_ENTITIES = (ENTITY_TRAJ_TRUE, ENTITY_TRAJ_ODOM, ENTITY_TRAJ_EST)

# ---------------------------------------------------------------------------------------- scalars
SCALAR_GROUPS = ("errors", "counts", "timing")
SCALAR_POSITION_ERROR = "errors/position_m"
SCALAR_HEADING_ERROR = "errors/heading_rad"
SCALAR_MS_PER_SCAN = "timing/ms_per_scan"

# The gate labels' names and colours (the legend). NO_RETURN is fully transparent: not drawn.
LABEL_NAMES = {STATIC: "static", MOVING: "moving", UNCONFIRMED: "unconfirmed", NO_RETURN: "no_return"}
LABEL_COLORS = {
    STATIC: (70, 110, 230, 255),
    MOVING: (230, 30, 30, 255),
    UNCONFIRMED: (240, 200, 0, 255),
    NO_RETURN: (0, 0, 0, 0),
}
N_LABELS = 4

COLOR_TRUTH = (30, 170, 60, 255)
COLOR_ODOM = (150, 150, 150, 255)
COLOR_EST = (40, 80, 230, 255)
COLOR_MOVERS = (200, 0, 200, 255)
COLOR_COVARIANCE = (40, 80, 230, 255)
COLOR_CLOUD = (70, 110, 230, 255)

# Heights of the map layers below the z = 0 plane of the points (metres), lowest first.
Z_PLAN = -0.03
Z_OCCUPANCY = -0.02
Z_MAP = -0.01

GREY_UNKNOWN = 205  # map_server's trinary grey for unknown cells
ARROW_LENGTH_M = 0.4
VIEWER_FLUSH_TIMEOUT_S = 10.0  # how long close() waits for a spawned viewer before giving up on it
ELLIPSE_POINTS = 49


# ============================================================================================ helpers
def covariance_ellipse(
    mean: ArrayLike, P: ArrayLike, n_sigma: float = 2.0, n_points: int = ELLIPSE_POINTS
) -> NDArray[np.float64]:
    """Closed polyline of the ``n_sigma`` contour of a 2D Gaussian.

    The contour is the set ``{x : (x - mean)^T P^-1 (x - mean) = n_sigma^2}``, drawn as
    ``mean + n_sigma * V sqrt(Lambda) [cos t, sin t]^T`` with ``P = V Lambda V^T`` (Thrun, Burgard
    and Fox, *Probabilistic Robotics*, 2005, §3.2, the multivariate normal). For two dimensions the
    2-sigma ellipse holds ``1 - exp(-2) = 86.5 %`` of the probability.

    Parameters
    ----------
    mean
        ``(2,)`` centre in metres.
    P
        ``(2, 2)`` covariance in square metres; negative eigenvalues (round-off) are clipped to 0.
    n_sigma
        Mahalanobis radius of the contour.
    n_points
        Number of vertices; the first and last coincide, so the polyline is closed.

    Returns
    -------
    ``(n_points, 2)`` float64 points in metres.
    """
    mu = np.asarray(mean, dtype=np.float64).reshape(2)
    S = np.asarray(P, dtype=np.float64).reshape(2, 2)
    S = 0.5 * (S + S.T)
    lam, V = np.linalg.eigh(S)  # eigenvalues (ascending) and eigenvectors of the covariance
    A = V * np.sqrt(np.clip(lam, 0.0, None))  # A A^T = P
    return mu + n_sigma * (A @ _unit_circle(n_points)).T


@functools.lru_cache(maxsize=8)
def _unit_circle(n_points: int) -> NDArray[np.float64]:
    """``(2, n_points)`` closed unit circle (read-only, shared)."""
    t = np.linspace(0.0, 2.0 * np.pi, n_points)
    circle = np.stack([np.cos(t), np.sin(t)])
    circle.flags.writeable = False
    return circle


def probability_image(probability: ArrayLike) -> NDArray[np.uint8]:
    """8-bit grey image of an occupancy probability grid, row 0 at the top.

    ``probability[iy, ix]`` in [0, 1] with row 0 at the bottom (the Floorplan order); NaN marks an
    unknown cell. Free cells are white (255), occupied black (0), unknown map_server grey (205).
    """
    p = np.asarray(probability, dtype=np.float64)
    if p.ndim != 2:
        raise ConfigError(f"probability: expected an (H, W) grid, got shape {p.shape}; pass one 2D array")
    img = np.full(p.shape, GREY_UNKNOWN, dtype=np.uint8)
    known = np.isfinite(p)
    img[known] = np.rint(255.0 * (1.0 - np.clip(p[known], 0.0, 1.0))).astype(np.uint8)
    return np.ascontiguousarray(img[::-1])


def grid_image(image: NDArray[np.uint8], factor: int) -> NDArray[np.uint8]:
    """Downsample a grey map image by an integer ``factor``, keeping the darkest cell of each block.

    Taking the minimum keeps one-cell walls (black) visible at the coarser resolution. The image
    is padded with unknown grey to a multiple of ``factor``.
    """
    if factor <= 1:
        return image
    h, w = image.shape
    H, W = -(-h // factor) * factor, -(-w // factor) * factor
    padded = np.full((H, W), GREY_UNKNOWN, dtype=np.uint8)
    # Pad at the bottom of the picture (the last rows) so the bottom-left corner moves by whole cells
    padded[H - h :, :w] = image
    return padded.reshape(H // factor, factor, W // factor, factor).min(axis=(1, 3))


def _gridmap(image: NDArray[np.uint8], cell_size: float, origin_xy: tuple[float, float], z: float) -> rr.GridMap:
    """A GridMap of a grey image (row 0 at the top) whose bottom-left corner is at ``origin_xy``."""
    img = np.ascontiguousarray(image, dtype=np.uint8)
    h, w = img.shape
    return rr.GridMap(
        data=img.tobytes(),
        format=rr.components.ImageFormat(width=w, height=h, color_model="L", channel_datatype="U8"),
        cell_size=float(cell_size),
        translation=[float(origin_xy[0]), float(origin_xy[1]), z],
    )


def _xyz(points: NDArray[np.float64]) -> NDArray[np.float32]:
    """``(N, 2)`` metres -> ``(N, 3)`` float32 at z = 0."""
    out = np.zeros((points.shape[0], 3), dtype=np.float32)
    out[:, :2] = points
    return out


def _as_points(name: str, value: ArrayLike) -> NDArray[np.float64]:
    a = np.asarray(value, dtype=np.float64)
    if a.size == 0:
        return np.zeros((0, 2))
    if a.ndim != 2 or a.shape[1] != 2:
        raise ConfigError(f"{name}: expected an (N, 2) array of points in metres, got shape {a.shape}")
    return a


def _as_pose(name: str, value: ArrayLike) -> NDArray[np.float64]:
    a = np.asarray(value, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise ConfigError(f"{name}: expected a (3,) pose (x, y, theta), got shape {np.shape(value)}")
    return a


def _scalar_entity(key: str) -> str:
    group, sep, rest = key.partition("/")
    if sep and group in SCALAR_GROUPS and rest:
        parts = [ENTITY_PLOTS, group, *(rr.escape_entity_path_part(p) for p in rest.split("/") if p)]
    else:
        parts = [ENTITY_OTHER, *(rr.escape_entity_path_part(p) for p in key.split("/") if p)]
    return "/".join(parts)


class _Series:
    """Rows of one entity waiting to be sent with ``send_columns``: index values and payloads."""

    __slots__ = ("build", "steps", "times", "values")

    def __init__(self, build: Callable[[list[Any]], rr.ComponentColumnList]) -> None:
        self.build = build  # payload list -> component columns
        self.steps: list[int] = []
        self.times: list[float] = []
        self.values: list[Any] = []

    def add(self, step: int, time: float, value: Any) -> None:
        self.steps.append(step)
        self.times.append(time)
        self.values.append(value)

    def send(self, rec: rr.RecordingStream, path: str) -> None:
        if not self.steps:
            return
        indexes = [
            rr.TimeColumn(TIMELINE_SCAN, sequence=np.asarray(self.steps, dtype=np.int64)),
            rr.TimeColumn(TIMELINE_TIME, duration=np.asarray(self.times, dtype=np.float64)),
        ]
        rec.send_columns(path, indexes=indexes, columns=self.build(self.values))
        self.steps, self.times, self.values = [], [], []


def _point_columns(values: list[NDArray[np.float32]]) -> rr.ComponentColumnList:
    lengths = np.fromiter((v.shape[0] for v in values), dtype=np.int64, count=len(values))
    return rr.Points3D.columns(positions=np.concatenate(values)).partition(lengths)


def _labelled_point_columns(values: list[tuple[NDArray[np.float32], NDArray[np.uint16]]]) -> rr.ComponentColumnList:
    lengths = np.fromiter((v[0].shape[0] for v in values), dtype=np.int64, count=len(values))
    positions = np.concatenate([v[0] for v in values])
    class_ids = np.concatenate([v[1] for v in values])
    return rr.Points3D.columns(positions=positions, class_ids=class_ids).partition(lengths)


def _arrow_columns(values: list[NDArray[np.float32]]) -> rr.ComponentColumnList:
    a = np.stack(values)  # (n, 6): origin xyz, vector xyz
    return rr.Arrows3D.columns(origins=a[:, :3], vectors=a[:, 3:])


def _strip_columns(values: list[NDArray[np.float32]]) -> rr.ComponentColumnList:
    return rr.LineStrips3D.columns(strips=np.stack(values))  # (n, vertices, 3): one strip per row


def _scalar_columns(values: list[float]) -> rr.ComponentColumnList:
    return rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64))


def build_blueprint(extent: tuple[float, float, float, float] | None = None) -> rrb.Blueprint:
    """The layout the recording opens with.

    A top-down 3D view of the map plane (plan, occupancy, scan, trajectories, poses, movers) on
    the left; the error, point-count and timing plots in the middle; the final static point cloud
    (3D) and the map comparison image on the right. ``extent`` = ``(xmin, xmax, ymin, ymax)`` of
    the plan in metres places the camera above its centre.
    """
    eye = None
    if extent is not None:
        xmin, xmax, ymin, ymax = extent
        cx, cy = 0.5 * (xmin + xmax), 0.5 * (ymin + ymax)
        height = 1.1 * max(xmax - xmin, ymax - ymin, 1.0)
        eye = rrb.EyeControls3D(
            kind=rrb.Eye3DKind.Orbital,
            position=[cx, cy, height],
            look_target=[cx, cy, 0.0],
            eye_up=[0.0, 1.0, 0.0],
        )
    history = rrb.VisibleTimeRanges(
        timeline=TIMELINE_SCAN,
        start=rrb.TimeRangeBoundary.infinite(),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )
    map_view = rrb.Spatial3DView(
        name="Map (top-down, metres)",
        origin=ENTITY_WORLD,
        line_grid=False,
        eye_controls=eye,
        overrides={f"/{path}": history for path in TRAJECTORY_ENTITIES},
    )
    plots = rrb.Vertical(
        rrb.TimeSeriesView(name="Pose error", origin=ENTITY_ERRORS),
        rrb.TimeSeriesView(name="Points per gate label", origin=ENTITY_COUNTS),
        rrb.Tabs(
            rrb.TimeSeriesView(name="Timing", origin=ENTITY_TIMING),
            rrb.TimeSeriesView(name="Other", origin=ENTITY_OTHER),
        ),
    )
    final = rrb.Vertical(
        rrb.Spatial3DView(name="Static point cloud", origin=ENTITY_CLOUD.split("/")[0]),
        rrb.Spatial2DView(name="Map comparison", origin=ENTITY_COMPARISON),
    )
    return rrb.Blueprint(
        rrb.Horizontal(map_view, plots, final, column_shares=[3, 2, 2]),
        collapse_panels=False,
    )


# ============================================================================================ recorders
class Recorder(Protocol):
    """The methods both recorders have (for type hints)."""

    def log_plan(self, plan: Floorplan) -> None: ...

    def log_scan(
        self,
        step: int,
        time: float,
        points_world: ArrayLike,
        gate_labels: ArrayLike,
        pose_est: ArrayLike,
        cov_est: ArrayLike,
        pose_true: ArrayLike,
        pose_odom: ArrayLike,
        mover_positions: ArrayLike,
        scalars: Mapping[str, float],
    ) -> None: ...

    def wants_occupancy(self, step: int) -> bool: ...

    def log_occupancy(
        self,
        step: int,
        time: float,
        probability: ArrayLike | Callable[[], ArrayLike],
        resolution: float,
        origin: ArrayLike,
    ) -> None: ...

    def log_final(
        self,
        map_image: ArrayLike,
        map_resolution: float,
        map_origin: ArrayLike,
        static_points: ArrayLike,
        comparison_image: ArrayLike | None,
    ) -> None: ...

    def close(self) -> None: ...

    def __enter__(self) -> Recorder: ...

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None: ...


class _DiscardError(Exception):
    """Thrown into :func:`atomic_path` to make it delete the temporary file."""


class RerunRecorder:
    """Write a run to a rerun ``.rrd`` file (and, with ``spawn=True``, to a viewer).

    Parameters
    ----------
    path
        The final ``.rrd`` file. Its folder must exist. The data goes to a temporary file beside
        it, renamed to ``path`` by :meth:`close`.
    application_id
        rerun's application id (recordings with the same id share viewer settings).
    recording_name
        The name shown in the viewer; defaults to the name of the folder holding ``path``.
    occupancy_every
        :meth:`log_occupancy` keeps one call in ``occupancy_every`` (by step number).
    occupancy_max_cells
        Occupancy grids with more cells are downsampled by an integer factor (darkest cell kept)
        before logging, to bound the file size.
    batch_scans
        :meth:`log_scan` buffers this many scans and sends them with one ``send_columns`` call
        per entity (a single ``rr.log`` costs about 0.1-0.4 ms here; the batch costs about
        0.1 ms per scan in all). A viewer (``spawn``) therefore sees the scans in bursts.
    spawn
        Also start a rerun viewer and stream to it. Never needed for the file.
    """

    def __init__(
        self,
        path: str | Path,
        application_id: str = APPLICATION_ID,
        recording_name: str | None = None,
        occupancy_every: int = 10,
        occupancy_max_cells: int = 250_000,
        batch_scans: int = 100,
        spawn: bool = False,
    ) -> None:
        if batch_scans < 1:
            raise ConfigError(f"batch_scans = {batch_scans}: must be at least 1 (scans buffered per send)")
        if occupancy_every < 1:
            raise ConfigError(f"occupancy_every = {occupancy_every}: must be at least 1 (log every n-th scan)")
        if occupancy_max_cells < 1:
            raise ConfigError(f"occupancy_max_cells = {occupancy_max_cells}: must be at least 1")
        self.path = Path(path)
        self._spawn = bool(spawn)
        self.occupancy_every = int(occupancy_every)
        self.occupancy_max_cells = int(occupancy_max_cells)
        self._atomic = atomic_path(self.path)
        self._tmp = self._atomic.__enter__()
        self._open = True
        self._blueprint_sent = False
        self.batch_scans = int(batch_scans)
        self._buffers: dict[str, _Series] = {}
        self._pending = 0
        self._last_xy: dict[str, tuple[float, float]] = {}  # last pose of each trajectory
        self._scalar_paths: dict[str, str] = {}
        self._last_step = 0
        self._last_time = 0.0
        self.n_scans = 0
        self.seconds_logging = 0.0  # wall time spent inside log_scan, for the caller's summary
        try:
            self.rec = rr.RecordingStream(application_id)
            self.rec.set_log_time_enabled(False)
            if spawn:
                self.rec.spawn(connect=False)
                self.rec.set_sinks(rr.FileSink(str(self._tmp)), rr.GrpcSink())
            else:
                self.rec.save(self._tmp)
            name = recording_name or self.path.resolve().parent.name or self.path.stem
            self.rec.send_recording_name(name)
            self._log_static_styles()
        except BaseException:
            self._discard()
            raise

    # ------------------------------------------------------------------ context manager
    def __enter__(self) -> RerunRecorder:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self._discard()

    def close(self) -> None:
        """Flush everything, finish the file and rename it to its final name (idempotent)."""
        if not self._open:
            return
        if not self._blueprint_sent:
            self._send_blueprint(None)
        self._open = False
        try:
            self.flush()
            try:
                self.rec.flush(timeout_sec=VIEWER_FLUSH_TIMEOUT_S if self._spawn else 1e38)
            except RuntimeError as exc:
                if not self._spawn:
                    raise
                # The viewer went away or never came up; the file sink has its own copy of the data.
                logger.warning("rerun viewer unreachable (%s); the file %s is still written", exc, self.path)
            self.rec.disconnect()
        except BaseException:
            self._atomic.__exit__(_DiscardError, _DiscardError(), None)
            raise
        self._atomic.__exit__(None, None, None)
        logger.info("wrote %s (%d scans)", self.path, self.n_scans)

    def _discard(self) -> None:
        """Stop writing and delete the temporary file; the final name is left untouched."""
        was_open = self._open
        self._open = False
        rec = getattr(self, "rec", None)
        if rec is not None:
            try:
                rec.disconnect()
            except Exception:  # the file is being thrown away; a failing sink changes nothing
                logger.debug("rerun disconnect failed while discarding %s", self._tmp, exc_info=True)
        if was_open or self._tmp.exists():
            self._atomic.__exit__(_DiscardError, _DiscardError(), None)

    # ------------------------------------------------------------------ static content
    def _log_static_styles(self) -> None:
        rec = self.rec
        rec.log(ENTITY_WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log(ENTITY_CLOUD.split("/")[0], rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log(
            ENTITY_WORLD,
            rr.AnnotationContext(
                [
                    rr.AnnotationInfo(id=label, label=LABEL_NAMES[label], color=LABEL_COLORS[label])
                    for label in (STATIC, MOVING, UNCONFIRMED, NO_RETURN)
                ]
            ),
            static=True,
        )
        rec.log(ENTITY_SCAN, rr.Points3D.from_fields(radii=rr.Radius.ui_points(2.0)), static=True)
        rec.log(
            ENTITY_MOVERS,
            rr.Points3D.from_fields(colors=COLOR_MOVERS, radii=rr.Radius.ui_points(6.0)),
            static=True,
        )
        for path, color in ((ENTITY_POSE_EST, COLOR_EST), (ENTITY_POSE_TRUE, COLOR_TRUTH)):
            rec.log(path, rr.Arrows3D.from_fields(colors=color, radii=0.03), static=True)
        rec.log(
            ENTITY_COVARIANCE,
            rr.LineStrips3D.from_fields(colors=COLOR_COVARIANCE, radii=rr.Radius.ui_points(1.5)),
            static=True,
        )
        for path, color in zip(TRAJECTORY_ENTITIES, (COLOR_TRUTH, COLOR_ODOM, COLOR_EST), strict=True):
            rec.log(path, rr.LineStrips3D.from_fields(colors=color, radii=rr.Radius.ui_points(1.5)), static=True)
        for label in (STATIC, MOVING, UNCONFIRMED, NO_RETURN):
            color = LABEL_COLORS[label] if label != NO_RETURN else (0, 0, 0, 255)
            rec.log(
                f"{ENTITY_COUNTS}/{LABEL_NAMES[label]}",
                rr.SeriesLines(colors=color, names=LABEL_NAMES[label]),
                static=True,
            )

    def _send_blueprint(self, extent: tuple[float, float, float, float] | None) -> None:
        self.rec.send_blueprint(build_blueprint(extent), make_active=True, make_default=True)
        self._blueprint_sent = True

    def log_plan(self, plan: Floorplan) -> None:
        """Log the true floor plan once, as static data, placed in metres; send the blueprint."""
        self._check_open()
        self.rec.log(ENTITY_PLAN, _gridmap(plan.to_image(), plan.resolution, plan.origin[:2], Z_PLAN), static=True)
        if not self._blueprint_sent:
            self._send_blueprint(plan.extent)

    # ------------------------------------------------------------------ per scan
    def _set_time(self, step: int, time: float) -> None:
        self.rec.set_time(TIMELINE_SCAN, sequence=int(step))
        self.rec.set_time(TIMELINE_TIME, duration=float(time))
        self._last_step, self._last_time = int(step), float(time)

    def _series(self, path: str, build: Callable[[list[Any]], rr.ComponentColumnList]) -> _Series:
        series = self._buffers.get(path)
        if series is None:
            series = self._buffers[path] = _Series(build)
        return series

    def _segment(self, path: str, step: int, time: float, pose: NDArray[np.float64]) -> None:
        x, y = float(pose[0]), float(pose[1])
        prev = self._last_xy.get(path)
        self._last_xy[path] = (x, y)
        if prev is not None and math.isfinite(prev[0] + prev[1] + x + y):
            segment = np.array([[prev[0], prev[1], 0.0], [x, y, 0.0]], dtype=np.float32)
            self._series(path, _strip_columns).add(step, time, segment)

    def flush(self) -> None:
        """Send the buffered scans to the sinks (done every ``batch_scans`` scans and on close)."""
        for path, series in self._buffers.items():
            series.send(self.rec, path)
        self._pending = 0

    def log_scan(
        self,
        step: int,
        time: float,
        points_world: ArrayLike,
        gate_labels: ArrayLike,
        pose_est: ArrayLike,
        cov_est: ArrayLike,
        pose_true: ArrayLike,
        pose_odom: ArrayLike,
        mover_positions: ArrayLike,
        scalars: Mapping[str, float],
    ) -> None:
        """Log one scan on both timelines (buffered; sent every ``batch_scans`` scans).

        Parameters
        ----------
        step, time
            Scan index (``scan`` timeline) and simulated time in seconds (``time`` timeline).
        points_world
            ``(B, 2)`` beam end points in the world frame, metres; NaN rows (no return) are skipped.
        gate_labels
            ``(B,)`` gate labels (:data:`mapping.estimation.gate.STATIC`, ...); ``NO_RETURN`` beams are not drawn.
        pose_est, cov_est
            Estimated pose ``(x, y, theta)`` and its ``(3, 3)`` covariance (the xy block is drawn as
            the 2-sigma ellipse).
        pose_true, pose_odom
            True and dead-reckoned poses ``(3,)``.
        mover_positions
            ``(K, 2)`` true mover positions in metres (``K`` may be 0).
        scalars
            ``{"<group>/<name>": value}`` time series; see the module docstring.
        """
        self._check_open()
        t0 = _time.perf_counter()
        pts = _as_points("points_world", points_world)
        labels = np.asarray(gate_labels).reshape(-1)
        if labels.shape[0] != pts.shape[0]:
            raise ConfigError(
                f"gate_labels: {labels.shape[0]} labels for {pts.shape[0]} points; pass one label per beam"
            )
        x_est = _as_pose("pose_est", pose_est)
        x_true = _as_pose("pose_true", pose_true)
        x_odom = _as_pose("pose_odom", pose_odom)
        P = np.asarray(cov_est, dtype=np.float64)
        if P.shape != (3, 3):
            raise ConfigError(f"cov_est: expected a (3, 3) covariance, got shape {P.shape}")
        movers = _as_points("mover_positions", mover_positions)
        k, t = int(step), float(time)
        self._last_step, self._last_time = k, t

        drawn = (labels != NO_RETURN) & np.isfinite(pts).all(axis=1)
        self._series(ENTITY_SCAN, _labelled_point_columns).add(
            k, t, (_xyz(pts[drawn]), labels[drawn].astype(np.uint16))
        )
        self._series(ENTITY_MOVERS, _point_columns).add(k, t, _xyz(movers))
        for path, x in ((ENTITY_POSE_EST, x_est), (ENTITY_POSE_TRUE, x_true)):
            arrow = np.array(
                [x[0], x[1], 0.0, ARROW_LENGTH_M * math.cos(x[2]), ARROW_LENGTH_M * math.sin(x[2]), 0.0],
                dtype=np.float32,
            )
            self._series(path, _arrow_columns).add(k, t, arrow)
        if np.isfinite(P[:2, :2]).all() and np.isfinite(x_est[:2]).all():
            ring = covariance_ellipse(x_est[:2], P[:2, :2], n_sigma=2.0)
            self._series(ENTITY_COVARIANCE, _strip_columns).add(k, t, _xyz(ring))
        self._segment(ENTITY_TRAJ_TRUE, k, t, x_true)
        self._segment(ENTITY_TRAJ_ODOM, k, t, x_odom)
        self._segment(ENTITY_TRAJ_EST, k, t, x_est)

        valid = labels[(labels >= 0) & (labels < N_LABELS)].astype(np.int64)
        counts = np.bincount(valid, minlength=N_LABELS)
        for label in (STATIC, MOVING, UNCONFIRMED, NO_RETURN):
            self._series(f"{ENTITY_COUNTS}/{LABEL_NAMES[label]}", _scalar_columns).add(k, t, float(counts[label]))
        for key, value in scalars.items():
            entity = self._scalar_paths.get(key)
            if entity is None:
                entity = self._scalar_paths[key] = _scalar_entity(key)
            self._series(entity, _scalar_columns).add(k, t, float(value))

        self.n_scans += 1
        self._pending += 1
        if self._pending >= self.batch_scans:
            self.flush()
        self.seconds_logging += _time.perf_counter() - t0

    # ------------------------------------------------------------------ occupancy
    def wants_occupancy(self, step: int) -> bool:
        """Whether :meth:`log_occupancy` would keep a call for this step."""
        return self._open and int(step) % self.occupancy_every == 0

    def log_occupancy(
        self,
        step: int,
        time: float,
        probability: ArrayLike | Callable[[], ArrayLike],
        resolution: float,
        origin: ArrayLike,
    ) -> None:
        """Log the occupancy grid if ``step % occupancy_every == 0`` (otherwise do nothing).

        Parameters
        ----------
        probability
            ``(H, W)`` occupancy probability in [0, 1], row 0 at the bottom, NaN for unknown; or a
            zero-argument callable returning it (called only when the step is kept).
        resolution
            Cell size in metres.
        origin
            World position ``(x, y[, yaw])`` of the bottom-left corner of cell (0, 0); yaw ignored.
        """
        if not self.wants_occupancy(step):
            return
        t0 = _time.perf_counter()
        p = probability() if callable(probability) else probability
        img = probability_image(p)
        factor = max(1, math.ceil(math.sqrt(img.size / self.occupancy_max_cells)))
        img = grid_image(img, factor)
        o = np.asarray(origin, dtype=np.float64).reshape(-1)
        self._set_time(step, time)
        self.rec.log(ENTITY_OCCUPANCY, _gridmap(img, float(resolution) * factor, (o[0], o[1]), Z_OCCUPANCY))
        self.seconds_logging += _time.perf_counter() - t0

    # ------------------------------------------------------------------ end of run
    def log_final(
        self,
        map_image: ArrayLike,
        map_resolution: float,
        map_origin: ArrayLike,
        static_points: ArrayLike,
        comparison_image: ArrayLike | None,
    ) -> None:
        """Log the results at the last logged scan.

        Parameters
        ----------
        map_image
            ``(H, W)`` uint8 grey/trinary map **row 0 at the top** (map_server order, as written
            to ``.pgm``): 0 occupied, 254 free, 205 unknown.
        map_resolution, map_origin
            Cell size in metres and world position ``(x, y[, yaw])`` of the bottom-left corner.
        static_points
            ``(N, 2)`` points kept as static, metres; shown as ``Points3D`` at z = 0 in the 3D view.
        comparison_image
            ``(H, W, 3)`` uint8 RGB image comparing the map with the plan, or None.
        """
        self._check_open()
        img = np.asarray(map_image)
        if img.ndim != 2:
            raise ConfigError(f"map_image: expected an (H, W) grey image, got shape {img.shape}")
        o = np.asarray(map_origin, dtype=np.float64).reshape(-1)
        self._set_time(self._last_step, self._last_time)
        self.rec.log(ENTITY_MAP, _gridmap(img.astype(np.uint8), map_resolution, (o[0], o[1]), Z_MAP))
        cloud = _as_points("static_points", static_points)
        cloud = cloud[np.isfinite(cloud).all(axis=1)]
        self.rec.log(
            ENTITY_CLOUD,
            rr.Points3D(_xyz(cloud), colors=COLOR_CLOUD, radii=rr.Radius.ui_points(1.5)),
            static=True,
        )
        if comparison_image is not None:
            comp = np.asarray(comparison_image)
            if comp.ndim != 3 or comp.shape[2] != 3:
                raise ConfigError(f"comparison_image: expected an (H, W, 3) RGB image, got shape {comp.shape}")
            self.rec.log(ENTITY_COMPARISON, rr.Image(comp.astype(np.uint8), color_model="RGB"), static=True)

    def _check_open(self) -> None:
        if not self._open:
            raise ConfigError(f"{self.path}: the recorder is closed; log before close()")


class NullRecorder:
    """A recorder that records nothing: the same methods as :class:`RerunRecorder`."""

    n_scans = 0
    seconds_logging = 0.0

    def __enter__(self) -> NullRecorder:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        return None

    def log_plan(self, plan: Floorplan) -> None:
        return None

    def log_scan(
        self,
        step: int,
        time: float,
        points_world: ArrayLike,
        gate_labels: ArrayLike,
        pose_est: ArrayLike,
        cov_est: ArrayLike,
        pose_true: ArrayLike,
        pose_odom: ArrayLike,
        mover_positions: ArrayLike,
        scalars: Mapping[str, float],
    ) -> None:
        return None

    def wants_occupancy(self, step: int) -> bool:
        return False

    def log_occupancy(
        self,
        step: int,
        time: float,
        probability: ArrayLike | Callable[[], ArrayLike],
        resolution: float,
        origin: ArrayLike,
    ) -> None:
        return None

    def log_final(
        self,
        map_image: ArrayLike,
        map_resolution: float,
        map_origin: ArrayLike,
        static_points: ArrayLike,
        comparison_image: ArrayLike | None,
    ) -> None:
        return None

    def close(self) -> None:
        return None


class ForgetRecorder:
    """Wraps a recorder: hands every scan's occupancy to a forget tracker, passes the rest on.

    ``tracker`` has ``step_probability(step, probability, occupied_thresh)``
    (:class:`mapping.evaluation.dynamics.ForgetTracker`); the wrapped recorder still gets only
    the occupancy snapshots it wants.
    """

    def __init__(self, inner: Any, tracker: Any, occupied_thresh: float) -> None:
        self._inner = inner
        self._tracker = tracker
        self._thresh = float(occupied_thresh)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def __enter__(self) -> ForgetRecorder:
        self._inner.__enter__()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        return self._inner.__exit__(exc_type, exc, tb)

    def wants_occupancy(self, step: int) -> bool:
        return True

    def log_occupancy(
        self,
        step: int,
        time: float,
        probability: ArrayLike | Callable[[], ArrayLike],
        resolution: float,
        origin: tuple[float, float, float],
    ) -> None:
        p = np.asarray(probability() if callable(probability) else probability)
        self._tracker.step_probability(step, p, self._thresh)
        if self._inner.wants_occupancy(step):
            self._inner.log_occupancy(step, time, p, resolution, origin)
