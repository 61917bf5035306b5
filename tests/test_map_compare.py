"""Map comparison metrics, registration, the comparison image and the ``compare`` command."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy import ndimage

from floorplans.floorplan import FREE, OCCUPIED, UNKNOWN, Floorplan
from mapping.cli import main
from mapping.core.errors import ConfigError, DataFormatError
from mapping.evaluation.map_compare import LEGEND, compare_maps, comparison_image
from mapping.outputs.export import write_map
from tests.conftest import REPO, box_world, with_unknown_border

INTERIOR = next(name for name in LEGEND if name.startswith("wall interior"))

BOXES = ((30, 20, 40, 30), (55, 35, 60, 50))


@pytest.fixture
def plan() -> Floorplan:
    return with_unknown_border(box_world(width=100, height=80, boxes=BOXES), 10)


def edited(plan: Floorplan, occupancy: np.ndarray, **kw) -> Floorplan:
    return Floorplan(occupancy, kw.get("resolution", plan.resolution), kw.get("origin", plan.origin), name="edited")


def test_map_against_itself_is_perfect(plan):
    r = compare_maps(plan, plan)
    assert r.precision == r.recall == r.f1 == r.coverage == r.iou == 1.0
    assert r.ghost_cells == 0 and r.unexplored_fraction == 0.0
    assert r.chamfer_mean_m == 0.0 and r.chamfer_p95_m == 0.0
    assert r.constructed_wall_cells == r.true_wall_cells == int(plan.occupied.sum())
    json.dumps(r.to_dict(), allow_nan=False)


def test_blob_in_free_space_counts_as_ghost(plan):
    occ = plan.occupancy.copy()
    occ[50:54, 30:34] = OCCUPIED  # 16 cells, 6+ cells from any wall
    r = compare_maps(edited(plan, occ), plan)
    n = int(plan.occupied.sum())
    assert r.ghost_cells == 16 and r.ghost_area_m2 == pytest.approx(16 * 0.05**2)
    assert r.precision == pytest.approx(n / (n + 16))
    assert r.recall == 1.0 and r.coverage == 1.0
    assert r.iou == pytest.approx(n / (n + 16))
    # a wall blurred by one cell is not a ghost
    blurred = plan.occupancy.copy()
    blurred[30:40, 50] = OCCUPIED  # box 1 spans ix 40..49 and iy 30..39 (with the 10-cell border)
    r2 = compare_maps(edited(plan, blurred), plan)
    assert r2.ghost_cells == 0 and r2.precision == 1.0


def test_unexplored_and_observed(plan):
    occ = plan.occupancy.copy()
    hole = (slice(40, 60), slice(20, 40))
    assert (occ[hole] == FREE).all()
    occ[hole] = UNKNOWN
    right = np.zeros(occ.shape, dtype=bool)
    right[:, 70:] = True
    occ[right & plan.occupied] = UNKNOWN  # the constructed map never saw the walls of the right part
    c = edited(plan, occ)
    r = compare_maps(c, plan)
    assert r.unexplored_fraction == pytest.approx(400 / plan.free.sum())
    assert r.coverage < 0.9 and r.recall == r.coverage and r.precision == 1.0
    r_obs = compare_maps(c, plan, observed=~right)
    assert r_obs.recall == 1.0 and r_obs.coverage == pytest.approx(r.coverage)
    assert r_obs.f1 == 1.0
    with pytest.raises(DataFormatError, match="observed"):
        compare_maps(c, plan, observed=np.ones((3, 3), bool))


def test_different_resolutions_resample(plan):
    fine = edited(plan, np.repeat(np.repeat(plan.occupancy, 2, axis=0), 2, axis=1), resolution=0.025)
    r = compare_maps(fine, plan)
    assert r.f1 == 1.0 and r.ghost_cells == 0 and r.iou == 1.0 and r.unexplored_fraction == 0.0
    r_back = compare_maps(plan, fine)
    assert r_back.f1 == 1.0 and r_back.ghost_cells == 0 and r_back.iou == 1.0
    assert r_back.chamfer_mean_m < 0.02


def test_align_recovers_a_shift(plan):
    shift = (4, 3)  # cells in x, y
    occ = np.full_like(plan.occupancy, UNKNOWN)
    occ[shift[1] :, shift[0] :] = plan.occupancy[: -shift[1], : -shift[0]]
    shifted = edited(plan, occ)
    raw = compare_maps(shifted, plan)
    assert raw.f1 < 0.6 and raw.ghost_cells > 0
    r = compare_maps(shifted, plan, align=True)
    dx, dy, dtheta = r.transform
    res = plan.resolution
    assert abs(dx + shift[0] * res) < res and abs(dy + shift[1] * res) < res
    assert abs(dtheta) < math.radians(1.0)
    assert r.f1 > 0.99 and r.ghost_cells == 0 and r.aligned
    assert r.icp_fitness > 0.95 and r.icp_rmse_m < res
    img = comparison_image(shifted, plan, transform=r.transform)
    assert (img == LEGEND["ghost (constructed wall in true free space, beyond tolerance)"]).all(axis=2).sum() == 0


def test_align_recovers_a_small_rotation():
    base = with_unknown_border(box_world(width=120, height=90, boxes=BOXES), 15)
    theta = math.radians(4.0)
    c, s = math.cos(theta), math.sin(theta)
    # rotate the wall points about the map centre and rasterise them onto the same grid
    pts = base.cell_to_world(np.argwhere(base.occupied)[:, ::-1])
    centre = np.array([base.extent[0] + base.extent[1], base.extent[2] + base.extent[3]]) / 2
    rot = (pts - centre) @ np.array([[c, s], [-s, c]]) + centre
    occ = np.full_like(base.occupancy, UNKNOWN)
    ij = base.world_to_cell(rot)
    occ[ij[:, 1], ij[:, 0]] = OCCUPIED
    rotated = Floorplan(occ, base.resolution, base.origin)
    r = compare_maps(rotated, base, align=True)
    assert r.transform[2] == pytest.approx(-theta, abs=math.radians(0.5))
    assert r.precision > 0.98 and r.coverage > 0.95


def test_comparison_image_colours(plan):
    occ = plan.occupancy.copy()
    occ[50:54, 30:34] = OCCUPIED  # ghost
    occ[10:12, 10:110] = FREE  # bottom outer wall missing
    occ[40:60, 60:80] = UNKNOWN  # unexplored free space (inside the room, away from the boxes)
    img = comparison_image(edited(plan, occ), plan)
    H = plan.height
    assert img.shape == (H, plan.width, 3) and img.dtype == np.uint8

    def at(ix, iy):  # image rows run top-down
        return tuple(img[H - 1 - iy, ix].tolist())

    assert at(31, 51) == LEGEND["ghost (constructed wall in true free space, beyond tolerance)"]
    assert at(50, 10) == LEGEND["missed wall (true wall, no constructed wall within tolerance)"]
    assert at(10, 40) == LEGEND["matched wall (within tolerance of both maps)"]
    assert at(70, 50) == LEGEND["true free space, unknown in the constructed map"]
    assert at(25, 60) == LEGEND["true free space, free in the constructed map"]
    assert at(2, 2) == LEGEND["outside the true map (true unknown)"]


def test_bad_tolerance(plan):
    with pytest.raises(ConfigError, match="tolerance"):
        compare_maps(plan, plan, tolerance_cells=-1)


def test_cli_compare_writes_json_and_image(plan, tmp_path, capsys):
    occ = plan.occupancy.copy()
    occ[50:54, 30:34] = OCCUPIED
    write_map(tmp_path / "built", edited(plan, occ))
    write_map(tmp_path / "true", plan)
    np.save(tmp_path / "obs.npy", np.ones(plan.occupancy.shape, bool))
    out_json, out_png = tmp_path / "m.json", tmp_path / "m.png"
    code = main(
        [
            "compare",
            str(tmp_path / "built.yaml"),
            str(tmp_path / "true.yaml"),
            "--observed",
            str(tmp_path / "obs.npy"),
            "--json",
            str(out_json),
            "--image",
            str(out_png),
        ]
    )
    assert code == 0
    metrics = json.loads(out_json.read_text())
    assert metrics["ghost_cells"] == 16 and metrics["recall"] == 1.0
    stdout = capsys.readouterr().out
    assert "ghost cells" in stdout and "16" in stdout and str(out_png) in stdout
    from PIL import Image

    assert np.asarray(Image.open(out_png)).shape == (plan.height, plan.width, 3)


def test_cli_missing_file_is_one_line_exit_2(tmp_path, capsys):
    code = main(["compare", str(tmp_path / "nope.yaml"), "lab"])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "nope.yaml" in err
    write_map(tmp_path / "true", box_world())
    code = main(["compare", str(tmp_path / "true.yaml"), str(tmp_path / "true.yaml"), "--observed", "missing.npy"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "missing.npy" in err


def test_script_wrapper_missing_file(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "compare_maps.py"), str(tmp_path / "nope.pgm"), "lab"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "nope.pgm" in proc.stderr


def test_axis_aligned_resampling_matches_the_general_path(plan):
    from mapping.evaluation.map_compare import _resample

    fine = np.repeat(np.repeat(plan.occupancy, 2, axis=0), 2, axis=1)
    other = Floorplan(fine[5:, 3:], 0.025, (plan.origin[0] + 0.088, plan.origin[1] + 0.138, 0.0))
    fast, pts_fast = _resample(other, plan, (0.031, -0.047, 0.0))
    slow, pts_slow = _resample(other, plan, (0.031, -0.047, 1e-12))
    np.testing.assert_array_equal(fast, slow)
    np.testing.assert_allclose(pts_fast, pts_slow, atol=1e-9)
    assert (fast == UNKNOWN).any() and (fast == OCCUPIED).any() and (fast == FREE).any()


def test_empty_constructed_map(plan):
    empty = edited(plan, np.full_like(plan.occupancy, UNKNOWN))
    r = compare_maps(empty, plan)
    assert r.f1 == 0.0 and r.precision == 0.0 and r.coverage == 0.0 and r.ghost_cells == 0
    assert r.unexplored_fraction == 1.0 and r.constructed_wall_cells == 0
    d = r.to_dict()
    assert d["chamfer_mean_m"] is None and d["notes"]
    json.dumps(d, allow_nan=False)
    img = comparison_image(empty, plan)[::-1]
    missed = (img == LEGEND["missed wall (true wall, no constructed wall within tolerance)"]).all(axis=2)
    interior = (img == LEGEND[INTERIOR]).all(axis=2)
    # every true wall cell is missed or, deeper than tolerance + 1 cells from free space, interior
    assert (missed | interior)[plan.occupied].all() and not (missed | interior)[~plan.occupied].any()
    depth = ndimage.distance_transform_edt(~plan.free)
    np.testing.assert_array_equal(interior, plan.occupied & (depth > 3.0))
    assert interior.any() and missed.any()


def test_solid_block_interior_is_not_missed_when_its_surface_is_mapped(plan):
    """A lidar sees only the surface of a solid obstacle: its inside is "interior", never "missed"."""
    occ = plan.occupancy.copy()
    solid = plan.occupied & (ndimage.distance_transform_edt(~plan.free) > 1.0)
    occ[solid] = FREE  # the constructed map has only the one-cell surface of every wall
    img = comparison_image(edited(plan, occ), plan, tolerance_cells=1)[::-1]
    missed = (img == LEGEND["missed wall (true wall, no constructed wall within tolerance)"]).all(axis=2)
    interior = (img == LEGEND[INTERIOR]).all(axis=2)
    assert not missed.any()
    deep = plan.occupied & (ndimage.distance_transform_edt(~plan.free) > 2.0)
    assert deep.any() and interior[deep].all()
