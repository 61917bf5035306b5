"""Scan-to-map pose filter: a UKF over the robot pose ``(x, y, theta)`` with dense lidar updates.

Prediction uses the odometry increment with the process noise ``Q`` of the odometry motion
model (Thrun, Burgard and Fox, *Probabilistic Robotics*, 2005, sec. 5.4, Table 5.6), computed
from the *configured* noise levels; an optional compass reading corrects the heading. The update
treats every gated static point of a scan as a landmark of the static point map built so far:
each point is associated with a soft target on the map near it (the nearest map points within a
cut-off, blended: :func:`mapping.estimation.point_map._soft_nearest_one`) and the measurement model
is the paper's range and bearing from the pose (Thrun et al. 2005, eq. 6.40). The update is iterated with re-association,
a fixed number of passes; each pass restarts from the predicted ``(x, P)`` (so information is
not counted twice) and down-weights outliers with Huber weights and Tukey's biweight, which falls
smoothly to zero at the association cut-off and at a chi-square bound. No weight jumps and no
early stop flips, so a last-bit change of the input moves the estimate by about as much.

With ``m`` scalar measurements and a diagonal ``R`` the innovation covariance
``S = Zc^T W Zc + R`` (``Zc`` the ``(2n+1, m)`` centred measurement sigma points, ``W = diag(Wc)``)
is never formed: by the Woodbury identity (Woodbury 1950; Simon 2006, sec. 1.1.2)

    S^-1 = R^-1 - R^-1 Zc^T (I + W A)^-1 W Zc R^-1,   A = Zc R^-1 Zc^T  ((2n+1) x (2n+1)),

so the gain ``K = Pxz S^-1`` and ``K S K^T = Pxz S^-1 Pxz^T`` need only ``A`` and
``g = Zc R^-1 nu``. ``Wc_0`` may be negative, so ``I + W A`` is solved by LU, never Cholesky.

The static point map (:class:`mapping.estimation.point_map.PointMap`) is a voxel grid of running point means, searched by
rings of voxels around each query: insertion and lookup are linear in the number of points and
need no tree rebuild. Scans are inserted densified along their surfaces (a point every half
voxel between neighbouring returns of one surface): with map points only at the previous scans'
beam spacing, nearest-neighbour residuals share one along-surface offset and bias the heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.linalg import LinAlgError
from numpy.typing import ArrayLike, NDArray

from mapping.core.errors import ConfigError, EstimationError
from mapping.core.jit_cache import drop_stale_kernels
from mapping.core.se2 import cos_sin, wrap_angle, wrap_angle_float, wrap_angle_jit
from mapping.estimation.point_map import PointMap, _soft_nearest_one, densified_scan_points
from mapping.estimation.ukf import MerweScaledSigmaPoints, make_residual_fn

__all__ = [
    "FilterNoise",
    "OdometryBias",
    "ScanFilterConfig",
    "ScanPoseFilter",
    "ScanUpdateInfo",
    "odometry_covariance",
    "woodbury_update",
]

Array = NDArray[np.float64]

_pose_residual = make_residual_fn((2,))


# ---------------------------------------------------------------------------------- config
@dataclass
class FilterNoise:
    """The noise levels the filter *assumes*: its own configuration, never read from a simulator.

    The defaults describe a wheeled indoor robot with a 1 cm lidar and a 1 degree compass, the
    kind of specification a robot's designer has. They happen to equal the simulator's default
    sensor noise; change them here (``mapper.noise``) when the robot differs.
    """

    alpha1: float = 0.05**2  # rotation variance per rotation^2
    alpha2: float = 0.02**2  # rotation variance per translation^2, rad^2/m^2
    alpha3: float = 0.03**2  # translation variance per translation^2
    alpha4: float = 0.01**2  # translation variance per rotation^2, m^2/rad^2
    rot_floor: float = 1e-4  # rad, std added to each rotation per step
    trans_floor: float = 1e-4  # m, std added to the translation per step
    range_sigma: float = 0.01  # m, lidar range noise std
    bearing_sigma: float = 1e-3  # rad, lidar bearing noise std (encoder jitter)
    compass_sigma: float = math.radians(1.0)  # rad, compass noise std
    scale_sigma: float = 0.03  # prior std of the odometry's distance scale factor (OdometryBias)
    drift_sigma: float = math.radians(1.0)  # rad/m, prior std of the odometry's heading drift per metre
    scale_walk: float = 1e-3  # per sqrt(m) driven, random walk of the scale factor
    drift_walk: float = math.radians(0.02)  # rad/m per sqrt(m) driven, random walk of the heading drift

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"FilterNoise.{name}={value!r}: noise must be a finite number >= 0")
        if self.range_sigma <= 0.0 or self.bearing_sigma <= 0.0:
            raise ConfigError("FilterNoise.range_sigma and bearing_sigma must be > 0 so that R is invertible")


@dataclass
class ScanFilterConfig:
    """Parameters of the scan-to-map UKF."""

    voxel_size: float = 0.05  # m, side of a static-map voxel (one mean point per voxel)
    max_correspondence: float = 0.30  # m, association cut-off (the weight falls smoothly to zero there)
    iterations: int = 3  # update passes with re-association, 1..10
    coarse_stride: int = 3  # passes before the last use every coarse_stride-th point
    huber_k: float = 2.0  # normalised residual beyond which Huber down-weights a point
    chi2_cut: float = 16.0  # 2-dof chi-square bound where a point's Tukey weight reaches zero (~99.97 %)
    map_sigma: float | None = None  # m, std of a map point's position; None: voxel_size / sqrt(6)
    r_inflation: float = 1.0  # R is multiplied by this (> 1 when scan points' errors are correlated)
    densify_jump_abs: float = 0.10  # m; neighbouring returns closer than this + densify_jump_rel * range
    densify_jump_rel: float = 0.10  # are one surface, densified in the map (0 and 0: off)
    densify_spacing: float = 0.5  # voxels; spacing of the points added between surface neighbours
    max_points: int = 0  # points used per update, evenly subsampled; 0 = all
    use_compass: bool = True  # fuse compass readings when given
    odometry_bias: bool = True  # estimate the odometry's scale factor and heading drift (OdometryBias)
    sigma_alpha: float = 0.5  # sigma-point spread alpha (0, 1]
    sigma_beta: float = 2.0  # sigma-point beta
    sigma_kappa: float = 0.0  # sigma-point kappa
    initial_sigma_xy: float = 1e-3  # m, std of the known start position
    initial_sigma_theta: float = 1e-3  # rad, std of the known start heading

    def __post_init__(self) -> None:
        for name in ("voxel_size", "max_correspondence", "huber_k", "chi2_cut", "r_inflation", "densify_spacing"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"ScanFilterConfig.{name}={value!r}: must be a positive finite number")
        if not 1 <= int(self.iterations) <= 10:
            raise ConfigError(f"ScanFilterConfig.iterations={self.iterations}: use 1..10 update passes")
        if int(self.coarse_stride) < 1:
            raise ConfigError(f"ScanFilterConfig.coarse_stride={self.coarse_stride}: use 1 (every point) or more")
        if int(self.max_points) < 0:
            raise ConfigError(f"ScanFilterConfig.max_points={self.max_points}: use 0 (all points) or a positive count")
        if self.map_sigma is not None and not (math.isfinite(self.map_sigma) and self.map_sigma >= 0.0):
            raise ConfigError(f"ScanFilterConfig.map_sigma={self.map_sigma!r}: give metres >= 0 or None")
        if not 0.0 < self.sigma_alpha <= 1.0:
            raise ConfigError(f"ScanFilterConfig.sigma_alpha={self.sigma_alpha}: must be in (0, 1]")
        for name in ("initial_sigma_xy", "initial_sigma_theta"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"ScanFilterConfig.{name}={value!r}: must be a positive std")


# ---------------------------------------------------------------------------------- motion model
def odometry_covariance(x: ArrayLike, u: ArrayLike, noise: FilterNoise) -> Array:
    """Process noise ``Q`` of one odometry increment in world coordinates.

    Parameters
    ----------
    x : array_like, shape (3,)
        The pose before the increment.
    u : array_like, shape (3,)
        The measured increment ``(dx, dy, dtheta)`` in the frame of ``x``.
    noise : FilterNoise
        The assumed ``alpha1..alpha4`` and floors.

    Returns
    -------
    ndarray, shape (3, 3)
        ``Q = V M V^T`` (Thrun et al. 2005, Table 7.1, lines 3-6, for the odometry model): ``M``
        holds the Table 5.6 variances of ``(delta_rot1, delta_trans, delta_rot2)`` and ``V`` the
        Jacobian of the pose after the increment with respect to them.
    """
    x = np.asarray(x, dtype=np.float64).reshape(3)
    u = np.asarray(u, dtype=np.float64).reshape(3)
    n = noise
    return _odometry_q(x[2], u[0], u[1], u[2], n.alpha1, n.alpha2, n.alpha3, n.alpha4, n.rot_floor**2, n.trans_floor**2)


@njit(cache=True, nogil=True)
def _odometry_q(theta, dx, dy, dth, a1, a2, a3, a4, rot_var0, trans_var0):  # pragma: no cover - compiled
    trans = math.hypot(dx, dy)
    rot1 = math.atan2(dy, dx) if trans > 1e-9 else 0.0
    rot2 = wrap_angle_jit(dth - rot1)
    m0 = a1 * rot1 * rot1 + a2 * trans * trans + rot_var0
    m1 = a3 * trans * trans + a4 * (rot1 * rot1 + rot2 * rot2) + trans_var0
    m2 = a1 * rot2 * rot2 + a2 * trans * trans + rot_var0
    h = theta + rot1
    V = np.array([[-trans * math.sin(h), math.cos(h), 0.0], [trans * math.cos(h), math.sin(h), 0.0], [1.0, 0.0, 1.0]])
    Q = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            Q[i, j] = V[i, 0] * m0 * V[j, 0] + V[i, 1] * m1 * V[j, 1] + V[i, 2] * m2 * V[j, 2]
    return Q


@njit(cache=True, nogil=True)
def _sigmas_fast(x, P, scale):  # pragma: no cover - compiled
    """Sigma points ``x +- columns of chol(scale P)`` (NOTES.md erratum 2); raises if P is not PD."""
    n = x.shape[0]
    L = np.linalg.cholesky(scale * P)
    out = np.empty((2 * n + 1, n))
    for q in range(n):
        out[0, q] = x[q]
    for i in range(n):
        for q in range(n):
            out[1 + i, q] = x[q] + L[q, i]
            out[1 + n + i, q] = x[q] - L[q, i]
    return out


@njit(cache=True, nogil=True)
def _compass_update(x, P, heading, var_c):  # pragma: no cover - compiled
    """Kalman update with ``H = [0, 0, 1]``: see :meth:`ScanPoseFilter.update_compass`."""
    S = P[2, 2] + var_c  # innovation variance
    K = P[:, 2] / S  # gain (3,)
    nu = wrap_angle_jit(heading - x[2])  # innovation
    x_new = x + K * nu
    x_new[2] = wrap_angle_jit(x_new[2])
    return x_new, P - np.outer(K, K) * S


@njit(cache=True, nogil=True)
def _predict_fast(sigmas, u, Q, Wm, Wc):  # pragma: no cover - compiled
    """Unscented transform of ``sigma (+) u`` with a circular heading mean, plus ``Q``."""
    k = sigmas.shape[0]
    f = np.empty((k, 3))
    for i in range(k):
        c = math.cos(sigmas[i, 2])
        s = math.sin(sigmas[i, 2])
        f[i, 0] = sigmas[i, 0] + c * u[0] - s * u[1]
        f[i, 1] = sigmas[i, 1] + s * u[0] + c * u[1]
        f[i, 2] = wrap_angle_jit(sigmas[i, 2] + u[2])
    x = np.zeros(3)
    ss = 0.0
    cc = 0.0
    for i in range(k):
        x[0] += Wm[i] * f[i, 0]
        x[1] += Wm[i] * f[i, 1]
        ss += Wm[i] * math.sin(f[i, 2])
        cc += Wm[i] * math.cos(f[i, 2])
    x[2] = math.atan2(ss, cc)
    P = Q.copy()
    d = np.empty(3)
    for i in range(k):
        d[0] = f[i, 0] - x[0]
        d[1] = f[i, 1] - x[1]
        d[2] = wrap_angle_jit(f[i, 2] - x[2])
        for p in range(3):
            for q in range(3):
                P[p, q] += Wc[i] * d[p] * d[q]
    return x, 0.5 * (P + P.T)


# ---------------------------------------------------------------------------------- odometry bias
def _floats(v: ArrayLike, size: int) -> list[float]:
    """The ``size`` numbers of ``v`` (any shape) as Python floats, in C order; a float64 array without a copy."""
    if isinstance(v, np.ndarray) and v.dtype == np.float64 and v.size == size:
        return v.ravel().tolist()
    return np.asarray(v, dtype=np.float64).reshape(size).tolist()


class OdometryBias:
    """The odometry's systematic errors, estimated beside the pose filter from its own posteriors.

    The two systematic errors of a wheeled robot's odometry (Borenstein & Feng, "Measurement and
    correction of systematic odometry errors in mobile robots", IEEE T-RA 12(6), 1996): a wrong
    mean wheel diameter scales every distance, and unequal wheel diameters turn the robot by a
    fixed angle per metre driven. The state ``b = (c, d)``: ``c`` the true distance per measured
    metre, ``d`` the heading the odometry adds per metre (rad/m). It is estimated as a separate bias
    (Friedland, "Treatment of bias in recursive filtering", IEEE TAC 14(4), 1969): a linear
    Kalman filter over ``b`` whose measurements are the pose filter's posterior increments, with
    ``b`` a random walk per metre driven (Thrun et al. 2005, sec. 3.2, Table 3.1):

    - predict: ``P += diag(scale_walk^2, drift_walk^2) t``, ``t = |u_xy|`` the measured distance;
    - measure: ``z = (v_xy . u_xy / t, u_theta - v_theta)`` with ``v`` the posterior increment
      (frame of the previous posterior), ``z = H b + e``, ``H = diag(t, t)``, and ``R`` the sum of
      the two posteriors' variances (position: the mean of the two diagonal entries);
    - the prediction of the pose filter then uses :meth:`correct`: ``(c u_x, c u_y, u_theta - d t)``.

    The scan update pulls each posterior towards the map, so the increments carry the part of the
    bias the corrected prediction still has, and ``b`` follows it. The filter never sees the
    simulator's values: the prior is ``c = 1, d = 0`` with the assumed stds of :class:`FilterNoise`.
    """

    def __init__(self, noise: FilterNoise) -> None:
        self.noise = noise
        # b and the diagonal of its covariance as Python floats (a scan's update is a few scalar
        # operations, which numpy scalars would make several times slower)
        self._b = [1.0, 0.0]  # (scale factor, heading drift rad/m)
        self._p = [noise.scale_sigma**2, noise.drift_sigma**2]
        self._walk = (noise.scale_walk**2, noise.drift_walk**2)

    @property
    def b(self) -> Array:
        """``(2,)`` the estimate: scale factor, heading drift (rad/m)."""
        return np.array(self._b)

    @property
    def P(self) -> Array:
        """``(2, 2)`` its covariance (diagonal)."""
        return np.diag(self._p)

    def correct(self, u: ArrayLike) -> Array:
        """The odometry increment ``u = (dx, dy, dtheta)`` without the estimated bias."""
        u0, u1, u2 = _floats(u, 3)
        c, d = self._b
        t = math.hypot(u0, u1)
        return np.array([c * u0, c * u1, u2 - d * t])

    def update(self, u: ArrayLike, x0: ArrayLike, P0: ArrayLike, x1: ArrayLike, P1: ArrayLike) -> None:
        """Learn from one step: measured increment ``u``, posteriors ``(x0, P0)`` before and ``(x1, P1)`` after.

        ``H``, ``R`` and the walk are diagonal and so is the prior, so ``P`` stays diagonal and the
        update is two scalar Kalman updates.
        """
        # Python floats throughout (the same IEEE operations as on numpy scalars, at a fraction of the cost)
        u0, u1, u2 = _floats(u, 3)
        t = math.hypot(u0, u1)
        if not t > 0.0:
            return
        x00, x01, x02 = _floats(x0, 3)
        x10, x11, x12 = _floats(x1, 3)
        d0 = _floats(P0, 9)[::4]  # the diagonals
        d1 = _floats(P1, 9)[::4]
        c0, s0 = math.cos(x02), math.sin(x02)
        dx, dy = x10 - x00, x11 - x01
        vx, vy = c0 * dx + s0 * dy, -s0 * dx + c0 * dy  # posterior increment in the frame of x0
        z = (
            (vx * u0 + vy * u1) / t,
            wrap_angle_float(u2 - wrap_angle_float(x12 - x02)),
        )
        R = (
            max(0.5 * (d0[0] + d0[1] + d1[0] + d1[1]), 1e-12),
            max(d0[2] + d1[2], 1e-12),
        )
        b_now, P_now = self._b, self._p
        for i in range(2):
            p = P_now[i] + self._walk[i] * t  # predicted variance
            S = t * t * p + R[i]  # innovation variance
            K = p * t / S  # gain
            b = b_now[i]
            b_now[i] = b + K * (z[i] - t * b)
            P_now[i] = p - K * S * K


# ---------------------------------------------------------------------------------- Woodbury update
def woodbury_update(
    x: ArrayLike,
    sigmas: ArrayLike,
    Wc: ArrayLike,
    Zc: ArrayLike,
    nu: ArrayLike,
    R_diag: ArrayLike,
) -> tuple[Array, Array]:
    """UKF correction with a diagonal ``R`` through the Woodbury identity.

    Parameters
    ----------
    x : array_like, shape (n,)
        Predicted state (the sigma points' mean).
    sigmas : array_like, shape (2n+1, n)
        Sigma points of the predicted ``(x, P)``.
    Wc : array_like, shape (2n+1,)
        Covariance weights (``Wc_0`` may be negative).
    Zc : array_like, shape (2n+1, m)
        Measurement sigma points minus their mean ``z_hat`` (angle components wrapped).
    nu : array_like, shape (m,)
        Innovation ``z - z_hat`` (wrapped).
    R_diag : array_like, shape (m,)
        Diagonal of the measurement noise covariance.

    Returns
    -------
    dx : ndarray, shape (n,)
        The correction ``K nu`` to add to ``x``.
    dP : ndarray, shape (n, n)
        ``K S K^T`` to subtract from the predicted covariance.

    Notes
    -----
    ``S = Zc^T W Zc + R`` and ``Pxz = Xc^T W Zc`` (NOTES.md erratum 4; ``Xc`` the centred sigma
    points). With ``A = Zc R^-1 Zc^T``, ``g = Zc R^-1 nu`` and ``M = (I + W A)^-1 W`` the Woodbury
    identity gives ``Zc S^-1 nu = g - A M g`` and ``Zc S^-1 Zc^T = A - A M A``, hence
    ``K nu = Xc^T W (g - A M g)`` and ``K S K^T = Xc^T W (A - A M A) W Xc``: cost ``O(m (2n+1)^2)``
    instead of ``O(m^3)``.
    """
    x = np.asarray(x, dtype=np.float64)
    Xc = _pose_residual(np.asarray(sigmas, dtype=np.float64), x) if x.shape[0] == 3 else np.asarray(sigmas) - x
    W = np.asarray(Wc, dtype=np.float64)
    Zc = np.asarray(Zc, dtype=np.float64)
    Ri = 1.0 / np.asarray(R_diag, dtype=np.float64)
    A = (Zc * Ri) @ Zc.T
    g = Zc @ (Ri * np.asarray(nu, dtype=np.float64))
    return _woodbury_core(Xc, W, A, g)


def _woodbury_core(Xc: Array, W: Array, A: Array, g: Array) -> tuple[Array, Array]:
    k = W.shape[0]
    C = np.eye(k) + W[:, None] * A
    try:
        M = np.linalg.solve(C, np.diag(W))  # (I + W A)^-1 W
    except np.linalg.LinAlgError:
        raise EstimationError("the Woodbury core I + W A is singular; check R and the sigma-point weights") from None
    XW = Xc.T * W  # (n, k)
    dx = XW @ (g - A @ (M @ g))
    dP = XW @ (A - A @ M @ A) @ XW.T
    return dx, 0.5 * (dP + dP.T)


# ---------------------------------------------------------------------------------- the filter
@dataclass
class ScanUpdateInfo:
    """What a scan update did: points offered, associated and used on the last pass, passes run."""

    offered: int
    associated: int
    used: int
    iterations: int


# A sigma point's bearing is taken from the first one's by the series of the angle between them
# where that angle is this small (in radians, as its tangent); elsewhere by atan2.
_SERIES_TAN = 0.01


@njit(cache=True, nogil=True)
def _small_angle(c, d):  # pragma: no cover - compiled
    """``atan2(c, d)`` for ``d > 0`` and ``|c| <= _SERIES_TAN d``: ``atan q = q - q^3/3 + q^5/5 - q^7/7``
    with ``q = c / d`` (Abramowitz and Stegun 4.4.42); the next term, below ``q^9 / 9 < 1.2e-19``,
    is under the rounding of the bearing it is added to."""
    q = c / d
    q2 = q * q
    return q * (1.0 - q2 * (1.0 / 3.0 - q2 * (0.2 - q2 / 7.0)))


@njit(cache=True, nogil=True)
def _scan_terms(
    sigmas, Wm, Wc, x_it, r, b, sel, mx, my, wd, var_r, var_b, huber_k, chi2_cut, A, g
):  # pragma: no cover - compiled
    """Accumulate ``A = Zc R^-1 Zc^T`` and ``g = Zc R^-1 nu`` over associated points.

    For point ``t`` (measurement ``j = sel[t]``: range ``r_j``, bearing ``b_j``, noise ``var_r_j``,
    ``var_b_j``) and its map point ``(mx_t, my_t)`` with association weight ``wd_t``: the
    sigma points' range ``|m - p_i|`` and bearing ``atan2(m - p_i) - theta_i`` (taken relative
    to ``b_j`` and wrapped, so their weighted mean is the circular mean for a tight spread). The
    sigma points lie within millimetres of each other, so each bearing after the first is that
    one's plus the small angle between the two lines of sight (:func:`_small_angle`, one
    ``atan2`` per point instead of one per sigma point; ``atan2`` where the angle is not small).
    The robust weight of the point comes from its squared normalised residual ``m2`` at the
    current iterate ``x_it``: Huber's weight above ``huber_k`` times Tukey's biweight
    ``(1 - m2 / chi2_cut)^2``, which reaches zero at the chi-square bound ``chi2_cut``, times the
    point's association weight ``wd`` (R divided by the product). Every weight falls smoothly to
    zero, so no point enters or leaves the update with a jump. Returns the number of points with
    a positive weight.

    When the iterate is the first sigma point (the first pass starts at the prediction, which
    is ``sigmas[0]``), its range and bearing are that sigma point's, computed once; otherwise
    its bearing, too, is the first sigma point's plus the small angle between the two lines of sight.
    """
    k = sigmas.shape[0]
    N = mx.shape[0]
    zr = np.empty(k)
    zb = np.empty(k)
    at_sigma0 = x_it[0] == sigmas[0, 0] and x_it[1] == sigmas[0, 1] and x_it[2] == sigmas[0, 2]
    used = 0
    for t in range(N):
        j = sel[t]
        # sigma points
        zr_mean = 0.0
        zb_mean = 0.0
        dx0 = mx[t] - sigmas[0, 0]
        dy0 = my[t] - sigmas[0, 1]
        a0 = math.atan2(dy0, dx0)
        for i in range(k):
            dx = mx[t] - sigmas[i, 0]
            dy = my[t] - sigmas[i, 1]
            zr[i] = math.sqrt(dx * dx + dy * dy)
            if i == 0:
                bearing = a0
            else:
                c = dx0 * dy - dy0 * dx  # |v0| |vi| sin and cos of the angle from line of sight 0 to i
                d = dx0 * dx + dy0 * dy
                bearing = a0 + _small_angle(c, d) if d > 0.0 and abs(c) <= _SERIES_TAN * d else math.atan2(dy, dx)
            zb[i] = wrap_angle_jit(bearing - sigmas[i, 2] - b[j])
            zr_mean += Wm[i] * zr[i]
            zb_mean += Wm[i] * zb[i]
        # residual at the iterate, for the robust weights
        if at_sigma0:
            er = r[j] - zr[0]
            eb = wrap_angle_jit(b[j] - (a0 - x_it[2]))
        else:  # the iterate lies within millimetres of sigma point 0 too: its bearing from a0 the same way
            ex = mx[t] - x_it[0]
            ey = my[t] - x_it[1]
            er = r[j] - math.sqrt(ex * ex + ey * ey)
            c = dx0 * ey - dy0 * ex
            d = dx0 * ex + dy0 * ey
            bearing = a0 + _small_angle(c, d) if d > 0.0 and abs(c) <= _SERIES_TAN * d else math.atan2(ey, ex)
            eb = wrap_angle_jit(b[j] - (bearing - x_it[2]))
        s_rr = 0.0
        s_bb = 0.0
        for i in range(k):
            zr[i] -= zr_mean
            zb[i] -= zb_mean
            s_rr += Wc[i] * zr[i] * zr[i]
            s_bb += Wc[i] * zb[i] * zb[i]
        s_rr = max(s_rr, 0.0) + var_r[j]
        s_bb = max(s_bb, 0.0) + var_b[j]
        m2 = er * er / s_rr + eb * eb / s_bb
        if m2 >= chi2_cut or wd[t] <= 0.0:
            continue
        w = wd[t] * (1.0 - m2 / chi2_cut) ** 2
        m = math.sqrt(m2)
        if m > huber_k:
            w *= huber_k / m
        ir = w / var_r[j]
        ib = w / var_b[j]
        nr = r[j] - zr_mean
        nb = -zb_mean
        for p in range(k):
            wp = zr[p] * ir
            vp = zb[p] * ib
            g[p] += wp * nr + vp * nb
            for q in range(k):  # whole rows (a fixed-length loop the compiler vectorises); the upper triangle is kept
                A[p, q] += wp * zr[q] + vp * zb[q]
        used += 1
    for p in range(k):
        for q in range(p):
            A[p, q] = A[q, p]
    return used


@njit(cache=True, nogil=True)
def _woodbury_small(Xc, Wc, A, g, dx, dP):  # pragma: no cover - compiled
    """:func:`_woodbury_core` in plain loops for the small ``(2n+1) x (2n+1)`` core: ``dx = K nu``, ``dP = K S K^T``.

    With ``X = W Xc`` (``(2n+1) x n``) and ``B = A X``, the Woodbury forms of
    :func:`woodbury_update` read ``dx = X^T g - B^T M g`` and ``dP = X^T B - B^T M B``,
    ``M = (I + W A)^-1 W``, and ``M [B | g]`` is the solution ``Z`` of ``(I + W A) Z = W [B | g]``:
    Gaussian elimination with partial pivoting (Golub and Van Loan, *Matrix Computations*, 4th
    ed., 2013, Algorithm 3.4.1) for ``n + 1`` right-hand sides, then back substitution. The same
    quantities as the numpy version, without forming ``M`` or ``A M A`` and without library calls;
    ``dP`` is not symmetrised here.
    """
    k = Wc.shape[0]
    n = Xc.shape[1]
    X = np.empty((k, n))  # W Xc
    for i in range(k):
        for a in range(n):
            X[i, a] = Wc[i] * Xc[i, a]
    B = np.zeros((k, n))  # A X
    for i in range(k):
        for j in range(k):
            aij = A[i, j]
            for a in range(n):
                B[i, a] += aij * X[j, a]
    C = np.empty((k, k))  # I + W A, reduced in place to its upper triangular factor
    Z = np.empty((k, n + 1))  # W [B | g], then M [B | g]
    for i in range(k):
        for j in range(k):
            C[i, j] = Wc[i] * A[i, j]
        C[i, i] += 1.0
        for a in range(n):
            Z[i, a] = Wc[i] * B[i, a]
        Z[i, n] = Wc[i] * g[i]
    for col in range(k):
        piv = col
        best = abs(C[col, col])
        for i in range(col + 1, k):
            if abs(C[i, col]) > best:
                best = abs(C[i, col])
                piv = i
        if not best > 0.0:
            raise LinAlgError("the Woodbury core I + W A is singular; check R and the sigma-point weights")
        if piv != col:
            for j in range(k):
                C[col, j], C[piv, j] = C[piv, j], C[col, j]
            for a in range(n + 1):
                Z[col, a], Z[piv, a] = Z[piv, a], Z[col, a]
        for i in range(col + 1, k):
            f = C[i, col] / C[col, col]
            if f != 0.0:
                for j in range(col + 1, k):
                    C[i, j] -= f * C[col, j]
                for a in range(n + 1):
                    Z[i, a] -= f * Z[col, a]
    for row in range(k - 1, -1, -1):
        for a in range(n + 1):
            acc = Z[row, a]
            for i in range(row + 1, k):
                acc -= C[row, i] * Z[i, a]
            Z[row, a] = acc / C[row, row]
    for a in range(n):
        acc = 0.0
        for i in range(k):
            acc += X[i, a] * g[i] - B[i, a] * Z[i, n]
        dx[a] = acc
        for b in range(n):
            acc = 0.0
            for i in range(k):
                acc += X[i, a] * B[i, b] - B[i, a] * Z[i, b]
            dP[a, b] = acc


@njit(cache=True, nogil=True)
def _iterated_update(
    sigmas,
    Wm,
    Wc,
    Xc,
    x_pred,
    r,
    b,
    cb,
    sb,
    var_r,
    var_b,
    ox,
    oy,
    inv,
    voxel,
    index,
    means,
    max_dist,
    iterations,
    huber_k,
    chi2_cut,
    coarse_stride,
    out_x,
    out_dP,
):  # pragma: no cover - compiled
    """All passes of :meth:`ScanPoseFilter.update_scan` in one compiled loop.

    ``cb, sb`` are the cosines and sines of the bearings ``b``. All ``iterations`` passes run
    (no early stop, whose flip between two nearly equal inputs would part them). Passes before
    the last use every ``coarse_stride``-th point (they only steer the re-association); the last
    pass uses every point and gives the result. A point's association weight is Tukey's
    biweight of its nearest map point's distance at ``max_dist``. Returns
    ``(passes, associated, used)``; ``out_x`` and ``out_dP`` receive the final state and
    ``K S K^T`` (Woodbury, see :func:`woodbury_update`).
    """
    k = sigmas.shape[0]
    n = x_pred.shape[0]
    N = r.shape[0]
    mx = np.empty(N)
    my = np.empty(N)
    ok = np.empty(N, dtype=np.int64)
    x_it = x_pred.copy()
    passes = 0
    associated = 0
    used = 0
    dx = np.empty(n)
    dP = np.empty((n, n))
    it = 0
    wd = np.empty(N)
    max2 = max_dist * max_dist
    while it < iterations:
        last = it == iterations - 1
        stride = 1 if last else coarse_stride
        c = math.cos(x_it[2])
        s = math.sin(x_it[2])
        m = 0
        for j in range(0, N, stride):
            wx = x_it[0] + r[j] * (c * cb[j] - s * sb[j])
            wy = x_it[1] + r[j] * (s * cb[j] + c * sb[j])
            found, tx, ty, d2 = _soft_nearest_one(wx, wy, ox, oy, inv, voxel, index, means, max_dist)
            if found:
                ok[m] = j
                mx[m] = tx
                my[m] = ty
                wd[m] = (1.0 - min(d2 / max2, 1.0)) ** 2  # Tukey's biweight on the association distance
                m += 1
        associated = m
        if m < 3:
            if last:
                break
            it = iterations - 1
            continue
        A = np.zeros((k, k))
        g = np.zeros(k)
        used = _scan_terms(
            sigmas,
            Wm,
            Wc,
            x_it,
            r,
            b,
            ok[:m],
            mx[:m],
            my[:m],
            wd[:m],
            var_r,
            var_b,
            huber_k,
            chi2_cut,
            A,
            g,
        )
        if used < 3:
            if last:
                break
            it = iterations - 1
            continue
        _woodbury_small(Xc, Wc, A, g, dx, dP)
        x_new = x_pred + dx
        t = x_new[2]
        x_new[2] = wrap_angle_jit(t)
        passes += 1
        x_it = x_new
        if last:
            for q in range(n):
                out_x[q] = x_it[q]
                for p in range(n):
                    out_dP[q, p] = 0.5 * (dP[q, p] + dP[p, q])
            break
        it += 1
    return passes, associated, used


def _keep_positive_definite(P: Array, P_prior: Array) -> Array:
    """Symmetrise ``P = P_pred - K S K^T``; clamp its eigenvalues when rounding made it indefinite.

    With a negative first covariance weight and robust re-weighting the subtraction can leave a
    slightly negative variance (seen on real logs with widely spaced scans). The floor is a tiny
    fraction of the prior's variance, so a well-conditioned update is returned unchanged.
    """
    P = 0.5 * (P + P.T)
    if P.shape == (3, 3):
        # Sylvester's criterion on the leading principal minors: cheaper than a Cholesky call.
        a, b, c = P[0, 0], P[0, 1], P[0, 2]
        e, f, i = P[1, 1], P[1, 2], P[2, 2]
        m2 = a * e - b * b
        det = a * (e * i - f * f) - b * (b * i - f * c) + c * (b * f - e * c)
        if a > 0.0 and m2 > 0.0 and det > 0.0:
            return P
    else:
        try:
            np.linalg.cholesky(P)
            return P
        except np.linalg.LinAlgError:
            pass
    w, V = np.linalg.eigh(P)
    floor = 1e-9 * max(float(np.trace(P_prior)), 1e-12)
    return (V * np.maximum(w, floor)) @ V.T


class ScanPoseFilter:
    """UKF over ``(x, y, theta)`` with odometry prediction, compass and scan-to-map updates.

    Parameters
    ----------
    config : ScanFilterConfig
    noise : FilterNoise
        The noise levels the filter assumes.
    start_pose : array_like, shape (3,)
        The known start pose.
    bounds : tuple of float
        ``(xmin, xmax, ymin, ymax)`` of the point map, metres.

    Attributes
    ----------
    x : (3,) state, P : (3, 3) covariance, Q : (3, 3) process noise of the last prediction,
    map : PointMap of the static points.
    """

    def __init__(
        self,
        config: ScanFilterConfig,
        noise: FilterNoise,
        start_pose: ArrayLike,
        bounds: tuple[float, float, float, float],
    ) -> None:
        self.config = config
        self.noise = noise
        self.x = np.asarray(start_pose, dtype=np.float64).reshape(3).copy()  # pose estimate
        self.x[2] = wrap_angle(self.x[2])
        self.P = np.diag(
            [config.initial_sigma_xy**2, config.initial_sigma_xy**2, config.initial_sigma_theta**2]
        )  # pose covariance
        self.Q = np.zeros((3, 3))  # process noise of the last predict
        self.points = MerweScaledSigmaPoints(config.sigma_alpha, config.sigma_beta, config.sigma_kappa)
        Wm, Wc = self.points.weights(3)
        self._weights = (np.array(Wm), np.array(Wc))  # contiguous copies for the compiled kernels
        self._scale = 3.0 + self.points.lambda_(3)  # n + lambda_
        self.map = PointMap(bounds, config.voxel_size)
        map_sigma = config.voxel_size / math.sqrt(6.0) if config.map_sigma is None else config.map_sigma
        self._map_var = map_sigma**2
        self.bias = OdometryBias(noise) if config.odometry_bias else None  # the odometry's systematic errors

    # -------------------------------------------------------------- predict
    def predict(self, u: ArrayLike) -> None:
        """Propagate by the odometry increment ``u = (dx, dy, dtheta)`` (frame of the last pose).

        Unscented transform of the compounding ``x (+) u`` plus ``Q`` from
        :func:`odometry_covariance` (NOTES.md errata 3-4).
        """
        u = np.asarray(u, dtype=np.float64).reshape(3)
        self.Q = odometry_covariance(self.x, u, self.noise)
        Wm, Wc = self._weights
        sigmas = self._sigma_points(self.x, self.P)
        x, P = _predict_fast(sigmas, u, self.Q, Wm, Wc)
        x[2] = wrap_angle_jit(x[2])
        self.x, self.P = x, P

    def _sigma_points(self, x: Array, P: Array) -> Array:
        """Sigma points of ``(x, P)``; the compiled path, or :mod:`mapping.estimation.ukf`'s repaired one."""
        try:
            return _sigmas_fast(x, P, self._scale)
        except Exception:  # numba's cholesky failed: P needs the repair of safe_cholesky
            return self.points.sigma_points(x, P)

    def update_compass(self, heading: float) -> None:
        """Correct the heading with a compass reading (radians); NaN is ignored.

        ``h(x) = theta`` is linear, so the unscented update reduces to the Kalman update with
        ``H = [0, 0, 1]``, ``S = P_tt + sigma_c^2`` (Simon 2006, sec. 14.3).
        """
        if not math.isfinite(heading) or not self.config.use_compass:
            return
        self.x, self.P = _compass_update(self.x, self.P, float(heading), self.noise.compass_sigma**2)

    # -------------------------------------------------------------- scan update
    def update_scan(self, ranges: ArrayLike, angles: ArrayLike, use: ArrayLike) -> ScanUpdateInfo:
        """Correct the pose with the points ``use`` of a scan against the static point map.

        Parameters
        ----------
        ranges, angles : array_like, shape (B,)
            The scan (robot frame), metres and radians.
        use : array_like of bool, shape (B,)
            The points the gate lets in (static, finite).

        Returns
        -------
        ScanUpdateInfo

        Notes
        -----
        Each pass ``it``: place the points with the current iterate ``x_it``, associate each with
        its soft target on the map (:meth:`PointMap.soft_nearest`) within ``max_correspondence``,
        weighted by Tukey's biweight of the distance, and run the Woodbury UKF update from
        the *predicted* ``(x, P)`` with those associations; ``x_it`` becomes the result. The
        covariance of the last pass is kept. Measurement noise per point:
        ``var_r = c (sigma_r^2 + sigma_map^2)``, ``var_b = c (sigma_b^2 + sigma_map^2 / r^2)``.
        """
        cfg = self.config
        r = np.asarray(ranges, dtype=np.float64)
        a = np.asarray(angles, dtype=np.float64)
        sel = np.flatnonzero(np.asarray(use, dtype=bool) & np.isfinite(r) & (r > 0.0))
        if cfg.max_points and sel.size > cfg.max_points:
            sel = sel[np.linspace(0, sel.size - 1, cfg.max_points).astype(np.int64)]
        offered = int(sel.size)
        if offered == 0 or len(self.map) == 0:
            return ScanUpdateInfo(offered, 0, 0, 0)
        r = np.ascontiguousarray(r[sel])
        b = np.ascontiguousarray(a[sel])
        c = cfg.r_inflation
        var_r_all = np.full(r.shape, c * (self.noise.range_sigma**2 + self._map_var))
        var_b_all = c * (self.noise.bearing_sigma**2 + self._map_var / (r * r))
        x_pred, P_pred = self.x.copy(), self.P.copy()
        Wm, Wc = self._weights
        sigmas = self._sigma_points(x_pred, P_pred)
        Xc = sigmas - x_pred
        Xc[:, 2] = wrap_angle(Xc[:, 2])
        pm = self.map
        x_new = x_pred.copy()
        dP = np.zeros((3, 3))
        passes, associated, used = _iterated_update(
            sigmas,
            Wm,
            Wc,
            Xc,
            x_pred,
            r,
            b,
            *cos_sin(b),
            var_r_all,
            var_b_all,
            pm.origin[0],
            pm.origin[1],
            1.0 / pm.voxel_size,
            pm.voxel_size,
            pm._index,
            pm._means,
            float(cfg.max_correspondence),
            int(cfg.iterations),
            float(cfg.huber_k),
            float(cfg.chi2_cut),
            int(cfg.coarse_stride),
            x_new,
            dP,
        )
        if passes:
            self.x = x_new
            self.P = _keep_positive_definite(P_pred - dP, P_pred)
        return ScanUpdateInfo(offered, associated, used, passes)

    def insert(self, ranges: ArrayLike, angles: ArrayLike, mask: ArrayLike, stamp: int = 0) -> None:
        """Add the points ``mask`` of a scan, placed with the current estimate, to the static map.

        ``stamp`` is passed to :meth:`PointMap.insert` (the scan number).

        Between two neighbouring kept returns on one surface (range jump at most
        ``densify_jump_abs + densify_jump_rel * range``) points are added every
        ``densify_spacing`` voxels, so
        the map samples surfaces at the voxel grid rather than at the scan's beam spacing: with
        beam-spaced map points the nearest-neighbour residuals of the next scan share one
        along-surface offset and bias the heading (the sampling bias of point-to-point ICP).
        """
        pts = densified_scan_points(self.x, ranges, angles, mask, self.config)
        self.map.insert(pts, stamp)


drop_stale_kernels(__name__)  # cached kernels compile in other modules' kernels: mapping.core.jit_cache
