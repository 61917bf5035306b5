"""A seeded generator of varied floor plans for studies over many plans.

Four kinds, drawn in turn (plan ``i`` is kind ``KINDS[i % 4]``), every size and place from the
``numpy.random.Generator`` passed in:

- ``rooms``: a corridor along the middle with rooms off both sides, each with a doorway;
- ``corridors``: a ring of corridors round a solid core, with a cross corridor, and door recesses
  in the corridor walls every few metres;
- ``clutter``: one room scattered with boxes (tables, shelves);
- ``hall``: an open hall with a few pillars.

Walls are 0.15 m thick, cells 0.05 m; outside the outer wall is unknown. :func:`write_plans`
saves each plan as a map_server PGM and YAML pair (``plan_000.pgm``, ``plan_000.yaml``, ...).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from floorplans.floorplan import FREE, OCCUPIED, UNKNOWN, Floorplan
from mapping.core.errors import ConfigError
from mapping.core.fileio import ensure_dir, write_map_server

KINDS = ("rooms", "corridors", "clutter", "hall")
RESOLUTION = 0.05  # m per cell
_WALL = 3  # cells (0.15 m)
_MARGIN = 4  # cells of unknown round the outer wall


def _canvas(w_m: float, h_m: float) -> tuple[np.ndarray, int, int]:
    w, h = round(w_m / RESOLUTION), round(h_m / RESOLUTION)
    occ = np.full((h + 2 * _MARGIN, w + 2 * _MARGIN), UNKNOWN, dtype=np.int8)
    m = _MARGIN
    occ[m : m + h, m : m + w] = OCCUPIED
    occ[m + _WALL : m + h - _WALL, m + _WALL : m + w - _WALL] = FREE
    return occ, w, h


def _box(occ: np.ndarray, x0: float, y0: float, x1: float, y1: float, value: int = OCCUPIED) -> None:
    """Fill the world rectangle (metres from the outer wall's corner) with ``value``."""
    m = _MARGIN
    i0, i1 = m + round(min(x0, x1) / RESOLUTION), m + round(max(x0, x1) / RESOLUTION)
    j0, j1 = m + round(min(y0, y1) / RESOLUTION), m + round(max(y0, y1) / RESOLUTION)
    occ[j0:j1, i0:i1] = value


def _rooms(rng: np.random.Generator) -> np.ndarray:
    w, h = rng.uniform(16.0, 24.0), rng.uniform(11.0, 15.0)
    occ, _, _ = _canvas(w, h)
    cw = rng.uniform(1.8, 2.6)
    y_lo, y_hi = h / 2 - cw / 2, h / 2 + cw / 2
    t = _WALL * RESOLUTION
    _box(occ, 0, y_lo - t, w, y_lo)
    _box(occ, 0, y_hi, w, y_hi + t)
    for y_wall, side in ((y_lo - t, -1), (y_hi, 1)):
        x = 0.0
        while x < w - 1.0:
            room = rng.uniform(3.5, 6.0)
            end = min(x + room, w)
            if end < w - 0.5:
                y0, y1 = (0, y_lo) if side < 0 else (y_hi, h)
                _box(occ, end - t / 2, y0, end + t / 2, y1)
            door = rng.uniform(0.9, 1.2)
            dx = rng.uniform(x + 0.5, max(x + 0.6, end - door - 0.5))
            _box(occ, dx, y_wall, dx + door, y_wall + t, FREE)
            x = end
    return occ


def _corridors(rng: np.random.Generator) -> np.ndarray:
    w, h = rng.uniform(16.0, 24.0), rng.uniform(12.0, 16.0)
    occ, _, _ = _canvas(w, h)
    cw = rng.uniform(1.6, 2.4)
    _box(occ, cw, cw, w - cw, h - cw)  # solid core: a ring corridor round it
    mid = rng.uniform(0.35, 0.65) * w
    _box(occ, mid - cw / 2, cw, mid + cw / 2, h - cw, FREE)  # a cross corridor
    depth = 0.4  # m: door recesses in the core's walls
    for y0, y1 in ((cw, cw + depth), (h - cw - depth, h - cw)):
        x = cw + rng.uniform(0.5, 2.0)
        while x < w - cw - 1.5:
            if not (mid - cw / 2 - 1.2 < x < mid + cw / 2 + 0.2):
                _box(occ, x, y0, x + 1.0, y1, FREE)
            x += rng.uniform(2.5, 4.5)
    for x0, x1 in ((cw, cw + depth), (w - cw - depth, w - cw)):
        y = cw + rng.uniform(0.5, 2.0)
        while y < h - cw - 1.5:
            _box(occ, x0, y, x1, y + 1.0, FREE)
            y += rng.uniform(2.5, 4.5)
    return occ


def _clutter(rng: np.random.Generator) -> np.ndarray:
    w, h = rng.uniform(12.0, 18.0), rng.uniform(9.0, 13.0)
    occ, _, _ = _canvas(w, h)
    placed: list[tuple[float, float, float, float]] = []
    for _ in range(int(rng.integers(6, 12))):
        for _try in range(30):
            bw, bh = rng.uniform(0.5, 2.0), rng.uniform(0.5, 1.2)
            if rng.random() < 0.5:
                bw, bh = bh, bw
            x0, y0 = rng.uniform(1.2, w - 1.2 - bw), rng.uniform(1.2, h - 1.2 - bh)
            r = (x0 - 1.2, y0 - 1.2, x0 + bw + 1.2, y0 + bh + 1.2)  # keep 1.2 m passages
            if all(r[2] <= p[0] or p[2] <= r[0] or r[3] <= p[1] or p[3] <= r[1] for p in placed):
                _box(occ, x0, y0, x0 + bw, y0 + bh)
                placed.append((x0, y0, x0 + bw, y0 + bh))
                break
    return occ


def _hall(rng: np.random.Generator) -> np.ndarray:
    w, h = rng.uniform(18.0, 28.0), rng.uniform(14.0, 20.0)
    occ, _, _ = _canvas(w, h)
    nx, ny = int(rng.integers(2, 4)), int(rng.integers(2, 3))
    s = rng.uniform(0.3, 0.6)
    for i in range(nx):
        for j in range(ny):
            cx, cy = w * (i + 1) / (nx + 1), h * (j + 1) / (ny + 1)
            _box(occ, cx - s / 2, cy - s / 2, cx + s / 2, cy + s / 2)
    return occ


_BUILDERS = {"rooms": _rooms, "corridors": _corridors, "clutter": _clutter, "hall": _hall}


def generate_plan(rng: np.random.Generator, kind: str, name: str = "generated") -> Floorplan:
    """One plan of ``kind`` (:data:`KINDS`) drawn from ``rng``."""
    if kind not in _BUILDERS:
        raise ConfigError(f"unknown plan kind {kind!r}; choose one of {', '.join(KINDS)}")
    occ = _BUILDERS[kind](rng)
    return Floorplan(occupancy=occ, resolution=RESOLUTION, origin=(0.0, 0.0, 0.0), name=name)


def generate_plans(count: int, seed: int) -> list[Floorplan]:
    """``count`` plans, kinds in turn, plan ``i`` from the ``i``-th generator spawned from ``seed``."""
    if count < 1:
        raise ConfigError(f"count={count}: generate at least 1 plan")
    rngs = np.random.default_rng(seed).spawn(count)
    return [
        generate_plan(rngs[i], KINDS[i % len(KINDS)], f"plan_{i:03d}_{KINDS[i % len(KINDS)]}") for i in range(count)
    ]


def write_plans(out: str | Path, count: int, seed: int) -> list[Path]:
    """Write :func:`generate_plans` as map_server PGM + YAML pairs into ``out``; returns the YAML paths."""
    folder = ensure_dir(Path(out))
    written = []
    for plan in generate_plans(count, seed):
        _, yaml_path = write_map_server(folder / plan.name, plan.to_image(), plan.resolution, plan.origin)
        written.append(yaml_path)
    return written
