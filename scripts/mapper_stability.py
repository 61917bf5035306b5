"""The lab estimate under last-bit and float32 changes of the ranges: largest pose difference against the ATE.

Simulates the default lab run (``euclid-slam map``'s defaults, 2133 scans), maps it through the one
scan loop with the ranges as simulated, with 1e-9 m added to every range, and cast to float32 and
back, and prints the largest and mean position difference to the first estimate, the largest
heading difference, the first scan more than 1e-6 m apart, and each run's ATE::

    PYTHONPATH=. .venv/bin/python scripts/mapper_stability.py
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np


def main() -> int:
    """Map the three runs and print the differences."""
    import mapping
    from floorplans import load_floorplan
    from mapping.config import RunConfig
    from mapping.evaluation.trajectory_metrics import ate_rmse
    from mapping.outputs.recorder import NullRecorder
    from mapping.pipeline import run_scans
    from mapping.sources.scan_source import ScanSource
    from sim_lidar.run import simulate

    print(f"mapping from {os.path.dirname(mapping.__file__)}")
    cfg = RunConfig()
    plan = load_floorplan("lab.png")
    sim = simulate(plan, cfg.simulation)

    def poses(ranges: np.ndarray) -> np.ndarray:
        source = ScanSource.from_simulated_run(dataclasses.replace(sim, ranges=ranges))
        return run_scans(source, cfg.mapper, plan, NullRecorder()).poses

    base = poses(sim.ranges)
    print(f"ATE {ate_rmse(base, sim.poses):.6f} m")
    for name, ranges in (("+1e-9 m", sim.ranges + 1e-9), ("float32", sim.ranges.astype(np.float32).astype(np.float64))):
        p = poses(ranges)
        d = np.hypot(*(p[:, :2] - base[:, :2]).T)
        dth = np.abs(np.angle(np.exp(1j * (p[:, 2] - base[:, 2]))))
        first = int(np.argmax(d > 1e-6)) if (d > 1e-6).any() else None
        print(
            f"{name}: largest position difference {d.max():.3e} m (mean {d.mean():.3e}), heading {dth.max():.3e} rad,"
            f" first scan > 1e-6 m: {first}; ATE {ate_rmse(p, sim.poses):.6f} m"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
