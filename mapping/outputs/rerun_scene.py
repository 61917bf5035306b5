"""The scene of a recording that is not per scan: the static styles of every entity, the true plan,
the legend, the pose graph of a back end, and the final map, point cloud and comparison image.

Each function takes the recording stream and logs what it names; :class:`mapping.outputs.recording.RerunRecorder`
decides when.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pyarrow as pa
import rerun as rr
from numpy.typing import NDArray

from floorplans.floorplan import Floorplan
from mapping.estimation.gate import MOVING, NO_RETURN, STATIC, UNCONFIRMED
from mapping.outputs.blueprint import comparison_rows, comparison_step, legend_positions, scalar_entity
from mapping.outputs.map_images import plan_outline
from mapping.outputs.recorder import (
    _HEADING,
    COLOR_CLOUD,
    COLOR_COVARIANCE,
    COLOR_EST,
    COLOR_GRAPH_AFTER,
    COLOR_GRAPH_BEFORE,
    COLOR_GRAPH_LOOPS,
    COLOR_GRAPH_SUBMAPS,
    COLOR_HEADING_ERROR,
    COLOR_MOVERS,
    COLOR_MOVING_HALO,
    COLOR_ODOM,
    COLOR_PLAN_OUTLINE,
    COLOR_POSITION_ERROR,
    COLOR_TIMING,
    COLOR_TRUTH,
    COLOR_TRUTH_PATH,
    DRAW_CLOUD,
    DRAW_COVARIANCE,
    DRAW_GRAPH,
    DRAW_LEGEND,
    DRAW_MAP,
    DRAW_MOVERS,
    DRAW_MOVING,
    DRAW_OUTLINE,
    DRAW_PLAN,
    DRAW_POSE,
    DRAW_SCAN,
    DRAW_SUBMAPS,
    DRAW_TRAJ,
    ENTITY_CLOUD,
    ENTITY_COMPARISON,
    ENTITY_COMPARISON_LEGEND,
    ENTITY_COUNTS,
    ENTITY_COVARIANCE,
    ENTITY_FOLLOW_SCREEN,
    ENTITY_GRAPH_AFTER,
    ENTITY_GRAPH_BEFORE,
    ENTITY_GRAPH_LOOPS,
    ENTITY_GRAPH_SUBMAPS,
    ENTITY_LEGEND,
    ENTITY_MAP,
    ENTITY_MOVERS,
    ENTITY_MOVING,
    ENTITY_OCCUPANCY,
    ENTITY_PLAN,
    ENTITY_PLAN_OUTLINE,
    ENTITY_POSE_EST,
    ENTITY_POSE_ODOM,
    ENTITY_POSE_TRUE,
    ENTITY_SCAN,
    ENTITY_TRAJ_EST,
    ENTITY_TRAJ_ODOM,
    ENTITY_TRAJ_TRUE,
    ENTITY_WORLD,
    LABEL_COLORS,
    LABEL_NAMES,
    MARKER_POINTS,
    MOVER_RADIUS_M,
    SCALAR_HEADING_ERROR,
    SCALAR_MS_PER_SCAN,
    SCALAR_POSITION_ERROR,
    TRAJECTORY_ENTITIES,
)
from mapping.outputs.rerun_columns import image_transform


def annotation_context_array(infos: Sequence[rr.AnnotationInfo]) -> pa.Array:
    """The arrow array of ``rr.AnnotationContext(infos)`` (one class per info, no keypoints), built
    with its list types given, as rerun's own conversion builds it and then casts it: the cast is
    pyarrow's compute module, which nothing else in a recording loads (10 MB of the demo's process).
    ``tests/test_recording.py`` checks the array against rerun's conversion."""
    from rerun.components import AnnotationContextBatch
    from rerun.encodings import AnnotationInfoBatch, ClassIdBatch, KeypointPairBatch

    context_t = AnnotationContextBatch._ARROW_DATATYPE  # list<struct<class_id, class_description>>
    elem_t = context_t.value_type
    desc_t = elem_t.field("class_description").type
    n = len(infos)
    none = pa.array([0] * (n + 1), type=pa.int32())  # every class without keypoint annotations or connections
    annotations = pa.ListArray.from_arrays(
        none, AnnotationInfoBatch([]).as_arrow_array(), type=desc_t.field("keypoint_annotations").type
    )
    connections = pa.ListArray.from_arrays(
        none, KeypointPairBatch([]).as_arrow_array(), type=desc_t.field("keypoint_connections").type
    )
    desc = pa.StructArray.from_arrays(
        [AnnotationInfoBatch(infos).as_arrow_array(), annotations, connections], fields=list(desc_t)
    )
    elem = pa.StructArray.from_arrays([ClassIdBatch([i.id for i in infos]).as_arrow_array(), desc], fields=list(elem_t))
    return pa.ListArray.from_arrays(pa.array([0, n], type=pa.int32()), elem, type=context_t)


def log_static_styles(rec: rr.RecordingStream) -> None:
    """The world frame (y up), the gate labels' annotation context and every entity's static style."""
    rec.log(ENTITY_WORLD, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
    rec.log(ENTITY_FOLLOW_SCREEN, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
    rec.log(
        ENTITY_WORLD,
        rr.AnnotationContext(
            annotation_context_array(
                [
                    rr.AnnotationInfo(id=label, label=LABEL_NAMES[label], color=LABEL_COLORS[label])
                    for label in (STATIC, MOVING, UNCONFIRMED, NO_RETURN)
                ]
            )
        ),
        static=True,
    )
    ui = rr.Radius.ui_points
    rec.log(ENTITY_SCAN, rr.Points2D.from_fields(radii=ui(2.0), draw_order=DRAW_SCAN), static=True)
    rec.log(
        ENTITY_MOVING,
        rr.Points2D.from_fields(radii=ui(7.0), colors=COLOR_MOVING_HALO, draw_order=DRAW_MOVING),
        static=True,
    )
    rec.log(
        ENTITY_MOVERS,
        rr.Points2D.from_fields(radii=MOVER_RADIUS_M, colors=COLOR_MOVERS, draw_order=DRAW_MOVERS),
        static=True,
    )
    for path, color in (
        (ENTITY_POSE_EST, COLOR_EST),
        (ENTITY_POSE_TRUE, COLOR_TRUTH),
        (ENTITY_POSE_ODOM, COLOR_ODOM),
    ):
        rec.log(
            path,
            rr.Points2D.from_fields(radii=ui(MARKER_POINTS[path]), colors=color, draw_order=DRAW_POSE[path]),
            static=True,
        )
        rec.log(
            f"{path}/{_HEADING}",
            rr.Arrows2D.from_fields(radii=ui(1.5), colors=color, draw_order=DRAW_POSE[path]),
            static=True,
        )
    rec.log(
        ENTITY_COVARIANCE,
        rr.LineStrips2D.from_fields(colors=COLOR_COVARIANCE, radii=ui(1.5), draw_order=DRAW_COVARIANCE),
        static=True,
    )
    widths = {ENTITY_TRAJ_TRUE: 5.0, ENTITY_TRAJ_ODOM: 1.5, ENTITY_TRAJ_EST: 1.5}
    colors = {ENTITY_TRAJ_TRUE: COLOR_TRUTH_PATH, ENTITY_TRAJ_ODOM: COLOR_ODOM, ENTITY_TRAJ_EST: COLOR_EST}
    for path in TRAJECTORY_ENTITIES:
        rec.log(
            path,
            rr.LineStrips2D.from_fields(colors=colors[path], radii=ui(widths[path]), draw_order=DRAW_TRAJ[path]),
            static=True,
        )
    rec.log(
        ENTITY_CLOUD,
        rr.Points2D.from_fields(colors=COLOR_CLOUD, radii=ui(1.2), draw_order=DRAW_CLOUD),
        static=True,
    )
    series = {
        SCALAR_POSITION_ERROR: ("position error (m)", COLOR_POSITION_ERROR),
        SCALAR_HEADING_ERROR: ("heading error (rad)", COLOR_HEADING_ERROR),
        SCALAR_MS_PER_SCAN: ("ms per scan", COLOR_TIMING),
    }
    for key, (name, color) in series.items():
        rec.log(scalar_entity(key), rr.SeriesLines(colors=color, names=name, widths=1.5), static=True)
    for label in (STATIC, MOVING, UNCONFIRMED, NO_RETURN):
        rec.log(
            f"{ENTITY_COUNTS}/{LABEL_NAMES[label]}",
            rr.SeriesLines(colors=LABEL_COLORS[label], names=LABEL_NAMES[label], widths=1.5),
            static=True,
        )


def legend_items(
    truth: bool, odometry: bool, movers: bool, covariance_scale: float
) -> list[tuple[str, tuple[int, ...]]]:
    """The legend's (name, colour) rows for what was logged."""
    items = [("estimate", COLOR_EST)]
    if truth:
        items += [("truth", COLOR_TRUTH)]
    if odometry:
        items += [("odometry", COLOR_ODOM)]
    scale = covariance_scale
    items += [("2-sigma ellipse" + (f" x{scale:g}" if scale != 1.0 else ""), COLOR_COVARIANCE)]
    items += [("static return", LABEL_COLORS[STATIC]), ("moving", LABEL_COLORS[MOVING])]
    items += [("unconfirmed", LABEL_COLORS[UNCONFIRMED])]
    if movers or truth:
        items += [("true mover", (*COLOR_MOVERS[:3], 255))]
    return items


def log_legend(
    rec: rr.RecordingStream, extent: tuple[float, float, float, float], items: Sequence[tuple[str, tuple[int, ...]]]
) -> None:
    """The colour key below the map (static)."""
    rec.log(
        ENTITY_LEGEND,
        rr.Points2D(
            legend_positions(extent, len(items)),
            colors=[c for _, c in items],
            labels=[name for name, _ in items],
            radii=rr.Radius.ui_points(5.0),
            show_labels=True,
            draw_order=DRAW_LEGEND,
        ),
        static=True,
    )


def log_plan(rec: rr.RecordingStream, plan: Floorplan) -> None:
    """The true floor plan and its outline, static, placed in metres."""
    rec.log(ENTITY_PLAN, image_transform(plan.origin[:2], plan.resolution, plan.height), static=True)
    rec.log(ENTITY_PLAN, rr.Image(plan.to_image(), color_model="L", draw_order=DRAW_PLAN), static=True)
    rec.log(
        ENTITY_PLAN_OUTLINE,
        rr.LineStrips2D(
            plan_outline(plan),
            colors=COLOR_PLAN_OUTLINE,
            radii=rr.Radius.ui_points(0.9),
            draw_order=DRAW_OUTLINE,
        ),
        static=True,
    )


def log_pose_graph(
    rec: rr.RecordingStream,
    after: NDArray[np.float64],
    edges: NDArray[np.int64],
    before: NDArray[np.float64] | None,
    submap_bounds: NDArray[np.float64] | None,
) -> None:
    """The pose graph at the current time: nodes after (and before) optimisation, loop edges, submap boxes."""
    ui = rr.Radius.ui_points
    rec.log(
        ENTITY_GRAPH_AFTER,
        rr.LineStrips2D([after[:, :2]], colors=COLOR_GRAPH_AFTER, radii=ui(1.5), draw_order=DRAW_GRAPH + 1),
    )
    if before is not None:
        rec.log(
            ENTITY_GRAPH_BEFORE,
            rr.LineStrips2D([before[:, :2]], colors=COLOR_GRAPH_BEFORE, radii=ui(1.2), draw_order=DRAW_GRAPH),
        )
    rec.log(
        ENTITY_GRAPH_LOOPS,
        rr.LineStrips2D(
            np.stack([after[edges[:, 0], :2], after[edges[:, 1], :2]], axis=1) if edges.size else [],
            colors=COLOR_GRAPH_LOOPS,
            radii=ui(1.2),
            draw_order=DRAW_GRAPH + 2,
        ),
    )
    if submap_bounds is not None:
        b = np.asarray(submap_bounds, dtype=np.float64).reshape(-1, 4)
        rec.log(
            ENTITY_GRAPH_SUBMAPS,
            rr.Boxes2D(
                mins=b[:, [0, 2]],
                sizes=np.column_stack([b[:, 1] - b[:, 0], b[:, 3] - b[:, 2]]),
                colors=COLOR_GRAPH_SUBMAPS,
                radii=ui(0.8),
                draw_order=DRAW_SUBMAPS,
            ),
        )


def log_final_map(
    rec: rr.RecordingStream, img: NDArray[np.uint8], corner: tuple[float, float], resolution: float
) -> None:
    """The final map in place of the last occupancy snapshot, at the current time."""
    rec.log(ENTITY_OCCUPANCY, rr.Clear(recursive=False))  # the final map replaces the last snapshot
    rec.log(
        ENTITY_MAP,
        image_transform(corner, resolution, img.shape[0]),
        rr.Image(img, color_model="L", draw_order=DRAW_MAP),
    )


def log_cloud(rec: rr.RecordingStream, cloud: NDArray[np.float64]) -> None:
    """The static point cloud at the current time."""
    rec.log(ENTITY_CLOUD, rr.Points2D(cloud.astype(np.float32)))


def log_comparison(rec: rr.RecordingStream, comp: NDArray[np.uint8]) -> tuple[int, int]:
    """The comparison image and its colour key below it, in two columns (pixel units); returns its size."""
    from mapping.evaluation.map_compare import LEGEND, LEGEND_SHORT

    h, w = comp.shape[:2]
    rec.log(ENTITY_COMPARISON, rr.Image(comp, color_model="RGB"))
    names = list(LEGEND)
    rows, step = comparison_rows(), comparison_step(h, w)
    col, row = np.divmod(np.arange(len(names)), rows)
    xy = np.column_stack([(0.25 + 0.5 * col) * w, h + step * (0.45 + row)])
    rec.log(
        ENTITY_COMPARISON_LEGEND,
        rr.Points2D(
            xy.astype(np.float32),
            colors=[LEGEND[n] for n in names],
            labels=[LEGEND_SHORT[n] for n in names],
            radii=rr.Radius.ui_points(4.0),
            show_labels=True,
        ),
    )
    return h, w
