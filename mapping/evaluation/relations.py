"""The Freiburg relations metric for SLAM trajectories (Kuemmerle et al. 2009).

Kuemmerle, Steder, Dornhege, Ruhnke, Grisetti, Stachniss and Kleiner, "On measuring the accuracy
of SLAM algorithms", *Autonomous Robots* 27(4), 2009, sec. 3: a trajectory is scored by the
relative motions it implies between pairs of times, not by absolute poses, so the result does not
depend on the trajectory's world frame. Each ground-truth relation ``delta_ij`` is the pose at
``t_j`` expressed in the frame of the pose at ``t_i``, ``delta_ij = inv(T_i) T_j`` (their eq. 1
uses ``x_j (-) x_i``). The estimate gives ``delta*_ij`` the same way, and the error of the
relation is the difference of the two motions: its translational part is the norm of the xy
difference, its rotational part the absolute wrapped yaw difference.

Pose lookup follows the Freiburg ``metricEvaluator`` recipe: the estimated pose at a relation time
is the nearest estimated pose when one lies within ``tolerance`` (0.1 s), else the linear
interpolation of the two poses around that time, with the heading interpolated along the shorter
arc. Relations with a time outside the trajectory's span are skipped and counted.

This module only computes; :func:`mapping.sources.logreader.read_relations` reads relation files.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapping.core.errors import ConfigError, DataFormatError
from mapping.core.se2 import relative, wrap_angle

__all__ = ["INTEL_TIME_OFFSET", "Relations", "RelationsResult", "poses_at", "relations_error", "relative_motion"]

#: Relation time minus log time for the Intel Research Lab log (seconds). The relations carry Unix
#: epoch times while the CARMEN log's logger time starts at 0 (measured, SOURCES.md).
INTEL_TIME_OFFSET = 976052857.335

#: Largest time gap (s) between a relation time and an estimated pose that still counts as "the
#: pose at that time" without interpolation (Freiburg metricEvaluator).
DEFAULT_TOLERANCE = 0.1


@dataclass(frozen=True)
class Relations:
    """Ground-truth relative motions between pairs of times.

    ``t1 (M,)`` and ``t2 (M,)`` are times in seconds; ``delta (M, 3)`` holds ``(dx, dy, dyaw)``,
    the pose at ``t2`` in the frame of the pose at ``t1`` (metres, radians). The z, roll and pitch
    columns of the Freiburg files are dropped: the metric is planar.
    """

    t1: NDArray[np.float64]
    t2: NDArray[np.float64]
    delta: NDArray[np.float64]

    def __post_init__(self) -> None:
        m = np.shape(self.t1)[0] if np.ndim(self.t1) == 1 else -1
        if m < 0 or np.shape(self.t2) != (m,) or np.shape(self.delta) != (m, 3):
            raise DataFormatError(
                f"Relations: t1 (M,), t2 (M,) and delta (M, 3) must agree (got {np.shape(self.t1)}, "
                f"{np.shape(self.t2)}, {np.shape(self.delta)}); build them from one relations file"
            )

    def __len__(self) -> int:
        return int(np.shape(self.t1)[0])


@dataclass(frozen=True)
class RelationsResult:
    """The relation errors of one trajectory and their statistics.

    Statistics are over the relations used (``count``); the standard deviations are population
    standard deviations (ddof = 0). NaN when no relation could be used.
    """

    trans_mean_m: float  # mean translational error, m
    trans_std_m: float  # its standard deviation, m
    trans_max_m: float  # largest translational error, m
    rot_mean_deg: float  # mean absolute rotational error, degrees
    rot_std_deg: float  # its standard deviation, degrees
    rot_max_deg: float  # largest rotational error, degrees
    count: int  # relations scored
    skipped: int  # relations outside the trajectory's time span
    trans_errors_m: NDArray[np.float64] = field(repr=False)  # (count,) per relation, m
    rot_errors_deg: NDArray[np.float64] = field(repr=False)  # (count,) per relation, degrees
    used: NDArray[np.bool_] = field(repr=False)  # (M,) which relations were scored

    def to_dict(self) -> dict[str, Any]:
        """The scalar figures as plain Python numbers (JSON-ready)."""
        return {
            "trans_mean_m": self.trans_mean_m,
            "trans_std_m": self.trans_std_m,
            "trans_max_m": self.trans_max_m,
            "rot_mean_deg": self.rot_mean_deg,
            "rot_std_deg": self.rot_std_deg,
            "rot_max_deg": self.rot_max_deg,
            "count": self.count,
            "skipped": self.skipped,
        }


def _check_trajectory(times: ArrayLike, poses: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    t = np.asarray(times, dtype=np.float64)
    x = np.asarray(poses, dtype=np.float64)
    if t.ndim != 1 or x.shape != (t.shape[0], 3):
        raise DataFormatError(
            f"trajectory: times must be (T,) and poses (T, 3) (got {t.shape} and {x.shape}); pass one pose per time"
        )
    if t.shape[0] == 0:
        raise DataFormatError("trajectory: it has no poses; score a trajectory with at least one pose")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(x))):
        raise DataFormatError("trajectory: times and poses must be finite; drop the NaN rows before scoring")
    order = np.argsort(t, kind="stable")
    return t[order], x[order]


def poses_at(
    times: ArrayLike,
    poses: ArrayLike,
    query: ArrayLike,
    tolerance: float = DEFAULT_TOLERANCE,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Look the trajectory up at the query times: nearest pose within ``tolerance``, else interpolate.

    Parameters
    ----------
    times : (T,) array_like
        Pose times in seconds, in any order (they are sorted stably). Of several poses with the
        nearest time, the first one in the input is taken; a tie between an earlier and a later
        time goes to the earlier.
    poses : (T, 3) array_like
        ``(x, y, theta)`` per time, metres and radians.
    query : (Q,) array_like
        Times to look up, seconds, in the same clock as ``times``.
    tolerance : float
        Largest gap (s) for taking the nearest pose as is (0.1 s in the Freiburg evaluator).

    Returns
    -------
    x : (Q, 3) ndarray
        The poses at the query times (NaN where not available), heading wrapped to (-pi, pi].
    ok : (Q,) ndarray of bool
        False for query times outside ``[times[0] - tolerance, times[-1] + tolerance]``.

    Notes
    -----
    Between poses ``a`` (time ``ta``) and ``b`` (time ``tb``) the position is interpolated
    linearly with ``s = (t - ta) / (tb - ta)``, and the heading as
    ``theta_a + s * wrap(theta_b - theta_a)``, i.e. along the shorter arc.
    """
    if not np.isfinite(tolerance) or tolerance < 0:
        raise ConfigError(f"tolerance must be a finite number of seconds >= 0 (got {tolerance!r})")
    t, x = _check_trajectory(times, poses)
    q = np.atleast_1d(np.asarray(query, dtype=np.float64))
    n = t.shape[0]
    out = np.full((q.shape[0], 3), np.nan)
    ok = np.isfinite(q) & (q >= t[0] - tolerance) & (q <= t[-1] + tolerance)

    # i = first pose at or after q; the nearest pose is i or i - 1
    i = np.clip(np.searchsorted(t, q, side="left"), 0, n - 1)
    prev = np.clip(i - 1, 0, n - 1)
    take_prev = np.abs(q - t[prev]) <= np.abs(t[i] - q)
    # of several poses with the nearest time, the first in the input wins (the sort is stable)
    nearest = np.where(take_prev, np.searchsorted(t, t[prev], side="left"), i)
    near = ok & (np.abs(t[nearest] - q) <= tolerance)
    out[near] = x[nearest[near]]

    interp = ok & ~near  # inside the span, far from any pose: strictly between prev and i
    if np.any(interp):
        a = prev[interp]
        b = i[interp]
        s = ((q[interp] - t[a]) / (t[b] - t[a]))[:, None]
        xy = x[a, :2] + s * (x[b, :2] - x[a, :2])
        theta = x[a, 2] + s[:, 0] * wrap_angle(x[b, 2] - x[a, 2])
        out[interp] = np.column_stack([xy, theta])
    out[ok, 2] = wrap_angle(out[ok, 2])
    return out, ok


def relative_motion(x1: ArrayLike, x2: ArrayLike) -> NDArray[np.float64]:
    """The SE(2) motion ``inv(T1) T2``: pose ``x2`` expressed in the frame of pose ``x1``.

    Parameters
    ----------
    x1, x2 : (..., 3) array_like
        Poses ``(x, y, theta)``, metres and radians.

    Returns
    -------
    (..., 3) ndarray
        ``(R(theta1)^T (p2 - p1), wrap(theta2 - theta1))`` (the pose compounding inverse
        ``x2 (-) x1`` of Smith, Self and Cheeseman 1990; Kuemmerle et al. 2009, eq. 1).
    """
    return relative(x1, x2)


def _stats(e: NDArray[np.float64]) -> tuple[float, float, float]:
    if e.size == 0:
        return float("nan"), float("nan"), float("nan")
    return float(np.mean(e)), float(np.std(e)), float(np.max(e))


def relations_error(
    times: ArrayLike,
    poses: ArrayLike,
    relations: Relations,
    time_offset: float = 0.0,
    tolerance: float = DEFAULT_TOLERANCE,
) -> RelationsResult:
    """Score a trajectory against ground-truth relations (Kuemmerle et al. 2009).

    Parameters
    ----------
    times : (T,) array_like
        Estimated pose times, seconds, in the log's clock.
    poses : (T, 3) array_like
        Estimated poses ``(x, y, theta)``, metres and radians, in any world frame.
    relations : Relations
        Ground-truth relations, times in the relations' clock.
    time_offset : float
        Relation time minus log time, seconds (:data:`INTEL_TIME_OFFSET` for the Intel log,
        0 when both share a clock).
    tolerance : float
        Nearest-pose tolerance of :func:`poses_at`, seconds.

    Returns
    -------
    RelationsResult
        Per relation ``ij``: ``delta*_ij = inv(T*_i) T*_j`` from the estimate (:func:`relative_motion`),
        translational error ``|| xy(delta*_ij) - xy(delta_ij) ||``, rotational error
        ``|wrap(yaw(delta*_ij) - yaw(delta_ij))|``; then mean, std, max and count. A relation with
        either time outside the trajectory's span is skipped and counted in ``skipped``.
    """
    if not np.isfinite(time_offset):
        raise ConfigError(f"time_offset must be a finite number of seconds (got {time_offset!r})")
    t1 = np.asarray(relations.t1, dtype=np.float64) - time_offset
    t2 = np.asarray(relations.t2, dtype=np.float64) - time_offset
    x1, ok1 = poses_at(times, poses, t1, tolerance)
    x2, ok2 = poses_at(times, poses, t2, tolerance)
    used = ok1 & ok2
    est = relative_motion(x1[used], x2[used])
    ref = np.asarray(relations.delta, dtype=np.float64)[used]
    trans = np.hypot(est[:, 0] - ref[:, 0], est[:, 1] - ref[:, 1])
    rot = np.degrees(np.abs(wrap_angle(est[:, 2] - ref[:, 2])))
    tm, ts, tx = _stats(trans)
    rm, rs, rx = _stats(rot)
    return RelationsResult(
        trans_mean_m=tm,
        trans_std_m=ts,
        trans_max_m=tx,
        rot_mean_deg=rm,
        rot_std_deg=rs,
        rot_max_deg=rx,
        count=int(np.count_nonzero(used)),
        skipped=int(used.size - np.count_nonzero(used)),
        trans_errors_m=trans,
        rot_errors_deg=rot,
        used=used,
    )
