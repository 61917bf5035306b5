"""The run configurations: one root config per kind of run, composed of the stages' own configs.

Each stage keeps its options in its own dataclass with units (``SimulationConfig`` and its parts
in ``sim_lidar``; ``GateConfig``, ``ScanFilterConfig``, ``FilterNoise``, ``OccupancyConfig``,
``MapperConfig``, ``PrealignConfig`` in ``mapping.estimation``). This module composes them into
the effective configuration of a run, written as ``config.yaml`` beside its outputs and read
back with ``--config``: :class:`RunConfig` for a simulated run (``euclid-slam map``) and
:class:`LogRunConfig` for a real log (``euclid-slam map-log``). Each default is defined once, in
the dataclass that owns it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapping.core.errors import ConfigError
from mapping.estimation import gate as gate_mod
from mapping.estimation.correlative import CorrelativeConfig
from mapping.estimation.gate import GateConfig
from mapping.estimation.kiss_odometry import KissOdometryConfig
from mapping.estimation.lidar_slam import LidarSlamConfig
from mapping.estimation.mapper import MapperConfig
from mapping.estimation.occupancy import OccupancyConfig
from mapping.estimation.prealign import PrealignConfig
from mapping.estimation.scan_filter import FilterNoise, ScanFilterConfig
from mapping.outputs.configio import from_dict, merge, to_dict
from mapping.pipeline import FrontEndConfig
from sim_lidar.run import SimulationConfig

log = logging.getLogger(__name__)

__all__ = [
    "BACKENDS",
    "DEFAULT_ODOMETRY",
    "ODOMETRY_MODES",
    "ComparisonConfig",
    "LogGridConfig",
    "LogRunConfig",
    "PerturbationConfig",
    "RecordingConfig",
    "RunConfig",
    "log_run_config",
    "mode_defaults",
    "sparse_log",
]


@dataclass
class RecordingConfig:
    """Options of the rerun recording."""

    enabled: bool = True
    occupancy_every_s: float = 1.0  # s of robot time between occupancy-grid snapshots in the recording
    # scans recorded in full (about 5.5 kB each); then as many again at a stride of thin_every, then of
    # thin_every**2, ...: the file grows with the log of the run (null: every scan)
    full_detail_scans: int | None = 10_000
    thin_every: int = 10

    def __post_init__(self) -> None:
        if not self.occupancy_every_s > 0:
            raise ConfigError(f"recording.occupancy_every_s must be > 0 s, got {self.occupancy_every_s}")
        if self.full_detail_scans is not None and self.full_detail_scans < 0:
            raise ConfigError(f"recording.full_detail_scans must be >= 0 or null, got {self.full_detail_scans}")
        if self.thin_every < 1:
            raise ConfigError(f"recording.thin_every must be >= 1, got {self.thin_every}")


@dataclass
class ComparisonConfig:
    """Options of the map comparison."""

    tolerance_cells: int = 2  # cells within which a constructed wall matches a true wall

    def __post_init__(self) -> None:
        if self.tolerance_cells < 0:
            raise ConfigError(f"comparison.tolerance_cells must be >= 0, got {self.tolerance_cells}")


@dataclass
class RunConfig:
    """The effective configuration of one map_floorplan run (written as config.yaml)."""

    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    mapper: MapperConfig = field(default_factory=MapperConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    comparison: ComparisonConfig = field(default_factory=ComparisonConfig)


ODOMETRY_MODES = ("log", "none", "perturbed", "kiss-icp")
DEFAULT_ODOMETRY = "log"
BACKENDS = ("auto", "slam", "filter")


# ---------------------------------------------------------------------- configuration
@dataclass
class PerturbationConfig:
    """The error added to the log's increments in ``--odometry perturbed``
    (:func:`mapping.estimation.kiss_odometry.perturb_increments`): random per step, and systematic.

    The log's poses on Intel and the corrected Radish logs are a SLAM-corrected trajectory, so
    ``log`` and ``perturbed`` start from near-perfect motion; the lidar-only figure is the headline.
    """

    trans_frac: float = 0.05  # std of the noise on dx and on dy, fraction of the step length
    rot_deg_per_m: float = 2.0  # std of the noise on dtheta from translation, degrees per metre of step length
    rot_frac: float = 0.05  # std of the noise on dtheta from rotation, fraction of the turn (Thrun's alpha1)
    scale_error: float = 0.01  # systematic wheel-scale error: every step is 1 % too long
    drift_deg_per_m: float = 0.2  # systematic heading drift, degrees per metre

    def __post_init__(self) -> None:
        if not (math.isfinite(self.scale_error) and abs(self.scale_error) < 1.0):
            raise ConfigError(f"perturbation.scale_error={self.scale_error!r}: must be in (-1, 1)")
        if not math.isfinite(self.drift_deg_per_m):
            raise ConfigError(f"perturbation.drift_deg_per_m={self.drift_deg_per_m!r}: must be finite")
        for name in ("trans_frac", "rot_deg_per_m", "rot_frac"):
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
    # --odometry none: the prediction is velocity_factor times the previous increment, its step clipped to
    # max_step_m (m) and its rotation to max_turn_deg (deg); the defaults and checks are FrontEndConfig's
    velocity_factor: float = FrontEndConfig.velocity_factor
    max_step_m: float = FrontEndConfig.max_step_m
    max_turn_deg: float = FrontEndConfig.max_turn_deg
    # scans farther apart than sparse_interval_s (median) get sparse_gate and sparse_prealign, unless
    # --gate / the config file chose a gate / prealign options; None: keep (see sparse_log)
    sparse_interval_s: float = 2.0  # s
    sparse_gate: str | None = "none"
    sparse_prealign: PrealignConfig | None = field(
        default_factory=lambda: PrealignConfig(
            cutoffs_m=(1.0, 0.5, 0.3, 0.2, 0.12, 0.08, 0.06), prior_weight=0.0, point_to_line_m=0.12, kernel="tukey"
        )
    )
    # --odometry none on sparse scans: constant velocity, a correlative search of +-1.2 m and
    # +-60 deg around it on a local map of the last 20 scans, then the sparse ICP (Intel: 0.140 m)
    sparse_none_velocity_factor: float | None = 1.0
    sparse_none_prealign: PrealignConfig | None = field(
        default_factory=lambda: PrealignConfig(
            cutoffs_m=(1.0, 0.5, 0.3, 0.2, 0.12, 0.08, 0.06),
            prior_weight=0.0,
            point_to_line_m=0.12,
            correlative=CorrelativeConfig(enabled=True),
            local_scans=20,
            kernel="tukey",
        )
    )
    # the estimator: "slam" (submaps, loop closure, pose graph: mapping.estimation.lidar_slam), "filter"
    # (the UKF mapper of the paper), or "auto": slam with every motion input (it is closer to the references
    # than the filter with log, perturbed, kiss-icp and no odometry on the shared logs: BENCHMARKS.md)
    backend: str = "auto"
    slam: LidarSlamConfig = field(default_factory=LidarSlamConfig)
    perturbation: PerturbationConfig = field(default_factory=PerturbationConfig)
    kiss: KissOdometryConfig = field(
        default_factory=lambda: KissOdometryConfig(voxel_size=0.2, max_range=80.0, fixed_threshold=0.3)
    )  # the steadiest KISS-ICP setting on Intel (docs/real_logs.md)
    grid: LogGridConfig = field(default_factory=LogGridConfig)
    prealign: PrealignConfig = field(default_factory=PrealignConfig)
    mapper: MapperConfig = field(default_factory=MapperConfig)
    # a 1.5 Mcell grid costs about 0.1 s to record; Intel's scans are 3.35 s apart
    recording: RecordingConfig = field(default_factory=lambda: RecordingConfig(occupancy_every_s=30.0))

    def front_end(self) -> FrontEndConfig:
        """The scan loop's motion prediction and pre-alignment for this run."""
        return FrontEndConfig(self.prealign, self.velocity_factor, self.max_step_m, self.max_turn_deg)

    def uses_slam(self) -> bool:
        """Whether this run maps with lidar SLAM (``backend``) rather than the filter."""
        return self.backend in ("slam", "auto")

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ConfigError(f"backend={self.backend!r}: choose one of {', '.join(BACKENDS)}")
        if self.odometry not in ODOMETRY_MODES:
            raise ConfigError(f"odometry={self.odometry!r}: choose one of {', '.join(ODOMETRY_MODES)}")
        if int(self.seed) < 0:
            raise ConfigError(f"seed={self.seed}: use a whole number >= 0")
        if self.max_range is not None and not (math.isfinite(self.max_range) and self.max_range > 0.0):
            raise ConfigError(f"max_range={self.max_range!r}: give metres > 0, or null for the log's own")
        self.front_end()  # checks velocity_factor, max_step_m and max_turn_deg
        if self.sparse_gate is not None and self.sparse_gate not in gate_mod.GATES:
            raise ConfigError(f"sparse_gate={self.sparse_gate!r}: choose one of {', '.join(gate_mod.GATES)}, or null")
        v = self.sparse_none_velocity_factor
        if v is not None and not (math.isfinite(v) and 0.0 <= v <= 1.0):
            raise ConfigError(f"sparse_none_velocity_factor={v!r}: must be in [0, 1], or null")
        if not (math.isfinite(self.sparse_interval_s) and self.sparse_interval_s > 0.0):
            raise ConfigError(f"sparse_interval_s={self.sparse_interval_s!r}: must be a positive finite number")


def mode_defaults(odometry: str, perturbation: PerturbationConfig | None = None) -> MapperConfig:
    """The mapper configuration used for real logs with the motion input ``odometry``.

    The assumed motion noise (:class:`~mapping.estimation.scan_filter.FilterNoise`, Thrun et al. 2005,
    Table 5.6) covers the error of the motion input: for ``perturbed`` the configured perturbation
    (a lateral error of ``trans_frac`` of the step is a rotation of about ``trans_frac`` rad of the
    direction of travel, hence ``alpha1``, with ``rot_frac`` of the turn; the scale error and the
    drift as variances of their size); for ``none`` the change of velocity between scans; for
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
        # the systematic parts enter as variances of their size: the filter cannot know their sign
        noise = FilterNoise(
            alpha1=lateral**2 + p.rot_frac**2,
            alpha2=rot**2 + lateral**2 + math.radians(p.drift_deg_per_m) ** 2,
            alpha3=2.0 * p.trans_frac**2 + p.scale_error**2 + 1e-4,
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
    # not measured on the real logs yet: the filter there runs as before (no odometry bias
    # estimate, no mixed-pixel test, the free space of every ray each scan: scans a second or more
    # apart do not repeat each other's rays as 10 Hz scans do); a --config YAML turns them on
    # (mapper.filter.odometry_bias, mapper.mixed_pixel_sigmas, mapper.free_space_stride)
    flt = replace(flt, odometry_bias=False)
    return MapperConfig(
        gate=GateConfig(),
        filter=flt,
        occupancy=OccupancyConfig(),
        noise=noise,
        mixed_pixel_sigmas=0.0,
        free_space_stride=1,
    )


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


def log_run_config(
    odometry: str = DEFAULT_ODOMETRY,
    user: dict[str, Any] | None = None,
    *,
    seed: int | None = None,
    backend: str | None = None,
    max_range: float | None = None,
    resolution: float | None = None,
    prealign: bool = True,
    gate: str | None = None,
) -> LogRunConfig:
    """The configuration of a log run: the mode defaults of ``odometry`` <- ``user`` (a config file's mapping) <- options.

    A gate or pre-alignment options chosen by the user are kept whatever the scan interval
    (:func:`sparse_log` does not replace them).
    """
    user = user or {}
    if odometry not in ODOMETRY_MODES:
        raise ConfigError(f"odometry={odometry!r}: choose one of {', '.join(ODOMETRY_MODES)}")
    perturbation = from_dict(PerturbationConfig, user.get("perturbation") or {}, "perturbation")
    data = to_dict(LogRunConfig(odometry=odometry, mapper=mode_defaults(odometry, perturbation)))
    data = merge(data, user)
    data["odometry"] = odometry
    for key, value in (("seed", seed), ("backend", backend), ("max_range", max_range)):
        if value is not None:
            data[key] = value
    if resolution is not None:
        data["grid"]["resolution"] = resolution
    if not prealign:
        data["prealign"]["enabled"] = False
    if gate is not None:
        data["mapper"]["gate"]["name"] = gate
    if gate is not None or "name" in ((user.get("mapper") or {}).get("gate") or {}):
        data["sparse_gate"] = None
    if user.get("prealign"):
        data["sparse_prealign"] = data["sparse_none_prealign"] = None
    if "velocity_factor" in user:
        data["sparse_none_velocity_factor"] = None
    return from_dict(LogRunConfig, data)
