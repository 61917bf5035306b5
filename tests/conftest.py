"""Shared test helpers: small generated worlds and the optional ../shared data folder."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from floorplans.floorplan import FREE, OCCUPIED, UNKNOWN, Floorplan

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"
SHARED_FLOORPLANS = SHARED / "data" / "floorplans"
SHARED_LIDAR = SHARED / "data" / "lidar"


def log_head(src: Path, dst: Path, lines: int, compress: bool = False) -> Path:
    """The first ``lines`` lines of a real log, as a small slice (optionally gzip-compressed)."""
    with open(src, encoding="utf-8") as fh:
        text = "".join(line for _, line in zip(range(lines), fh, strict=False))
    if compress:
        dst.write_bytes(gzip.compress(text.encode("utf-8")))
    else:
        dst.write_text(text, encoding="utf-8")
    return dst


def box_world(
    width: int = 80,
    height: int = 60,
    resolution: float = 0.05,
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
    boxes: tuple[tuple[int, int, int, int], ...] = ((30, 20, 40, 30),),
    wall: int = 2,
) -> Floorplan:
    """A closed room of ``width x height`` cells with outer walls ``wall`` cells thick and
    axis-aligned box obstacles given as cell ranges ``(ix0, iy0, ix1, iy1)`` (end exclusive)."""
    occ = np.full((height, width), FREE, dtype=np.int8)
    occ[:wall, :] = OCCUPIED
    occ[-wall:, :] = OCCUPIED
    occ[:, :wall] = OCCUPIED
    occ[:, -wall:] = OCCUPIED
    for ix0, iy0, ix1, iy1 in boxes:
        occ[iy0:iy1, ix0:ix1] = OCCUPIED
    return Floorplan(occupancy=occ, resolution=resolution, origin=origin, name="box_world")


def with_unknown_border(plan: Floorplan, cells: int = 5) -> Floorplan:
    """The same plan surrounded by a band of unknown cells, as real maps have."""
    occ = np.pad(plan.occupancy, cells, constant_values=UNKNOWN)
    ox, oy, yaw = plan.origin
    r = plan.resolution
    return Floorplan(occupancy=occ, resolution=r, origin=(ox - cells * r, oy - cells * r, yaw), name=plan.name)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture
def shared_floorplans() -> Path:
    if not SHARED_FLOORPLANS.is_dir():
        pytest.skip("../shared/data/floorplans is absent")
    return SHARED_FLOORPLANS


@pytest.fixture
def shared_lidar() -> Path:
    if not SHARED_LIDAR.is_dir():
        pytest.skip("../shared/data/lidar is absent")
    return SHARED_LIDAR
