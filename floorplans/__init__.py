"""Floor plans: loading rasterised plans and ROS map_server maps into a metric three-state grid."""

from floorplans.floorplan import FREE, OCCUPIED, UNKNOWN, Floorplan
from floorplans.loader import bundled_plans, load_floorplan, resolve_source
from mapping.core.errors import (
    ConfigError,
    DataFormatError,
    EstimationError,
    EuclidSlamError,
    FloorplanError,
    OutputError,
)

__all__ = [
    "FREE",
    "OCCUPIED",
    "UNKNOWN",
    "ConfigError",
    "DataFormatError",
    "EstimationError",
    "EuclidSlamError",
    "Floorplan",
    "FloorplanError",
    "OutputError",
    "bundled_plans",
    "load_floorplan",
    "resolve_source",
]
