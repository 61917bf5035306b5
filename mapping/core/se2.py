"""SE(2) poses and angle arithmetic: wrapping, residuals, circular means, composition.

Every heading and bearing of the project is in radians, wrapped to the half-open interval
(-pi, pi] (see docs/ARCHITECTURE.md). Angle arithmetic goes through these helpers so that a
difference of two headings on either side of +-pi is small, and a mean of headings near +-pi
stays near +-pi instead of collapsing towards zero (NOTES.md, erratum 6).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from mapping.core.errors import ConfigError
from mapping.core.jit_cache import drop_stale_kernels

__all__ = [
    "align_se2",
    "angle_residual",
    "apply_transform",
    "check_poses",
    "circular_mean",
    "compose",
    "cos_sin",
    "integrate",
    "relative",
    "se2_matrix",
    "true_increments",
    "wrap_angle",
    "wrap_angle_float",
    "wrap_angle_jit",
]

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


def wrap_angle_float(a: float) -> float:
    """:func:`wrap_angle` of one Python float, in plain Python (same formula, same bits).

    Python's float modulo is the floor-modulo of numpy and numba (``fmod``, then ``2 pi`` added
    to a negative remainder), so the three agree bit for bit; this one costs a tenth of a call
    into a compiled kernel from Python.
    """
    y = math.pi - a
    if 0.0 <= y < _TWO_PI:
        return math.pi - y
    return math.pi - y % _TWO_PI


@njit(cache=True, nogil=True, inline="always")
def wrap_angle_jit(a: float) -> float:  # pragma: no cover - compiled
    """:func:`wrap_angle` of one float, callable from numba kernels (same formula, same bits).

    When ``pi - a`` already lies in [0, 2 pi) the modulo returns it unchanged, so it is skipped.
    One turn away on either side the floor-modulo is one subtraction or addition of ``2 pi``,
    written out (``fmod`` is exact, and so is ``y - 2 pi`` for ``y`` in [2 pi, 4 pi) by Sterbenz's
    lemma; for ``y`` in (-2 pi, 0) the floor-modulo adds ``2 pi`` to ``fmod(y) = y``, as here).
    """
    two_pi = 2.0 * math.pi
    y = math.pi - a
    if 0.0 <= y < two_pi:
        return math.pi - y
    if two_pi <= y < 2.0 * two_pi:
        return math.pi - (y - two_pi)
    if -two_pi < y < 0.0:
        return math.pi - (y + two_pi)
    return math.pi - y % two_pi


@njit(cache=True, nogil=True)
def cos_sin(a):  # pragma: no cover - compiled
    """``(cos a, sin a)`` of an array of angles, element by element (the kernels' own values)."""
    c = np.empty(a.shape[0])
    s = np.empty(a.shape[0])
    for i in range(a.shape[0]):
        c[i] = math.cos(a[i])
        s[i] = math.sin(a[i])
    return c, s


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


def _wrap_array(a: ArrayLike) -> NDArray[np.float64]:
    """:func:`wrap_angle` that always returns an array (0-d for a scalar)."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=np.float64), _TWO_PI)


# ---------------------------------------------------------------------- SE(2)
def se2_matrix(pose: ArrayLike) -> NDArray[np.float64]:
    """Homogeneous matrix of a pose.

    Parameters
    ----------
    pose
        ``(..., 3)`` poses ``(x, y, theta)`` in metres and radians.

    Returns
    -------
    ``(..., 3, 3)`` matrices ``[[cos, -sin, x], [sin, cos, y], [0, 0, 1]]`` (the SE(2) group
    element of the pose; e.g. Thrun et al. 2005, sec. 5.2).
    """
    p = np.asarray(pose, dtype=np.float64)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    out = np.zeros((*p.shape[:-1], 3, 3))
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    out[..., 0, 2] = p[..., 0]
    out[..., 1, 2] = p[..., 1]
    out[..., 2, 2] = 1.0
    return out


def compose(pose: ArrayLike, increment: ArrayLike) -> NDArray[np.float64]:
    """SE(2) composition ``pose (+) increment``: apply an increment given in the pose's frame.

    Parameters
    ----------
    pose
        ``(..., 3)`` poses ``(x, y, theta)``.
    increment
        ``(..., 3)`` relative poses ``(dx, dy, dtheta)`` in the frame of ``pose``.

    Returns
    -------
    ``(..., 3)``: ``x + dx cos(theta) - dy sin(theta)``, ``y + dx sin(theta) + dy cos(theta)``,
    ``wrap(theta + dtheta)`` (the pose compounding operator of Smith, Self & Cheeseman 1990).
    """
    p = np.asarray(pose, dtype=np.float64)
    u = np.asarray(increment, dtype=np.float64)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    return np.stack(
        [
            p[..., 0] + c * u[..., 0] - s * u[..., 1],
            p[..., 1] + s * u[..., 0] + c * u[..., 1],
            _wrap_array(p[..., 2] + u[..., 2]),
        ],
        axis=-1,
    )


def relative(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """The increment from pose ``a`` to pose ``b`` in the frame of ``a``: ``(-)a (+) b``.

    Parameters
    ----------
    a, b
        ``(..., 3)`` poses.

    Returns
    -------
    ``(..., 3)`` increments ``u`` with ``compose(a, u) == b`` (up to rounding and angle wrapping).
    """
    pa = np.asarray(a, dtype=np.float64)
    pb = np.asarray(b, dtype=np.float64)
    c, s = np.cos(pa[..., 2]), np.sin(pa[..., 2])
    dx = pb[..., 0] - pa[..., 0]
    dy = pb[..., 1] - pa[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, _wrap_array(pb[..., 2] - pa[..., 2])], axis=-1)


def integrate(start: ArrayLike, increments: ArrayLike) -> NDArray[np.float64]:
    """Dead reckoning: poses from a start pose and per-step increments.

    Parameters
    ----------
    start
        ``(3,)`` the pose at step 0.
    increments
        ``(T, 3)`` increments; row ``k`` moves pose ``k - 1`` to pose ``k`` in the frame of pose
        ``k - 1`` (row 0 is not used).

    Returns
    -------
    ``(T, 3)`` poses, ``p_k = p_{k-1} (+) u_k`` (:func:`compose`).
    """
    u = np.asarray(increments, dtype=np.float64)
    out = np.empty((len(u), 3))
    out[0] = np.asarray(start, dtype=np.float64)
    x, y, th = out[0]
    for k in range(1, len(u)):
        c, s = np.cos(th), np.sin(th)
        x, y, th = x + c * u[k, 0] - s * u[k, 1], y + s * u[k, 0] + c * u[k, 1], th + u[k, 2]
        th = float(_wrap_array(th))
        out[k] = (x, y, th)
    return out


def check_poses(poses: ArrayLike) -> NDArray[np.float64]:
    """``poses`` as a ``(T, 3)`` float64 array, or a ConfigError naming the shape."""
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
        raise ConfigError(f"poses must be a (T, 3) array of (x, y, theta) with T >= 1, got shape {p.shape}")
    return p


def true_increments(poses: ArrayLike) -> NDArray[np.float64]:
    """Exact odometry: the relative pose from step ``k - 1`` to ``k`` in the frame of ``k - 1``.

    Parameters
    ----------
    poses
        ``(T, 3)`` true poses.

    Returns
    -------
    ``(T, 3)`` increments ``(dx, dy, dtheta)``; row 0 is zero.
    """
    p = check_poses(poses)
    out = np.zeros_like(p)
    out[1:] = relative(p[:-1], p[1:])
    return out


def align_se2(
    source: NDArray[np.float64], target: NDArray[np.float64], weights: NDArray[np.float64] | None = None
) -> NDArray[np.float64]:
    """The rigid motion ``(x, y, theta)`` that best maps the ``(N, 2)`` ``source`` points onto ``target``.

    (Weighted) least squares without scale (Umeyama, "Least-squares estimation of transformation
    parameters between two point patterns", IEEE TPAMI 13(4), 1991, eqs. 40-42, in 2D).
    """
    w = np.ones(source.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    mu_s, mu_t = w @ source, w @ target
    A, B = source - mu_s, target - mu_t
    H = (A * w[:, None]).T @ B  # 2x2 weighted cross covariance
    theta = math.atan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
    c, s = math.cos(theta), math.sin(theta)
    t = mu_t - np.array([[c, -s], [s, c]]) @ mu_s
    return np.array([t[0], t[1], theta])


def apply_transform(T: NDArray[np.float64], poses: NDArray[np.float64]) -> NDArray[np.float64]:
    """Poses ``(N, 3)`` moved by the rigid motion ``T = (x, y, theta)`` in the world frame."""
    c, s = math.cos(T[2]), math.sin(T[2])
    out = np.empty_like(poses)
    out[:, 0] = T[0] + c * poses[:, 0] - s * poses[:, 1]
    out[:, 1] = T[1] + s * poses[:, 0] + c * poses[:, 1]
    out[:, 2] = _wrap_array(poses[:, 2] + T[2])
    return out


drop_stale_kernels(__name__)  # cached kernels compile in other modules' kernels: mapping.core.jit_cache
