"""The rerun blueprint of a recording: which views, fitted to what, with which plots."""

from __future__ import annotations

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray

from mapping.outputs.recorder import (
    ENTITY_CLOUD,
    ENTITY_COUNTS,
    ENTITY_ERRORS,
    ENTITY_FOLLOW_SCREEN,
    ENTITY_LEGEND,
    ENTITY_MAP,
    ENTITY_OTHER,
    ENTITY_PLAN_OUTLINE,
    ENTITY_PLOTS,
    ENTITY_TIMING,
    ENTITY_WORLD,
    FOLLOW_HALF_HEIGHT_M,
    FOLLOW_HALF_WIDTH_M,
    LEGEND_BAND,
    MAP_MARGIN,
    REPLAY_SECONDS,
    SCALAR_GROUPS,
    SCALAR_HEADING_ERROR,
    SCALAR_POSITION_ERROR,
    TIMELINE_SCAN,
    TRAJECTORY_ENTITIES,
)


# ============================================================================================ blueprint
def _map_bounds(extent: tuple[float, float, float, float]) -> rrb.VisualBounds2D:
    """Visual bounds (in the flipped screen frame) holding the extent, a margin and the legend band."""
    xmin, xmax, ymin, ymax = extent
    w, h = max(xmax - xmin, 1e-3), max(ymax - ymin, 1e-3)
    m = MAP_MARGIN * max(w, h)
    return rrb.VisualBounds2D(x_range=[xmin - m, xmax + m], y_range=[-(ymax + m), -(ymin - LEGEND_BAND * h - m)])


def legend_positions(extent: tuple[float, float, float, float], n: int) -> NDArray[np.float32]:
    """``n`` legend markers in two rows below the extent."""
    xmin, xmax, ymin, ymax = extent
    w, h = xmax - xmin, ymax - ymin
    per_row = -(-n // 2)
    row, col = np.divmod(np.arange(n), per_row)
    x = xmin + w * (col + 0.5) / per_row
    y = ymin - LEGEND_BAND * h * (0.25 + 0.45 * row)
    return np.column_stack([x, y]).astype(np.float32)


def comparison_rows() -> int:
    from mapping.evaluation.map_compare import LEGEND

    return -(-len(LEGEND) // 2)


def comparison_step(h: int, w: int) -> float:
    """Row spacing of the comparison legend, in image pixels."""
    return 0.1 * max(h, 0.6 * w)


def build_blueprint(
    extent: tuple[float, float, float, float] | None = None,
    *,
    truth: bool = True,
    comparison: bool = True,
    comparison_size: tuple[int, int] | None = None,
    other: bool = False,
    timing: tuple[float, float, int] | None = None,
    counts_max: float | None = None,
    n_scans: int | None = None,
    first_off_scale: bool = False,
) -> rrb.Blueprint:
    """The layout the recording opens with (rerun 0.46 blueprint API).

    Left, the map (a 2D view fitted to ``extent`` = ``(xmin, xmax, ymin, ymax)`` of the plan or
    the log in metres, plus the legend band below it); in the middle, a view following the robot,
    the final map with the static point cloud and (``comparison``) the map comparison; right, the
    plots: position and heading error (only with ``truth``), points per gate label and time per
    scan (``timing`` = :func:`timing_range`; ``first_off_scale``: the first scan is above its range,
    which the title says), plus ``Other`` when ``other`` scalars were logged.
    Every plot shows the whole run (``TimeAxis`` view range from the first to the last scan).
    ``n_scans`` sets the ``scan`` timeline's frame rate (see the module docstring).
    """
    history = rrb.VisibleTimeRanges(
        timeline=TIMELINE_SCAN,
        start=rrb.TimeRangeBoundary.infinite(),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )
    trails = {f"/{path}": history for path in TRAJECTORY_ENTITIES}
    bounds = _map_bounds(extent) if extent is not None else None
    map_view = rrb.Spatial2DView(
        name="Map: occupancy (greys), true plan (green outline)" if truth else "Map: occupancy (greys)",
        origin="/",
        contents=[f"+ /{ENTITY_WORLD}/**", f"- /{ENTITY_CLOUD}"],
        visual_bounds=bounds,
        overrides=trails,
    )
    follow_view = rrb.Spatial2DView(
        name="Follow robot (true scale)",
        origin=f"/{ENTITY_FOLLOW_SCREEN}",
        contents=[f"+ /{ENTITY_WORLD}/**", f"- /{ENTITY_CLOUD}", f"- /{ENTITY_LEGEND}"],
        visual_bounds=rrb.VisualBounds2D(
            x_range=[-FOLLOW_HALF_WIDTH_M, FOLLOW_HALF_WIDTH_M], y_range=[-FOLLOW_HALF_HEIGHT_M, FOLLOW_HALF_HEIGHT_M]
        ),
        overrides=trails,
    )
    final_view = rrb.Spatial2DView(
        name="Final map and static points (last scan)",
        origin="/",
        contents=[f"+ /{ENTITY_MAP}", f"+ /{ENTITY_CLOUD}", f"+ /{ENTITY_PLAN_OUTLINE}"],
        visual_bounds=bounds,
    )
    middle = [follow_view, final_view]
    if comparison:
        comparison_bounds = None
        if comparison_size is not None:
            h, w = comparison_size
            bottom = h + comparison_step(h, w) * (comparison_rows() + 0.9)
            comparison_bounds = rrb.VisualBounds2D(x_range=[-0.02 * w, 1.02 * w], y_range=[-0.02 * h, bottom])
        middle.append(
            rrb.Spatial2DView(name="Map comparison (last scan)", origin="/comparison", visual_bounds=comparison_bounds)
        )
    whole_run = rrb.TimeAxis(
        view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite()),
        link="Independent",
    )
    no_legend = rrb.PlotLegend(visible=False)
    plots: list[rrb.TimeSeriesView] = []
    if truth:
        plots.append(
            rrb.TimeSeriesView(
                name="Position error (m)",
                origin=f"/{ENTITY_ERRORS}",
                contents=f"/{scalar_entity(SCALAR_POSITION_ERROR)}",
                axis_x=whole_run,
                plot_legend=no_legend,
            )
        )
        plots.append(
            rrb.TimeSeriesView(
                name="Heading error (rad)",
                origin=f"/{ENTITY_ERRORS}",
                contents=f"/{scalar_entity(SCALAR_HEADING_ERROR)}",
                axis_x=whole_run,
                plot_legend=no_legend,
            )
        )
    counts_axis = None
    if counts_max is not None and counts_max > 0:
        counts_axis = rrb.ScalarAxis(range=(0.0, 1.9 * counts_max))  # headroom for the legend at the top
    plots.append(
        rrb.TimeSeriesView(
            name="Points per gate label",
            origin=f"/{ENTITY_COUNTS}",
            axis_x=whole_run,
            axis_y=counts_axis,
            plot_legend=rrb.PlotLegend("RightTop"),
        )
    )
    timing_name, timing_axis = "Time per scan (ms)", None
    if timing is not None:
        lo, hi, off = timing
        timing_axis = rrb.ScalarAxis(range=(lo, hi))
        if off:
            timing_name = f"Time per scan (ms), {off} off scale" + (" (scan 0: JIT warm-up)" if first_off_scale else "")
    plots.append(
        rrb.TimeSeriesView(
            name=timing_name, origin=f"/{ENTITY_TIMING}", axis_x=whole_run, axis_y=timing_axis, plot_legend=no_legend
        )
    )
    if other:
        plots.append(rrb.TimeSeriesView(name="Other", origin=f"/{ENTITY_OTHER}", axis_x=whole_run))
    fps = max(10.0, n_scans / REPLAY_SECONDS) if n_scans else None
    return rrb.Blueprint(
        rrb.Horizontal(
            map_view,
            rrb.Vertical(*middle, row_shares=[35, 25, 40][: len(middle)]),
            rrb.Vertical(*plots),
            column_shares=[48, 24, 28],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE_SCAN, fps=fps, loop_mode="off"),
    )


def scalar_entity(key: str) -> str:
    """The entity path of a scalar series: ``plots/<group>/...`` for the known groups, else ``plots/other/...``."""
    group, sep, rest = key.partition("/")
    if sep and group in SCALAR_GROUPS and rest:
        parts = [ENTITY_PLOTS, group, *(rr.escape_entity_path_part(p) for p in rest.split("/") if p)]
    else:
        parts = [ENTITY_OTHER, *(rr.escape_entity_path_part(p) for p in key.split("/") if p)]
    return "/".join(parts)
