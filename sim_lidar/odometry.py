"""Wheel odometry and compass simulation.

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

Systematic errors, which no zero-mean model covers (Borenstein & Feng 1996, "Measurement and
correction of systematic odometry errors in mobile robots", IEEE T-RA 12(6)): a wheel-scale error
multiplies every measured translation by ``1 + wheel_scale_error``, and unequal wheel diameters
add ``heading_drift_deg_per_m`` degrees of rotation per metre driven. The compass reads the true
heading plus a constant ``compass_bias_deg``, a slow random-walk drift of
``compass_drift_deg_per_sqrt_s`` degrees per square-root second, and white noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapping.core.errors import ConfigError
from mapping.core.se2 import check_poses, true_increments, wrap_angle

_TRANS_EPS = 1e-9  # m; below this the direction of a translation is undefined and rot1 is 0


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
    wheel_scale_error: float = 0.0  # fraction added to every measured translation (0.015 = 1.5 % too long)
    heading_drift_deg_per_m: float = 0.0  # degrees of rotation the odometry adds per metre driven
    compass_bias_deg: float = 0.0  # degrees, constant compass offset
    compass_drift_deg_per_sqrt_s: float = 0.0  # degrees per sqrt(second), random-walk drift of the compass

    def __post_init__(self) -> None:
        for name in ("wheel_scale_error", "heading_drift_deg_per_m", "compass_bias_deg"):
            value = getattr(self, name)
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise ConfigError(f"OdometryConfig.{name} must be a number (got {value!r})") from None
            if not math.isfinite(value) or abs(value) > (0.5 if name == "wheel_scale_error" else 90.0):
                raise ConfigError(f"OdometryConfig.{name} = {value!r} is not a plausible systematic error")
            setattr(self, name, value)
        for name in (
            "alpha1",
            "alpha2",
            "alpha3",
            "alpha4",
            "rot_floor",
            "trans_floor",
            "compass_sigma_deg",
            "compass_drift_deg_per_sqrt_s",
        ):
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
    rot1 = wrap_angle(rot1)
    rot2 = wrap_angle(u[:, 2] - rot1)
    # standard deviations of the three components (square roots of the Table 5.6 variances)
    sd_rot1 = np.sqrt(cfg.alpha1 * rot1**2 + cfg.alpha2 * trans**2 + cfg.rot_floor**2)
    sd_trans = np.sqrt(cfg.alpha3 * trans**2 + cfg.alpha4 * (rot1**2 + rot2**2) + cfg.trans_floor**2)
    sd_rot2 = np.sqrt(cfg.alpha1 * rot2**2 + cfg.alpha2 * trans**2 + cfg.rot_floor**2)
    rot1_hat = rot1 + sd_rot1 * eps[:, 0]
    trans_hat = trans + sd_trans * eps[:, 1]
    rot2_hat = rot2 + sd_rot2 * eps[:, 2]
    trans_hat = trans_hat * (1.0 + cfg.wheel_scale_error)
    out[1:, 0] = trans_hat * np.cos(rot1_hat)
    out[1:, 1] = trans_hat * np.sin(rot1_hat)
    out[1:, 2] = wrap_angle(rot1_hat + rot2_hat + math.radians(cfg.heading_drift_deg_per_m) * trans)
    return out


def compass_readings(
    poses: ArrayLike, cfg: OdometryConfig, rng: np.random.Generator, dt: float = 0.1
) -> NDArray[np.float64]:
    """Compass: the true heading plus bias, drift and ``N(0, compass_sigma_deg^2)``, wrapped to (-pi, pi].

    Parameters
    ----------
    poses
        ``(T, 3)`` true poses.
    cfg
        Uses ``compass`` and ``compass_sigma_deg``.
    rng
        Source of the ``T`` normal draws of the white noise, then ``T`` of the drift's steps (all
        drawn even without a compass or drift, so enabling them does not shift other draws).
    dt
        Seconds per step (the drift's random walk has variance ``drift^2 dt`` per step).

    Returns
    -------
    ``(T,)`` headings in radians, all NaN when ``cfg.compass`` is False.
    """
    p = check_poses(poses)
    noise = rng.normal(0.0, math.radians(cfg.compass_sigma_deg), p.shape[0])
    steps = rng.standard_normal(p.shape[0])
    if not cfg.compass:
        return np.full(p.shape[0], np.nan)
    offset = math.radians(cfg.compass_bias_deg)
    if cfg.compass_drift_deg_per_sqrt_s > 0.0:
        offset = offset + np.cumsum(steps) * math.radians(cfg.compass_drift_deg_per_sqrt_s) * math.sqrt(dt)
    return wrap_angle(p[:, 2] + offset + noise)
