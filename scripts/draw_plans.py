"""Draw the bundled floor plans (``floorplans/plans/lab.png`` and ``office.png``) deterministically.

Run ``python scripts/draw_plans.py`` to regenerate them; the committed images are its output.
Each plan is a trinary map_server pair (0 occupied, 254 free, 205 unknown) at 0.05 m per pixel,
with a half-metre band of unknown space around the building, as a real SLAM map has.

The lab is in the spirit of the paper's map of the IUT signal-processing lab: a 20 m x 15 m
building with outer walls, an east-west corridor, five rooms joined to it by doorways of 1.1 m,
desks and benches, and two pillars.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mapping.core.fileio import write_map_server

RES = 0.05
MARGIN = 0.5
WALL = 0.2
INNER = 0.15


class Canvas:
    """A trinary raster addressed in world metres (building interior starts at (0, 0))."""

    def __init__(self, width_m: float, height_m: float) -> None:
        self.w = round((width_m + 2 * MARGIN) / RES)
        self.h = round((height_m + 2 * MARGIN) / RES)
        self.grid = np.full((self.h, self.w), 205, dtype=np.uint8)  # row 0 = bottom while drawing
        self.fill(0.0, 0.0, width_m, height_m, 254)

    def _idx(self, x: float, y: float) -> tuple[int, int]:
        return round((x + MARGIN) / RES), round((y + MARGIN) / RES)

    def fill(self, x0: float, y0: float, x1: float, y1: float, value: int = 0) -> None:
        """Fill the axis-aligned rectangle [x0, x1] x [y0, y1] (metres)."""
        i0, j0 = self._idx(min(x0, x1), min(y0, y1))
        i1, j1 = self._idx(max(x0, x1), max(y0, y1))
        self.grid[j0:j1, i0:i1] = value

    def disc(self, cx: float, cy: float, r: float, value: int = 0) -> None:
        """Fill a disc of radius r (metres) at (cx, cy)."""
        jj, ii = np.mgrid[0 : self.h, 0 : self.w]
        x = (ii + 0.5) * RES - MARGIN
        y = (jj + 0.5) * RES - MARGIN
        self.grid[(x - cx) ** 2 + (y - cy) ** 2 <= r * r] = value

    def hwall(self, y: float, x0: float, x1: float, doors: list[tuple[float, float]] = (), t: float = INNER) -> None:
        """A horizontal wall at height y from x0 to x1 with door gaps [(a, b), ...]."""
        self.fill(x0, y - t / 2, x1, y + t / 2)
        for a, b in doors:
            self.fill(a, y - t / 2 - RES, b, y + t / 2 + RES, 254)

    def vwall(self, x: float, y0: float, y1: float, doors: list[tuple[float, float]] = (), t: float = INNER) -> None:
        """A vertical wall at x from y0 to y1 with door gaps [(a, b), ...]."""
        self.fill(x - t / 2, y0, x + t / 2, y1)
        for a, b in doors:
            self.fill(x - t / 2 - RES, a, x + t / 2 + RES, b, 254)

    def outer(self, width_m: float, height_m: float) -> None:
        self.fill(-WALL, -WALL, width_m + WALL, 0.0)
        self.fill(-WALL, height_m, width_m + WALL, height_m + WALL)
        self.fill(-WALL, -WALL, 0.0, height_m + WALL)
        self.fill(width_m, -WALL, width_m + WALL, height_m + WALL)

    def image(self) -> np.ndarray:
        return np.ascontiguousarray(self.grid[::-1])


def draw_lab() -> Canvas:
    """The 20 m x 15 m lab: corridor at y 6.5..8.5, three rooms north, two labs south."""
    W, H = 20.0, 15.0
    c = Canvas(W, H)
    c.outer(W, H)
    # corridor walls with doorways (1.1 m)
    c.hwall(8.5, 0.0, W, doors=[(3.0, 4.1), (9.4, 10.5), (16.0, 17.1)])
    c.hwall(6.5, 0.0, W, doors=[(4.0, 5.1), (14.0, 15.1)])
    # north rooms
    c.vwall(7.0, 8.5, H)
    c.vwall(13.0, 8.5, H)
    # south rooms, with a doorway between them
    c.vwall(9.0, 0.0, 6.5, doors=[(2.0, 3.1)])
    # desks along the north rooms' walls (1.6 m x 0.8 m)
    for x0 in (0.6, 4.6):
        c.fill(x0, 13.9, x0 + 1.6, 14.7)
    c.fill(0.3, 10.0, 1.1, 11.6)
    for x0 in (7.6, 10.6):
        c.fill(x0, 13.9, x0 + 1.6, 14.7)
    c.fill(9.2, 10.6, 10.8, 11.4)  # island desk
    c.fill(13.6, 13.9, 15.2, 14.7)
    c.fill(18.9, 10.0, 19.7, 13.2)  # shelf on the east wall
    c.fill(15.8, 11.2, 17.4, 12.0)
    # south-west lab: a row of desks and a cabinet
    c.fill(0.4, 0.4, 2.0, 1.2)
    c.fill(2.8, 0.4, 4.4, 1.2)
    c.fill(6.8, 3.5, 8.6, 4.3)
    c.fill(0.3, 3.4, 1.1, 5.4)
    # south-east lab: two benches and two pillars
    c.fill(11.0, 2.8, 15.0, 3.6)
    c.fill(16.0, 0.3, 19.7, 1.1)
    c.fill(12.0, 4.7, 12.4, 5.1)  # square pillar
    c.disc(17.5, 4.2, 0.25)  # round pillar
    c.fill(19.2, 2.6, 19.7, 5.6)  # rack against the east wall
    return c


def draw_office() -> Canvas:
    """A 16 m x 12 m open office: desk clusters, columns, a meeting room, a kitchen counter."""
    W, H = 16.0, 12.0
    c = Canvas(W, H)
    c.outer(W, H)
    # meeting room in the north-east corner
    c.hwall(8.0, 11.0, W, doors=[(12.0, 13.1)])
    c.vwall(11.0, 8.0, H, doors=[(9.5, 10.6)])
    c.fill(12.6, 9.6, 14.8, 10.6)  # meeting table
    # desk clusters, 2 x 2 desks of 1.2 m x 0.7 m, on a grid
    for cx in (2.0, 5.5, 9.0):
        for cy in (2.2, 5.8, 9.4):
            c.fill(cx - 1.2, cy - 0.7, cx + 1.2, cy + 0.7)
    c.fill(12.8, 2.0, 14.0, 5.0)
    # structural columns
    for x, y in ((3.8, 4.0), (7.2, 4.0), (3.8, 7.6), (7.2, 7.6), (11.0, 4.0)):
        c.disc(x, y, 0.2)
    # kitchen counter on the south wall
    c.fill(14.5, 0.0, 16.0, 1.8)
    return c


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "floorplans" / "plans")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for name, canvas in (("lab", draw_lab()), ("office", draw_office())):
        img = canvas.image()
        pgm, yml = write_map_server(args.out / name, img, RES, (-MARGIN, -MARGIN, 0.0))
        # PNG via Pillow; the YAML points at the PNG.
        from PIL import Image

        Image.fromarray(img).save(args.out / f"{name}.png", optimize=True)
        pgm.unlink()
        yml.write_text(yml.read_text().replace(pgm.name, f"{name}.png"))
        print(f"wrote {args.out / name}.png and .yaml ({img.shape[1]} x {img.shape[0]} px)")


if __name__ == "__main__":
    main()
