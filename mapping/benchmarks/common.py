"""What every benchmark shares: the sizes of a run, repeated timings and their spread, the machine.

Every figure is the median over repeated runs, reported with the minimum and maximum of those
runs (the machine is shared, so single timings are noisy).
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mapping.core.cpu import usable_cores

REPO = Path(__file__).resolve().parent.parent.parent
PLAN = "lab.png"  # the bundled plan every run-based figure uses

# Targets (issue 8).
TARGET_MRAYS = 10.0  # M rays/s, static plan, at least
TARGET_MAPPER_MS = 1.0  # ms per 360-beam scan, at most
TARGET_SLAM_MS = 0.05  # ms per landmark SLAM step (10 landmarks), at most
TARGET_BEST_ATE_RATIO = 0.2  # ours / KISS-ICP at its best voxel, ATE, at most (issue 15)
TARGET_BEST_MS_RATIO = 0.5  # ours / KISS-ICP at its best voxel, ms per frame, at most (issue 15)
TARGET_OPEN3D_RATIO = 1.2  # our static ray casting / open3d's, rays per second, at least (issue 15)
TARGET_MAP_WALL_S = 4.0  # s, map_floorplan.py lab.png end to end, at most (issue 15)
KISS_VOXELS = (0.1, 0.2, 0.3, 0.5)  # m, the KISS-ICP voxel sizes also tried (one pass each)
PAPER_SLAM_MS = {"conventional": 0.04, "proposed": 0.05}  # the paper's reported times (sec. "Timing")


@dataclass(frozen=True)
class Sizes:
    """How much work each benchmark does."""

    repeats: int  # timed repetitions of the ray-casting and landmark-SLAM figures
    run_repeats: int  # timed repetitions of the mapper and KISS-ICP passes over the simulated runs
    ray_scans: int  # scans per ray-casting measurement
    steps: int | None  # scans of the simulated lab runs (None: one closed tour)
    slam_trials: int  # landmark trials timed per method
    e2e_steps: int | None  # --steps of the end-to-end map_floorplan run (None: default)
    e2e_repeats: int


QUICK = Sizes(repeats=2, run_repeats=2, ray_scans=200, steps=120, slam_trials=1, e2e_steps=40, e2e_repeats=1)
FULL = Sizes(repeats=5, run_repeats=3, ray_scans=2000, steps=None, slam_trials=3, e2e_steps=None, e2e_repeats=3)


# ---------------------------------------------------------------------------------- helpers
def spread(values: Sequence[float]) -> dict[str, float]:
    """Median, min and max of repeated measurements (and how many)."""
    v = np.asarray(values, dtype=np.float64)
    return {"median": float(np.median(v)), "min": float(v.min()), "max": float(v.max()), "n": int(v.size)}


def timed(fn: Callable[[], Any]) -> tuple[float, float]:
    """Wall-clock and CPU seconds (all threads of this process) of one call of ``fn``.

    CPU time is less sensitive than wall time to other processes holding the cores: a process
    that is descheduled accrues wall time but no CPU time.
    """
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w0, max(time.process_time() - c0, 1e-9)


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (None where the OS has none)."""
    return [round(v, 2) for v in os.getloadavg()] if hasattr(os, "getloadavg") else None


def machine() -> dict[str, Any]:
    """The machine and software the figures were measured on."""
    import numba

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    usable = usable_cores()
    info: dict[str, Any] = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "usable_cores": usable,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "platform": platform.platform(),
        "load_average_at_start": load_average(),
    }
    try:
        from importlib.metadata import version

        info["kiss_icp"] = version("kiss-icp")
    except Exception:
        info["kiss_icp"] = None
    return info


def append_run(done: list, fn: Callable[..., Any], *args: Any) -> None:
    """Call ``fn(*args)`` and append its result to ``done`` (so :func:`timed` can time a call with a result)."""
    done.append(fn(*args))
