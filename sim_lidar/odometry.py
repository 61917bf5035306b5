"""Wheel odometry and compass simulation, and the SE(2) helpers they use.

Odometry convention (docs/ARCHITECTURE.md): per step ``k >= 1`` the measured relative pose
``(dx, dy, dtheta)`` from pose ``k - 1`` to pose ``k``, expressed in the frame of pose ``k - 1``;
row 0 is zero. The compass is the measured absolute heading, NaN when there is no compass.

Noise follows the odometry motion model of Thrun, Burgard & Fox, *Probabilistic Robotics*
(2005), sec. 5.4, Table 5.6 (``sample_motion_model_odometry``): the increment is decomposed into
a first rotation ``delta_rot1``, a translation ``delta_trans`` and a second rotation
``delta_rot2``, each corrupted by zero-mean Gaussian noise of variance

- ``alpha1 delta_rot1^2 + alpha2 delta_trans^2`` for the rotations (same for ``delta_rot2``),
- ``alpha3 delta_trans^2 + alpha4 (delta_rot1^2 + delta_rot2^2)`` for the translation,

plus a small floor variance (``rot_floor^2``, ``trans_floor^2``) so that a stationary robot's
odometry is not exact either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from floorplans.errors import ConfigError

_TWO_PI = 2.0 * math.pi
_TRANS_EPS = 1e-9  # m; below this the direction of a translation is undefined and rot1 is 0


def _wrap(a: ArrayLike) -> NDArray[np.float64]:
    """Wrap to (-pi, pi] (the formula of ``mapping.angles.wrap_angle``; sim_lidar must not import mapping)."""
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
            _wrap(p[..., 2] + u[..., 2]),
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
    return np.stack([c * dx + s * dy, -s * dx + c * dy, _wrap(pb[..., 2] - pa[..., 2])], axis=-1)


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
        th = float(_wrap(th))
        out[k] = (x, y, th)
    return out


# ---------------------------------------------------------------------- configuration
@dataclass
class OdometryConfig:
    """Odometry and compass noise (Thrun et al. 2005, sec. 5.4; see the module docstring).

    The defaults describe a wheeled indoor robot: about 5 % standard deviation on rotations,
    3 % on distance, 0.02 rad of heading error per metre driven, 1 cm per radian turned, and a
    compass with 1 degree of noise.
    """

    alpha1: float = 0.05**2  # rotation variance per rotation^2 (unitless): 5 % of each rotation
    alpha2: float = 0.02**2  # rotation variance per translation^2, rad^2/m^2: 0.02 rad per metre
    alpha3: float = 0.03**2  # translation variance per translation^2 (unitless): 3 % of distance
    alpha4: float = 0.01**2  # translation variance per rotation^2, m^2/rad^2: 1 cm per radian
    rot_floor: float = 1e-4  # rad, standard deviation added to each rotation every step
    trans_floor: float = 1e-4  # m, standard deviation added to the translation every step
    compass: bool = True  # whether the robot has a compass (absolute heading sensor)
    compass_sigma_deg: float = 1.0  # degrees, standard deviation of a compass reading

    def __post_init__(self) -> None:
        for name in ("alpha1", "alpha2", "alpha3", "alpha4", "rot_floor", "trans_floor", "compass_sigma_deg"):
            value = getattr(self, name)
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise ConfigError(f"OdometryConfig.{name} must be a number (got {value!r})") from None
            if not math.isfinite(value) or value < 0.0:
                raise ConfigError(
                    f"OdometryConfig.{name} must be a finite number >= 0 (got {value!r}); noise cannot be negative"
                )
            setattr(self, name, value)
        if not isinstance(self.compass, (bool, np.bool_)):
            raise ConfigError(f"OdometryConfig.compass must be True or False (got {self.compass!r})")
        self.compass = bool(self.compass)


# ---------------------------------------------------------------------- simulation
def _check_poses(poses: ArrayLike) -> NDArray[np.float64]:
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
    p = _check_poses(poses)
    out = np.zeros_like(p)
    out[1:] = relative(p[:-1], p[1:])
    return out


def corrupt_odometry(poses: ArrayLike, cfg: OdometryConfig, rng: np.random.Generator) -> NDArray[np.float64]:
    """Noisy odometry increments by the odometry motion model (Thrun et al. 2005, Table 5.6).

    Parameters
    ----------
    poses
        ``(T, 3)`` true poses.
    cfg
        Noise parameters ``alpha1..alpha4`` and floors.
    rng
        Source of the ``3 (T - 1)`` normal draws (rot1, trans, rot2 per step, always drawn).

    Returns
    -------
    ``(T, 3)`` measured increments in the frame of the previous pose; row 0 is zero.

    Notes
    -----
    With the true increment ``(dx, dy, dtheta)``: ``delta_trans = hypot(dx, dy)``,
    ``delta_rot1 = atan2(dy, dx)`` (0 when ``delta_trans`` is negligible),
    ``delta_rot2 = dtheta - delta_rot1``. Each is perturbed by a normal draw of the variances in
    the module docstring, and the measured increment is
    ``(t cos(r1), t sin(r1), r1 + r2)`` from the perturbed ``r1, t, r2``.
    """
    u = true_increments(poses)[1:]
    n = u.shape[0]
    eps = rng.standard_normal((n, 3))
    out = np.zeros((n + 1, 3))
    if n == 0:
        return out
    trans = np.hypot(u[:, 0], u[:, 1])
    rot1 = np.where(trans > _TRANS_EPS, np.arctan2(u[:, 1], u[:, 0]), 0.0)
    rot1 = _wrap(rot1)
    rot2 = _wrap(u[:, 2] - rot1)
    # standard deviations of the three components (square roots of the Table 5.6 variances)
    sd_rot1 = np.sqrt(cfg.alpha1 * rot1**2 + cfg.alpha2 * trans**2 + cfg.rot_floor**2)
    sd_trans = np.sqrt(cfg.alpha3 * trans**2 + cfg.alpha4 * (rot1**2 + rot2**2) + cfg.trans_floor**2)
    sd_rot2 = np.sqrt(cfg.alpha1 * rot2**2 + cfg.alpha2 * trans**2 + cfg.rot_floor**2)
    rot1_hat = rot1 + sd_rot1 * eps[:, 0]
    trans_hat = trans + sd_trans * eps[:, 1]
    rot2_hat = rot2 + sd_rot2 * eps[:, 2]
    out[1:, 0] = trans_hat * np.cos(rot1_hat)
    out[1:, 1] = trans_hat * np.sin(rot1_hat)
    out[1:, 2] = _wrap(rot1_hat + rot2_hat)
    return out


def compass_readings(poses: ArrayLike, cfg: OdometryConfig, rng: np.random.Generator) -> NDArray[np.float64]:
    """Compass: the true heading plus ``N(0, compass_sigma_deg^2)``, wrapped to (-pi, pi].

    Parameters
    ----------
    poses
        ``(T, 3)`` true poses.
    cfg
        Uses ``compass`` and ``compass_sigma_deg``.
    rng
        Source of the ``T`` normal draws (drawn even without a compass, so enabling it does not
        shift later draws).

    Returns
    -------
    ``(T,)`` headings in radians, all NaN when ``cfg.compass`` is False.
    """
    p = _check_poses(poses)
    noise = rng.normal(0.0, math.radians(cfg.compass_sigma_deg), p.shape[0])
    if not cfg.compass:
        return np.full(p.shape[0], np.nan)
    return _wrap(p[:, 2] + noise)
