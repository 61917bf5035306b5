"""Write a seeded set of varied floor plans (rooms, corridors, clutter, open halls) for gate studies.

``euclid-slam generate-plans --out DIR --count N --seed S`` writes ``N`` map_server PGM + YAML
pairs (:mod:`floorplans.generate`); ``euclid-slam evaluate-gates --plans DIR`` studies them.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from floorplans.generate import KINDS, write_plans
from mapping.commands.argtypes import nonneg_int, positive_int


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``euclid-slam generate-plans``."""
    parser.add_argument("--out", type=Path, required=True, help="folder to write the plans into")
    parser.add_argument(
        "--count", type=positive_int, default=50, help=f"number of plans (kinds in turn: {', '.join(KINDS)})"
    )
    parser.add_argument("--seed", type=nonneg_int, default=0, help="random seed; same seed, same plans")


def run(args: argparse.Namespace) -> int:
    """Write the plans and list them."""
    paths = write_plans(args.out, args.count, args.seed)
    print(f"wrote {len(paths)} plans to {args.out} (seed {args.seed})")
    return 0
