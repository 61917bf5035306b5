"""Reading floor plans: images (PNG, JPEG, BMP, TIFF, PGM) and ROS map_server YAML files.

Thresholding follows ROS map_server (``map_server/src/image_loader.cpp``, documented on the
ROS wiki page *map_server*): with ``negate: 0`` a pixel of value v (0..255) has occupancy
probability p = (255 - v) / 255; p > occupied_thresh is occupied, p < free_thresh is free and
anything between is unknown. Colour pixels use the mean of their channels.

An image without YAML is classified as either

- a *grey map* (the output of a SLAM system: it has a visible band of unknown grey), thresholded
  with the map_server rule and its default thresholds (0.65, 0.196); or
- a *drawing* (an architectural plan: thin dark or coloured strokes on white or transparent),
  where every stroke is a wall and everything else is free.

Dark or glass surfaces (which a lidar often fails to return from) are marked either by colour -
wall pixels of a clear blue (blue channel at least 0.25 above red and green) - or, in a YAML, by
the key ``dark_regions: [[x0, y0, x1, y1], ...]``: world rectangles in metres whose wall cells are
dark. They set :attr:`Floorplan.dark`; the walls stay walls.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from PIL import Image, UnidentifiedImageError

from floorplans.floorplan import FREE, OCCUPIED, UNKNOWN, Floorplan
from mapping.core.errors import FloorplanError
from mapping.core.fileio import read_yaml_mapping

log = logging.getLogger(__name__)

BUNDLED_DIR = Path(__file__).resolve().parent / "plans"
DEFAULT_RESOLUTION = 0.05
DEFAULT_MAX_CELLS = 10**8
DEFAULT_OCCUPIED_THRESH = 0.65
DEFAULT_FREE_THRESH = 0.196
IMAGE_SUFFIXES = (".png", ".pgm", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pnm")
YAML_SUFFIXES = (".yaml", ".yml")

# Pillow guards against decompression bombs with its own pixel limit; we apply ours instead.
Image.MAX_IMAGE_PIXELS = None


def bundled_plans() -> list[str]:
    """Names of the floor plans shipped with the package (``lab.png``, ...)."""
    return sorted(p.name for p in BUNDLED_DIR.glob("*.png"))


def resolve_source(source: str | Path) -> Path:
    """Resolve a user's floor-plan argument to an existing file.

    An existing path is returned as it is. A bare name that is not an existing path (``lab.png``,
    ``lab``) resolves to a bundled plan.

    Raises
    ------
    FloorplanError
        When nothing matches.
    """
    path = Path(source).expanduser()
    if path.exists():
        if path.is_dir():
            raise FloorplanError(f"{path}: is a folder, not a floor plan; pass a PNG, PGM or map_server YAML file")
        return path
    if path.parent == Path("."):
        for candidate in (BUNDLED_DIR / path.name, BUNDLED_DIR / f"{path.name}.png"):
            if candidate.is_file():
                return candidate
    hint = ", ".join(bundled_plans()) or "none"
    raise FloorplanError(f"{source}: no such file; pass an image or map_server YAML path, or a bundled plan ({hint})")


def load_floorplan(
    source: str | Path,
    resolution: float | None = None,
    *,
    max_cells: int = DEFAULT_MAX_CELLS,
) -> Floorplan:
    """Load a floor plan from an image or a ROS map_server YAML file.

    Parameters
    ----------
    source
        Path of a PNG/JPEG/BMP/TIFF/PGM image or a map_server YAML, or the name of a bundled plan
        (``"lab.png"``). An image with a YAML of the same stem beside it uses that YAML.
    resolution
        Metres per pixel for an image without YAML (default 0.05). Ignored when a YAML gives it.
    max_cells
        Refuse plans with more cells than this, before decoding the image.

    Returns
    -------
    Floorplan

    Raises
    ------
    FloorplanError
        For every unusable input, with a one-line message that names the file.
    """
    if resolution is not None:
        _check_resolution(resolution, "the resolution argument")
    if max_cells <= 0:
        raise FloorplanError(f"max_cells must be positive, got {max_cells}")
    path = resolve_source(source)
    if path.suffix.lower() in YAML_SUFFIXES:
        return _load_yaml(path, max_cells)
    for suffix in YAML_SUFFIXES:
        sibling = path.with_suffix(suffix)
        if sibling.is_file():
            meta = _read_yaml(sibling)
            image = meta.get("image")
            if image is not None and (sibling.parent / str(image)).resolve() == path.resolve():
                return _load_yaml(sibling, max_cells)
    pixels = _read_image(path, max_cells)
    res = DEFAULT_RESOLUTION if resolution is None else float(resolution)
    occupancy = _classify_plain_image(pixels, path)
    return _finish(occupancy, res, (0.0, 0.0, 0.0), path, _dark_colour(pixels))


# ---------------------------------------------------------------------- YAML
def _read_yaml(path: Path) -> dict[str, Any]:
    return read_yaml_mapping(path, FloorplanError, "YAML", "map_server keys such as image:")


def _check_resolution(value: Any, where: str) -> float:
    try:
        res = float(value)
    except (TypeError, ValueError):
        raise FloorplanError(f"{where}: resolution must be a number of metres per cell, got {value!r}") from None
    if not math.isfinite(res) or res <= 0:
        raise FloorplanError(f"{where}: resolution must be a positive, finite number of metres, got {value!r}")
    return res


def _load_yaml(path: Path, max_cells: int) -> Floorplan:
    meta = _read_yaml(path)
    for key in ("image", "resolution", "origin"):
        if key not in meta:
            raise FloorplanError(
                f"{path}: the YAML lacks the key '{key}'; map_server files need image, resolution, origin"
            )
    res = _check_resolution(meta["resolution"], str(path))
    origin = meta["origin"]
    try:
        origin_t = tuple(float(v) for v in origin)
    except (TypeError, ValueError):
        raise FloorplanError(f"{path}: origin must be a list [x, y, yaw] of numbers, got {origin!r}") from None
    if len(origin_t) == 2:
        origin_t = (*origin_t, 0.0)
    if len(origin_t) != 3 or not all(math.isfinite(v) for v in origin_t):
        raise FloorplanError(f"{path}: origin must be a list [x, y, yaw] of finite numbers, got {origin!r}")
    if origin_t[2] != 0.0:
        log.warning("%s: origin yaw %g is ignored, as map_server does", path, origin_t[2])
    thresholds = {}
    for key, default in (("occupied_thresh", DEFAULT_OCCUPIED_THRESH), ("free_thresh", DEFAULT_FREE_THRESH)):
        try:
            value = float(meta.get(key, default))
        except (TypeError, ValueError):
            raise FloorplanError(f"{path}: {key} must be a number in [0, 1], got {meta.get(key)!r}") from None
        if not 0.0 <= value <= 1.0:
            raise FloorplanError(f"{path}: {key} must lie in [0, 1], got {value:g}")
        thresholds[key] = value
    if thresholds["free_thresh"] > thresholds["occupied_thresh"]:
        raise FloorplanError(f"{path}: free_thresh must not exceed occupied_thresh")
    negate = meta.get("negate", 0)
    if negate not in (0, 1, True, False):
        raise FloorplanError(f"{path}: negate must be 0 or 1, got {negate!r}")
    mode = str(meta.get("mode", "trinary")).lower()
    if mode not in ("trinary", "scale", "raw"):
        raise FloorplanError(f"{path}: mode must be trinary, scale or raw, got {mode!r}")
    image_path = Path(str(meta["image"])).expanduser()
    if not image_path.is_absolute():
        image_path = path.parent / image_path
    if not image_path.is_file():
        raise FloorplanError(
            f"{path}: its image {image_path} is missing; put the image beside the YAML or fix 'image:'"
        )
    pixels = _read_image(image_path, max_cells)
    occupancy = _threshold_map_server(
        pixels, thresholds["occupied_thresh"], thresholds["free_thresh"], bool(negate), mode
    )
    plan = _finish(occupancy, res, origin_t, path, _dark_colour(pixels))
    regions = meta.get("dark_regions")
    if regions is None:
        return plan
    return _with_dark_regions(plan, regions, path)


def _with_dark_regions(plan: Floorplan, regions: Any, path: Path) -> Floorplan:
    """Mark the wall cells inside the YAML's ``dark_regions`` rectangles as dark."""
    try:
        rects = [tuple(float(v) for v in r) for r in regions]
    except (TypeError, ValueError):
        raise FloorplanError(f"{path}: dark_regions must be a list of [x0, y0, x1, y1] in metres") from None
    if any(len(r) != 4 or not all(math.isfinite(v) for v in r) for r in rects):
        raise FloorplanError(f"{path}: dark_regions must be a list of [x0, y0, x1, y1] of finite numbers")
    dark = np.zeros(plan.occupancy.shape, dtype=bool) if plan.dark is None else plan.dark.copy()
    iy, ix = np.mgrid[0 : plan.height, 0 : plan.width]
    xy = plan.cell_to_world(np.column_stack([ix.ravel(), iy.ravel()])).reshape(plan.height, plan.width, 2)
    for x0, y0, x1, y1 in rects:
        inside = (xy[..., 0] >= min(x0, x1)) & (xy[..., 0] <= max(x0, x1))
        inside &= (xy[..., 1] >= min(y0, y1)) & (xy[..., 1] <= max(y0, y1))
        dark |= inside & plan.occupied
    return Floorplan(plan.occupancy, plan.resolution, plan.origin, plan.name, plan.source, dark)


def _dark_colour(pixels: NDArray[np.float64]) -> NDArray[np.bool_] | None:
    """Top-first mask of clear blue pixels (dark or glass walls), None when there are none."""
    if pixels.shape[2] < 3:
        return None
    r, g, b = pixels[:, :, 0], pixels[:, :, 1], pixels[:, :, 2]
    blue = (b - np.maximum(r, g)) >= 0.25
    return blue if blue.any() else None


# ---------------------------------------------------------------------- images
def _read_image(path: Path, max_cells: int) -> NDArray[np.float64]:
    """Decode an image into ``(H, W, C)`` float64 values in [0, 1] (C = 1, 2, 3 or 4), top row first."""
    try:
        img = Image.open(path)
    except UnidentifiedImageError:
        raise FloorplanError(f"{path}: not an image Pillow can read; use PNG, PGM, JPEG, BMP or TIFF") from None
    except OSError as exc:
        raise FloorplanError(f"{path}: cannot open the image ({exc}); check the file") from None
    with img:
        w, h = img.size
        if w == 0 or h == 0:
            raise FloorplanError(f"{path}: the image has zero size ({w} x {h}); use a non-empty image")
        if w * h > max_cells:
            raise FloorplanError(
                f"{path}: {w} x {h} = {w * h} cells exceeds the limit of {max_cells}; downsample the plan or raise the limit"
            )
        try:
            img.load()
        except (OSError, SyntaxError, ValueError) as exc:
            raise FloorplanError(f"{path}: the image is corrupt or truncated ({exc}); re-export it") from None
        mode = img.mode
        if mode in ("1", "L", "LA", "RGB", "RGBA"):
            arr = np.asarray(img, dtype=np.float64) / 255.0
        elif mode == "P" or mode == "PA":
            arr = np.asarray(img.convert("RGBA"), dtype=np.float64) / 255.0
        elif mode.startswith("I;16"):
            arr = np.asarray(img, dtype=np.float64) / 65535.0
        elif mode == "I":
            a = np.asarray(img, dtype=np.float64)
            arr = a / (65535.0 if a.max(initial=0) > 255 else 255.0)
        elif mode == "F":
            arr = np.clip(np.asarray(img, dtype=np.float64), 0.0, 1.0)
        else:
            arr = np.asarray(img.convert("RGBA"), dtype=np.float64) / 255.0
    if mode == "1":
        arr = arr.astype(np.float64)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    return arr


def _split_channels(
    pixels: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64] | None, NDArray[np.float64]]:
    """Return (grey value, alpha or None, colour saturation) from ``(H, W, C)`` pixels."""
    c = pixels.shape[2]
    if c in (2, 4):
        alpha = pixels[:, :, -1]
        colour = pixels[:, :, :-1]
    else:
        alpha = None
        colour = pixels
    grey = colour.mean(axis=2)
    saturation = colour.max(axis=2) - colour.min(axis=2)
    return grey, alpha, saturation


def _threshold_map_server(
    pixels: NDArray[np.float64], occupied_thresh: float, free_thresh: float, negate: bool, mode: str
) -> NDArray[np.int8]:
    grey, alpha, _ = _split_channels(pixels)
    out = np.full(grey.shape, UNKNOWN, dtype=np.int8)
    if mode == "raw":
        value = np.rint(grey * 255.0)
        out[value <= free_thresh * 100.0] = FREE
        out[(value >= occupied_thresh * 100.0) & (value <= 100.0)] = OCCUPIED
        return out
    p = grey if negate else 1.0 - grey
    out[p > occupied_thresh] = OCCUPIED
    out[p < free_thresh] = FREE
    if mode == "scale" and alpha is not None:
        out[alpha < 1.0] = UNKNOWN
    return out


def _classify_plain_image(pixels: NDArray[np.float64], path: Path) -> NDArray[np.int8]:
    grey, alpha, saturation = _split_channels(pixels)
    transparent = alpha is not None and bool((alpha < 0.5).any())
    coloured = bool((saturation > 0.25).mean() > 1e-4)
    p = 1.0 - grey
    # A grey map has broad areas of unknown grey; a drawing's mid-grey pixels are thin strokes
    # and anti-aliasing, which a 5 x 5 erosion removes.
    mid_grey = ((p > DEFAULT_FREE_THRESH) & (p <= DEFAULT_OCCUPIED_THRESH)).astype(np.uint8)
    unknown_band = float(cv2.erode(mid_grey, np.ones((5, 5), np.uint8)).mean())
    opaque = np.ones_like(grey, dtype=bool) if alpha is None else alpha >= 0.5
    # Background is the brightest common value; strokes are clearly darker or clearly coloured.
    background = float(np.percentile(grey[opaque], 90)) if opaque.any() else 1.0
    if (not transparent and not coloured and unknown_band >= 0.01) or (not transparent and background < 0.5):
        log.info("%s: read as a grey occupancy map (map_server thresholds)", path)
        return _threshold_map_server(pixels, DEFAULT_OCCUPIED_THRESH, DEFAULT_FREE_THRESH, False, "trinary")
    log.info("%s: read as a drawing (strokes are walls)", path)
    stroke = opaque & ((background - grey > 0.25) | (saturation > 0.25))
    out = np.full(grey.shape, FREE, dtype=np.int8)
    out[stroke] = OCCUPIED
    return out


def _finish(
    occupancy_top_first: NDArray[np.int8],
    resolution: float,
    origin: tuple[float, ...],
    path: Path,
    dark_top_first: NDArray[np.bool_] | None = None,
) -> Floorplan:
    occupancy = np.ascontiguousarray(occupancy_top_first[::-1])
    dark = None
    if dark_top_first is not None:
        dark = np.ascontiguousarray(dark_top_first[::-1]) & (occupancy == OCCUPIED)
        dark = dark if dark.any() else None
    if not (occupancy == FREE).any():
        raise FloorplanError(f"{path}: the plan has no free cells; check the thresholds or negate in its YAML")
    if not (occupancy == OCCUPIED).any():
        raise FloorplanError(f"{path}: the plan has no occupied cells (no walls); check the thresholds or negate")
    name = path.stem
    return Floorplan(
        occupancy=occupancy,
        resolution=float(resolution),
        origin=(float(origin[0]), float(origin[1]), float(origin[2])),
        name=name,
        source=path.resolve(),
        dark=dark,
    )
