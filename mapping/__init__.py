"""Mapping: the UKF, the Euclidean gate, the scan pose filter, the occupancy grid and metrics.

The estimator modules here do no input/output. The application layer (``mapping.cli``,
``mapping.commands``, ``mapping.outputs.recording``) wires them to files, the terminal and rerun.
"""

__version__ = "0.1.0"
