"""The mapper against KISS-ICP at its best voxel (0.3 m) on the benchmark suite's lab run, alternately in one process.

The ``ours_over_kiss_best_ms`` part of ``scripts/bench.py`` alone: the default lab run (2133 scans, 360
beams, one mover) simulated once, then ``--rounds`` rounds of one mapper pass
(:func:`mapping.benchmarks.mapper._ours`, the default ``RunConfig`` through the one scan loop) and one
KISS-ICP pass at 0.3 m (:func:`mapping.benchmarks.mapper._kiss`), each printed with its per-stage
medians, ATE and the ratios of that round; then the medians over the rounds. ``--config FILE`` merges a
YAML of ``RunConfig`` options (``mapper: {filter: {max_points: 60}}``) into the mapper's::

    PYTHONPATH=. .venv/bin/python scripts/mapper_vs_kiss.py --rounds 3
"""

from __future__ import annotations

import argparse
import os

import numpy as np


def main() -> int:
    """Simulate, time both alternately, print the rounds and their medians."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3, help="passes of each (default 3)")
    parser.add_argument("--config", default=None, help="YAML of RunConfig options merged into the mapper's run")
    args = parser.parse_args()
    import mapping
    from floorplans import load_floorplan
    from mapping.benchmarks import mapper as bm
    from mapping.benchmarks.common import FULL, PLAN, load_average
    from mapping.config import RunConfig
    from mapping.outputs.configio import from_dict, merge, read_yaml_config, to_dict

    print(f"mapping from {os.path.dirname(mapping.__file__)}; load {load_average()}", flush=True)
    lab = load_floorplan(PLAN)
    runs = {"360_mover": bm.simulated_runs(lab, FULL)["360_mover"]}
    cfg, sim = runs["360_mover"]
    if args.config:
        cfg = from_dict(RunConfig, merge(to_dict(cfg), read_yaml_config(args.config)))
        runs = {"360_mover": (cfg, sim)}
    bm.warm_up(lab, runs)
    rows = []
    for _ in range(args.rounds):
        ms, ate = bm._ours(lab, cfg, sim)
        kms, kcpu, kate = bm._kiss(sim, 0.3)
        rows.append((ms["total_ms"], ms["cpu_ms"], ate, kms, kcpu, kate))
        print(
            f"ours {ms['total_ms']:.3f} ms (CPU {ms['cpu_ms']:.3f}; gate {ms['gate_ms']:.3f}, update {ms['update_ms']:.3f},"
            f" occupancy {ms['occupancy_ms']:.3f}), ATE {ate:.6f} m | KISS-ICP 0.3 m {kms:.3f} ms (CPU {kcpu:.3f}),"
            f" ATE {kate:.5f} m | ratio {ms['total_ms'] / kms:.3f} (CPU {ms['cpu_ms'] / kcpu:.3f}), ATE {ate / kate:.4f}",
            flush=True,
        )
    m = np.median(np.array(rows), axis=0)
    print(
        f"median: ours {m[0]:.3f} ms (CPU {m[1]:.3f}), KISS-ICP {m[3]:.3f} ms (CPU {m[4]:.3f}):"
        f" ratio {m[0] / m[3]:.3f} (CPU {m[1] / m[4]:.3f}), ATE ratio {m[2] / m[5]:.4f}; load {load_average()}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
