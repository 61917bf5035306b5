"""Score a trajectory with the Freiburg relations metric (Kuemmerle et al. 2009).

Reads an estimated trajectory in the TUM format and a Freiburg ``.relations`` file, prints the
translational and rotational relation errors (mean, std, max, count) and optionally writes them as
JSON. For the Intel Research Lab log pass ``--time-offset 976052857.335`` (relation time = log
time + offset).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from mapping.core.errors import ConfigError
from mapping.core.fileio import atomic_write
from mapping.evaluation.relations import DEFAULT_TOLERANCE, INTEL_TIME_OFFSET, RelationsResult, relations_error
from mapping.outputs.export import read_tum
from mapping.sources.logreader import read_relations

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``euclid-slam relations``."""
    parser.add_argument(
        "estimate", metavar="ESTIMATE.tum", help="estimated trajectory, 'timestamp tx ty tz qx qy qz qw'"
    )
    parser.add_argument(
        "relations", metavar="RELATIONS", help="Freiburg relations file, 't1 t2 dx dy dz droll dpitch dyaw'"
    )
    parser.add_argument(
        "--time-offset",
        metavar="S",
        type=float,
        default=0.0,
        help=f"seconds added to the trajectory's times to reach the relations' clock ({INTEL_TIME_OFFSET} for Intel)",
    )
    parser.add_argument(
        "--tolerance",
        metavar="S",
        type=float,
        default=DEFAULT_TOLERANCE,
        help="seconds within which the nearest pose is used as is; farther, poses are interpolated",
    )
    parser.add_argument("--json", metavar="FILE", default=None, help="write the metric as JSON here")


def format_table(result: RelationsResult, estimate: str, relations: str) -> str:
    """The metric as a small text table."""
    return "\n".join(
        [
            f"trajectory  {estimate}",
            f"relations   {relations}  ({result.count} scored, {result.skipped} outside the trajectory)",
            f"{'':14s}{'mean':>10s}{'std':>10s}{'max':>10s}",
            f"{'trans [m]':14s}{result.trans_mean_m:10.4f}{result.trans_std_m:10.4f}{result.trans_max_m:10.4f}",
            f"{'rot [deg]':14s}{result.rot_mean_deg:10.3f}{result.rot_std_deg:10.3f}{result.rot_max_deg:10.3f}",
        ]
    )


def run(args: argparse.Namespace) -> int:
    """Read the trajectory and the relations, score, print, and write the JSON if asked."""
    if args.tolerance < 0:
        raise ConfigError(f"--tolerance must be >= 0 seconds (got {args.tolerance})")
    times, poses = read_tum(args.estimate)
    relations = read_relations(args.relations)
    result = relations_error(times, poses, relations, time_offset=args.time_offset, tolerance=args.tolerance)
    if result.count == 0:
        log.warning(
            "no relation falls inside the trajectory's time span; check --time-offset (Intel: %s)", INTEL_TIME_OFFSET
        )
    print(format_table(result, args.estimate, args.relations))
    if args.json:
        payload = {
            "estimate": str(args.estimate),
            "relations": str(args.relations),
            "time_offset_s": args.time_offset,
            **result.to_dict(),
        }
        with atomic_write(args.json) as fh:
            json.dump(payload, fh, indent=2)
            fh.write("\n")
        print(f"wrote {Path(args.json)}")
    return 0
