"""The Freiburg relations metric: exact cases, lookup rules, the Intel figures and the command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapping.cli import main
from mapping.core.errors import ConfigError, DataFormatError
from mapping.evaluation.relations import (
    INTEL_TIME_OFFSET,
    Relations,
    poses_at,
    relations_error,
    relative_motion,
)
from mapping.outputs.export import write_tum
from mapping.sources.logreader import read_log, read_relations


def _wiggly(n: int = 200, dt: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) * dt
    theta = np.unwrap(1.3 * np.sin(0.07 * t) + 0.9 * t)  # turns several times through +-pi
    x = np.column_stack([3 * np.cos(0.05 * t) + 0.2 * t, 2 * np.sin(0.11 * t), np.angle(np.exp(1j * theta))])
    return t, x


def _relations_from(t: np.ndarray, x: np.ndarray, i: np.ndarray, j: np.ndarray, offset: float = 0.0) -> Relations:
    return Relations(t1=t[i] + offset, t2=t[j] + offset, delta=relative_motion(x[i], x[j]))


def _se2(x: np.ndarray) -> np.ndarray:
    c, s = np.cos(x[2]), np.sin(x[2])
    return np.array([[c, -s, x[0]], [s, c, x[1]], [0.0, 0.0, 1.0]])


def test_relative_motion_is_inverse_times_pose():
    a = np.array([1.0, -2.0, 2.8])
    b = np.array([-0.5, 0.7, -3.0])
    m = np.linalg.inv(_se2(a)) @ _se2(b)
    d = relative_motion(a, b)
    np.testing.assert_allclose(d[:2], m[:2, 2], atol=1e-12)
    assert d[2] == pytest.approx(np.arctan2(m[1, 0], m[0, 0]), abs=1e-12)
    assert abs(d[2]) < np.pi  # 2.8 -> -3.0 is a small turn through +-pi
    np.testing.assert_allclose(relative_motion(a, a), 0.0, atol=1e-15)


def test_exact_trajectory_scores_zero_in_any_world_frame(rng):
    t, x = _wiggly()
    i = rng.integers(0, len(t), 300)
    j = rng.integers(0, len(t), 300)
    rel = _relations_from(t, x, i, j, offset=1000.0)
    # the same trajectory in another world frame (rotated by 2 rad and shifted), rows shuffled
    g = np.array([5.0, -7.0, 2.0])
    moved = np.array([[*(_se2(g) @ _se2(p))[[0, 1], 2].tolist(), np.angle(np.exp(1j * (p[2] + g[2])))] for p in x])
    order = rng.permutation(len(t))
    res = relations_error(t[order], moved[order], rel, time_offset=1000.0)
    assert res.count == 300 and res.skipped == 0
    assert res.trans_max_m < 1e-9
    assert res.rot_max_deg < 1e-9


def test_known_errors_are_reported():
    t = np.arange(5, dtype=float)
    x = np.column_stack([t, np.zeros(5), np.zeros(5)])  # 1 m/s along x
    rel = Relations(
        t1=np.array([0.0, 1.0, 2.0]),
        t2=np.array([1.0, 3.0, 4.0]),
        delta=np.array([[1.0, 0.3, 0.0], [2.0, 0.0, np.radians(10.0)], [2.4, 0.0, np.radians(-179.0)]]),
    )
    res = relations_error(t, x, rel)
    np.testing.assert_allclose(res.trans_errors_m, [0.3, 0.0, 0.4], atol=1e-12)
    np.testing.assert_allclose(res.rot_errors_deg, [0.0, 10.0, 179.0], atol=1e-9)
    assert res.trans_mean_m == pytest.approx(0.7 / 3)
    assert res.trans_std_m == pytest.approx(np.std([0.3, 0.0, 0.4]))
    assert res.trans_max_m == pytest.approx(0.4)
    assert res.rot_max_deg == pytest.approx(179.0)
    assert res.to_dict()["count"] == 3
    assert set(res.to_dict()) >= {"trans_mean_m", "trans_std_m", "rot_mean_deg", "rot_std_deg", "count"}


def test_lookup_nearest_within_tolerance_else_interpolated():
    t = np.array([0.0, 1.0, 2.0, 2.05])
    x = np.array([[0.0, 0.0, 3.0], [1.0, 2.0, -3.0], [2.0, 0.0, 0.0], [9.0, 9.0, 1.0]])
    q = np.array([0.06, 0.25, 1.75, 2.04, -0.2, 2.2])
    out, ok = poses_at(t, x, q, tolerance=0.1)
    np.testing.assert_array_equal(ok, [True, True, True, True, False, False])
    np.testing.assert_allclose(out[0], x[0])  # 0.06 s from pose 0: taken as is
    # a quarter of the way from 3.0 to -3.0 rad along the short arc (through pi), not through 0
    np.testing.assert_allclose(out[1], [0.25, 0.5, 3.0 + 0.25 * (2 * np.pi - 6.0)], atol=1e-12)
    np.testing.assert_allclose(out[2, :2], [1.75, 0.5])
    assert out[2, 2] == pytest.approx(-3.0 * 0.25, abs=1e-12)
    np.testing.assert_allclose(out[3], x[3])  # nearer to 2.05 than to 2.0
    assert np.all(np.isnan(out[4:]))


def test_lookup_ties_go_to_the_first_pose_in_the_input():
    t = np.array([1.0, 1.0, 0.0, 2.0, 1.0])
    x = np.array([[1.0, 0, 0], [2.0, 0, 0], [0.0, 0, 0], [5.0, 0, 0], [3.0, 0, 0]])
    out, _ = poses_at(t, x, np.array([0.97, 1.0, 1.03]))
    np.testing.assert_allclose(out[:, 0], [1.0, 1.0, 1.0])


def test_relations_outside_the_span_are_skipped():
    t, x = _wiggly(40)
    rel = _relations_from(t, x, np.array([0, 5, 10, 20]), np.array([3, 8, 39, 30]))
    shifted = Relations(t1=rel.t1 + np.array([0, 0, 0, -100.0]), t2=rel.t2 + np.array([0, 0, 0.5, 0]), delta=rel.delta)
    res = relations_error(t, x, shifted)
    assert res.count == 2 and res.skipped == 2
    np.testing.assert_array_equal(res.used, [True, True, False, False])
    assert res.trans_max_m < 1e-12
    none = relations_error(t, x, shifted, time_offset=1e6)
    assert none.count == 0 and none.skipped == 4 and np.isnan(none.trans_mean_m)


def test_bad_inputs_raise():
    t, x = _wiggly(10)
    rel = _relations_from(t, x, np.array([0]), np.array([1]))
    with pytest.raises(DataFormatError, match=r"poses \(T, 3\)"):
        relations_error(t, x[:, :2], rel)
    with pytest.raises(DataFormatError, match="finite"):
        relations_error(t, np.where(np.arange(10)[:, None] == 3, np.nan, x), rel)
    with pytest.raises(ConfigError, match="tolerance"):
        relations_error(t, x, rel, tolerance=-1.0)
    with pytest.raises(DataFormatError, match="must agree"):
        Relations(t1=np.zeros(2), t2=np.zeros(2), delta=np.zeros((3, 3)))


# ---------------------------------------------------------------- the Intel log's own poses


@pytest.fixture
def intel(shared_lidar):
    return read_log(shared_lidar / "intel.gfs.log"), read_relations(shared_lidar / "intel.relations")


def test_intel_dense_corrected_poses_score_like_gmapping(intel):
    log, rel = intel
    res = relations_error(log.odometry.times, log.odometry.poses, rel, time_offset=INTEL_TIME_OFFSET)
    assert res.count == 2984 and res.skipped == 0
    assert 0.070 <= res.trans_mean_m <= 0.077  # published RBPF: 0.070 +- 0.083 m
    assert res.trans_mean_m == pytest.approx(0.0731, abs=5e-4)
    assert res.rot_mean_deg == pytest.approx(2.488, abs=0.01)


def test_intel_scan_poses_only_score_worse(intel):
    log, rel = intel
    res = relations_error(log.scans.times, log.scans.poses, rel, time_offset=INTEL_TIME_OFFSET)
    assert res.count == 2984
    assert res.trans_mean_m == pytest.approx(0.126, abs=0.002)
    # without the offset the relations (Unix time) miss the log (0 .. 2691 s) entirely
    assert relations_error(log.scans.times, log.scans.poses, rel).count == 0


# ---------------------------------------------------------------- the command


def test_relations_command_prints_and_writes_json(tmp_path, capsys):
    t, x = _wiggly(60)
    rel = _relations_from(t, x, np.arange(0, 50, 5), np.arange(3, 53, 5), offset=500.0)
    rel_path = tmp_path / "r.relations"
    with open(rel_path, "w", encoding="utf-8") as fh:
        for a, b, d in zip(rel.t1, rel.t2, rel.delta, strict=True):
            fh.write(f"{a:.6f} {b:.6f} {d[0] + 0.1:.6f} {d[1]:.6f} 0 0 0 {d[2]:.6f}\n")
    est = write_tum(tmp_path / "est.tum", t, x)
    out = tmp_path / "m.json"
    rc = main(["relations", str(est), str(rel_path), "--time-offset", "500", "--json", str(out)])
    assert rc == 0
    assert "trans [m]" in capsys.readouterr().out
    data = json.loads(out.read_text(encoding="utf-8"))
    assert data["count"] == 10
    assert data["trans_mean_m"] == pytest.approx(0.1, abs=1e-5)
    assert data["trans_std_m"] == pytest.approx(0.0, abs=1e-5)
    assert data["rot_mean_deg"] == pytest.approx(0.0, abs=1e-3)
    assert "rot_std_deg" in data
    assert main(["relations", str(tmp_path / "missing.tum"), str(rel_path)]) == 2
