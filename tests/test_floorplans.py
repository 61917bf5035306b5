"""Floor-plan loading: every input kind, the real maps, every bad input, and frame conversions."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from floorplans import FREE, OCCUPIED, UNKNOWN, Floorplan, FloorplanError, load_floorplan
from mapping.core.fileio import write_map_server
from tests.conftest import box_world


def _trinary_image(h: int = 40, w: int = 60) -> np.ndarray:
    """A top-first trinary image: unknown border, free room, black walls, one block."""
    img = np.full((h, w), 205, np.uint8)
    img[4:-4, 4:-4] = 0
    img[6:-6, 6:-6] = 254
    img[15:20, 25:30] = 0
    return img


def _write_yaml(path: Path, image: str, **over) -> Path:
    meta = {
        "image": image,
        "resolution": 0.1,
        "origin": "[1.0, -2.0, 0.0]",
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
    }
    meta.update(over)
    path.write_text("".join(f"{k}: {v}\n" for k, v in meta.items()))
    return path


# ---------------------------------------------------------------------- good inputs
@pytest.mark.parametrize("suffix", [".png", ".pgm", ".bmp", ".tif"])
def test_lossless_formats_threshold_like_map_server(tmp_path, suffix):
    img = _trinary_image()
    path = tmp_path / f"plan{suffix}"
    Image.fromarray(img).save(path)
    plan = load_floorplan(path)
    assert plan.resolution == 0.05
    assert plan.origin == (0.0, 0.0, 0.0)
    assert plan.occupancy.shape == img.shape
    flipped = img[::-1]
    assert np.array_equal(plan.occupied, flipped == 0)
    assert np.array_equal(plan.free, flipped == 254)
    assert np.array_equal(plan.unknown, flipped == 205)


def test_jpeg_is_read_within_compression_noise(tmp_path):
    img = _trinary_image(80, 120)
    path = tmp_path / "plan.jpg"
    Image.fromarray(img).save(path, quality=95)
    plan = load_floorplan(path, resolution=0.1)
    assert plan.resolution == 0.1
    agree = (plan.occupied == (img[::-1] == 0)).mean()
    assert agree > 0.97


def test_sixteen_bit_pgm(tmp_path):
    img8 = _trinary_image()
    img16 = img8.astype(np.uint16) * 257
    path = tmp_path / "plan16.pgm"
    with open(path, "wb") as fh:
        fh.write(f"P5\n{img16.shape[1]} {img16.shape[0]}\n65535\n".encode())
        fh.write(img16.astype(">u2").tobytes())
    plan = load_floorplan(path)
    assert np.array_equal(plan.occupied, img8[::-1] == 0)
    assert np.array_equal(plan.unknown, img8[::-1] == 205)


def test_rgb_grey_map_uses_channel_mean(tmp_path):
    img = _trinary_image()
    rgb = np.stack([img] * 3, axis=-1)
    path = tmp_path / "rgb.png"
    Image.fromarray(rgb).save(path)
    plan = load_floorplan(path)
    assert np.array_equal(plan.occupied, img[::-1] == 0)
    assert plan.unknown.sum() == (img == 205).sum()


def test_drawing_with_coloured_strokes_on_transparent(tmp_path):
    h, w = 50, 70
    rgba = np.zeros((h, w, 4), np.uint8)  # fully transparent background
    rgba[5, 5:65] = (200, 30, 30, 255)  # thin red wall (top edge)
    rgba[44, 5:65] = (30, 30, 200, 255)  # thin blue wall
    rgba[5:45, 5] = (0, 0, 0, 255)  # black walls
    rgba[5:45, 64] = (0, 0, 0, 255)
    path = tmp_path / "drawing.png"
    Image.fromarray(rgba, "RGBA").save(path)
    plan = load_floorplan(path)
    assert plan.occupied.sum() == 60 + 60 + 38 * 2
    assert plan.unknown.sum() == 0  # transparent pixels are free
    assert plan.free.sum() == h * w - plan.occupied.sum()
    # image row 5 is the map row h - 1 - 5
    assert plan.occupied[h - 1 - 5, 10] and plan.free[h - 1 - 20, 30]


def test_drawing_with_thin_grey_strokes_on_white(tmp_path):
    img = np.full((50, 70), 255, np.uint8)
    img[10, 5:65] = 120  # mid-grey stroke: unknown under map_server's rule, a wall in a drawing
    img[10:40, 5] = 40
    img[40, 5:65] = 120
    path = tmp_path / "sketch.png"
    Image.fromarray(img).save(path)
    plan = load_floorplan(path)
    assert plan.unknown.sum() == 0
    assert plan.occupied.sum() == 60 + 30 + 60 - 1  # the vertical stroke meets the top one


def test_map_server_yaml_with_origin_and_relative_image(tmp_path):
    sub = tmp_path / "maps"
    sub.mkdir()
    Image.fromarray(_trinary_image()).save(sub / "room.pgm")
    yml = _write_yaml(tmp_path / "room.yaml", "maps/room.pgm")
    plan = load_floorplan(yml)
    assert plan.resolution == 0.1
    assert plan.origin == (1.0, -2.0, 0.0)
    assert plan.name == "room"
    assert plan.unknown.any() and plan.free.any() and plan.occupied.any()


def test_image_beside_yaml_of_same_stem_uses_it(tmp_path):
    Image.fromarray(_trinary_image()).save(tmp_path / "lab2.png")
    _write_yaml(tmp_path / "lab2.yaml", "lab2.png")
    plan = load_floorplan(tmp_path / "lab2.png", resolution=0.5)
    assert plan.resolution == 0.1  # the YAML wins over the argument
    assert plan.origin[:2] == (1.0, -2.0)


@pytest.mark.parametrize(
    ("mode", "negate", "expect_occ", "expect_free"),
    [("trinary", 0, (0,), (254,)), ("scale", 0, (0,), (254,)), ("trinary", 1, (205, 254), (0,))],
)
def test_yaml_modes_and_negate(tmp_path, mode, negate, expect_occ, expect_free):
    img = _trinary_image()
    Image.fromarray(img).save(tmp_path / "m.png")
    yml = _write_yaml(tmp_path / "m.yaml", "m.png", mode=mode, negate=negate)
    plan = load_floorplan(yml)
    # negate: p = value / 255, so white and the unknown grey (p = 0.8) are occupied, black is free
    assert np.array_equal(plan.occupied, np.isin(img[::-1], expect_occ))
    assert np.array_equal(plan.free, np.isin(img[::-1], expect_free))


def test_yaml_raw_mode(tmp_path):
    img = np.full((30, 30), 255, np.uint8)  # 255: unknown in raw mode
    img[5:25, 5:25] = 0  # free
    img[10, 5:25] = 100  # occupied
    Image.fromarray(img).save(tmp_path / "raw.png")
    yml = _write_yaml(tmp_path / "raw.yaml", "raw.png", mode="raw")
    plan = load_floorplan(yml)
    assert plan.occupied.sum() == 20
    assert plan.free.sum() == 20 * 20 - 20
    assert plan.unknown.sum() == 30 * 30 - 400


def test_bundled_lab_resolves_by_bare_name():
    plan = load_floorplan("lab.png")
    assert plan.name == "lab"
    assert plan.resolution == 0.05
    w, h = plan.size_m
    assert 20.0 <= w <= 22.0 and 15.0 <= h <= 17.0
    assert 0.5 < plan.free_fraction < 0.9
    assert load_floorplan("lab").occupancy.shape == plan.occupancy.shape
    office = load_floorplan("office.png")
    assert office.occupied.sum() > 0 and office.name == "office"


def test_bundled_lab_has_one_connected_free_region_and_wide_doorways():
    plan = load_floorplan("lab.png")
    region = plan.largest_free_region()
    inside = plan.free & (plan.clearance > 0.0)
    # nearly all free space inside the building is one region (rooms joined by doorways)
    assert region.sum() / plan.free.sum() > 0.99
    # a robot of radius 0.45 m (a 0.9 m doorway) still reaches every room: the region of cells with
    # clearance >= 0.4 m stays connected across the rooms' centres
    import cv2

    wide = (plan.clearance >= 0.4).astype(np.uint8)
    _, labels = cv2.connectedComponents(wide, connectivity=8)
    room_centres = [(3.5, 12.0), (10.0, 12.5), (16.5, 12.5), (4.5, 2.5), (14.5, 2.0), (10.0, 7.5)]
    ids = {int(labels[tuple(plan.world_to_cell(p)[::-1])]) for p in room_centres}
    assert len(ids) == 1 and 0 not in ids
    assert inside.any()


# ---------------------------------------------------------------------- real maps
@pytest.mark.parametrize(
    ("name", "shape", "res", "origin", "free_range"),
    [
        ("willow-2010-02-18-0.10", (608, 566), 0.1, (0.0, 0.0), (0.2, 0.5)),
        ("tb3_sandbox", (384, 384), 0.05, (-10.0, -10.0), (0.02, 0.2)),
        ("depot", (307, 604), 0.05, (0.0, 0.0), (0.5, 0.99)),
    ],
)
def test_real_maps_load(shared_floorplans, name, shape, res, origin, free_range):
    plan = load_floorplan(shared_floorplans / f"{name}.yaml")
    assert plan.occupancy.shape == shape
    assert plan.resolution == res
    assert plan.origin[:2] == origin
    assert free_range[0] < plan.free_fraction < free_range[1]
    assert plan.occupied.any()
    # the pixel in image row r, column c is map cell (c, H - 1 - r); its centre is a known world point
    c, r = 17, 23
    world = (origin[0] + (c + 0.5) * res, origin[1] + (shape[0] - 1 - r + 0.5) * res)
    assert tuple(plan.world_to_cell(world)) == (c, shape[0] - 1 - r)
    raw = np.asarray(Image.open(shared_floorplans / f"{name}.pgm"))
    assert plan.occupied[shape[0] - 1 - r, c] == (raw[r, c] < 255 * (1 - 0.65))


def test_real_map_image_uses_its_yaml(shared_floorplans):
    plan = load_floorplan(shared_floorplans / "tb3_sandbox.pgm")
    assert plan.origin[:2] == (-10.0, -10.0)


# ---------------------------------------------------------------------- bad inputs
def _message(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


def test_missing_path(tmp_path):
    with pytest.raises(FloorplanError) as exc:
        load_floorplan(tmp_path / "nope.png")
    assert "no such file" in _message(exc)


def test_not_an_image(tmp_path):
    path = tmp_path / "notes.png"
    path.write_text("hello")
    with pytest.raises(FloorplanError) as exc:
        load_floorplan(path)
    assert "notes.png" in _message(exc)


def test_truncated_image(tmp_path):
    path = tmp_path / "cut.png"
    Image.fromarray(_trinary_image(200, 200)).save(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(FloorplanError) as exc:
        load_floorplan(path)
    assert "corrupt or truncated" in _message(exc)


def test_gzip_is_not_an_image(tmp_path):
    path = tmp_path / "x.pgm"
    path.write_bytes(gzip.compress(b"P5\n2 2\n255\n\x00\x00\x00\x00"))
    with pytest.raises(FloorplanError):
        load_floorplan(path)


def test_zero_size_image(tmp_path):
    path = tmp_path / "empty.pgm"
    path.write_bytes(b"P5\n0 0\n255\n")
    with pytest.raises(FloorplanError) as exc:
        load_floorplan(path)
    _message(exc)


def test_yaml_does_not_parse(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("image: [unclosed\nresolution: 0.05\n")
    with pytest.raises(FloorplanError) as exc:
        load_floorplan(path)
    assert "does not parse" in _message(exc)


def test_yaml_lacks_key(tmp_path):
    Image.fromarray(_trinary_image()).save(tmp_path / "a.png")
    path = tmp_path / "a.yaml"
    path.write_text("image: a.png\nresolution: 0.05\n")
    with pytest.raises(FloorplanError) as exc:
        load_floorplan(path)
    assert "origin" in _message(exc)


@pytest.mark.parametrize("res", ["0", "-0.05", ".nan", ".inf", "abc"])
def test_yaml_bad_resolution(tmp_path, res):
    Image.fromarray(_trinary_image()).save(tmp_path / "a.png")
    yml = _write_yaml(tmp_path / "a.yaml", "a.png", resolution=res)
    with pytest.raises(FloorplanError) as exc:
        load_floorplan(yml)
    assert "resolution" in _message(exc)


@pytest.mark.parametrize(("key", "value"), [("occupied_thresh", 1.5), ("free_thresh", -0.1)])
def test_yaml_thresholds_outside_unit_interval(tmp_path, key, value):
    Image.fromarray(_trinary_image()).save(tmp_path / "a.png")
    yml = _write_yaml(tmp_path / "a.yaml", "a.png", **{key: value})
    with pytest.raises(FloorplanError) as exc:
        load_floorplan(yml)
    assert key in _message(exc)


def test_yaml_image_missing(tmp_path):
    yml = _write_yaml(tmp_path / "a.yaml", "gone.png")
    with pytest.raises(FloorplanError) as exc:
        load_floorplan(yml)
    assert "gone.png" in _message(exc)


def test_no_free_cells(tmp_path):
    path = tmp_path / "black.png"
    Image.fromarray(np.zeros((20, 20), np.uint8)).save(path)
    with pytest.raises(FloorplanError) as exc:
        load_floorplan(path)
    assert "no free cells" in _message(exc)


def test_no_occupied_cells(tmp_path):
    path = tmp_path / "white.png"
    Image.fromarray(np.full((20, 20), 254, np.uint8)).save(path)
    with pytest.raises(FloorplanError) as exc:
        load_floorplan(path)
    assert "no occupied cells" in _message(exc)


def test_cell_limit_refused_before_decoding(tmp_path):
    # A PGM header claiming 50000 x 50000 pixels over a tiny file: refused from the header alone.
    path = tmp_path / "huge.pgm"
    path.write_bytes(b"P5\n50000 50000\n255\n" + bytes(100))
    with pytest.raises(FloorplanError) as exc:
        load_floorplan(path)
    assert "exceeds the limit" in _message(exc)
    small = tmp_path / "small.png"
    Image.fromarray(_trinary_image()).save(small)
    with pytest.raises(FloorplanError):
        load_floorplan(small, max_cells=100)


def test_bad_resolution_argument(tmp_path):
    path = tmp_path / "a.png"
    Image.fromarray(_trinary_image()).save(path)
    with pytest.raises(FloorplanError):
        load_floorplan(path, resolution=-1.0)


# ---------------------------------------------------------------------- frames and derived maps
@settings(max_examples=200, deadline=None)
@given(
    x=st.floats(-50, 50, allow_nan=False),
    y=st.floats(-50, 50, allow_nan=False),
    res=st.sampled_from([0.01, 0.05, 0.1, 0.25]),
    ox=st.floats(-20, 20, allow_nan=False),
    oy=st.floats(-20, 20, allow_nan=False),
)
def test_world_cell_world_within_half_a_cell(x, y, res, ox, oy):
    plan = Floorplan(np.zeros((2, 2), np.int8), res, (ox, oy, 0.0))
    back = plan.cell_to_world(plan.world_to_cell([x, y]))
    assert np.all(np.abs(back - [x, y]) <= res / 2 + 1e-9)


def test_clearance_in_metres():
    plan = box_world(width=40, height=40, resolution=0.1, boxes=(), wall=2)
    # cell 20's centre (20.5 cells) is 17.5 cells from the east wall's inner boundary at 38
    assert plan.clearance[20, 20] == pytest.approx(1.75, abs=1e-6)
    assert plan.clearance[1, 1] == 0.0
    assert plan.wall_clearance[2, 20] == pytest.approx(0.05, abs=1e-9)  # half a cell from the wall
    assert plan.wall_clearance[1, 20] == 0.0


def test_map_server_writer_round_trip(tmp_path):
    plan = load_floorplan("office.png")
    write_map_server(tmp_path / "copy", plan.to_image(), plan.resolution, plan.origin)
    again = load_floorplan(tmp_path / "copy.yaml")
    assert np.array_equal(again.occupancy, plan.occupancy)
    assert again.origin == plan.origin
    assert {FREE, OCCUPIED, UNKNOWN} == set(np.unique(again.occupancy).tolist())
