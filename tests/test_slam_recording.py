"""The lidar SLAM's recording: a map rebuilt from the optimised poses whenever the graph is solved."""

from __future__ import annotations

import numpy as np

from mapping.estimation.lidar_slam import LidarSlamConfig
from mapping.estimation.mapper import MapperConfig
from mapping.outputs.recorder import NullRecorder
from mapping.pipeline import run_slam
from mapping.sources.logreader import read_log
from mapping.sources.scan_source import ScanSource


class _Capture(NullRecorder):
    """Keeps what the run hands to the recorder at each graph solve."""

    draws_scans = True

    def __init__(self) -> None:
        self.maps: list[tuple[int, np.ndarray, tuple]] = []
        self.graphs: list[tuple[int, np.ndarray, np.ndarray]] = []

    def log_rebuilt_map(self, step, time, probability, resolution, origin) -> None:
        self.maps.append((step, np.asarray(probability() if callable(probability) else probability), tuple(origin)))

    def log_pose_graph(self, step, time, poses_after, loop_edges=(), poses_before=None, submap_bounds=None) -> None:
        self.graphs.append((step, np.asarray(poses_after), np.asarray(poses_before)))


def test_the_recording_gets_a_rebuilt_map_at_every_solve_of_the_graph(shared_lidar):
    scans = read_log(shared_lidar / "intel.gfs.log").scans
    n = 110
    source = ScanSource(
        name="intel head",
        times=scans.times[:n],
        ranges=scans.ranges[:n],
        angles=scans.angles,
        start_pose=scans.poses[0],
        increments=None,
    )
    rec = _Capture()
    cfg = LidarSlamConfig(optimize_every=1)  # a solve at every loop search that brought closures in
    _, res = run_slam(source, cfg, MapperConfig(), 0.05, None, rec)
    during = rec.maps
    assert len(during) >= 2  # the slice closes loops
    steps = [s for s, _, _ in during]
    assert steps == sorted(set(steps)) and steps[-1] < n
    # each rebuilt map is drawn with the graph of that moment: one optimised pose per scan so far,
    # and the loops have moved them off the front end's poses
    graph_steps = {s: (after, before) for s, after, before in rec.graphs}
    for s, prob, _ in during:
        after, before = graph_steps[s]
        assert after.shape == (s + 1, 3) and before.shape == (s + 1, 3)
        known = np.isfinite(prob)
        assert 0.05 < known.mean() < 0.95  # free and occupied cells with unknown around them
        assert np.count_nonzero(prob[known] > 0.5) > 100  # walls
    moved = max(np.max(np.hypot(*(a[:, :2] - b[:, :2]).T)) for a, b in graph_steps.values())
    assert moved > 1e-3
    assert len(res.loops) > 0
