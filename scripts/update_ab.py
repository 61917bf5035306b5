"""The mapper's scan update against another revision's, in one process, and the step's kernel/glue split.

Maps the first ``--scans`` scans of the default lab run, keeps the filter's state and the point map
at every 30th scan from the 100th on, and times ``scan_filter._iterated_update`` of this checkout
and of ``--before`` (a git revision; its ``scan_filter.py`` is loaded beside this one) on the same
inputs, alternately, ``--rounds`` times. Alternating in one process is what makes the ratio mean
something on a shared machine. Also prints, for this checkout, the median of
``StepResult.total_ms`` per scan against the compiled kernel's own clock (the rest is the Python
around the call)::

    .venv/bin/python scripts/update_ab.py --before main
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import subprocess
import sys
import tempfile
import timeit
from pathlib import Path

import numpy as np

from floorplans import load_floorplan
from mapping.config import RunConfig
from mapping.estimation import scan_filter
from mapping.estimation.mapper import Mapper
from mapping.sources.scan_source import ScanSource
from sim_lidar.run import simulate

ROOT = Path(__file__).resolve().parents[1]


def _load_revision(rev: str, folder: Path):
    """``mapping/estimation/scan_filter.py`` of git revision ``rev`` as a module of its own."""
    source = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{rev}:mapping/estimation/scan_filter.py"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    path = folder / "scan_filter_before.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("scan_filter_before", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def main() -> int:
    """Parse the options, map the scans, time both updates, print the ratios."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", default="main", help="git revision to compare with (default main)")
    parser.add_argument("--scans", type=int, default=400, help="scans of the lab run to map (default 400)")
    parser.add_argument("--rounds", type=int, default=25, help="alternating timing rounds (default 25)")
    args = parser.parse_args()
    plan = load_floorplan("lab.png")
    cfg = RunConfig()
    sim = dataclasses.replace(
        cfg.simulation, trajectory=dataclasses.replace(cfg.simulation.trajectory, steps=args.scans)
    )
    src = ScanSource.from_simulated_run(simulate(plan, sim), name="lab")
    mapper = Mapper(cfg.mapper, plan, src.start_pose)
    cases, total, kernel = [], [], []
    for k in range(len(src)):
        heading = src.compass[k] if src.compass is not None and np.isfinite(src.compass[k]) else None
        res = mapper.step(src.ranges[k], src.angles, src.increments[k], heading)
        if k:
            total.append(res.total_ms)
            kernel.append(1e-6 * float(mapper._times[4] - mapper._times[0]))
        if k >= 100 and k % 30 == 0:
            flt, pm = mapper.filter, mapper.filter.map
            fc, noise = flt.config, flt.noise
            use = np.flatnonzero(np.isfinite(src.ranges[k]) & (res.labels == 0))
            r, b = src.ranges[k][use].copy(), src.angles[use].copy()
            x, P = flt.x.copy(), flt.P.copy()
            sig = scan_filter._sigmas_fast(x, P, flt._scale)
            var_r = np.full(use.size, fc.r_inflation * (noise.range_sigma**2 + flt._map_var))
            var_b = fc.r_inflation * (noise.bearing_sigma**2 + flt._map_var / r**2)
            Wm, Wc = flt._weights
            scan = (sig, Wm, Wc, sig - x, x, r, b, np.cos(b), np.sin(b), var_r, var_b)
            point_map = (
                pm.origin[0],
                pm.origin[1],
                1.0 / pm.voxel_size,
                pm.voxel_size,
                pm._index.copy(),
                pm._means.copy(),
            )
            knobs = (fc.max_correspondence, fc.iterations, fc.huber_k, fc.chi2_cut, fc.coarse_stride)
            cases.append((*scan, *point_map, *knobs))
    with tempfile.TemporaryDirectory() as tmp:
        before = _load_revision(args.before, Path(tmp))
        updates = {"before": before._iterated_update, "after": scan_filter._iterated_update}
        poses = {}
        for name, update in updates.items():
            out = []
            for case in cases:
                x_new, dP = np.zeros(3), np.zeros((3, 3))
                update(*case, x_new, dP)  # compiles on the first call
                out.append(x_new)
            poses[name] = np.array(out)
        times: dict[str, list[float]] = {name: [] for name in updates}
        for _ in range(args.rounds):
            for name, update in updates.items():

                def run(update=update) -> None:
                    for case in cases:
                        update(*case, np.zeros(3), np.zeros((3, 3)))

                times[name].append(1e3 * timeit.timeit(run, number=10) / (10 * len(cases)))
    diff = float(np.abs(poses["after"] - poses["before"]).max())
    print(f"{len(cases)} scan updates; largest pose difference after - before: {diff:.3g}")
    for name, t in times.items():
        print(f"{name:6s}: min {min(t):.3f} ms, median {np.median(t):.3f} ms per update")
    pairs = [a / b for a, b in zip(times["after"], times["before"], strict=True)]
    print(f"after / before per round: median {np.median(pairs):.2f}, min {min(pairs):.2f}, max {max(pairs):.2f}")
    total_a, kernel_a = np.array(total), np.array(kernel)
    print(
        f"this checkout's step: median {np.median(total_a):.3f} ms, kernel {np.median(kernel_a):.3f} ms, "
        f"Python around it {np.median(total_a - kernel_a):.4f} ms"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
