"""Lidar SLAM on submaps with loop closure and a pose graph (Hess, Kohler, Rapp and Andor, ICRA 2016).

Front end (local SLAM), per scan:

1. The prediction: the previous pose composed with the motion input (odometry), or with the
   previous step's translation (constant velocity, clipped to the robot's limits) and the same
   heading when there is none (``predict_turn``).
2. The correlative branch-and-bound search of a window around it on the active submap's field
   (:func:`mapping.estimation.correlative.pyramid_match`, exact on a pyramid of block maxima),
   under a prior wider along the predicted heading than across it (optionally, ``observed_free_weight``
   > 0, off by default, its score times the share of the scan's returns that do not lie where the
   submap's own beams saw free space: the submap then casts each inserted scan's beams into
   :class:`mapping.estimation.correlative.FreeSpace`), then the refinement of the
   best pose to convergence with a weak pull to the prediction
   (:func:`mapping.estimation.submaps.refine_pose`) on the submap's surface field, whose ridge
   lies on the surfaces (:func:`mapping.estimation.submaps.surface_field`; the search field's
   saturation biases a converged match by millimetres, which add up scan after scan). The prior's
   widths follow the predicted step (across it, and behind the prediction), and a match scoring
   below the recent scans' median is searched again over the whole turn (:meth:`LidarSlam._wide_search`).
   The window follows the recent steps (:meth:`LidarSlam._windows`): it grows with them, and while they
   are small a narrow window is searched first.
3. Optionally (``gate="euclidean"``) the moving-object gate (the paper's Euclidean test against
   the previous scan, :func:`mapping.estimation.gate.euclidean_labels`): then its moving returns
   stay out of the submaps. Off by default: with a metre between scans, parallax makes the
   previous scan a poor prediction of the next, and the gate would keep most new surfaces out.
4. Insertion into the two active submaps. A submap holds ``scans_per_submap`` scans; a new one
   starts every half of that, so a scan is always matched against a submap that covers it. A scan
   that moved less than ``insert_min_step_m`` and turned less than ``insert_min_turn_deg`` since the
   last inserted one is not inserted (a motion filter, as Cartographer's): a standing robot does
   not fill its submaps with copies of one view.

Back end: every scan is a node of the pose graph (:class:`mapping.estimation.pose_graph.PoseGraph`);
consecutive nodes are joined by the front end's motion (a scan the motion filter passed by, and the
scan after it, from the last inserted scan). With ``submap_nodes`` (off by default: tried
and not kept, docs/real_logs.md, "Scan-to-submap constraints") each submap is a node too, joined to
each scan inserted in it by the scan's pose in the submap's frame (Hess et al. 2016, Sec. V), and a
closure joins the matched scan to the node of the submap it matched. Scans are matched against the finished
submaps near them (:mod:`mapping.estimation.loop_closure`) with a window growing with the
distance since the last closure; a closure joins the graph, under a Cauchy kernel, only once a
second closure agrees with it, and the
graph is re-solved. The front end never sees the optimised poses: it runs in its own frame, and
the back end's correction of that frame is only used to place the loop searches.

Memory: a finished submap keeps only its points (the map); its search field and pyramid are built
again, the same to every bit, when a loop search needs them, and the ``2 * loop_max_candidates``
most recently searched keep theirs. Every field is built into arrays of one shared, bounded
:class:`mapping.estimation.submaps.BufferPool`, so a run holds the active submaps' fields, those
few and the points, whatever its length.

Only the order of the scans is used, never their times: logs whose time stamps are all equal
(orebro, belgioioso) map as any other.

Every knob is in :class:`LidarSlamConfig`. No input/output happens here.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from mapping.core.errors import ConfigError
from mapping.core.se2 import compose, relative
from mapping.estimation.correlative import CorrelativeConfig, FieldPyramid, pyramid_depth, pyramid_match
from mapping.estimation.gate import (
    NO_RETURN,
    STATIC,
    UNCONFIRMED,
    beam_layout,
    default_epsilon,
    euclidean_labels,
    predict_scan,
)
from mapping.estimation.loop_closure import angular_window, match_against_submap, match_covariance, search_window
from mapping.estimation.pose_graph import LoopEdge, PoseGraph
from mapping.estimation.submaps import BufferPool, Submap, refine_pose, surface_points

__all__ = ["LidarSlam", "LidarSlamConfig", "SlamResult"]


@dataclass
class LidarSlamConfig:
    """Every setting of lidar SLAM, one default for every log (units in the comments).

    The search window covers the motion between scans of a walking-speed robot that logs a scan
    every metre or so (Radish logs: 0.45-1.05 m median step). The prediction keeps the heading,
    because turns come in bursts and a constant-velocity turn overshoots after one (up to 95 deg
    off on fhw), and the largest turn between scans on the shared logs is 81 deg: +-90 deg. It
    repeats the last step's translation, which misses by at most 1.5 m, and by 2.9 m where a
    log's correcting run dropped scans (orebro): +-3 m. The prior along the heading (6 m) is nearly
    flat over that window, so such a step is not pulled back towards the prediction (with 3 m,
    orebro's 2.9 m step lost to a 1.5 m alias); the one across it (1 m) keeps a scan from sliding
    sideways along a corridor. The arc prior (0.3 m + 0.5 m per m) weighs the offset across the
    chord of the candidate's own turn: a wheeled robot moves along an arc, and a turn on the spot
    moves it little (fhw's scan 203 had slid 0.58 m in a 38 deg turn). See docs/real_logs.md,
    "Lidar SLAM" and "Accuracy (session 7)".

    Larger motion between scans (a robot that logs less often than the shared logs' robots; checked
    with ``bench-logs --variant every-2nd-scan``, docs/real_logs.md, "Front end for larger motion
    (session 12, wide)"), three parts whose width follows the motion, not the seven files:

    - Across the heading the prior's std is at least the predicted step (1 m per m): a step of
      length L that turns ends up to about L to the side of its start's heading, and the 1 m floor
      penalised long turning steps the arc prior already explains (acapulco at half rate, a 47 deg
      turn over 1.9 m: 1.6 m across).
    - Behind the prediction (a step shorter than the last one) the prior along the heading has the
      std 1.5 m + 1 m per m of predicted step, against 6 m ahead: a robot that moved L in the last
      interval can stop within the next (an offset of -L: a prior of 0.92 at L = 1 m, 0.85 at L = 2 m),
      and the looser 6 m stays ahead, where a dropped scan makes the step longer than predicted
      (orebro's 2.9 m). A scan whose true pose lies beyond the submap's surfaces scores lower there
      than placed short of them, and with 6 m behind too, steps of 1.6-2.3 m were taken as 0-1 m.
    - A match that scores below the median of the last 10 scans' is searched again over the whole
      turn (+-180 deg): a turn on the spot may exceed the +-90 deg window (111-119 deg at half the
      shared logs' rate). The wider match replaces the first only when it scores 1.2 times as much
      and at least the recent median: an ordinary match, where a robot that turned on the spot sees
      the same room, while the 90 and 180 deg aliases of a room or corridor score below it (seattle,
      belgioioso at half rate). On the shared logs as read it never replaces a match.

    A window that follows the motion (docs/real_logs.md, "Front-end window that follows the motion
    (session 13, window)"), from the front end's own last ``motion_recent_scans`` steps:

    - The prediction's clip is at least the median of the recent steps before the last one: a robot
      logged every 2.2 m (acapulco at half rate) moves 2.2 m again, while one long step (a dropped scan,
      a wrong match) is not carried on. The translation window is at least 1.5 times the largest recent
      step: the next step lies between a stop and a step a little longer than the longest recent one.
    - While the recent steps and turns are both small (scans close in time: a log at the sensor's rate),
      the first search covers 3 times the largest recent step plus 0.25 m and 3 times the largest recent
      turn plus 10 deg (the full window's own ratio at 1 m steps). Its match stands when it scores at least
      half the recent median and lies inside the window; otherwise the scan is searched as without it.
    - The recent steps are those in which the robot moved: a standing robot moves on at the speed it had.
    """

    # scan points
    max_range_m: float = 30.0  # m; farther returns are left out of matching (their angular error grows)
    min_range_m: float = 0.1  # m; nearer returns (the robot itself) are left out
    # front end: correlative search around the prediction
    linear_window_m: float = 3.0  # m; +- on each axis around the prediction
    angular_window_deg: float = 90.0  # deg; +- around the prediction
    angular_step_deg: float = 0.5  # deg between the rotations searched
    resolution_m: float = 0.05  # m; cell of the submaps' fields
    sigma_m: float = 0.04  # m; std of each point's Gaussian in the smooth field
    coarse_factor: int = 8  # cells per side of the branch-and-bound blocks
    prior_sigma_m: float = 6.0  # m; the search's Gaussian prior on the distance from the prediction, along its heading
    prior_sigma_across_m: float = 1.0  # m; and across it (sideways only by turning while driving: <= 1.2 m on the logs)
    prior_sigma_across_per_m: float = 1.0  # m per m of predicted step: the across std is at least this times the step
    prior_sigma_behind_m: float = 1.5  # m; the along std behind the prediction (a shorter step); 0: prior_sigma_m
    prior_sigma_behind_per_m: float = 1.0  # m per m of predicted step, added to it (a robot stops within a step)
    prior_sigma_deg: float = 180.0  # deg; and on the turn from it (180: next to none; the free-space test decides)
    arc_sigma_m: float = 0.3  # m; std of the prior across the chord of the turn at no step (a turn on the spot); 0: off
    arc_sigma_per_m: float = 0.5  # m per m of step along the chord, added to it (3 m steps with dropped scans: 1.8 m)
    range_weight_power: float = 1.0  # points weigh range^this (1: each beam counts the surface it spans)
    free_space_weight: float = 0.5  # weight of the beam samples that must not lie on a wall (0: off)
    free_space_fractions: tuple[float, ...] = (0.25, 0.5, 0.75)  # where along each beam they are sampled
    free_space_clearance_m: float = 0.3  # m; samples nearer their return than this are left out (and the submap's free stretches end this short of their returns)
    # the search's score times 1 - this * the (range-weighted) share of the returns that lie where the submap's beams
    # saw free space (0: off, 1: a scan wholly in such space scores 0). Off: with the front end for larger motion, 1.0
    # holds orebro with 2 cm noise (0.72 -> 0.17 m) but costs orebro as read, acapulco noisy and belgioioso with
    # stops 1-2 cm (docs/real_logs.md, "Match score under range noise"), so it is an option, not the default
    observed_free_weight: float = 0.0
    max_points: int = 250  # the scan is subsampled in beam order to at most this many points for the search (the
    # refinement takes every point: 200-400 give the same figures on five shared logs, 250 the best on CSAIL and belgioioso)
    # front end: the second, wider search of a poor match
    wide_trigger_ratio: float = 1.0  # a refined score below this times the recent median searches again (0: off)
    wide_trigger_scans: int = 10  # scans; the recent median is over this many scans before (their refined scores)
    wide_angular_window_deg: float = 180.0  # deg; +- around the prediction, the second search (a turn on the spot)
    wide_prior_sigma_deg: float = 180.0  # deg; its prior on the turn from the prediction (as the first search's)
    wide_accept_ratio: float = 1.2  # its refined match is kept when it scores this many times the first one's
    wide_accept_median: float = 1.0  # and at least this times the recent median (an ordinary match, not an alias)
    # front end: a window that follows the motion (docs/real_logs.md, "Front-end window that follows the motion
    # (session 13, window)"); the recent steps are the front end's own last motion_recent_scans steps
    motion_recent_scans: int = 10  # the recent steps (lengths and turns) are the last this many in which it moved:
    standing_step_m: float = 0.02  # m; a step shorter than this that turned less than standing_turn_deg is a
    standing_turn_deg: float = 0.2  # deg; standing robot's (its match's noise: mm, a tenth of a degree), left out
    window_per_step: float = 1.5  # the translation window is at least this times the largest recent step (0: off)
    linear_window_max_m: float = 10.0  # m; and at most this (the field's margin: a longer step is a lost robot)
    clip_follows_steps: bool = True  # the prediction's clip is at least a recent step (of those before the last one):
    clip_quantile: float = 0.5  # this quantile of them (0.5: the median, the robot's usual step; 1: the largest)
    narrow_per_step: float = 3.0  # a first search +- this times the largest recent step plus the margin (0: off)
    narrow_margin_m: float = 0.25  # m; added to it: a start from standing still within one scan interval
    narrow_per_turn: float = 3.0  # and over +- this times the largest recent turn plus the turn margin
    narrow_turn_margin_deg: float = 10.0  # deg; a turn that starts within one scan interval
    # a narrow match scoring below this times the recent median (as wide_trigger_ratio) is searched again: with
    # "full", over the full window (that match kept, and searched over the whole turn if poor, as without the
    # narrow window); with "wide", over the whole turn and the full window, kept under wide_accept_*
    narrow_trigger_ratio: float = 0.5
    narrow_fallback: str = "full"
    # front end: refinement
    translation_weight: float = 0.02  # 1/m; pull of the refinement towards the prediction (per unit misfit)
    rotation_weight: float = 0.02  # 1/rad; and of the heading
    max_step_m: float = 2.0  # m; the constant-velocity prediction is clipped to this step
    max_turn_deg: float = 60.0  # deg; and to this turn
    predict_turn: bool = False  # False: the prediction keeps the heading (turns come in bursts, not sustained)
    # submaps
    surface_spacing_m: float = 0.025  # m; spacing of the points added along a surface between beam neighbours
    surface_jump_m: float = 0.10  # m; neighbours whose ranges differ by less than this
    surface_jump_rel: float = 0.10  # plus this fraction of the range are one surface
    scans_per_submap: int = 30  # scans in a finished submap (two active submaps, offset by half)
    insert_min_step_m: float = 0.1  # m; a scan enters the submaps (and searches for loops) only after this
    insert_min_turn_deg: float = 0.5  # much motion or this much turn since the last scan that did (0, 0: every scan)
    refine_half_scans: float = 5.0  # scans; the refinement field is one half on a surface seen by this many
    # gate
    gate: str = "none"  # "euclidean" (the paper's test against the previous scan) or "none"
    insert_unconfirmed: bool = (
        True  # unconfirmed returns (nothing of the previous scan on their beam) enter the submaps
    )
    gate_sigma_x_m: float = 0.03  # m; position std of a matched scan, for the gate's epsilon
    range_sigma_m: float = 0.02  # m; range noise, for the gate's epsilon
    # odometry edges
    odom_sigma_xy_m: float = 0.02  # m; position std of a front-end step
    odom_sigma_xy_per_m: float = 0.02  # m per m of step length, added to it
    odom_sigma_theta_deg: float = 0.25  # deg; heading std of a front-end step (<= 0.17-0.49 deg off the references)
    # scan-to-submap edges (Hess et al. 2016, Sec. V): a node per submap and an edge from it to each scan inserted in it
    submap_nodes: bool = False  # True: that graph, loop edges join the matched submap's node; False: scan nodes only
    # (the stds: a scan's front-end pose is off its submap's rigid fit to the references by 2-5 cm and 0.3-0.7 deg)
    submap_sigma_xy_m: float = 0.03  # m; position std of a scan's pose in the frame of a submap it is inserted in
    submap_sigma_xy_per_m: float = 0.0  # m per m of the scan's distance from the submap's anchor, added to it
    submap_sigma_theta_deg: float = 0.4  # deg; heading std of a scan's pose in the submap's frame
    submap_scan_edges: bool = False  # with submap nodes, also the front-end edges between consecutive scans
    # which submaps a scan's edges join: "inserted" (each one it entered, two at once: Cartographer's), or "matched"
    # (only the one it was matched on; consecutive submaps then joined by the front end's motion between their
    # anchors, with the steps' covariance propagated along it: the submaps' drift as a chain, each scan's slide apart)
    submap_edges: str = "inserted"
    submap_effective_points: float = 0.0  # > 0: a scan's edges carry its match's covariance (mse / this * H^-1,
    # loop_closure.match_covariance), the fixed stds above added to it; 0: the fixed stds alone
    loop_to_submap: bool = True  # with submap nodes, a closure joins the submap's node (False: its nearest scan's)
    # loop closure
    loop_closure: bool = True
    # loop closure: the counts of scans below are of scans the motion filter let into the submaps, so a robot that
    # stands adds none to them (its scans search no loop and move no search of the scans that follow)
    loop_every: int = 2  # inserted scans between loop searches
    loop_min_separation: int = 60  # inserted scans; a submap is searched only when its last scan is this many back
    loop_max_distance_m: float = 15.0  # m; submaps whose centre lies farther from the scan are not searched
    loop_max_candidates: int = 3  # nearest finished submaps searched per scan
    loop_window_m: float = 1.0  # m; the search's half window right after a closure
    loop_window_per_m: float = 0.05  # m per m travelled since the last closure
    loop_window_max_m: float = 5.0  # m
    loop_angle_deg: float = 10.0  # deg; the rotation half window right after a closure
    loop_angle_per_m_deg: float = 0.2  # deg per m travelled
    loop_angle_max_deg: float = 30.0  # deg
    loop_min_score: float = 0.6  # mean field value of the refined match
    loop_min_information: float = 0.5  # smallest eigenvalue of the translation information per point (1/m^2)
    loop_sigma_xy_m: float = 0.05  # m; position std added to every loop edge's (a perfect fit is not exact)
    loop_sigma_theta_deg: float = 1.0  # deg; and heading std
    loop_effective_points: float = 3.0  # independent points a match counts as: its covariance is mse / this * H^-1
    loop_confirm_scans: int = (
        40  # inserted scans; a closure enters the graph only once another one within this many agrees with it
    )
    loop_agree_m: float = 0.15  # m; two closures agree when they place each other's scans within this
    loop_agree_deg: float = 2.0  # deg; and this of heading (through the front end's short motion between them)
    loop_confirm_other_scan: bool = (
        True  # only a closure of another scan confirms one (not the same scan on an overlapping submap)
    )
    cauchy_scale: float = 3.0  # the loop kernel's scale, sigmas
    odometry_kernel_scale: float = 0.0  # > 0: front-end edges under a Huber kernel of this scale (sigmas)
    optimize_every: int = 20  # accepted closures between two solves of the graph (and once at the end)

    def __post_init__(self) -> None:
        positive = (
            "max_range_m",
            "linear_window_m",
            "angular_step_deg",
            "resolution_m",
            "sigma_m",
            "prior_sigma_m",
            "prior_sigma_across_m",
            "prior_sigma_deg",
            "max_step_m",
            "max_turn_deg",
            "gate_sigma_x_m",
            "range_sigma_m",
            "odom_sigma_xy_m",
            "odom_sigma_theta_deg",
            "loop_window_m",
            "loop_window_max_m",
            "loop_angle_deg",
            "loop_angle_max_deg",
            "loop_sigma_xy_m",
            "loop_sigma_theta_deg",
            "cauchy_scale",
            "loop_max_distance_m",
            "surface_spacing_m",
            "loop_agree_m",
            "loop_agree_deg",
            "refine_half_scans",
            "loop_effective_points",
            "submap_sigma_xy_m",
            "submap_sigma_theta_deg",
        )
        for name in positive:
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"slam.{name}={value!r}: must be a positive finite number")
        if not all(0.0 < f < 1.0 for f in self.free_space_fractions):
            raise ConfigError(f"slam.free_space_fractions={self.free_space_fractions!r}: give fractions in (0, 1)")
        for name in (
            "odometry_kernel_scale",
            "free_space_weight",
            "free_space_clearance_m",
            "range_weight_power",
            "surface_jump_m",
            "surface_jump_rel",
            "min_range_m",
            "translation_weight",
            "rotation_weight",
            "odom_sigma_xy_per_m",
            "arc_sigma_m",
            "arc_sigma_per_m",
            "submap_sigma_xy_per_m",
            "prior_sigma_across_per_m",
            "prior_sigma_behind_m",
            "prior_sigma_behind_per_m",
            "wide_trigger_ratio",
            "wide_accept_ratio",
            "wide_accept_median",
            "submap_effective_points",
            "window_per_step",
            "narrow_per_step",
            "narrow_margin_m",
            "narrow_per_turn",
            "narrow_turn_margin_deg",
            "narrow_trigger_ratio",
            "standing_step_m",
            "standing_turn_deg",
            "insert_min_step_m",
            "insert_min_turn_deg",
        ):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"slam.{name}={value!r}: must be a finite number >= 0")
        if self.submap_edges not in ("inserted", "matched"):
            raise ConfigError(f"slam.submap_edges={self.submap_edges!r}: choose inserted or matched")
        if self.narrow_fallback not in ("wide", "full"):
            raise ConfigError(f"slam.narrow_fallback={self.narrow_fallback!r}: choose wide or full")
        if self.gate not in ("euclidean", "none"):
            raise ConfigError(f"slam.gate={self.gate!r}: choose euclidean or none")
        if int(self.scans_per_submap) < 2:
            raise ConfigError(f"slam.scans_per_submap={self.scans_per_submap}: use at least 2 scans")
        if not 0.0 < float(self.wide_angular_window_deg) <= 180.0:
            raise ConfigError(f"slam.wide_angular_window_deg={self.wide_angular_window_deg!r}: give (0, 180] deg")
        if not (math.isfinite(float(self.wide_prior_sigma_deg)) and self.wide_prior_sigma_deg > 0.0):
            raise ConfigError(
                f"slam.wide_prior_sigma_deg={self.wide_prior_sigma_deg!r}: must be a positive finite number"
            )
        for name in (
            "loop_every",
            "loop_max_candidates",
            "optimize_every",
            "max_points",
            "loop_confirm_scans",
            "wide_trigger_scans",
            "motion_recent_scans",
        ):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"slam.{name}={getattr(self, name)}: use at least 1")
        if not 0.0 <= self.clip_quantile <= 1.0:
            raise ConfigError(f"slam.clip_quantile={self.clip_quantile!r}: give a quantile in [0, 1]")
        if not self.linear_window_m <= self.linear_window_max_m <= 20.0:
            raise ConfigError(f"slam.linear_window_max_m={self.linear_window_max_m!r}: give linear_window_m..20 m")
        if not 0.0 <= self.observed_free_weight <= 1.0:
            raise ConfigError(f"slam.observed_free_weight={self.observed_free_weight!r}: use a weight in [0, 1]")
        if not 0.0 <= self.loop_min_score < 1.0:
            raise ConfigError(f"slam.loop_min_score={self.loop_min_score}: use a mean field value in [0, 1)")

    def wide_search(self) -> CorrelativeConfig:
        """The second search of a poor match: the front end's, over the wide window and with its heading prior."""
        return dataclasses.replace(
            self.search(),
            angular_window_deg=self.wide_angular_window_deg,
            prior_sigma_deg=self.wide_prior_sigma_deg,
        )

    def search(self) -> CorrelativeConfig:
        """The front end's correlative search."""
        return CorrelativeConfig(
            enabled=True,
            linear_window_m=self.linear_window_m,
            angular_window_deg=self.angular_window_deg,
            angular_step_deg=self.angular_step_deg,
            resolution_m=self.resolution_m,
            sigma_m=self.sigma_m,
            coarse_factor=self.coarse_factor,
            prior_sigma_m=self.prior_sigma_m,
            prior_sigma_deg=self.prior_sigma_deg,
            max_points=self.max_points * (1 + len(self.free_space_fractions)),
            max_range_m=self.max_range_m,
            min_score=0.0,
        )


@dataclass
class SlamResult:
    """What one run produced."""

    poses: NDArray[np.float64]  # (S, 3) optimised poses
    front_end_poses: NDArray[np.float64]  # (S, 3) the front end's poses (before optimisation)
    labels: NDArray[np.int8]  # (S, B) gate labels
    scores: NDArray[np.float64]  # (S,) mean field value of each scan's front-end match
    loops: list[LoopEdge]  # accepted closures
    rejected: int  # loop searches that found a match below the acceptance checks
    unconfirmed: int  # matches that passed them but that no other closure agreed with
    submaps: list[Submap]
    front_ms: NDArray[np.float64]  # (S,) front end, ms per scan
    back_ms: NDArray[np.float64]  # (S,) loop search and optimisation, ms per scan
    loop_residuals: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))  # sigmas, after optimisation


_ORIGIN = (0.0, 0.0, 0.0)


def _wrap(a: float) -> float:
    # an angle to (-pi, pi], as mapping.core.se2.wrap_angle
    return math.pi - (math.pi - a) % (2.0 * math.pi)


def _compose3(p, u) -> tuple[float, float, float]:
    """:func:`mapping.core.se2.compose` of one pose and one increment on floats."""
    c, s = math.cos(p[2]), math.sin(p[2])
    return (p[0] + c * u[0] - s * u[1], p[1] + s * u[0] + c * u[1], _wrap(p[2] + u[2]))


def _relative3(a, b) -> tuple[float, float, float]:
    """:func:`mapping.core.se2.relative` of two poses on floats."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return (c * dx + s * dy, -s * dx + c * dy, _wrap(b[2] - a[2]))


class LidarSlam:
    """Online lidar SLAM; feed scans with :meth:`step`, then :meth:`finish`."""

    def __init__(self, config: LidarSlamConfig, start_pose: NDArray[np.float64]) -> None:
        self.config = config
        self._search = config.search()
        self._wide = config.wide_search()
        self.wide_searches = 0  # poor matches searched again over the wide window
        self.wide_taken = 0  # and those where the wide search's match was kept
        self.narrow_searches = 0  # scans searched first over the narrow window (small recent motion)
        self.narrow_fallbacks = 0  # and those whose narrow match did not stand, searched again as without it
        self._steps: list[tuple[float, float]] = []  # the front end's steps that moved (not standing): (m, |rad|)
        self.start = np.array(start_pose, dtype=np.float64)
        self.local: list[NDArray[np.float64]] = []  # front-end poses
        self.scores: list[float] = []
        self.labels: list[NDArray[np.int8]] = []
        self.submaps: list[Submap] = []
        self.active: list[Submap] = []
        self.graph = PoseGraph(cauchy_scale=config.cauchy_scale, odometry_scale=config.odometry_kernel_scale)
        self.correction = np.zeros(3)  # global = correction * local, from the last solve
        self.travelled = 0.0  # m since the last accepted closure
        self.rejected = 0  # loop searches whose match failed the score or information checks
        self.unconfirmed = 0  # closures that passed them but no other closure agreed with
        self._candidates: list[LoopEdge] = []  # closures waiting for one that agrees
        self._cached: list[int] = []  # finished submaps whose fields are kept, least recently searched first
        self._pool = BufferPool()  # the arrays the submaps' fields are built into, shared (bounded)
        self._placed: dict[
            int, tuple[NDArray[np.float64], NDArray[np.float64]]
        ] = {}  # submap: (frame, centre), until a solve
        self._pending = 0
        self.solves = 0  # graph optimisations so far (a caller redraws the map when it changes)
        self._prev: tuple[NDArray[np.float64], NDArray[np.int8]] | None = None
        self._layout = None
        self._inserted = np.array([STATIC, UNCONFIRMED] if config.insert_unconfirmed else [STATIC], dtype=np.int8)
        self.front_ms: list[float] = []
        self.back_ms: list[float] = []
        self._chain_cov = np.zeros((3, 3))  # front-end motion since the last submap's anchor ("matched" edges)
        self._n_inserted = 0  # scans inserted into the submaps so far (the motion filter passes the others by)
        self._last_inserted: tuple[int, NDArray[np.float64]] | None = None  # the last of them: scan, front-end pose
        self._rank: list[int] = []  # per scan, the scans inserted before it (its own place among them if inserted)

    # ------------------------------------------------------------------ helpers
    def _points(self, ranges: NDArray[np.float64], angles: NDArray[np.float64], mask=None) -> NDArray[np.float64]:
        cfg = self.config
        ok = np.isfinite(ranges) & (ranges >= cfg.min_range_m) & (ranges <= cfg.max_range_m)
        if mask is not None:
            ok &= mask
        r, a = ranges[ok], angles[ok]
        return np.column_stack([r * np.cos(a), r * np.sin(a)])

    def _weights(self, pts: NDArray[np.float64]) -> NDArray[np.float64]:
        """Per point, the length of surface its beam covers (proportional to its range), to the power ``range_weight_power``."""
        r = np.hypot(pts[:, 0], pts[:, 1])
        return np.maximum(r, self.config.min_range_m) ** self.config.range_weight_power

    def _search_points(
        self, pts: NDArray[np.float64], w: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The search's points: the returns (at most ``max_points``, in beam order) and, with negative
        weights, samples along each beam before its return (a pose at which beams pass through the
        submap's walls contradicts it: the see-through test of a free-space model)."""
        cfg = self.config
        if pts.shape[0] > cfg.max_points:
            sel = np.linspace(0, pts.shape[0] - 1, int(cfg.max_points)).round().astype(np.int64)
            pts, w = pts[sel], w[sel]
        if cfg.free_space_weight <= 0.0:
            return pts, w
        r = np.hypot(pts[:, 0], pts[:, 1])
        out, wts = [pts], [w]
        fractions = np.asarray(cfg.free_space_fractions)
        for f in fractions:
            ok = r * (1.0 - f) >= cfg.free_space_clearance_m
            out.append(pts[ok] * f)
            wts.append(-cfg.free_space_weight * w[ok] / len(fractions))
        return np.vstack(out), np.concatenate(wts)

    @staticmethod
    def _world(pose: NDArray[np.float64], pts: NDArray[np.float64]) -> NDArray[np.float64]:
        c, s = math.cos(pose[2]), math.sin(pose[2])
        return np.column_stack([pose[0] + c * pts[:, 0] - s * pts[:, 1], pose[1] + s * pts[:, 0] + c * pts[:, 1]])

    def _largest_recent(self, skip_last: bool = False) -> tuple[float, float]:
        """The largest step (m) and turn (rad) of the front end's last ``motion_recent_scans`` steps that
        moved (of those before the last one with ``skip_last``); ``(0, 0)`` before any."""
        n = self.config.motion_recent_scans
        recent = self._steps[-n - 1 : -1] if skip_last else self._steps[-n:]
        if not recent:
            return 0.0, 0.0
        return max(d for d, _ in recent), max(t for _, t in recent)

    def _clip(self) -> float:
        """The constant-velocity prediction's largest step (m): ``max_step_m``, or with ``clip_follows_steps``
        the ``clip_quantile`` (the median) of the recent steps before the last one if that is longer. A robot
        that has been logged moving L per scan moves about L again (acapulco at half rate: 2.0-2.3 m); the
        last step itself is left out, and the median taken, so that one step that a dropped scan made long
        (orebro's 2.9 m) or a wrong match is not carried into the next prediction."""
        cfg = self.config
        if not cfg.clip_follows_steps:
            return cfg.max_step_m
        n = cfg.motion_recent_scans
        recent = [d for d, _ in self._steps[-n - 1 : -1]]
        if not recent:
            return cfg.max_step_m
        return max(cfg.max_step_m, float(np.quantile(recent, cfg.clip_quantile)))

    def _windows(self) -> tuple[float, tuple[float, float] | None]:
        """The search windows of the next scan: the full translation window (m, +- on each axis) and the
        narrow first window ``(m, deg)``, or None when it would not be narrower than the full one.

        Full: ``linear_window_m``, or ``window_per_step`` times the largest recent step if larger (at most
        ``linear_window_max_m``). The next step lies between a stop and a step a little longer than the
        longest recent one, around a prediction that is itself at most that long, so it misses the
        prediction by up to about 1.5 times that step (orebro at half rate: 0.05 m, then 5.03 m).

        Narrow: ``narrow_per_step`` times the largest recent step plus ``narrow_margin_m``, and
        ``narrow_per_turn`` times the largest recent turn plus ``narrow_turn_margin_deg``: the full
        window's own ratio (+-3 m for steps of 1 m), scaled to the recent motion, so a log at the
        sensor's rate (centimetres and a degree or two per scan) searches decimetres and tens of degrees.
        Only once ``motion_recent_scans`` steps that moved are known, and only while both windows are
        narrower than the full ones: scans close in time have small steps *and* small turns, while a log
        kept at a SLAM run's updates (a scan per metre or per tens of degrees) turns on the spot in steps
        of centimetres and 30 deg (Intel 98-108), and a step of a metre follows."""
        cfg = self.config
        step, turn = self._largest_recent()
        full = cfg.linear_window_m
        if cfg.window_per_step > 0.0:
            full = min(max(full, cfg.window_per_step * step), cfg.linear_window_max_m)
        if cfg.narrow_per_step <= 0.0 or len(self._steps) < cfg.motion_recent_scans:
            return full, None
        lin = cfg.narrow_per_step * step + cfg.narrow_margin_m
        ang = cfg.narrow_per_turn * math.degrees(turn) + cfg.narrow_turn_margin_deg
        if lin >= full or ang >= cfg.angular_window_deg:
            return full, None
        return full, (lin, ang)

    def _inside(
        self, pose: NDArray[np.float64], pred: NDArray[np.float64], window: tuple[float, float], ring: float
    ) -> bool:
        """Whether ``pose`` lies inside the search window ``window = (m, deg)`` around ``pred`` less ``ring``
        cells and rotation steps at its edge (the window's lattice: ``pyramid_match``'s cells on each axis)."""
        cfg = self.config
        n = math.ceil(window[0] / cfg.resolution_m)
        step = math.radians(cfg.angular_step_deg)
        m = math.floor(math.radians(window[1]) / step + 1e-9)
        dth = abs(math.atan2(math.sin(pose[2] - pred[2]), math.cos(pose[2] - pred[2])))
        lim = (n - ring + 0.5) * cfg.resolution_m if ring else n * cfg.resolution_m
        return (
            abs(pose[0] - pred[0]) < lim
            and abs(pose[1] - pred[1]) < lim
            and dth < ((m - ring + 0.5) * step if ring else m * step)
        )

    def _prediction(self, u: NDArray[np.float64] | None) -> NDArray[np.float64]:
        k = len(self.local)
        if u is not None:
            return compose(self.local[-1], u)
        if k >= 2:
            v = relative(self.local[-2], self.local[-1])
            d = math.hypot(v[0], v[1])
            clip = self._clip()
            if d > clip:
                v[:2] *= clip / d
            lim = math.radians(self.config.max_turn_deg)
            v[2] = min(max(v[2], -lim), lim) if self.config.predict_turn else 0.0
            return compose(self.local[-1], v)
        return self.local[-1].copy()

    def _gate(self, ranges: NDArray[np.float64], angles: NDArray[np.float64], motion) -> NDArray[np.int8]:
        finite = np.isfinite(ranges)
        if self.config.gate == "none" or self._prev is None:
            return np.where(finite, STATIC, NO_RETURN).astype(np.int8)
        if self._layout is None:
            self._layout = beam_layout(angles)
        prev_r, prev_labels = self._prev
        pred = predict_scan(prev_r, prev_labels, motion, angles, ranges, layout=self._layout)
        eps = default_epsilon(self.config.gate_sigma_x_m, self.config.range_sigma_m)
        return euclidean_labels(ranges, pred, eps)

    # ------------------------------------------------------------------ one scan
    def step(
        self, ranges: NDArray[np.float64], angles: NDArray[np.float64], odometry: NDArray[np.float64] | None = None
    ) -> NDArray[np.float64]:
        """Process one scan (``odometry``: the increment since the previous scan, or None); returns its front-end pose."""
        cfg = self.config
        t0 = time.perf_counter()
        r = np.asarray(ranges, dtype=np.float64)
        a = np.asarray(angles, dtype=np.float64)
        pts = self._points(r, a)
        k = len(self.local)
        matched = 0  # the submap the scan is matched on (scan 0: the one it starts)
        match_cov = np.zeros((3, 3))  # its match's covariance (submap_effective_points), scan's frame
        if k == 0:
            pose = self.start.copy()
            score = 1.0
        else:
            pred = self._prediction(odometry)
            target = self.active[0]
            matched = target.index
            fld = target.field()
            w = self._weights(pts)
            sp, sw = self._search_points(pts, w)
            pyr = target.pyramid(pyramid_depth(cfg.linear_window_m, fld.resolution))
            v = relative(self.local[-1], pred)  # the predicted step
            step_len = math.hypot(v[0], v[1])
            arc = None
            if cfg.arc_sigma_m > 0.0:
                arc = (float(v[0]), float(v[1]), float(v[2]), cfg.arc_sigma_m, cfg.arc_sigma_per_m)
            across = max(cfg.prior_sigma_across_m, cfg.prior_sigma_across_per_m * step_len)
            behind = None
            if cfg.prior_sigma_behind_m > 0.0:
                behind = cfg.prior_sigma_behind_m + cfg.prior_sigma_behind_per_m * step_len
            free = target.free_space() if cfg.observed_free_weight > 0.0 else None
            lin, narrow = self._windows()
            search = (
                self._search if lin == cfg.linear_window_m else dataclasses.replace(self._search, linear_window_m=lin)
            )

            def match(
                sc: CorrelativeConfig,
            ) -> tuple[NDArray[np.float64], NDArray[np.float64], float, NDArray[np.float64]]:
                c, _ = pyramid_match(pyr, pred, sp, sc, sw, across, arc, behind, free, cfg.observed_free_weight)
                return c, *refine_pose(
                    target.surface_field(), c, pts, pred, cfg.translation_weight, cfg.rotation_weight, weights=w
                )

            wide = self._wide if lin == cfg.linear_window_m else dataclasses.replace(self._wide, linear_window_m=lin)
            done = False  # whether the narrow window's match (or its wide search) stands
            if narrow is not None:  # small recent motion: a small window first, the full one only if it fits poorly
                self.narrow_searches += 1
                coarse, pose, score, H = match(
                    dataclasses.replace(self._search, linear_window_m=narrow[0], angular_window_deg=narrow[1])
                )
                # it stands when it scores as an ordinary match and lies inside the window (its search's best off
                # the outermost ring of cells and rotations, its refinement within the window): a best on the
                # edge may be cut off by it (a robot that starts after a stop moves a whole step at once)
                done = (
                    not self._poor(score, cfg.narrow_trigger_ratio)
                    and self._inside(coarse, pred, narrow, 1.0)
                    and self._inside(pose, pred, narrow, 0.0)
                )
                if not done:
                    self.narrow_fallbacks += 1
                    if cfg.narrow_fallback == "wide":  # holds the full window; keeps only an ordinary, better match
                        pose, score, H = self._wide_search(
                            target, pyr, pred, pts, w, sp, sw, arc, pose, score, H, across, behind, coarse, wide
                        )
                        done = True
            if not done:  # the full window, and a poor match of it over the whole turn
                coarse, pose, score, H = match(search)
                if self._poor(score):
                    pose, score, H = self._wide_search(
                        target, pyr, pred, pts, w, sp, sw, arc, pose, score, H, across, behind, coarse, wide
                    )
            if cfg.submap_nodes and cfg.submap_effective_points > 0.0:
                n_eff = cfg.submap_effective_points
                match_cov = match_covariance(target.surface_field(), pose, pts, w, H, n_eff, np.zeros((3, 3)))
        motion = relative(self.local[-1], pose) if k else np.zeros(3)
        labels = self._gate(r, a, motion)
        self._prev = (r, labels)
        moved = self._moved(pose)
        created = moved and self._n_inserted % max(1, cfg.scans_per_submap // 2) == 0
        if created:
            half = cfg.refine_half_scans / cfg.surface_spacing_m  # a scan lays 1 / spacing weight per metre
            sm = Submap(len(self.submaps), k, pose, cfg.resolution_m, cfg.sigma_m, half, self._pool)
            self.submaps.append(sm)
            self.active.append(sm)
            if cfg.submap_nodes:  # its frame: the anchor's front-end pose, placed as the graph places the run
                self.graph.add_submap(compose(self.correction, pose))
                if cfg.submap_edges == "matched" and sm.index:
                    prev = self.submaps[sm.index - 1]
                    link_cov = self._chain_step(motion)  # the steps since the previous anchor, this one included
                    self.graph.add_submap_link(prev.index, sm.index, relative(prev.anchor_pose, pose), link_cov)
                    self._chain_cov = np.zeros((3, 3))
        inserted = list(self.active) if moved else []
        if moved:  # the scan's surface points, in the front end's frame, into every active submap
            keep = np.isin(labels, self._inserted) & (r >= cfg.min_range_m) & (r <= cfg.max_range_m)
            surf, weights = surface_points(r, a, keep, cfg.surface_spacing_m, cfg.surface_jump_m, cfg.surface_jump_rel)
            static_pts = self._world(pose, surf)
            sensor = (pose, pts, cfg.free_space_clearance_m) if cfg.observed_free_weight > 0.0 else None
            for sm in inserted:
                sm.insert(k, static_pts, weights, sensor)
        if moved and len(self.active[0]) >= cfg.scans_per_submap:
            self.active[0].finish()
            self.active.pop(0)
        search_loops = moved and self._n_inserted % cfg.loop_every == 0
        self._rank.append(self._n_inserted)
        anchor = self._last_inserted  # (scan, front-end pose) of the last scan that entered the submaps
        if moved:
            self._n_inserted += 1
            self._last_inserted = (k, pose)
        self.local.append(pose)
        self.scores.append(float(score))
        self.labels.append(labels)
        node = self.graph.add_node(compose(self.correction, pose))
        if k:
            d, turn = math.hypot(motion[0], motion[1]), abs(float(motion[2]))
            if d >= cfg.standing_step_m or turn >= math.radians(cfg.standing_turn_deg):
                # a robot that stood moves on at the speed it had, so the windows follow the steps that moved
                # (after a stop in a log of metre steps the narrow window would be centimetres: CSAIL with stops)
                self._steps.append((d, turn))
            self.travelled += math.hypot(motion[0], motion[1])
            if not cfg.submap_nodes or cfg.submap_scan_edges:
                # the front-end edge comes from the last scan that entered the submaps: the scans the motion
                # filter passed by hang off it, and a standing robot's chain of edges does not loosen per scan
                a_scan, a_pose = anchor
                step_motion = relative(a_pose, pose)
                sxy = cfg.odom_sigma_xy_m + cfg.odom_sigma_xy_per_m * math.hypot(step_motion[0], step_motion[1])
                cov = np.diag([sxy**2, sxy**2, math.radians(cfg.odom_sigma_theta_deg) ** 2])
                self.graph.add_odometry(a_scan, node, step_motion, cov)
        if cfg.submap_nodes and cfg.submap_edges == "matched" and k and not created:
            self._chain_cov = self._chain_step(motion)  # the motion since the last anchor, for the next link
        if cfg.submap_nodes:
            joined = inserted if cfg.submap_edges == "inserted" and inserted else [self.submaps[matched]]
            for sm in joined:  # the scan's pose in the submap (the local SLAM's constraint)
                rel = relative(sm.anchor_pose, pose)
                sxy = cfg.submap_sigma_xy_m + cfg.submap_sigma_xy_per_m * math.hypot(rel[0], rel[1])
                cov = np.diag([sxy**2, sxy**2, math.radians(cfg.submap_sigma_theta_deg) ** 2]) + match_cov
                self.graph.add_submap_edge(sm.index, node, rel, cov)
        t1 = time.perf_counter()
        if cfg.loop_closure and search_loops:
            self._close_loops(k, pts)
        t2 = time.perf_counter()
        self.front_ms.append(1e3 * (t1 - t0))
        self.back_ms.append(1e3 * (t2 - t1))
        return pose

    def _recent_median(self) -> float:
        """The median refined score of the last ``wide_trigger_scans`` scans (scan 0, placed, has none)."""
        recent = self.scores[max(1, len(self.scores) - self.config.wide_trigger_scans) :]
        return float(np.median(recent))

    def _poor(self, score: float, ratio: float | None = None) -> bool:
        """Whether a match of refined score ``score`` is poor: below ``ratio`` (``wide_trigger_ratio`` if None)
        times the median score of the last ``wide_trigger_scans`` scans (their own matches on submaps of the
        same run)."""
        cfg = self.config
        ratio = cfg.wide_trigger_ratio if ratio is None else ratio
        if ratio <= 0.0 or len(self.scores) < 2:
            return False
        return score < ratio * self._recent_median()

    def _wide_search(
        self,
        target: Submap,
        pyr: FieldPyramid,
        pred: NDArray[np.float64],
        pts: NDArray[np.float64],
        w: NDArray[np.float64],
        sp: NDArray[np.float64],
        sw: NDArray[np.float64],
        arc: tuple[float, float, float, float, float] | None,
        pose: NDArray[np.float64],
        score: float,
        H: NDArray[np.float64],
        across: float,
        behind: float | None,
        first: NDArray[np.float64],
        wide: CorrelativeConfig,
    ) -> tuple[NDArray[np.float64], float, NDArray[np.float64]]:
        """The second search of a poor match (:meth:`_poor`): the first one's, over the whole turn
        (``wide_angular_window_deg``), refined as it is. Its match replaces ``(pose, score, H)`` only when
        it scores ``wide_accept_ratio`` times ``score`` and at least ``wide_accept_median`` times the recent
        median: a robot that turned on the spot sees the room it saw, so the true turn scores as an ordinary
        match does, while a room's or corridor's 90 and 180 deg aliases, which a wider window lets in, fit
        only in part (LidarSlamConfig; docs/real_logs.md, "Front end for larger motion (session 12, wide)")."""
        cfg = self.config
        self.wide_searches += 1
        free = target.free_space() if cfg.observed_free_weight > 0.0 else None  # the same score as the first search's
        coarse, _ = pyramid_match(pyr, pred, sp, wide, sw, across, arc, behind, free, cfg.observed_free_weight)
        if np.array_equal(coarse, first):  # the first search's pose (``first``): its refinement is the first match's
            return pose, score, H
        pose2, score2, H2 = refine_pose(
            target.surface_field(), coarse, pts, pred, cfg.translation_weight, cfg.rotation_weight, weights=w
        )
        if score2 > cfg.wide_accept_ratio * score and score2 >= cfg.wide_accept_median * self._recent_median():
            self.wide_taken += 1
            return pose2, score2, H2
        return pose, score, H

    def _moved(self, pose: NDArray[np.float64]) -> bool:
        """Whether the scan at front-end pose ``pose`` enters the submaps: the first one does, and then one
        that moved ``insert_min_step_m`` or turned ``insert_min_turn_deg`` from the last that did.

        This is Cartographer's motion filter (its 2D defaults are 0.2 m and 1 deg, ``trajectory_builder_2d``):
        a robot that stands still, or a log recorded at the sensor's full rate, would fill a submap with
        copies of one view and search the same loops again and again. Every scan is still matched and is a
        node of the graph, its front-end edge from the last scan that entered the submaps. The bounds are
        half Cartographer's: a standing robot's matches move by their noise (millimetres, a tenth of a
        degree), and a log kept at a SLAM run's updates has a scan closer than that to the one before only
        by that run's own noise (the slowest of the shared logs' steps: 0.94 deg on Intel, 0.14 m on
        acapulco). Submaps, the loop searches' schedule, the submaps' separation from the scan and the
        closures' confirmation horizon count the scans that entered (``_rank``), so a stop moves none of
        the searches after it: counted by scan number, a stop of an odd number of scans would flip which
        scans search, and its scans would count towards the separation.
        """
        if self._last_inserted is None:
            return True
        v = relative(self._last_inserted[1], pose)
        cfg = self.config
        return math.hypot(v[0], v[1]) >= cfg.insert_min_step_m or abs(v[2]) >= math.radians(cfg.insert_min_turn_deg)

    def _chain_step(self, motion: NDArray[np.float64]) -> NDArray[np.float64]:
        """The covariance of the front end's motion since the last anchor, one step ``motion`` further.

        Right perturbations compose as ``T_a exp(d_a) T_b exp(d_b) = T_a T_b exp(Ad(T_b^-1) d_a + d_b)``
        to first order (Barfoot, *State Estimation for Robotics*, 2017, Sec. 7.3.3, on SE(2)), so the
        covariance so far is carried through the step's inverse adjoint and the step's own is added
        (the front-end edges' ``odom_sigma_*``).
        """
        cfg = self.config
        x, y, th = relative(motion, np.zeros(3))  # the step's inverse
        c, s = math.cos(th), math.sin(th)
        A = np.array([[c, -s, y], [s, c, -x], [0.0, 0.0, 1.0]])  # Ad of the inverse (GTSAM's Pose2 AdjointMap)
        sxy = cfg.odom_sigma_xy_m + cfg.odom_sigma_xy_per_m * math.hypot(motion[0], motion[1])
        own = np.diag([sxy**2, sxy**2, math.radians(cfg.odom_sigma_theta_deg) ** 2])
        return A @ self._chain_cov @ A.T + own

    def _close_loops(self, k: int, pts: NDArray[np.float64]) -> None:
        cfg = self.config
        g = compose(self.correction, self.local[k])
        cands = []
        for sm in self.submaps:
            if not sm.finished or self._rank[k] - self._rank[sm.scans[-1]] < cfg.loop_min_separation:
                continue
            placed = self._placed.get(sm.index)
            if placed is None:  # the anchor's (submap's) graph pose changes only in a solve, which clears these
                node = self.graph.submap_poses[sm.index] if cfg.submap_nodes else self.graph.poses[sm.anchor]
                frame = compose(node, relative(sm.anchor_pose, np.zeros(3)))
                placed = self._placed[sm.index] = (frame, compose(frame, np.array([*sm.centre(), 0.0]))[:2])
            frame, centre = placed
            d = math.hypot(centre[0] - g[0], centre[1] - g[1])
            if d <= cfg.loop_max_distance_m:
                cands.append((d, sm.index, sm, frame))
        cands.sort(key=lambda c: (c[0], c[1]))
        lin = search_window(self.travelled, cfg.loop_window_m, cfg.loop_window_per_m, cfg.loop_window_max_m)
        ang = angular_window(self.travelled, cfg.loop_angle_deg, cfg.loop_angle_per_m_deg, cfg.loop_angle_max_deg)
        accepted = False
        for _, _, sm, frame in cands[: cfg.loop_max_candidates]:
            if sm.index in self._cached:
                self._cached.remove(sm.index)
            self._cached.append(sm.index)  # most recently searched last
            while len(self._cached) > 2 * cfg.loop_max_candidates:
                self.submaps[self._cached.pop(0)].drop_fields()
            edge = match_against_submap(
                sm,
                frame,
                g,
                pts,
                lin,
                ang,
                self._search,
                cfg.loop_min_score,
                cfg.loop_min_information,
                cfg.loop_sigma_xy_m,
                math.radians(cfg.loop_sigma_theta_deg),
                self._weights(pts),
                effective_points=cfg.loop_effective_points,
            )
            if edge is None:
                self.rejected += 1
                continue
            edge.j = k
            if cfg.submap_nodes and cfg.loop_to_submap:  # the closure joins the node of the submap the scan matched
                edge.in_submap = edge.relative.copy()
            accepted |= self._confirm(self._nearest_anchor(edge, sm))
        rank = self._rank
        horizon = rank[k] - cfg.loop_confirm_scans
        self.unconfirmed += sum(1 for e in self._candidates if rank[e.j] < horizon and not e.confirmed)
        self._candidates = [e for e in self._candidates if rank[e.j] >= horizon]
        if accepted:
            self.travelled = 0.0
        if self._pending >= cfg.optimize_every:
            self._solve()

    def _nearest_anchor(self, edge: LoopEdge, sm: Submap) -> LoopEdge:
        """The closure re-expressed from the submap's scan nearest the matched pose, shunning scans that fitted badly.

        A submap is rigid in the front end's frame, but the front end's small errors between its
        first scan and the part of it the matched scan overlaps are baked into the edge from the
        first scan; from the nearest scan (which saw much of what the matched scan sees) that
        lever is shortest. The distance of a scan whose front-end score fell below the submap's
        median is lengthened by ``(median / score)^2``: in a turn on the spot every scan of the
        turn is as near, and the one the front end turned the wrong way (fhw scan 59, 79 deg,
        score 0.20 against its submap's median 0.33) would carry its error into every closure
        from it, while the submap's surfaces are right (docs/real_logs.md, "Accuracy (session 6)").
        """
        pose = compose(sm.anchor_pose, edge.relative)  # the matched pose, front end's frame
        med = float(np.median([self.scores[s] for s in sm.scans]))

        def lever(s: int) -> tuple[float, int]:
            d = math.hypot(self.local[s][0] - pose[0], self.local[s][1] - pose[1])
            return d * max(1.0, med / max(self.scores[s], 1e-6)) ** 2, s

        q = min(sm.scans, key=lever)
        edge.i = q
        edge.relative = relative(self.local[q], pose)
        return edge

    def _agree(self, a: LoopEdge, b: LoopEdge) -> bool:
        """Whether closures ``a`` and ``b`` place their scans consistently with the front end's motion between them.

        ``a`` gives scan ``a.j`` in anchor ``a.i``'s frame, ``b`` scan ``b.j`` in ``b.i``'s; with the
        front end's motion between the two anchors and between the two scans (both short: the
        anchors of nearby submaps, the scans within ``loop_confirm_scans``), the loop
        ``a^-1 * fe(a.i, b.i) * b * fe(a.j, b.j)^-1`` is the identity when both are right
        (the pairwise consistency test of Olson, "Recognizing places using spectrally clustered
        local matches", 2009, on two hypotheses).
        """
        cfg = self.config
        fe = self.local
        # on plain floats (a test, not an estimate: numpy's per-call overhead made it a tenth of the run)
        loop = _compose3(_compose3(_relative3(a.relative, _ORIGIN), _relative3(fe[a.i], fe[b.i])), b.relative)
        err = _relative3(_relative3(fe[a.j], fe[b.j]), loop)
        dth = math.degrees(abs(math.atan2(math.sin(err[2]), math.cos(err[2]))))
        return math.hypot(err[0], err[1]) <= cfg.loop_agree_m and dth <= cfg.loop_agree_deg

    def _confirm(self, edge: LoopEdge) -> bool:
        """Keep ``edge`` as a candidate; put it, and every candidate it agrees with, into the graph. True if any went in.

        Only a closure of another scan counts (``loop_confirm_other_scan``): submaps offset by half
        share their scans, so one scan matched on two of them carries the same error twice (Intel
        scan 590 on submaps 4 and 5, both 1.25 m off the reference, agreed with each other).
        """
        span = 2 * self.config.scans_per_submap  # anchors this close: the front end's motion between them is short
        added = False
        for other in self._candidates:
            if abs(self._rank[other.i] - self._rank[edge.i]) > span or not self._agree(other, edge):
                continue
            if self.config.loop_confirm_other_scan and other.j == edge.j:
                continue
            for e in (other, edge):
                if not e.confirmed:
                    e.confirmed = True
                    self.graph.add_loop(e)
                    self._pending += 1
                    added = True
        self._candidates.append(edge)
        return added

    def _solve(self) -> None:
        poses = self.graph.optimize()
        self._placed.clear()
        self._pending = 0
        self.solves += 1
        self.correction = relative(self.local[-1], np.zeros(3))  # local^-1
        self.correction = compose(poses[-1], self.correction)

    def finish(self) -> SlamResult:
        """Solve the graph once more and return the run (the submaps keep their points; their fields are released)."""
        if self.graph.loops:
            self._solve()
        # the fields and the pool are the search's, not the map's: freed before the caller rebuilds the maps
        for sm in self.submaps:
            sm.drop_fields()
        self._cached.clear()
        self._pool.clear()
        poses = np.array(self.graph.poses).reshape(-1, 3)
        return SlamResult(
            poses=poses,
            front_end_poses=np.array(self.local).reshape(-1, 3),
            labels=np.array(self.labels),
            scores=np.array(self.scores),
            loops=list(self.graph.loops),
            rejected=self.rejected,
            unconfirmed=self.unconfirmed + sum(1 for e in self._candidates if not e.confirmed),
            submaps=self.submaps,
            front_ms=np.array(self.front_ms),
            back_ms=np.array(self.back_ms),
            loop_residuals=self.graph.loop_residuals() if self.graph.loops else np.zeros(0),
        )
