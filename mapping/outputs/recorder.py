"""The recorder interface of the scan loop, its do-nothing recorder, and the recording's names.

:class:`Recorder` is what :func:`mapping.pipeline.run_scans` draws each scan into;
:class:`NullRecorder` records nothing, and :class:`mapping.outputs.recording.RerunRecorder`
writes a rerun ``.rrd`` file. This module does not import rerun, so a run without a recording
never loads it. The entity paths, timelines, scalar series and colours of the recording are
defined here, once, for the recorder, the blueprint and the tests.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Mapping
from types import TracebackType
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from floorplans.floorplan import Floorplan
from mapping.estimation.gate import MOVING, NO_RETURN, STATIC, UNCONFIRMED

__all__ = [
    "APPLICATION_ID",
    "ARROW_LENGTH_M",
    "BATCH_FLUSH_BYTES",
    "COLOR_CLOUD",
    "COLOR_COVARIANCE",
    "COLOR_EST",
    "COLOR_GRAPH_AFTER",
    "COLOR_GRAPH_BEFORE",
    "COLOR_GRAPH_LOOPS",
    "COLOR_GRAPH_SUBMAPS",
    "COLOR_HEADING_ERROR",
    "COLOR_MOVERS",
    "COLOR_MOVING_HALO",
    "COLOR_ODOM",
    "COLOR_PLAN_OUTLINE",
    "COLOR_POSITION_ERROR",
    "COLOR_TIMING",
    "COLOR_TRUTH",
    "COLOR_TRUTH_PATH",
    "DRAW_COVARIANCE",
    "DRAW_LEGEND",
    "DRAW_POSE",
    "DRAW_TRAJ",
    "ELLIPSE_POINTS",
    "ELLIPSE_SHOWN_M",
    "ENTITY_CLOUD",
    "ENTITY_COMPARISON",
    "ENTITY_COMPARISON_LEGEND",
    "ENTITY_COUNTS",
    "ENTITY_COVARIANCE",
    "ENTITY_ERRORS",
    "ENTITY_FOLLOW",
    "ENTITY_FOLLOW_SCREEN",
    "ENTITY_GRAPH",
    "ENTITY_GRAPH_AFTER",
    "ENTITY_GRAPH_BEFORE",
    "ENTITY_GRAPH_LOOPS",
    "ENTITY_GRAPH_SUBMAPS",
    "ENTITY_LEGEND",
    "ENTITY_MAP",
    "ENTITY_MOVERS",
    "ENTITY_MOVING",
    "ENTITY_OCCUPANCY",
    "ENTITY_OTHER",
    "ENTITY_PLAN",
    "ENTITY_PLAN_OUTLINE",
    "ENTITY_PLOTS",
    "ENTITY_POSE_EST",
    "ENTITY_POSE_ODOM",
    "ENTITY_POSE_TRUE",
    "ENTITY_SCAN",
    "ENTITY_TIMING",
    "ENTITY_TRAJ_EST",
    "ENTITY_TRAJ_ODOM",
    "ENTITY_TRAJ_TRUE",
    "ENTITY_WORLD",
    "FOLLOW_HALF_HEIGHT_M",
    "FOLLOW_HALF_WIDTH_M",
    "GREY_UNKNOWN",
    "LABEL_COLORS",
    "LABEL_NAMES",
    "LEGEND_BAND",
    "MAP_MARGIN",
    "MARKER_POINTS",
    "MOVER_RADIUS_M",
    "N_LABELS",
    "REPLAY_SECONDS",
    "SCALAR_GROUPS",
    "SCALAR_HEADING_ERROR",
    "SCALAR_MS_PER_SCAN",
    "SCALAR_POSITION_ERROR",
    "TIMELINE_SCAN",
    "TIMELINE_TIME",
    "TRAJECTORY_ENTITIES",
    "VIEWER_FLUSH_TIMEOUT_S",
    "WALL_QUANTILE",
    "BackgroundRecorder",
    "ForgetRecorder",
    "NullRecorder",
    "Recorder",
]

APPLICATION_ID = "euclid-slam"

# ---------------------------------------------------------------------------------------- timelines
TIMELINE_SCAN = "scan"  # sequence: the scan index
TIMELINE_TIME = "time"  # duration: run time in seconds

# ---------------------------------------------------------------------------------------- entities
ENTITY_WORLD = "world"  # the map frame: metres, y up (a static y flip for the 2D views)
ENTITY_PLAN = "world/plan"  # the true floor plan (static grey Image)
ENTITY_PLAN_OUTLINE = "world/plan_outline"  # the true plan's wall contours (static LineStrips2D)
ENTITY_OCCUPANCY = "world/occupancy"  # the live occupancy grid (grey Image every occupancy_every scans)
ENTITY_MAP = "world/map"  # the constructed map (grey Image, at the last scan)
ENTITY_SCAN = "world/scan"  # the scan points in the world frame, class_id = gate label
ENTITY_MOVING = "world/scan_moving"  # the moving-labelled points again, as large red halos
ENTITY_MOVERS = "world/movers"  # the true mover positions (discs of the mover size)
ENTITY_POSE_EST = "world/robot/estimate"  # the estimated position (marker); heading arrow below
ENTITY_POSE_TRUE = "world/robot/truth"  # the true position (marker); heading arrow below
ENTITY_POSE_ODOM = "world/robot/odometry"  # the dead-reckoned position (marker)
ENTITY_COVARIANCE = "world/robot/covariance"  # the 2-sigma xy ellipse of the estimate
ENTITY_TRAJ_TRUE = "world/trajectory/truth"  # one segment per scan
ENTITY_TRAJ_ODOM = "world/trajectory/odometry"  # one segment per scan (dead reckoning)
ENTITY_TRAJ_EST = "world/trajectory/estimate"  # one segment per scan
ENTITY_CLOUD = "world/static_points"  # the final static point cloud (Points2D, at the last scan)
ENTITY_LEGEND = "world/legend"  # the colour key below the map (static Points2D with labels)
ENTITY_FOLLOW = "world/follow"  # Transform3D to the estimated position, every scan
ENTITY_FOLLOW_SCREEN = "world/follow/screen"  # the follow view's origin (y flipped back)
ENTITY_GRAPH = "world/graph"  # the pose graph (log_pose_graph)
ENTITY_GRAPH_BEFORE = "world/graph/before"  # node positions before optimisation (LineStrips2D)
ENTITY_GRAPH_AFTER = "world/graph/after"  # node positions after optimisation (LineStrips2D)
ENTITY_GRAPH_LOOPS = "world/graph/loops"  # loop-closure edges between optimised nodes
ENTITY_GRAPH_SUBMAPS = "world/graph/submaps"  # submap bounds (Boxes2D)
ENTITY_PLOTS = "plots"
ENTITY_ERRORS = "plots/errors"
ENTITY_COUNTS = "plots/counts"
ENTITY_TIMING = "plots/timing"
ENTITY_OTHER = "plots/other"
ENTITY_COMPARISON = "comparison/image"  # the map comparison image (at the last scan)
ENTITY_COMPARISON_LEGEND = "comparison/legend"  # its colour key (Points2D with labels, pixel units)

TRAJECTORY_ENTITIES = (ENTITY_TRAJ_TRUE, ENTITY_TRAJ_ODOM, ENTITY_TRAJ_EST)
_HEADING = "heading"  # child of a pose marker entity holding its Arrows2D

# ---------------------------------------------------------------------------------------- scalars
SCALAR_GROUPS = ("errors", "counts", "timing")
SCALAR_POSITION_ERROR = "errors/position_m"
SCALAR_HEADING_ERROR = "errors/heading_rad"
SCALAR_MS_PER_SCAN = "timing/ms_per_scan"

# ---------------------------------------------------------------------------------------- style
# The gate labels' names and colours (the legend). NO_RETURN beams are not drawn in the map.
LABEL_NAMES = {STATIC: "static", MOVING: "moving", UNCONFIRMED: "unconfirmed", NO_RETURN: "no_return"}
LABEL_COLORS = {
    STATIC: (0, 190, 235, 255),  # cyan: static returns lie on the black walls
    MOVING: (255, 20, 40, 255),
    UNCONFIRMED: (255, 210, 0, 255),
    NO_RETURN: (170, 170, 170, 255),  # only in the counts plot
}
N_LABELS = 4

COLOR_TRUTH = (20, 175, 60, 255)
COLOR_TRUTH_PATH = (20, 175, 60, 200)  # drawn wide under the estimate, so both stay visible
COLOR_PLAN_OUTLINE = (40, 200, 90, 210)
COLOR_ODOM = (255, 140, 0, 255)
COLOR_EST = (40, 90, 255, 255)
COLOR_COVARIANCE = (130, 0, 210, 255)
COLOR_MOVERS = (255, 0, 255, 110)
COLOR_MOVING_HALO = (255, 20, 40, 90)
COLOR_CLOUD = (0, 110, 230, 255)
COLOR_GRAPH_BEFORE = (150, 150, 150, 255)
COLOR_GRAPH_AFTER = (0, 160, 160, 255)
COLOR_GRAPH_LOOPS = (255, 60, 200, 255)
COLOR_GRAPH_SUBMAPS = (120, 120, 255, 200)
COLOR_POSITION_ERROR = (90, 170, 255, 255)
COLOR_HEADING_ERROR = (255, 170, 60, 255)
COLOR_TIMING = (120, 220, 120, 255)

# Drawing order in the 2D views (higher on top).
DRAW_PLAN, DRAW_OCCUPANCY, DRAW_MAP = -30.0, -20.0, -10.0
DRAW_OUTLINE, DRAW_GRAPH, DRAW_SUBMAPS = 5.0, 7.0, 6.0
DRAW_TRAJ = {ENTITY_TRAJ_ODOM: 10.0, ENTITY_TRAJ_TRUE: 11.0, ENTITY_TRAJ_EST: 12.0}
DRAW_MOVERS, DRAW_MOVING, DRAW_SCAN, DRAW_CLOUD = 14.0, 19.0, 20.0, 20.0
DRAW_COVARIANCE = 30.0  # above the robot markers, so it rings them
DRAW_POSE = {ENTITY_POSE_ODOM: 26.0, ENTITY_POSE_TRUE: 27.0, ENTITY_POSE_EST: 28.0}
DRAW_LEGEND = 40.0

GREY_UNKNOWN = 205  # map_server's trinary grey for unknown cells
WALL_QUANTILE = 0.005  # maps are cropped to this quantile range of their wall cells (plus a margin)
ARROW_LENGTH_M = 0.6  # heading arrows, metres
MOVER_RADIUS_M = 0.3  # drawn radius of a true mover, metres
MARKER_POINTS = {ENTITY_POSE_EST: 4.5, ENTITY_POSE_TRUE: 6.5, ENTITY_POSE_ODOM: 4.0}  # UI points
FOLLOW_HALF_WIDTH_M = 4.0  # the follow view shows +-4 m x +-3 m around the robot
FOLLOW_HALF_HEIGHT_M = 3.0
MAP_MARGIN = 0.03  # fraction of the extent added around the map in its view
LEGEND_BAND = 0.13  # fraction of the extent's height below the map holding the legend row
REPLAY_SECONDS = 3.0  # the blueprint's frame rate plays the whole run through in about this long
VIEWER_FLUSH_TIMEOUT_S = 10.0  # how long close() waits for a spawned viewer before giving up on it
# rerun's batcher sends its rows on once they hold this many bytes (rerun's default: 1 MiB). The
# occupancy images (about 130 kB each in the lab) then queue in smaller batches: 5 MB less at the
# lab demo's peak, a file 1 % larger. RERUN_FLUSH_NUM_BYTES, when set, wins.
BATCH_FLUSH_BYTES = 256 * 1024
ELLIPSE_POINTS = 49
ELLIPSE_SHOWN_M = 0.25  # an automatic covariance_scale draws the typical 2-sigma semi-major axis near this


# ============================================================================================ recorders
class Recorder(Protocol):
    """The methods both recorders have (for type hints)."""

    draws_scans: bool  # False: log_scan discards what it is given, so the caller need not build it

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

    def log_rebuilt_map(
        self,
        step: int,
        time: float,
        probability: ArrayLike | Callable[[], ArrayLike],
        resolution: float,
        origin: ArrayLike,
    ) -> None: ...

    def log_pose_graph(
        self,
        step: int,
        time: float,
        poses_after: ArrayLike,
        loop_edges: ArrayLike = (),
        poses_before: ArrayLike | None = None,
        submap_bounds: ArrayLike | None = None,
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


class NullRecorder:
    """A recorder that records nothing: the same methods as :class:`RerunRecorder`."""

    draws_scans = False
    n_scans = 0
    n_recorded = 0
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

    def log_rebuilt_map(
        self,
        step: int,
        time: float,
        probability: ArrayLike | Callable[[], ArrayLike],
        resolution: float,
        origin: ArrayLike,
    ) -> None:
        return None

    def log_pose_graph(
        self,
        step: int,
        time: float,
        poses_after: ArrayLike,
        loop_edges: ArrayLike = (),
        poses_before: ArrayLike | None = None,
        submap_bounds: ArrayLike | None = None,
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
        return self._tracker.needs(step) or self._inner.wants_occupancy(step)

    def log_occupancy(
        self,
        step: int,
        time: float,
        probability: ArrayLike | Callable[[], ArrayLike],
        resolution: float,
        origin: tuple[float, float, float],
    ) -> None:
        tracked, shown = self._tracker.needs(step), self._inner.wants_occupancy(step)
        if not (tracked or shown):
            return  # the grid is computed only for the scans that read it
        p = np.asarray(probability() if callable(probability) else probability)
        if tracked:
            self._tracker.step_probability(step, p, self._thresh)
        if shown:
            self._inner.log_occupancy(step, time, p, resolution, origin)


class BackgroundRecorder:
    """Wraps a recorder: its calls run in order on one background thread, so that the recording's
    Python work (arrays, images, rerun's columns) overlaps the scan loop's compiled steps, which
    release the GIL.

    Every call is queued as it is made and carried out in the same order; an occupancy callable is
    evaluated at once, in the caller's thread, because it reads the grid as it is at that scan.
    :meth:`wants_occupancy` is answered at once too (the wrapped recorder's answer depends on the
    step only). The arrays handed over must not be changed by the caller afterwards (the scan loop
    hands over new arrays each scan). An error raised on the thread is raised again by the next
    call and by :meth:`close`; the queue holds at most ``max_pending`` calls, so a slow recorder
    holds the loop back instead of filling memory.
    """

    def __init__(self, inner: Any, max_pending: int = 32) -> None:
        self._inner = inner
        self.draws_scans = bool(getattr(inner, "draws_scans", True))
        self._calls: queue.Queue[tuple[str, tuple[Any, ...]] | None] = queue.Queue(maxsize=max_pending)
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = threading.Thread(target=self._work, name="recorder", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        while True:
            call = self._calls.get()
            if call is None:
                return
            if self._error is not None:
                continue  # after an error the rest is dropped; the caller sees the error
            name, args = call
            try:
                getattr(self._inner, name)(*args)
            except BaseException as exc:  # handed to the caller's thread by _raise
                self._error = exc

    def _raise(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def _put(self, name: str, *args: Any) -> None:
        self._raise()
        if self._thread is None:
            raise RuntimeError(f"BackgroundRecorder.{name}: the recorder is closed")
        self._calls.put((name, args))

    def _stop(self) -> None:
        """Carry out every queued call and end the thread."""
        if self._thread is not None:
            self._calls.put(None)
            self._thread.join()
            self._thread = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)  # counters such as n_scans (read after close)

    def __enter__(self) -> BackgroundRecorder:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._stop()  # every queued call carried out (the close too, when it was queued)
        if exc_type is None and self._error is not None:
            self._inner.__exit__(type(self._error), self._error, self._error.__traceback__)
            self._raise()
        return self._inner.__exit__(exc_type, exc, tb)

    def close(self) -> None:
        """Queue the wrapped recorder's close: the file is finished on the thread while the caller
        goes on (writing its other outputs); leaving the ``with`` block waits for it."""
        self._put("close")

    def log_plan(self, plan: Floorplan) -> None:
        self._put("log_plan", plan)

    def log_scan(self, *args: Any) -> None:
        self._put("log_scan", *args)

    def wants_occupancy(self, step: int) -> bool:
        return self._inner.wants_occupancy(step)

    def log_occupancy(
        self,
        step: int,
        time: float,
        probability: ArrayLike | Callable[[], ArrayLike],
        resolution: float,
        origin: ArrayLike,
    ) -> None:
        if not self._inner.wants_occupancy(step):
            return
        p = probability() if callable(probability) else probability
        self._put("log_occupancy", step, time, p, resolution, origin)

    def log_rebuilt_map(
        self,
        step: int,
        time: float,
        probability: ArrayLike | Callable[[], ArrayLike],
        resolution: float,
        origin: ArrayLike,
    ) -> None:
        p = probability() if callable(probability) else probability
        self._put("log_rebuilt_map", step, time, p, resolution, origin)

    def log_pose_graph(self, *args: Any) -> None:
        self._put("log_pose_graph", *args)

    def log_final(self, *args: Any) -> None:
        self._put("log_final", *args)
