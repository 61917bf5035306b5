"""Generate the paper's landmark benchmark: one ``.npz`` file per trial (sim_lidar.landmarks format).

Writes ``trial_0000.npz`` ... and ``dataset.json`` (the generator config, the base seed and each
file's seed) into ``--out``. Trial ``t`` is generated from ``numpy.random.SeedSequence([seed, t])``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
from pathlib import Path

import numpy as np

from mapping.core.errors import ConfigError
from mapping.core.fileio import atomic_write, ensure_dir
from sim_lidar.landmarks import LandmarkDatasetConfig, generate_trial, save_trial

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``euclid-slam dataset``."""
    d = LandmarkDatasetConfig()
    parser.add_argument("--out", required=True, help="output folder (created if missing)")
    parser.add_argument("--trials", type=int, default=10, help="number of trials (files) to generate")
    parser.add_argument("--seed", type=int, default=0, help="base seed; trial t uses SeedSequence([seed, t])")
    parser.add_argument("--waypoints", type=int, default=d.n_waypoints, help="waypoints M of the closed TSP tour")
    parser.add_argument("--landmarks", type=int, default=d.n_landmarks, help="landmarks N (static + moving)")
    parser.add_argument("--moving", type=int, default=d.n_moving, help="moving landmarks N_d among the N")
    parser.add_argument("--world-size", type=float, default=d.world_size, help="side of the square world, m")
    parser.add_argument("--dt", type=float, default=d.dt, help="time step, s")
    parser.add_argument("--v-max", type=float, default=d.v_max, help="robot top speed, m/s")
    parser.add_argument("--omega-max", type=float, default=d.omega_max, help="robot turn-rate bound, rad/s")
    parser.add_argument(
        "--landmark-radius",
        type=float,
        default=None,
        help="landmark disc radius around waypoints, m (default max(ceil(L/15), 3))",
    )
    parser.add_argument(
        "--sensing-range", type=float, default=None, help="sensing range, m (default: the landmark radius)"
    )
    parser.add_argument("--mover-speed", type=float, default=d.mover_speed, help="speed of moving landmarks, m/s")
    parser.add_argument(
        "--sigma-motion", type=float, default=d.sigma_x, help="motion noise per step on x, y (m) and theta (rad)"
    )
    parser.add_argument("--sigma-range", type=float, default=d.sigma_range, help="range noise, m")
    parser.add_argument("--sigma-bearing", type=float, default=d.sigma_bearing, help="bearing noise, rad")


def config_from_args(args: argparse.Namespace) -> LandmarkDatasetConfig:
    """The generator config the options describe (ConfigError on impossible values)."""
    return LandmarkDatasetConfig(
        world_size=args.world_size,
        n_waypoints=args.waypoints,
        n_landmarks=args.landmarks,
        n_moving=args.moving,
        dt=args.dt,
        v_max=args.v_max,
        omega_max=args.omega_max,
        landmark_radius=args.landmark_radius,
        sensing_range=args.sensing_range,
        mover_speed=args.mover_speed,
        sigma_x=args.sigma_motion,
        sigma_y=args.sigma_motion,
        sigma_theta=args.sigma_motion,
        sigma_range=args.sigma_range,
        sigma_bearing=args.sigma_bearing,
    )


def run(args: argparse.Namespace) -> int:
    """Generate ``--trials`` trials into ``--out``."""
    if args.trials < 1:
        raise ConfigError(f"--trials={args.trials}: must be at least 1")
    config = config_from_args(args)
    out = ensure_dir(args.out)
    files = []
    for t in range(args.trials):
        ss = np.random.SeedSequence([int(args.seed), t])
        seed = int(ss.generate_state(1)[0])
        trial = generate_trial(config, np.random.default_rng(ss), seed=seed)
        path = save_trial(Path(out) / f"trial_{t:04d}.npz", trial)
        files.append({"file": path.name, "seed_sequence": [int(args.seed), t], "steps": trial.n_steps})
        log.info("wrote %s (%d steps)", path, trial.n_steps)
    meta = {"config": dataclasses.asdict(config), "seed": int(args.seed), "trials": files}
    with atomic_write(Path(out) / "dataset.json") as fh:
        json.dump(meta, fh, indent=2)
    print(f"wrote {len(files)} trials and dataset.json to {out}")
    return 0
