"""Lidar odometry from KISS-ICP on 2D scans (Vizzo et al., "KISS-ICP: In Defense of Point-to-Point
ICP", IEEE RA-L 8(2), 2023), for the ``--odometry kiss-icp`` mode and as a peer baseline.

KISS-ICP registers 3D points; a 2D scan becomes points ``(x, y, 0)``. Point-to-point ICP on a
planar cloud keeps z, roll and pitch at zero (any of them moves points off the plane, which the z
residuals undo), and the pose is projected back to SE(2) after every scan anyway.

How KISS-ICP predicts the next pose (``kiss_icp.kiss_icp.KissICP.register_frame``, version 1.3):
``initial_guess = last_pose @ last_delta``, where ``last_delta`` is the motion of the previous
step (the constant-velocity model), and the adaptive threshold learns from
``model_deviation = inv(initial_guess) @ new_pose``, the error of that prediction. ``last_delta``
is a plain attribute read once per call, so our odometry increment becomes the initial guess by
setting ``last_delta`` to it just before ``register_frame``: no subclassing is needed, and the
adaptive threshold then adapts to the error of our odometry instead of the constant-velocity
model's. With ``deskew=False`` ``last_delta`` is used for nothing else. Without an increment the
constant-velocity prediction is kept.

A scan with fewer than :data:`MIN_POINTS` returns is not registered: its pose is the prediction
and the local map is not updated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapping.core.errors import ConfigError, DataFormatError
from mapping.core.se2 import compose, true_increments, wrap_angle

__all__ = [
    "MIN_POINTS",
    "KissOdometry",
    "KissOdometryConfig",
    "compose",
    "perturb_increments",
    "pose_increments",
    "run_kiss_odometry",
    "scan_points",
]

#: Fewest returns a scan needs to be registered.
MIN_POINTS = 10


@dataclass
class KissOdometryConfig:
    """KISS-ICP parameters for 2D scans. Validation raises :class:`~mapping.core.errors.ConfigError`."""

    voxel_size: float = 0.05  # m, map voxel; the scan is downsampled at 0.5x and 1.5x (0.1-0.2 for Intel)
    max_range: float = 30.0  # m, farther points are dropped; also the lever arm of rotation errors
    min_range: float = 0.0  # m, nearer points are dropped
    max_points_per_voxel: int = 20  # points kept per map voxel
    initial_threshold: float = 2.0  # m, correspondence threshold before any motion was seen
    min_motion_th: float = 0.1  # m, smallest prediction error that updates the adaptive threshold
    fixed_threshold: float | None = None  # m, a fixed threshold instead of the adaptive one
    max_num_iterations: int = 500  # ICP iterations per scan
    convergence_criterion: float = 1e-4  # ICP stops when the update is smaller
    max_num_threads: int = 1  # 1 keeps runs bit-identical; 0 uses every core

    def __post_init__(self) -> None:
        for name in ("voxel_size", "max_range", "initial_threshold"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"KissOdometryConfig.{name} must be a finite number > 0 (got {value!r})")
        if not (np.isfinite(self.min_range) and 0 <= self.min_range < self.max_range):
            raise ConfigError(
                f"KissOdometryConfig.min_range must be in [0, max_range = {self.max_range}) (got {self.min_range!r})"
            )
        if not (np.isfinite(self.min_motion_th) and self.min_motion_th >= 0):
            raise ConfigError(f"KissOdometryConfig.min_motion_th must be >= 0 m (got {self.min_motion_th!r})")
        if self.fixed_threshold is not None and not (np.isfinite(self.fixed_threshold) and self.fixed_threshold > 0):
            raise ConfigError(
                f"KissOdometryConfig.fixed_threshold must be None or > 0 m (got {self.fixed_threshold!r})"
            )
        for name, low in (("max_points_per_voxel", 1), ("max_num_iterations", 1), ("max_num_threads", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ConfigError(f"KissOdometryConfig.{name} must be an integer >= {low} (got {value!r})")
        if not (np.isfinite(self.convergence_criterion) and self.convergence_criterion > 0):
            raise ConfigError(
                f"KissOdometryConfig.convergence_criterion must be > 0 (got {self.convergence_criterion!r})"
            )

    def to_kiss(self):  # -> kiss_icp.config.KISSConfig (imported lazily: pydantic is slow to import)
        """The equivalent ``kiss_icp.config.KISSConfig`` (deskewing off)."""
        from kiss_icp.config import KISSConfig

        cfg = KISSConfig()
        cfg.data.deskew = False
        cfg.data.max_range = float(self.max_range)
        cfg.data.min_range = float(self.min_range)
        cfg.mapping.voxel_size = float(self.voxel_size)
        cfg.mapping.max_points_per_voxel = int(self.max_points_per_voxel)
        cfg.adaptive_threshold.initial_threshold = float(self.initial_threshold)
        cfg.adaptive_threshold.min_motion_th = float(self.min_motion_th)
        cfg.adaptive_threshold.fixed_threshold = None if self.fixed_threshold is None else float(self.fixed_threshold)
        cfg.registration.max_num_iterations = int(self.max_num_iterations)
        cfg.registration.convergence_criterion = float(self.convergence_criterion)
        cfg.registration.max_num_threads = int(self.max_num_threads)
        return cfg


def _se2_to_matrix(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """Pose ``(x, y, theta)`` as a 4x4 homogeneous transform (rotation about z)."""
    c, s = np.cos(x[2]), np.sin(x[2])
    T = np.eye(4)
    T[0, 0], T[0, 1], T[1, 0], T[1, 1] = c, -s, s, c
    T[0, 3], T[1, 3] = x[0], x[1]
    return T


def _matrix_to_se2(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """The planar part of a 4x4 transform: ``(t_x, t_y, atan2(R_10, R_00))``."""
    return np.array([T[0, 3], T[1, 3], float(wrap_angle(np.arctan2(T[1, 0], T[0, 0])))])


def pose_increments(poses: ArrayLike) -> NDArray[np.float64]:
    """Odometry increments of a trajectory, in the project's convention (docs/ARCHITECTURE.md).

    Parameters
    ----------
    poses : (T, 3) array_like
        ``(x, y, theta)`` per step.

    Returns
    -------
    (T, 3) ndarray
        Row ``k >= 1`` is ``inv(T_{k-1}) T_k``, the motion from pose ``k - 1`` to pose ``k`` in
        the frame of pose ``k - 1``; row 0 is zero.
    """
    x = np.asarray(poses, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise DataFormatError(f"poses must be (T, 3) (got {x.shape}); pass one (x, y, theta) per step")
    return true_increments(x)


def perturb_increments(
    increments: ArrayLike,
    rng: np.random.Generator,
    trans_frac: float = 0.05,
    rot_deg_per_m: float = 2.0,
    rot_frac: float = 0.0,
    scale_error: float = 0.0,
    drift_deg_per_m: float = 0.0,
) -> NDArray[np.float64]:
    """Corrupt odometry increments as wheel odometry is: random noise plus a systematic error.

    Parameters
    ----------
    increments : (T, 3) array_like
        ``(dx, dy, dtheta)`` per step (metres, radians).
    rng : numpy.random.Generator
        Source of the ``(T, 3)`` standard normal draws (one call, so a seed gives the same noise).
    trans_frac : float
        Standard deviation of the noise on ``dx`` and on ``dy``, as a fraction of the step
        length ``d = hypot(dx, dy)``.
    rot_deg_per_m : float
        Standard deviation of the noise on ``dtheta`` from translation, degrees per metre of ``d``
        (Thrun's ``alpha2``).
    rot_frac : float
        Standard deviation of the noise on ``dtheta`` from rotation, as a fraction of ``|dtheta|``
        (Thrun's ``alpha1``): a turn on the spot is noisy too.
    scale_error : float
        Systematic wheel-scale error: every ``(dx, dy)`` is multiplied by ``1 + scale_error``.
    drift_deg_per_m : float
        Systematic heading drift, degrees per metre of ``d`` (unequal wheel radii).

    Returns
    -------
    (T, 3) ndarray
        ``(1 + s) dx + trans_frac d n_x``, ``(1 + s) dy + trans_frac d n_y``,
        ``wrap(dtheta + rad(drift) d + sqrt((rad(rot_deg_per_m) d)^2 + (rot_frac dtheta)^2) n_theta)``
        with ``n ~ N(0, 1)`` (Thrun, Burgard and Fox, *Probabilistic Robotics*, 2005, Sec. 5.4,
        Table 5.6, the odometry motion model's variances, and Borenstein and Feng, "Measurement
        and correction of systematic odometry errors in mobile robots", IEEE TRA 12(6), 1996,
        for the scale and drift). With the last three 0 the draws are those of the plain model.
    """
    u = np.asarray(increments, dtype=np.float64)
    if u.ndim != 2 or u.shape[1] != 3:
        raise DataFormatError(f"increments must be (T, 3) (got {u.shape}); pass one (dx, dy, dtheta) per step")
    for name, value in (("trans_frac", trans_frac), ("rot_deg_per_m", rot_deg_per_m), ("rot_frac", rot_frac)):
        if not (np.isfinite(value) and value >= 0):
            raise ConfigError(f"{name} must be a finite number >= 0 (got {value!r})")
    if not (np.isfinite(scale_error) and abs(scale_error) < 1.0 and np.isfinite(drift_deg_per_m)):
        raise ConfigError(
            f"scale_error must be in (-1, 1) and drift_deg_per_m finite (got {scale_error!r}, {drift_deg_per_m!r})"
        )
    n = rng.standard_normal(u.shape)
    d = np.hypot(u[:, 0], u[:, 1])
    out = u.copy()
    out[:, 0] = (1.0 + scale_error) * u[:, 0] + trans_frac * d * n[:, 0]
    out[:, 1] = (1.0 + scale_error) * u[:, 1] + trans_frac * d * n[:, 1]
    sigma_rot = np.hypot(np.radians(rot_deg_per_m) * d, rot_frac * np.abs(u[:, 2]))
    out[:, 2] = wrap_angle(u[:, 2] + np.radians(drift_deg_per_m) * d + sigma_rot * n[:, 2])
    return out


def scan_points(ranges: ArrayLike, angles: ArrayLike) -> NDArray[np.float64]:
    """The returns of one scan as points ``(N, 2)`` in the robot frame (NaN beams dropped)."""
    r = np.asarray(ranges, dtype=np.float64)
    a = np.asarray(angles, dtype=np.float64)
    if r.shape != a.shape or r.ndim != 1:
        raise DataFormatError(f"ranges and angles must both be (B,) (got {r.shape} and {a.shape})")
    m = np.isfinite(r)
    return np.column_stack([r[m] * np.cos(a[m]), r[m] * np.sin(a[m])])


class KissOdometry:
    """Scan-by-scan KISS-ICP odometry in SE(2).

    Parameters
    ----------
    config : KissOdometryConfig, optional
        The KISS-ICP parameters; defaults suit the simulated lidar (voxel 0.05 m).
    initial_pose : (3,) array_like
        The world pose of the first scan; every returned pose is ``initial_pose (+) p`` with ``p``
        KISS-ICP's pose in the frame of the first scan.
    """

    def __init__(self, config: KissOdometryConfig | None = None, initial_pose: ArrayLike = (0.0, 0.0, 0.0)) -> None:
        from kiss_icp.kiss_icp import KissICP

        self.config = config if config is not None else KissOdometryConfig()
        self._icp = KissICP(self.config.to_kiss())
        self._origin = np.asarray(initial_pose, dtype=np.float64).reshape(3)
        self._frames = 0

    @property
    def frames(self) -> int:
        """Scans given to :meth:`register` so far."""
        return self._frames

    def register(self, points_xy: ArrayLike, initial_guess: ArrayLike | None = None) -> NDArray[np.float64]:
        """Register one scan and return its world pose ``(x, y, theta)``.

        Parameters
        ----------
        points_xy : (N, 2) array_like
            The scan's returns in the robot frame, metres (see :func:`scan_points`).
        initial_guess : (3,) array_like, optional
            The odometry increment ``(dx, dy, dtheta)`` from the previous scan, in the previous
            scan's frame; KISS-ICP starts its search at ``previous pose (+) initial_guess``. None
            keeps KISS-ICP's constant-velocity prediction. Ignored for the first scan, whose pose
            is ``initial_pose``.
        """
        p = np.asarray(points_xy, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 2:
            raise DataFormatError(f"points_xy must be (N, 2) (got {p.shape}); pass the scan's returns as x, y")
        p = p[np.all(np.isfinite(p), axis=1)]
        icp = self._icp
        if initial_guess is not None and self._frames > 0:
            u = np.asarray(initial_guess, dtype=np.float64).reshape(3)
            if not np.all(np.isfinite(u)):
                raise DataFormatError(f"initial_guess must be finite (got {u}); pass None to use KISS-ICP's prediction")
            icp.last_delta = _se2_to_matrix(u)
        if p.shape[0] < MIN_POINTS:
            predicted = icp.last_pose @ icp.last_delta
            icp.last_pose = _se2_to_matrix(_matrix_to_se2(predicted))
        else:
            frame = np.ascontiguousarray(np.column_stack([p, np.zeros(p.shape[0])]))
            previous = icp.last_pose
            icp.register_frame(frame, np.zeros(frame.shape[0]))
            # keep the state planar: drop the tiny z, roll and pitch ICP may leave
            icp.last_pose = _se2_to_matrix(_matrix_to_se2(icp.last_pose))
            icp.last_delta = np.linalg.inv(previous) @ icp.last_pose
        self._frames += 1
        return compose(self._origin, _matrix_to_se2(icp.last_pose))


def run_kiss_odometry(
    ranges: ArrayLike,
    angles: ArrayLike,
    config: KissOdometryConfig | None = None,
    increments: ArrayLike | None = None,
    initial_pose: ArrayLike = (0.0, 0.0, 0.0),
) -> NDArray[np.float64]:
    """Run :class:`KissOdometry` over a sequence of scans.

    Parameters
    ----------
    ranges : (S, B) array_like
        Ranges in metres, NaN for no return.
    angles : (B,) array_like
        Beam angles in the robot frame, radians.
    config : KissOdometryConfig, optional
        KISS-ICP parameters.
    increments : (S, 3) array_like, optional
        Odometry increments used as initial guesses (row ``k`` from scan ``k - 1`` to ``k``; row
        0 ignored), e.g. :func:`pose_increments` of the log's scan poses. None: constant velocity.
    initial_pose : (3,) array_like
        The world pose of scan 0.

    Returns
    -------
    (S, 3) ndarray
        The pose of each scan.
    """
    r = np.asarray(ranges, dtype=np.float64)
    a = np.asarray(angles, dtype=np.float64)
    if r.ndim != 2 or a.shape != (r.shape[1],):
        raise DataFormatError(f"ranges must be (S, B) and angles (B,) (got {r.shape} and {a.shape})")
    u = None if increments is None else np.asarray(increments, dtype=np.float64)
    if u is not None and u.shape != (r.shape[0], 3):
        raise DataFormatError(f"increments must be (S, 3) = ({r.shape[0]}, 3) (got {u.shape})")
    odometry = KissOdometry(config, initial_pose)
    poses = np.empty((r.shape[0], 3))
    for k in range(r.shape[0]):
        poses[k] = odometry.register(scan_points(r[k], a), None if u is None else u[k])
    return poses
