"""Angle arithmetic: wrapping, residuals and circular means.

Every heading and bearing of the project is in radians, wrapped to the half-open interval
(-pi, pi] (see docs/ARCHITECTURE.md). Angle arithmetic goes through these helpers so that a
difference of two headings on either side of +-pi is small, and a mean of headings near +-pi
stays near +-pi instead of collapsing towards zero (NOTES.md, erratum 6).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["angle_residual", "circular_mean", "wrap_angle"]

_TWO_PI = 2.0 * np.pi


def wrap_angle(a: ArrayLike) -> NDArray[np.float64] | float:
    """Wrap angles to the half-open interval (-pi, pi].

    Parameters
    ----------
    a : array_like
        Angles in radians, any shape.

    Returns
    -------
    ndarray or float
        ``a`` shifted by a multiple of 2 pi into (-pi, pi], same shape; a Python float for a
        scalar input. ``-pi`` maps to ``+pi``. NaN stays NaN.

    Notes
    -----
    Computed as ``pi - ((pi - a) mod 2 pi)``: with numpy's floor-modulo the inner term lies in
    [0, 2 pi), so the result lies in (-pi, pi].
    """
    arr = np.asarray(a, dtype=np.float64)
    out = np.pi - np.mod(np.pi - arr, _TWO_PI)
    if out.ndim == 0:
        return float(out)
    return out


def angle_residual(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64] | float:
    """The wrapped difference ``wrap(a - b)`` in (-pi, pi].

    Parameters
    ----------
    a, b : array_like
        Angles in radians; broadcast against each other.

    Returns
    -------
    ndarray or float
        The signed smallest rotation from ``b`` to ``a``.
    """
    return wrap_angle(np.subtract(a, b, dtype=np.float64))


def circular_mean(angles: ArrayLike, weights: ArrayLike | None = None, axis: int = 0) -> NDArray[np.float64] | float:
    """Weighted circular mean ``atan2(sum w sin a, sum w cos a)``.

    Parameters
    ----------
    angles : array_like
        Angles in radians.
    weights : array_like, optional
        Weights along ``axis`` (shape ``(angles.shape[axis],)``) or broadcastable to ``angles``.
        They may be negative (unscented-transform weights, Wan and van der Merwe 2000); the
        default is equal weights.
    axis : int
        The axis averaged over.

    Returns
    -------
    ndarray or float
        The mean direction in (-pi, pi], with ``axis`` removed.

    Notes
    -----
    This is the mean direction of directional statistics (Mardia and Jupp, *Directional
    Statistics*, 2000, sec. 2.2.1), used for the sigma-point means of headings and bearings
    (NOTES.md, erratum 6). With negative weights the sums are still those of the scaled
    unscented transform applied to the unit vector (cos a, sin a).
    """
    arr = np.asarray(angles, dtype=np.float64)
    if weights is None:
        w = np.ones(arr.shape[axis])
    else:
        w = np.asarray(weights, dtype=np.float64)
    if w.ndim == 1 and arr.ndim > 1:
        shape = [1] * arr.ndim
        shape[axis] = w.shape[0]
        w = w.reshape(shape)
    s = np.sum(w * np.sin(arr), axis=axis)
    c = np.sum(w * np.cos(arr), axis=axis)
    return wrap_angle(np.arctan2(s, c))
