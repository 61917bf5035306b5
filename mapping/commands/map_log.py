"""Map a real 2D lidar log (CARMEN or GMapping .gfs) with the same mapper as map_floorplan.

The pipeline, as a flat list of named steps: ``_read`` the log, ``_motion_input`` (the odometry
increments the mapper is given, per ``--odometry``), ``_run_mapper`` scan by scan with the recorder
injected, ``_evaluate`` (run figures and, for a ``.gfs`` log, the distance to GMapping's best
particle; never ground truth), ``_write_outputs``. Every file is written atomically.

Odometry modes (the motion input of the UKF prediction and of the Euclidean gate):

- ``log``: the increments of the poses the log attaches to its scans, as they are (CARMEN: the
  laser pose, which in the Intel log is GMapping's corrected pose; ``.gfs``: the raw odometry).
- ``none``: no odometry; a constant-velocity prediction (the previous estimated increment) and
  scan matching only, with a larger assumed motion noise. On sparse logs the prediction starts
  a correlative search (:mod:`mapping.estimation.correlative`) on a local map of the last scans
  (:class:`LocalMap`) before the ICP.
- ``perturbed``: the log's increments corrupted by documented noise
  (:func:`mapping.estimation.kiss_odometry.perturb_increments`: std ``trans_frac`` of the step length on dx
  and dy, ``rot_deg_per_m`` degrees per metre on dtheta; defaults 5 % and 2 deg/m), with ``--seed``.
- ``kiss-icp``: KISS-ICP lidar odometry run on the scans themselves (its own constant-velocity
  prediction, no wheel odometry), whose increments are the motion input.

Before each mapper step the scan is pre-aligned to the static map built so far, coarse to fine
(:func:`prealign`, :class:`PrealignConfig`, off with ``--no-prealign``), starting from the previous
estimate composed with the motion input; the increment to the aligned pose is what the mapper is
given. The mapper's own association has one cut-off, which cannot both capture the errors of
scans far apart (Intel: 3.35 s, 0.67 m and 22 deg between scans) and stay precise.

Each mode has its own assumed motion noise (:func:`mode_defaults`). Logs whose scans are more
than ``sparse_interval_s`` (2 s) apart get the gate ``sparse_gate`` and the pre-alignment
``sparse_prealign`` instead (:func:`sparse_log`; Intel, 3.35 s); a ``--config`` YAML can
override any option.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapping.commands.argtypes import float_in, nonneg_int
from mapping.commands.map_floorplan import DEFAULT_GATE, RecordingConfig, _progress, add_output_arguments, write_json
from mapping.core.errors import ConfigError, DataFormatError
from mapping.core.fileio import ensure_dir
from mapping.estimation import gate as gate_mod
from mapping.estimation.correlative import CorrelativeConfig
from mapping.estimation.gate import GateConfig
from mapping.estimation.kiss_odometry import KissOdometryConfig
from mapping.estimation.mapper import MapperConfig
from mapping.estimation.occupancy import OccupancyConfig
from mapping.estimation.prealign import PrealignConfig, align_se2, apply_transform, clip_increment, prealign
from mapping.estimation.scan_filter import FilterNoise, PointMap, ScanFilterConfig, densified_scan_points
from mapping.outputs.configio import from_dict, merge, read_yaml_config, to_dict, write_yaml_config

log = logging.getLogger(__name__)

ODOMETRY_MODES = ("log", "none", "perturbed", "kiss-icp")
DEFAULT_ODOMETRY = "log"


# ---------------------------------------------------------------------- configuration
@dataclass
class PerturbationConfig:
    """The noise added to the log's increments in ``--odometry perturbed`` (std per step)."""

    trans_frac: float = 0.05  # std of the noise on dx and on dy, fraction of the step length
    rot_deg_per_m: float = 2.0  # std of the noise on dtheta, degrees per metre of step length

    def __post_init__(self) -> None:
        for name in ("trans_frac", "rot_deg_per_m"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"perturbation.{name}={value!r}: must be a finite number >= 0")


@dataclass
class LogGridConfig:
    """The frame of the maps: the extent of the log's poses plus a margin."""

    resolution: float = 0.05  # m per occupancy cell
    margin_m: float | None = None  # m around the poses' extent; None: the longest return in the log

    def __post_init__(self) -> None:
        if not (math.isfinite(self.resolution) and 0.0 < self.resolution <= 10.0):
            raise ConfigError(f"grid.resolution={self.resolution!r}: give metres per cell in (0, 10]")
        if self.margin_m is not None and not (math.isfinite(self.margin_m) and self.margin_m >= 0.0):
            raise ConfigError(f"grid.margin_m={self.margin_m!r}: give metres >= 0, or null for the longest return")


@dataclass
class LogRunConfig:
    """The effective configuration of one map_log run (written as config.yaml)."""

    odometry: str = DEFAULT_ODOMETRY  # one of ODOMETRY_MODES
    seed: int = 0  # seed of the perturbation noise (--odometry perturbed)
    max_range: float | None = None  # m; readings at or beyond are no returns; None: the log's own
    velocity_factor: float = 1.0  # --odometry none: the prediction is this times the previous increment
    max_step_m: float = 2.0  # m; --odometry none: the constant-velocity step is clipped to this length
    max_turn_deg: float = 60.0  # deg; --odometry none: and its rotation to this angle
    # scans farther apart than sparse_interval_s (median) get sparse_gate and sparse_prealign, unless
    # --gate / the config file chose a gate / prealign options; None: keep (see sparse_log)
    sparse_interval_s: float = 2.0  # s
    sparse_gate: str | None = "none"
    sparse_prealign: PrealignConfig | None = field(
        default_factory=lambda: PrealignConfig(
            cutoffs_m=(1.0, 0.5, 0.3, 0.2, 0.12, 0.08, 0.06), prior_weight=0.0, point_to_line_m=0.12
        )
    )
    # --odometry none on sparse scans: constant velocity, a correlative search of +-1.2 m and
    # +-60 deg around it on a local map of the last 20 scans, then the sparse ICP (Intel: 0.130 m)
    sparse_none_velocity_factor: float | None = 1.0
    sparse_none_prealign: PrealignConfig | None = field(
        default_factory=lambda: PrealignConfig(
            cutoffs_m=(1.0, 0.5, 0.3, 0.2, 0.12, 0.08, 0.06),
            prior_weight=0.0,
            point_to_line_m=0.12,
            correlative=CorrelativeConfig(enabled=True),
            local_scans=20,
        )
    )
    perturbation: PerturbationConfig = field(default_factory=PerturbationConfig)
    kiss: KissOdometryConfig = field(
        default_factory=lambda: KissOdometryConfig(voxel_size=0.2, max_range=80.0, fixed_threshold=0.3)
    )  # the steadiest KISS-ICP setting on Intel (docs/real_logs.md)
    grid: LogGridConfig = field(default_factory=LogGridConfig)
    prealign: PrealignConfig = field(default_factory=PrealignConfig)
    mapper: MapperConfig = field(default_factory=MapperConfig)
    # a 1.5 Mcell grid costs about 0.1 s to record; Intel's scans are 3.35 s apart
    recording: RecordingConfig = field(default_factory=lambda: RecordingConfig(occupancy_every_s=30.0))

    def __post_init__(self) -> None:
        if self.odometry not in ODOMETRY_MODES:
            raise ConfigError(f"odometry={self.odometry!r}: choose one of {', '.join(ODOMETRY_MODES)}")
        if int(self.seed) < 0:
            raise ConfigError(f"seed={self.seed}: use a whole number >= 0")
        if self.max_range is not None and not (math.isfinite(self.max_range) and self.max_range > 0.0):
            raise ConfigError(f"max_range={self.max_range!r}: give metres > 0, or null for the log's own")
        if not (math.isfinite(self.velocity_factor) and 0.0 <= self.velocity_factor <= 1.0):
            raise ConfigError(f"velocity_factor={self.velocity_factor!r}: must be in [0, 1] (1: constant velocity)")
        if self.sparse_gate is not None and self.sparse_gate not in gate_mod.GATES:
            raise ConfigError(f"sparse_gate={self.sparse_gate!r}: choose one of {', '.join(gate_mod.GATES)}, or null")
        v = self.sparse_none_velocity_factor
        if v is not None and not (math.isfinite(v) and 0.0 <= v <= 1.0):
            raise ConfigError(f"sparse_none_velocity_factor={v!r}: must be in [0, 1], or null")
        for name in ("max_step_m", "max_turn_deg", "sparse_interval_s"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"{name}={value!r}: must be a positive finite number")


def mode_defaults(odometry: str, perturbation: PerturbationConfig | None = None) -> MapperConfig:
    """The mapper configuration used for real logs with the motion input ``odometry``.

    The assumed motion noise (:class:`~mapping.estimation.scan_filter.FilterNoise`, Thrun et al. 2005,
    Table 5.6) covers the error of the motion input: for ``perturbed`` the configured perturbation
    (a lateral error of ``trans_frac`` of the step is a rotation of about ``trans_frac`` rad of the
    direction of travel, hence ``alpha1``); for ``none`` the change of velocity between scans; for
    ``kiss-icp`` a few centimetres and a degree. The gate's ``epsilon`` grows with that
    uncertainty. The association cut-off stays narrow (0.15 m): the coarse part of the match is
    the pre-alignment's (:class:`PrealignConfig`); a wide cut-off in the mapper's own update lets
    wrong associations pull a good prediction off (measured on Intel: an exact increment ends
    0.23 m off with 0.4 m, 0.02 m off with 0.15 m).
    """
    p = perturbation if perturbation is not None else PerturbationConfig()
    if odometry == "log":
        noise = FilterNoise(alpha1=0.05**2, alpha2=0.05**2, alpha3=0.05**2, alpha4=0.02**2, range_sigma=0.02)
        flt = ScanFilterConfig(voxel_size=0.05, max_correspondence=0.15, iterations=5)
    elif odometry == "perturbed":
        lateral = max(p.trans_frac, 1e-3)
        rot = max(math.radians(p.rot_deg_per_m), 1e-3)
        noise = FilterNoise(
            alpha1=lateral**2,
            alpha2=rot**2 + lateral**2,
            alpha3=2.0 * p.trans_frac**2 + 1e-4,
            alpha4=0.02**2,
            rot_floor=0.005,
            trans_floor=0.01,
            range_sigma=0.02,
        )
        flt = ScanFilterConfig(voxel_size=0.05, max_correspondence=0.15, iterations=6)
    elif odometry == "none":
        noise = FilterNoise(
            alpha1=0.3**2,
            alpha2=0.3**2,
            alpha3=0.3**2,
            alpha4=0.1**2,
            rot_floor=math.radians(10.0),
            trans_floor=0.25,
            range_sigma=0.02,
        )
        flt = ScanFilterConfig(voxel_size=0.05, max_correspondence=0.15, iterations=10)
    elif odometry == "kiss-icp":
        noise = FilterNoise(
            alpha1=0.05**2,
            alpha2=0.05**2,
            alpha3=0.05**2,
            alpha4=0.02**2,
            rot_floor=0.01,
            trans_floor=0.02,
            range_sigma=0.02,
        )
        flt = ScanFilterConfig(voxel_size=0.05, max_correspondence=0.15, iterations=6)
    else:
        raise ConfigError(f"odometry={odometry!r}: choose one of {', '.join(ODOMETRY_MODES)}")
    return MapperConfig(gate=GateConfig(name=DEFAULT_GATE), filter=flt, occupancy=OccupancyConfig(), noise=noise)


# ---------------------------------------------------------------------- arguments
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``map_log.py`` / ``euclid-slam map-log``."""
    parser.add_argument("log", metavar="LOG", type=Path, help="CARMEN log or GMapping .gfs file (plain or gzip)")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: out/<log stem>_<odometry>/)")
    parser.add_argument(
        "--gate",
        choices=gate_mod.GATES,
        default=None,
        help=f"moving-point gate (default: {DEFAULT_GATE}, none for scans over 2 s apart, or the --config file's)",
    )
    parser.add_argument(
        "--odometry",
        choices=ODOMETRY_MODES,
        default=DEFAULT_ODOMETRY,
        help="motion input: the log's increments, none (constant velocity), the log's increments perturbed "
        "(5 %% of distance, 2 deg/m), or KISS-ICP lidar odometry",
    )
    parser.add_argument("--seed", type=nonneg_int, default=None, help="seed of the perturbation noise (default 0)")
    parser.add_argument(
        "--resolution", type=float_in(0, 10, True), default=None, help="m per occupancy cell (default 0.05)"
    )
    parser.add_argument(
        "--max-range",
        type=float_in(0, 1000, True),
        default=None,
        help="m; readings at or beyond are no returns (default: the log's own, else 80)",
    )
    parser.add_argument(
        "--no-prealign",
        action="store_true",
        help="give the mapper the motion input as it is, without the coarse-to-fine scan-to-map pre-alignment",
    )
    parser.add_argument("--lenient", action="store_true", help="skip and count malformed log lines instead of failing")
    parser.add_argument(
        "--kiss-baseline",
        action="store_true",
        help="also run KISS-ICP on the same scans with the same motion input as initial guess (kiss_icp.tum)",
    )
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        help="YAML file of options (keys: odometry, seed, max_range, perturbation, kiss, grid, prealign, mapper, "
        "recording, sparse_interval_s, sparse_gate, sparse_prealign)",
    )
    add_output_arguments(parser)


def build_config(args: argparse.Namespace) -> LogRunConfig:
    """Mode defaults <- ``--config`` YAML <- command-line options."""
    user = read_yaml_config(args.config) if args.config is not None else {}
    odometry = args.odometry if args.odometry != DEFAULT_ODOMETRY or "odometry" not in user else user["odometry"]
    if odometry not in ODOMETRY_MODES:
        raise ConfigError(f"odometry={odometry!r}: choose one of {', '.join(ODOMETRY_MODES)}")
    perturbation = from_dict(PerturbationConfig, user.get("perturbation") or {}, "perturbation")
    data = to_dict(LogRunConfig(odometry=odometry, mapper=mode_defaults(odometry, perturbation)))
    data = merge(data, user)
    data["odometry"] = odometry
    if args.seed is not None:
        data["seed"] = args.seed
    if args.max_range is not None:
        data["max_range"] = args.max_range
    if args.resolution is not None:
        data["grid"]["resolution"] = args.resolution
    if args.no_prealign:
        data["prealign"]["enabled"] = False
    if args.gate is not None:
        data["mapper"]["gate"]["name"] = args.gate
    if args.gate is not None or "name" in ((user.get("mapper") or {}).get("gate") or {}):
        data["sparse_gate"] = None  # a gate chosen by the user is kept whatever the scan interval
    if user.get("prealign"):
        data["sparse_prealign"] = data["sparse_none_prealign"] = None  # and so are pre-alignment options
    if "velocity_factor" in user:
        data["sparse_none_velocity_factor"] = None
    return from_dict(LogRunConfig, data)


def sparse_log(config: LogRunConfig, times: NDArray[np.float64]) -> LogRunConfig:
    """``config`` for scans farther apart than ``sparse_interval_s``: ``sparse_gate`` and ``sparse_prealign``.

    The gates test each scan against the previous one (the adaptive one also against the map made
    so far). Scans seconds apart (Intel: 3.35 s, 0.67 m and 22 deg) predict each other poorly and
    the adaptive gate withholds about a tenth of the points (Intel: 5 % moving, 5 % unconfirmed),
    most of them static. The pre-alignment's pull towards the prediction, which keeps dense scans
    from sliding along a corridor, leaves part of a large step's error in the pose; and
    point-to-line steps at the fine cut-offs, more precise on walls, drift on cluttered dense scans.
    Measured on Intel, perturbed, seeds 1..10: 0.128-0.132 m (seeds 1..5) with the dense
    defaults, 0.1244-0.1252 m with these; on CSAIL (0.86 s apart, dense defaults kept) 0.29 m to
    GMapping's best particle, against 3.1 m with the sparse pre-alignment (5.0 m with gate none as
    well). BENCHMARKS.md, "Real logs (issue 7)", has the figures.
    """
    dt = float(np.median(np.abs(np.diff(times)))) if len(times) > 1 else 0.0
    if dt <= config.sparse_interval_s:
        return config
    mapper, prealign_cfg = config.mapper, config.prealign
    if config.sparse_gate is not None and mapper.gate.name != config.sparse_gate:
        log.info("scans %.2f s apart: gate %s instead of %s", dt, config.sparse_gate, mapper.gate.name)
        mapper = replace(mapper, gate=replace(mapper.gate, name=config.sparse_gate))
    sparse_prealign, velocity = config.sparse_prealign, config.velocity_factor
    if config.odometry == "none":
        sparse_prealign = config.sparse_none_prealign
        if config.sparse_none_velocity_factor is not None:
            velocity = config.sparse_none_velocity_factor
    if sparse_prealign is not None:
        prealign_cfg = replace(sparse_prealign, enabled=config.prealign.enabled)
    return replace(config, mapper=mapper, prealign=prealign_cfg, velocity_factor=velocity)


# ---------------------------------------------------------------------- pipeline steps
@dataclass
class MotionInput:
    """The motion input of one run: increments per scan (row 0 zero), or None for ``none``."""

    increments: NDArray[np.float64] | None  # (S, 3) or None (constant velocity, computed online)
    poses: NDArray[np.float64] | None  # (S, 3) their dead reckoning (KISS-ICP: its poses), or None
    seconds: float  # wall time to compute them


@dataclass
class LogMapRun:
    """Everything one mapper pass over a log produced."""

    poses: NDArray[np.float64]  # (S, 3)
    covariances: NDArray[np.float64]  # (S, 3, 3)
    gate_labels: NDArray[np.int8]  # (S, B)
    total_ms: NDArray[np.float64]  # (S,)
    stage_ms: dict[str, NDArray[np.float64]]
    points_used: NDArray[np.int64]  # (S,)
    mapper: Any


def _read(args: argparse.Namespace, config: LogRunConfig):
    from mapping.sources.logreader import read_log

    lidar_log = read_log(args.log, lenient=args.lenient, max_range=config.max_range)
    if len(lidar_log.scans) < 2:
        raise DataFormatError(f"{args.log}: the log has {len(lidar_log.scans)} scan; mapping needs at least 2")
    return lidar_log


def motion_input(scans, config: LogRunConfig) -> MotionInput:
    """The increments the mapper is given, for ``config.odometry`` (see the module docstring)."""
    from mapping.core.se2 import integrate
    from mapping.estimation.kiss_odometry import perturb_increments, pose_increments, run_kiss_odometry

    t0 = time.perf_counter()
    start = scans.poses[0]
    mode = config.odometry
    if mode == "none":
        return MotionInput(None, None, 0.0)
    if mode == "kiss-icp":
        poses = run_kiss_odometry(scans.ranges, scans.angles, config.kiss, None, initial_pose=start)
        return MotionInput(pose_increments(poses), poses, time.perf_counter() - t0)
    u = pose_increments(scans.poses)
    if mode == "perturbed":
        p = config.perturbation
        u = perturb_increments(u, np.random.default_rng(config.seed), p.trans_frac, p.rot_deg_per_m)
        u[0] = 0.0
    return MotionInput(u, integrate(start, u), time.perf_counter() - t0)


def grid_spec(poses: NDArray[np.float64], ranges: NDArray[np.float64], grid: LogGridConfig):
    """The map frame: the extent of ``poses`` plus the margin (default the longest return), on whole cells."""
    from mapping.estimation.mapper import GridSpec

    margin = grid.margin_m
    if margin is None:
        finite = ranges[np.isfinite(ranges)]
        margin = float(finite.max()) if finite.size else 1.0
    margin += 2.0 * grid.resolution
    lo = poses[:, :2].min(axis=0) - margin
    hi = poses[:, :2].max(axis=0) + margin
    res = grid.resolution
    lo = np.floor(lo / res) * res
    width, height = (int(v) for v in np.ceil((hi - lo) / res))
    if width * height > 100_000_000:
        raise ConfigError(
            f"the map would have {width} x {height} cells; use a coarser --resolution or a shorter --max-range"
        )
    return GridSpec(shape=(height, width), resolution=res, origin=(float(lo[0]), float(lo[1]), 0.0))


class LocalMap:
    """The points of the recent scans placed with their estimates: the target of a local pre-alignment.

    Like KISS-ICP's local map: once the trajectory has drifted, a place seen again holds two
    copies of its walls in the static map, and a scan matched to both is pulled between them; a
    map of the recent scans alone holds one. Points are densified along surfaces as the static
    map's (:func:`mapping.estimation.scan_filter.densified_scan_points`).
    """

    def __init__(self, n: int, config: ScanFilterConfig) -> None:
        self.config = config
        self.scans: deque[NDArray[np.float64]] = deque(maxlen=int(n))

    def add(self, pose, ranges, angles, mask) -> None:
        """Add a scan's ``mask`` returns, seen from ``pose``."""
        self.scans.append(densified_scan_points(pose, ranges, angles, mask, self.config))

    def point_map(self):
        """A :class:`~mapping.estimation.scan_filter.PointMap` of the stored points (the static map's voxel)."""
        pts = np.vstack(self.scans) if self.scans else np.zeros((0, 2))
        v = self.config.voxel_size
        lo = pts.min(axis=0) - 2 * v if len(pts) else np.zeros(2)
        hi = pts.max(axis=0) + 2 * v if len(pts) else np.ones(2)
        point_map = PointMap((lo[0], hi[0], lo[1], hi[1]), v)
        point_map.insert(pts)
        return point_map


def _run_mapper(scans, motion: MotionInput, config: LogRunConfig, recorder, progress: bool) -> LogMapRun:
    from mapping.core.se2 import relative
    from mapping.estimation.gate import MOVING, NO_RETURN, STATIC, UNCONFIRMED
    from mapping.estimation.kiss_odometry import compose, scan_points
    from mapping.estimation.mapper import Mapper

    start = scans.poses[0]  # the map frame is the log's frame, anchored at the first scan
    mapper = Mapper(config.mapper, grid_spec(scans.poses, scans.ranges, config.grid), start)
    S, B = scans.ranges.shape
    poses = np.empty((S, 3))
    covs = np.empty((S, 3, 3))
    labels = np.empty((S, B), dtype=np.int8)
    total = np.empty(S)
    used = np.zeros(S, dtype=np.int64)
    stages = {"gate": np.empty(S), "update": np.empty(S), "occupancy": np.empty(S)}
    prealign_ms = np.zeros(S)
    angles = scans.angles
    cos_a, sin_a = np.cos(angles), np.sin(angles)
    no_truth = np.full(3, np.nan)
    no_movers = np.empty((0, 2))
    odo = motion.poses
    n_local = int(config.prealign.local_scans)
    local = LocalMap(n_local, config.mapper.filter) if n_local > 0 else None
    bar = _progress(S, f"mapping {scans.kind} ({config.odometry})", progress)
    for k in range(S):
        if motion.increments is not None:
            u = motion.increments[k]
        elif k >= 2:  # constant velocity: the previous estimated increment, within the robot's limits
            u = config.velocity_factor * relative(poses[k - 2], poses[k - 1])
            u = clip_increment(u, config.max_step_m, config.max_turn_deg)
        else:
            u = np.zeros(3)
        if config.prealign.enabled and k >= 1:
            t0 = time.perf_counter()
            guess = compose(poses[k - 1], u)
            target = mapper.filter.map if local is None else local.point_map()
            aligned, _ = prealign(target, guess, scan_points(scans.ranges[k], angles), config.prealign)
            u = relative(poses[k - 1], aligned)
            prealign_ms[k] = 1e3 * (time.perf_counter() - t0)
        res = mapper.step(scans.ranges[k], angles, u)
        if local is not None:
            local.add(res.pose, scans.ranges[k], angles, res.labels != MOVING)
        poses[k], covs[k], labels[k] = res.pose, res.covariance, res.labels
        total[k], used[k] = res.total_ms + prealign_ms[k], res.points_used
        stages["gate"][k], stages["update"][k], stages["occupancy"][k] = res.gate_ms, res.update_ms, res.occupancy_ms
        r = scans.ranges[k]
        ok = np.isfinite(r)
        c, s = math.cos(res.pose[2]), math.sin(res.pose[2])
        pts = np.column_stack(
            [
                res.pose[0] + r[ok] * (c * cos_a[ok] - s * sin_a[ok]),
                res.pose[1] + r[ok] * (s * cos_a[ok] + c * sin_a[ok]),
            ]
        )
        lab = res.labels[ok]
        scalars = {
            "counts/static": float(np.count_nonzero(lab == STATIC)),
            "counts/moving": float(np.count_nonzero(lab == MOVING)),
            "counts/unconfirmed": float(np.count_nonzero(lab == UNCONFIRMED)),
            "counts/no_return": float(np.count_nonzero(res.labels == NO_RETURN)),
            "counts/points_used": float(res.points_used),
            "timing/ms_per_scan": res.total_ms,
        }
        recorder.log_scan(
            k,
            float(scans.times[k] - scans.times[0]),
            pts,
            lab,
            res.pose,
            res.covariance,
            no_truth,
            odo[k] if odo is not None else no_truth,
            no_movers,
            scalars,
        )
        if recorder.wants_occupancy(k):
            grid = mapper.occupancy_grid()
            recorder.log_occupancy(
                k,
                float(scans.times[k] - scans.times[0]),
                lambda g=grid: np.where(g.observed(), g.probability(), np.nan),  # unknown drawn as unknown
                grid.resolution,
                grid.origin,
            )
        bar.update(1)
    bar.close()
    stages["prealign"] = prealign_ms
    return LogMapRun(poses, covs, labels, total, stages, used, mapper)


def kiss_baseline(scans, motion: MotionInput, config: LogRunConfig) -> tuple[NDArray[np.float64], float]:
    """KISS-ICP on the same scans with the run's motion input as initial guess (None: constant velocity)."""
    from mapping.estimation.kiss_odometry import run_kiss_odometry

    if config.odometry == "kiss-icp" and motion.poses is not None:
        return motion.poses, motion.seconds
    t0 = time.perf_counter()
    poses = run_kiss_odometry(scans.ranges, scans.angles, config.kiss, motion.increments, initial_pose=scans.poses[0])
    return poses, time.perf_counter() - t0


def reference_distance(times: NDArray[np.float64], poses: NDArray[np.float64], reference) -> dict[str, float | int]:
    """Position distance between a trajectory at the scan times and the log's GMapping reference.

    The reference lives in GMapping's own frame, so the trajectory is first moved onto it by the
    best rigid motion (:func:`align_se2`); ``first_*`` anchor the two at the first scan instead.
    Only reference poses whose time equals a scan time (within 1 ms) are compared.
    """
    from mapping.estimation.kiss_odometry import compose
    from mapping.evaluation.relations import relative_motion

    idx = np.searchsorted(times, reference.times)
    idx = np.clip(idx, 0, len(times) - 1)
    prev = np.clip(idx - 1, 0, len(times) - 1)
    idx = np.where(np.abs(times[prev] - reference.times) < np.abs(times[idx] - reference.times), prev, idx)
    ok = np.abs(times[idx] - reference.times) <= 1e-3
    est, ref = poses[idx[ok]], reference.poses[ok]
    if est.shape[0] < 2:
        return {"count": int(est.shape[0])}
    aligned = apply_transform(align_se2(est[:, :2], ref[:, :2]), est)
    d = np.hypot(*(aligned[:, :2] - ref[:, :2]).T)
    heading = np.degrees(np.abs(np.angle(np.exp(1j * (aligned[:, 2] - ref[:, 2])))))
    rel = relative_motion(np.repeat(est[:1], len(est), axis=0), est)  # poses in the frame of the first
    anchored = np.array([compose(ref[0], r) for r in rel])
    d0 = np.hypot(*(anchored[:, :2] - ref[:, :2]).T)
    return {
        "mean_m": float(d.mean()),
        "max_m": float(d.max()),
        "rmse_m": float(np.sqrt(np.mean(d * d))),
        "heading_mean_deg": float(heading.mean()),
        "first_mean_m": float(d0.mean()),
        "first_max_m": float(d0.max()),
        "count": int(d.shape[0]),
    }


def _evaluate(lidar_log, motion: MotionInput, result: LogMapRun, config: LogRunConfig, kiss) -> dict[str, Any]:
    from mapping.estimation.gate import MOVING, NO_RETURN, STATIC, UNCONFIRMED

    scans = lidar_log.scans
    steps = np.hypot(*np.diff(result.poses[:, :2], axis=0).T)
    lab = result.gate_labels
    metrics: dict[str, Any] = {
        "log": str(lidar_log.path),
        "format": lidar_log.format,
        "laser": scans.kind,
        "odometry": config.odometry,
        "seed": int(config.seed) if config.odometry == "perturbed" else None,
        "gate": config.mapper.gate.name,
        "scans": len(scans),
        "beams": int(scans.ranges.shape[1]),
        "returns": int(np.count_nonzero(np.isfinite(scans.ranges))),
        "max_range_m": float(scans.max_range),
        "skipped_lines": int(lidar_log.skipped),
        "distance_m": float(steps.sum()),
        "duration_s": float(scans.times.max() - scans.times.min()),
        "gate_labels": {
            "static": int(np.count_nonzero(lab == STATIC)),
            "moving": int(np.count_nonzero(lab == MOVING)),
            "unconfirmed": int(np.count_nonzero(lab == UNCONFIRMED)),
            "no_return": int(np.count_nonzero(lab == NO_RETURN)),
        },
        "points_used_median": float(np.median(result.points_used[1:])) if len(result.points_used) > 1 else 0.0,
        "ms_per_scan": {
            "median": float(np.median(result.total_ms)),
            "p95": float(np.percentile(result.total_ms, 95)),
            **{f"{k}_median": float(np.median(v)) for k, v in result.stage_ms.items()},
        },
        "mapper_s": float(result.total_ms.sum() / 1e3),
        "motion_input_s": float(motion.seconds),
        "static_points": int(result.mapper.static_points().shape[0]),
    }
    if kiss is not None:
        metrics["kiss_icp_s"] = float(kiss[1])
    if lidar_log.reference is not None:
        order = np.argsort(scans.times, kind="stable")
        t = scans.times[order]
        ref = {"estimate": reference_distance(t, result.poses[order], lidar_log.reference)}
        ref["log_poses"] = reference_distance(t, scans.poses[order], lidar_log.reference)
        if motion.poses is not None:
            ref["motion_input"] = reference_distance(t, motion.poses[order], lidar_log.reference)
        if kiss is not None:
            ref["kiss_icp"] = reference_distance(t, kiss[0][order], lidar_log.reference)
        metrics["reference"] = ref
    return metrics


def _write_outputs(
    out: Path, lidar_log, motion: MotionInput, result: LogMapRun, metrics: dict, config, kiss
) -> list[Path]:
    from mapping.outputs.export import write_map, write_map_png, write_point_cloud, write_tum

    scans = lidar_log.scans
    grid = result.mapper.occupancy_grid()
    written: list[Path] = []
    written += list(write_map(out / "map", grid))
    written.append(write_map_png(out / "map.png", grid))
    written.append(write_point_cloud(out / "points.ply", result.mapper.static_points()))
    written.append(write_tum(out / "estimate.tum", scans.times, result.poses))
    if motion.poses is not None:
        written.append(write_tum(out / "odometry.tum", scans.times, motion.poses))
    if kiss is not None:
        written.append(write_tum(out / "kiss_icp.tum", scans.times, kiss[0]))
    if lidar_log.reference is not None:
        written.append(write_tum(out / "reference.tum", lidar_log.reference.times, lidar_log.reference.poses))
    write_json(out / "metrics.json", metrics)
    written.append(out / "metrics.json")
    write_yaml_config(out / "config.yaml", config)
    written.append(out / "config.yaml")
    return written


def _summary(metrics: dict) -> str:
    t, g = metrics["ms_per_scan"], metrics["gate_labels"]
    rows = [
        ("log", f"{metrics['log']} ({metrics['format']}, {metrics['laser']})"),
        ("scans", f"{metrics['scans']} ({metrics['beams']} beams), {metrics['distance_m']:.1f} m estimated"),
        ("odometry", f"{metrics['odometry']}" + (f" (seed {metrics['seed']})" if metrics["seed"] is not None else "")),
        (
            "gate labels",
            f"static {g['static']}, moving {g['moving']}, unconfirmed {g['unconfirmed']}, no return {g['no_return']}",
        ),
        ("time per scan", f"median {t['median']:.2f} ms, p95 {t['p95']:.2f} ms"),
    ]
    for name, d in metrics.get("reference", {}).items():
        if "mean_m" in d:
            rows.append((f"vs GMapping ({name})", f"mean {d['mean_m']:.3f} m, max {d['max_m']:.3f} m (aligned)"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def run(args: argparse.Namespace) -> int:
    """Map one log; returns the exit code."""
    from mapping.outputs.export import map_image
    from mapping.outputs.recording import NullRecorder, RerunRecorder

    t_start = time.perf_counter()
    config = build_config(args)
    lidar_log = _read(args, config)
    scans = lidar_log.scans
    config = sparse_log(config, scans.times)
    default_out = Path("out") / f"{Path(args.log).name.split('.')[0]}_{config.odometry}"
    out = ensure_dir(args.out if args.out is not None else default_out)
    progress = not args.no_progress
    print(
        f"{args.log}: {lidar_log.format} log, {len(scans)} {scans.kind} scans of {scans.ranges.shape[1]} beams"
        + (f", {lidar_log.skipped} malformed lines skipped" if lidar_log.skipped else "")
    )
    motion = motion_input(scans, config)
    record = config.recording.enabled and not args.no_record
    dt = float(np.median(np.abs(np.diff(scans.times)))) or 1.0
    every = max(1, round(config.recording.occupancy_every_s / dt))
    recorder = (
        RerunRecorder(
            out / "recording.rrd",
            recording_name=f"{Path(args.log).name} ({config.odometry}, {config.mapper.gate.name})",
            occupancy_every=every,
            spawn=args.spawn,
            full_detail_scans=config.recording.full_detail_scans,
            thin_every=config.recording.thin_every,
        )
        if record
        else NullRecorder()
    )
    with recorder:
        result = _run_mapper(scans, motion, config, recorder, progress)
        grid = result.mapper.occupancy_grid()
        recorder.log_final(
            map_image(grid, probability=False), grid.resolution, grid.origin, result.mapper.static_points(), None
        )
    kiss = kiss_baseline(scans, motion, config) if args.kiss_baseline or config.odometry == "kiss-icp" else None
    metrics = _evaluate(lidar_log, motion, result, config, kiss)
    metrics["wall_time_s"] = time.perf_counter() - t_start
    written = _write_outputs(out, lidar_log, motion, result, metrics, config, kiss)
    if record:
        written.append(out / "recording.rrd")
    print(_summary(metrics))
    print(f"wall time {metrics['wall_time_s']:.1f} s; files written to {out}:")
    for p in written:
        print(f"  {p}")
    return 0


__all__ = [
    "ODOMETRY_MODES",
    "LogGridConfig",
    "LogRunConfig",
    "PerturbationConfig",
    "add_arguments",
    "build_config",
    "grid_spec",
    "mode_defaults",
    "motion_input",
    "reference_distance",
    "run",
    "sparse_log",
]
