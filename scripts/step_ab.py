"""The mapper's scan step against another checkout's, scan by scan in one process.

Simulates the default lab run once (``--scans`` scans, the default configuration of ``euclid-slam
map``) and maps it with two mappers side by side: this checkout's and ``--before DIR``'s (a
checkout folder, e.g. ``git archive main | tar -x -C /tmp/main``), whose ``mapping`` package is
copied once under the name ``mapping_before`` (its imports rewritten) so that both load in one
process. Every scan is given to both, in alternating order, and each ``Mapper.step`` is timed
with the thread's CPU clock; the kernel's own stage clock is read after each. Interleaving the two
at the scan level is what makes the ratio mean something on a shared machine: a burst of load
lands on both. Prints the CPU time per scan of each over ``--rounds`` passes of the run, the
per-stage medians, and the largest difference between the two estimates::

    git archive main | tar -x -C /tmp/main
    .venv/bin/python scripts/step_ab.py --before /tmp/main --rounds 3
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
_IMPORT = re.compile(r"^(\s*)(from|import) mapping(?=[\s.])", re.MULTILINE)


def _copy_as_before(folder: Path) -> Path:
    """``folder/mapping`` copied to a cache folder as package ``mapping_before``; returns the folder to put on the path."""
    src = folder / "mapping"
    h = hashlib.sha256()
    for p in sorted(src.rglob("*.py")):
        h.update(str(p.relative_to(src)).encode())
        h.update(p.read_bytes())
    dest_root = Path(tempfile.gettempdir()) / f"step_ab_{h.hexdigest()[:12]}"
    dest = dest_root / "mapping_before"
    if not dest.is_dir():
        tmp = dest_root / "partial"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(src, tmp, ignore=shutil.ignore_patterns("__pycache__"))
        for p in tmp.rglob("*.py"):
            p.write_text(_IMPORT.sub(r"\1\2 mapping_before", p.read_text()))
        tmp.rename(dest)
    return dest_root


def main() -> int:
    """Parse the options, simulate once, map with both checkouts scan by scan, print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", required=True, help="the other checkout's folder (git archive of a revision)")
    parser.add_argument("--scans", type=int, default=1000, help="scans of the lab run (default 1000)")
    parser.add_argument("--rounds", type=int, default=3, help="passes over the run (default 3)")
    parser.add_argument("--movers", type=int, default=None, help="movers in the run (default: the config's)")
    args = parser.parse_args()
    sys.path.insert(0, str(_copy_as_before(Path(args.before).resolve())))
    from floorplans import load_floorplan
    from mapping.config import RunConfig
    from mapping.estimation.mapper import Mapper
    from mapping.sources.scan_source import ScanSource
    from sim_lidar.run import simulate

    before_cfg = importlib.import_module("mapping_before.config").RunConfig()
    BeforeMapper = importlib.import_module("mapping_before.estimation.mapper").Mapper

    cfg = RunConfig()
    sim_cfg = dataclasses.replace(
        cfg.simulation, trajectory=dataclasses.replace(cfg.simulation.trajectory, steps=args.scans)
    )
    if args.movers is not None:
        sim_cfg = dataclasses.replace(sim_cfg, movers=dataclasses.replace(sim_cfg.movers, count=args.movers))
    plan = load_floorplan("lab.png")
    src = ScanSource.from_simulated_run(simulate(plan, sim_cfg), name="lab")
    n = len(src)
    compass = [
        None if src.compass is None or not np.isfinite(src.compass[k]) else float(src.compass[k]) for k in range(n)
    ]
    # warm-up: compile or load both kernels outside the timed passes
    for M, c in ((Mapper, cfg), (BeforeMapper, before_cfg)):
        m = M(c.mapper, plan, src.start_pose)
        for k in range(20):
            m.step(src.ranges[k], src.angles, src.increments[k], compass[k])
    names = ("after", "before")
    cpu = {k: np.zeros((args.rounds, n)) for k in names}
    stages = {k: np.zeros((args.rounds, n, 4)) for k in names}
    poses = {k: np.zeros((n, 3)) for k in names}
    for rnd in range(args.rounds):
        mappers = {
            "after": Mapper(cfg.mapper, plan, src.start_pose),
            "before": BeforeMapper(before_cfg.mapper, plan, src.start_pose),
        }
        for k in range(n):
            order = names if (k + rnd) % 2 == 0 else names[::-1]
            for name in order:
                m = mappers[name]
                t0 = time.thread_time_ns()
                m.step(src.ranges[k], src.angles, src.increments[k], compass[k])
                cpu[name][rnd, k] = 1e-6 * (time.thread_time_ns() - t0)
                stages[name][rnd, k] = 1e-6 * np.diff(m._times)
                poses[name][k] = m.filter.x
        a, b = cpu["after"][rnd, 1:].mean(), cpu["before"][rnd, 1:].mean()
        print(f"round {rnd + 1}: CPU ms per scan after {a:.4f}, before {b:.4f}, ratio {a / b:.3f}", flush=True)
    a, b = cpu["after"][:, 1:].mean(), cpu["before"][:, 1:].mean()
    print(f"all rounds: CPU ms per scan after {a:.4f}, before {b:.4f}, ratio {a / b:.3f}")
    for i, stage in enumerate(("predict", "gate", "update", "occupancy")):
        sa = float(np.median(stages["after"][:, 1:, i]))
        sb = float(np.median(stages["before"][:, 1:, i]))
        print(f"  {stage:9s} kernel clock, median ms: after {sa:.4f}, before {sb:.4f}, ratio {sa / sb:.3f}")
    print(
        f"largest difference of the estimates (m or rad): {float(np.abs(poses['after'] - poses['before']).max()):.3g}"
    )
    ga, gb = mappers["after"].grid, mappers["before"].grid
    print(
        f"log odds equal: {np.array_equal(ga.log_odds, gb.log_odds)}, observed cells equal: "
        f"{np.array_equal(ga.observed(), gb.observed())}, point maps equal: "
        f"{np.array_equal(mappers['after'].static_points(), mappers['before'].static_points())}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
