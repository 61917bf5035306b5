"""The landmark UKF-SLAM step and the end-to-end runs (``scripts/map_floorplan.py lab.png``, and
with ``full`` the ``euclid-slam experiments`` suite) as child processes: wall time, CPU time and
peak memory."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from mapping.benchmarks.common import PLAN, REPO, Sizes, append_run, spread, timed
from mapping.core.errors import EuclidSlamError


def bench_landmark_slam(sizes: Sizes) -> dict[str, Any]:
    """ms per landmark-SLAM step (10 landmarks, 3 moving), compiled loop and the Python step API."""
    from mapping.study.landmark_slam import LandmarkSlam, run_filter
    from sim_lidar.landmarks import LandmarkDatasetConfig, generate_trial

    cfg = LandmarkDatasetConfig()
    trials = [generate_trial(cfg, np.random.default_rng(s), seed=s) for s in range(sizes.slam_trials)]
    out: dict[str, Any] = {"landmarks": cfg.n_landmarks, "moving": cfg.n_moving, "trials": len(trials)}
    for method in ("conventional", "proposed"):
        loop, cpu, api = [], [], []
        for trial in trials:
            run_filter(trial.odometry, trial.ranges, trial.bearings, method, trial.poses[0])  # warm-up
            for _ in range(sizes.repeats):
                done: list = []
                _, c = timed(
                    partial(
                        append_run,
                        done,
                        run_filter,
                        trial.odometry,
                        trial.ranges,
                        trial.bearings,
                        method,
                        trial.poses[0],
                    )
                )
                loop.append(done[0].ms_per_step)
                cpu.append(1e3 * c / done[0].poses.shape[0])
            for rep in range(sizes.repeats + 1):  # the first pass warms up
                slam = LandmarkSlam(cfg.n_landmarks, method, trial.poses[0])
                t0 = time.perf_counter()
                for k in range(trial.n_steps + 1):
                    slam.step(trial.odometry[k], trial.ranges[k], trial.bearings[k])
                if rep:
                    api.append(1e3 * (time.perf_counter() - t0) / (trial.n_steps + 1))
        out[method] = {
            "steps": int(sum(t.n_steps + 1 for t in trials)),
            "ms_per_step": spread(loop),
            "cpu_ms_per_step": spread(cpu),
            "api_ms_per_step": spread(api),
        }
    return out


# Started by the benchmark, this small process starts the measured command and reports on it. Linux
# carries a process's peak RSS across exec, so a command started straight from the benchmark's own
# process (hundreds of MB by then) would report the benchmark's peak as its own.
_LAUNCHER = """
import json, os, subprocess, sys, time
t0 = time.perf_counter()
proc = subprocess.Popen(sys.argv[2:])
_, status, usage = os.wait4(proc.pid, 0)
with open(sys.argv[1], "w") as fh:
    json.dump({"wall_s": time.perf_counter() - t0, "maxrss_kb": usage.ru_maxrss,
               "cpu_s": usage.ru_utime + usage.ru_stime, "code": os.waitstatus_to_exitcode(status)}, fh)
"""


def _timed_child(cmd: Sequence[str], log_path: Path) -> tuple[float, float, float, int]:
    """Run ``cmd``; wall seconds, peak resident MB of the largest process of its tree, CPU seconds
    (user + system, the process and its waited-for children) and the exit code.

    The command is started from a small launcher process (:data:`_LAUNCHER`), so that its peak is
    its own and not the benchmark's."""
    report = log_path.with_suffix(".usage.json")
    with open(log_path, "w") as log:
        proc = subprocess.run(
            [sys.executable, "-c", _LAUNCHER, str(report), *cmd], stdout=log, stderr=subprocess.STDOUT, cwd=REPO
        )
    if proc.returncode != 0 and not report.is_file():
        return 0.0, 0.0, 0.0, proc.returncode
    usage = json.loads(report.read_text())
    return usage["wall_s"], usage["maxrss_kb"] / 1024.0, usage["cpu_s"], int(usage["code"])  # KiB on Linux


def bench_end_to_end(sizes: Sizes, full: bool, work: Path) -> dict[str, Any]:
    """Wall time and peak memory of map_floorplan.py on the lab (and of the experiments with ``full``)."""
    script = REPO / "scripts" / "map_floorplan.py"
    base = [sys.executable, str(script)] if script.is_file() else [sys.executable, "-m", "mapping.cli", "map"]
    extra = ["--quiet"] + ([] if sizes.e2e_steps is None else ["--steps", str(sizes.e2e_steps)])
    out: dict[str, Any] = {}
    wall, peak, cpu = [], [], []
    for i in range(sizes.e2e_repeats):
        cmd = [*base, PLAN, "--out", str(work / f"map{i}"), *extra]
        w, p, c, code = _timed_child(cmd, work / f"map{i}.log")
        if code != 0:
            tail = (work / f"map{i}.log").read_text().strip().splitlines()[-1:]
            raise EuclidSlamError(
                f"map_floorplan.py exited with code {code} ({' '.join(tail)}); run it by hand to see why"
            )
        wall.append(w)
        peak.append(p)
        cpu.append(c)
    out["map_floorplan"] = {
        "command": " ".join(["python", "scripts/map_floorplan.py", PLAN, "--out", "<tmp>", *extra]),
        "wall_s": spread(wall),
        "cpu_s": spread(cpu),
        "peak_mb": spread(peak),
    }
    if full:
        cmd = [sys.executable, "-m", "mapping.cli", "experiments", "--out", str(work / "experiments")]
        w, p, c, code = _timed_child(cmd, work / "experiments.log")
        out["experiments"] = {
            "command": "euclid-slam experiments --out <tmp>",
            "wall_s": w,
            "cpu_s": c,
            "peak_mb": p,
            "exit_code": code,
        }
    return out
