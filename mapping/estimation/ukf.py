"""The scaled unscented Kalman filter with a state whose dimension may change.

This follows the scaled unscented transform of Julier (2002) as written by Wan and van der Merwe
(2000) and Simon (*Optimal State Estimation*, 2006, ch. 14), with the corrections of
/work/shared/paper/NOTES.md to the paper's printed equations:

- weights (erratum 1): ``lambda_ = alpha**2 (n + kappa) - n``, ``Wm_0 = lambda_ / (n + lambda_)``,
  ``Wc_0 = Wm_0 + 1 - alpha**2 + beta``, and ``Wm_i = Wc_i = 1 / (2 (n + lambda_))`` for
  ``i = 1..2n``. ``Wm_0`` and ``Wc_0`` can be negative, so nothing here assumes positive weights;
- sigma points (erratum 2): ``chi_0 = x``, ``chi_i = x + [sqrt((n + lambda_) P)]_i`` and
  ``chi_{n+i} = x - [sqrt((n + lambda_) P)]_i`` (columns of the lower Cholesky factor);
- innovation and cross covariances (erratum 4): ``S = sum Wc_i (Z_i - z)(Z_i - z)^T + R`` and
  ``Pxz = sum Wc_i (chi_i - x)(Z_i - z)^T``; the predicted covariance adds ``Q``;
- gain and update (erratum 5): ``K = Pxz S^-1``, ``x = x + K y``, ``P = P - K S K^T``;
- angles (erratum 6): residuals and means go through injected functions, so headings and
  bearings are wrapped and averaged circularly (see :func:`make_mean_fn`, :func:`make_residual_fn`).

Conventions (differences from filterpy's ``UnscentedKalmanFilter``):

- the process and measurement functions are *vectorised*: ``fx(sigmas, **fx_args)`` takes all
  sigma points ``(2n+1, n)`` at once and returns ``(2n+1, n)``; ``hx(sigmas, **hx_args)`` returns
  ``(2n+1, m)``. Residual functions are vectorised too: ``residual_fn(A (k, d), b (d,)) -> (k, d)``,
  mean functions are ``mean_fn(sigmas (k, d), Wm (k,)) -> (d,)``;
- the state dimension ``n`` is whatever ``x`` currently has: landmark SLAM grows and shrinks the
  state between steps with :meth:`UnscentedKalmanFilter.augment` and
  :meth:`UnscentedKalmanFilter.remove`; weights are cached per dimension;
- by default :meth:`UnscentedKalmanFilter.update` redraws the sigma points from the predicted
  ``(x, P)`` (Simon 2006, sec. 14.3, the variant that lets the additive ``Q`` shape the
  measurement sigma points, the only one valid after the state was augmented, and what filterpy
  1.4.5 does at the end of its ``predict``). ``redraw_sigmas=False`` reuses the propagated points
  ``sigmas_f`` (Wan and van der Merwe 2000, Algorithm 3.1 without re-drawing).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapping.core.errors import ConfigError, EstimationError
from mapping.core.se2 import angle_residual, circular_mean

__all__ = [
    "MerweScaledSigmaPoints",
    "UnscentedKalmanFilter",
    "make_mean_fn",
    "make_residual_fn",
    "safe_cholesky",
    "unscented_transform",
]

logger = logging.getLogger(__name__)

Array = NDArray[np.float64]
MeanFn = Callable[[Array, Array], Array]
ResidualFn = Callable[[Array, Array], Array]

# Relative jitter tried on the diagonal before falling back to an eigenvalue clamp.
_JITTERS = (1e-12, 1e-10, 1e-8)
# Eigenvalues are clamped to at least this fraction of the largest one (or to the absolute floor).
_EIG_REL_FLOOR = 1e-12
_EIG_ABS_FLOOR = 1e-300


def default_kappa(n: int) -> float:
    """``kappa = 3 - n``, the choice of the authors' code and of Julier and Uhlmann (1997)."""
    return 3.0 - n


class MerweScaledSigmaPoints:
    """Van der Merwe's scaled sigma points and their weights (Wan and van der Merwe 2000).

    Parameters
    ----------
    alpha : float
        Spread of the points around the mean, ``0 < alpha <= 1``. Default 1e-2, the authors' value
        (NOTES.md).
    beta : float
        Prior knowledge of the distribution; 2 is optimal for a Gaussian. Default 2.
    kappa : float or callable
        Secondary scaling; a float, or a function of the dimension ``n``. Default ``3 - n``
        (:func:`default_kappa`), the authors' value. ``n + kappa`` must stay positive.

    Notes
    -----
    ``lambda_ = alpha**2 (n + kappa) - n``; with the defaults ``n + lambda_ = 3 alpha**2`` for every
    ``n``, so the points lie ``sqrt(3) alpha`` standard deviations from the mean and ``Wm_0`` is a
    large negative number (about ``-n / (3 alpha**2)``).
    """

    def __init__(
        self,
        alpha: float = 1e-2,
        beta: float = 2.0,
        kappa: float | Callable[[int], float] = default_kappa,
    ) -> None:
        if not (np.isfinite(alpha) and 0.0 < alpha <= 1.0):
            raise ConfigError(f"alpha={alpha}: the sigma-point spread must be in (0, 1]; the usual value is 1e-3..1")
        if not np.isfinite(beta):
            raise ConfigError(f"beta={beta}: must be finite; use 2 for Gaussian priors")
        self.alpha = float(alpha)
        self.beta = float(beta)
        self.kappa = kappa
        self._cache: dict[int, tuple[Array, Array, float]] = {}

    def _kappa(self, n: int) -> float:
        return float(self.kappa(n)) if callable(self.kappa) else float(self.kappa)

    def lambda_(self, n: int) -> float:
        """The scaling ``lambda_ = alpha**2 (n + kappa) - n`` for dimension ``n``."""
        return self._entry(n)[2]

    def num_sigmas(self, n: int) -> int:
        """``2 n + 1``."""
        return 2 * n + 1

    def _entry(self, n: int) -> tuple[Array, Array, float]:
        entry = self._cache.get(n)
        if entry is None:
            if n < 1:
                raise ConfigError(f"n={n}: the state dimension must be at least 1")
            kappa = self._kappa(n)
            lambda_ = self.alpha**2 * (n + kappa) - n
            if not n + lambda_ > 0.0:
                raise ConfigError(
                    f"kappa={kappa} for n={n}: n + lambda must be positive; choose kappa > -n (e.g. 3 - n or 0)"
                )
            c = 0.5 / (n + lambda_)
            Wm = np.full(2 * n + 1, c)  # mean weights
            Wc = np.full(2 * n + 1, c)  # covariance weights
            Wm[0] = lambda_ / (n + lambda_)
            Wc[0] = Wm[0] + (1.0 - self.alpha**2 + self.beta)
            Wm.setflags(write=False)
            Wc.setflags(write=False)
            entry = (Wm, Wc, lambda_)
            self._cache[n] = entry
        return entry

    def weights(self, n: int) -> tuple[Array, Array]:
        """Mean and covariance weights ``(Wm, Wc)``, each ``(2n+1,)``, cached per ``n`` (read-only).

        Follows NOTES.md erratum 1: ``Wm_0 = lambda_ / (n + lambda_)``,
        ``Wc_0 = Wm_0 + 1 - alpha**2 + beta``, ``Wm_i = Wc_i = 1 / (2 (n + lambda_))``.
        ``sum(Wm) == 1`` exactly in exact arithmetic; ``Wc`` sums to ``2 - alpha**2 + beta``.
        """
        Wm, Wc, _ = self._entry(n)
        return Wm, Wc

    def sigma_points(self, x: ArrayLike, P: ArrayLike) -> Array:
        """The ``2n+1`` sigma points of ``(x, P)`` as rows of a ``(2n+1, n)`` array.

        Row 0 is ``x``, rows ``1..n`` are ``x + L[:, i]`` and rows ``n+1..2n`` are ``x - L[:, i]``
        with ``L`` the lower Cholesky factor of ``(n + lambda_) P`` (NOTES.md erratum 2), computed
        by :func:`safe_cholesky`.
        """
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        n = x.shape[0]
        _, _, lambda_ = self._entry(n)
        L = safe_cholesky((n + lambda_) * np.asarray(P, dtype=np.float64))
        sigmas = np.empty((2 * n + 1, n))
        sigmas[0] = x
        sigmas[1 : n + 1] = x + L.T
        sigmas[n + 1 :] = x - L.T
        return sigmas


def safe_cholesky(P: ArrayLike) -> Array:
    """Lower Cholesky factor ``L`` (``L L^T = P``) with a repair for a nearly singular ``P``.

    Parameters
    ----------
    P : array_like, shape (n, n)
        A covariance matrix, symmetric positive (semi-)definite up to rounding.

    Returns
    -------
    ndarray, shape (n, n)
        Lower-triangular ``L``.

    Raises
    ------
    EstimationError
        When ``P`` is not a finite square matrix, or no repair gives a factor.

    Notes
    -----
    The repair, tried in order until ``numpy.linalg.cholesky`` succeeds:

    1. symmetrise, ``P = (P + P^T) / 2``;
    2. add ``j * s * I`` for ``j`` in 1e-12, 1e-10, 1e-8, with ``s`` the mean diagonal magnitude
       (or 1 when that is zero), the usual diagonal loading;
    3. clamp the eigenvalues of the symmetric ``P`` to at least ``1e-12`` times the largest one
       (Higham 1988, nearest positive semi-definite matrix in the Frobenius norm, made definite)
       and factor the rebuilt matrix.

    Steps 2 and 3 change ``P`` by a relative amount of at most about 1e-8 for a covariance that
    was positive semi-definite up to rounding; a matrix with large negative eigenvalues is changed
    more (its negative part is dropped), which a debug log line reports.
    """
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 2 or P.shape[0] != P.shape[1]:
        raise EstimationError(f"covariance of shape {P.shape}: must be square (n, n); check the state bookkeeping")
    if not np.all(np.isfinite(P)):
        raise EstimationError(
            "covariance contains NaN or inf and cannot be repaired; check the motion/measurement models and noise"
        )
    try:
        return np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        pass
    Ps = 0.5 * (P + P.T)
    try:
        return np.linalg.cholesky(Ps)
    except np.linalg.LinAlgError:
        pass
    n = Ps.shape[0]
    scale = float(np.mean(np.abs(np.diag(Ps)))) or 1.0
    eye = np.eye(n)
    for j in _JITTERS:
        try:
            L = np.linalg.cholesky(Ps + (j * scale) * eye)
            logger.debug("safe_cholesky: added %.1e relative jitter to the diagonal", j)
            return L
        except np.linalg.LinAlgError:
            continue
    w, V = np.linalg.eigh(Ps)
    floor = max(_EIG_REL_FLOOR * float(np.max(np.abs(w))), _EIG_ABS_FLOOR)
    logger.debug("safe_cholesky: clamped eigenvalues (min %.3e) to %.3e", float(w.min()), floor)
    Pr = (V * np.maximum(w, floor)) @ V.T
    Pr = 0.5 * (Pr + Pr.T)
    try:
        return np.linalg.cholesky(Pr)
    except np.linalg.LinAlgError:
        pass
    # The reconstruction can lose definiteness to rounding: the square root of the clamped
    # spectrum is itself a valid (non-triangular) factor; make it triangular by a QR step.
    B = V * np.sqrt(np.maximum(w, floor))
    _, Rq = np.linalg.qr(B.T)
    L = Rq.T * np.sign(np.diag(Rq))
    if not np.all(np.isfinite(L)):
        raise EstimationError("covariance could not be repaired into a Cholesky factor; check the filter's inputs")
    return L


def _linear_mean(sigmas: Array, Wm: Array) -> Array:
    return Wm @ sigmas


def _linear_residual(a: Array, b: Array) -> Array:
    return a - b


def unscented_transform(
    sigmas: ArrayLike,
    Wm: ArrayLike,
    Wc: ArrayLike,
    noise_cov: ArrayLike | None = None,
    mean_fn: MeanFn | None = None,
    residual_fn: ResidualFn | None = None,
) -> tuple[Array, Array]:
    """Mean and covariance of transformed sigma points (Wan and van der Merwe 2000, eqs. 15-16).

    Parameters
    ----------
    sigmas : array_like, shape (k, d)
        Transformed sigma points, one per row.
    Wm, Wc : array_like, shape (k,)
        Mean and covariance weights; may be negative.
    noise_cov : array_like, shape (d, d), optional
        Additive noise covariance (``Q`` or ``R``).
    mean_fn : callable, optional
        ``mean_fn(sigmas, Wm) -> (d,)``; default the weighted sum ``Wm @ sigmas``. Use
        :func:`make_mean_fn` for angle components (circular mean).
    residual_fn : callable, optional
        ``residual_fn(sigmas, mean) -> (k, d)``; default the plain difference. Use
        :func:`make_residual_fn` to wrap angle components.

    Returns
    -------
    mean : ndarray, shape (d,)
    cov : ndarray, shape (d, d)
        ``sum_i Wc_i r_i r_i^T + noise_cov`` with ``r_i = residual_fn(sigmas, mean)[i]``,
        symmetrised.
    """
    sigmas = np.asarray(sigmas, dtype=np.float64)
    Wm = np.asarray(Wm, dtype=np.float64)
    Wc = np.asarray(Wc, dtype=np.float64)
    mean = (mean_fn or _linear_mean)(sigmas, Wm)
    r = (residual_fn or _linear_residual)(sigmas, mean)
    cov = (r.T * Wc) @ r
    if noise_cov is not None:
        cov = cov + np.asarray(noise_cov, dtype=np.float64)
    cov = 0.5 * (cov + cov.T)
    return mean, cov


def make_mean_fn(angle_indices: Sequence[int] = ()) -> MeanFn:
    """A mean function for :func:`unscented_transform`: weighted sum, circular for angle components.

    Parameters
    ----------
    angle_indices : sequence of int
        Columns that hold angles (e.g. ``(2,)`` for a pose ``(x, y, theta)``, or every bearing
        column of a stacked range-bearing measurement). Their mean is
        :func:`mapping.core.se2.circular_mean` (NOTES.md erratum 6).
    """
    idx = np.asarray(list(angle_indices), dtype=np.intp)
    if idx.size == 0:
        return _linear_mean

    def mean_fn(sigmas: Array, Wm: Array) -> Array:
        m = Wm @ sigmas
        m[idx] = circular_mean(sigmas[:, idx], Wm, axis=0)
        return m

    return mean_fn


def make_residual_fn(angle_indices: Sequence[int] = ()) -> ResidualFn:
    """A vectorised residual ``a - b`` with the angle components wrapped to (-pi, pi].

    ``a`` is ``(k, d)`` or ``(d,)``, ``b`` is ``(d,)``; angle columns use
    :func:`mapping.core.se2.angle_residual`.
    """
    idx = np.asarray(list(angle_indices), dtype=np.intp)
    if idx.size == 0:
        return _linear_residual

    def residual_fn(a: Array, b: Array) -> Array:
        r = np.subtract(a, b)
        r[..., idx] = angle_residual(r[..., idx], 0.0)
        return r

    return residual_fn


class UnscentedKalmanFilter:
    """Additive-noise scaled UKF whose state may grow and shrink between steps.

    Parameters
    ----------
    x : array_like, shape (n,)
        Initial state.
    P : array_like, shape (n, n)
        Initial covariance.
    points : MerweScaledSigmaPoints, optional
        Sigma-point generator; default ``MerweScaledSigmaPoints()`` (alpha 1e-2, beta 2, kappa 3-n).
    x_mean_fn, x_residual_fn : callable, optional
        Mean and residual of states (see :func:`make_mean_fn`, :func:`make_residual_fn`); default
        linear. For SLAM pass ``make_mean_fn((2,))`` and ``make_residual_fn((2,))`` for the heading.
    z_mean_fn, z_residual_fn : callable, optional
        The same for measurements (bearings). Per-call overrides are accepted by :meth:`update`.
    redraw_sigmas : bool
        If true (default), :meth:`update` draws fresh sigma points from the predicted ``(x, P)``;
        if false it reuses the propagated ``sigmas_f`` of :meth:`predict`, unless the state was
        edited since.
    x_normalize_fn : callable, optional
        ``x_normalize_fn(x) -> x`` applied after each update (e.g. wrap the heading to (-pi, pi]).

    Attributes
    ----------
    x, P : the current estimate and covariance.
    x_prior, P_prior : after the last predict. x_post, P_post : after the last update.
    sigmas_f : (2n+1, n) propagated sigma points of the last predict.
    sigmas_h : (2n+1, m) measurement sigma points of the last update.
    K : (n, m) gain, S : (m, m) innovation covariance, y : (m,) innovation, Pxz : (n, m) cross
    covariance, z_hat : (m,) predicted measurement, nis : y^T S^-1 y of the last update.
    """

    def __init__(
        self,
        x: ArrayLike,
        P: ArrayLike,
        points: MerweScaledSigmaPoints | None = None,
        x_mean_fn: MeanFn | None = None,
        z_mean_fn: MeanFn | None = None,
        x_residual_fn: ResidualFn | None = None,
        z_residual_fn: ResidualFn | None = None,
        redraw_sigmas: bool = True,
        x_normalize_fn: Callable[[Array], Array] | None = None,
    ) -> None:
        self.x = np.array(x, dtype=np.float64).reshape(-1)  # state estimate (n,)
        self.P = np.array(P, dtype=np.float64)  # state covariance (n, n)
        self._check_shapes()
        self.points = points if points is not None else MerweScaledSigmaPoints()
        self.x_mean_fn = x_mean_fn or _linear_mean
        self.z_mean_fn = z_mean_fn or _linear_mean
        self.x_residual_fn = x_residual_fn or _linear_residual
        self.z_residual_fn = z_residual_fn or _linear_residual
        self.redraw_sigmas = bool(redraw_sigmas)
        self.x_normalize_fn = x_normalize_fn
        self.x_prior = self.x.copy()
        self.P_prior = self.P.copy()
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()
        self.sigmas_f: Array | None = None  # propagated sigma points (2n+1, n)
        self.sigmas_h: Array | None = None  # measurement sigma points (2n+1, m)
        self.K = np.zeros((self.dim_x, 0))  # Kalman gain (n, m)
        self.S = np.zeros((0, 0))  # innovation covariance (m, m)
        self.y = np.zeros(0)  # innovation (m,)
        self.Pxz = np.zeros((self.dim_x, 0))  # state-measurement cross covariance (n, m)
        self.z_hat = np.zeros(0)  # predicted measurement (m,)
        self.nis = float("nan")  # normalised innovation squared of the last update

    @property
    def dim_x(self) -> int:
        """Current state dimension ``n``."""
        return self.x.shape[0]

    def _check_shapes(self) -> None:
        n = self.x.shape[0]
        if self.P.shape != (n, n):
            raise ConfigError(f"P of shape {self.P.shape}: must be ({n}, {n}) to match x")

    # ------------------------------------------------------------------ state editing
    def augment(self, x_new: ArrayLike, P_new_block: ArrayLike, P_cross: ArrayLike | None = None) -> None:
        """Append ``k`` components to the state.

        Parameters
        ----------
        x_new : array_like, shape (k,)
            The new components' estimate.
        P_new_block : array_like, shape (k, k)
            Their covariance.
        P_cross : array_like, shape (n, k), optional
            Their cross covariance with the current state (zero when omitted). For a landmark
            initialised by an inverse observation model ``m = g(x_r, z)`` this is
            ``P[:, r] G_x^T`` (linearised) or its unscented counterpart.
        """
        x_new = np.asarray(x_new, dtype=np.float64).reshape(-1)
        k = x_new.shape[0]
        n = self.dim_x
        P_new_block = np.asarray(P_new_block, dtype=np.float64).reshape(k, k)
        P_cross = np.zeros((n, k)) if P_cross is None else np.asarray(P_cross, dtype=np.float64).reshape(n, k)
        P = np.empty((n + k, n + k))
        P[:n, :n] = self.P
        P[:n, n:] = P_cross
        P[n:, :n] = P_cross.T
        P[n:, n:] = P_new_block
        self.x = np.concatenate([self.x, x_new])
        self.P = P
        self.sigmas_f = None

    def remove(self, indices: ArrayLike) -> None:
        """Delete state components (rows and columns of ``P``) by index."""
        idx = np.asarray(indices, dtype=np.intp).reshape(-1)
        keep = np.ones(self.dim_x, dtype=bool)
        keep[idx] = False
        if not keep.any():
            raise ConfigError("remove(): cannot remove every state component; keep at least one")
        self.x = self.x[keep]
        self.P = self.P[np.ix_(keep, keep)]
        self.sigmas_f = None

    # ------------------------------------------------------------------ filter steps
    def predict(self, fx: Callable[..., Array], Q: ArrayLike, **fx_args) -> None:
        """Propagate the estimate through ``fx`` (Wan and van der Merwe 2000, eqs. 15-16).

        Parameters
        ----------
        fx : callable
            ``fx(sigmas (2n+1, n), **fx_args) -> (2n+1, n)``, the vectorised process model.
        Q : array_like, shape (n, n)
            Additive process noise covariance (NOTES.md erratum 4: added to the predicted P).
        """
        sigmas = self.points.sigma_points(self.x, self.P)
        Wm, Wc = self.points.weights(self.dim_x)
        self.sigmas_f = np.asarray(fx(sigmas, **fx_args), dtype=np.float64)
        self.x, self.P = unscented_transform(self.sigmas_f, Wm, Wc, Q, self.x_mean_fn, self.x_residual_fn)
        self.x_prior = self.x.copy()
        self.P_prior = self.P.copy()

    def predict_measurement(
        self,
        hx: Callable[..., Array],
        R: ArrayLike,
        z_mean_fn: MeanFn | None = None,
        z_residual_fn: ResidualFn | None = None,
        **hx_args,
    ) -> tuple[Array, Array, Array, Array]:
        """The predicted measurement, without changing the state.

        Returns
        -------
        z_hat : (m,) predicted measurement
        S : (m, m) innovation covariance ``sum Wc (Z - z_hat)(Z - z_hat)^T + R``
        Pxz : (n, m) cross covariance ``sum Wc (chi - x)(Z - z_hat)^T`` (NOTES.md erratum 4)
        sigmas_h : (2n+1, m) the measurement sigma points
        """
        if self.redraw_sigmas or self.sigmas_f is None or self.sigmas_f.shape[1] != self.dim_x:
            sigmas = self.points.sigma_points(self.x, self.P)
        else:
            sigmas = self.sigmas_f
        Wm, Wc = self.points.weights(self.dim_x)
        z_mean = z_mean_fn or self.z_mean_fn
        z_res = z_residual_fn or self.z_residual_fn
        sigmas_h = np.asarray(hx(sigmas, **hx_args), dtype=np.float64)
        if sigmas_h.ndim == 1:
            sigmas_h = sigmas_h[:, None]
        z_hat, S = unscented_transform(sigmas_h, Wm, Wc, R, z_mean, z_res)
        dx = self.x_residual_fn(sigmas, self.x)
        dz = z_res(sigmas_h, z_hat)
        Pxz = (dx.T * Wc) @ dz
        return z_hat, S, Pxz, sigmas_h

    def update(
        self,
        z: ArrayLike,
        hx: Callable[..., Array],
        R: ArrayLike,
        z_mean_fn: MeanFn | None = None,
        z_residual_fn: ResidualFn | None = None,
        **hx_args,
    ) -> None:
        """Correct the estimate with measurement ``z`` (NOTES.md errata 4-5).

        Parameters
        ----------
        z : array_like, shape (m,)
            The measurement.
        hx : callable
            ``hx(sigmas (2n+1, n), **hx_args) -> (2n+1, m)``, the vectorised measurement model.
        R : array_like, shape (m, m)
            Measurement noise covariance.
        z_mean_fn, z_residual_fn : callable, optional
            Override the filter's measurement mean/residual for this call (the measurement size
            changes with the number of landmarks seen).

        Notes
        -----
        ``K = Pxz S^-1`` (solved, not inverted), ``y = z - z_hat`` through the residual function,
        ``x = x + K y``, ``P = P - K S K^T`` (symmetrised).
        """
        z = np.asarray(z, dtype=np.float64).reshape(-1)
        z_res = z_residual_fn or self.z_residual_fn
        z_hat, S, Pxz, sigmas_h = self.predict_measurement(hx, R, z_mean_fn, z_res, **hx_args)
        try:
            K = np.linalg.solve(S.T, Pxz.T).T  # Kalman gain (n, m)
        except np.linalg.LinAlgError:
            raise EstimationError(
                "innovation covariance S is singular; the measurement noise R must be positive definite"
            ) from None
        y = z_res(z, z_hat)  # innovation (m,)
        self.x = self.x + K @ y
        if self.x_normalize_fn is not None:
            self.x = self.x_normalize_fn(self.x)
        P = self.P - K @ S @ K.T
        self.P = 0.5 * (P + P.T)
        self.K, self.S, self.y, self.Pxz, self.z_hat, self.sigmas_h = K, S, y, Pxz, z_hat, sigmas_h
        self.nis = float(y @ np.linalg.solve(S, y))
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()
