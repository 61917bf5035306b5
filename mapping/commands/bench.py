"""Run the benchmark suite: ray casting, the mapper's stages, KISS-ICP beside ours, landmark SLAM, end to end.

Every figure is the median over repeated runs, reported with the minimum and maximum of those
runs (the machine is shared, so single timings are noisy). The steps, as a flat list:
``bench_raycast`` (static and with movers, 360 and 1080 beams, the bundled lab and a generated
1000 x 1000 plan), ``bench_raycast_open3d`` (ours beside open3d's ``RaycastingScene`` on the same
plans, walls extruded to a mesh, and the same rays), ``bench_mapper`` (cost per scan by stage on a simulated lab run with one mover,
at 360 and 1080 beams), ``bench_kiss`` (KISS-ICP on the same runs, with and without a mover, beside
ours), ``bench_landmark_slam`` (the landmark UKF-SLAM step with 10 landmarks), and
``bench_end_to_end`` (wall time and peak memory of ``scripts/map_floorplan.py lab.png`` and, with
``--full``, of ``euclid-slam experiments``). ``--quick`` runs everything small in under a minute.

The mapper runs with the default configuration of ``euclid-slam map`` (:class:`mapping.config.RunConfig`)
through the one scan loop (:func:`mapping.pipeline.run_scans`), without a recorder.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from floorplans import Floorplan, load_floorplan
from floorplans.floorplan import FREE, OCCUPIED
from mapping.core.errors import EuclidSlamError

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
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count() or 1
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


def grid_plan(size: int = 1000, resolution: float = 0.05, room: int = 100, seed: int = 0) -> Floorplan:
    """A deterministic ``size x size`` floor plan of rooms with doorways and boxes.

    Rooms are ``room`` cells square, separated by 2-cell walls, each wall segment with one
    1 m doorway at a random place; each room holds 0 to 3 boxes of 6 to 24 cells a side. The
    same ``seed`` gives the same plan.
    """
    rng = np.random.default_rng(seed)
    occ = np.full((size, size), FREE, dtype=np.int8)
    wall, door = 2, max(2, round(1.0 / resolution))
    lines = [*range(0, size, room), size - wall]
    for c in lines:
        occ[c : c + wall, :] = OCCUPIED
        occ[:, c : c + wall] = OCCUPIED
    inner = lines[1:-1]
    for c in inner:  # doorways through the wall at row/column c, one per room segment
        for a in lines[:-1]:
            lo = a + wall + 2
            hi = min(a + room, size - wall) - door - 2
            if hi <= lo:
                continue
            s = int(rng.integers(lo, hi))
            occ[c : c + wall, s : s + door] = FREE
            occ[s : s + door, c : c + wall] = FREE
    for y0 in lines[:-1]:
        for x0 in lines[:-1]:
            for _ in range(int(rng.integers(0, 4))):
                w, h = (int(v) for v in rng.integers(6, 25, size=2))
                span_x = min(x0 + room, size - wall) - x0 - 2 * wall - w - 8
                span_y = min(y0 + room, size - wall) - y0 - 2 * wall - h - 8
                if span_x <= 0 or span_y <= 0:
                    continue
                bx = x0 + wall + 4 + int(rng.integers(0, span_x))
                by = y0 + wall + 4 + int(rng.integers(0, span_y))
                occ[by : by + h, bx : bx + w] = OCCUPIED
    return Floorplan(occupancy=occ, resolution=resolution, origin=(0.0, 0.0, 0.0), name=f"grid{size}")


def _free_poses(plan: Floorplan, n: int, rng: np.random.Generator, clearance_m: float = 0.2) -> NDArray[np.float64]:
    """``n`` random poses at cell centres at least ``clearance_m`` from any occupied cell."""
    from scipy.ndimage import distance_transform_edt

    d = distance_transform_edt(~plan.occupied) * plan.resolution
    iy, ix = np.nonzero((plan.occupancy == FREE) & (d >= clearance_m))
    pick = rng.integers(0, iy.size, size=n)
    xy = plan.cell_to_world(np.column_stack([ix[pick], iy[pick]]))
    return np.column_stack([xy, rng.uniform(-math.pi, math.pi, size=n)])


def _movers_near(poses: NDArray[np.float64], rng: np.random.Generator):
    """Per scan, a disc (r 0.25 m) and a box (0.6 x 0.4 m) 1 to 3 m from the sensor."""
    from sim_lidar.raycast import MoverShapes

    out = []
    for x, y, _ in poses:
        d = rng.uniform(1.0, 3.0, size=2)
        b = rng.uniform(-math.pi, math.pi, size=3)
        out.append(
            MoverShapes(
                discs=[[x + d[0] * math.cos(b[0]), y + d[0] * math.sin(b[0]), 0.25]],
                disc_ids=[0],
                boxes=[[x + d[1] * math.cos(b[1]), y + d[1] * math.sin(b[1]), 0.3, 0.2, b[2]]],
                box_ids=[1],
            )
        )
    return out


# ---------------------------------------------------------------------------------- benchmarks
def _cast_static(caster, poses: NDArray[np.float64], angles: NDArray[np.float64], max_range: float) -> None:
    caster.cast_batch(poses[:, :2], angles, poses[:, 2], max_range)


def _cast_with_movers(caster, poses, angles, max_range: float, movers) -> None:
    for i in range(poses.shape[0]):
        caster.cast(poses[i, :2], angles + poses[i, 2], max_range, movers[i])


def extruded_mesh(plan: Floorplan, height: float = 1.0) -> tuple[NDArray[np.float64], NDArray[np.int32]]:
    """The plan's occupied cells as walls: a triangle mesh of every cell side between an occupied
    cell and a free, unknown or outside one, extruded from ``z = -height`` to ``+height`` metres.

    Returns ``(vertices (V, 3), triangles (T, 3))``; two triangles per cell side. The walls are the
    closed squares :class:`sim_lidar.raycast.Raycaster` casts against, so a ray in the plane z = 0
    meets the mesh where it meets the grid.
    """
    occ = np.pad(plan.occupied, 1, constant_values=False)
    res = plan.resolution
    ox, oy = plan.origin[0], plan.origin[1]
    # sides between rows (horizontal segments) and between columns (vertical segments), in padded cells
    iy, ix = np.nonzero(occ[1:, 1:-1] != occ[:-1, 1:-1])  # boundary at y = iy (grid row index), x from ix to ix+1
    h_segments = np.column_stack([ix, iy, ix + 1, iy])
    iy, ix = np.nonzero(occ[1:-1, 1:] != occ[1:-1, :-1])  # boundary at x = ix, y from iy to iy+1
    v_segments = np.column_stack([ix, iy, ix, iy + 1])
    seg = np.vstack([h_segments, v_segments]).astype(np.float64)
    x0, y0 = ox + seg[:, 0] * res, oy + seg[:, 1] * res
    x1, y1 = ox + seg[:, 2] * res, oy + seg[:, 3] * res
    lo, hi = np.full(len(seg), -height), np.full(len(seg), height)
    vertices = np.stack(
        [
            np.column_stack([x0, y0, lo]),
            np.column_stack([x1, y1, lo]),
            np.column_stack([x1, y1, hi]),
            np.column_stack([x0, y0, hi]),
        ],
        axis=1,
    ).reshape(-1, 3)
    base = 4 * np.arange(len(seg), dtype=np.int32)[:, None]
    triangles = np.concatenate([base + np.array([0, 1, 2]), base + np.array([0, 2, 3])], axis=1).reshape(-1, 3)
    return vertices, triangles.astype(np.int32)


def _open3d_scene(plan: Floorplan):
    import open3d as o3d

    vertices, triangles = extruded_mesh(plan)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
    return scene


def _open3d_rays(poses: NDArray[np.float64], angles: NDArray[np.float64]):
    """The same rays as ``cast_batch(poses[:, :2], angles, poses[:, 2])``: ``(N B, 6)`` float32 rays in z = 0."""
    import open3d as o3d

    h = poses[:, 2:3] + angles[None, :]
    n = h.size
    rays = np.zeros((n, 6), dtype=np.float32)
    rays[:, 0] = np.repeat(poses[:, 0], angles.shape[0])
    rays[:, 1] = np.repeat(poses[:, 1], angles.shape[0])
    rays[:, 3] = np.cos(h).reshape(-1)
    rays[:, 4] = np.sin(h).reshape(-1)
    return o3d.core.Tensor(rays)


def bench_raycast_open3d(plans: dict[str, Floorplan], sizes: Sizes, max_range: float = 12.0) -> list[dict[str, Any]]:
    """Ours (``cast_batch``) and open3d's ``RaycastingScene.cast_rays`` on the same plans and rays.

    The plan's walls are extruded to a mesh (:func:`extruded_mesh`); open3d casts the rays of the
    same random poses and beam angles in the plane z = 0, in float32 on all cores, without a range
    limit (every plan here is closed, so every ray hits). The two are timed alternately, each
    repeat, so load on the machine hits both alike. ``agree`` is the fraction of our returns that
    open3d puts within 1 mm.
    """
    from sim_lidar.raycast import Raycaster

    rows = []
    for name, plan in plans.items():
        caster = Raycaster(plan)
        scene = _open3d_scene(plan)
        poses = _free_poses(plan, sizes.ray_scans, np.random.default_rng(1))
        angles = -math.pi + (2.0 * math.pi / 360) * np.arange(360)
        rays = _open3d_rays(poses, angles)
        n_rays = poses.shape[0] * angles.shape[0]
        ours_fn = partial(caster.cast_batch, poses[:, :2], angles, poses[:, 2], max_range)
        theirs_fn = partial(scene.cast_rays, rays)
        ours_r, theirs = ours_fn(), theirs_fn()  # warm-up, and the agreement check
        t_hit = theirs["t_hit"].numpy().reshape(ours_r.shape)
        ok = np.isfinite(ours_r)
        agree = float(np.mean(np.abs(t_hit[ok] - ours_r[ok]) < 1e-3)) if ok.any() else math.nan
        rates: dict[str, list[float]] = {"ours": [], "open3d": []}
        cpu_rates: dict[str, list[float]] = {"ours": [], "open3d": []}
        for _ in range(sizes.repeats):
            for key, fn in (("ours", ours_fn), ("open3d", theirs_fn)):
                wall, cpu = timed(fn)
                rates[key].append(n_rays / wall / 1e6)
                cpu_rates[key].append(n_rays / cpu / 1e6)
        ratio = [a / b for a, b in zip(rates["ours"], rates["open3d"], strict=True)]
        rows.append(
            {
                "plan": name,
                "beams": 360,
                "scans": int(poses.shape[0]),
                "ours_mrays_per_s": spread(rates["ours"]),
                "open3d_mrays_per_s": spread(rates["open3d"]),
                "ours_mrays_per_cpu_s": spread(cpu_rates["ours"]),
                "open3d_mrays_per_cpu_s": spread(cpu_rates["open3d"]),
                "ours_over_open3d": spread(ratio),
                "agree": agree,
            }
        )
    return rows


def bench_raycast(plans: dict[str, Floorplan], sizes: Sizes, max_range: float = 12.0) -> list[dict[str, Any]]:
    """Rays per second, static (``cast_batch``, all cores) and with two movers (``cast`` per scan)."""
    from sim_lidar.raycast import Raycaster

    rows = []
    for name, plan in plans.items():
        caster = Raycaster(plan)
        rng = np.random.default_rng(1)
        poses = _free_poses(plan, sizes.ray_scans, rng)
        movers = _movers_near(poses, rng)
        for beams in (360, 1080):
            angles = -math.pi + (2.0 * math.pi / beams) * np.arange(beams)
            n_rays = poses.shape[0] * beams

            for kind, fn in (
                ("static", partial(_cast_static, caster, poses, angles, max_range)),
                ("movers", partial(_cast_with_movers, caster, poses, angles, max_range, movers)),
            ):
                fn()  # warm-up (compilation cache, page faults)
                rates, cpu_rates = [], []
                for _ in range(sizes.repeats):
                    wall, cpu = timed(fn)
                    rates.append(n_rays / wall / 1e6)
                    cpu_rates.append(n_rays / cpu / 1e6)
                rows.append(
                    {
                        "plan": name,
                        "beams": beams,
                        "kind": kind,
                        "scans": int(poses.shape[0]),
                        "mrays_per_s": spread(rates),
                        "mrays_per_cpu_s": spread(cpu_rates),
                    }
                )
    return rows


def _run_config(simulation: dict[str, Any]):
    """The default RunConfig of ``euclid-slam map`` with ``simulation`` options merged in."""
    from mapping.config import RunConfig
    from mapping.outputs.configio import from_dict, merge, to_dict

    return from_dict(RunConfig, merge(to_dict(RunConfig()), {"simulation": simulation}))


def _simulated_runs(plan: Floorplan, sizes: Sizes) -> dict[str, tuple[Any, Any]]:
    """The simulated lab runs: key -> (RunConfig, SimulatedRun)."""
    import dataclasses

    from sim_lidar.run import simulate

    trajectory = {} if sizes.steps is None else {"trajectory": {"steps": sizes.steps}}
    out = {}
    for key, beams, movers in (("360_mover", 360, 1), ("1080_mover", 1080, 1), ("360_static", 360, 0)):
        config = _run_config({"lidar": {"beams": beams}, "movers": {"count": movers}, **trajectory})
        out[key] = (config, simulate(plan, config.simulation))
    # The same run with the compass readings removed: KISS-ICP has no compass, so this is ours on
    # KISS-ICP's information (odometry and scans only).
    config, sim = out["360_mover"]
    out["360_mover_no_compass"] = (config, dataclasses.replace(sim, compass=np.full(sim.steps, np.nan)))
    return out


def _ours(plan: Floorplan, config, sim) -> tuple[dict[str, float], float]:
    """One mapper pass: per-stage median ms per scan, mean CPU ms per scan, and the ATE RMSE."""
    from mapping.evaluation.trajectory_metrics import ate_rmse
    from mapping.outputs.recorder import NullRecorder
    from mapping.pipeline import run_scans
    from mapping.sources.scan_source import ScanSource

    out: list = []
    source = ScanSource.from_simulated_run(sim)
    _, cpu = timed(partial(_append_run, out, run_scans, source, config.mapper, plan, NullRecorder()))
    res = out[0]
    ms = {f"{k}_ms": float(np.median(v)) for k, v in res.stage_ms.items()}
    ms["cpu_ms"] = 1e3 * cpu / sim.steps
    ms["total_ms"] = float(np.median(res.total_ms))
    ms["total_p95_ms"] = float(np.percentile(res.total_ms, 95))
    return ms, ate_rmse(res.poses, sim.poses)


def _kiss(sim, voxel_size: float) -> tuple[float, float, float]:
    """One KISS-ICP pass with our odometry as initial guess: median ms per frame, mean CPU ms per
    frame and the ATE RMSE."""
    from mapping.estimation.kiss_odometry import KissOdometry, KissOdometryConfig, scan_points
    from mapping.evaluation.trajectory_metrics import ate_rmse

    odometry = KissOdometry(KissOdometryConfig(voxel_size=voxel_size), initial_pose=sim.poses[0])
    poses = np.empty((sim.steps, 3))
    ms = np.empty(sim.steps)
    c0 = time.process_time()
    for k in range(sim.steps):
        t0 = time.perf_counter()
        poses[k] = odometry.register(scan_points(sim.ranges[k], sim.angles), sim.odometry[k])
        ms[k] = 1e3 * (time.perf_counter() - t0)
    cpu_ms = 1e3 * (time.process_time() - c0) / sim.steps
    return float(np.median(ms)), cpu_ms, ate_rmse(poses, sim.poses)


_PER_STEP = (
    "times",
    "poses",
    "controls",
    "odometry",
    "compass",
    "ranges",
    "labels",
    "mover_positions",
    "mover_headings",
)


def _warm_up(plan: Floorplan, runs: dict[str, tuple[Any, Any]]) -> None:
    """A few scans through each pipeline so compilation and first-call costs stay out of the figures."""
    import dataclasses

    for config, sim in runs.values():
        short = dataclasses.replace(sim, **{n: getattr(sim, n)[:15] for n in _PER_STEP})
        _ours(plan, config, short)
        _kiss(short, 0.05)


def bench_mapper(plan: Floorplan, runs: dict[str, tuple[Any, Any]], sizes: Sizes) -> dict[str, Any]:
    """The mapper's ms per scan by stage (and ATE), on every simulated run, over repeats."""
    out: dict[str, Any] = {}
    for key, (config, sim) in runs.items():
        per_run: dict[str, list[float]] = {}
        ate = []
        for _ in range(sizes.run_repeats):
            ms, a = _ours(plan, config, sim)
            for k, v in ms.items():
                per_run.setdefault(k, []).append(v)
            ate.append(a)
        out[key] = {
            "scans": sim.steps,
            "beams": int(sim.ranges.shape[1]),
            "movers": int(config.simulation.movers.count),
            "compass": bool(np.isfinite(sim.compass).any()),
            "gate": config.mapper.gate.name,
            "ate_m": spread(ate),
            **{k: spread(v) for k, v in per_run.items()},
        }
    return out


def bench_kiss(runs: dict[str, tuple[Any, Any]], sizes: Sizes, voxel_size: float) -> dict[str, Any]:
    """KISS-ICP ms per frame and ATE on the 360-beam runs with and without a mover (and, for
    reference, the ATE of dead reckoning on the odometry both methods are given)."""
    from mapping.core.se2 import integrate
    from mapping.evaluation.trajectory_metrics import ate_rmse

    out = {}
    for key in ("360_mover", "360_static"):
        _, sim = runs[key]
        dead_reckoning = ate_rmse(integrate(sim.poses[0], sim.odometry), sim.poses)
        ms, cpu, ate = [], [], []
        for _ in range(sizes.run_repeats):
            m, c, a = _kiss(sim, voxel_size)
            ms.append(m)
            cpu.append(c)
            ate.append(a)
        out[key] = {
            "scans": sim.steps,
            "voxel_size_m": voxel_size,
            "ms_per_frame": spread(ms),
            "cpu_ms_per_frame": spread(cpu),
            "ate_m": spread(ate),
            "odometry_only_ate_m": dead_reckoning,
            "voxel_sweep": [_kiss_row(voxel_size, spread(ms)["median"], spread(cpu)["median"], ate[0])],
        }
        for v in KISS_VOXELS:
            if v != voxel_size:
                out[key]["voxel_sweep"].append(_kiss_row(v, *_kiss(sim, v)))
        out[key]["voxel_sweep"].sort(key=lambda r: r["voxel_size_m"])
    return out


def _kiss_row(voxel: float, ms: float, cpu: float, ate: float) -> dict[str, float]:
    return {"voxel_size_m": voxel, "ms_per_frame": ms, "cpu_ms_per_frame": cpu, "ate_m": ate}


def _append_run(done: list, fn: Callable[..., Any], *args: Any) -> None:
    done.append(fn(*args))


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
                        _append_run,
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


def _timed_child(cmd: Sequence[str], log_path: Path) -> tuple[float, float, float, int]:
    """Run ``cmd``; wall seconds, peak resident MB of the largest process of its tree, CPU seconds
    (user + system, the process and its waited-for children) and the exit code."""
    with open(log_path, "w") as log:
        t0 = time.perf_counter()
        proc = subprocess.Popen(list(cmd), stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    cpu = usage.ru_utime + usage.ru_stime
    return wall, usage.ru_maxrss / 1024.0, cpu, proc.returncode  # ru_maxrss is in KiB on Linux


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


# ---------------------------------------------------------------------------------- summary
def headline(results: dict[str, Any]) -> dict[str, float]:
    """The flat JSON figures (each with ``_min`` and ``_max`` companions)."""
    flat: dict[str, float] = {}

    def put(key: str, s: dict[str, float] | float) -> None:
        if isinstance(s, dict):
            flat[key], flat[f"{key}_min"], flat[f"{key}_max"] = s["median"], s["min"], s["max"]
        else:
            flat[key] = flat[f"{key}_min"] = flat[f"{key}_max"] = float(s)

    rays = {(r["plan"], r["beams"], r["kind"]): r for r in results["raycast"]}
    put("raycast_mrays_per_s", rays[("grid1000", 360, "static")]["mrays_per_s"])
    put("raycast_mover_mrays_per_s", rays[("grid1000", 360, "movers")]["mrays_per_s"])
    put("raycast_mrays_per_cpu_s", rays[("grid1000", 360, "static")]["mrays_per_cpu_s"])
    # CPU seconds are summed over the threads: with every core free the rate would be this many times the per-CPU-s rate.
    cores = results["machine"]["usable_cores"]
    flat["raycast_mrays_per_s_all_cores_free"] = flat["raycast_mrays_per_cpu_s"] * cores
    put("raycast_mover_mrays_per_cpu_s", rays[("grid1000", 360, "movers")]["mrays_per_cpu_s"])
    if "raycast_open3d" in results:
        peer = {r["plan"]: r for r in results["raycast_open3d"]}
        for plan, suffix in (("grid1000", ""), ("lab", "_lab")):
            put(f"raycast_over_open3d{suffix}", peer[plan]["ours_over_open3d"])
            put(f"open3d_mrays_per_s{suffix}", peer[plan]["open3d_mrays_per_s"])
            flat[f"raycast_over_open3d_cpu{suffix}"] = (
                peer[plan]["ours_mrays_per_cpu_s"]["median"] / peer[plan]["open3d_mrays_per_cpu_s"]["median"]
            )
            flat[f"raycast_open3d_agree{suffix}"] = peer[plan]["agree"]
    mapper, kiss = results["mapper"], results["kiss_icp"]
    for beams in (360, 1080):
        m = mapper[f"{beams}_mover"]
        put(f"mapper_ms_per_scan_{beams}", m["total_ms"])
        put(f"mapper_cpu_ms_per_scan_{beams}", m["cpu_ms"])
        for stage in ("gate", "update", "occupancy"):
            put(f"mapper_{stage}_ms_{beams}", m[f"{stage}_ms"])
    for suffix, key in (("", "360_mover"), ("_no_mover", "360_static")):
        put(f"ours_ate_m{suffix}", mapper[key]["ate_m"])
        put(f"kiss_icp_ate_m{suffix}", kiss[key]["ate_m"])
        put(f"odometry_ate_m{suffix}", kiss[key]["odometry_only_ate_m"])
        put(f"ours_ms_per_frame{suffix}", mapper[key]["total_ms"])
        put(f"kiss_icp_ms_per_frame{suffix}", kiss[key]["ms_per_frame"])
        put(f"ours_cpu_ms_per_frame{suffix}", mapper[key]["cpu_ms"])
        put(f"kiss_icp_cpu_ms_per_frame{suffix}", kiss[key]["cpu_ms_per_frame"])
        flat[f"ours_over_kiss_ate{suffix}"] = flat[f"ours_ate_m{suffix}"] / flat[f"kiss_icp_ate_m{suffix}"]
        flat[f"ours_over_kiss_ms{suffix}"] = flat[f"ours_ms_per_frame{suffix}"] / flat[f"kiss_icp_ms_per_frame{suffix}"]
        flat[f"ours_over_kiss_cpu_ms{suffix}"] = (
            flat[f"ours_cpu_ms_per_frame{suffix}"] / flat[f"kiss_icp_cpu_ms_per_frame{suffix}"]
        )
    best = min(kiss["360_mover"]["voxel_sweep"], key=lambda r: r["ate_m"])
    flat["kiss_icp_best_voxel_m"] = best["voxel_size_m"]
    flat["kiss_icp_best_ate_m"] = best["ate_m"]
    flat["kiss_icp_best_ms_per_frame"] = best["ms_per_frame"]
    flat["ours_over_kiss_best_ate"] = flat["ours_ate_m"] / best["ate_m"]
    flat["ours_over_kiss_best_ms"] = flat["ours_ms_per_frame"] / best["ms_per_frame"]
    flat["ours_over_kiss_best_cpu_ms"] = flat["ours_cpu_ms_per_frame"] / best["cpu_ms_per_frame"]
    put("ours_ate_m_no_compass", mapper["360_mover_no_compass"]["ate_m"])
    flat["ours_over_kiss_ate_no_compass"] = flat["ours_ate_m_no_compass"] / flat["kiss_icp_ate_m"]
    slam = results["landmark_slam"]
    for method in ("conventional", "proposed"):
        put(f"ukf_slam_step_ms_{method}", slam[method]["ms_per_step"])
        put(f"ukf_slam_cpu_ms_per_step_{method}", slam[method]["cpu_ms_per_step"])
    e2e = results["end_to_end"]
    put("map_floorplan_wall_s", e2e["map_floorplan"]["wall_s"])
    put("map_floorplan_peak_mb", e2e["map_floorplan"]["peak_mb"])
    put("map_floorplan_cpu_s", e2e["map_floorplan"]["cpu_s"])
    if "experiments" in e2e:
        put("experiments_wall_s", e2e["experiments"]["wall_s"])
        put("experiments_peak_mb", e2e["experiments"]["peak_mb"])
    return flat


# (target, wall-clock key, CPU-time key, bound, at most?, unit)
TARGETS = (
    ("static ray casting >= 10 M rays/s (1000 x 1000 plan, 360 beams)",
     "raycast_mrays_per_s", "raycast_mrays_per_s_all_cores_free", TARGET_MRAYS, False, "M rays/s"),
    ("mapper <= 1 ms per 360-beam scan",
     "mapper_ms_per_scan_360", "mapper_cpu_ms_per_scan_360", TARGET_MAPPER_MS, True, "ms"),
    ("ATE below KISS-ICP's with a mover (ours / KISS < 1)", "ours_over_kiss_ate", "ours_over_kiss_ate", 1.0, True, ""),
    ("cost per frame below KISS-ICP's with a mover (ours / KISS < 1)",
     "ours_over_kiss_ms", "ours_over_kiss_cpu_ms", 1.0, True, ""),
    ("the same against KISS-ICP at its best voxel size: ATE (ours / KISS <= 0.2)",
     "ours_over_kiss_best_ate", "ours_over_kiss_best_ate", TARGET_BEST_ATE_RATIO, True, ""),
    ("the same against KISS-ICP at its best voxel size: cost per frame (ours / KISS <= 0.5)",
     "ours_over_kiss_best_ms", "ours_over_kiss_best_cpu_ms", TARGET_BEST_MS_RATIO, True, ""),
    ("static ray casting against open3d's RaycastingScene, same plan and rays (ours / open3d >= 1.2)",
     "raycast_over_open3d", "raycast_over_open3d_cpu", TARGET_OPEN3D_RATIO, False, ""),
    ("map_floorplan.py lab.png end to end <= 4 s wall",
     "map_floorplan_wall_s", "map_floorplan_cpu_s", TARGET_MAP_WALL_S, True, "s"),
    ("landmark SLAM step <= 0.05 ms, conventional",
     "ukf_slam_step_ms_conventional", "ukf_slam_cpu_ms_per_step_conventional", TARGET_SLAM_MS, True, "ms"),
    ("landmark SLAM step <= 0.05 ms, proposed",
     "ukf_slam_step_ms_proposed", "ukf_slam_cpu_ms_per_step_proposed", TARGET_SLAM_MS, True, "ms"),
)  # fmt: skip


def targets(flat: dict[str, float]) -> list[dict[str, Any]]:
    """Each target: the measured wall-clock value (what PASS/MISS judges), its ratio to the bound,
    and the same figure from CPU time (less disturbed by other processes on the machine; for the
    multi-threaded ray casting, the per-CPU-second rate times the usable cores)."""
    rows = []
    for name, key, cpu_key, bound, at_most, unit in TARGETS:
        value, cpu = flat[key], flat[cpu_key]
        rows.append(
            {
                "target": name,
                "key": key,
                "value": value,
                "bound": bound,
                "unit": unit,
                "ratio": value / bound,
                "pass": bool(value <= bound if at_most else value >= bound),
                "cpu_value": cpu,
                "cpu_pass": bool(cpu <= bound if at_most else cpu >= bound),
            }
        )
    return rows


def _table(results: dict[str, Any]) -> str:
    lines = [f"{'figure':<68} {'median':>9} {'min':>9} {'max':>9}  {'CPU-time':>9}  unit"]

    def add(label: str, s: dict[str, float], unit: str, cpu: dict[str, float] | None = None) -> None:
        c = f"{cpu['median']:>9.4g}" if cpu is not None else " " * 9
        lines.append(f"{label:<68} {s['median']:>9.4g} {s['min']:>9.4g} {s['max']:>9.4g}  {c}  {unit}")

    for r in results["raycast"]:
        add(
            f"ray casting {r['plan']}, {r['beams']} beams, {r['kind']}",
            r["mrays_per_s"],
            "M rays/s",
            r["mrays_per_cpu_s"],
        )
    for r in results.get("raycast_open3d", []):
        label = f"ray casting {r['plan']}, {r['beams']} beams, static"
        add(f"{label}: ours (beside open3d)", r["ours_mrays_per_s"], "M rays/s", r["ours_mrays_per_cpu_s"])
        add(f"{label}: open3d RaycastingScene", r["open3d_mrays_per_s"], "M rays/s", r["open3d_mrays_per_cpu_s"])
        add(f"{label}: ours / open3d (agree {r['agree']:.4f})", r["ours_over_open3d"], "")
    for m in results["mapper"].values():
        label = f"mapper {m['beams']} beams, {m['movers']} mover(s){'' if m['compass'] else ', no compass'}, {m['scans']} scans"
        for stage in ("gate", "update", "occupancy"):
            add(f"{label}: {stage}", m[f"{stage}_ms"], "ms/scan")
        add(f"{label}: total", m["total_ms"], "ms/scan", m["cpu_ms"])
        add(f"{label}: ATE ({m['gate']} gate)", m["ate_m"], "m")
    for key, k in results["kiss_icp"].items():
        label = f"KISS-ICP 360 beams, {'1 mover' if key.endswith('mover') else '0 movers'}, {k['scans']} scans"
        add(f"{label}: time", k["ms_per_frame"], "ms/frame", k["cpu_ms_per_frame"])
        add(f"{label}: ATE", k["ate_m"], "m")
        add("  odometry alone (dead reckoning): ATE", spread([k["odometry_only_ate_m"]]), "m")
        for r in k["voxel_sweep"]:
            lines.append(
                f"  voxel {r['voxel_size_m']:.2f} m (one pass): {r['ms_per_frame']:.3g} ms/frame "
                f"(CPU {r['cpu_ms_per_frame']:.3g}), ATE {r['ate_m']:.4g} m"
            )
    slam = results["landmark_slam"]
    for method in ("conventional", "proposed"):
        s = slam[method]
        add(
            f"landmark UKF-SLAM {method}, {slam['landmarks']} landmarks",
            s["ms_per_step"],
            "ms/step",
            s["cpu_ms_per_step"],
        )
        add("  the same through LandmarkSlam.step (one Python call a step)", s["api_ms_per_step"], "ms/step")
    e2e = results["end_to_end"]["map_floorplan"]
    add("map_floorplan.py lab.png: wall time", e2e["wall_s"], "s", e2e.get("cpu_s"))
    add("map_floorplan.py lab.png: peak memory (RSS)", e2e["peak_mb"], "MB")
    if "experiments" in results["end_to_end"]:
        x = results["end_to_end"]["experiments"]
        lines.append(f"{'euclid-slam experiments: wall time':<68} {x['wall_s']:>9.4g}{'':>20}  {x['cpu_s']:>9.4g}  s")
        lines.append(f"{'euclid-slam experiments: peak memory (RSS)':<68} {x['peak_mb']:>9.4g}{'':>31}  MB")
    lines.append("")
    lines.append(
        f"ours / KISS-ICP with a mover: ATE {results['ours_over_kiss_ate']:.3f}, time {results['ours_over_kiss_ms']:.3f} "
        f"(CPU {results['ours_over_kiss_cpu_ms']:.3f}); without a mover: ATE {results['ours_over_kiss_ate_no_mover']:.3f}, "
        f"time {results['ours_over_kiss_ms_no_mover']:.3f} (CPU {results['ours_over_kiss_cpu_ms_no_mover']:.3f}); "
        f"ours without the compass, with a mover: ATE {results['ours_over_kiss_ate_no_compass']:.3f}"
    )
    lines.append("targets (judged on the wall-clock median; CPU-time figure in brackets):")
    for t in results["targets"]:
        lines.append(
            f"  {'PASS' if t['pass'] else 'MISS'}  {t['target']}: {t['value']:.4g} {t['unit']} "
            f"= {t['ratio']:.2f}x the bound [CPU {t['cpu_value']:.4g}, {'PASS' if t['cpu_pass'] else 'MISS'}]"
        )
    for method, ms in PAPER_SLAM_MS.items():
        lines.append(
            f"  paper, {method}: {ms} ms per step (MATLAB); here {results[f'ukf_slam_step_ms_{method}']:.4f} ms "
            f"= {results[f'ukf_slam_step_ms_{method}'] / ms:.2f}x"
        )
    return "\n".join(lines)


# ---------------------------------------------------------------------------------- command
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``scripts/bench.py`` / ``euclid-slam bench``."""
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="small sizes and one short end-to-end run (under a minute)")
    mode.add_argument(
        "--full", action="store_true", help="also time the full `euclid-slam experiments` suite (takes minutes)"
    )
    parser.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the figures as JSON")
    parser.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="timed repetitions of every figure (default: 2 with --quick; otherwise 5, and 3 for the mapper and KISS-ICP passes)",
    )
    parser.add_argument("--voxel-size", type=float, default=0.05, help="m, KISS-ICP voxel size for the 2D scans")
    parser.add_argument("--no-end-to-end", action="store_true", help="skip the map_floorplan.py subprocess runs")


def collect(args: argparse.Namespace, say: Callable[[str], None] = print) -> dict[str, Any]:
    """Run every benchmark; returns the nested results with the flat headline figures and targets."""
    import dataclasses

    from mapping.core.errors import ConfigError

    sizes = QUICK if args.quick else FULL
    if args.repeats is not None:
        if args.repeats < 1:
            raise ConfigError(f"--repeats must be >= 1 (got {args.repeats})")
        sizes = dataclasses.replace(sizes, repeats=args.repeats, run_repeats=args.repeats)
    if not (math.isfinite(args.voxel_size) and args.voxel_size > 0):
        raise ConfigError(f"--voxel-size must be > 0 m (got {args.voxel_size})")
    t_start = time.perf_counter()
    results: dict[str, Any] = {
        "mode": "quick" if args.quick else ("full" if args.full else "default"),
        "date_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "machine": machine(),
        "sizes": dataclasses.asdict(sizes),
    }
    lab = load_floorplan(PLAN)
    say("ray casting ...")
    plans = {"lab": lab, "grid1000": grid_plan(1000)}
    results["raycast"] = bench_raycast(plans, sizes)
    say("ray casting beside open3d ...")
    results["raycast_open3d"] = bench_raycast_open3d(plans, sizes)
    say("simulating the lab runs ...")
    runs = _simulated_runs(lab, sizes)
    _warm_up(lab, runs)
    say("mapper ...")
    results["mapper"] = bench_mapper(lab, runs, sizes)
    say("KISS-ICP ...")
    results["kiss_icp"] = bench_kiss(runs, sizes, args.voxel_size)
    say("landmark UKF-SLAM ...")
    results["landmark_slam"] = bench_landmark_slam(sizes)
    if args.no_end_to_end:
        nan = spread([np.nan])
        results["end_to_end"] = {"map_floorplan": {"wall_s": nan, "cpu_s": nan, "peak_mb": nan}}
    else:
        say("end to end ...")
        with tempfile.TemporaryDirectory(prefix="euclid-bench-") as work:
            results["end_to_end"] = bench_end_to_end(sizes, args.full, Path(work))
    flat = headline(results)
    results["targets"] = targets(flat)
    results["machine"]["load_average_at_end"] = load_average()
    results["bench_wall_s"] = time.perf_counter() - t_start
    return {**flat, **results}


def run(args: argparse.Namespace) -> int:
    """Run the suite, print the table and targets, and write ``--json``."""
    results = collect(args, say=lambda s: print(s, file=sys.stderr, flush=True))
    m = results["machine"]
    print(f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, numpy {m['numpy']}, numba {m['numba']}")
    print(
        f"mode {results['mode']}; each figure: median, min and max over {results['sizes']['repeats']} runs "
        f"({results['sizes']['run_repeats']} for the mapper and KISS-ICP); "
        f"load average {m['load_average_at_start']} at the start, {m['load_average_at_end']} at the end"
    )
    print(_table(results))
    print(f"benchmark wall time {results['bench_wall_s']:.1f} s")
    if args.json is not None:
        from mapping.commands.common import write_json

        write_json(args.json, results)
        print(f"wrote {args.json}")
    return 0
