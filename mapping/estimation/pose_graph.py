"""The pose graph of lidar SLAM, optimised with GTSAM.

One ``Pose2`` node per scan, and optionally one per submap. Consecutive scans are joined by the
front end's relative motion (a ``BetweenFactorPose2`` with its covariance). With submap nodes
(the graph of Hess, Kohler, Rapp and Andor, ICRA 2016, Sec. V: a node per submap, and a
constraint from it to each scan inserted in it, the scan's pose in the submap's frame from the
local SLAM), each submap's node stands for the frame the submap was built in (its anchor scan's
front-end pose), and a loop closure joins the matched scan to the node of the submap it matched.
Without them a loop closure joins the scan to a scan of the submap. Loop edges are under a robust
(Cauchy) kernel so that a wrong closure that passed the matcher's checks is down-weighted instead
of bending the map (Sunderhauf and Protzel, "Switchable constraints for robust pose graph SLAM",
IROS 2012, discuss the alternatives; the M-estimator form used here is GTSAM's
``noiseModel.Robust``). The first scan's node is held by a tight prior. The batch is solved by
Levenberg-Marquardt (Dellaert and Kaess, "Factor graphs for robot perception", 2017, Sec. 2).

No input/output happens here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    import gtsam

__all__ = ["LoopEdge", "PoseGraph", "submap_key"]

_SUBMAP_KEY_BASE = 1 << 40  # GTSAM keys of submap nodes start here (scan nodes are keyed by their index)


def submap_key(m: int) -> int:
    """The GTSAM key of submap ``m``'s node (scan ``k``'s node is key ``k``)."""
    return _SUBMAP_KEY_BASE + int(m)


@dataclass
class LoopEdge:
    """A loop-closure constraint: the pose of scan ``j`` in the frame of scan ``i``, and its covariance.

    With ``in_submap`` set, the edge joins scan ``j`` to the node of submap ``submap`` instead:
    ``in_submap`` is the scan's pose in the submap's frame (the front-end pose of its anchor scan),
    and ``i``, ``relative`` the same closure expressed from a scan of the submap through the front
    end's poses (for the consistency check and the reports; the graph does not use them then).
    """

    i: int  # the submap's anchor scan (or the scan of the submap the closure is expressed from)
    j: int  # the matched scan
    relative: NDArray[np.float64]  # (3,) (dx, dy, dtheta) of j in i's frame
    covariance: NDArray[np.float64]  # (3, 3)
    score: float  # mean field value of the matched scan on the submap
    submap: int = -1
    confirmed: bool = False  # another closure agreed with it (lidar_slam's consistency check)
    in_submap: NDArray[np.float64] | None = None  # (3,) j in the submap's frame: the edge joins the submap's node


@dataclass
class PoseGraph:
    """Nodes per scan (and per submap), odometry and scan-to-submap edges from the front end, robust loop edges."""

    cauchy_scale: float = 3.0  # the Cauchy kernel's scale on the whitened loop residual (sigmas)
    odometry_scale: float = 0.0  # > 0: odometry edges under a Huber kernel of this scale (sigmas); 0: Gaussian
    max_iterations: int = 100
    poses: list[NDArray[np.float64]] = field(default_factory=list)  # initial guesses (front end, then optimised)
    odometry: list[tuple[int, int, NDArray[np.float64], NDArray[np.float64]]] = field(default_factory=list)
    loops: list[LoopEdge] = field(default_factory=list)
    submap_poses: list[NDArray[np.float64]] = field(default_factory=list)  # submap nodes' guesses (their frames)
    submap_edges: list[tuple[int, int, NDArray[np.float64], NDArray[np.float64]]] = field(default_factory=list)
    submap_links: list[tuple[int, int, NDArray[np.float64], NDArray[np.float64]]] = field(default_factory=list)
    # GTSAM factors of the edges so far, made once (the edges never change; the graph is rebuilt from them)
    _odometry_factors: list = field(default_factory=list, repr=False)
    _submap_factors: list = field(default_factory=list, repr=False)
    _link_factors: list = field(default_factory=list, repr=False)
    _loop_factors: list = field(default_factory=list, repr=False)

    def add_node(self, guess: NDArray[np.float64]) -> int:
        """Add a scan node with its initial guess; returns its index."""
        self.poses.append(np.array(guess, dtype=np.float64))
        return len(self.poses) - 1

    def add_odometry(self, i: int, j: int, relative: NDArray[np.float64], covariance: NDArray[np.float64]) -> None:
        """The front end's motion from node ``i`` to node ``j`` (in i's frame) with its covariance."""
        self.odometry.append((int(i), int(j), np.asarray(relative, float), np.asarray(covariance, float)))

    def add_submap(self, guess: NDArray[np.float64]) -> int:
        """Add a submap node with its initial guess (the global pose of the submap's frame); returns its index."""
        self.submap_poses.append(np.array(guess, dtype=np.float64))
        return len(self.submap_poses) - 1

    def add_submap_edge(self, m: int, k: int, relative: NDArray[np.float64], covariance: NDArray[np.float64]) -> None:
        """Scan ``k``'s pose in submap ``m``'s frame, from the local SLAM, with its covariance (in the scan's frame)."""
        self.submap_edges.append((int(m), int(k), np.asarray(relative, float), np.asarray(covariance, float)))

    def add_submap_link(self, m: int, n: int, relative: NDArray[np.float64], covariance: NDArray[np.float64]) -> None:
        """Submap ``n``'s frame in submap ``m``'s, from the front end, with its covariance (in ``n``'s frame)."""
        self.submap_links.append((int(m), int(n), np.asarray(relative, float), np.asarray(covariance, float)))

    def add_loop(self, edge: LoopEdge) -> None:
        """A loop closure, under the robust kernel."""
        self.loops.append(edge)

    def _graph(self) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        import gtsam  # imported here: a run without lidar SLAM never loads it (0.4 s, 40 MB)

        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        p0 = self.poses[0]
        g.add(
            gtsam.PriorFactorPose2(0, gtsam.Pose2(*p0), gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-4, 1e-4, 1e-5])))
        )
        huber = gtsam.noiseModel.mEstimator.Huber.Create(float(self.odometry_scale)) if self.odometry_scale else None
        for i, j, rel, cov in self.odometry[len(self._odometry_factors) :]:
            noise = gtsam.noiseModel.Gaussian.Covariance(cov)
            if huber is not None:  # a wrong front-end step can give way to the loops around it
                noise = gtsam.noiseModel.Robust.Create(huber, noise)
            self._odometry_factors.append(gtsam.BetweenFactorPose2(i, j, gtsam.Pose2(*rel), noise))
        for m, k, rel, cov in self.submap_edges[len(self._submap_factors) :]:
            noise = gtsam.noiseModel.Gaussian.Covariance(cov)
            self._submap_factors.append(gtsam.BetweenFactorPose2(submap_key(m), k, gtsam.Pose2(*rel), noise))
        for m, n, rel, cov in self.submap_links[len(self._link_factors) :]:
            noise = gtsam.noiseModel.Gaussian.Covariance(cov)
            self._link_factors.append(gtsam.BetweenFactorPose2(submap_key(m), submap_key(n), gtsam.Pose2(*rel), noise))
        kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(float(self.cauchy_scale))
        for e in self.loops[len(self._loop_factors) :]:
            noise = gtsam.noiseModel.Robust.Create(kernel, gtsam.noiseModel.Gaussian.Covariance(e.covariance))
            if e.in_submap is not None:
                factor = gtsam.BetweenFactorPose2(submap_key(e.submap), e.j, gtsam.Pose2(*e.in_submap), noise)
            else:
                factor = gtsam.BetweenFactorPose2(e.i, e.j, gtsam.Pose2(*e.relative), noise)
            self._loop_factors.append(factor)
        for f in self._odometry_factors:  # the same factors in the same order as a graph made from scratch
            g.add(f)
        for f in self._submap_factors:
            g.add(f)
        for f in self._link_factors:
            g.add(f)
        for f in self._loop_factors:
            g.add(f)
        for k, p in enumerate(self.poses):
            v.insert(k, gtsam.Pose2(*p))
        for m, p in enumerate(self.submap_poses):
            v.insert(submap_key(m), gtsam.Pose2(*p))
        return g, v

    def optimize(self) -> NDArray[np.float64]:
        """Solve the graph from the current guesses; the guesses become the optimum. Returns ``(N, 3)`` poses."""
        import gtsam  # lazily, as in _graph

        if len(self.poses) < 2:
            return np.array(self.poses).reshape(-1, 3)
        g, v = self._graph()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(int(self.max_iterations))
        params.setRelativeErrorTol(1e-10)
        params.setAbsoluteErrorTol(1e-12)
        result = gtsam.LevenbergMarquardtOptimizer(g, v, params).optimize()
        out = np.empty((len(self.poses), 3))
        for k in range(len(self.poses)):
            p = result.atPose2(k)
            out[k] = (p.x(), p.y(), p.theta())
        self.poses = [row.copy() for row in out]
        for m in range(len(self.submap_poses)):
            p = result.atPose2(submap_key(m))
            self.submap_poses[m] = np.array([p.x(), p.y(), p.theta()])
        return out

    def loop_residuals(self) -> NDArray[np.float64]:
        """Per loop edge, the Mahalanobis norm of its residual at the current poses (sigmas)."""
        import gtsam  # lazily, as in _graph

        out = np.empty(len(self.loops))
        for k, e in enumerate(self.loops):
            in_submap = e.in_submap is not None
            a = gtsam.Pose2(*(self.submap_poses[e.submap] if in_submap else self.poses[e.i]))
            b = gtsam.Pose2(*self.poses[e.j])
            z = gtsam.Pose2(*(e.in_submap if in_submap else e.relative))
            err = gtsam.Pose2.Logmap(z.between(a.between(b)))
            out[k] = float(np.sqrt(err @ np.linalg.solve(e.covariance, err)))
        return out
