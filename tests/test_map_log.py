"""euclid-slam map-log: a real-log run end to end on a synthetic CARMEN log and on real slices."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from floorplans import load_floorplan
from mapping.cli import main
from mapping.commands.map_log import add_arguments, build_config
from mapping.config import LogRunConfig, mode_defaults, sparse_log
from mapping.core.errors import ConfigError
from mapping.core.se2 import align_se2, integrate
from mapping.estimation.kiss_odometry import perturb_increments, pose_increments
from mapping.estimation.prealign import PrealignConfig, prealign
from mapping.log_mapping import motion_input
from mapping.outputs.export import read_tum
from mapping.pipeline import grid_spec
from mapping.sources.logreader import read_log, write_carmen
from tests.conftest import log_head

pytestmark = pytest.mark.simd  # re-run with numpy's AVX-512 paths off (scripts/run_tests.sh)

ROOM = (0.0, 8.0, 0.0, 6.0)  # xmin, xmax, ymin, ymax of the room's walls, m
PILLAR = (5.0, 5.6, 1.2, 2.0)  # an inner box that breaks the room's symmetry, m
OUTPUTS = ("map.pgm", "map.yaml", "map.png", "points.ply", "estimate.tum", "metrics.json", "config.yaml")


def _ray_box(ox: float, oy: float, dx: np.ndarray, dy: np.ndarray, box, inside: bool) -> np.ndarray:
    """Distance along unit rays to an axis-aligned box (slab method): exit distance from inside, entry from outside."""
    x0, x1, y0, y1 = box
    with np.errstate(divide="ignore", invalid="ignore"):
        tx0, tx1 = (x0 - ox) / dx, (x1 - ox) / dx
        ty0, ty1 = (y0 - oy) / dy, (y1 - oy) / dy
    t_near = np.maximum(np.minimum(tx0, tx1), np.minimum(ty0, ty1))
    t_far = np.minimum(np.maximum(tx0, tx1), np.maximum(ty0, ty1))
    if inside:
        return t_far
    hit = (t_near <= t_far) & (t_near > 0)
    return np.where(hit, t_near, np.inf)


def _scan(pose, angles: np.ndarray) -> np.ndarray:
    """Analytic ranges from ``pose`` in the room with its pillar."""
    x, y, th = pose
    dx, dy = np.cos(th + angles), np.sin(th + angles)
    return np.minimum(_ray_box(x, y, dx, dy, ROOM, True), _ray_box(x, y, dx, dy, PILLAR, False))


def _synthetic_log(path: Path, steps: int = 24) -> tuple[Path, np.ndarray, np.ndarray]:
    """A CARMEN log of a robot driving an arc through the room (181 beams, -90..+90 deg)."""
    angles = np.radians(np.arange(181) - 90.0)
    k = np.arange(steps)
    theta = 0.3 + np.radians(4.0) * k  # 4 deg per scan
    poses = np.empty((steps, 3))
    poses[0] = (1.5, 1.5, theta[0])
    for i in range(1, steps):  # 0.15 m per scan along the heading
        poses[i, :2] = poses[i - 1, :2] + 0.15 * np.array([math.cos(theta[i - 1]), math.sin(theta[i - 1])])
        poses[i, 2] = theta[i]
    ranges = np.stack([_scan(p, angles) for p in poses])
    times = 100.0 + 0.5 * k
    return write_carmen(path, times, ranges, poses, times, poses, max_range=30.0), times, poses


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    d = tmp_path_factory.mktemp("maplog")
    return _synthetic_log(d / "room.log")


def _run(argv: list[str]) -> int:
    return main(["map-log", *argv])


def _heading_error_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.abs(np.angle(np.exp(1j * (a - b)))))


@pytest.mark.parametrize(
    ("odometry", "backend", "bound_m", "bound_deg"),
    [
        ("log", "auto", 0.03, 0.5),
        ("none", "filter", 0.10, 2.0),
        ("none", "auto", 0.10, 2.0),
    ],
)
def test_synthetic_log_end_to_end(tmp_path, synthetic, odometry, backend, bound_m, bound_deg):
    path, times, truth = synthetic
    out = tmp_path / odometry
    record = [] if odometry == "log" else ["--no-record"]
    argv = [str(path), "--out", str(out), "--odometry", odometry, "--resolution", "0.05", "--backend", backend]
    assert _run([*argv, *record]) == 0
    for name in OUTPUTS + (("recording.rrd",) if odometry == "log" else ()):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    plan = load_floorplan(out / "map.yaml")
    assert plan.resolution == pytest.approx(0.05)
    assert np.count_nonzero(plan.occupied) > 100  # the walls were mapped
    # the room's walls lie inside the map frame (poses' extent plus the longest return)
    x0, x1, y0, y1 = plan.extent
    assert x0 <= ROOM[0] and x1 >= ROOM[1] and y0 <= ROOM[2] and y1 >= ROOM[3]
    t, est = read_tum(out / "estimate.tum")
    np.testing.assert_allclose(t, times, atol=1e-6)  # the log's own time base
    assert est.shape == truth.shape
    assert np.max(np.hypot(*(est[:, :2] - truth[:, :2]).T)) < bound_m
    assert np.max(_heading_error_deg(est[:, 2], truth[:, 2])) < bound_deg
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["scans"] == len(times) and metrics["beams"] == 181 and metrics["odometry"] == odometry
    assert sum(metrics["gate_labels"].values()) == len(times) * 181
    assert metrics["distance_m"] == pytest.approx(0.15 * (len(times) - 1), rel=0.1)
    assert metrics["ms_per_scan"]["p95"] >= metrics["ms_per_scan"]["median"] > 0
    assert "reference" not in metrics  # a CARMEN log has no GMapping reference
    config = yaml.safe_load((out / "config.yaml").read_text())
    assert config["odometry"] == odometry and config["grid"]["resolution"] == 0.05


def test_perturbed_motion_input_is_the_documented_noise(synthetic):
    path, _, truth = synthetic
    scans = read_log(path).scans
    u = pose_increments(scans.poses)
    cfg = LogRunConfig(odometry="perturbed", seed=3)
    got = motion_input(scans, cfg)
    want = perturb_increments(u, np.random.default_rng(3), 0.05, 2.0, 0.05, 0.01, 0.2)
    np.testing.assert_array_equal(got.increments[1:], want[1:])
    assert np.all(got.increments[0] == 0.0)
    np.testing.assert_allclose(got.poses, integrate(scans.poses[0], got.increments))
    again = motion_input(scans, LogRunConfig(odometry="perturbed", seed=3))
    np.testing.assert_array_equal(again.increments, got.increments)  # same seed, same noise
    other = motion_input(scans, LogRunConfig(odometry="perturbed", seed=4))
    assert not np.array_equal(other.increments, got.increments)
    exact = motion_input(scans, LogRunConfig(odometry="log"))
    np.testing.assert_allclose(exact.poses, truth, atol=1e-5)
    assert motion_input(scans, LogRunConfig(odometry="none")).increments is None


def test_perturbation_turns_on_the_spot_are_noisy_and_the_systematic_part_is_a_bias():
    rng = np.random.default_rng(7)
    spin = np.tile([0.0, 0.0, math.radians(30.0)], (20000, 1))  # turns on the spot
    got = perturb_increments(spin, rng, 0.05, 2.0, rot_frac=0.1)
    assert np.std(got[:, 2] - spin[:, 2]) == pytest.approx(0.1 * math.radians(30.0), rel=0.03)
    straight = np.tile([1.0, 0.0, 0.0], (20000, 1))
    got = perturb_increments(straight, rng, 0.05, 2.0, scale_error=0.02, drift_deg_per_m=0.5)
    assert np.mean(got[:, 0]) == pytest.approx(1.02, abs=0.002)  # 3 sigma of the mean: 0.0011
    assert np.degrees(np.mean(got[:, 2])) == pytest.approx(0.5, abs=0.05)


def test_grid_frame_covers_the_poses_and_the_longest_return():
    poses = np.array([[-2.0, 1.0, 0.0], [3.0, 4.0, 1.0]])
    ranges = np.array([[1.0, np.nan, 7.5]])
    spec = grid_spec(poses, ranges, resolution=0.1, margin_m=None)
    ox, oy, _ = spec.origin
    h, w = spec.shape
    assert ox <= -2.0 - 7.5 and oy <= 1.0 - 7.5
    assert ox + w * 0.1 >= 3.0 + 7.5 and oy + h * 0.1 >= 4.0 + 7.5
    assert w * 0.1 < 5.0 + 2 * 7.5 + 1.0  # and not much more


def test_align_se2_recovers_a_rigid_motion(rng):
    p = rng.uniform(-5, 5, size=(50, 2))
    th = 0.7
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    q = p @ R.T + np.array([3.0, -1.0])
    np.testing.assert_allclose(align_se2(p, q), [3.0, -1.0, th], atol=1e-12)


def test_prealign_recovers_a_pose_error_beyond_the_mappers_cut_off():
    from mapping.estimation.point_map import PointMap

    angles = np.radians(np.arange(181) - 90.0)
    truth = np.array([3.0, 2.5, 0.4])
    ranges = _scan(truth, angles)
    pts = np.column_stack([ranges * np.cos(angles), ranges * np.sin(angles)])
    c, s = math.cos(truth[2]), math.sin(truth[2])
    world = truth[:2] + pts @ np.array([[c, s], [-s, c]])
    point_map = PointMap((-1.0, 9.0, -1.0, 7.0), 0.05)
    point_map.insert(world)
    guess = truth + np.array([0.25, -0.2, math.radians(4.0)])  # 0.32 m and 4 deg off
    pose, n = prealign(point_map, guess, pts, PrealignConfig(prior_weight=0.0))
    assert n > 150
    assert np.hypot(*(pose[:2] - truth[:2])) < 0.02 and abs(pose[2] - truth[2]) < math.radians(0.3)
    # the pull towards the prediction leaves part of the error, within the mapper's own 0.15 m cut-off
    pulled, _ = prealign(point_map, guess, pts, PrealignConfig(prior_weight=0.1))
    assert 0.02 < np.hypot(*(pulled[:2] - truth[:2])) < 0.15 and abs(pulled[2] - truth[2]) < math.radians(2.0)
    # too few points: the guess is kept
    same, n = prealign(point_map, guess, pts[:5], PrealignConfig())
    assert n == 0 and np.array_equal(same, guess)


def test_mode_defaults_widen_the_motion_noise_without_odometry():
    wide, exact = mode_defaults("none"), mode_defaults("log")
    assert wide.noise.alpha3 > exact.noise.alpha3 and wide.noise.trans_floor > exact.noise.trans_floor
    assert wide.noise.rot_floor > exact.noise.rot_floor


def test_malformed_log_is_one_line_and_exit_2(tmp_path, synthetic, capsys):
    path, _, _ = synthetic
    lines = path.read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith("FLASER"))
    lines[k] = lines[k].replace("FLASER 181", "FLASER 18x")
    bad = tmp_path / "bad.log"
    bad.write_text("\n".join(lines) + "\n")
    assert _run([str(bad), "--out", str(tmp_path / "bad"), "--no-record"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert f"bad.log:{k + 1}:" in err
    # skipped and counted with --lenient
    assert _run([str(bad), "--out", str(tmp_path / "lenient"), "--no-record", "--lenient"]) == 0
    metrics = json.loads((tmp_path / "lenient" / "metrics.json").read_text())
    assert metrics["skipped_lines"] == 1 and metrics["scans"] == len(synthetic[1]) - 1


def test_intel_slice_runs(tmp_path, shared_lidar):
    log = log_head(shared_lidar / "intel.gfs.log", tmp_path / "intel_head.log", 606)  # 25 FLASER scans
    out = tmp_path / "intel"
    assert _run([str(log), "--out", str(out), "--odometry", "perturbed", "--seed", "1", "--no-record"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["scans"] == 25 and metrics["beams"] == 180 and metrics["seed"] == 1
    t, est = read_tum(out / "estimate.tum")
    truth = read_log(log).scans
    np.testing.assert_allclose(t, truth.times)
    # the corrected poses of the log stay within half a metre over these 25 scans
    assert np.max(np.hypot(*(est[:, :2] - truth.poses[:, :2]).T)) < 0.5


def test_intel_slice_without_odometry_follows_the_turns_and_steps(tmp_path, shared_lidar):
    # 110 scans: 12 turns in place of ~30 deg each, then corridors at ~1 m per scan
    log = log_head(shared_lidar / "intel.gfs.log", tmp_path / "intel_110.log", 2300)
    out = tmp_path / "intel_none"
    assert _run([str(log), "--out", str(out), "--odometry", "none", "--no-record"]) == 0
    t, est = read_tum(out / "estimate.tum")
    ref = read_log(log).scans  # GMapping's poses, for scoring only
    assert len(t) == 110
    # the heading never strays by more than 3 deg (the previous heading search lost 10-28 deg per turn)
    assert np.max(_heading_error_deg(est[:, 2], ref.poses[:, 2])) < 3.0
    # the steps between scans, against GMapping's (scan 1 is left out: GMapping's first correction)
    err = np.hypot(*(pose_increments(ref.poses)[2:, :2] - pose_increments(est)[2:, :2]).T)
    assert np.median(err) < 0.05 and np.percentile(err, 90) < 0.1 and np.max(err) < 0.5


def test_csail_slice_compares_with_the_gmapping_reference(tmp_path, shared_lidar):
    log = log_head(shared_lidar / "csail.corrected.gfs", tmp_path / "csail_head.gfs", 490)
    n = len(read_log(log).scans)
    out = tmp_path / "csail"
    assert _run([str(log), "--out", str(out), "--odometry", "log", "--no-record"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["scans"] == n and metrics["format"] == "gfs"
    ref = metrics["reference"]
    assert ref["estimate"]["count"] == n - 1  # the last scan's SM_UPDATE lies beyond the slice
    assert 0.0 <= ref["estimate"]["mean_m"] <= ref["estimate"]["max_m"] < 1.0
    assert (out / "reference.tum").is_file() and (out / "odometry.tum").is_file()


def test_prealign_search_recovers_a_large_heading_and_step_error():
    from mapping.estimation.point_map import PointMap

    angles = np.radians(np.arange(181) - 90.0)
    truth = np.array([3.0, 2.5, 0.4])
    ranges = _scan(truth, angles)
    pts = np.column_stack([ranges * np.cos(angles), ranges * np.sin(angles)])
    c, s = math.cos(truth[2]), math.sin(truth[2])
    point_map = PointMap((-1.0, 9.0, -1.0, 7.0), 0.05)
    point_map.insert(truth[:2] + pts @ np.array([[c, s], [-s, c]]))
    # a prediction 0.7 m short and 30 deg off, as constant velocity gives after a turn
    guess = truth + np.array([-0.7 * c, -0.7 * s, math.radians(-30.0)])
    plain, _ = prealign(point_map, guess, pts, PrealignConfig(prior_weight=0.0))
    assert np.hypot(*(plain[:2] - truth[:2])) > 0.1 or abs(plain[2] - truth[2]) > math.radians(2.0)
    search = PrealignConfig(
        prior_weight=0.0,
        headings_deg=(-30.0, -15.0, 0.0, 15.0, 30.0),
        forward_m=(0.0, 0.5, 1.0),
        search_iterations=3,
    )
    pose, n = prealign(point_map, guess, pts, search)
    assert n > 150
    assert np.hypot(*(pose[:2] - truth[:2])) < 0.02 and abs(pose[2] - truth[2]) < math.radians(0.3)
    with pytest.raises(ConfigError, match="forward_m"):
        PrealignConfig(forward_m=())


def _config(argv: list[str]) -> LogRunConfig:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return build_config(parser.parse_args(["x.log", *argv]))


def test_sparse_scans_drop_the_gate_and_the_pull_unless_chosen(tmp_path):
    sparse, dense = np.arange(5) * 3.35, np.arange(5) * 0.86
    cfg = _config(["--odometry", "perturbed"])
    assert cfg.mapper.gate.name == "adaptive" and cfg.prealign.prior_weight == pytest.approx(0.1)
    out = sparse_log(cfg, sparse)
    assert out.mapper.gate.name == "none" and out.prealign.prior_weight == 0.0
    assert out.mapper.noise == cfg.mapper.noise and out.prealign.point_to_line_m == pytest.approx(0.12)
    assert cfg.prealign.point_to_line_m == 0.0 and out.prealign.enabled
    assert not sparse_log(_config(["--no-prealign"]), sparse).prealign.enabled
    # without odometry: constant velocity, a correlative search on a local map of 20 scans
    blind = sparse_log(_config(["--odometry", "none"]), sparse)
    assert blind.velocity_factor == pytest.approx(1.0) and blind.prealign.correlative.enabled
    assert blind.prealign.local_scans == 20 and blind.prealign.prior_weight == 0.0
    assert not cfg.prealign.correlative.enabled and cfg.prealign.local_scans == 0
    assert sparse_log(_config(["--odometry", "none"]), dense).velocity_factor == 1.0
    kept = sparse_log(cfg, dense)
    assert kept.mapper.gate.name == "adaptive" and kept.prealign.prior_weight == pytest.approx(0.1)
    # a gate or a pull chosen on the command line or in the config file is kept
    assert sparse_log(_config(["--gate", "adaptive"]), sparse).mapper.gate.name == "adaptive"
    yml = tmp_path / "c.yaml"
    yml.write_text("prealign:\n  prior_weight: 0.05\nmapper:\n  gate:\n    name: euclidean\n")
    chosen = sparse_log(_config(["--config", str(yml)]), sparse)
    assert chosen.mapper.gate.name == "euclidean" and chosen.prealign.prior_weight == pytest.approx(0.05)
    with pytest.raises(ConfigError, match="sparse_gate"):
        LogRunConfig(sparse_gate="nope")


def test_float32_scans_move_the_intel_estimate_by_under_a_centimetre(shared_lidar):
    # issue 12/14: a LaserScan stores ranges and the beam layout as float32; over the first 120
    # Intel scans that rounding moved the estimate by 2.6 cm when an early stop or a hard cut-off
    # flipped (2.3 mm with smooth weights and fixed iterations)
    from dataclasses import replace

    from mapping.config import log_run_config
    from mapping.log_mapping import map_log
    from mapping.outputs.recorder import NullRecorder

    lidar_log = read_log(shared_lidar / "intel.gfs.log")
    s = lidar_log.scans
    n = 120
    s = replace(s, times=s.times[:n], ranges=s.ranges[:n], poses=s.poses[:n], odom_poses=s.odom_poses[:n])
    config = sparse_log(log_run_config("log", backend="filter"), s.times)
    step = np.float32(s.angles[1] - s.angles[0])
    as_bag = replace(
        s,
        ranges=s.ranges.astype(np.float32).astype(np.float64),
        angles=float(np.float32(s.angles[0])) + float(step) * np.arange(s.angles.shape[0], dtype=np.float64),
    )
    poses = [
        map_log(replace(lidar_log, scans=scans), config, NullRecorder(), "intel").result.poses for scans in (s, as_bag)
    ]
    assert np.max(np.abs(as_bag.angles - s.angles)) > 1e-8  # the layout did change
    assert np.max(np.hypot(*(poses[0][:, :2] - poses[1][:, :2]).T)) < 0.01


MAP_LOG_PROBE = """
import sys
from mapping.cli import main
code = main(["map-log", sys.argv[1], "--out", sys.argv[2], "--odometry", "none", "--no-record", "-q"])
print(code, *sorted(m for m in ("scipy.linalg", "scipy.spatial") if m in sys.modules))
"""


def test_map_log_runs_lidar_slam_without_scipy_linalg(tmp_path, synthetic):
    # numba's BLAS probe is answered from the installed packages (mapping.core.numba_setup): no kernel of
    # the run calls BLAS or LAPACK, so the 27 MB of scipy.linalg stay out of the process
    import subprocess
    import sys

    path, _, _ = synthetic
    run = subprocess.run(
        [sys.executable, "-c", MAP_LOG_PROBE, str(path), str(tmp_path / "out")], capture_output=True, text=True
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.split()[-1:] == ["0"], run.stdout
