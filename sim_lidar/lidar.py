"""The simulated 2D lidar: beam layout and the range-sensor model applied to ray-cast ranges.

Beam layout (:func:`beam_angles`), in the robot frame, counter-clockwise from the robot's x axis:

- ``fov_deg == 360``: ``beams`` angles evenly spaced over the full turn, starting at ``-pi``
  and without a duplicate endpoint: ``-pi + 2 pi k / beams``.
- otherwise: ``beams`` angles from ``-fov/2`` to ``+fov/2`` inclusive (a single beam points
  straight ahead, angle 0).

Sensor model (:func:`measure`), per beam, with every draw from the ``Generator`` passed in:

1. Range noise: ``z = r_true + n`` with ``n ~ N(0, range_noise^2)`` (metres), the Gaussian
   "measurement noise" term of the beam model in Thrun, Burgard & Fox, *Probabilistic Robotics*
   (2005), sec. 6.3. The noisy range is clipped to ``[min_range, max_range]`` so a reported
   range is always one the sensor can report.
2. Dropout: a beam returns nothing with probability ``dropout`` (the failures term of the same
   beam model, reported as a no-return rather than as a max-range reading).
3. No-return rule: a beam whose *true* range is NaN (nothing hit), beyond ``max_range``, below
   ``min_range``, or that dropped out, is reported as NaN with label
   :data:`~sim_lidar.raycast.NO_RETURN`. All other beams keep their ray-cast label.

The draws are made in a fixed order - ``B`` normal variates for the noise, then ``B`` uniform
variates for the dropout - whatever the parameter values, so the same seed gives the same arrays.

Faults of real surfaces (:func:`surface_faults`, applied to the true ranges before the model
above, from a generator of their own so that turning them on changes no other draw):

- **mixed pixels** (Hebert & Krotkov 1992, "3-D measurements from imaging laser radars", Image
  and Vision Computing 10(3)): where two neighbouring beams' true ranges differ by more than
  ``mixed_pixel_min_jump_m`` (a depth edge), the first of the pair returns, with probability
  ``mixed_pixel_prob``, a range ``r_b + w (r_{b+1} - r_b)`` with ``w ~ U(0, 1)``: a point in
  the free space between the two surfaces;
- **dark or glass surfaces**: a beam whose true hit is a wall cell marked dark
  (:attr:`floorplans.Floorplan.dark`) returns nothing with probability ``dark_dropout``.

Angular jitter (:func:`jittered_angles`) perturbs the directions used for *casting* by
``N(0, angular_jitter_deg^2)`` per beam, while the scan reports the nominal angles: the error
shows up as range error, as with a real scanner's encoder jitter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapping.core.errors import ConfigError
from sim_lidar.raycast import NO_RETURN


@dataclass
class LidarConfig:
    """Simulated lidar parameters.

    Validation (in ``__post_init__``) raises :class:`~mapping.core.errors.ConfigError`.
    """

    beams: int = 360  # beams per scan, >= 1
    fov_deg: float = 360.0  # field of view in degrees, in (0, 360]
    min_range: float = 0.1  # m, shortest range reported, in [0, max_range)
    max_range: float = 12.0  # m, longest range reported, finite
    range_noise: float = 0.01  # m, standard deviation of the Gaussian range noise, >= 0
    angular_jitter_deg: float = 0.0  # degrees, standard deviation of each beam's angle error, >= 0
    dropout: float = 0.0  # probability that a beam returns nothing, in [0, 1)
    dark_dropout: float = 0.0  # probability that a beam on a dark or glass wall returns nothing, in [0, 1]
    mixed_pixel_prob: float = 0.0  # probability that a beam at a depth edge returns a mixed range, in [0, 1]
    mixed_pixel_min_jump_m: float = 0.3  # m, range difference of neighbouring beams that makes a depth edge

    def __post_init__(self) -> None:
        for name in ("dark_dropout", "mixed_pixel_prob"):
            value = float(getattr(self, name))
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"LidarConfig.{name} must be a probability in [0, 1] (got {value!r})")
            setattr(self, name, value)
        if not (math.isfinite(float(self.mixed_pixel_min_jump_m)) and float(self.mixed_pixel_min_jump_m) > 0.0):
            raise ConfigError(f"LidarConfig.mixed_pixel_min_jump_m must be > 0 m (got {self.mixed_pixel_min_jump_m!r})")
        self.mixed_pixel_min_jump_m = float(self.mixed_pixel_min_jump_m)
        if isinstance(self.beams, bool) or not isinstance(self.beams, (int, np.integer)) or self.beams < 1:
            raise ConfigError(f"LidarConfig.beams must be an integer >= 1 (got {self.beams!r})")
        self.beams = int(self.beams)
        for name in ("fov_deg", "min_range", "max_range", "range_noise", "angular_jitter_deg", "dropout"):
            value = getattr(self, name)
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise ConfigError(f"LidarConfig.{name} must be a number (got {value!r})") from None
            if not math.isfinite(value):
                raise ConfigError(f"LidarConfig.{name} must be finite (got {value!r})")
            setattr(self, name, value)
        if not 0.0 < self.fov_deg <= 360.0:
            raise ConfigError(f"LidarConfig.fov_deg must be in (0, 360] degrees (got {self.fov_deg!r})")
        if not 0.0 <= self.min_range < self.max_range:
            raise ConfigError(
                f"LidarConfig ranges must satisfy 0 <= min_range < max_range (got min_range={self.min_range!r} m, max_range={self.max_range!r} m)"
            )
        if self.range_noise < 0.0:
            raise ConfigError(f"LidarConfig.range_noise must be >= 0 m (got {self.range_noise!r})")
        if self.angular_jitter_deg < 0.0:
            raise ConfigError(f"LidarConfig.angular_jitter_deg must be >= 0 degrees (got {self.angular_jitter_deg!r})")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"LidarConfig.dropout must be a probability in [0, 1) (got {self.dropout!r})")


def beam_angles(config: LidarConfig) -> NDArray[np.float64]:
    """Nominal beam angles in the robot frame.

    Parameters
    ----------
    config
        The lidar; uses ``beams`` and ``fov_deg``.

    Returns
    -------
    ``(B,)`` float64 radians, counter-clockwise from the robot's x axis (layout in the module
    docstring).
    """
    n = config.beams
    if config.fov_deg >= 360.0:
        return -math.pi + (2.0 * math.pi / n) * np.arange(n, dtype=np.float64)
    if n == 1:
        return np.zeros(1, dtype=np.float64)
    half = math.radians(config.fov_deg) / 2.0
    return np.linspace(-half, half, n, dtype=np.float64)


def jittered_angles(angles: ArrayLike, config: LidarConfig, rng: np.random.Generator) -> NDArray[np.float64]:
    """Beam directions to cast with: ``angles + N(0, angular_jitter_deg^2)`` per beam.

    Parameters
    ----------
    angles
        ``(B,)`` nominal angles in radians (robot or world frame).
    config
        The lidar; uses ``angular_jitter_deg``.
    rng
        Source of the ``B`` normal draws (made even when the jitter is 0).

    Returns
    -------
    ``(B,)`` float64 radians. The scan still reports the nominal ``angles``.
    """
    a = np.asarray(angles, dtype=np.float64).reshape(-1)
    return a + rng.normal(0.0, math.radians(config.angular_jitter_deg), a.shape[0])


def surface_faults(
    true_ranges: ArrayLike,
    labels: ArrayLike,
    dark: ArrayLike | None,
    config: LidarConfig,
    rng: np.random.Generator,
    full_turn: bool = True,
) -> tuple[NDArray[np.float64], NDArray[np.int16]]:
    """Mixed pixels at depth edges and dropouts on dark surfaces (module docstring).

    Parameters
    ----------
    true_ranges
        ``(B,)`` ray-cast ranges in metres, NaN for no hit.
    labels
        ``(B,)`` ground-truth labels.
    dark
        ``(B,)`` bool: the beam's true hit is a dark wall cell (None: none is).
    config
        Uses ``mixed_pixel_prob``, ``mixed_pixel_min_jump_m`` and ``dark_dropout``.
    rng
        Source of ``3 B`` uniform draws (always made): mixed-pixel choice, mix weight, dark dropout.
    full_turn
        The last beam neighbours the first (a 360-degree scan).

    Returns
    -------
    ranges
        ``(B,)`` ranges with the faults (NaN where a dark surface gave nothing).
    labels
        ``(B,)`` labels, :data:`~sim_lidar.raycast.NO_RETURN` where a dark surface gave nothing.
    """
    r = np.array(true_ranges, dtype=np.float64).reshape(-1)
    lab = np.asarray(labels).reshape(-1).astype(np.int16)
    B = r.shape[0]
    pick = rng.random(B)
    w = rng.random(B)
    gone = rng.random(B)
    if B > 1 and config.mixed_pixel_prob > 0.0:
        nxt = np.roll(r, -1)
        with np.errstate(invalid="ignore"):
            edge = np.isfinite(r) & np.isfinite(nxt) & (np.abs(nxt - r) > config.mixed_pixel_min_jump_m)
        if not full_turn:
            edge[-1] = False
        mix = edge & (pick < config.mixed_pixel_prob)
        r[mix] = r[mix] + w[mix] * (nxt[mix] - r[mix])
    if dark is not None and config.dark_dropout > 0.0:
        drop = np.asarray(dark, dtype=bool).reshape(-1) & (gone < config.dark_dropout)
        r[drop] = np.nan
        lab[drop] = NO_RETURN
    return r, lab


def measure(
    true_ranges: ArrayLike,
    labels: ArrayLike,
    config: LidarConfig,
    rng: np.random.Generator,
) -> tuple[NDArray[np.float64], NDArray[np.int16]]:
    """Apply the sensor model (module docstring) to ray-cast ranges.

    Parameters
    ----------
    true_ranges
        ``(B,)`` exact ranges in metres from :meth:`~sim_lidar.raycast.Raycaster.cast`, NaN for
        no hit.
    labels
        ``(B,)`` ground-truth beam labels from the ray caster.
    config
        The lidar; uses ``min_range``, ``max_range``, ``range_noise`` and ``dropout``.
    rng
        Source of the ``B`` normal then ``B`` uniform draws.

    Returns
    -------
    ranges
        ``(B,)`` float64 measured ranges in metres, NaN for no return.
    labels
        ``(B,)`` int16 labels, :data:`~sim_lidar.raycast.NO_RETURN` where the range is NaN.
    """
    r_true = np.asarray(true_ranges, dtype=np.float64).reshape(-1)
    lab = np.asarray(labels).reshape(-1).astype(np.int16)
    if lab.shape != r_true.shape:
        raise ConfigError(f"labels has {lab.shape[0]} entries for {r_true.shape[0]} ranges; pass one label per beam")
    n = rng.normal(0.0, config.range_noise, r_true.shape[0])  # range noise, metres
    dropped = rng.random(r_true.shape[0]) < config.dropout
    with np.errstate(invalid="ignore"):
        no_return = ~(r_true >= config.min_range) | (r_true > config.max_range) | dropped
        z = np.clip(r_true + n, config.min_range, config.max_range)
    z[no_return] = np.nan
    lab[no_return] = NO_RETURN
    return z, lab
