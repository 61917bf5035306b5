"""Map, point-cloud and trajectory exports round-trip through their readers."""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d
import pytest
import yaml
from PIL import Image

from floorplans.floorplan import FREE, OCCUPIED, UNKNOWN
from floorplans.loader import load_floorplan
from mapping.core.errors import DataFormatError, OutputError
from mapping.estimation.occupancy import OccupancyGrid
from mapping.outputs.export import (
    map_image,
    read_tum,
    write_map,
    write_map_png,
    write_point_cloud,
    write_tum,
)
from tests.conftest import box_world, with_unknown_border


def scanned_grid() -> OccupancyGrid:
    plan = box_world(origin=(-1.25, 0.5, 0.0))
    grid = OccupancyGrid.like(plan)
    angles = np.linspace(-math.pi, math.pi, 90, endpoint=False)
    pose = np.array([0.75, 2.0, 0.0])
    ranges = np.where(np.abs(angles) < 1.0, 1.2, 0.8)
    for _ in range(4):
        grid.update(pose, ranges, angles, np.ones_like(angles, dtype=bool))
    return grid


def test_map_server_round_trip_of_a_grid(tmp_path):
    grid = scanned_grid()
    pgm, yml = write_map(tmp_path / "built", grid)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["built.pgm", "built.yaml"]  # no temp files left
    meta = yaml.safe_load(yml.read_text())
    assert meta["image"] == "built.pgm" and meta["mode"] == "trinary"
    assert meta["occupied_thresh"] == 0.65 and meta["free_thresh"] == 0.196
    back = load_floorplan(yml)
    expected = grid.to_trinary()
    assert {FREE, OCCUPIED, UNKNOWN} <= set(np.unique(expected).tolist())
    np.testing.assert_array_equal(back.occupancy, expected)
    assert back.origin == pytest.approx(grid.origin) and back.resolution == grid.resolution
    # the PGM alone (no YAML beside it) is read as a grey map with the same cells
    alone = tmp_path / "alone"
    alone.mkdir()
    (alone / "built.pgm").write_bytes(pgm.read_bytes())
    np.testing.assert_array_equal(load_floorplan(alone / "built.pgm").occupancy, expected)


def test_map_server_round_trip_of_a_floorplan(tmp_path):
    plan = with_unknown_border(box_world(origin=(2.0, -3.0, 0.0)), 4)
    _, yml = write_map(tmp_path / "plan", plan)
    back = load_floorplan(yml)
    np.testing.assert_array_equal(back.occupancy, plan.occupancy)
    assert back.origin == pytest.approx(plan.origin)


def test_png_shows_probability_and_trinary(tmp_path):
    grid = scanned_grid()
    path = write_map_png(tmp_path / "map.png", grid)
    img = np.asarray(Image.open(path))
    assert img.shape == grid.shape and img.dtype == np.uint8
    np.testing.assert_array_equal(img, map_image(grid))
    p = grid.probability()[::-1]
    np.testing.assert_array_equal(img, np.rint(255 * (1 - p)).astype(np.uint8))
    assert img[p == 0.5].min() == img[p == 0.5].max() == 128
    tri = np.asarray(Image.open(write_map_png(tmp_path / "tri.png", grid, probability=False)))
    assert set(np.unique(tri).tolist()) == {0, 205, 254}
    np.testing.assert_array_equal(tri == 0, (grid.to_trinary() == OCCUPIED)[::-1])


def test_point_cloud_round_trip(tmp_path, rng):
    pts = rng.uniform(-5.0, 5.0, size=(200, 2))
    colors = rng.integers(0, 256, size=(200, 3)).astype(np.uint8)
    path = write_point_cloud(tmp_path / "walls.ply", pts, colors)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["walls.ply"]
    cloud = o3d.io.read_point_cloud(str(path))
    xyz = np.asarray(cloud.points)
    np.testing.assert_allclose(xyz[:, :2], pts, rtol=0, atol=1e-12)
    assert not xyz[:, 2].any()
    np.testing.assert_allclose(np.asarray(cloud.colors), colors / 255.0, atol=0.5 / 255)
    pts3 = rng.normal(size=(50, 3))
    back = np.asarray(o3d.io.read_point_cloud(str(write_point_cloud(tmp_path / "p3.ply", pts3))).points)
    np.testing.assert_allclose(back, pts3, atol=1e-12)
    empty = write_point_cloud(tmp_path / "empty.ply", np.zeros((0, 2)))  # an empty map is still an output
    assert empty.read_bytes().startswith(b"ply\n") and len(o3d.io.read_point_cloud(str(empty)).points) == 0
    with pytest.raises(OutputError, match=r"\.ply"):
        write_point_cloud(tmp_path / "walls.xyz", pts)
    with pytest.raises(OutputError):
        write_point_cloud(tmp_path / "bad.ply", np.zeros((4, 5)))


def test_tum_round_trip(tmp_path, rng):
    T = 50
    times = 1000.0 + np.cumsum(rng.uniform(0.05, 0.2, T))
    poses = np.column_stack([rng.normal(size=T), rng.normal(size=T), rng.uniform(-math.pi, math.pi, T)])
    poses[0, 2] = math.pi  # the boundary reads back as +pi, not -pi
    path = write_tum(tmp_path / "traj.tum", times, poses)
    lines = path.read_text().splitlines()
    assert lines[0].startswith("#") and len(lines) == T + 1
    fields = np.array([line.split() for line in lines[1:]], dtype=float)
    assert fields.shape == (T, 8)
    assert not fields[:, [3, 4, 5]].any()  # tz, qx, qy are zero
    np.testing.assert_allclose(np.hypot(fields[:, 6], fields[:, 7]), 1.0, atol=1e-8)
    t_back, x_back = read_tum(path)
    np.testing.assert_allclose(t_back, times, atol=1e-9)
    np.testing.assert_allclose(x_back[:, :2], poses[:, :2], atol=1e-9)
    np.testing.assert_allclose(x_back[:, 2], poses[:, 2], atol=1e-8)
    assert x_back[0, 2] == pytest.approx(math.pi)


def test_tum_reader_rejects_bad_lines(tmp_path):
    bad = tmp_path / "bad.tum"
    bad.write_text("# header\n0 1 2 0 0 0 0 1\n1 2 3\n")
    with pytest.raises(DataFormatError, match="line 3"):
        read_tum(bad)
    with pytest.raises(DataFormatError, match="no poses"):
        (tmp_path / "empty.tum").write_text("# nothing\n")
        read_tum(tmp_path / "empty.tum")
    with pytest.raises(DataFormatError):
        read_tum(tmp_path / "missing.tum")
