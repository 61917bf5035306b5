"""Simulate a lidar run through a floor plan and save it as one .npz file.

The run (true poses, odometry, compass, scans with true beam labels, movers) is written by
:meth:`sim_lidar.run.SimulatedRun.save`; ``euclid-slam map --dataset`` reads it back.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from floorplans.loader import load_floorplan
from mapping.commands.common import add_world_arguments, world_presets
from mapping.outputs.rosbag_writer import (
    BAG_FORMATS,
    DEFAULT_BAG_FORMAT,
    BagContent,
    check_bag_path,
    odometry_covariance,
    write_bag,
)
from sim_lidar.lidar import LidarConfig
from sim_lidar.movers import MODES, MoverConfig
from sim_lidar.run import SimulationConfig, simulate
from sim_lidar.trajectory import TrajectoryConfig

_LIDAR = LidarConfig()
_MOVERS = MoverConfig()
_TRAJ = TrajectoryConfig()


def _waypoints(text: str) -> int | str:
    """``--waypoints`` value: ``auto`` or a whole number (TrajectoryConfig validates it)."""
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number or auto, got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``euclid-slam simulate``."""
    parser.add_argument("plan", metavar="PLAN", help="floor plan: image, map_server YAML or a bundled name (lab.png)")
    parser.add_argument("--out", type=Path, required=True, help="the .npz file to write")
    parser.add_argument("--seed", type=int, default=0, help="random seed (integer >= 0); same seed, same run")
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help="number of scans to simulate; None runs until --distance, or one closed tour",
    )
    parser.add_argument(
        "--distance",
        type=float,
        default=None,
        metavar="M",
        help="stop after the robot has driven this many metres; None drives one closed tour",
    )
    parser.add_argument(
        "--waypoints",
        type=_waypoints,
        default=_TRAJ.waypoints,
        help="waypoints of the robot's closed tour: a number, or auto (20, or as many as fit, at least 3)",
    )
    parser.add_argument(
        "--movers", type=int, default=None, help="number of moving obstacles (default 1, or the scenario's)"
    )
    parser.add_argument("--mover-speed", type=float, default=_MOVERS.speed, metavar="M_S", help="mover speed in m/s")
    parser.add_argument("--mover-mode", choices=MODES, default=None, help="how the movers move (default random_walk)")
    add_world_arguments(parser)
    parser.add_argument("--beams", type=int, default=_LIDAR.beams, help="beams per scan")
    parser.add_argument("--fov", type=float, default=_LIDAR.fov_deg, metavar="DEG", help="field of view in degrees")
    parser.add_argument(
        "--max-range", type=float, default=_LIDAR.max_range, metavar="M", help="lidar maximum range in metres"
    )
    parser.add_argument(
        "--range-noise",
        type=float,
        default=_LIDAR.range_noise,
        metavar="M",
        help="standard deviation of the range noise in metres",
    )
    parser.add_argument(
        "--resolution",
        type=float,
        default=None,
        metavar="M",
        help="metres per pixel for an image without a map_server YAML (loader default 0.05 m)",
    )
    parser.add_argument(
        "--bag",
        type=Path,
        default=None,
        metavar="DIR",
        help="also write the run as a ROS bag (scans, odometry, TF, ground truth, movers, labels, the true map), "
        "and beside --out the true trajectory (.truth.tum) and its Freiburg relations (.relations)",
    )
    parser.add_argument(
        "--bag-format",
        choices=BAG_FORMATS,
        default=DEFAULT_BAG_FORMAT,
        help="ROS 2 bag with mcap storage (a name ending in .mcap: one plain MCAP file), ROS 2 sqlite3, or ROS 1 .bag",
    )


def build_config(args: argparse.Namespace) -> SimulationConfig:
    """The :class:`SimulationConfig` the options describe: defaults <- ``--scenario`` <- ``--realistic``
    <- ``--no-compass`` <- the other options (ConfigError for impossible values)."""
    data: dict = {"trajectory": {}, "odometry": {}, "lidar": {}, "movers": {}}
    for section, keys in world_presets(args).items():
        data.setdefault(section, {}).update(keys)
    data["trajectory"].update(waypoints=args.waypoints, steps=args.steps, distance_m=args.distance)
    data["lidar"].update(beams=args.beams, fov_deg=args.fov, max_range=args.max_range, range_noise=args.range_noise)
    data["movers"]["speed"] = args.mover_speed
    if args.movers is not None:
        data["movers"]["count"] = args.movers
    if args.mover_mode is not None:
        data["movers"]["mode"] = args.mover_mode
    return SimulationConfig.from_dict({**data, "seed": args.seed})


def run(args: argparse.Namespace) -> int:
    """Load the plan, simulate, save, and print a summary."""
    config = build_config(args)
    if args.bag is not None:
        check_bag_path(args.bag, args.bag_format)
    plan = load_floorplan(args.plan, args.resolution)
    start = time.perf_counter()
    sim = simulate(plan, config)
    elapsed = time.perf_counter() - start
    path = sim.save(args.out)
    bag = None
    if args.bag is not None:
        from mapping.outputs.export import write_relations, write_tum

        bag = write_bag(args.bag, bag_content(sim, plan, config), args.bag_format)
        stem = Path(args.out).with_suffix("")
        truth = [
            write_tum(f"{stem}.truth.tum", sim.times, sim.poses),
            write_relations(f"{stem}.relations", sim.times, sim.poses),
        ]
    returns = np.isfinite(sim.ranges)
    rows = [
        ("plan", f"{plan.name} ({plan.width} x {plan.height} cells at {plan.resolution:g} m)"),
        ("steps", f"{sim.steps} ({sim.times[-1]:.1f} s)"),
        ("distance", f"{sim.distance:.1f} m"),
        ("beams", f"{sim.angles.size} per scan, {100 * returns.mean():.1f} % returns"),
        (
            "movers",
            f"{sim.mover_positions.shape[1]} objects ({config.movers.mode}, {int(sim.object_fixture.sum())} doors "
            f"or furniture), {100 * (sim.labels > 0).mean():.2f} % of beams",
        ),
        ("seed", str(config.seed)),
        ("time", f"{elapsed:.1f} s"),
    ]
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    print(f"wrote {path}")
    if bag is not None:
        print(f"wrote {bag} ({args.bag_format}), and the truth for scoring: {truth[0]}, {truth[1]}")
    return 0


def bag_content(sim, plan, config: SimulationConfig) -> BagContent:
    """A simulated run as the content of a ROS bag: the robot's odometry and scans, and the truth beside them.

    The odometry is the run's dead reckoning from the true start pose, with the covariance of its
    noise model (:func:`~mapping.outputs.rosbag_writer.odometry_covariance`); the laser sits at
    ``base_link``'s origin.
    """
    from mapping.core.se2 import integrate

    odo = config.odometry
    if sim.mover_shape == "disc":
        size = (2.0 * sim.mover_radius, 2.0 * sim.mover_radius)
    else:
        size = tuple(float(v) for v in sim.mover_box_size)
    return BagContent(
        times=sim.times,
        ranges=sim.ranges,
        angles=sim.angles,
        range_min=config.lidar.min_range,
        range_max=config.lidar.max_range,
        odom_poses=integrate(sim.poses[0], sim.odometry),
        odom_covariance=odometry_covariance(
            sim.odometry, (odo.alpha1, odo.alpha2, odo.alpha3, odo.alpha4), (odo.rot_floor, odo.trans_floor)
        ),
        truth_poses=sim.poses,
        labels=sim.labels,
        mover_positions=sim.mover_positions,
        mover_headings=sim.mover_headings,
        mover_shape=sim.mover_shape,
        mover_size=size,
        plan=(plan.occupancy, plan.resolution, plan.origin),
        scan_time=float(sim.times[1] - sim.times[0]) if sim.steps > 1 else 0.0,
    )
