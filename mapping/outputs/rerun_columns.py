"""Rerun's columnar side of a recording: the rows of one entity buffered between sends, the
component columns built from them, and the transform that places an image in world metres."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from mapping.outputs.recorder import TIMELINE_SCAN, TIMELINE_TIME


def image_transform(origin_xy: tuple[float, float], resolution: float, height: int) -> rr.Transform3D:
    """Place an image (row 0 at the top) with its bottom-left corner at ``origin_xy``, in metres."""
    x0, y0 = float(origin_xy[0]), float(origin_xy[1])
    r = float(resolution)
    return rr.Transform3D(translation=[x0, y0 + height * r, 0.0], scale=[r, -r, 1.0])


class Series:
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
        send_rows(rec, path, self.steps, self.times, self.build(self.values))
        self.steps, self.times, self.values = [], [], []


def send_rows(rec: rr.RecordingStream, path: str, steps: Any, times: Any, columns: rr.ComponentColumnList) -> None:
    """One ``send_columns`` call: rows at scan indices ``steps`` and run times ``times`` (seconds)."""
    indexes = [
        rr.TimeColumn(TIMELINE_SCAN, sequence=np.asarray(steps, dtype=np.int64)),
        rr.TimeColumn(TIMELINE_TIME, duration=np.asarray(times, dtype=np.float64)),
    ]
    rec.send_columns(path, indexes=indexes, columns=columns)


def _lengths(values: list[Any], index: int | None = None) -> NDArray[np.int64]:
    rows = values if index is None else [v[index] for v in values]
    return np.fromiter((v.shape[0] for v in rows), dtype=np.int64, count=len(rows))


def point_columns(values: list[NDArray[np.float32]]) -> rr.ComponentColumnList:
    return rr.Points2D.columns(positions=np.concatenate(values)).partition(_lengths(values))


def labelled_point_columns(values: list[tuple[NDArray[np.float32], NDArray[np.uint16]]]) -> rr.ComponentColumnList:
    positions = np.concatenate([v[0] for v in values])
    class_ids = np.concatenate([v[1] for v in values])
    return rr.Points2D.columns(positions=positions, class_ids=class_ids).partition(_lengths(values, 0))


def marker_columns(values: Sequence[NDArray[np.float32]] | NDArray[np.float32]) -> rr.ComponentColumnList:
    return rr.Points2D.columns(positions=np.stack(values))  # one point per row


def arrow_columns(values: Sequence[NDArray[np.float32]] | NDArray[np.float32]) -> rr.ComponentColumnList:
    a = np.stack(values)  # (n, 4): origin xy, vector xy
    return rr.Arrows2D.columns(origins=a[:, :2], vectors=a[:, 2:])


def strip_columns(values: Sequence[NDArray[np.float32]] | NDArray[np.float32]) -> rr.ComponentColumnList:
    return rr.LineStrips2D.columns(strips=np.stack(values))  # (n, vertices, 2): one strip per row


def follow_columns(values: Sequence[NDArray[np.float32]] | NDArray[np.float32]) -> rr.ComponentColumnList:
    xy = np.stack(values)
    return rr.Transform3D.columns(translation=np.column_stack([xy, np.zeros(len(xy), dtype=np.float32)]))


def scalar_columns(values: list[float]) -> rr.ComponentColumnList:
    return rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64))
