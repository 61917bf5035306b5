"""Loop closure: a scan matched against a finished submap, coarse to fine, then refined.

The search is the correlative branch and bound of :func:`mapping.estimation.correlative.correlative_match`
(Olson 2009; Hess et al. 2016, Sec. V) over a window around the scan's pose in the submap's frame
as the pose graph currently places it, with a window that grows with the distance travelled
since the last accepted closure (the drift of the front end is proportional to it). The best
pose is then refined to convergence on the submap's smooth field
(:func:`mapping.estimation.submaps.refine_pose`), and a closure is accepted only when the
refined score is high and the match is well constrained in every direction. The edge's
covariance is the match's own (:func:`match_covariance`): long along a corridor, larger for a
poorer fit.

No input/output happens here.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from mapping.core.se2 import relative
from mapping.estimation.correlative import CorrelativeConfig, pyramid_depth, pyramid_match
from mapping.estimation.pose_graph import LoopEdge
from mapping.estimation.submaps import SmoothField, Submap, field_values, refine_pose

__all__ = ["angular_window", "match_against_submap", "match_covariance", "search_window"]


def search_window(travelled_m: float, base_m: float, per_m: float, max_m: float) -> float:
    """The half width of a loop search window after ``travelled_m`` metres without a closure: ``min(max, base + per_m d)``."""
    return float(min(max_m, base_m + per_m * max(travelled_m, 0.0)))


def match_against_submap(
    submap: Submap,
    frame: NDArray[np.float64],
    guess_global: NDArray[np.float64],
    points_xy: NDArray[np.float64],
    linear_window_m: float,
    angular_window_deg: float,
    search: CorrelativeConfig,
    min_score: float,
    min_information: float,
    sigma_xy_m: float,
    sigma_theta_rad: float,
    weights: NDArray[np.float64] | None = None,
    *,
    effective_points: float,
) -> LoopEdge | None:
    """Match a scan against a finished submap; the loop edge, or None when the match is not convincing.

    ``frame`` is the submap's correction: the pose graph's pose of the anchor scan composed with
    the inverse of its front-end pose, so ``frame^-1 * guess_global`` is the guess in the frame
    the submap was built in. The edge joins the anchor scan to the matched scan. It is accepted
    when the refined mean field value reaches ``min_score`` and the smallest eigenvalue of the
    match's information (per point, translation block) reaches ``min_information`` (a corridor
    gives a near-zero eigenvalue along its axis: the match would slide). Its covariance is
    :func:`match_covariance` with ``effective_points`` plus the diagonal of ``sigma_xy_m`` and
    ``sigma_theta_rad``.
    """
    guess = relative(frame, guess_global)  # frame^-1 * guess
    cfg = CorrelativeConfig(
        enabled=True,
        linear_window_m=float(linear_window_m),
        angular_window_deg=float(angular_window_deg),
        angular_step_deg=search.angular_step_deg,
        resolution_m=submap.resolution,
        sigma_m=search.sigma_m,
        coarse_factor=search.coarse_factor,
        prior_sigma_m=1e3,
        prior_sigma_deg=180.0,
        max_points=search.max_points,
        max_range_m=search.max_range_m,
        min_score=0.0,
    )
    field = submap.field()
    pyramid = submap.pyramid(pyramid_depth(search.linear_window_m, field.resolution))  # one depth: cached
    coarse, score = pyramid_match(pyramid, guess, points_xy, cfg, weights)
    if score < 0.5 * min_score:
        return None
    pose, score, H = refine_pose(field, coarse, points_xy, weights=weights)
    n = points_xy.shape[0]
    if score < min_score or n < 3:
        return None
    info_xy = np.linalg.eigvalsh(H[:2, :2])
    if info_xy[0] < min_information:
        return None
    rel = relative(submap.anchor_pose, pose)
    floor = np.diag([sigma_xy_m**2, sigma_xy_m**2, sigma_theta_rad**2])
    cov = match_covariance(field, pose, points_xy, weights, H, effective_points, floor)
    return LoopEdge(submap.anchor, -1, rel, cov, float(score), submap.index)


def match_covariance(
    field: SmoothField,
    pose: NDArray[np.float64],
    points_xy: NDArray[np.float64],
    weights: NDArray[np.float64] | None,
    H: NDArray[np.float64],
    effective_points: float,
    floor: NDArray[np.float64],
) -> NDArray[np.float64]:
    """The covariance of a converged scan match, in the frame of the matched pose.

    The match minimises the weighted mean squared misfit ``sum_i w_i r_i^2 / sum w`` of the points
    on the field; near its optimum the Gauss-Newton (Laplace) approximation gives
    ``Sigma = mse / n_eff * H^-1`` (Bengtsson and Baerveldt, "Robot localization based on
    scan-matching: estimating the covariance matrix for the IDC algorithm", RAS 2003, the Hessian
    method), with ``H`` the per-point information ``J^T J`` of :func:`refine_pose`, ``mse`` the
    weighted mean squared misfit at the optimum and ``n_eff`` the number of independent points
    the scan counts as (neighbouring returns on one wall do not err independently). Along a
    corridor ``H`` is nearly singular and the covariance long, so a closure there does not pin the
    along-hall direction; a poorer fit (larger ``mse``) weighs less everywhere.

    Parameters
    ----------
    field : the submap's field the match was refined on
    pose : (3,) the refined pose, world frame
    points_xy : (N, 2) the scan's points in its own frame, and ``weights`` (N,) theirs (None: equal)
    H : (3, 3) the per-point information at ``pose`` (world axes, as :func:`refine_pose` returns it)
    effective_points : ``n_eff``
    floor : (3, 3) covariance added (a perfect fit is not exact: the submap itself has errors)

    Returns
    -------
    (3, 3) covariance of ``(x, y, theta)`` with the translation in the matched pose's own axes,
    the tangent space of GTSAM's ``BetweenFactorPose2`` error at the scan's node.
    """
    c, s = np.cos(pose[2]), np.sin(pose[2])
    xy = np.column_stack(
        [pose[0] + c * points_xy[:, 0] - s * points_xy[:, 1], pose[1] + s * points_xy[:, 0] + c * points_xy[:, 1]]
    )
    w = np.ones(points_xy.shape[0]) if weights is None else np.asarray(weights, float)
    r = 1.0 - field_values(field, xy)[:, 0]
    mse = float(np.sum(w * r * r) / np.sum(w))
    R = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # world axes -> the matched pose's frame
    Hl = R @ H @ R.T
    cov = mse / effective_points * np.linalg.inv(Hl + 1e-9 * np.eye(3))
    return 0.5 * (cov + cov.T) + floor


def angular_window(travelled_m: float, base_deg: float, per_m_deg: float, max_deg: float) -> float:
    """The half width of the loop search's rotation window, degrees (as :func:`search_window`)."""
    return float(min(max_deg, base_deg + per_m_deg * max(travelled_m, 0.0)))
