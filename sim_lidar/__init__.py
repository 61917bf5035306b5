"""Simulated 2D lidar: exact ray casting against floor plans and a noisy range-sensor model."""

from sim_lidar.lidar import LidarConfig, beam_angles, jittered_angles, measure
from sim_lidar.raycast import NO_RETURN, STATIC, MoverShapes, Raycaster, throughput

__all__ = [
    "NO_RETURN",
    "STATIC",
    "LidarConfig",
    "MoverShapes",
    "Raycaster",
    "beam_angles",
    "jittered_angles",
    "measure",
    "throughput",
]
