"""Trajectory and map error metrics shared by the landmark study and the dense mapper.

Inputs are times ``(T,)`` in seconds and estimated / true poses ``(T, 3)`` ``(x, y, theta)`` in
the same frame. The estimators start from the known first pose, so :func:`ate_rmse` applies no
alignment; :func:`aligned_ate` first moves the estimate onto the reference by the best rigid
motion, as ``evo_ape -a`` does, for references in another frame. Only the ``x, y`` columns
enter the position metrics.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapping.core.errors import ConfigError
from mapping.core.se2 import align_se2, angle_residual, apply_transform

__all__ = [
    "GateCounts",
    "aligned_ate",
    "ate_rmse",
    "final_error",
    "gate_counts",
    "gate_precision_recall",
    "heading_errors",
    "iae",
    "landmark_map_rmse",
    "pair_by_time",
    "position_errors",
]


def _poses(est: ArrayLike, true: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    e = np.asarray(est, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    if e.ndim != 2 or e.shape[1] < 2 or e.shape != t.shape:
        raise ConfigError(f"estimated poses {e.shape} and true poses {t.shape} must both be (T, 3) (or (T, 2))")
    return e, t


def position_errors(est: ArrayLike, true: ArrayLike) -> NDArray[np.float64]:
    """Per-step position error ``||p_hat(t_k) - p(t_k)||``, ``(T,)`` metres."""
    e, t = _poses(est, true)
    return np.hypot(e[:, 0] - t[:, 0], e[:, 1] - t[:, 1])


def heading_errors(est: ArrayLike, true: ArrayLike) -> NDArray[np.float64]:
    """Per-step absolute heading error, wrapped, ``(T,)`` radians."""
    e, t = _poses(est, true)
    return np.abs(angle_residual(e[:, 2], t[:, 2]))


def iae(times: ArrayLike, est: ArrayLike, true: ArrayLike) -> float:
    """Integral absolute error ``IAE = int ||p_hat(t) - p(t)|| dt`` (paper sec. V-B), metre-seconds.

    Parameters
    ----------
    times : (T,) increasing sample times, seconds
    est, true : (T, 3) estimated and true poses

    Returns
    -------
    float
        The trapezoidal rule over the samples, ``sum_k (t_{k+1} - t_k) (e_k + e_{k+1}) / 2`` with
        ``e_k`` the position error (Coughanowr and LeBlanc, *Process Systems Analysis and
        Control*, 2008, for the IAE criterion). NaN if any error is NaN (a diverged filter).
        Note that the authors' released code computes an RMSE under this name (NOTES.md); that
        figure is :func:`ate_rmse`.
    """
    t = np.asarray(times, dtype=np.float64)
    err = position_errors(est, true)
    if t.shape != err.shape:
        raise ConfigError(f"times {t.shape} must be (T,) matching the poses ({err.shape[0]} rows)")
    if t.size < 2:
        return 0.0
    if np.any(np.diff(t) <= 0):
        raise ConfigError("times must be strictly increasing")
    return float(np.sum(np.diff(t) * 0.5 * (err[1:] + err[:-1])))


def ate_rmse(est: ArrayLike, true: ArrayLike) -> float:
    """Absolute trajectory error: ``sqrt(mean_k ||p_hat_k - p_k||^2)``, metres, without alignment."""
    err = position_errors(est, true)
    return float(np.sqrt(np.mean(err**2))) if err.size else 0.0


def final_error(est: ArrayLike, true: ArrayLike) -> float:
    """Position error at the last sample, metres."""
    err = position_errors(est, true)
    return float(err[-1]) if err.size else 0.0


def landmark_map_rmse(est: ArrayLike, true: ArrayLike, keep: ArrayLike | None = None) -> float:
    """RMSE of landmark position estimates over the selected landmarks, metres.

    Parameters
    ----------
    est : (N, 2) estimated positions, NaN for landmarks not in the map
    true : (N, 2) true positions
    keep : (N,) bool, optional
        Landmarks to score (for the study: the static ones). Only those also present in ``est``
        (finite) count: "correctly kept" landmarks.

    Returns
    -------
    float
        ``sqrt(mean ||m_hat - m||^2)`` over the counted landmarks, NaN if there are none.
    """
    e = np.asarray(est, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    mask = np.all(np.isfinite(e), axis=1)
    if keep is not None:
        mask &= np.asarray(keep, dtype=bool)
    if not mask.any():
        return float("nan")
    d = e[mask] - t[mask]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


@dataclass(frozen=True)
class GateCounts:
    """Confusion counts of a moving-landmark gate over judged observations.

    ``tp`` moving and flagged, ``fp`` static and flagged, ``fn`` moving and not flagged, ``tn``
    static and not flagged. Counts of several runs add (``a + b``, :meth:`pooled`), so pooled
    scores are ratios of summed counts, not means of per-run ratios.
    """

    tp: int = 0
    fp: int = 0
    fn: int = 0
    tn: int = 0

    def __add__(self, other: GateCounts) -> GateCounts:
        return GateCounts(self.tp + other.tp, self.fp + other.fp, self.fn + other.fn, self.tn + other.tn)

    @classmethod
    def pooled(cls, counts: Iterable[GateCounts]) -> GateCounts:
        """The sum of ``counts`` (zero counts for none)."""
        total = cls()
        for c in counts:
            total = total + c
        return total

    @property
    def moving(self) -> int:
        """Judged observations of moving landmarks, ``TP + FN``."""
        return self.tp + self.fn

    @property
    def static(self) -> int:
        """Judged observations of static landmarks, ``FP + TN``."""
        return self.fp + self.tn

    @property
    def precision(self) -> float:
        """``TP / (TP + FP)``; NaN when nothing was flagged."""
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else float("nan")

    @property
    def recall(self) -> float:
        """``TP / (TP + FN)``; NaN without moving observations."""
        return self.tp / self.moving if self.moving else float("nan")

    @property
    def false_positive_rate(self) -> float:
        """``FP / (FP + TN)``; NaN without static observations."""
        return self.fp / self.static if self.static else float("nan")


def gate_counts(flagged: ArrayLike, moving: ArrayLike, judged: ArrayLike | None = None) -> GateCounts:
    """Confusion counts of a moving-landmark gate over observations.

    Parameters
    ----------
    flagged : bool array
        True where the gate called the observation moving.
    moving : bool array (same shape, or broadcastable)
        Ground truth: the landmark was moving.
    judged : bool array, optional
        Observations that count (for example: visible and testable); default all.

    Returns
    -------
    GateCounts
    """
    f = np.asarray(flagged, dtype=bool)
    m = np.broadcast_to(np.asarray(moving, dtype=bool), f.shape)
    j = np.ones_like(f) if judged is None else np.broadcast_to(np.asarray(judged, dtype=bool), f.shape)
    return GateCounts(
        tp=int(np.sum(f & m & j)),
        fp=int(np.sum(f & ~m & j)),
        fn=int(np.sum(~f & m & j)),
        tn=int(np.sum(~f & ~m & j)),
    )


def gate_precision_recall(
    flagged: ArrayLike, moving: ArrayLike, judged: ArrayLike | None = None
) -> tuple[float, float]:
    """Precision and recall of a moving-landmark gate over observations.

    Parameters
    ----------
    flagged, moving, judged
        As for :func:`gate_counts`.

    Returns
    -------
    (precision, recall)
        ``TP / (TP + FP)`` and ``TP / (TP + FN)``; NaN when the denominator is zero. To pool
        several runs, add their :class:`GateCounts` instead of averaging these ratios.
    """
    c = gate_counts(flagged, moving, judged)
    return c.precision, c.recall


def pair_by_time(
    t_est: ArrayLike, est: ArrayLike, t_ref: ArrayLike, ref: ArrayLike, tolerance: float = 1e-3
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The estimate's and the reference's poses at common times: for each reference time, the nearest
    estimate within ``tolerance`` seconds. Two trajectories of equal length whose reference times
    are all equal (a log without time stamps) or equal to the estimate's are paired in order."""
    te, e = np.asarray(t_est, dtype=np.float64), np.asarray(est, dtype=np.float64)
    tr, r = np.asarray(t_ref, dtype=np.float64), np.asarray(ref, dtype=np.float64)
    if len(te) == len(tr) and (np.ptp(tr) == 0.0 or np.array_equal(te, tr)):
        return e, r
    order = np.argsort(te, kind="stable")
    ts, es = te[order], e[order]
    idx = np.clip(np.searchsorted(ts, tr), 0, len(ts) - 1)
    prev = np.clip(idx - 1, 0, len(ts) - 1)
    idx = np.where(np.abs(ts[prev] - tr) < np.abs(ts[idx] - tr), prev, idx)
    ok = np.abs(ts[idx] - tr) <= tolerance
    return es[idx[ok]], r[ok]


def aligned_ate(est: ArrayLike, ref: ArrayLike) -> dict[str, float | int]:
    """Absolute trajectory error after the best SE(2) alignment of ``est`` onto ``ref``.

    Parameters
    ----------
    est, ref : (T, 3) estimated and reference poses at the same times, in any two frames

    Returns
    -------
    dict
        ``rmse_m``, ``max_m``, ``mean_m`` of the position errors ``||R p_hat_k + t - p_k||``
        after the rigid motion ``(R, t)`` that minimises their sum of squares (Umeyama 1991
        without scale, :func:`~mapping.core.se2.align_se2`, the alignment of ``evo_ape -a``),
        ``count`` the number of poses and ``transform`` the motion ``(x, y, theta)``.
    """
    e, t = _poses(est, ref)
    if e.shape[0] < 2:
        raise ConfigError(f"an aligned ATE needs at least 2 poses, got {e.shape[0]}")
    T = align_se2(e[:, :2], t[:, :2])
    moved = apply_transform(T, e if e.shape[1] == 3 else np.column_stack([e, np.zeros(len(e))]))
    d = np.hypot(moved[:, 0] - t[:, 0], moved[:, 1] - t[:, 1])
    return {
        "rmse_m": float(np.sqrt(np.mean(d * d))),
        "max_m": float(d.max()),
        "mean_m": float(d.mean()),
        "count": int(d.shape[0]),
        "transform": [float(v) for v in T],
    }
