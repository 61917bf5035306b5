"""Loop closure: a scan matched against a finished submap, coarse to fine, then refined.

The search is the correlative branch and bound of :func:`mapping.estimation.correlative.correlative_match`
(Olson 2009; Hess et al. 2016, Sec. V) over a window around the scan's pose in the submap's frame
as the pose graph currently places it, with a window that grows with the distance travelled
since the last accepted closure (the drift of the front end is proportional to it). The best
pose is then refined to convergence on the submap's smooth field
(:func:`mapping.estimation.submaps.refine_search_result`: from it and its two angular
neighbours, the best). The closure's quality is a smooth function of
the refined score and of how well the match is constrained in every direction: 0 below the
acceptance checks' lower edges, 1 above their upper edges, a smoothstep between, so that a
closure on the edge of a check enters the graph with a weight near zero instead of flipping in
or out on the last bit of a range.

No input/output happens here.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from mapping.core.se2 import relative
from mapping.estimation.correlative import CorrelativeConfig, pyramid_depth, pyramid_match
from mapping.estimation.pose_graph import LoopEdge
from mapping.estimation.submaps import Submap, refine_search_result

__all__ = ["angular_window", "match_against_submap", "ramp", "search_window"]


def ramp(x: float, lo: float, hi: float) -> float:
    """The smoothstep from 0 at ``x <= lo`` to 1 at ``x >= hi``: ``3t^2 - 2t^3``, ``t = (x - lo) / (hi - lo)``.

    Continuous with its first derivative (Ebert et al., "Texturing and modeling", 2003, Sec. 2.1):
    a weight built from it moves by a fraction of a change of ``x`` and never jumps.
    """
    t = min(max((x - lo) / (hi - lo), 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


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
    score_margin: float = 0.05,
    information_ratio: float = 2.0,
) -> LoopEdge | None:
    """Match a scan against a finished submap; the loop edge with its quality, or None when that is 0.

    ``frame`` is the submap's correction: the pose graph's pose of the anchor scan composed with
    the inverse of its front-end pose, so ``frame^-1 * guess_global`` is the guess in the frame
    the submap was built in. The edge joins the anchor scan to the matched scan. Its quality is
    the product of two ramps (:func:`ramp`): of the refined mean field value, from
    ``min_score - score_margin`` to ``min_score + score_margin``, and of the logarithm of the
    smallest eigenvalue of the match's information (per point, translation block), from
    ``min_information / information_ratio`` to ``min_information * information_ratio`` (a
    corridor gives a near-zero eigenvalue along its axis: the match would slide).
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
    if score < 0.5 * (min_score - score_margin) or points_xy.shape[0] < 3:
        return None  # far below the score ramp: the refinement would not lift it onto it
    pose, score, H = refine_search_result(
        field, coarse, math.radians(search.angular_step_deg), points_xy, weights=weights
    )
    q_score = ramp(float(score), min_score - score_margin, min_score + score_margin)
    if q_score <= 0.0:
        return None
    info_min = float(np.linalg.eigvalsh(H[:2, :2])[0])
    spread = math.log(information_ratio)
    q_info = ramp(math.log(max(info_min, 1e-300) / min_information), -spread, spread)
    if q_info <= 0.0:
        return None
    rel = relative(submap.anchor_pose, pose)
    cov = np.diag([sigma_xy_m**2, sigma_xy_m**2, sigma_theta_rad**2])
    return LoopEdge(submap.anchor, -1, rel, cov, float(score), submap.index, quality=q_score * q_info, weight=0.0)


def angular_window(travelled_m: float, base_deg: float, per_m_deg: float, max_deg: float) -> float:
    """The half width of the loop search's rotation window, degrees (as :func:`search_window`)."""
    return float(min(max_deg, base_deg + per_m_deg * max(travelled_m, 0.0)))
