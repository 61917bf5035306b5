"""Landmark UKF-SLAM with the paper's Euclidean moving-landmark test (and an EKF baseline).

State ``x = (x, y, theta, m1x, m1y, m2x, m2y, ...)`` (paper eq. ``muSigSta``) with covariance
``P``; observations are range-bearing pairs of landmarks with known identities. The filter sees
only the odometry and the measurements of a :class:`sim_lidar.landmarks.LandmarkTrial`; truth is
used only by the scoring code.

Methods (``METHODS``):

``conventional``
    UKF-SLAM (paper Algorithm 1 with the corrections of NOTES.md): every visible landmark is
    added to the state the first time it is seen and used in every update after that.
``proposed``
    UKF-SLAM with the Euclidean test (paper Algorithm 2). For a landmark seen at steps k and k+1
    the stationary distance ``d_hat = sqrt(d_s^2 + d_k^2 - 2 d_s d_k cos(alpha))`` is compared
    with the measured ``d_{k+1}``; ``|d_hat - d_{k+1}| <= epsilon`` passes. ``d_s`` is the
    odometry step length and ``alpha`` the angle between the odometry's direction of travel and
    the landmark bearing measured at step k (both from the robot's own sensors; in the unicycle
    model the robot travels along its heading, so ``alpha`` is the measured bearing). A landmark
    enters the state only after passing on two consecutive snapshots; a landmark that fails is
    removed from the state (its rows and columns of ``P`` deleted) and is not used again until it
    has passed twice in a row again. A landmark in the state that was not seen at the previous
    step cannot be judged and is not used in that step's update.
``adaptive``
    ``proposed`` plus a chi-square gate on each candidate's innovation: with ``S_i`` the 2x2
    block of the predicted innovation covariance, a landmark whose ``y_i^T S_i^-1 y_i`` exceeds
    ``chi2_gate`` (default 13.82, the 99.9 % point for 2 degrees of freedom) is treated as a
    failed test (removed, not used). Unlike the Euclidean test it also sees bearing changes, so
    it catches a landmark circling the robot at constant distance (paper Fig. 3).
``chi2``
    The textbook baseline: ``conventional`` with a chi-square validation gate on each landmark's
    innovation and no Euclidean test (the validation gate of Bar-Shalom, Li and Kirubarajan,
    *Estimation with Applications to Tracking and Navigation*, 2001; the Mahalanobis test of
    Thrun, Burgard and Fox 2005, ch. 10). A landmark whose normalised innovation squared ``y_i^T S_i^-1 y_i`` exceeds ``chi2_gate``
    is left out of that step's update (labelled moving) and stays in the state, as a validation
    gate discards a measurement, not a track.
``ekf``
    The conventional EKF-SLAM baseline (Thrun, Burgard and Fox, *Probabilistic Robotics*, 2005,
    ch. 10, with known correspondences), ungated like ``conventional``: it isolates the effect of
    the unscented transform from that of the gate.

New landmarks are initialised by the inverse observation model
``m = (x + r cos(theta + b), y + r sin(theta + b))`` with **linearised** augmentation (for every
method): ``P_mm = G_x P_rr G_x^T + G_z R G_z^T`` and ``P_m* = G_x P_r*``, with ``G_x``, ``G_z`` the
Jacobians with respect to the pose and to ``(r, b)`` (Thrun et al. 2005, sec. 10.2; Bailey et
al. 2006). The cross-covariances to the whole state are kept.

The UKF (``mapping.estimation.ukf`` equations, alpha 1e-2, beta 2, kappa 3 - n by default) runs in numba
kernels for speed. Two exact simplifications are used, both equal to the full sigma-point
computation up to rounding (``tests/test_landmark_slam.py`` compares against
:class:`mapping.estimation.ukf.UnscentedKalmanFilter`): in the prediction the landmarks do not move, so with
the pose first in the state only the first three Cholesky columns move the pose and the other
``2(n-3)`` points map to ``f(x)``; in the update a sigma point perturbs only state components at
and after its column, so a landmark's measurement sigma points beyond its own columns equal the
central one. Means are taken relative to the central sigma point (``x0 + sum Wm_i (chi_i - x0)``,
the same since ``sum Wm = 1``) to avoid cancellation with the large negative ``Wm_0`` of
alpha = 1e-2; angle means are circular, ``theta0 + atan2(sum Wm sin(d), sum Wm cos(d))``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from numpy.typing import NDArray

from mapping.core.errors import ConfigError, EstimationError
from mapping.core.jit_cache import drop_stale_kernels
from mapping.core.se2 import wrap_angle_jit
from mapping.estimation.gate import MOVING, NO_RETURN, STATIC, UNCONFIRMED, default_epsilon

__all__ = [
    "METHODS",
    "FilterRun",
    "LandmarkSlam",
    "SlamConfig",
    "run_filter",
]

METHODS: tuple[str, ...] = ("conventional", "chi2", "proposed", "adaptive", "ekf")
_CODES = {"conventional": 0, "proposed": 1, "adaptive": 2, "ekf": 0, "chi2": 3}  # kernel method codes

# params vector layout
_P_SX, _P_SY, _P_ST, _P_SR, _P_SB, _P_ALPHA, _P_BETA, _P_KAPPA, _P_EPS, _P_CHI2 = range(10)
_N_PARAMS = 10

Array = NDArray[np.float64]


@dataclass
class SlamConfig:
    """Filter parameters (the authors' values by default; NOTES.md)."""

    sigma_x: float = 0.01  # m, process noise per step along world x (Q)
    sigma_y: float = 0.01  # m, process noise per step along world y (Q)
    sigma_theta: float = 0.01  # rad, heading process noise per step (Q)
    sigma_range: float = 0.02  # m, range noise (R)
    sigma_bearing: float = 0.02  # rad, bearing noise (R)
    alpha: float = 1e-2  # UKF sigma-point spread
    beta: float = 2.0  # UKF prior-distribution parameter (2: Gaussian)
    kappa: float | None = None  # UKF secondary scaling; None: 3 - n for the current n
    epsilon: float | None = None  # m, Euclidean threshold; None: default_epsilon(sigma_x, sigma_range)
    chi2_gate: float = 13.82  # adaptive, chi2: chi-square bound on a landmark's 2-dof innovation (99.9 %)

    def __post_init__(self) -> None:
        for name in ("sigma_x", "sigma_y", "sigma_theta", "sigma_range", "sigma_bearing"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name}={v}: noise must be a finite number >= 0; see SlamConfig")
        if self.sigma_range <= 0 or self.sigma_bearing <= 0:
            raise ConfigError("sigma_range and sigma_bearing must be > 0 (R must be positive definite)")
        if not (0.0 < self.alpha <= 1.0):
            raise ConfigError(f"alpha={self.alpha}: must be in (0, 1]")
        if self.epsilon is not None and not (math.isfinite(self.epsilon) and self.epsilon >= 0):
            raise ConfigError(f"epsilon={self.epsilon}: must be a finite number >= 0 metres")
        if not (math.isfinite(self.chi2_gate) and self.chi2_gate > 0):
            raise ConfigError(f"chi2_gate={self.chi2_gate}: must be a positive number")

    @property
    def effective_epsilon(self) -> float:
        """The Euclidean threshold actually used, metres."""
        if self.epsilon is not None:
            return float(self.epsilon)
        return default_epsilon(max(self.sigma_x, self.sigma_y), self.sigma_range)

    def params(self) -> Array:
        p = np.empty(_N_PARAMS)
        p[_P_SX], p[_P_SY], p[_P_ST] = self.sigma_x, self.sigma_y, self.sigma_theta
        p[_P_SR], p[_P_SB] = self.sigma_range, self.sigma_bearing
        p[_P_ALPHA], p[_P_BETA] = self.alpha, self.beta
        p[_P_KAPPA] = np.nan if self.kappa is None else self.kappa
        p[_P_EPS] = self.effective_epsilon
        p[_P_CHI2] = self.chi2_gate
        return p


# ====================================================================================== kernels
@njit(cache=True)
def _cholesky(A, n, L):  # pragma: no cover - compiled
    """Lower Cholesky of A[:n, :n] into L[:n, :n]; False when not positive definite."""
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@njit(cache=True)
def _safe_cholesky(A, n, L):  # pragma: no cover - compiled
    """numba twin of mapping.estimation.ukf.safe_cholesky: symmetrise, jitter, then clamp eigenvalues."""
    for i in range(n):
        for j in range(i):
            m = 0.5 * (A[i, j] + A[j, i])
            A[i, j] = m
            A[j, i] = m
    if _cholesky(A, n, L):
        return True
    scale = 0.0
    for i in range(n):
        scale += abs(A[i, i])
    scale = scale / n if scale > 0 else 1.0
    B = A[:n, :n].copy()
    for jit in (1e-12, 1e-10, 1e-8):
        for i in range(n):
            B[i, i] = A[i, i] + jit * scale
        if _cholesky(B, n, L):
            return True
    for i in range(n):
        for j in range(n):
            if not math.isfinite(A[i, j]):
                return False
    w, V = np.linalg.eigh(A[:n, :n].copy())
    floor = max(1e-12 * np.max(np.abs(w)), 1e-300)
    w = np.maximum(w, floor)
    B = (V * w) @ V.T
    B = 0.5 * (B + B.T)
    return _cholesky(B, n, L)


@njit(cache=True)
def _weights(n, alpha, beta, kappa):  # pragma: no cover - compiled
    """(Wm0, Wc0, W1, c) with W1 = 1 / (2 (n + lambda)) and c = n + lambda (NOTES.md erratum 1)."""
    if math.isnan(kappa):
        kappa = 3.0 - n
    lam = alpha * alpha * (n + kappa) - n
    c = n + lam
    Wm0 = lam / c
    Wc0 = Wm0 + (1.0 - alpha * alpha + beta)
    return Wm0, Wc0, 0.5 / c, c


@njit(cache=True, inline="always")
def _motion(px, py, pt, dx, dy, dth):  # pragma: no cover - compiled
    """x_k = x_{k-1} + R(theta) (dx, dy), theta_k = theta_{k-1} + dtheta (NOTES.md erratum 3)."""
    c = math.cos(pt)
    s = math.sin(pt)
    return px + c * dx - s * dy, py + s * dx + c * dy, pt + dth


@njit(cache=True)
def _ukf_predict(x, P, n, odo, Q, alpha, beta, kappa, L):  # pragma: no cover - compiled
    """Unscented prediction with static landmarks (see the module docstring); in place."""
    _Wm0, Wc0, W1, c = _weights(n, alpha, beta, kappa)
    # first three columns of the Cholesky factor of c P: L_rr = chol(c P_rr), L_lr = c P_lr L_rr^-T
    A = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            A[i, j] = c * P[i, j]
    Lr = np.zeros((3, 3))
    if not _safe_cholesky(A, 3, Lr):
        return False
    for r in range(3, n):
        for j in range(3):
            t = c * P[r, j]
            for k in range(j):
                t -= L[r, k] * Lr[j, k]
            L[r, j] = t / Lr[j, j]
    for r in range(3):
        for j in range(3):
            L[r, j] = Lr[r, j]
    f0x, f0y, f0t = _motion(x[0], x[1], x[2], odo[0], odo[1], odo[2])
    F = np.empty((6, 3))  # f(x + L_i), f(x - L_i) for i = 0..2
    for i in range(3):
        for sgn in range(2):
            s = 1.0 if sgn == 0 else -1.0
            a, b, t = _motion(x[0] + s * L[0, i], x[1] + s * L[1, i], x[2] + s * L[2, i], odo[0], odo[1], odo[2])
            F[2 * i + sgn, 0] = a - f0x
            F[2 * i + sgn, 1] = b - f0y
            F[2 * i + sgn, 2] = wrap_angle_jit(t - f0t)
    # means relative to the central point; circular for the heading
    mx = 0.0
    my = 0.0
    ss = 0.0
    cc = 0.0
    for j in range(6):
        mx += F[j, 0]
        my += F[j, 1]
        ss += math.sin(F[j, 2])
        cc += math.cos(F[j, 2]) - 1.0
    mx *= W1
    my *= W1
    mt = math.atan2(W1 * ss, 1.0 + W1 * cc)
    # residuals: r0 = -mean (for the centre and every unperturbed point), r_j = F_j - mean
    r0 = np.array([-mx, -my, -mt])
    Prr = np.zeros((3, 3))
    w0 = Wc0 + W1 * 2.0 * (n - 3)
    for a in range(3):
        for b in range(3):
            Prr[a, b] = w0 * r0[a] * r0[b]
    for j in range(6):
        rj0 = F[j, 0] - mx
        rj1 = F[j, 1] - my
        rj2 = wrap_angle_jit(F[j, 2] - mt)
        rj = (rj0, rj1, rj2)
        for a in range(3):
            for b in range(3):
                Prr[a, b] += W1 * rj[a] * rj[b]
    # cross covariance pose-rest: W1 sum_i (f(x+L_i) - f(x-L_i)) L[l, i]
    D = np.empty((3, 3))
    for i in range(3):
        D[i, 0] = F[2 * i, 0] - F[2 * i + 1, 0]
        D[i, 1] = F[2 * i, 1] - F[2 * i + 1, 1]
        D[i, 2] = wrap_angle_jit(F[2 * i, 2] - F[2 * i + 1, 2])
    for r in range(3, n):
        for a in range(3):
            t = 0.0
            for i in range(3):
                t += D[i, a] * L[r, i]
            t *= W1
            P[a, r] = t
            P[r, a] = t
    for a in range(3):
        for b in range(3):
            P[a, b] = 0.5 * (Prr[a, b] + Prr[b, a]) + Q[a, b]
    x[0] = f0x + mx
    x[1] = f0y + my
    x[2] = wrap_angle_jit(f0t + mt)
    return True


@njit(cache=True)
def _ekf_predict(x, P, n, odo, Q):  # pragma: no cover - compiled
    """EKF prediction (Thrun et al. 2005, Table 10.1, lines 3-5, additive pose noise Q)."""
    c = math.cos(x[2])
    s = math.sin(x[2])
    G = np.eye(3)
    G[0, 2] = -s * odo[0] - c * odo[1]
    G[1, 2] = c * odo[0] - s * odo[1]
    x[0], x[1], x[2] = _motion(x[0], x[1], x[2], odo[0], odo[1], odo[2])
    x[2] = wrap_angle_jit(x[2])
    T = np.zeros((3, n))
    for a in range(3):
        for r in range(n):
            t = 0.0
            for b in range(3):
                t += G[a, b] * P[b, r]
            T[a, r] = t
    for a in range(3):
        for r in range(3, n):
            P[a, r] = T[a, r]
            P[r, a] = T[a, r]
    for a in range(3):
        for b in range(3):
            t = 0.0
            for k in range(3):
                t += T[a, k] * G[b, k]
            P[a, b] = t + Q[a, b]
    for a in range(3):
        for b in range(a):
            m = 0.5 * (P[a, b] + P[b, a])
            P[a, b] = m
            P[b, a] = m
    return True


@njit(cache=True, inline="always")
def _observe(px, py, pt, mx, my):  # pragma: no cover - compiled
    dx = mx - px
    dy = my - py
    return math.sqrt(dx * dx + dy * dy), wrap_angle_jit(math.atan2(dy, dx) - pt)


@njit(cache=True)
def _ukf_measure(x, P, n, cols, m_l, alpha, beta, kappa, R, zhat, S, Pxz, L):  # pragma: no cover
    """Unscented predicted measurement of landmarks at state columns ``cols[:m_l]``.

    Fills zhat[:2m], S[:2m, :2m] (with R added) and Pxz[:n, :2m]; False if P cannot be factored.
    """
    _Wm0, Wc0, W1, c = _weights(n, alpha, beta, kappa)
    m = 2 * m_l
    A = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            A[i, j] = c * P[i, j]
    if not _safe_cholesky(A, n, L):
        return False
    ns = 2 * n + 1
    dZ = np.zeros((ns, m))  # Z_j - Z_0, later Z_j - zhat
    for u in range(m_l):
        a = cols[u]
        z0r, z0b = _observe(x[0], x[1], x[2], x[a], x[a + 1])
        sr = 0.0
        ssb = 0.0
        scb = 0.0
        last = a + 1  # columns beyond the landmark's own leave pose and landmark unperturbed
        for i in range(last + 1):
            for sgn in range(2):
                s = 1.0 if sgn == 0 else -1.0
                zr, zb = _observe(
                    x[0] + s * L[0, i],
                    x[1] + s * L[1, i],
                    x[2] + s * L[2, i],
                    x[a] + s * L[a, i],
                    x[a + 1] + s * L[a + 1, i],
                )
                j = 1 + i + (0 if sgn == 0 else n)
                dr = zr - z0r
                db = wrap_angle_jit(zb - z0b)
                dZ[j, 2 * u] = dr
                dZ[j, 2 * u + 1] = db
                sr += dr
                ssb += math.sin(db)
                scb += math.cos(db) - 1.0
        mr = W1 * sr
        mb = math.atan2(W1 * ssb, 1.0 + W1 * scb)
        zhat[2 * u] = z0r + mr
        zhat[2 * u + 1] = wrap_angle_jit(z0b + mb)
        for j in range(ns):
            dZ[j, 2 * u] -= mr
            dZ[j, 2 * u + 1] = wrap_angle_jit(dZ[j, 2 * u + 1] - mb)
    # S = sum Wc_j dZ_j dZ_j^T + R and Pxz = sum_j Wc_j (chi_j - x) dZ_j^T
    #   = W1 sum_i L[:, i] (dZ_{+i} - dZ_{-i})^T, as matrix products (BLAS)
    D = np.ascontiguousarray(dZ[1:])
    St = W1 * (D.T @ D)
    Dd = np.ascontiguousarray(dZ[1 : n + 1] - dZ[n + 1 :])
    Ln = np.ascontiguousarray(L[:n, :n])
    Pt = W1 * (Ln @ Dd)
    for p in range(m):
        for q in range(p + 1):
            t = St[p, q] + Wc0 * dZ[0, p] * dZ[0, q]
            if p // 2 == q // 2:
                t += R[p % 2, q % 2]
            S[p, q] = t
            S[q, p] = t
    for r in range(n):
        for p in range(m):
            Pxz[r, p] = Pt[r, p]
    return True


@njit(cache=True)
def _ekf_measure(x, P, n, cols, m_l, R, zhat, S, Pxz):  # pragma: no cover - compiled
    """EKF predicted measurement and Jacobian products (Thrun et al. 2005, Table 10.1, lines 12-18)."""
    m = 2 * m_l
    H = np.zeros((m, 5))  # each row acts on (x, y, theta, m_x, m_y) of its landmark
    for u in range(m_l):
        a = cols[u]
        dx = x[a] - x[0]
        dy = x[a + 1] - x[1]
        q = dx * dx + dy * dy
        r = math.sqrt(q)
        zhat[2 * u] = r
        zhat[2 * u + 1] = wrap_angle_jit(math.atan2(dy, dx) - x[2])
        H[2 * u, 0] = -dx / r
        H[2 * u, 1] = -dy / r
        H[2 * u, 3] = dx / r
        H[2 * u, 4] = dy / r
        H[2 * u + 1, 0] = dy / q
        H[2 * u + 1, 1] = -dx / q
        H[2 * u + 1, 2] = -1.0
        H[2 * u + 1, 3] = -dy / q
        H[2 * u + 1, 4] = dx / q
    for r in range(n):
        for p in range(m):
            a = cols[p // 2]
            Pxz[r, p] = (
                H[p, 0] * P[r, 0] + H[p, 1] * P[r, 1] + H[p, 2] * P[r, 2] + H[p, 3] * P[r, a] + H[p, 4] * P[r, a + 1]
            )
    for p in range(m):
        for q in range(p + 1):
            b = cols[q // 2]
            t = (
                H[q, 0] * Pxz[0, p]
                + H[q, 1] * Pxz[1, p]
                + H[q, 2] * Pxz[2, p]
                + H[q, 3] * Pxz[b, p]
                + H[q, 4] * Pxz[b + 1, p]
            )
            if p // 2 == q // 2:
                t += R[p % 2, q % 2]
            S[p, q] = t
            S[q, p] = t
    return True


@njit(cache=True)
def _apply_update(x, P, n, z, zhat, S, Pxz, sel, m):  # pragma: no cover - compiled
    """x += K y, P -= K Pxz^T with K = Pxz S^-1 over the selected measurement rows ``sel[:m]``."""
    Ss = np.empty((m, m))
    for p in range(m):
        for q in range(m):
            Ss[p, q] = S[sel[p], sel[q]]
    Ls = np.zeros((m, m))
    if not _cholesky(Ss, m, Ls):
        return False
    # K^T = S^-1 Pxz^T: solve L L^T K^T = Pxz^T, one row of K^T (all state rows) at a time
    Kt = np.empty((m, n))
    for p in range(m):
        sp = sel[p]
        for r in range(n):
            Kt[p, r] = Pxz[r, sp]
    for p in range(m):
        for k in range(p):
            lpk = Ls[p, k]
            for r in range(n):
                Kt[p, r] -= lpk * Kt[k, r]
        inv = 1.0 / Ls[p, p]
        for r in range(n):
            Kt[p, r] *= inv
    for p in range(m - 1, -1, -1):
        for k in range(p + 1, m):
            lkp = Ls[k, p]
            for r in range(n):
                Kt[p, r] -= lkp * Kt[k, r]
        inv = 1.0 / Ls[p, p]
        for r in range(n):
            Kt[p, r] *= inv
    y = np.empty(m)
    for p in range(m):
        sp = sel[p]
        d = z[sp] - zhat[sp]
        y[p] = wrap_angle_jit(d) if sp % 2 == 1 else d
    for r in range(n):
        t = 0.0
        for p in range(m):
            t += Kt[p, r] * y[p]
        x[r] += t
    x[2] = wrap_angle_jit(x[2])
    # P -= K Pxz^T (= K S K^T), as a matrix product (BLAS), symmetrised
    Ps = np.empty((m, n))
    for p in range(m):
        sp = sel[p]
        for r in range(n):
            Ps[p, r] = Pxz[r, sp]
    KP = Kt.T @ Ps
    for r in range(n):
        for q in range(r + 1):
            v = P[r, q] - 0.5 * (KP[r, q] + KP[q, r])
            P[r, q] = v
            P[q, r] = v
    # symmetric by construction of K S K^T = K Pxz^T; keep the lower triangle's value
    return True


@njit(cache=True)
def _remove_slot(x, P, n, s, slot_of, owner):  # pragma: no cover - compiled
    """Delete landmark slot ``s`` (state columns 3 + 2s, 4 + 2s); later slots move down. Returns n - 2."""
    a = 3 + 2 * s
    for r in range(a, n - 2):
        x[r] = x[r + 2]
    for r in range(n):
        rr = r if r < a else r + 2
        if rr >= n:
            break
        for q in range(n):
            qq = q if q < a else q + 2
            if qq >= n:
                break
            P[r, q] = P[rr, qq]
    slot_of[owner[s]] = -1
    n_slots = (n - 3) // 2
    for t in range(s, n_slots - 1):
        owner[t] = owner[t + 1]
        slot_of[owner[t]] = t
    owner[n_slots - 1] = -1
    return n - 2


@njit(cache=True)
def _add_landmark(x, P, n, lid, r, b, sr, sb, slot_of, owner):  # pragma: no cover - compiled
    """Append landmark ``lid`` from measurement (r, b) by linearised inverse observation."""
    phi = x[2] + b
    c = math.cos(phi)
    s = math.sin(phi)
    x[n] = x[0] + r * c
    x[n + 1] = x[1] + r * s
    Gx = np.array([[1.0, 0.0, -r * s], [0.0, 1.0, r * c]])
    Gz = np.array([[c, -r * s], [s, r * c]])
    for a in range(2):
        for q in range(n):
            t = 0.0
            for k in range(3):
                t += Gx[a, k] * P[k, q]
            P[n + a, q] = t
            P[q, n + a] = t
    for a in range(2):
        for bb in range(2):
            t = 0.0
            for k in range(3):
                t += P[n + a, k] * Gx[bb, k]
            t += Gz[a, 0] * Gz[bb, 0] * sr * sr + Gz[a, 1] * Gz[bb, 1] * sb * sb
            P[n + a, n + bb] = t
    m = 0.5 * (P[n, n + 1] + P[n + 1, n])
    P[n, n + 1] = m
    P[n + 1, n] = m
    slot = (n - 3) // 2
    slot_of[lid] = slot
    owner[slot] = lid
    return n + 2


@njit(cache=True)
def _slam_step(
    k, method, use_ukf, x, P, n, slot_of, owner, prev_r, prev_b, prev_k, passes,
    odo, ranges, bearings, params, labels, used,
):  # fmt: skip  # pragma: no cover - compiled
    """One SLAM step: predict with ``odo`` (k > 0), gate, update, add. Returns the new n, or -1.

    labels[i] receives the gate label of landmark i (mapping.estimation.gate constants) and used[i] 1 when
    its measurement entered the update.
    """
    N = ranges.shape[0]
    Q = np.zeros((3, 3))
    Q[0, 0] = params[0] ** 2
    Q[1, 1] = params[1] ** 2
    Q[2, 2] = params[2] ** 2
    sr = params[3]
    sb = params[4]
    R = np.array([[sr * sr, 0.0], [0.0, sb * sb]])
    alpha = params[5]
    beta = params[6]
    kappa = params[7]
    eps = params[8]
    chi2 = params[9]
    cap = x.shape[0]
    L = np.zeros((cap, cap))
    if k > 0:
        ok = _ukf_predict(x, P, n, odo, Q, alpha, beta, kappa, L) if use_ukf else _ekf_predict(x, P, n, odo, Q)
        if not ok:
            return -1
    d_s = math.sqrt(odo[0] * odo[0] + odo[1] * odo[1])
    travel = math.atan2(odo[1], odo[0]) if d_s > 0 else 0.0
    gated = method == 1 or method == 2
    cand = np.empty(N, dtype=np.int64)
    n_cand = 0
    add = np.empty(N, dtype=np.int64)
    n_add = 0
    for i in range(N):
        used[i] = 0
        r = ranges[i]
        if not math.isfinite(r):
            labels[i] = 3  # NO_RETURN
            continue
        judged = prev_k[i] == k - 1 and k > 0
        if not gated:
            labels[i] = 0  # STATIC: the conventional filter uses everything
            if slot_of[i] >= 0:
                cand[n_cand] = i
                n_cand += 1
            else:
                add[n_add] = i
                n_add += 1
        elif not judged:
            labels[i] = 2  # UNCONFIRMED
            passes[i] = 0
        else:
            # paper Algorithm 2: law of cosines from the previous snapshot (mapping.estimation.gate)
            al = prev_b[i] - travel
            rad = d_s * d_s + prev_r[i] * prev_r[i] - 2.0 * d_s * prev_r[i] * math.cos(al)
            d_hat = math.sqrt(rad if rad > 0.0 else 0.0)
            if abs(d_hat - r) <= eps:
                labels[i] = 0
                passes[i] += 1
                if slot_of[i] >= 0:
                    cand[n_cand] = i
                    n_cand += 1
                elif passes[i] >= 2:
                    add[n_add] = i
                    n_add += 1
            else:
                labels[i] = 1  # MOVING
                passes[i] = 0
                if slot_of[i] >= 0:
                    n = _remove_slot(x, P, n, slot_of[i], slot_of, owner)
        prev_r[i] = r
        prev_b[i] = bearings[i]
        prev_k[i] = k
    if n_cand > 0:
        m = 2 * n_cand
        cols = np.empty(n_cand, dtype=np.int64)
        z = np.empty(m)
        for u in range(n_cand):
            i = cand[u]
            cols[u] = 3 + 2 * slot_of[i]
            z[2 * u] = ranges[i]
            z[2 * u + 1] = bearings[i]
        zhat = np.empty(m)
        S = np.empty((m, m))
        Pxz = np.empty((n, m))
        if use_ukf:
            ok = _ukf_measure(x, P, n, cols, n_cand, alpha, beta, kappa, R, zhat, S, Pxz, L)
        else:
            ok = _ekf_measure(x, P, n, cols, n_cand, R, zhat, S, Pxz)
        if not ok:
            return -1
        sel = np.empty(m, dtype=np.int64)
        n_sel = 0
        keep = np.ones(n_cand, dtype=np.bool_)
        if method == 2 or method == 3:
            # chi-square gate on each landmark's 2x2 innovation block
            for u in range(n_cand):
                p = 2 * u
                y0 = z[p] - zhat[p]
                y1 = wrap_angle_jit(z[p + 1] - zhat[p + 1])
                a11 = S[p, p]
                a12 = S[p, p + 1]
                a22 = S[p + 1, p + 1]
                det = a11 * a22 - a12 * a12
                nis = (a22 * y0 * y0 - 2.0 * a12 * y0 * y1 + a11 * y1 * y1) / det if det > 0 else np.inf
                if not nis <= chi2:
                    keep[u] = False
        for u in range(n_cand):
            if keep[u]:
                sel[n_sel] = 2 * u
                sel[n_sel + 1] = 2 * u + 1
                n_sel += 2
        if n_sel > 0:
            if not _apply_update(x, P, n, z, zhat, S, Pxz, sel, n_sel):
                return -1
            for u in range(n_cand):
                if keep[u]:
                    used[cand[u]] = 1
        # adaptive removes the landmarks the chi-square gate rejected (after the update: columns
        # shift); chi2 only leaves their measurements out
        for u in range(n_cand - 1, -1, -1):
            if not keep[u]:
                i = cand[u]
                labels[i] = 1
                if method == 2:
                    passes[i] = 0
                    n = _remove_slot(x, P, n, slot_of[i], slot_of, owner)
    for u in range(n_add):
        i = add[u]
        n = _add_landmark(x, P, n, i, ranges[i], bearings[i], sr, sb, slot_of, owner)
    for r in range(n):
        if not math.isfinite(x[r]):
            return -1
    return n


@njit(cache=True)
def _run(method, use_ukf, x0, P0, odometry, ranges, bearings, params, poses, labels, used, lm_out):  # pragma: no cover
    """The whole trial in one compiled loop. Returns the number of the step that failed, or -1."""
    T1, N = ranges.shape
    cap = 3 + 2 * N
    x = np.zeros(cap)
    P = np.zeros((cap, cap))
    x[:3] = x0
    P[:3, :3] = P0
    n = 3
    slot_of = -np.ones(N, dtype=np.int64)
    owner = -np.ones(N, dtype=np.int64)
    prev_r = np.full(N, np.nan)
    prev_b = np.full(N, np.nan)
    prev_k = np.full(N, -10, dtype=np.int64)
    passes = np.zeros(N, dtype=np.int64)
    lab = np.empty(N, dtype=np.int8)
    us = np.empty(N, dtype=np.int8)
    for k in range(T1):
        n = _slam_step(
            k, method, use_ukf, x, P, n, slot_of, owner, prev_r, prev_b, prev_k, passes,
            odometry[k], ranges[k], bearings[k], params, lab, us,
        )  # fmt: skip
        if n < 0:
            return k
        poses[k, 0] = x[0]
        poses[k, 1] = x[1]
        poses[k, 2] = x[2]
        labels[k] = lab
        used[k] = us
    for i in range(N):
        if slot_of[i] >= 0:
            lm_out[i, 0] = x[3 + 2 * slot_of[i]]
            lm_out[i, 1] = x[4 + 2 * slot_of[i]]
        else:
            lm_out[i, 0] = np.nan
            lm_out[i, 1] = np.nan
    return -1


# ====================================================================================== Python API
def _method_code(method: str) -> tuple[int, bool]:
    if method not in METHODS:
        raise ConfigError(f"method={method!r}: choose one of {', '.join(METHODS)}")
    return _CODES[method], method != "ekf"


class LandmarkSlam:
    """Step-by-step landmark SLAM (the same compiled step :func:`run_filter` loops over).

    Parameters
    ----------
    n_landmarks : int
        Number of landmark identities ``N`` (measurement rows have this length).
    method : str
        One of :data:`METHODS`.
    x0 : (3,) initial pose; P0 : (3, 3) its covariance (default diag of the process noise squared).
    config : SlamConfig
    """

    def __init__(
        self,
        n_landmarks: int,
        method: str = "proposed",
        x0: NDArray[np.float64] | None = None,
        P0: NDArray[np.float64] | None = None,
        config: SlamConfig | None = None,
    ) -> None:
        self.config = config or SlamConfig()
        self.method = method
        self._code, self._ukf = _method_code(method)
        N = int(n_landmarks)
        cap = 3 + 2 * N
        self.N = N
        self.x = np.zeros(cap)  # state (capacity; the live part is x[:n])
        self.P = np.zeros((cap, cap))  # covariance (live part P[:n, :n])
        self.n = 3
        self.x[:3] = np.zeros(3) if x0 is None else np.asarray(x0, dtype=np.float64)
        c = self.config
        self.P[:3, :3] = np.diag([c.sigma_x**2, c.sigma_y**2, c.sigma_theta**2]) if P0 is None else P0
        self.slot_of = -np.ones(N, dtype=np.int64)
        self.owner = -np.ones(N, dtype=np.int64)
        self.prev_r = np.full(N, np.nan)
        self.prev_b = np.full(N, np.nan)
        self.prev_k = np.full(N, -10, dtype=np.int64)
        self.passes = np.zeros(N, dtype=np.int64)
        self.labels = np.full(N, NO_RETURN, dtype=np.int8)  # last step's gate labels
        self.used = np.zeros(N, dtype=np.int8)  # last step: 1 where the measurement entered the update
        self.k = 0
        self._params = c.params()

    def step(self, odometry: NDArray[np.float64], ranges: NDArray[np.float64], bearings: NDArray[np.float64]) -> None:
        """Process one step: ``odometry`` (3,) from the previous pose (ignored at k = 0), ranges and
        bearings (N,) with NaN for landmarks not seen."""
        n = _slam_step(
            self.k, self._code, self._ukf, self.x, self.P, self.n, self.slot_of, self.owner,
            self.prev_r, self.prev_b, self.prev_k, self.passes,
            np.asarray(odometry, dtype=np.float64), np.asarray(ranges, dtype=np.float64),
            np.asarray(bearings, dtype=np.float64), self._params, self.labels, self.used,
        )  # fmt: skip
        if n < 0:
            raise EstimationError(f"landmark SLAM ({self.method}) diverged at step {self.k}: covariance not repairable")
        self.n = n
        self.k += 1

    @property
    def pose(self) -> NDArray[np.float64]:
        """Current pose estimate ``(x, y, theta)``."""
        return self.x[:3].copy()

    @property
    def state(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The live ``(x, P)``."""
        return self.x[: self.n].copy(), self.P[: self.n, : self.n].copy()

    def in_state(self) -> NDArray[np.bool_]:
        """(N,) True for landmarks currently in the state."""
        return self.slot_of >= 0

    def landmark_estimates(self) -> NDArray[np.float64]:
        """(N, 2) estimated landmark positions, NaN for landmarks not in the state."""
        out = np.full((self.N, 2), np.nan)
        idx = np.flatnonzero(self.slot_of >= 0)
        cols = 3 + 2 * self.slot_of[idx]
        out[idx, 0] = self.x[cols]
        out[idx, 1] = self.x[cols + 1]
        return out


@dataclass
class FilterRun:
    """The output of :func:`run_filter` on one trial."""

    method: str
    poses: NDArray[np.float64]  # (T+1, 3) estimated poses
    labels: NDArray[np.int8]  # (T+1, N) gate labels (mapping.estimation.gate constants)
    used: NDArray[np.int8]  # (T+1, N) 1 where the measurement entered the update
    landmarks: NDArray[np.float64]  # (N, 2) final landmark estimates, NaN if not in the state
    seconds: float  # wall time of the filter loop
    failed_step: int = -1  # step where the filter diverged (the rest of poses is NaN), or -1
    extra: dict = field(default_factory=dict)

    @property
    def ms_per_step(self) -> float:
        """Mean wall time per step, milliseconds."""
        return 1e3 * self.seconds / max(self.poses.shape[0], 1)


def run_filter(
    odometry: NDArray[np.float64],
    ranges: NDArray[np.float64],
    bearings: NDArray[np.float64],
    method: str,
    x0: NDArray[np.float64],
    config: SlamConfig | None = None,
    P0: NDArray[np.float64] | None = None,
) -> FilterRun:
    """Run one method over a whole trial.

    Parameters
    ----------
    odometry : (T+1, 3) per-step ``(dx, dy, dtheta)`` in the previous pose's frame; row 0 unused.
    ranges, bearings : (T+1, N) measurements, NaN where not visible.
    method : one of :data:`METHODS`.
    x0 : (3,) the known start pose (it defines the map frame).
    config : SlamConfig
    P0 : (3, 3) initial pose covariance; default ``diag(sigma_x^2, sigma_y^2, sigma_theta^2)``.

    Returns
    -------
    FilterRun
        A filter that diverges (covariance not repairable) is reported through ``failed_step``
        with the remaining poses NaN, not raised, so one bad trial does not stop an experiment.
    """
    config = config or SlamConfig()
    code, ukf = _method_code(method)
    odometry = np.ascontiguousarray(odometry, dtype=np.float64)
    ranges = np.ascontiguousarray(ranges, dtype=np.float64)
    bearings = np.ascontiguousarray(bearings, dtype=np.float64)
    T1, N = ranges.shape
    if odometry.shape != (T1, 3) or bearings.shape != (T1, N):
        raise ConfigError(
            f"odometry {odometry.shape}, ranges {ranges.shape}, bearings {bearings.shape}: need (T+1, 3), (T+1, N), (T+1, N)"
        )
    if P0 is None:
        P0 = np.diag([config.sigma_x**2, config.sigma_y**2, config.sigma_theta**2])
    poses = np.full((T1, 3), np.nan)
    labels = np.full((T1, N), NO_RETURN, dtype=np.int8)
    used = np.zeros((T1, N), dtype=np.int8)
    lm = np.full((N, 2), np.nan)
    t0 = time.perf_counter()
    failed = _run(
        code, ukf, np.asarray(x0, dtype=np.float64), np.asarray(P0, dtype=np.float64),
        odometry, ranges, bearings, config.params(), poses, labels, used, lm,
    )  # fmt: skip
    seconds = time.perf_counter() - t0
    return FilterRun(method, poses, labels, used, lm, seconds, int(failed))


# re-exported label constants for callers scoring the runs
LABELS = {"static": STATIC, "moving": MOVING, "unconfirmed": UNCONFIRMED, "no_return": NO_RETURN}


drop_stale_kernels(__name__)  # cached kernels compile in other modules' kernels: mapping.core.jit_cache
