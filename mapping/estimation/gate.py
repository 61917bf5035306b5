"""The moving-landmark gates: the paper's Euclidean test and its dense-scan versions.

The paper (Dorvash, Eslamian and Ahmadzadeh, *Enhanced UKF-based SLAM in dynamic environments:
Euclidean approach*, Algorithm 2 and Fig. 2) keeps a landmark as stationary when the distance the
robot measures at step k+1 agrees, within ``epsilon``, with the distance predicted by the law of
cosines from the distance at step k, the robot's own step length ``d_s`` and the angle ``alpha``
between its direction of travel and the direction to the landmark.

Gate labels (docs/ARCHITECTURE.md): :data:`STATIC`, :data:`MOVING`, :data:`UNCONFIRMED` (no
counterpart in the previous scan, so the two-snapshot test cannot be run) and :data:`NO_RETURN`.

Dense scans (:data:`GATES`):

- ``none``: the conventional filter, every return is used.
- ``euclidean``: the paper's test for every point. The association is by bearing: each return of
  scan k is moved into the frame of scan k+1 by the robot's own motion estimate (odometry and
  compass, never the truth), where its distance is the law-of-cosines ``d_hat``; neighbouring
  returns on one surface are joined so that every beam of scan k+1 between them gets the
  surface's distance (:func:`predict_scan`). ``|d_hat - d| <= epsilon`` keeps the point as
  static. A beam on which nothing of scan k lands is unconfirmed; a beam whose range grew past
  a surface that was moving, or was the end of a surface, sees revealed background and is
  unconfirmed too (:func:`euclidean_labels`). ``epsilon`` defaults to :func:`default_epsilon`
  of the configured noise.
- ``adaptive`` (beyond the paper): the threshold of each point is a chi-square bound of its
  predicted residual (range noise plus the motion covariance projected onto the point and onto
  the surface's slope, :func:`adaptive_threshold`), and the points are tested against the maps
  built so far (:func:`adaptive_labels`): a point in space the occupancy grid knows to be free
  and away from every established static map point is moving, whatever its scan-to-scan
  residual (this catches slow movers and the circling mover of the paper's Fig. 3). Finally a
  compact object some of whose points move is moving as a whole (:func:`propagate_to_objects`),
  an object seen moving stays moving while it stands, for ``hold_scans`` (also when it comes back
  into view standing near where it went out of view), and an untracked object
  flagged in one place for ``accept_persistent_scans`` is a new static object (:func:`hold_tracked`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from mapping.core.errors import ConfigError
from mapping.core.jit_cache import drop_stale_kernels
from mapping.core.se2 import cos_sin

__all__ = [
    "GATES",
    "MOVING",
    "NO_RETURN",
    "STATIC",
    "UNCONFIRMED",
    "GateConfig",
    "ScanPrediction",
    "adaptive_labels",
    "adaptive_threshold",
    "beam_layout",
    "default_epsilon",
    "euclidean_labels",
    "euclidean_landmark_test",
    "hold_tracked",
    "law_of_cosines_distance",
    "person_like",
    "predict_scan",
    "propagate_to_objects",
    "segment_shape",
    "track_memory",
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
    The law of cosines in the triangle (robot at k, robot at k+1, landmark), paper Fig. 2,
    evaluated as ``sqrt((d_s - d_k)^2 + 4 d_s d_k sin^2(alpha / 2))`` (the same equation, since
    ``1 - cos(alpha) = 2 sin^2(alpha / 2)``): a sum of two non-negative terms, so there is no
    cancellation when the robot lands near the landmark (``d_hat`` near 0, where the printed form
    loses half its digits).
    """
    d_k = np.asarray(d_k, dtype=np.float64)
    d_s = np.asarray(d_s, dtype=np.float64)
    alpha = np.asarray(alpha, dtype=np.float64)
    half = np.sin(0.5 * alpha)
    return np.sqrt((d_s - d_k) ** 2 + 4.0 * d_s * d_k * half * half)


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


# ---------------------------------------------------------------------------------- dense scans
@dataclass
class GateConfig:
    """Which moving-point gate to run on dense scans, and its parameters.

    ``none`` uses every point (the conventional filter); ``euclidean`` is the paper's test carried
    over to dense scans (:func:`predict_scan`, :func:`euclidean_labels`); ``adaptive`` scales the
    threshold by each point's predicted uncertainty, also tests points against the static map
    built so far (:func:`adaptive_labels`), extends a verdict to small objects
    (:func:`propagate_to_objects`) and keeps tracked objects moving while they stand
    (:func:`hold_tracked`; ``hold_scans: 0`` turns that off, and the estimate is the one before).
    """

    name: str = "adaptive"  # one of GATES; adaptive is the best measured (BENCHMARKS.md, "Gates")
    epsilon: float | None = None  # m; None: default_epsilon(sigma_x, sigma_m) of the assumed noise
    jump_abs: float = 0.10  # m; neighbouring returns closer than jump_abs + jump_rel * range form a surface
    jump_rel: float = 0.10  # unitless; see jump_abs
    max_span_beams: int = 24  # beams; longest surface segment rendered between two neighbouring returns
    chi2: float = 10.83  # adaptive: 1-dof chi-square bound of a static point's residual (99.9 %)
    sigma_model: float = 0.01  # m; adaptive: model error of the interpolated prediction (std)
    map_near: float = 0.10  # m; adaptive: a point this close to the static map is static
    map_far: float = 0.20  # m; adaptive: a point farther than this from the map, in free space, is moving
    free_logodds: float = -1.0  # adaptive: a point whose cell and 8 neighbours are below this is in free space
    free_logodds_strict: float = -1.6  # adaptive: ... and so is a point whose own cell is below this
    map_established: int = 10  # adaptive: a map voxel that averaged this many points vouches for points near it,
    map_age: int = 5  # scans; ... and so does one that has survived this long without being found in free space
    object_extent: float = 1.2  # m; adaptive: segments this small are objects, moving as a whole
    object_fraction: float = 0.1  # adaptive: fraction of an object's points that must be moving
    hold_scans: int = 600  # scans; adaptive: an object seen moving stays moving while it stands this long (0: off)
    hold_reach_m: float = 0.3  # m; adaptive: how far a standing object's points may lie from where it moved
    hold_jump_rel: float = (
        0.02  # adaptive: jump_rel of the segments tracked (a person stands apart from the wall behind)
    )
    accept_persistent_scans: int = 10  # scans; adaptive: an untracked object flagged in one place this long is kept
    hold_gap_scans: int = 10  # scans; adaptive: a flagged object this soon after a track moved near it continues it
    hold_coast_scans: int = 100  # scans; adaptive: a track out of view this long may reappear standing (0: off)
    hold_coast_m: float = 1.5  # m; adaptive: ... this far from where it was last seen
    # adaptive: only a person-shaped object coasts (segment_shape, person_like; Arras, Mozos and Burgard 2007)
    person_min_points: int = 6  # beams; fewer returns cannot tell an arc from a corner (only flat from curved)
    person_width_m: float = 0.7  # m; widest end-to-end extent of a person's segment (a body, two legs)
    person_radius_m: float = 0.5  # m; largest radius of the circle fitted to a person's segment
    person_line_sigmas: float = 1.0  # range sigmas; least RMS bulge of the points from their best line (not flat)
    person_corner_ratio: float = 1.5  # the fitted circle's RMS residual is below this times the corner fit's

    def __post_init__(self) -> None:
        if self.name not in GATES:
            raise ConfigError(f"GateConfig.name={self.name!r}: choose one of {', '.join(GATES)}")
        if self.epsilon is not None and not (math.isfinite(self.epsilon) and self.epsilon > 0.0):
            raise ConfigError(f"GateConfig.epsilon={self.epsilon!r}: give a positive number of metres or None")
        if int(self.map_established) < 1 or int(self.map_age) < 0:
            raise ConfigError(
                f"GateConfig.map_established={self.map_established} / map_age={self.map_age}: use >= 1 points / >= 0 scans"
            )
        if not 0.0 < self.object_fraction <= 1.0:
            raise ConfigError(f"GateConfig.object_fraction={self.object_fraction}: must be in (0, 1]")
        for field_name in (
            "jump_abs",
            "jump_rel",
            "chi2",
            "sigma_model",
            "map_near",
            "map_far",
            "object_extent",
            "hold_reach_m",
            "hold_jump_rel",
            "hold_coast_m",
            "person_width_m",
            "person_radius_m",
            "person_line_sigmas",
            "person_corner_ratio",
        ):
            value = float(getattr(self, field_name))
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"GateConfig.{field_name}={value!r}: must be a finite number >= 0")
        if self.map_far < self.map_near:
            raise ConfigError(f"GateConfig.map_far={self.map_far} must be >= map_near={self.map_near} metres")
        if int(self.hold_scans) < 0:
            raise ConfigError(f"GateConfig.hold_scans={self.hold_scans}: use 0 (off) or a positive scan count")
        if int(self.hold_coast_scans) < 0:
            raise ConfigError(
                f"GateConfig.hold_coast_scans={self.hold_coast_scans}: use 0 (off) or a positive scan count"
            )
        if int(self.person_min_points) < 4:
            raise ConfigError(
                f"GateConfig.person_min_points={self.person_min_points}: a corner fit needs at least 4 beams"
            )
        if int(self.max_span_beams) < 1:
            raise ConfigError(f"GateConfig.max_span_beams={self.max_span_beams}: must be at least 1 beam")
        for field_name in ("free_logodds", "free_logodds_strict"):
            value = getattr(self, field_name)
            if not (math.isfinite(value) and value < 0.0):
                raise ConfigError(f"GateConfig.{field_name}={value}: must be a negative log odds")


@dataclass
class ScanPrediction:
    """The previous scan's surfaces seen from the current pose, per current beam.

    Attributes
    ----------
    d_hat : (B,) float64
        Predicted range of a stationary world on each current beam, metres: of the previous
        scan's surfaces that fall on the beam, the one nearest to the measured range; NaN where
        no surface of the previous scan projects onto the beam.
    slope : (B,) float64
        ``d d_hat / d bearing`` of that surface, metres per radian (0 for a lone point).
    d_front : (B,) float64
        The nearest predicted surface on the beam (what a stationary world would occlude with).
    source_moving : (B,) bool
        That front surface may vanish from the beam without the world having moved: it came
        from a point the gate labelled :data:`MOVING` in the previous scan, or from the end of a
        surface (or a lone point), past which parallax reveals what was hidden.
    """

    d_hat: NDArray[np.float64]
    slope: NDArray[np.float64]
    d_front: NDArray[np.float64]
    source_moving: NDArray[np.bool_]


@njit(cache=True, nogil=True)
def _offer(j, t, sl, mv, d_now, d_hat, slope, d_front, front_moving):  # pragma: no cover - compiled
    """Offer the predicted surface distance ``t`` to beam ``j``: keep the best match and the front.

    ``mv`` is True when the surface may vanish from this beam without anything having moved
    (it came from a moving point, or from the end of a surface, where parallax reveals what
    lies behind).
    """
    if t <= 0.0:
        return
    if not (t >= d_front[j]):
        d_front[j] = t
        front_moving[j] = mv
    if math.isnan(d_hat[j]) or abs(d_now[j] - t) < abs(d_now[j] - d_hat[j]):
        d_hat[j] = t
        slope[j] = sl


@njit(cache=True, nogil=True)
def _render(
    qx, qy, u, dq, valid, connected, moving, d_now, ca, sa, B, full, max_span, d_hat, slope, d_front, front_moving
):  # pragma: no cover - compiled
    """Render the previous scan (points ``q`` in the current frame) onto the current beams.

    A beam ``j`` has direction ``(ca[j], sa[j])``; ``u`` is each point's bearing in beam units
    and ``dq`` its distance. Consecutive connected points form a segment; every
    current beam whose direction lies between the segment's end bearings (extended by one
    beam past a surface's end) gets the ray-line intersection distance; a point connected to
    neither neighbour is splatted onto its nearest beam. Each beam keeps the candidate nearest to
    its measured range ``d_now`` and, separately, the nearest candidate to the robot.
    """
    N = qx.shape[0]
    for i in range(N):
        if not valid[i]:
            continue
        ui = u[i]
        has_left = connected[i - 1]  # connected[-1] is False unless the scan is a full circle
        if connected[i]:
            k = i + 1
            if k == N:
                k = 0
            uk = u[k]
            if full:
                if uk - ui > 0.5 * B:
                    uk -= B
                elif ui - uk > 0.5 * B:
                    uk += B
            ext_i = 0.0 if has_left else 1.0
            ext_k = 0.0 if connected[k] else 1.0
            if ui <= uk:
                lo = ui - ext_i
                hi = uk + ext_k
            else:
                lo = uk - ext_k
                hi = ui + ext_i
            j0 = math.ceil(lo)
            j1 = math.floor(hi)
            if j1 - j0 + 1 > max_span:
                continue
            ex = qx[k] - qx[i]
            ey = qy[k] - qy[i]
            di = dq[i]
            dk = dq[k]
            du = uk - ui
            sl = 0.0
            if du != 0.0:
                sl = (dk - di) / du  # per beam; the caller divides by da
            mv = moving[i] or moving[k]
            for j in range(j0, j1 + 1):
                edge = j < min(ui, uk) or j > max(ui, uk)
                jj = j
                if full:
                    jj = j % B
                elif j < 0 or j >= B:
                    continue
                cx = ca[jj]
                cy = sa[jj]
                # ray t (cx, cy) = q_i + s e  ->  t = (q_i x e) / (c x e)
                den = cx * ey - cy * ex
                if den == 0.0:
                    t = min(di, dk)
                else:
                    t = (qx[i] * ey - qy[i] * ex) / den
                _offer(jj, t, sl, mv or edge, d_now, d_hat, slope, d_front, front_moving)
        elif not has_left:
            j = math.floor(ui + 0.5)
            if full:
                j = j % B
            elif j < 0 or j >= B:
                continue
            _offer(j, dq[i], 0.0, True, d_now, d_hat, slope, d_front, front_moving)


@njit(cache=True, nogil=True)
def _predict(
    r, ca, sa, moving, d_now, tx, ty, dth, jump_abs, jump_rel, a0, da, full, max_span, d_hat, slope, d_front, src_moving
):  # pragma: no cover
    """Move the previous returns into the current frame, find surfaces, and render them.

    ``ca, sa`` are the cosines and sines of the beam angles (:func:`mapping.core.se2.cos_sin`).
    """
    B = r.shape[0]
    valid = np.empty(B, dtype=np.bool_)
    qx = np.empty(B)
    qy = np.empty(B)
    u = np.empty(B)
    dq = np.empty(B)
    c = math.cos(dth)
    s = math.sin(dth)
    for i in range(B):
        valid[i] = math.isfinite(r[i])
        ri = r[i] if valid[i] else 0.0
        px = ri * ca[i] - tx
        py = ri * sa[i] - ty
        qx[i] = c * px + s * py
        qy[i] = -s * px + c * py
        u[i] = (math.atan2(qy[i], qx[i]) - a0) / da
        dq[i] = math.hypot(qx[i], qy[i])
        d_hat[i] = np.nan
        d_front[i] = np.nan
        slope[i] = 0.0
        src_moving[i] = False
    connected = np.zeros(B, dtype=np.bool_)
    for i in range(B):
        k = i + 1
        if k == B:
            if not full:
                break
            k = 0
        if valid[i] and valid[k]:
            connected[i] = abs(r[i] - r[k]) <= jump_abs + jump_rel * min(r[i], r[k])
    _render(
        qx, qy, u, dq, valid, connected, moving, d_now, ca, sa, B, full, max_span, d_hat, slope, d_front, src_moving
    )
    for i in range(B):
        slope[i] /= da


def spans_full_turn(span: float, step: float) -> bool:
    """Whether beams from the first to the last ``span`` radians apart, ``step`` radians between
    neighbours, cover a full turn: the last beam's neighbour is then the first, a step further on."""
    return abs(span + step - 2.0 * math.pi) < 0.5 * step


def beam_layout(angles: ArrayLike) -> tuple[float, float, bool]:
    """``(a0, da, full_circle)`` of evenly spaced, increasing beam angles (radians)."""
    angles = np.asarray(angles, dtype=np.float64)
    B = angles.shape[0]
    if B < 2:
        raise ConfigError("a dense gate needs scans of at least 2 beams; use gate 'none' for single beams")
    da = float(angles[1] - angles[0])
    if not da > 0.0 or not np.allclose(np.diff(angles), da, rtol=1e-6, atol=1e-9):
        raise ConfigError("beam angles must be evenly spaced and increasing for the dense gate; resample the scan")
    return float(angles[0]), da, spans_full_turn(float(angles[-1] - angles[0]), da)


def predict_scan(
    prev_ranges: ArrayLike,
    prev_labels: ArrayLike,
    motion: ArrayLike,
    angles: ArrayLike,
    ranges: ArrayLike,
    jump_abs: float = 0.10,
    jump_rel: float = 0.10,
    max_span_beams: int = 24,
    layout: tuple[float, float, bool] | None = None,
) -> ScanPrediction:
    """Predict, per current beam, the range of a stationary world from the previous scan.

    Parameters
    ----------
    prev_ranges : array_like, shape (B,)
        The previous scan's ranges, metres, NaN for no return. Same beam angles as now.
    prev_labels : array_like, shape (B,)
        The gate labels of the previous scan.
    motion : array_like, shape (3,)
        The robot's own estimate of its motion ``(dx, dy, dtheta)`` from the previous scan to
        this one, in the previous robot frame (odometry and compass, never ground truth).
    angles : array_like, shape (B,)
        Beam angles in the robot frame, evenly spaced and increasing, radians.
    ranges : array_like, shape (B,)
        The current ranges; where several predicted surfaces fall on one beam (an occlusion
        edge, a surface seen through a gap) the one nearest to the measured range is the beam's
        counterpart.
    jump_abs, jump_rel, max_span_beams
        Surface reconstruction: neighbouring returns ``i, i+1`` of the previous scan form a
        surface segment when ``|r_i - r_{i+1}| <= jump_abs + jump_rel min(r_i, r_{i+1})``.
    layout : tuple, optional
        ``(a0, da, full_circle)`` of ``angles`` from :func:`beam_layout`, to skip its checks.

    Returns
    -------
    ScanPrediction

    Notes
    -----
    This is Algorithm 2 of the paper for every point at once. A previous point ``p`` at range
    ``d_k`` and bearing ``phi`` is moved into the current frame, ``q = R(-dtheta) (p - t)`` with
    ``t = (dx, dy)``; its distance ``|q|`` is exactly the law-of-cosines prediction
    ``d_hat = sqrt(d_s^2 + d_k^2 - 2 d_s d_k cos(alpha))`` with ``d_s = |t|`` and
    ``alpha = phi - atan2(dy, dx)`` (paper Fig. 2; :func:`law_of_cosines_distance`). A dense
    scan has no landmark identities, so the association is by bearing: the current beam on which
    ``q`` lies measures the same surface. Between two neighbouring returns on one surface the
    prediction is the ray-segment intersection, so a beam that falls between two projected
    points (bearings rarely coincide) still gets the surface's distance; a lone point is splatted
    onto its nearest beam. Where surfaces overlap after the motion the nearest one wins
    (occlusion) for ``d_front``, and the one nearest the measured range is the counterpart
    ``d_hat``; a beam onto which nothing projects gets NaN (newly seen, no counterpart).
    """
    r = np.ascontiguousarray(prev_ranges, dtype=np.float64)
    a = np.ascontiguousarray(angles, dtype=np.float64)
    lab = np.asarray(prev_labels)
    u = np.asarray(motion, dtype=np.float64).reshape(3)
    if r.shape != a.shape or lab.shape != a.shape:
        raise ConfigError(
            f"previous scan has {r.shape[0]} ranges and {lab.shape[0]} labels for {a.shape[0]} beams; keep the beam layout"
        )
    a0, da, full = beam_layout(a) if layout is None else layout
    B = a.shape[0]
    d_now = np.ascontiguousarray(ranges, dtype=np.float64)
    if d_now.shape != a.shape:
        raise ConfigError(f"current scan has {d_now.shape[0]} ranges for {a.shape[0]} beams; pass one range per beam")
    d_hat = np.empty(B)
    d_front = np.empty(B)
    slope = np.empty(B)
    src_moving = np.empty(B, dtype=np.bool_)
    ca, sa = cos_sin(a)
    _predict(
        r,
        ca,
        sa,
        lab == MOVING,
        d_now,
        float(u[0]),
        float(u[1]),
        float(u[2]),
        float(jump_abs),
        float(jump_rel),
        a0,
        da,
        bool(full),
        int(max_span_beams),
        d_hat,
        slope,
        d_front,
        src_moving,
    )
    return ScanPrediction(d_hat=d_hat, slope=slope, d_front=d_front, source_moving=src_moving)


def euclidean_labels(ranges: ArrayLike, prediction: ScanPrediction, epsilon: float | ArrayLike) -> NDArray[np.int8]:
    """Gate labels of a dense scan by the paper's Euclidean test.

    Parameters
    ----------
    ranges : array_like, shape (B,)
        The current scan's ranges d, metres, NaN for no return.
    prediction : ScanPrediction
        From :func:`predict_scan`.
    epsilon : float or array_like (B,)
        Threshold, metres (per beam for the adaptive gate).

    Returns
    -------
    ndarray of int8, shape (B,)
        :data:`NO_RETURN` for NaN ranges; :data:`UNCONFIRMED` where nothing of the previous scan
        projects onto the beam; :data:`STATIC` where ``|d_hat - d| <= epsilon`` (paper, Algorithm
        2); :data:`MOVING` otherwise, except that a beam whose range *grew* past a front surface
        that was itself moving, or was the end of a surface, is :data:`UNCONFIRMED`: it most
        likely sees background revealed by a departed mover or by parallax, which one snapshot
        cannot confirm. (A beam whose range grew through the middle of a static surface stays
        :data:`MOVING`: static surfaces do not vanish.)
    """
    d = np.ascontiguousarray(ranges, dtype=np.float64)
    eps = np.broadcast_to(np.asarray(epsilon, dtype=np.float64), d.shape)
    out = np.empty(d.shape, dtype=np.int8)
    _classify(d, prediction.d_hat, prediction.d_front, prediction.source_moving, np.ascontiguousarray(eps), out)
    return out


@njit(cache=True, nogil=True)
def _classify(d, d_hat, d_front, source_moving, eps, out):  # pragma: no cover - compiled
    for j in range(d.shape[0]):
        if not math.isfinite(d[j]):
            out[j] = NO_RETURN
        elif math.isnan(d_hat[j]):
            out[j] = UNCONFIRMED
        elif abs(d[j] - d_hat[j]) <= eps[j]:
            out[j] = STATIC
        elif source_moving[j] and d[j] - d_front[j] > eps[j]:
            out[j] = UNCONFIRMED
        else:
            out[j] = MOVING


@njit(cache=True, nogil=True)
def _walk_start(r, full, jump_abs, jump_rel):  # pragma: no cover - compiled
    """The beam a segment walk starts at: 0, or for a full-circle scan the first beam after a break.

    Starting after a break keeps the wrap-around segment whole.
    """
    B = r.shape[0]
    if full:
        for i in range(B):
            k = i + 1 if i + 1 < B else 0
            if not (
                math.isfinite(r[i])
                and math.isfinite(r[k])
                and abs(r[i] - r[k]) <= jump_abs + jump_rel * min(r[i], r[k])
            ):
                return k
    return 0


@njit(cache=True, nogil=True)
def _segment_length(r, full, jump_abs, jump_rel, start, i):  # pragma: no cover - compiled
    """Beams in the segment that begins at walk position ``i`` (beam ``(start + i) % B``, a return).

    The segment grows while the next beam returns within ``jump_abs + jump_rel * min`` of the
    last one's range; a scan that is not a full circle does not wrap round.
    """
    B = r.shape[0]
    n = 1
    while i + n < B:
        jp = (start + i + n - 1) % B
        jn = (start + i + n) % B
        if not full and jn < jp:
            break
        if not (math.isfinite(r[jn]) and abs(r[jp] - r[jn]) <= jump_abs + jump_rel * min(r[jp], r[jn])):
            break
        n += 1
    return n


@njit(cache=True, nogil=True)
def _span(r, ca, sa, j0, j1):  # pragma: no cover - compiled
    """Distance between the points of beams ``j0`` and ``j1`` (a segment's end points)."""
    ex = r[j1] * ca[j1] - r[j0] * ca[j0]
    ey = r[j1] * sa[j1] - r[j0] * sa[j0]
    return math.hypot(ex, ey)


@njit(cache=True, nogil=True)
def _propagate(r, ca, sa, labels, full, jump_abs, jump_rel, max_extent, min_fraction, out):  # pragma: no cover
    B = r.shape[0]
    for i in range(B):
        out[i] = labels[i]
    # start each segment after a break, so a full-circle scan's wrap-around segment stays whole
    start = _walk_start(r, full, jump_abs, jump_rel)
    i = 0
    while i < B:
        j0 = (start + i) % B
        if not math.isfinite(r[j0]):
            i += 1
            continue
        n = _segment_length(r, full, jump_abs, jump_rel, start, i)
        moving = 0
        for t in range(n):
            if labels[(start + i + t) % B] == 1:
                moving += 1
        if moving >= 2 and moving >= min_fraction * n and _span(r, ca, sa, j0, (start + i + n - 1) % B) <= max_extent:
            for t in range(n):
                out[(start + i + t) % B] = 1
        i += n


def propagate_to_objects(
    ranges: ArrayLike,
    angles: ArrayLike,
    labels: ArrayLike,
    jump_abs: float = 0.10,
    jump_rel: float = 0.10,
    max_extent: float = 1.2,
    min_fraction: float = 0.1,
    layout: tuple[float, float, bool] | None = None,
) -> NDArray[np.int8]:
    """Label whole small objects moving when enough of their points are.

    Parameters
    ----------
    ranges, angles : array_like, shape (B,)
        The scan, metres and radians (angles increasing).
    labels : array_like, shape (B,)
        Gate labels.
    jump_abs, jump_rel : float
        Neighbouring returns with ``|r_i - r_{i+1}| <= jump_abs + jump_rel min(r_i, r_{i+1})``
        belong to one surface segment.
    max_extent : float
        Segments whose end points are at most this far apart (metres) are objects (a person, a
        cart); longer ones are walls and are left alone.
    min_fraction : float
        The fraction (and at least 2) of an object's points that must be :data:`MOVING`.
    layout : tuple, optional
        :func:`beam_layout` of ``angles``, to skip its checks.

    Returns
    -------
    ndarray of int8
        ``labels`` with every point of such an object set to :data:`MOVING`.

    Notes
    -----
    A mover that slides along its own outline (slowly, or around the robot as in the paper's
    Fig. 3) keeps most of its points at the distance the scan-to-scan test predicts; only its
    leading and trailing edges disagree. Its points form one compact segment, so the edges'
    verdict is extended to the whole segment.
    """
    r = np.ascontiguousarray(ranges, dtype=np.float64)
    a = np.ascontiguousarray(angles, dtype=np.float64)
    lab = np.ascontiguousarray(labels, dtype=np.int8)
    out = np.empty_like(lab)
    full = (beam_layout(a) if layout is None else layout)[2]
    ca, sa = cos_sin(a)
    _propagate(
        r, ca, sa, lab, bool(full), float(jump_abs), float(jump_rel), float(max_extent), float(min_fraction), out
    )
    return out


def adaptive_threshold(
    ranges: ArrayLike,
    angles: ArrayLike,
    prediction: ScanPrediction,
    Q: ArrayLike,
    sigma_range: float,
    sigma_model: float,
    chi2: float,
) -> NDArray[np.float64]:
    """Per-beam threshold ``sqrt(chi2 * var)`` of the residual ``d - d_hat`` of a static point.

    Parameters
    ----------
    ranges, angles : array_like, shape (B,)
        The current scan.
    prediction : ScanPrediction
        From :func:`predict_scan`; its ``slope`` carries the surface's incidence.
    Q : array_like, shape (3, 3)
        Covariance of the motion estimate between the two scans, ``(dx, dy, dtheta)``.
    sigma_range : float
        Range noise standard deviation, metres.
    sigma_model, chi2 : float
        Interpolation model error (metres) and the chi-square bound (1 dof).

    Returns
    -------
    ndarray, shape (B,)
        Threshold in metres.

    Notes
    -----
    First-order propagation (Thrun et al. 2005, sec. 3.3): with ``e`` the unit vector of the
    beam and ``n`` its normal, a translation error ``dt`` changes the range of the point by
    ``-e . dt`` and its bearing by ``-(n . dt) / d``, a heading error ``dtheta`` changes the
    bearing by ``-dtheta``; a bearing change moves the prediction along the surface by ``slope``
    per radian. Both scans' range noise adds ``2 sigma_range^2``.
    """
    d = np.ascontiguousarray(ranges, dtype=np.float64)
    a = np.ascontiguousarray(angles, dtype=np.float64)
    Q = np.ascontiguousarray(Q, dtype=np.float64)
    out = np.empty(d.shape[0])
    ca, sa = cos_sin(a)
    _threshold(d, ca, sa, prediction.slope, Q, 2.0 * sigma_range**2 + sigma_model**2, float(chi2), out)
    return out


@njit(cache=True, nogil=True)
def _threshold(d, ca, sa, slope, Q, var0, chi2, out):  # pragma: no cover - compiled
    for j in range(d.shape[0]):
        ex = ca[j]
        ey = sa[j]
        var_along = ex * ex * Q[0, 0] + 2.0 * ex * ey * Q[0, 1] + ey * ey * Q[1, 1]
        var_normal = ey * ey * Q[0, 0] - 2.0 * ex * ey * Q[0, 1] + ex * ex * Q[1, 1]
        dd = d[j] if (math.isfinite(d[j]) and d[j] > 0.0) else 1.0
        var_bearing = var_normal / (dd * dd) + Q[2, 2]
        out[j] = math.sqrt(chi2 * (var0 + var_along + slope[j] * slope[j] * var_bearing))


def adaptive_labels(
    ranges: ArrayLike,
    prediction: ScanPrediction,
    threshold: ArrayLike,
    map_distance: ArrayLike,
    in_free_space: ArrayLike,
    map_near: float,
    map_far: float,
    map_established: ArrayLike | None = None,
) -> NDArray[np.int8]:
    """Gate labels combining the uncertainty-scaled scan test with the static map built so far.

    Parameters
    ----------
    ranges : array_like, shape (B,)
        Current ranges, metres.
    prediction : ScanPrediction
        From :func:`predict_scan`.
    threshold : array_like, shape (B,)
        From :func:`adaptive_threshold`, metres.
    map_distance : array_like, shape (B,)
        Distance from each point (placed with the predicted pose) to the nearest point of the
        static map, metres (inf when none is within reach).
    in_free_space : array_like, shape (B,)
        The point lies in cells the occupancy grid knows to be free.
    map_near, map_far : float
        Distances to the map, metres, below which a point is static and above which a point in
        free space is moving.
    map_established : array_like of bool, shape (B,), optional
        The nearest map point has been seen often enough to vouch for a point near it (default:
        every map point does).

    Returns
    -------
    ndarray of int8, shape (B,)

    Notes
    -----
    Rules, strongest last: a point gets the scan-to-scan test of :func:`euclidean_labels` with the
    per-point threshold; a point within ``map_near`` of an established static map point is
    :data:`STATIC` (it lies on a surface seen many times, e.g. the wall revealed behind a
    departed mover); a point inside known free space and not within ``map_far`` of an established
    map point is :data:`MOVING` (a static world cannot put a surface where beams have passed
    freely; this catches slow movers and the circling mover of the paper's Fig. 3, which keep the
    scan-to-scan residual small). Young map points do not vouch for anything: they may be a mover
    that passed the scan-to-scan test once and would otherwise drag the map along with it.
    """
    d = np.ascontiguousarray(ranges, dtype=np.float64)
    thr = np.ascontiguousarray(np.broadcast_to(np.asarray(threshold, dtype=np.float64), d.shape))
    dist = np.ascontiguousarray(map_distance, dtype=np.float64)
    free = np.ascontiguousarray(in_free_space, dtype=np.bool_)
    if map_established is None:
        established = np.ones(d.shape, dtype=np.bool_)
    else:
        established = np.ascontiguousarray(map_established, dtype=np.bool_)
    out = np.empty(d.shape, dtype=np.int8)
    _classify(d, prediction.d_hat, prediction.d_front, prediction.source_moving, thr, out)
    _map_rules(out, dist, free, established, float(map_near), float(map_far))
    return out


@njit(cache=True, nogil=True)
def _map_rules(out, dist, free, established, map_near, map_far):  # pragma: no cover - compiled
    for j in range(out.shape[0]):
        if out[j] == NO_RETURN:
            continue
        if established[j] and dist[j] <= map_near:
            out[j] = STATIC
        if free[j] and not (established[j] and dist[j] <= map_far):
            out[j] = MOVING


# ---------------------------------------------------------------------------------- segment shape
@njit(cache=True, nogil=True)
def _mean_xy(px, py, i0, i1):  # pragma: no cover - compiled
    """The mean of points ``i0 .. i1 - 1``."""
    mx = 0.0
    my = 0.0
    for i in range(i0, i1):
        mx += px[i]
        my += py[i]
    return mx / (i1 - i0), my / (i1 - i0)


@njit(cache=True, nogil=True)
def _line_ssr(px, py, i0, i1):  # pragma: no cover - compiled
    """Sum of squared orthogonal distances of points ``i0 .. i1 - 1`` to their total-least-squares
    line: the smaller eigenvalue of their scatter matrix (two-pass, centred)."""
    mx, my = _mean_xy(px, py, i0, i1)
    sxx = 0.0
    syy = 0.0
    sxy = 0.0
    for i in range(i0, i1):
        u = px[i] - mx
        v = py[i] - my
        sxx += u * u
        syy += v * v
        sxy += u * v
    half = 0.5 * (sxx - syy)
    return max(0.5 * (sxx + syy) - math.sqrt(half * half + sxy * sxy), 0.0)


@njit(cache=True, nogil=True)
def _segment_shape(px, py):  # pragma: no cover - compiled
    """Shape features of an ordered segment of ``n >= 3`` points (:func:`segment_shape`):
    ``(width, line_rms, corner_rms, circle_rms, radius)``, metres."""
    n = px.shape[0]
    width = math.hypot(px[n - 1] - px[0], py[n - 1] - py[0])
    line_rms = math.sqrt(_line_ssr(px, py, 0, n) / n)
    corner = np.inf
    for m in range(2, n - 1):  # two lines of at least 2 points each, split between points m - 1 and m
        corner = min(corner, _line_ssr(px, py, 0, m) + _line_ssr(px, py, m, n))
    corner_rms = math.sqrt(corner / n)
    # Kasa's algebraic circle, solved in centred coordinates u, v (Bullock's form of the normal equations)
    mx, my = _mean_xy(px, py, 0, n)
    suu = 0.0
    svv = 0.0
    suv = 0.0
    suuu = 0.0
    svvv = 0.0
    suvv = 0.0
    svuu = 0.0
    for i in range(n):
        u = px[i] - mx
        v = py[i] - my
        suu += u * u
        svv += v * v
        suv += u * v
        suuu += u * u * u
        svvv += v * v * v
        suvv += u * v * v
        svuu += v * u * u
    det = suu * svv - suv * suv
    if not det > 1e-12 * (suu + svv) ** 2:  # collinear points: no finite circle
        return width, line_rms, corner_rms, np.inf, np.inf
    bu = 0.5 * (suuu + suvv)
    bv = 0.5 * (svvv + svuu)
    uc = (bu * svv - bv * suv) / det
    vc = (bv * suu - bu * suv) / det
    radius = math.sqrt(uc * uc + vc * vc + (suu + svv) / n)
    ssr = 0.0
    for i in range(n):
        e = math.hypot(px[i] - mx - uc, py[i] - my - vc) - radius
        ssr += e * e
    return width, line_rms, corner_rms, math.sqrt(ssr / n), radius


@njit(cache=True, nogil=True)
def _is_person(px, py, min_points, max_width, max_radius, min_line, corner_ratio):  # pragma: no cover - compiled
    """The ordered points ``(px, py)`` may be a person (:func:`person_like`)."""
    n = px.shape[0]
    if n < 3:
        return False  # two returns have no shape
    width, line_rms, corner_rms, circle_rms, radius = _segment_shape(px, py)
    # the deviation from the line that the circle explains (the arc's bulge), not the noise's share
    bulge2 = line_rms * line_rms - circle_rms * circle_rms
    if not (width <= max_width and radius <= max_radius and bulge2 >= min_line * min_line):
        return False  # too wide, too flat, or too weakly curved
    # an arc and a corner differ only with enough returns
    return n < min_points or circle_rms < corner_ratio * corner_rms


@njit(cache=True, nogil=True)
def _person_like(r, ca, sa, j0, n, min_points, max_width, max_radius, min_line, corner_ratio):  # pragma: no cover
    """The segment of beams ``j0 .. j0 + n - 1`` (modulo ``B``) may be a person (:func:`person_like`)."""
    if n < 3:
        return False
    B = r.shape[0]
    px = np.empty(n)
    py = np.empty(n)
    for t in range(n):
        j = (j0 + t) % B
        px[t] = r[j] * ca[j]
        py[t] = r[j] * sa[j]
    return _is_person(px, py, min_points, max_width, max_radius, min_line, corner_ratio)


def segment_shape(points: ArrayLike) -> tuple[float, float, float, float, float]:
    """Shape features of one scan segment: how well a line, a corner and a circle explain it.

    Parameters
    ----------
    points : array_like, shape (n, 2)
        The segment's returns in scan order, metres (any frame), ``n >= 3``.

    Returns
    -------
    width : float
        Distance between the first and the last point, metres.
    line_rms : float
        RMS orthogonal distance of the points to their total-least-squares line, metres.
    corner_rms : float
        The same for the best two lines (each of at least 2 consecutive points): a corner
        (``inf`` for 3 points).
    circle_rms : float
        RMS distance of the points to the fitted circle, metres (``inf`` for collinear points).
    radius : float
        That circle's radius, metres (``inf`` for collinear points).

    Notes
    -----
    These are the width, linearity, circularity and radius features of Arras, Mozos and Burgard,
    *Using boosted features for the detection of people in 2D range data* (ICRA 2007), with a
    two-line fit added for corners. The line is the total-least-squares fit (the smaller
    eigenvalue of the points' scatter matrix); the circle is Kasa's algebraic fit (Kasa, *A circle
    fitting procedure and its error analysis*, IEEE Trans. Instrum. Meas. 25(1), 1976), solved in
    coordinates centred on the points' mean, where its normal equations are 2 x 2.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
        raise ValueError(f"points has shape {p.shape}: give (n, 2) with n >= 3")
    width, line_rms, corner_rms, circle_rms, radius = _segment_shape(
        np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1])
    )
    return float(width), float(line_rms), float(corner_rms), float(circle_rms), float(radius)


def person_like(points: ArrayLike, range_sigma: float, config: GateConfig) -> bool:
    """Whether a scan segment may be a person rather than a piece of furniture or a wall.

    Parameters
    ----------
    points : array_like, shape (n, 2)
        The segment's returns in scan order, metres.
    range_sigma : float
        The range noise the filter assumes, metres.
    config : GateConfig
        ``person_min_points``, ``person_width_m``, ``person_radius_m``, ``person_line_sigmas`` and
        ``person_corner_ratio``.

    Returns
    -------
    bool
        True when the segment has at least 3 returns, is at most ``person_width_m`` wide, bulges
        from its best line by at least ``person_line_sigmas * range_sigma`` (``sqrt(line_rms^2 -
        circle_rms^2)``: the RMS deviation from the line that the circle explains, so that noise
        on a flat face does not count), the circle's radius is at most ``person_radius_m``, and, if
        it has at least ``person_min_points`` returns, a circle explains it about as well as a
        corner does (``circle_rms < person_corner_ratio * corner_rms``, :func:`segment_shape`).

    Notes
    -----
    Walls and furniture are planar faces: a segment of them lies on one line, or on two lines
    meeting at a corner. People (legs, bodies) are convex curved arcs of small radius (Arras, Mozos
    and Burgard, ICRA 2007). At a lidar's angular spacing two lines fit a person's arc within the
    range noise too, so the corner fit's residual alone does not tell them apart; the circle's does:
    on an arc the circle (3 parameters) fits about as well as two lines (4 and a split point), on a
    corner it is several times worse (a 0.8 x 0.5 m box: 5-8 times at 1 cm noise). The ratio, not
    a residual against the assumed noise, decides, so the answer does not hinge on how well the
    noise is known. With fewer than ``person_min_points`` returns the two fits are about equal on a
    person's arc too (circle/corner about 1.4 for 5 returns of a 0.25 m disc 5 m away), so the
    corner test is not made; a flat face or a wide one is still told from 3 returns on: a far or
    half-hidden person is then not refused, a face is (docs/dynamics.md, session 10).
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points has shape {p.shape}: give (n, 2)")
    return bool(
        _is_person(
            np.ascontiguousarray(p[:, 0]),
            np.ascontiguousarray(p[:, 1]),
            int(config.person_min_points),
            float(config.person_width_m),
            float(config.person_radius_m),
            float(config.person_line_sigmas * range_sigma),
            float(config.person_corner_ratio),
        )
    )


# ---------------------------------------------------------------------------------- tracked objects
@njit(cache=True, nogil=True)
def _compact_segments(r, ca, sa, full, jump_abs, jump_rel, max_extent, seg, seg_start, seg_len):  # pragma: no cover
    """Number the scan's compact segments (objects): ``seg[j]`` is beam ``j``'s segment, -1 if none.

    Segments are those of :func:`propagate_to_objects` (neighbouring returns on one surface); a
    segment of at least 2 returns whose end points are at most ``max_extent`` apart is an object.
    Segment ``s`` starts at beam ``seg_start[s]`` (in the walk's order, modulo ``B``) and has
    ``seg_len[s]`` beams. Returns the number of objects.
    """
    B = r.shape[0]
    for i in range(B):
        seg[i] = -1
    start = _walk_start(r, full, jump_abs, jump_rel)
    count = 0
    i = 0
    while i < B:
        j0 = (start + i) % B
        if not math.isfinite(r[j0]):
            i += 1
            continue
        n = _segment_length(r, full, jump_abs, jump_rel, start, i)
        if n >= 2 and _span(r, ca, sa, j0, (start + i + n - 1) % B) <= max_extent:
            for t in range(n):
                seg[(start + i + t) % B] = count
            seg_start[count] = j0
            seg_len[count] = n
            count += 1
        i += n
    return count


@njit(cache=True, nogil=True)
def _beam_cell(rj, caj, saj, x, c, s, ox, oy, ginv):  # pragma: no cover - compiled
    """Grid cell ``(ix, iy)`` of the return at range ``rj`` along the beam ``(caj, saj)`` from pose ``x``
    (``c``, ``s`` its heading's cosine and sine; grid origin ``(ox, oy)``, ``ginv`` cells per metre)."""
    lx = rj * caj
    ly = rj * saj
    return math.floor((x[0] + c * lx - s * ly - ox) * ginv), math.floor((x[1] + s * lx + c * ly - oy) * ginv)


@njit(cache=True, nogil=True)
def _forget_admitted(r, ca, sa, x, c, s, ox, oy, ginv, reach, j0, n, flag_at, L):  # pragma: no cover - compiled
    """Reset the cells admitted by persistent evidence within ``reach`` cells of the points of beams
    ``j0 .. j0 + n - 1`` (modulo ``B``): log odds at most 0, admission forgotten (:func:`_hold_tracked`)."""
    H, W = L.shape
    B = r.shape[0]
    for t in range(n):
        j = (j0 + t) % B
        ix, iy = _beam_cell(r[j], ca[j], sa[j], x, c, s, ox, oy, ginv)
        for yy in range(max(iy - reach, 0), min(iy + reach + 1, H)):
            for xx in range(max(ix - reach, 0), min(ix + reach + 1, W)):
                if flag_at[2, yy, xx] != -np.inf:
                    flag_at[2, yy, xx] = -np.inf
                    if L[yy, xx] > 0.0:
                        L[yy, xx] = 0.0


@njit(cache=True, nogil=True)
def _hold_tracked(
    r,
    ca,
    sa,
    x,
    ox,
    oy,
    ginv,
    motion,
    dist,
    established,
    map_near,
    min_fraction,
    full,
    jump_abs,
    jump_rel,
    max_extent,
    moved_at,
    flag_at,
    L,
    now,
    hold,
    gap,
    persist,
    reach,
    coast,
    coast_reach,
    person_points,
    person_width,
    person_radius,
    person_line,
    corner_ratio,
    seg,
    seg_start,
    seg_len,
    seg_stamp,
    labels,
):  # pragma: no cover - compiled
    """Keep an object that was seen moving labelled moving while it stands (:func:`hold_tracked`).

    ``motion[j]``: beam ``j`` failed the scan-to-scan test (and is not on an established map
    surface). ``moved_at`` is a grid (the occupancy grid's frame, ``ox, oy`` and ``ginv`` cells per
    metre) of the last scan at which a moving object covered each cell; ``reach`` cells is how
    far an object's points may lie from the cells it covered before (its extent seen from
    another side). ``flag_at[0]`` and ``flag_at[1]`` are, per cell, the first and the last scan of
    the current run of scans in which an untracked flagged point fell in it (runs broken by more
    than ``gap`` scans); a flagged point whose cell's neighbourhood has been flagged without a
    break for ``persist`` scans is a new static object and is kept (``persist`` 0: never),
    ``flag_at[2]`` records the scan of that admission in the point's cell. ``flag_at[3]`` and
    ``flag_at[4]`` describe the track whose stamp ``moved_at`` holds: its anchor, the cell of the
    object's centre when the track began, as ``iy * W + ix + 1`` (0: no track), negative once the
    object has been seen more than ``reach`` cells from it, and the scan the track began. Only a
    track seen displaced is held while it stands; an undisplaced one (an object that appeared and
    stands still) is continued for ``persist`` scans at most, and then left to the
    persistent-evidence rule. An object most of whose points are flagged, with no track within
    ``reach`` cells in the last ``gap`` scans, continues the most recent track stamped within
    ``coast`` scans and ``coast_reach`` cells of its centre (``coast`` 0: never) if its segment may
    be a person (:func:`person_like` with ``person_points`` returns, ``person_width``,
    ``person_radius`` metres, ``person_line`` metres of bulge from the best line and
    ``corner_ratio``): a person who went out of view. An object that starts to move (motion
    evidence, no track moved within ``reach`` in the last ``gap`` scans) within ``reach`` of
    admitted cells is the admitted object leaving: their occupancy evidence came from it, so their
    log odds in ``L`` (the occupancy grid) drop to at most 0 (unknown) and the
    admission is forgotten. Updates ``labels``, ``moved_at``, ``flag_at`` and ``L`` in place.
    """
    H, W = moved_at.shape
    admitted = L.shape[0] == H and L.shape[1] == W
    B = r.shape[0]
    n_seg = _compact_segments(r, ca, sa, full, jump_abs, jump_rel, max_extent, seg, seg_start, seg_len)
    seg_anchor = np.zeros(n_seg)
    seg_begin = np.zeros(n_seg)
    c = math.cos(x[2])
    s = math.sin(x[2])
    for k in range(n_seg):
        moving = 0
        best = -np.inf
        best_anchor = 0.0
        best_begin = 0.0
        sx = 0.0
        sy = 0.0
        for t in range(seg_len[k]):
            j = (seg_start[k] + t) % B
            if motion[j]:
                moving += 1
            ix, iy = _beam_cell(r[j], ca[j], sa[j], x, c, s, ox, oy, ginv)
            sx += ix
            sy += iy
            for yy in range(max(iy - reach, 0), min(iy + reach + 1, H)):
                for xx in range(max(ix - reach, 0), min(ix + reach + 1, W)):
                    if moved_at[yy, xx] > best:
                        best = moved_at[yy, xx]
                        best_anchor = flag_at[3, yy, xx]
                        best_begin = flag_at[4, yy, xx]
        cx = min(max(sx / seg_len[k], 0.0), W - 1.0)
        cy = min(max(sy / seg_len[k], 0.0), H - 1.0)
        n_flagged = 0
        for t in range(seg_len[k]):
            if labels[(seg_start[k] + t) % B] == MOVING:
                n_flagged += 1
        flagged = n_flagged > 0
        moves = moving >= 2 and moving >= min_fraction * seg_len[k]
        continuing = now - best <= gap and best_anchor != 0.0
        if (
            not continuing
            and coast > gap
            and n_flagged >= 2
            and n_flagged >= 0.5 * seg_len[k]
            and _person_like(
                r,
                ca,
                sa,
                seg_start[k],
                seg_len[k],
                person_points,
                person_width,
                person_radius,
                person_line,
                corner_ratio,
            )
        ):
            # no track moved here moments ago, and most of the object lies where the maps know free space
            # (flagged): a track that went out of view within `coast` scans and `coast_reach` cells of it
            # is the same object, back in view (it stopped, or walked on, while occluded); the most
            # recent one continues. A static object with a few flagged points at its edge is not one, and
            # only a person's shape coasts: furniture that appears near where a walker passed is kept.
            r2 = coast_reach * coast_reach
            coasted = -np.inf
            for yy in range(max(math.floor(cy) - coast_reach, 0), min(math.floor(cy) + coast_reach + 1, H)):
                for xx in range(max(math.floor(cx) - coast_reach, 0), min(math.floor(cx) + coast_reach + 1, W)):
                    stamp = moved_at[yy, xx]
                    if (
                        stamp > coasted
                        and now - stamp <= coast
                        and flag_at[3, yy, xx] != 0.0
                        and (xx - cx) ** 2 + (yy - cy) ** 2 <= r2
                    ):
                        coasted = stamp
                        best_anchor = flag_at[3, yy, xx]
                        best_begin = flag_at[4, yy, xx]
            continuing = coasted != -np.inf
        if continuing:
            a = abs(best_anchor) - 1.0
            ay = math.floor(a / W)
            displaced = best_anchor < 0.0 or math.hypot(cx - (a - ay * W), cy - ay) > reach
            anchor = -(a + 1.0) if displaced else a + 1.0
            begin = best_begin
        else:
            anchor = math.floor(cy + 0.5) * W + math.floor(cx + 0.5) + 1.0
            displaced = False
            begin = now
        # a track is an object seen displaced, or one given `persist` scans to show it moves
        tracked = displaced or persist <= 0.0 or now - begin < persist
        if moves or (flagged and continuing and tracked):
            # moving now (motion evidence, or a flagged object where a track moved moments ago):
            # the whole object is moving, and its cells are stamped with this scan
            seg_stamp[k] = now
            seg_anchor[k] = anchor
            seg_begin[k] = begin
            for t in range(seg_len[k]):
                labels[(seg_start[k] + t) % B] = MOVING
            if admitted and now - best > gap:
                _forget_admitted(r, ca, sa, x, c, s, ox, oy, ginv, reach, seg_start[k], seg_len[k], flag_at, L)
        elif now - best <= hold and (best_anchor < 0.0 or (persist <= 0.0 and best_anchor != 0.0)):
            seg_stamp[k] = best  # standing, moved within `hold` scans: the same object, still a mover
            seg_anchor[k] = best_anchor
            seg_begin[k] = best_begin
            for t in range(seg_len[k]):
                j = (seg_start[k] + t) % B
                if not (established[j] and dist[j] <= map_near):
                    labels[j] = MOVING
        else:
            seg_stamp[k] = -np.inf
    for k in range(n_seg):
        if seg_stamp[k] == -np.inf:
            continue
        for t in range(seg_len[k]):
            j = (seg_start[k] + t) % B
            ix, iy = _beam_cell(r[j], ca[j], sa[j], x, c, s, ox, oy, ginv)
            if 0 <= ix < W and 0 <= iy < H and moved_at[iy, ix] < seg_stamp[k]:
                moved_at[iy, ix] = seg_stamp[k]
                flag_at[3, iy, ix] = seg_anchor[k]
                flag_at[4, iy, ix] = seg_begin[k]
    if persist <= 0.0:
        return
    for j in range(B):
        if labels[j] != MOVING or motion[j] or not math.isfinite(r[j]):
            continue
        if seg[j] >= 0 and seg_stamp[seg[j]] != -np.inf:
            continue  # a tracked object, moving now or standing
        ix, iy = _beam_cell(r[j], ca[j], sa[j], x, c, s, ox, oy, ginv)
        if not (1 <= ix < W - 1 and 1 <= iy < H - 1):
            continue
        if now - flag_at[1, iy, ix] > gap:
            flag_at[0, iy, ix] = now
        flag_at[1, iy, ix] = now
        oldest = now
        for yy in range(iy - 1, iy + 2):
            for xx in range(ix - 1, ix + 2):
                if now - flag_at[1, yy, xx] <= gap and flag_at[0, yy, xx] < oldest:
                    oldest = flag_at[0, yy, xx]
        if now - oldest >= persist:
            labels[j] = STATIC  # the same place, flagged for `persist` scans: a new static object
            if admitted:
                flag_at[2, iy, ix] = now


def track_memory(shape: tuple[int, int]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The adaptive gate's empty track memory on a grid of ``shape``: ``moved_at`` and ``flag_at``
    of :func:`hold_tracked`."""
    moved_at = np.full(shape, -np.inf)
    flag_at = np.full((5, *shape), -np.inf)
    flag_at[3:] = 0.0
    return moved_at, flag_at


def hold_tracked(
    ranges: ArrayLike,
    angles: ArrayLike,
    pose: ArrayLike,
    labels: ArrayLike,
    motion: ArrayLike,
    map_distance: ArrayLike,
    map_established: ArrayLike,
    moved_at: NDArray[np.float64],
    flag_at: NDArray[np.float64],
    grid_origin: tuple[float, float],
    resolution: float,
    now: int,
    config: GateConfig,
    layout: tuple[float, float, bool] | None = None,
    *,
    log_odds: NDArray[np.float64],
    range_sigma: float,
) -> NDArray[np.int8]:
    """Labels with every standing object that was seen moving within ``hold_scans`` set moving.

    Parameters
    ----------
    ranges, angles : array_like, shape (B,)
        The scan, metres and radians.
    pose : array_like, shape (3,)
        The pose the points are placed with (the prediction, as for the map evidence).
    labels : array_like, shape (B,)
        The adaptive gate's labels (:func:`adaptive_labels`, :func:`propagate_to_objects`).
    motion : array_like of bool, shape (B,)
        Beams that failed the scan-to-scan test (:func:`euclidean_labels` gives :data:`MOVING`)
        and are not within ``map_near`` of an established map point: evidence of motion now.
    map_distance, map_established : array_like, shape (B,)
        As for :func:`adaptive_labels`; a point on an established map surface is never held.
    moved_at : ndarray, shape (H, W), float64
        Per cell of the occupancy grid, the last scan at which a moving object covered it
        (``-inf``: never); updated in place.
    flag_at : ndarray, shape (5, H, W), float64
        Per cell, the first and last scan of the current run of scans in which an untracked
        flagged point fell in it, the last scan a point in it was admitted by persistent evidence
        (``-inf``: never), and the anchor and first scan of the track stamped in ``moved_at``
        (Notes; 0: no track); updated in place. :func:`track_memory` makes both arrays.
    grid_origin, resolution
        The grid's frame: the world position of cell (0, 0)'s corner, metres per cell.
    now : int
        This scan's number.
    config : GateConfig
        ``hold_scans``, ``hold_reach_m`` and the segment parameters.
    layout : tuple, optional
        :func:`beam_layout` of ``angles``.
    log_odds : ndarray, shape (H, W), float64
        The occupancy grid's log odds: cells admitted by persistent evidence are reset to at most 0
        when the admitted object is seen to leave; updated in place.
    range_sigma : float
        The range noise the filter assumes, metres (the shape test of :func:`person_like`).

    Returns
    -------
    ndarray of int8

    Notes
    -----
    Track persistence, as in detection-and-tracking of moving objects (Wang, Thorpe and Thrun,
    ICRA 2003): a person who walked and then stands is still the same tracked object, which one
    scan's geometry cannot tell from furniture. The scan's compact segments are its objects (the
    segments of :func:`propagate_to_objects`). An object with motion evidence now stamps the
    cells its points fall in with this scan's number. An object without it whose points lie
    within ``hold_reach_m`` of cells stamped at most ``hold_scans`` scans ago is that object
    standing: its points are :data:`MOVING` (they clear the free space in front of them and
    enter neither map), and its cells carry the old stamp on, so the track follows the object as
    the robot sees it from other sides but expires ``hold_scans`` after it last moved. Long
    segments (walls) are never held, and a point on an established map surface stays static.

    Only an object seen *displaced* is held: its centre, since the track began, has been seen
    more than ``hold_reach_m`` from where it was first seen. An object that appears in known free
    space and stands still (furniture put down while the robot looked away, a person who stepped
    into view and stopped, or a one-scan false alarm on a revealed corner) has motion evidence in
    the scan it appears in and none after; its track is continued for
    ``accept_persistent_scans`` scans, and if it has not moved by then it is left to the
    persistent-evidence rule below instead of being kept out of the map for ``hold_scans``.

    A track survives an occlusion (track coasting, as a tracker keeps a track through missed
    detections; Wang, Thorpe and Thrun 2003): an object most of whose points are flagged (it
    stands where the maps know free space) where no track moved in the last ``hold_gap_scans``
    scans, but within ``hold_coast_m`` of where a track was last stamped at most
    ``hold_coast_scans`` scans ago, is that track's object, with its anchor, if its segment may be a
    person (:func:`person_like`): narrow, curved with a small radius, and with at
    least ``person_min_points`` returns not a corner. A person who walked behind a desk and
    stopped there, or turned a corner and stood, is held as the walker it was, not admitted as a new
    object that appeared standing; a box that appears near where a walker went by is a planar face
    or a corner, does not coast, and is kept by the persistent-evidence rule.

    An object first seen standing has no track; the persistent-evidence rule admits it to the
    map as a new static object. When it walks away, the gate sees an object start to move where
    no track was: the occupancy evidence of the admitted cells within ``hold_reach_m`` came from
    that object, so it is withdrawn (log odds at most 0) even where no beam crosses the place
    again. A track that starts moving elsewhere, or passes admitted cells while already tracked,
    withdraws nothing.
    """
    if flag_at.ndim != 3 or flag_at.shape[0] != 5 or flag_at.shape[1:] != moved_at.shape:
        raise ValueError(f"flag_at has shape {flag_at.shape}: give (5, *moved_at.shape), as track_memory makes")
    r = np.ascontiguousarray(ranges, dtype=np.float64)
    a = np.ascontiguousarray(angles, dtype=np.float64)
    out = np.array(labels, dtype=np.int8)
    B = r.shape[0]
    full = (beam_layout(a) if layout is None else layout)[2]
    ca, sa = cos_sin(a)
    _hold_tracked(
        r,
        ca,
        sa,
        np.ascontiguousarray(pose, dtype=np.float64),
        float(grid_origin[0]),
        float(grid_origin[1]),
        1.0 / float(resolution),
        np.ascontiguousarray(motion, dtype=np.bool_),
        np.ascontiguousarray(map_distance, dtype=np.float64),
        np.ascontiguousarray(map_established, dtype=np.bool_),
        float(config.map_near),
        float(config.object_fraction),
        bool(full),
        float(config.jump_abs),
        float(config.hold_jump_rel),
        float(config.object_extent),
        moved_at,
        flag_at,
        log_odds,
        float(now),
        float(config.hold_scans),
        float(config.hold_gap_scans),
        float(config.accept_persistent_scans),
        round(config.hold_reach_m / float(resolution)),
        float(config.hold_coast_scans),
        round(config.hold_coast_m / float(resolution)),
        int(config.person_min_points),
        float(config.person_width_m),
        float(config.person_radius_m),
        float(config.person_line_sigmas * range_sigma),
        float(config.person_corner_ratio),
        np.empty(B, dtype=np.int64),
        np.empty(B, dtype=np.int64),
        np.empty(B, dtype=np.int64),
        np.empty(B),
        out,
    )
    return out


drop_stale_kernels(__name__)  # cached kernels compile in other modules' kernels: mapping.core.jit_cache
