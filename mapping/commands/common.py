"""What the mapping commands share: output options, the progress bar, JSON output."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from mapping.core.fileio import write_json

__all__ = ["add_output_arguments", "add_world_arguments", "progress_bar", "world_presets", "write_json"]


def add_output_arguments(parser: argparse.ArgumentParser) -> None:
    """The recording and terminal options every mapping command shares."""
    parser.add_argument("--no-record", action="store_true", help="do not write recording.rrd")
    parser.add_argument("--spawn", action="store_true", help="open the rerun viewer (when installed) as well")


def add_world_arguments(parser: argparse.ArgumentParser) -> None:
    """``--scenario``, ``--realistic`` and ``--no-compass``: the simulated world (``map`` and ``simulate``)."""
    from sim_lidar.scenarios import SCENARIOS

    parser.add_argument(
        "--scenario", choices=SCENARIOS, default=None, help="a dynamic scenario preset (default: random_walk movers)"
    )
    parser.add_argument(
        "--realistic",
        action="store_true",
        help="systematic odometry error, compass bias and drift, beam jitter, dropouts, dark surfaces, mixed pixels",
    )
    parser.add_argument("--no-compass", action="store_true", help="the robot has no compass")


def world_presets(args: argparse.Namespace) -> dict[str, Any]:
    """The simulation keys ``--scenario``, ``--realistic`` and ``--no-compass`` set, nested by section."""
    from sim_lidar.scenarios import realistic_overrides, scenario_overrides

    out: dict[str, Any] = {}
    presets = [scenario_overrides(args.scenario) if getattr(args, "scenario", None) else {}]
    presets.append(realistic_overrides() if getattr(args, "realistic", False) else {})
    presets.append({"odometry": {"compass": False}} if getattr(args, "no_compass", False) else {})
    for preset in presets:
        for section, keys in preset.items():
            out.setdefault(section, {}).update(keys)
    return out


def progress_bar(total: int, desc: str, args: argparse.Namespace):
    """A tqdm bar on stderr, shown at the normal verbosity and above when stderr is a terminal."""
    from tqdm import tqdm

    enabled = getattr(args, "verbosity", 1) >= 1 and sys.stderr.isatty()
    return tqdm(total=total, desc=desc, unit="scan", disable=not enabled, leave=False)
