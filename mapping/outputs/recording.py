"""The rerun recording of a mapping run: the recorder that decides what is logged and when.

With :mod:`mapping.outputs.rerun_scene` (the static scene, the plan, the legend, the pose graph and
the final products) and :mod:`mapping.outputs.rerun_columns` (the per-scan rows sent as columns), it
is the only code of the project that calls ``rr.*``; the pictures themselves are plain arrays made
by :mod:`mapping.outputs.map_images`.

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
Every map view is a rerun *2D* view, so that its visual bounds (``rrb.VisualBounds2D``) fit the
whole plan or log extent into the panel whatever its aspect ratio. A 2D view has its y axis
pointing down (screen convention), so :data:`ENTITY_WORLD` carries a static
``Transform3D(scale=[1, -1, 1])``: below it every position is in world metres, x to the right and
y up on the screen, and hovering shows world coordinates. The layers, bottom to top
(``draw_order``):

- the true plan (static ``Image``, grey), and above it the live occupancy grid (an ``Image``
  every ``occupancy_every`` scans) and the final map (at the last scan), all in greys: free white,
  unknown grey, occupied black. An image's row 0 is its top row, so each image entity has a
  ``Transform3D`` with ``translation`` = the world position of its *top-left* corner and
  ``scale = (resolution, -resolution)``. Maps are cropped to their walls plus a margin
  (:func:`mapping.outputs.map_images.crop_to_walls`), and at the last scan the final map replaces the live grid;
- the true plan's walls as a thin green outline (``LineStrips2D`` of the wall contours), on top
  of the maps, so the plan can be seen against the map;
- the three trajectories (truth wide and translucent green, odometry orange, estimate blue on
  top), the true movers (translucent magenta discs of their size), the scan coloured by gate label
  (moving points also get a large red halo), the 2-sigma covariance ellipse (magnified by
  ``covariance_scale``, stated in the legend: a lab run's is a few millimetres) and the three
  robot markers with heading arrows;
- a legend row below the map (static ``Points2D`` with labels).

The "Follow robot" view has its origin at :data:`ENTITY_FOLLOW_SCREEN`, a frame that moves with
the estimated position (north up), so the view shows a few metres around the robot at true scale.

Entities and timelines
----------------------
Every entity path is a module constant (``ENTITY_*``); the timelines are :data:`TIMELINE_SCAN`
(sequence, the scan index) and :data:`TIMELINE_TIME` (duration, seconds of run time).
Trajectories are appended incrementally: each scan logs only the newest segment (previous pose to
current pose), and the blueprint gives those entities a visible time range from the beginning to
the time cursor, so the viewer accumulates them into the full path. Static context (plan, outline,
legend, styles) is logged once as static data; the final products (final map, static point cloud,
comparison image) are logged at the last scan, so scrubbing back shows the run as it was.

The blueprint is sent by :meth:`RerunRecorder.close`, when the extent, the series that were logged
and the timing range are known (and also at :meth:`RerunRecorder.log_plan` when a viewer is
spawned, so it has a layout while the run streams in). rerun 0.46's time panel blueprint cannot
place the time cursor, and a viewer opening a file starts playing from the first scan; the
blueprint therefore sets the ``scan`` timeline's frame rate so that the run plays through in about
:data:`REPLAY_SECONDS` and stops at the last scan (set FPS in the time panel to replay slower).

Scalars
-------
``log_scan(..., scalars={...})`` takes names ``"<group>/<name>"``; the groups :data:`SCALAR_GROUPS`
each have a time-series panel (``errors``, ``counts``, ``timing``), anything else goes to
``plots/other`` (a panel only when something was logged there). The per-label point counts are
computed by the recorder from the gate labels unless the caller passes ``counts/<label>`` itself.
The standard names are :data:`SCALAR_POSITION_ERROR`, :data:`SCALAR_HEADING_ERROR` and
:data:`SCALAR_MS_PER_SCAN`. The timing plot's y range is set from the scans after the first
(the first carries numba's compilation, thousands of ms); slower scans are logged, off scale,
and counted in the plot's title.

Pose graph
----------
:meth:`RerunRecorder.log_pose_graph` is the hook for a pose-graph back end: the trajectory before
and after optimisation, the loop-closure edges and the submap bounds, under
:data:`ENTITY_GRAPH` (drawn in the map views, hidden until first logged).

Batching and long runs
----------------------
A single ``rr.log`` call costs 0.1-0.4 ms on the 2-core test machine, and a scan needs about 15
entities, so :meth:`RerunRecorder.log_scan` only buffers numpy arrays; every ``batch_scans`` scans
(and on close) each entity's rows go out in one ``send_columns`` call, on both timelines.
A scan at full detail costs about 5.5 kB of file. With ``full_detail_scans`` set, the first
``full_detail_scans`` scans are recorded in full, the next ``full_detail_scans`` recorded ones at a
stride of ``thin_every`` scans, the next at ``thin_every**2``, and so on (scan points, poses,
ellipse, movers and plot values alike; the occupancy snapshots are thinned by the same stride):
each level spans ``thin_every`` times as many scans as the one before, so the file grows with the
logarithm of the run's length. The viewer steps in the level's stride there, and the plots hold
one value per stride.

Occupancy cadence
-----------------
The recorder decides: :meth:`RerunRecorder.log_occupancy` may be called after every scan and logs
only when ``step % occupancy_every == 0``. Its ``probability`` argument may be a zero-argument
callable, which is then evaluated only on the scans that are kept; :meth:`wants_occupancy` answers
the same question for callers that prefer to ask.
"""

from __future__ import annotations

import logging
import math
import os
import time as _time
from collections.abc import Callable, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import rerun as rr
from numpy.typing import ArrayLike, NDArray

from floorplans.floorplan import Floorplan
from mapping.core.errors import ConfigError
from mapping.core.fileio import atomic_path
from mapping.estimation.gate import MOVING, NO_RETURN, STATIC, UNCONFIRMED
from mapping.outputs import rerun_scene
from mapping.outputs.blueprint import build_blueprint, scalar_entity
from mapping.outputs.map_images import (
    as_points,
    as_pose,
    as_poses,
    covariance_ellipses,
    crop_to_walls,
    grid_image,
    probability_image,
    timing_range,
)
from mapping.outputs.recorder import (
    _HEADING,
    APPLICATION_ID,
    ARROW_LENGTH_M,
    BATCH_FLUSH_BYTES,
    DRAW_OCCUPANCY,
    ELLIPSE_SHOWN_M,
    ENTITY_COUNTS,
    ENTITY_COVARIANCE,
    ENTITY_FOLLOW,
    ENTITY_MOVERS,
    ENTITY_MOVING,
    ENTITY_OCCUPANCY,
    ENTITY_OTHER,
    ENTITY_POSE_EST,
    ENTITY_POSE_ODOM,
    ENTITY_POSE_TRUE,
    ENTITY_SCAN,
    ENTITY_TRAJ_EST,
    ENTITY_TRAJ_ODOM,
    ENTITY_TRAJ_TRUE,
    GREY_UNKNOWN,
    LABEL_NAMES,
    N_LABELS,
    SCALAR_MS_PER_SCAN,
    TIMELINE_SCAN,
    TIMELINE_TIME,
    VIEWER_FLUSH_TIMEOUT_S,
    NullRecorder,
    Recorder,
)
from mapping.outputs.rerun_columns import (
    Series,
    arrow_columns,
    follow_columns,
    image_transform,
    labelled_point_columns,
    marker_columns,
    point_columns,
    scalar_columns,
    send_rows,
    strip_columns,
)

__all__ = ["NullRecorder", "Recorder", "RerunRecorder"]

logger = logging.getLogger(__name__)

# (label, the scalar name a caller may pass for its count, the entity of the count's plot)
_LABEL_COUNTS = tuple(
    (label, f"counts/{LABEL_NAMES[label]}", f"{ENTITY_COUNTS}/{LABEL_NAMES[label]}")
    for label in (STATIC, MOVING, UNCONFIRMED, NO_RETURN)
)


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
    full_detail_scans
        Record every scan up to this many; after it, this many more at a stride of
        ``thin_every``, then this many at ``thin_every**2``, ... (None: every scan, the file grows
        by about 5.5 kB per scan).
    thin_every
        The factor by which the stride grows from one level to the next.
    covariance_scale
        The covariance ellipse is drawn magnified by this factor (the legend says so). None picks
        a power of ten from the first ``batch_scans`` scans that draws their median 2-sigma
        semi-major axis near :data:`ELLIPSE_SHOWN_M` (a lab run's is about 2 mm: x100).
    """

    draws_scans = True

    def __init__(
        self,
        path: str | Path,
        application_id: str = APPLICATION_ID,
        recording_name: str | None = None,
        occupancy_every: int = 10,
        occupancy_max_cells: int = 250_000,
        batch_scans: int = 100,
        spawn: bool = False,
        full_detail_scans: int | None = None,
        thin_every: int = 10,
        covariance_scale: float | None = None,
    ) -> None:
        if covariance_scale is not None and not (math.isfinite(covariance_scale) and covariance_scale > 0):
            raise ConfigError(
                f"covariance_scale = {covariance_scale}: must be a positive factor, or None for automatic"
            )
        if batch_scans < 1:
            raise ConfigError(f"batch_scans = {batch_scans}: must be at least 1 (scans buffered per send)")
        if occupancy_every < 1:
            raise ConfigError(f"occupancy_every = {occupancy_every}: must be at least 1 (log every n-th scan)")
        if occupancy_max_cells < 1:
            raise ConfigError(f"occupancy_max_cells = {occupancy_max_cells}: must be at least 1")
        if full_detail_scans is not None and full_detail_scans < 0:
            raise ConfigError(f"full_detail_scans = {full_detail_scans}: must be >= 0, or None to keep every scan")
        if thin_every < 1:
            raise ConfigError(f"thin_every = {thin_every}: must be at least 1 (keep every n-th scan)")
        self.path = Path(path)
        self._spawn = bool(spawn)
        self.occupancy_every = int(occupancy_every)
        self.occupancy_max_cells = int(occupancy_max_cells)
        self.full_detail_scans = None if full_detail_scans is None else int(full_detail_scans)
        self.thin_every = int(thin_every)
        self.covariance_scale = covariance_scale
        self._atomic = atomic_path(self.path)
        self._tmp = self._atomic.__enter__()
        self._open = True
        self.batch_scans = int(batch_scans)
        self._buffers: dict[str, Series] = {}
        self._pending = 0
        self._last_xy: dict[str, tuple[float, float]] = {}  # last pose of each trajectory
        self._pose_rows: list[tuple[Any, ...]] = []  # (step, time, est, true, odom, xy covariance) per scan
        self._last_step = 0
        self._last_time = 0.0
        self._extent: tuple[float, float, float, float] | None = None  # the plan's, else the log's
        self._bbox = [math.inf, -math.inf, math.inf, -math.inf]  # of the positions logged
        self._bbox_rows: list[NDArray[np.float64]] = []  # positions not yet in _bbox (taken in at each flush)
        self._scalar_slots: dict[str, tuple[Series, bool]] = {}  # name -> (its series, whether a count)
        self._ms: list[float] = []  # SCALAR_MS_PER_SCAN values, for the timing plot's range
        self._counts_max = 0.0
        self._truth = False
        self._other = False
        self._comparison = False
        self._comparison_size: tuple[int, int] | None = None
        self.n_scans = 0  # scans passed to log_scan
        self.n_recorded = 0  # scans written (fewer than n_scans when thinned)
        self.seconds_logging = 0.0  # wall time spent inside log_scan, for the caller's summary
        try:
            batching = None if "RERUN_FLUSH_NUM_BYTES" in os.environ else BATCH_FLUSH_BYTES
            self.rec = rr.RecordingStream(
                application_id, batcher_config=rr.ChunkBatcherConfig(flush_num_bytes=batching)
            )
            self.rec.set_log_time_enabled(False)
            if spawn:
                self.rec.spawn(connect=False)
                self.rec.set_sinks(rr.FileSink(str(self._tmp)), rr.GrpcSink())
            else:
                self.rec.save(self._tmp)
            name = recording_name or self.path.resolve().parent.name or self.path.stem
            self.rec.send_recording_name(name)
            rerun_scene.log_static_styles(self.rec)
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
        """Flush everything, send the blueprint, finish the file and rename it (idempotent)."""
        if not self._open:
            return
        self._open = False
        try:
            self.flush()
            self._log_legend()
            self._send_blueprint()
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
        logger.info("wrote %s (%d of %d scans)", self.path, self.n_recorded, self.n_scans)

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
    def _log_legend(self) -> None:
        """The colour key below the map (static), for what was actually logged."""
        extent = self._view_extent()
        if extent is None:
            return
        items = rerun_scene.legend_items(
            truth=self._truth,
            odometry=ENTITY_TRAJ_ODOM in self._last_xy,
            movers=ENTITY_MOVERS in self._buffers,
            covariance_scale=self.covariance_scale or 1.0,
        )
        rerun_scene.log_legend(self.rec, extent, items)

    def _view_extent(self) -> tuple[float, float, float, float] | None:
        if self._extent is not None:
            return self._extent
        self._settle_bbox()
        xmin, xmax, ymin, ymax = self._bbox
        return (xmin, xmax, ymin, ymax) if math.isfinite(xmin + xmax + ymin + ymax) else None

    def _send_blueprint(self) -> None:
        timing = timing_range(self._ms) if self._ms else None
        blueprint = build_blueprint(
            self._view_extent(),
            truth=self._truth,
            comparison=self._comparison,
            comparison_size=self._comparison_size,
            other=self._other,
            timing=timing,
            first_off_scale=bool(self._ms) and timing is not None and self._ms[0] > timing[1],
            counts_max=self._counts_max,
            n_scans=self._last_step + 1 if self.n_recorded else None,
        )
        self.rec.send_blueprint(blueprint, make_active=True, make_default=True)

    def log_plan(self, plan: Floorplan) -> None:
        """Log the true floor plan and its outline once, as static data, placed in metres."""
        self._check_open()
        self._extent = tuple(float(v) for v in plan.extent)  # type: ignore[assignment]
        self._truth = True
        rerun_scene.log_plan(self.rec, plan)
        if self._spawn:  # a layout for the live stream; close() sends the final one
            self._log_legend()
            self._send_blueprint()

    # ------------------------------------------------------------------ per scan
    def _set_time(self, step: int, time: float) -> None:
        self.rec.set_time(TIMELINE_SCAN, sequence=int(step))
        self.rec.set_time(TIMELINE_TIME, duration=float(time))

    def _series(self, path: str, build: Callable[[list[Any]], rr.ComponentColumnList]) -> Series:
        series = self._buffers.get(path)
        if series is None:
            series = self._buffers[path] = Series(build)
        return series

    def _grow_bbox(self, xy: NDArray[np.float64]) -> None:
        if xy.size:
            self._bbox_rows.append(xy)

    def _settle_bbox(self) -> None:
        """Take the positions logged since the last call into the bounding box (one pass per batch)."""
        if not self._bbox_rows:
            return
        xy = np.concatenate(self._bbox_rows)
        self._bbox_rows = []
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        b = self._bbox
        b[0], b[1] = min(b[0], float(lo[0])), max(b[1], float(hi[0]))
        b[2], b[3] = min(b[2], float(lo[1])), max(b[3], float(hi[1]))

    def _ellipse_scale(self, offsets: NDArray[np.float64]) -> float:
        """The covariance magnification; the first batch fixes an automatic one (``covariance_scale`` None)."""
        if self.covariance_scale is None:
            semi_major = np.median(np.max(np.hypot(offsets[..., 0], offsets[..., 1]), axis=1))
            exponent = round(math.log10(ELLIPSE_SHOWN_M / semi_major)) if semi_major > 0 else 0
            self.covariance_scale = float(10.0 ** min(3, max(0, exponent)))
        return self.covariance_scale

    def _send_pose_rows(self) -> None:
        """The buffered poses as markers, heading arrows, the follow frame, ellipses and path segments.

        Built for the whole batch at once (a scan's poses are a few numbers; per-scan numpy calls
        cost more than the data): a pose is drawn where it is finite, a path segment joins each
        finite position to the previous finite one of the same trajectory (across batches).
        """
        rows, self._pose_rows = self._pose_rows, []
        if not rows:
            return
        rec = self.rec
        steps = np.fromiter((r[0] for r in rows), dtype=np.int64, count=len(rows))
        times = np.fromiter((r[1] for r in rows), dtype=np.float64, count=len(rows))
        est, true, odom = (np.array([r[i] for r in rows]) for i in (2, 3, 4))
        for path, X in ((ENTITY_POSE_EST, est), (ENTITY_POSE_TRUE, true), (ENTITY_POSE_ODOM, odom)):
            keep = np.isfinite(X).all(axis=1)
            if keep.any():
                x = X[keep]
                arrows = np.column_stack(
                    [x[:, :2], ARROW_LENGTH_M * np.cos(x[:, 2]), ARROW_LENGTH_M * np.sin(x[:, 2])]
                ).astype(np.float32)
                send_rows(rec, path, steps[keep], times[keep], marker_columns(arrows[:, :2]))
                send_rows(
                    rec,
                    f"{path}/{_HEADING}",
                    steps[keep],
                    times[keep],
                    arrow_columns(arrows),
                )
        self._truth = self._truth or bool(np.isfinite(true).all(axis=1).any())
        located = np.isfinite(est[:, :2]).all(axis=1)
        if located.any():
            xy = est[located, :2].astype(np.float32)
            send_rows(rec, ENTITY_FOLLOW, steps[located], times[located], follow_columns(xy))
        cov = np.array([r[5] for r in rows])
        drawn = located & np.isfinite(cov).all(axis=(1, 2))
        if drawn.any():
            offsets = covariance_ellipses(cov[drawn], n_sigma=2.0)
            strips = (est[drawn, None, :2] + self._ellipse_scale(offsets) * offsets).astype(np.float32)
            send_rows(rec, ENTITY_COVARIANCE, steps[drawn], times[drawn], strip_columns(strips))
        for path, X in ((ENTITY_TRAJ_TRUE, true), (ENTITY_TRAJ_ODOM, odom), (ENTITY_TRAJ_EST, est)):
            keep = np.isfinite(X[:, 0] + X[:, 1])
            ends, at, when = X[keep, :2], steps[keep], times[keep]
            if not ends.shape[0]:
                continue
            prev = self._last_xy.get(path)
            self._last_xy[path] = (float(ends[-1, 0]), float(ends[-1, 1]))
            starts = ends[:-1] if prev is None else np.vstack([prev, ends[:-1]])
            if prev is None:
                ends, at, when = ends[1:], at[1:], when[1:]
            if ends.shape[0]:
                strips = np.stack([starts, ends], axis=1).astype(np.float32)
                send_rows(rec, path, at, when, strip_columns(strips))

    def _level(self, step: int) -> tuple[int, int]:
        """The first scan and the stride of the thinning level that holds ``step``.

        Level 0 is the first ``full_detail_scans`` scans at stride 1; level ``L >= 1`` records
        ``full_detail_scans`` scans at stride ``thin_every**L``, so it spans ``thin_every`` times
        as many scans as the level before. A run of ``S`` scans then records about
        ``full_detail_scans * (1 + log(S / full_detail_scans) / log(thin_every))`` of them: the
        file grows with the logarithm of the run's length, not with the length.
        """
        n, m = self.full_detail_scans, self.thin_every
        if n is None or m == 1:
            return 0, 1
        if n == 0:
            return 0, m
        start, stride = 0, 1
        while step >= start + n * stride:
            start += n * stride
            stride *= m
        return start, stride

    def _keeps(self, step: int) -> bool:
        """Whether a scan is recorded (every scan of its level's stride, see :meth:`_level`)."""
        start, stride = self._level(step)
        return (step - start) % stride == 0

    def flush(self) -> None:
        """Send the buffered scans to the sinks (done every ``batch_scans`` scans and on close)."""
        self._settle_bbox()
        self._send_pose_rows()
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
            Scan index (``scan`` timeline) and run time in seconds (``time`` timeline).
        points_world
            ``(B, 2)`` beam end points in the world frame, metres; NaN rows (no return) are skipped.
        gate_labels
            ``(B,)`` gate labels (:data:`mapping.estimation.gate.STATIC`, ...); ``NO_RETURN`` beams are not drawn.
        pose_est, cov_est
            Estimated pose ``(x, y, theta)`` and its ``(3, 3)`` covariance (the xy block is drawn as
            the 2-sigma ellipse).
        pose_true, pose_odom
            True and dead-reckoned poses ``(3,)``; all-NaN when there is none (real logs): nothing
            is drawn for them, and without truth the error plots are left out.
        mover_positions
            ``(K, 2)`` true mover positions in metres (``K`` may be 0).
        scalars
            ``{"<group>/<name>": value}`` time series; see the module docstring.
        """
        self._check_open()
        t0 = _time.perf_counter()
        pts = as_points("points_world", points_world)
        labels = np.asarray(gate_labels).reshape(-1)
        if labels.shape[0] != pts.shape[0]:
            raise ConfigError(
                f"gate_labels: {labels.shape[0]} labels for {pts.shape[0]} points; pass one label per beam"
            )
        x_est = as_pose("pose_est", pose_est)
        x_true = as_pose("pose_true", pose_true)
        x_odom = as_pose("pose_odom", pose_odom)
        P = np.asarray(cov_est, dtype=np.float64)
        if P.shape != (3, 3):
            raise ConfigError(f"cov_est: expected a (3, 3) covariance, got shape {P.shape}")
        movers = as_points("mover_positions", mover_positions)
        k, t = int(step), float(time)
        self.n_scans += 1
        if SCALAR_MS_PER_SCAN in scalars:
            self._ms.append(float(scalars[SCALAR_MS_PER_SCAN]))
        if not self._keeps(k):
            self.seconds_logging += _time.perf_counter() - t0
            return
        self._last_step, self._last_time = k, t
        self.n_recorded += 1

        drawn = (labels != NO_RETURN) & np.isfinite(pts).all(axis=1)
        xy = pts[drawn]
        self._grow_bbox(xy)
        self._series(ENTITY_SCAN, labelled_point_columns).add(
            k, t, (xy.astype(np.float32), labels[drawn].astype(np.uint16))
        )
        self._series(ENTITY_MOVING, point_columns).add(k, t, pts[drawn & (labels == MOVING)].astype(np.float32))
        if movers.shape[0] or ENTITY_MOVERS in self._buffers:
            self._series(ENTITY_MOVERS, point_columns).add(k, t, movers.astype(np.float32))
        # copies: the caller may reuse its arrays before the batch is sent
        self._pose_rows.append((k, t, x_est.copy(), x_true.copy(), x_odom.copy(), P[:2, :2].copy()))

        counts = None
        for label, key, entity in _LABEL_COUNTS:
            if key not in scalars:  # the caller's own count wins
                if counts is None:
                    valid = labels[(labels >= 0) & (labels < N_LABELS)].astype(np.int64)
                    counts = np.bincount(valid, minlength=N_LABELS)
                self._series(entity, scalar_columns).add(k, t, float(counts[label]))
                self._counts_max = max(self._counts_max, float(counts[label]))
        for key, value in scalars.items():
            slot = self._scalar_slots.get(key)
            if slot is None:
                entity = scalar_entity(key)
                self._other = self._other or entity.startswith(ENTITY_OTHER)
                slot = self._scalar_slots[key] = (
                    self._series(entity, scalar_columns),
                    entity.startswith(ENTITY_COUNTS),
                )
            series, is_count = slot
            if is_count and math.isfinite(value):
                self._counts_max = max(self._counts_max, float(value))
            series.add(k, t, float(value))

        self._pending += 1
        if self._pending >= self.batch_scans:
            self.flush()
        self.seconds_logging += _time.perf_counter() - t0

    # ------------------------------------------------------------------ occupancy
    def wants_occupancy(self, step: int) -> bool:
        """Whether :meth:`log_occupancy` would keep a call for this step.

        Every ``occupancy_every``-th step; in a thinned level of stride ``s`` (:meth:`_level`),
        every ``occupancy_every * s``-th.
        """
        k = int(step)
        if not self._open or k % self.occupancy_every:
            return False
        return (k // self.occupancy_every) % self._level(k)[1] == 0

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
        self.log_rebuilt_map(step, time, probability, resolution, origin)  # the same drawing, on its schedule

    def log_rebuilt_map(
        self,
        step: int,
        time: float,
        probability: ArrayLike | Callable[[], ArrayLike],
        resolution: float,
        origin: ArrayLike,
    ) -> None:
        """Log an occupancy grid rebuilt after a pose-graph optimisation, whatever ``occupancy_every``.

        It replaces the live grid from ``step`` on (the same entity); the parameters are those of
        :meth:`log_occupancy`.
        """
        self._check_open()
        t0 = _time.perf_counter()
        p = probability() if callable(probability) else probability
        img = probability_image(p)
        factor = max(1, math.ceil(math.sqrt(img.size / self.occupancy_max_cells)))
        img = grid_image(img, factor)
        o = np.asarray(origin, dtype=np.float64).reshape(-1)
        img, corner = crop_to_walls(img, (o[0], o[1]), float(resolution) * factor)
        self._set_time(step, time)
        self.rec.log(
            ENTITY_OCCUPANCY,
            image_transform(corner, float(resolution) * factor, img.shape[0]),
            rr.Image(img, color_model="L", draw_order=DRAW_OCCUPANCY),
        )
        self.seconds_logging += _time.perf_counter() - t0

    # ------------------------------------------------------------------ pose graph
    def log_pose_graph(
        self,
        step: int,
        time: float,
        poses_after: ArrayLike,
        loop_edges: ArrayLike = (),
        poses_before: ArrayLike | None = None,
        submap_bounds: ArrayLike | None = None,
    ) -> None:
        """Log a pose graph after an optimisation (the hook for a pose-graph back end).

        Call it after each optimisation (or once at the end); the newest call is what the viewer
        shows from ``step`` on. Drawn in the map views: the nodes before optimisation (grey line),
        after it (purple line), each loop-closure edge as a pink segment between the optimised
        nodes, and each submap's bounding box.

        Parameters
        ----------
        step, time
            Scan index and run time at which the graph is logged.
        poses_after
            ``(N, 3)`` optimised node poses ``(x, y, theta)`` in the map frame, metres/radians.
        loop_edges
            ``(M, 2)`` integer node indices ``(i, j)`` of the loop-closure constraints.
        poses_before
            ``(N, 3)`` the same nodes before optimisation, or None.
        submap_bounds
            ``(K, 4)`` submap extents ``(xmin, xmax, ymin, ymax)`` in metres, or None.
        """
        self._check_open()
        after = as_poses("poses_after", poses_after)
        edges = np.asarray(loop_edges, dtype=np.int64).reshape(-1, 2) if np.size(loop_edges) else np.zeros((0, 2), int)
        if edges.size and (edges.min() < 0 or edges.max() >= after.shape[0]):
            raise ConfigError(
                f"loop_edges: node indices must be in [0, {after.shape[0]}); got {edges.min()}..{edges.max()}"
            )
        self.flush()  # keep the per-scan data ahead of the graph in the file
        self._set_time(step, time)
        before = None if poses_before is None else as_poses("poses_before", poses_before)
        bounds = None if submap_bounds is None else np.asarray(submap_bounds, dtype=np.float64).reshape(-1, 4)
        rerun_scene.log_pose_graph(self.rec, after, edges, before, bounds)

    # ------------------------------------------------------------------ end of run
    def log_final(
        self,
        map_image: ArrayLike,
        map_resolution: float,
        map_origin: ArrayLike,
        static_points: ArrayLike,
        comparison_image: ArrayLike | None,
    ) -> None:
        """Log the results at the last recorded scan (the end of the timeline).

        The final map takes the place of the live occupancy grid there (the grid is cleared).

        Parameters
        ----------
        map_image
            ``(H, W)`` uint8 grey/trinary map **row 0 at the top** (map_server order, as written
            to ``.pgm``): 0 occupied, 254 free, 205 unknown.
        map_resolution, map_origin
            Cell size in metres and world position ``(x, y[, yaw])`` of the bottom-left corner.
        static_points
            ``(N, 2)`` points kept as static, metres.
        comparison_image
            ``(H, W, 3)`` uint8 RGB image comparing the map with the plan (top row first,
            coloured as :data:`mapping.evaluation.map_compare.LEGEND`), or None.
        """
        self._check_open()
        img = np.asarray(map_image)
        if img.ndim != 2:
            raise ConfigError(f"map_image: expected an (H, W) grey image, got shape {img.shape}")
        comp = None
        if comparison_image is not None:
            comp = np.asarray(comparison_image)
            if comp.ndim != 3 or comp.shape[2] != 3:
                raise ConfigError(f"comparison_image: expected an (H, W, 3) RGB image, got shape {comp.shape}")
        o = np.asarray(map_origin, dtype=np.float64).reshape(-1)
        cloud = as_points("static_points", static_points)
        cloud = cloud[np.isfinite(cloud).all(axis=1)]
        self.flush()
        self._set_time(self._last_step, self._last_time)
        img, corner = crop_to_walls(img.astype(np.uint8), (o[0], o[1]), float(map_resolution))
        rerun_scene.log_final_map(self.rec, img, corner, float(map_resolution))
        if self._extent is None and (img != GREY_UNKNOWN).any():  # a real log: fit the views to the map
            r = float(map_resolution)
            self._extent = (corner[0], corner[0] + img.shape[1] * r, corner[1], corner[1] + img.shape[0] * r)
        rerun_scene.log_cloud(self.rec, cloud)
        if comp is not None:
            self._comparison = True
            self._comparison_size = rerun_scene.log_comparison(self.rec, comp.astype(np.uint8))

    def _check_open(self) -> None:
        if not self._open:
            raise ConfigError(f"{self.path}: the recorder is closed; log before close()")
