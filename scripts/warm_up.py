"""Compile the numba kernels into their on-disk cache, so that no first run waits for the JIT.

Run by ``scripts/setup_env.sh`` after each install. It maps a few scans of the bundled lab with
every gate (the simulator's, the mapper's and the occupancy grid's kernels), maps a short simulated
run with the lidar SLAM of ``map-log`` (the correlative search, the submaps, loop closure) and runs
the landmark filters of the paper's study on one short trial. Later runs load the compiled code from the
cache (``__pycache__`` beside each module); numba recompiles a module's kernels by itself when
that module's source changes.
"""

from __future__ import annotations

import tempfile
import time

import numpy as np

from mapping.cli import script_main


def main() -> int:
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        argv = ["lab.png", "--steps", "30", "--compare-gates", "--no-record", "--quiet", "--out", out]
        code = script_main("mapping.commands.map_floorplan", argv)
        if code != 0:
            return code
        run = f"{out}/run.npz"
        code = script_main("mapping.commands.simulate", ["lab.png", "--steps", "120", "--out", run, "--quiet"])
        if code != 0:
            return code
        argv = [run, "--odometry", "none", "--backend", "slam", "--no-record", "--quiet", "--out", f"{out}/slam"]
        code = script_main("mapping.commands.map_log", argv)
    if code != 0:
        return code
    from mapping.study.landmark_slam import run_filter
    from sim_lidar.landmarks import LandmarkDatasetConfig, generate_trial

    trial = generate_trial(LandmarkDatasetConfig(), np.random.default_rng(0), seed=0)
    for method in ("conventional", "proposed"):
        run_filter(trial.odometry[:20], trial.ranges[:20], trial.bearings[:20], method, trial.poses[0])
    print(f"warm-up: kernels compiled in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
