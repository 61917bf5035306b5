"""Run the benchmark suite: ray casting, the mapper's stages, KISS-ICP beside ours, landmark SLAM, end to end.

Every figure is the median over repeated runs, reported with the minimum and maximum of those
runs (the machine is shared, so single timings are noisy). The steps, as a flat list:
``bench_raycast`` (static and with movers, 360 and 1080 beams, the bundled lab and a generated
1000 x 1000 plan), ``bench_raycast_open3d`` (ours beside open3d's ``RaycastingScene`` on the same
plans, walls extruded to a mesh, and the same rays), ``bench_mapper`` (cost per scan by stage on a simulated lab run with one mover,
at 360 and 1080 beams), ``bench_kiss`` (KISS-ICP on the same runs, with and without a mover, beside
ours), ``bench_landmark_slam`` (the landmark UKF-SLAM step with 10 landmarks), and
``bench_end_to_end`` (wall time and peak memory of ``scripts/map_floorplan.py lab.png`` and, with
``--full``, of ``euclid-slam experiments``). ``--quick`` runs everything small in under a minute.

The mapper runs with the default configuration of ``euclid-slam map`` (:class:`mapping.config.RunConfig`)
through the one scan loop (:func:`mapping.pipeline.run_scans`), without a recorder.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from floorplans import load_floorplan
from mapping.benchmarks.common import FULL, PLAN, QUICK, load_average, machine, spread
from mapping.benchmarks.mapper import bench_kiss, bench_mapper, simulated_runs, warm_up
from mapping.benchmarks.raycast import bench_raycast, bench_raycast_open3d, grid_plan
from mapping.benchmarks.report import headline, table, targets
from mapping.benchmarks.runs import bench_end_to_end, bench_landmark_slam


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``scripts/bench.py`` / ``euclid-slam bench``."""
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="small sizes and one short end-to-end run (under a minute)")
    mode.add_argument(
        "--full", action="store_true", help="also time the full `euclid-slam experiments` suite (takes minutes)"
    )
    parser.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the figures as JSON")
    parser.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="timed repetitions of every figure (default: 2 with --quick; otherwise 5, and 3 for the mapper and KISS-ICP passes)",
    )
    parser.add_argument("--voxel-size", type=float, default=0.05, help="m, KISS-ICP voxel size for the 2D scans")
    parser.add_argument("--no-end-to-end", action="store_true", help="skip the map_floorplan.py subprocess runs")


def collect(args: argparse.Namespace, say: Callable[[str], None] = print) -> dict[str, Any]:
    """Run every benchmark; returns the nested results with the flat headline figures and targets."""
    import dataclasses

    from mapping.core.errors import ConfigError

    sizes = QUICK if args.quick else FULL
    if args.repeats is not None:
        if args.repeats < 1:
            raise ConfigError(f"--repeats must be >= 1 (got {args.repeats})")
        sizes = dataclasses.replace(sizes, repeats=args.repeats, run_repeats=args.repeats)
    if not (math.isfinite(args.voxel_size) and args.voxel_size > 0):
        raise ConfigError(f"--voxel-size must be > 0 m (got {args.voxel_size})")
    t_start = time.perf_counter()
    results: dict[str, Any] = {
        "mode": "quick" if args.quick else ("full" if args.full else "default"),
        "date_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "machine": machine(),
        "sizes": dataclasses.asdict(sizes),
    }
    lab = load_floorplan(PLAN)
    say("ray casting ...")
    plans = {"lab": lab, "grid1000": grid_plan(1000)}
    results["raycast"] = bench_raycast(plans, sizes)
    say("ray casting beside open3d ...")
    results["raycast_open3d"] = bench_raycast_open3d(plans, sizes)
    say("simulating the lab runs ...")
    runs = simulated_runs(lab, sizes)
    warm_up(lab, runs)
    say("mapper ...")
    results["mapper"] = bench_mapper(lab, runs, sizes)
    say("KISS-ICP ...")
    results["kiss_icp"] = bench_kiss(runs, sizes, args.voxel_size)
    say("landmark UKF-SLAM ...")
    results["landmark_slam"] = bench_landmark_slam(sizes)
    if args.no_end_to_end:
        nan = spread([np.nan])
        results["end_to_end"] = {"map_floorplan": {"wall_s": nan, "cpu_s": nan, "peak_mb": nan}}
    else:
        say("end to end ...")
        with tempfile.TemporaryDirectory(prefix="euclid-bench-") as work:
            results["end_to_end"] = bench_end_to_end(sizes, args.full, Path(work))
    flat = headline(results)
    results["targets"] = targets(flat)
    results["machine"]["load_average_at_end"] = load_average()
    results["bench_wall_s"] = time.perf_counter() - t_start
    return {**flat, **results}


def run(args: argparse.Namespace) -> int:
    """Run the suite, print the table and targets, and write ``--json``."""
    results = collect(args, say=lambda s: print(s, file=sys.stderr, flush=True))
    m = results["machine"]
    print(f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, numpy {m['numpy']}, numba {m['numba']}")
    print(
        f"mode {results['mode']}; each figure: median, min and max over {results['sizes']['repeats']} runs "
        f"({results['sizes']['run_repeats']} for the mapper and KISS-ICP); "
        f"load average {m['load_average_at_start']} at the start, {m['load_average_at_end']} at the end"
    )
    print(table(results))
    print(f"benchmark wall time {results['bench_wall_s']:.1f} s")
    if args.json is not None:
        from mapping.commands.common import write_json

        write_json(args.json, results)
        print(f"wrote {args.json}")
    return 0
