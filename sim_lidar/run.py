"""A whole simulated run, and its one-file storage (the sim_lidar I/O module: save and load only).

:func:`simulate` chains the stages, each with its own random generator spawned from
``numpy.random.default_rng(seed)`` (so changing the movers does not change the robot's path):

1. trajectory (:func:`sim_lidar.trajectory.plan_trajectory`),
2. odometry (:func:`sim_lidar.odometry.corrupt_odometry`),
3. compass (:func:`sim_lidar.odometry.compass_readings`),
4. movers (:func:`sim_lidar.movers.simulate_movers`), walking around the furniture,
5. lidar: per step ``k``, cast from the robot's pose at ``k`` against the plan and the objects at
   ``k`` along jittered beam angles (:func:`sim_lidar.lidar.jittered_angles`), then apply the
   surface faults (:func:`sim_lidar.lidar.surface_faults`, own generator) and the sensor model
   (:func:`sim_lidar.lidar.measure`),
6. scenery: doors and furniture (:func:`sim_lidar.scenarios.simulate_scenery`, simulated before
   the movers but drawn from a generator spawned after the original five, so that adding it
   changed no earlier draw), and the surface faults' generator.

The objects of a run are the movers (ids ``0..N-1``) followed by the fixtures; every beam has its
mover label and its class (:func:`sim_lidar.scenarios.beam_classes`).

A :class:`SimulatedRun` is saved as one compressed ``.npz`` with the configuration as JSON inside
and a format version; :meth:`SimulatedRun.load` refuses other versions and damaged files with a
:class:`~mapping.core.errors.DataFormatError`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from floorplans.floorplan import Floorplan
from mapping.core.errors import ConfigError, DataFormatError
from mapping.core.fileio import atomic_path
from sim_lidar.lidar import LidarConfig, beam_angles, jittered_angles, measure, surface_faults
from sim_lidar.movers import MoverConfig, MoverTracks, simulate_movers
from sim_lidar.odometry import OdometryConfig, compass_readings, corrupt_odometry
from sim_lidar.raycast import STATIC, Raycaster
from sim_lidar.scenarios import SceneryConfig, beam_classes, fixture_plan, simulate_scenery
from sim_lidar.trajectory import TrajectoryConfig, plan_trajectory

log = logging.getLogger(__name__)

FORMAT = "euclid-slam simulated run"
FORMAT_VERSION = 2
_READS_VERSIONS = (1, 2)  # version 1 runs have no fixtures: every labelled object moves
_STAGES = ("trajectory", "odometry", "compass", "movers", "lidar", "scenery", "faults")
_ARRAYS = (
    "times",
    "poses",
    "controls",
    "odometry",
    "compass",
    "angles",
    "ranges",
    "labels",
    "mover_positions",
    "mover_headings",
    "waypoints",
)
_ARRAYS_V2 = ("classes", "object_is_box", "object_sizes", "object_present", "object_fixture")


@dataclass
class SimulationConfig:
    """Every parameter of a simulated run. Validation raises :class:`~mapping.core.errors.ConfigError`."""

    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    movers: MoverConfig = field(default_factory=MoverConfig)
    scenery: SceneryConfig = field(default_factory=SceneryConfig)
    seed: int = 0  # seed of numpy.random.default_rng; each stage gets its own spawned generator

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ConfigError(f"SimulationConfig.seed must be an integer >= 0 (got {self.seed!r})")
        self.seed = int(self.seed)
        for name, cls in (
            ("trajectory", TrajectoryConfig),
            ("odometry", OdometryConfig),
            ("lidar", LidarConfig),
            ("movers", MoverConfig),
            ("scenery", SceneryConfig),
        ):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"SimulationConfig.{name} must be a {cls.__name__}")

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (JSON-ready)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SimulationConfig:
        """Rebuild from :meth:`to_dict` output (unknown keys raise ConfigError)."""
        parts = {}
        for name, sub in (
            ("trajectory", TrajectoryConfig),
            ("odometry", OdometryConfig),
            ("lidar", LidarConfig),
            ("movers", MoverConfig),
            ("scenery", SceneryConfig),
        ):
            values = dict(data.get(name, {}))
            known = {f.name for f in dataclasses.fields(sub)}
            extra = sorted(set(values) - known)
            if extra:
                raise ConfigError(f"SimulationConfig.{name}: unknown keys {', '.join(extra)}")
            for key in ("box_size", "door_period_s", "furniture_size"):
                if key in values and isinstance(values[key], list):
                    values[key] = tuple(values[key])
            parts[name] = sub(**values)
        return cls(**parts, seed=data.get("seed", 0))


@dataclass
class SimulatedRun:
    """The output of :func:`simulate`: ground truth, sensor readings and the configuration.

    Attributes
    ----------
    config
        :meth:`SimulationConfig.to_dict` of the run's configuration.
    plan_name, plan_source
        The floor plan's name and the file it came from ('' when built in memory).
    times
        ``(T,)`` seconds.
    poses
        ``(T, 3)`` true robot poses.
    controls
        ``(T, 2)`` true ``(v, omega)``; row ``k`` moved pose ``k - 1`` to ``k`` (row 0 zero).
    odometry
        ``(T, 3)`` measured increments in the frame of the previous pose (row 0 zero).
    compass
        ``(T,)`` measured headings, NaN without a compass.
    angles
        ``(B,)`` nominal beam angles in the robot frame.
    ranges
        ``(T, B)`` float64 measured ranges in metres, NaN for no return.
    labels
        ``(T, B)`` int16 true beam labels (NO_RETURN -1, STATIC 0, object k is k + 1).
    mover_positions
        ``(T, N, 2)`` object centres (movers, then fixtures).
    mover_headings
        ``(T, N)`` object headings (a box's yaw).
    mover_shape
        ``'disc'`` or ``'box'``; with ``mover_radius`` or ``mover_box_size`` (metres).
    waypoints
        ``(M, 2)`` the robot's waypoints in tour order.
    classes
        ``(T, B)`` int8 beam classes (:mod:`sim_lidar.scenarios`: -1 no return, 0 static,
        1 moving, 2 semi-static).
    object_is_box, object_sizes, object_present, object_fixture
        Per object: box or disc, ``(N, 2)`` size, ``(T, N)`` presence, fixture (door, furniture).
    """

    config: dict[str, Any]
    plan_name: str
    plan_source: str
    times: NDArray[np.float64]
    poses: NDArray[np.float64]
    controls: NDArray[np.float64]
    odometry: NDArray[np.float64]
    compass: NDArray[np.float64]
    angles: NDArray[np.float64]
    ranges: NDArray[np.float64]
    labels: NDArray[np.int16]
    mover_positions: NDArray[np.float64]
    mover_headings: NDArray[np.float64]
    mover_shape: str
    mover_radius: float
    mover_box_size: tuple[float, float]
    waypoints: NDArray[np.float64]
    classes: NDArray[np.int8] | None = None
    object_is_box: NDArray[np.bool_] | None = None
    object_sizes: NDArray[np.float64] | None = None
    object_present: NDArray[np.bool_] | None = None
    object_fixture: NDArray[np.bool_] | None = None

    def __post_init__(self) -> None:
        if self.object_is_box is None:
            tracks = MoverTracks(
                self.mover_positions, self.mover_headings, self.mover_shape, self.mover_radius, self.mover_box_size
            )
            self.object_is_box, self.object_sizes = tracks.is_box, tracks.sizes
            self.object_present, self.object_fixture = tracks.present, tracks.fixture
        if self.classes is None:
            # no fixtures: every labelled object is taken as moving (the meaning of version 1)
            self.classes = np.where(self.labels < 0, -1, np.where(self.labels > 0, 1, 0)).astype(np.int8)

    @property
    def steps(self) -> int:
        """Number of time steps ``T``."""
        return int(self.times.shape[0])

    @property
    def distance(self) -> float:
        """Metres the robot travelled (from the true controls)."""
        dt = float(self.times[1] - self.times[0]) if self.steps > 1 else 0.0
        return float(np.sum(self.controls[:, 0]) * dt)

    @property
    def movers(self) -> MoverTracks:
        """The movers as :class:`~sim_lidar.movers.MoverTracks` (``shapes_at(k)`` for ray casting)."""
        return MoverTracks(
            self.mover_positions,
            self.mover_headings,
            self.mover_shape,
            self.mover_radius,
            self.mover_box_size,
            self.object_is_box,
            self.object_sizes,
            self.object_present,
            self.object_fixture,
        )

    # ------------------------------------------------------------------ I/O
    def save(self, path: str | Path) -> Path:
        """Write the run to one compressed ``.npz`` file, atomically. Returns the path written."""
        final = Path(path)
        meta = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "config": self.config,
            "plan_name": self.plan_name,
            "plan_source": self.plan_source,
            "mover_shape": self.mover_shape,
            "mover_radius": self.mover_radius,
            "mover_box_size": list(self.mover_box_size),
        }
        arrays = {name: getattr(self, name) for name in _ARRAYS + _ARRAYS_V2}
        with atomic_path(final) as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, meta=np.array(json.dumps(meta)), **arrays)
        return final

    @classmethod
    def load(cls, path: str | Path) -> SimulatedRun:
        """Read a run written by :meth:`save`.

        Raises
        ------
        DataFormatError
            For a missing, truncated or corrupt file, another format or another format version.
        """
        p = Path(path)
        if not p.is_file():
            raise DataFormatError(f"{p}: no such simulated run; create one with 'euclid-slam simulate'")
        try:
            with np.load(p, allow_pickle=False) as data:
                if "meta" not in data.files:
                    raise DataFormatError(
                        f"{p}: not a simulated run (no metadata); create one with 'euclid-slam simulate'"
                    )
                meta = json.loads(str(data["meta"][()]))
                if not isinstance(meta, dict) or meta.get("format") != FORMAT:
                    raise DataFormatError(f"{p}: not a simulated run (format {meta.get('format')!r}); pass a run .npz")
                if meta.get("version") not in _READS_VERSIONS:
                    raise DataFormatError(
                        f"{p}: simulated-run format version {meta.get('version')!r}, this program reads version "
                        f"{FORMAT_VERSION}; simulate the run again"
                    )
                missing = [name for name in _ARRAYS if name not in data.files]
                if missing:
                    raise DataFormatError(f"{p}: the run lacks {', '.join(missing)}; simulate the run again")
                arrays = {name: data[name] for name in _ARRAYS}
                if meta["version"] >= 2:
                    missing = [name for name in _ARRAYS_V2 if name not in data.files]
                    if missing:
                        raise DataFormatError(f"{p}: the run lacks {', '.join(missing)}; simulate the run again")
                    arrays.update({name: data[name] for name in _ARRAYS_V2})
        except DataFormatError:
            raise
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
            raise DataFormatError(
                f"{p}: the simulated run is truncated or corrupt ({type(exc).__name__}); simulate it again"
            ) from None
        run = cls(
            config=meta["config"],
            plan_name=str(meta["plan_name"]),
            plan_source=str(meta["plan_source"]),
            mover_shape=str(meta["mover_shape"]),
            mover_radius=float(meta["mover_radius"]),
            mover_box_size=tuple(float(v) for v in meta["mover_box_size"]),
            **arrays,
        )
        run._check_shapes(p)
        return run

    def _check_shapes(self, where: Path) -> None:
        T = self.times.shape[0]
        B = self.angles.shape[0]
        expected = {
            "poses": (T, 3),
            "controls": (T, 2),
            "odometry": (T, 3),
            "compass": (T,),
            "ranges": (T, B),
            "labels": (T, B),
        }
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise DataFormatError(
                    f"{where}: {name} has shape {getattr(self, name).shape}, expected {shape}; simulate the run again"
                )
        if self.mover_positions.ndim != 3 or self.mover_positions.shape[0] != T:
            raise DataFormatError(f"{where}: mover_positions has shape {self.mover_positions.shape}; simulate again")


def simulate(plan: Floorplan, config: SimulationConfig) -> SimulatedRun:
    """Simulate a lidar run through a floor plan (stages in the module docstring).

    Parameters
    ----------
    plan
        The floor plan.
    config
        Every parameter, with the seed.

    Returns
    -------
    SimulatedRun

    Raises
    ------
    ConfigError
        When the robot, its waypoints or the movers do not fit in the plan.
    """
    rngs = dict(zip(_STAGES, np.random.default_rng(config.seed).spawn(len(_STAGES)), strict=True))
    traj = plan_trajectory(plan, config.trajectory, rngs["trajectory"])
    dt = float(traj.times[1] - traj.times[0]) if traj.times.shape[0] > 1 else 0.1
    odometry = corrupt_odometry(traj.poses, config.odometry, rngs["odometry"])
    compass = compass_readings(traj.poses, config.odometry, rngs["compass"], dt)
    robot_radius = config.trajectory.robot_radius
    scenery = simulate_scenery(plan, traj.poses, traj.times, config.scenery, rngs["scenery"], robot_radius)
    people = simulate_movers(
        fixture_plan(plan, scenery), traj.poses, traj.times, config.movers, rngs["movers"], robot_radius=robot_radius
    )
    movers = MoverTracks.concat(people, scenery) if scenery.count else people
    lidar = config.lidar
    angles = beam_angles(lidar)
    caster = Raycaster(plan)
    T, B = traj.poses.shape[0], angles.shape[0]
    ranges = np.empty((T, B), dtype=np.float64)
    labels = np.empty((T, B), dtype=np.int16)
    rng_lidar, rng_faults = rngs["lidar"], rngs["faults"]
    full_turn = lidar.fov_deg >= 360.0
    for k in range(T):
        x, y, theta = traj.poses[k]
        cast_angles = jittered_angles(angles, lidar, rng_lidar) + theta
        shapes = movers.shapes_at(k) if movers.count else None
        r_true, lab = caster.cast((x, y), cast_angles, lidar.max_range, shapes)
        dark = _dark_hits(plan, x, y, cast_angles, r_true, lab)
        r_true, lab = surface_faults(r_true, lab, dark, lidar, rng_faults, full_turn)
        ranges[k], labels[k] = measure(r_true, lab, lidar, rng_lidar)
    classes = beam_classes(labels, movers, dt)
    log.info("simulated %d steps (%.1f m) with %d objects on '%s'", T, traj.distance, movers.count, plan.name)
    return SimulatedRun(
        config=config.to_dict(),
        plan_name=plan.name,
        plan_source=str(plan.source) if plan.source is not None else "",
        times=traj.times,
        poses=traj.poses,
        controls=traj.controls,
        odometry=odometry,
        compass=compass,
        angles=angles,
        ranges=ranges,
        labels=labels,
        mover_positions=movers.positions,
        mover_headings=movers.headings,
        mover_shape=movers.shape,
        mover_radius=float(movers.radius),
        mover_box_size=tuple(float(v) for v in movers.box_size),
        waypoints=traj.waypoints,
        classes=classes,
        object_is_box=movers.is_box,
        object_sizes=movers.sizes,
        object_present=movers.present,
        object_fixture=movers.fixture,
    )


def _dark_hits(
    plan: Floorplan,
    x: float,
    y: float,
    world_angles: NDArray[np.float64],
    r_true: NDArray[np.float64],
    labels: NDArray[np.int16],
) -> NDArray[np.bool_] | None:
    """Beams whose true hit is a wall cell marked dark (None when the plan marks none)."""
    if plan.dark is None:
        return None
    ok = (labels == STATIC) & np.isfinite(r_true)
    out = np.zeros(r_true.shape[0], dtype=bool)
    if not ok.any():
        return out
    r = r_true[ok] + 0.25 * plan.resolution  # a quarter cell past the boundary: inside the hit cell
    a = world_angles[ok]
    # the cell of each hit point, as Floorplan.world_to_cell computes it (without its (N, 2) stacking)
    ox, oy = float(plan.origin[0]), float(plan.origin[1])
    ix = np.floor((x + r * np.cos(a) - ox) / plan.resolution).astype(np.int64)
    iy = np.floor((y + r * np.sin(a) - oy) / plan.resolution).astype(np.int64)
    inside = (ix >= 0) & (ix < plan.width) & (iy >= 0) & (iy < plan.height)
    hit = np.zeros(ix.shape[0], dtype=bool)
    hit[inside] = plan.dark[iy[inside], ix[inside]]
    out[ok] = hit
    return out
