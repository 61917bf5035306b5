"""Tests of mapping.estimation.mapper: a short simulated run stays close to the truth; stage bookkeeping."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt

from floorplans.loader import load_floorplan
from mapping.core.errors import ConfigError, DataFormatError
from mapping.estimation.gate import MOVING, NO_RETURN, STATIC, GateConfig
from mapping.estimation.mapper import GridSpec, Mapper, MapperConfig
from mapping.estimation.scan_filter import ScanFilterConfig
from mapping.evaluation.trajectory_metrics import ate_rmse
from sim_lidar.run import SimulationConfig, simulate

pytestmark = pytest.mark.simd  # re-run with numpy's AVX-512 paths off (scripts/run_tests.sh)


@pytest.fixture(scope="module")
def lab_run():
    plan = load_floorplan("lab")
    cfg = SimulationConfig.from_dict({"trajectory": {"distance_m": 12.0}, "seed": 3})
    return plan, cfg, simulate(plan, cfg)


def _map(plan, cfg, run, gate):
    mapper = Mapper(MapperConfig(gate=GateConfig(name=gate)), plan, run.poses[0])
    est, labels = [], []
    for k in range(run.poses.shape[0]):
        res = mapper.step(run.ranges[k], run.angles, run.odometry[k], run.compass[k])
        est.append(res.pose)
        labels.append(res.labels)
    return mapper, np.array(est), np.array(labels)


@pytest.mark.parametrize("gate", ["euclidean", "adaptive"])
def test_short_simulated_run_stays_close_to_truth(lab_run, gate):
    plan, cfg, run = lab_run
    mapper, est, labels = _map(plan, cfg, run, gate)
    # 12 m of driving with one mover: the estimate stays within 3 cm (odometry alone drifts ~10x more)
    assert ate_rmse(est, run.poses) < 0.03
    assert np.hypot(*(est[-1, :2] - run.poses[-1, :2])) < 0.05
    # the static point map lies on the plan's walls: 95 % within 10 cm of an occupied cell
    pts = mapper.static_points()
    dist_cells = distance_transform_edt(~plan.occupied)
    ix = np.floor((pts[:, 0] - plan.origin[0]) / plan.resolution).astype(int)
    iy = np.floor((pts[:, 1] - plan.origin[1]) / plan.resolution).astype(int)
    ok = (ix >= 0) & (iy >= 0) & (ix < plan.width) & (iy < plan.height)
    near = dist_cells[iy[ok], ix[ok]] * plan.resolution <= 0.10
    assert near.mean() > 0.95
    # the occupancy grid's walls lie on the plan's walls (within one cell: a wall's surface is a
    # cell boundary, and half of its noisy returns fall in the free cell in front)
    occ = mapper.occupancy_grid().to_trinary() == 100
    assert np.count_nonzero(occ & (dist_cells <= 1.0)) > 0.95 * np.count_nonzero(occ)
    # labels: no-return beams are NO_RETURN, and most static beams are not flagged
    assert np.all(labels[np.isnan(run.ranges)] == NO_RETURN)
    assert (labels[run.labels == 0] == MOVING).mean() < 0.05


def test_gate_none_uses_every_point_and_first_scan_is_the_start(lab_run):
    plan, _, run = lab_run
    mapper = Mapper(MapperConfig(gate=GateConfig(name="none")), plan, run.poses[0])
    res0 = mapper.step(run.ranges[0], run.angles, run.odometry[0], run.compass[0])
    np.testing.assert_array_equal(res0.pose, run.poses[0])
    assert np.all(res0.labels[np.isfinite(run.ranges[0])] == STATIC)
    res1 = mapper.step(run.ranges[1], run.angles, run.odometry[1], run.compass[1])
    assert not np.any(res1.labels == MOVING)
    assert res1.total_ms >= res1.gate_ms + res1.update_ms + res1.occupancy_ms - 1e-9
    # the update is offered max_points of them (MapperConfig), evenly spread, and nearly all have a
    # positive weight (points_used); with max_points 0 it is offered all
    assert 0.9 * 90 < res1.points_used <= MapperConfig().filter.max_points == 90
    every = Mapper(
        MapperConfig(gate=GateConfig(name="none"), filter=ScanFilterConfig(max_points=0)), plan, run.poses[0]
    )
    every.step(run.ranges[0], run.angles, run.odometry[0], run.compass[0])
    assert every.step(run.ranges[1], run.angles, run.odometry[1], run.compass[1]).points_used > 300


def test_grid_spec_and_input_errors():
    mapper = Mapper(MapperConfig(), GridSpec(shape=(40, 60), resolution=0.1, origin=(-3.0, -2.0, 0.0)), [0, 0, 0])
    assert mapper.occupancy_grid().shape == (40, 60)
    with pytest.raises(DataFormatError):
        mapper.step(np.ones(10), np.zeros(9), np.zeros(3))
    with pytest.raises(ConfigError):
        Mapper(MapperConfig(), "lab", [0, 0, 0])
    with pytest.raises(ConfigError):
        MapperConfig(prune_every=-1)
    with pytest.raises(ConfigError):
        MapperConfig(free_space_stride=0)


def test_last_bit_and_float32_ranges_move_the_estimate_by_less_than_its_error(lab_run):
    """1e-9 m on every range moves the poses by about as much (no step function flips: fixed passes,
    smooth weights); float32 ranges (errors up to 4e-7 m) by less than a tenth of the ATE."""
    plan, cfg, run = lab_run
    _, est, _ = _map(plan, cfg, run, "adaptive")
    ate = ate_rmse(est, run.poses)
    for ranges, bound in ((run.ranges + 1e-9, 1e-7), (run.ranges.astype(np.float32).astype(np.float64), 0.1 * ate)):
        _, other, _ = _map(plan, cfg, dataclasses.replace(run, ranges=ranges), "adaptive")
        assert np.hypot(*(other[:, :2] - est[:, :2]).T).max() < bound


def test_evaluate_gates_summary_on_a_short_run(tmp_path):
    from mapping.cli import script_main

    out = tmp_path / "gates.json"
    code = script_main(
        "mapping.commands.evaluate_gates",
        ["lab", "--seeds", "1", "--distance", "5", "--workers", "1", "--json", str(out)],
    )
    assert code == 0
    summary = json.loads(out.read_text())
    assert set(summary) == {"none", "euclidean", "adaptive"}
    for gate, e in summary.items():
        assert 0.0 <= e["ate_rmse_m_mean"] <= e["ate_rmse_m_max"] < 0.05
        assert 0.0 <= e["false_positive_rate"] <= 1.0
        assert e["ms_per_scan_median"] > 0.0
        assert isinstance(e["beats_none_in_all_seeds"], bool)
        if gate == "none":
            assert e["recall"] == 0.0 and e["beats_none_in_all_seeds"] is False
