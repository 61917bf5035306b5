"""Compare a constructed map with the true floor plan: wall precision/recall/F1, ghosts, chamfer.

Both maps may be anything ``floorplans.load_floorplan`` reads (map_server YAML, PGM/PNG images,
bundled plan names). The metrics are printed as a table and optionally written as JSON, with a
colour-coded comparison image (legend in ``mapping.evaluation.map_compare.LEGEND``).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from PIL import Image, UnidentifiedImageError

from floorplans.floorplan import Floorplan
from floorplans.loader import load_floorplan
from mapping.core.errors import DataFormatError
from mapping.core.fileio import atomic_write
from mapping.evaluation.map_compare import LEGEND, MapComparison, bordering_walls, compare_maps, comparison_image
from mapping.outputs.export import write_png

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``euclid-slam compare``."""
    parser.add_argument("constructed", metavar="CONSTRUCTED", help="the constructed map (YAML, PGM, PNG, ...)")
    parser.add_argument("true", metavar="TRUE", help="the true floor plan (YAML, PGM, PNG or a bundled plan name)")
    parser.add_argument(
        "--align",
        action="store_true",
        help="register the constructed walls onto the true ones (coarse search + ICP) instead of trusting the origins",
    )
    parser.add_argument(
        "--observed",
        metavar="MASK",
        default=None,
        help="mask of the cells the sensor saw, on the true map's grid: a .npy bool array (row 0 at the bottom) "
        "or an image of the same size (non-black pixels are observed, top row first), such as the observed.png "
        "a `euclid-slam map` run writes; recall then counts only observed true walls. Without it, the true walls "
        "that border the plan's free space are scored",
    )
    parser.add_argument(
        "--tolerance",
        metavar="CELLS",
        type=float,
        default=2.0,
        help="distance in cells of the true map within which a wall counts as matched",
    )
    parser.add_argument(
        "--resolution",
        metavar="M",
        type=float,
        default=None,
        help="metres per pixel for images without a map_server YAML (loader default 0.05 m)",
    )
    parser.add_argument("--json", metavar="FILE", default=None, help="write the metrics as JSON here")
    parser.add_argument(
        "--image",
        metavar="FILE",
        default=None,
        help="write the colour-coded comparison PNG here: matched walls green, missed walls red, ghosts magenta, "
        "constructed walls off true free space orange, free white, true free space left unknown light grey, "
        "outside the true map dark grey",
    )


def run(args: argparse.Namespace) -> int:
    """Load the two maps, compare them, print the table and write the requested files."""
    constructed = load_floorplan(args.constructed, args.resolution)
    true = load_floorplan(args.true, args.resolution)
    if args.observed is not None:
        observed = load_observed_mask(args.observed, true)
        scored = f"the true walls in {args.observed} ({int((observed & true.occupied).sum())} cells)"
    else:
        observed = bordering_walls(true)
        scored = f"the true walls bordering free space ({int(observed.sum())} cells; --observed for a run's own)"
    result = compare_maps(constructed, true, args.tolerance, observed=observed, align=args.align)
    print(format_table(result, constructed, true))
    print(f"scored against {scored}")
    written: list[Path] = []
    if args.json:
        payload = {"constructed": str(constructed.source), "true": str(true.source), **result.to_dict()}
        with atomic_write(args.json) as fh:
            json.dump(payload, fh, indent=2)
            fh.write("\n")
        written.append(Path(args.json))
    if args.image:
        img = comparison_image(constructed, true, args.tolerance, transform=result.transform)
        written.append(write_png(args.image, img))
        log.info("legend: %s", "; ".join(f"{name} {rgb}" for name, rgb in LEGEND.items()))
    for path in written:
        print(f"wrote {path}")
    return 0


def load_observed_mask(path: str | Path, true: Floorplan) -> NDArray[np.bool_]:
    """Read an observed-cells mask (``.npy`` bool, row 0 at the bottom, or an image, top row first)."""
    src = Path(path)
    if not src.is_file():
        raise DataFormatError(f"{src}: no such observed-mask file; pass a .npy or image mask of the true grid")
    if src.suffix.lower() == ".npy":
        try:
            mask = np.load(src, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise DataFormatError(f"{src}: not a readable .npy array ({exc.__class__.__name__}); re-save it") from None
        mask = np.asarray(mask).astype(bool)
    else:
        try:
            with Image.open(src) as img:
                pixels = np.asarray(img.convert("L"))
        except (UnidentifiedImageError, OSError):
            raise DataFormatError(f"{src}: not an image or .npy mask; pass a .npy bool array or a PNG") from None
        mask = np.ascontiguousarray(pixels[::-1] > 0)
    if mask.shape != true.occupancy.shape:
        raise DataFormatError(
            f"{src}: the mask is {mask.shape} but the true map {true.occupancy.shape} (rows, columns); "
            "give a mask on the true grid"
        )
    return mask


def format_table(result: MapComparison, constructed: Floorplan, true: Floorplan) -> str:
    """The metrics as a small two-column text table."""

    def num(v: float, unit: str = "", digits: int = 3) -> str:
        return "n/a" if v is None or v != v else f"{v:.{digits}f}{unit}"

    rows = [
        (
            "constructed",
            f"{constructed.name} ({constructed.width} x {constructed.height} @ {constructed.resolution:g} m)",
        ),
        ("true", f"{true.name} ({true.width} x {true.height} @ {true.resolution:g} m)"),
        ("tolerance", f"{result.tolerance_cells:g} cells ({result.tolerance_cells * result.resolution:.3f} m)"),
        ("precision", num(result.precision)),
        ("recall", num(result.recall)),
        ("F1", num(result.f1)),
        ("coverage", num(result.coverage)),
        ("IoU", num(result.iou)),
        ("chamfer mean", num(result.chamfer_mean_m, " m", 4)),
        ("chamfer p95", num(result.chamfer_p95_m, " m", 4)),
        ("ghost cells", f"{result.ghost_cells} ({result.ghost_area_m2:.3f} m^2)"),
        ("unexplored", num(result.unexplored_fraction)),
        ("wall cells", f"{result.constructed_wall_cells} constructed, {result.true_wall_cells} true"),
    ]
    if result.aligned:
        dx, dy, dth = result.transform
        rows.append(("transform", f"dx {dx:+.3f} m, dy {dy:+.3f} m, dtheta {np.degrees(dth):+.2f} deg"))
        rows.append(("ICP", f"fitness {num(result.icp_fitness)}, rmse {num(result.icp_rmse_m, ' m', 4)}"))
    for note in result.notes:
        rows.append(("note", note))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
