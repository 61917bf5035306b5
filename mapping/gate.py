"""The moving-landmark gates: the paper's Euclidean test and its dense-scan versions.

The paper (Dorvash, Eslamian and Ahmadzadeh, *Enhanced UKF-based SLAM in dynamic environments:
Euclidean approach*, Algorithm 2 and Fig. 2) keeps a landmark as stationary when the distance the
robot measures at step k+1 agrees, within ``epsilon``, with the distance predicted by the law of
cosines from the distance at step k, the robot's own step length ``d_s`` and the angle ``alpha``
between its direction of travel and the direction to the landmark.

Gate labels (docs/ARCHITECTURE.md): :data:`STATIC`, :data:`MOVING`, :data:`UNCONFIRMED` (no
counterpart in the previous scan, so the two-snapshot test cannot be run) and :data:`NO_RETURN`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from floorplans.errors import ConfigError

__all__ = [
    "GATES",
    "MOVING",
    "NO_RETURN",
    "STATIC",
    "UNCONFIRMED",
    "default_epsilon",
    "euclidean_landmark_test",
    "law_of_cosines_distance",
]

STATIC: int = 0
MOVING: int = 1
UNCONFIRMED: int = 2
NO_RETURN: int = 3

GATES: tuple[str, ...] = ("none", "euclidean", "adaptive")


def law_of_cosines_distance(d_k: ArrayLike, d_s: ArrayLike, alpha: ArrayLike) -> NDArray[np.float64]:
    """The distance a stationary landmark must have at step k+1 (paper, Algorithm 2, line 3).

    Parameters
    ----------
    d_k : array_like
        Measured robot-landmark distance at step k, metres.
    d_s : array_like
        Distance the robot travelled from step k to k+1 (its own odometry), metres.
    alpha : array_like
        Angle at the step-k position between the direction of travel and the direction to the
        landmark, radians (the sign does not matter).

    Returns
    -------
    ndarray
        ``d_hat = sqrt(d_s^2 + d_k^2 - 2 d_s d_k cos(alpha))``, broadcast shape, metres.

    Notes
    -----
    The law of cosines in the triangle (robot at k, robot at k+1, landmark), paper Fig. 2. The
    radicand is clipped at zero against rounding when the robot lands on the landmark.
    """
    d_k = np.asarray(d_k, dtype=np.float64)
    d_s = np.asarray(d_s, dtype=np.float64)
    alpha = np.asarray(alpha, dtype=np.float64)
    radicand = d_s * d_s + d_k * d_k - 2.0 * d_s * d_k * np.cos(alpha)
    return np.sqrt(np.maximum(radicand, 0.0))


def euclidean_landmark_test(
    d_k: ArrayLike, d_next: ArrayLike, d_s: ArrayLike, alpha: ArrayLike, epsilon: float
) -> NDArray[np.bool_]:
    """The paper's moving-landmark test: True where the landmark is kept as stationary.

    Parameters
    ----------
    d_k : array_like
        Measured distances at step k, metres.
    d_next : array_like
        Measured distances at step k+1, metres.
    d_s : array_like
        The robot's step length from its odometry, metres.
    alpha : array_like
        Angle between the direction of travel and the direction to the landmark at step k, radians.
    epsilon : float
        Threshold, metres (:func:`default_epsilon` gives the authors' value).

    Returns
    -------
    ndarray of bool
        ``|d_hat - d_next| <= epsilon`` with ``d_hat`` from :func:`law_of_cosines_distance`
        (paper, Algorithm 2, line 4). NaN inputs (no return) give False.
    """
    if not np.isfinite(epsilon) or epsilon < 0.0:
        raise ConfigError(f"epsilon must be a finite number >= 0 metres, got {epsilon}; pass e.g. default_epsilon()")
    d_hat = law_of_cosines_distance(d_k, d_s, alpha)
    with np.errstate(invalid="ignore"):
        return np.abs(d_hat - np.asarray(d_next, dtype=np.float64)) <= epsilon


def default_epsilon(sigma_x: float, sigma_m: float) -> float:
    """The authors' threshold ``4 sqrt((4 - pi) / 2) sigma_X + 3 sigma_M`` (NOTES.md).

    Parameters
    ----------
    sigma_x : float
        Standard deviation of the robot's position error per step (motion noise), metres.
    sigma_m : float
        Standard deviation of the range measurement, metres.

    Returns
    -------
    float
        Threshold in metres: about 99 % of a Rayleigh-distributed position term plus three
        sigma of the Gaussian range term (0.0862 m for sigma_x = 0.01, sigma_m = 0.02).
    """
    if not (np.isfinite(sigma_x) and sigma_x >= 0.0):
        raise ConfigError(f"sigma_x must be a finite number >= 0 metres, got {sigma_x}")
    if not (np.isfinite(sigma_m) and sigma_m >= 0.0):
        raise ConfigError(f"sigma_m must be a finite number >= 0 metres, got {sigma_m}")
    return float(4.0 * np.sqrt((4.0 - np.pi) / 2.0) * sigma_x + 3.0 * sigma_m)
