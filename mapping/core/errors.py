"""The project's exception tree.

Every error the project raises on purpose derives from :class:`EuclidSlamError`. The command
line turns any of them into a one-line message and exit code 2. The tree lives in the lowest
package (``floorplans``) because imports run one way: floorplans -> sim_lidar -> mapping.
"""

from __future__ import annotations


class EuclidSlamError(Exception):
    """Base class of every error raised on purpose by euclid-slam."""


class FloorplanError(EuclidSlamError):
    """A floor plan cannot be read or is unusable (missing, corrupt, empty, too large)."""


class ConfigError(EuclidSlamError, ValueError):
    """A parameter or configuration value is impossible (negative noise, zero beams, ...)."""


class DataFormatError(EuclidSlamError):
    """A data file (simulated run, dataset, log, trajectory) is malformed or incompatible."""


class OutputError(EuclidSlamError):
    """An output file or folder cannot be written."""


class EstimationError(EuclidSlamError):
    """A numerical failure inside an estimator (for example a covariance that cannot be repaired)."""


class TrialError(EuclidSlamError):
    """One trial of a study failed in a worker, or the workers (a Dask cluster) failed."""
