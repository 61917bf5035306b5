"""The benchmark suite: the quick run's JSON, the generated plan and the target verdicts (no timing thresholds)."""

from __future__ import annotations

import json
import math

import numpy as np
from scipy import ndimage

from floorplans.floorplan import FREE
from mapping.benchmarks.common import spread
from mapping.benchmarks.raycast import grid_plan
from mapping.benchmarks.report import TARGETS, targets
from mapping.cli import script_main

HEADLINE = (
    "raycast_mrays_per_s",
    "raycast_mover_mrays_per_s",
    "raycast_over_open3d",
    "open3d_mrays_per_s",
    "mapper_ms_per_scan_360",
    "mapper_ms_per_scan_1080",
    "ours_ate_m",
    "kiss_icp_ate_m",
    "ours_ms_per_frame",
    "kiss_icp_ms_per_frame",
    "ukf_slam_step_ms_conventional",
    "ukf_slam_step_ms_proposed",
    "map_floorplan_wall_s",
    "map_floorplan_peak_mb",
)


def test_quick_run_writes_every_figure_as_a_positive_finite_number(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert script_main("mapping.commands.bench", ["--quick", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    for key in HEADLINE:
        for name in (key, f"{key}_min", f"{key}_max"):
            value = data[name]
            assert isinstance(value, (int, float)) and math.isfinite(value) and value > 0, (name, value)
        assert data[f"{key}_min"] <= data[key] <= data[f"{key}_max"], key
    # the machine description
    assert data["machine"]["cores"] >= 1
    assert data["machine"]["cpu"] and data["machine"]["python"] and data["machine"]["numpy"] == np.__version__
    # one verdict per target, and the ratio is the value over the bound
    assert len(data["targets"]) == len(TARGETS)
    for t in data["targets"]:
        assert t["ratio"] == t["value"] / t["bound"]
    # the KISS-ICP voxel sweep includes the headline voxel size with the headline ATE
    sweep = {r["voxel_size_m"]: r["ate_m"] for r in data["kiss_icp"]["360_mover"]["voxel_sweep"]}
    assert sweep[0.05] == data["kiss_icp_ate_m"] and data["kiss_icp_best_ate_m"] == min(sweep.values())
    # the 1000 x 1000 plan and the lab, both beam counts, static and with movers
    cases = {(r["plan"], r["beams"], r["kind"]) for r in data["raycast"]}
    assert cases == {(p, b, k) for p in ("lab", "grid1000") for b in (360, 1080) for k in ("static", "movers")}
    # open3d casts the same rays against the extruded walls and finds the same ranges
    assert data["raycast_open3d_agree"] > 0.999 and data["raycast_open3d_agree_lab"] > 0.999
    printed = capsys.readouterr().out
    assert printed.count("PASS") + printed.count("MISS") >= len(TARGETS)


def test_grid_plan_is_deterministic_and_connected():
    a, b, c = grid_plan(300, seed=3), grid_plan(300, seed=3), grid_plan(300, seed=4)
    assert a.occupancy.shape == (300, 300) and a.resolution == 0.05
    assert np.array_equal(a.occupancy, b.occupancy)
    assert not np.array_equal(a.occupancy, c.occupancy)
    # the outer wall is closed and every room is reachable through the doorways
    occ = a.occupied
    assert occ[0].all() and occ[-1].all() and occ[:, 0].all() and occ[:, -1].all()
    _, n = ndimage.label(a.occupancy == FREE)
    assert n == 1


def test_spread_and_target_verdicts():
    assert spread([3.0, 1.0, 2.0]) == {"median": 2.0, "min": 1.0, "max": 3.0, "n": 3}
    flat = {
        "raycast_mrays_per_s": 12.0,  # at least 10: pass
        "raycast_mrays_per_s_all_cores_free": 8.0,  # miss
        "mapper_ms_per_scan_360": 1.5,  # at most 1: miss
        "mapper_cpu_ms_per_scan_360": 0.9,
        "ours_over_kiss_ate": 0.5,
        "ours_over_kiss_ms": 1.2,
        "ours_over_kiss_cpu_ms": 0.8,
        "ours_over_kiss_best_ate": 2.0,
        "ours_over_kiss_best_ms": 0.5,  # exactly the bound 0.5: pass
        "ours_over_kiss_best_cpu_ms": 1.5,
        "raycast_over_open3d": 1.3,  # at least 1.2: pass
        "raycast_over_open3d_cpu": 1.1,
        "map_floorplan_wall_s": 3.0,  # at most 4 s: pass
        "map_floorplan_cpu_s": 5.0,
        "ukf_slam_step_ms_conventional": 0.05,  # exactly the bound: pass
        "ukf_slam_cpu_ms_per_step_conventional": 0.04,
        "ukf_slam_step_ms_proposed": 0.06,
        "ukf_slam_cpu_ms_per_step_proposed": 0.03,
    }
    rows = targets(flat)
    assert [r["pass"] for r in rows] == [True, False, True, False, False, True, True, True, True, False]
    assert [r["cpu_pass"] for r in rows] == [False, True, True, True, False, False, False, False, True, True]
    assert rows[1]["ratio"] == 1.5 and rows[0]["ratio"] == 1.2


def test_extruded_mesh_has_two_triangles_per_exposed_cell_side():
    from floorplans.floorplan import OCCUPIED, Floorplan
    from mapping.benchmarks.raycast import extruded_mesh

    occ = np.full((5, 6), FREE, dtype=np.int8)
    occ[2, 2] = OCCUPIED  # a lone cell: 4 sides
    occ[1, 4] = occ[2, 4] = OCCUPIED  # two stacked cells: 6 exposed sides (the shared one is inside)
    plan = Floorplan(occupancy=occ, resolution=0.5, origin=(1.0, -2.0, 0.0), name="t")
    vertices, triangles = extruded_mesh(plan, height=1.0)
    assert triangles.shape == (2 * 10, 3) and vertices.shape == (4 * 10, 3)
    # the lone cell spans x in [2, 2.5], y in [-1, -0.5]: its sides' vertices lie on that square
    xy = vertices[:, :2]
    on_lone = (np.isclose(xy[:, 0], 2.0) | np.isclose(xy[:, 0], 2.5)) & (xy[:, 1] >= -1.0) & (xy[:, 1] <= -0.5)
    assert on_lone.sum() >= 16 and set(np.unique(vertices[:, 2])) == {-1.0, 1.0}


def test_a_child_s_peak_memory_is_its_own_not_the_benchmark_s(tmp_path):
    import sys

    from mapping.benchmarks.runs import _timed_child

    ballast = np.ones(50_000_000)  # 400 MB in this process
    wall, peak_mb, cpu_s, code = _timed_child([sys.executable, "-c", "import sys; sys.exit(3)"], tmp_path / "c.log")
    assert ballast[-1] == 1.0
    assert code == 3 and wall > 0.0 and cpu_s > 0.0
    assert peak_mb < 100.0  # a bare interpreter: tens of MB, not this process's 400+
