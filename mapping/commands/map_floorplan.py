"""Simulate a 2D lidar run through a floor plan, map it, and compare the map with the true one.

The pipeline, as a flat list of named steps (KISS-ICP's ``OdometryPipeline`` style):
``_load`` the plan and config, ``_simulate`` (or read ``--dataset``), ``_run_mapper`` (the one scan
loop, :func:`mapping.pipeline.run_scans`, with the recorder injected), ``_evaluate`` against the simulator's truth (truth only scores, the
mapper never sees it), ``_write_outputs``. Every file is written atomically.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import logging
import multiprocessing
import os
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from floorplans import Floorplan, load_floorplan
from mapping.commands.argtypes import float_in, nonneg_int, positive_int
from mapping.commands.common import add_output_arguments, add_world_arguments, progress_bar, world_presets, write_json
from mapping.config import RunConfig
from mapping.core.cpu import usable_cores
from mapping.core.errors import ConfigError, DataFormatError
from mapping.core.fileio import atomic_write, ensure_dir
from mapping.core.numba_setup import load_code_generator
from mapping.estimation import gate as gate_mod
from mapping.estimation.gate import GateConfig
from mapping.outputs.configio import from_dict, merge, read_yaml_config, to_dict, write_yaml_config
from mapping.pipeline import ScanRunResult, run_scans
from mapping.sources.scan_source import ScanSource, ScanTruth

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------- arguments
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``map_floorplan.py`` / ``euclid-slam map``; the defaults shown are the config dataclasses' own."""
    _SIM = RunConfig().simulation
    parser.add_argument("plan", metavar="PLAN", help="floor plan: image, map_server YAML, or a bundled name (lab.png)")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: out/<plan stem>/)")
    parser.add_argument(
        "--dataset",
        type=Path,
        default=None,
        help="read a saved run (.npz from `euclid-slam simulate`) instead of simulating",
    )
    parser.add_argument(
        "--gate",
        choices=gate_mod.GATES,
        default=None,
        help=f"moving-point gate (default: {GateConfig().name}, or the --config file's)",
    )
    parser.add_argument(
        "--seed", type=nonneg_int, default=None, help=f"random seed of the simulation (default {_SIM.seed})"
    )
    parser.add_argument("--steps", type=positive_int, default=None, help="number of scans (default: one closed tour)")
    parser.add_argument("--distance", type=float_in(0, 1e6, True), default=None, help="m; stop after this distance")
    parser.add_argument(
        "--movers", type=nonneg_int, default=None, help=f"number of moving objects (default {_SIM.movers.count})"
    )
    add_world_arguments(parser)
    parser.add_argument(
        "--mover-speed", type=float_in(0, 10, True), default=None, help=f"m/s (default {_SIM.movers.speed:g})"
    )
    parser.add_argument("--beams", type=positive_int, default=None, help=f"beams per scan (default {_SIM.lidar.beams})")
    parser.add_argument(
        "--fov", type=float_in(0, 360, True), default=None, help=f"deg, field of view (default {_SIM.lidar.fov_deg:g})"
    )
    parser.add_argument(
        "--max-range", type=float_in(0, 1000, True), default=None, help=f"m (default {_SIM.lidar.max_range:g})"
    )
    parser.add_argument(
        "--range-noise",
        type=float_in(0, 10),
        default=None,
        help=f"m, range noise sigma (default {_SIM.lidar.range_noise:g})",
    )
    parser.add_argument(
        "--odometry-noise",
        type=float_in(0, 100),
        default=None,
        help="scale factor on the simulated odometry noise model (default 1.0; 0 = perfect odometry)",
    )
    parser.add_argument(
        "--resolution",
        type=float_in(0, 100, True),
        default=None,
        help="m per pixel for plans without YAML (default 0.05)",
    )
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        help="YAML file of options (sections: simulation, mapper, recording, comparison)",
    )
    parser.add_argument(
        "--compare-gates",
        action="store_true",
        help="run none, euclidean and adaptive on the same run; write a table and figure",
    )
    add_output_arguments(parser)


def user_config(args: argparse.Namespace) -> dict[str, Any]:
    """The ``--config`` YAML as a dict (empty without one)."""
    return read_yaml_config(args.config) if args.config is not None else {}


def build_config(args: argparse.Namespace, user: dict[str, Any] | None = None):
    """Defaults <- ``--config`` YAML (``user``, read from ``args.config`` when None) <- command-line options."""
    user = user_config(args) if user is None else user
    data = to_dict(RunConfig())
    data = merge(data, {"simulation": world_presets(args)})  # presets, then the YAML, then the options
    data = merge(data, user)
    sim = data["simulation"]
    overrides: list[tuple[tuple[str, ...], Any]] = [
        (("simulation", "seed"), args.seed),
        (("simulation", "trajectory", "steps"), args.steps),
        (("simulation", "trajectory", "distance_m"), args.distance),
        (("simulation", "movers", "count"), args.movers),
        (("simulation", "movers", "speed"), args.mover_speed),
        (("simulation", "lidar", "beams"), args.beams),
        (("simulation", "lidar", "fov_deg"), args.fov),
        (("simulation", "lidar", "max_range"), args.max_range),
        (("simulation", "lidar", "range_noise"), args.range_noise),
    ]
    for keys, value in overrides:
        if value is None:
            continue
        node = data
        for k in keys[:-1]:
            node = node[k]
        if keys[-1] not in node:
            raise ConfigError(f"option {'.'.join(keys)} is not known to this version")
        node[keys[-1]] = value
    if args.odometry_noise is not None:
        odo = sim["odometry"]
        for key in ("alpha1", "alpha2", "alpha3", "alpha4"):  # variances: scale squared
            odo[key] = odo[key] * args.odometry_noise**2
        for key in ("rot_floor", "trans_floor"):  # standard deviations
            odo[key] = odo[key] * args.odometry_noise
    if args.gate is not None:
        data["mapper"]["gate"]["name"] = args.gate
    config = from_dict(RunConfig, data)
    return config


# ---------------------------------------------------------------------- pipeline steps
def _simulate(
    plan: Floorplan,
    config,
    dataset: Path | None,
    meanwhile: Callable[[], None] = lambda: None,
    worker: bool = True,
):
    """The run to map: ``dataset`` read, or a simulation of ``plan`` (:func:`_simulate_and_score`,
    its scorer closed)."""
    run, scorer = _simulate_and_score(plan, config, dataset, meanwhile, worker)
    scorer.close()
    return run


class TruthScorer:
    """The observable walls of the run (:func:`observable_walls`, scoring only: the true poses), and
    the map comparison against the run's final layout.

    With a worker process (``pool``: the one that simulated the run and keeps it, see
    :func:`_simulate_kept`) the walls are computed there while this process maps; the worker then
    ends, so that the run's memory is this process's alone while it maps. Without one they are
    computed here, when first asked for. The walls are the same bits either way.
    """

    def __init__(self, plan: Floorplan, run, tolerance_cells: int, pool: ProcessPoolExecutor | None = None) -> None:
        self.plan, self.run, self.tolerance = plan, run, tolerance_cells
        self._observed: Future | None = None
        if pool is not None:
            self._observed = pool.submit(_observable_walls_kept)
            pool.shutdown(wait=False)  # the worker ends once the walls are sent
        self._pool = pool

    def observed(self) -> NDArray[np.bool_]:
        """:func:`observable_walls` of the run."""
        if self._observed is None:
            self._observed = Future()
            self._observed.set_result(observable_walls(self.plan, self.run))
        return self._observed.result()

    def score_map(self, constructed: Floorplan) -> tuple[Any, NDArray[np.uint8]]:
        """The comparison of ``constructed`` with the run's final layout (F1 on the observable walls),
        and the comparison picture against the plan."""
        from mapping.evaluation.dynamics import final_layout
        from mapping.evaluation.map_compare import compare_maps, comparison_image

        layout = final_layout(self.plan, self.run)
        cmp_ = compare_maps(constructed, layout, tolerance_cells=self.tolerance, observed=self.observed())
        return cmp_, comparison_image(constructed, self.plan, tolerance_cells=self.tolerance)

    def close(self) -> None:
        """Wait for the worker process (if any) to end."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


# The run a simulation worker process made (its plan and run), kept for the observable walls it is
# asked for next (TruthScorer); set in the worker process only, by _simulate_kept.
_WORKER_RUN: dict[str, Any] = {}


def _simulate_kept(plan: Floorplan, config):
    """In the worker process: simulate and keep the run for the scoring (:class:`TruthScorer`)."""
    from sim_lidar.run import simulate

    run = simulate(plan, config)
    _WORKER_RUN.update(plan=plan, run=run)
    return run


def _observable_walls_kept() -> NDArray[np.bool_]:
    """In the worker process: :func:`observable_walls` of the kept run."""
    return observable_walls(_WORKER_RUN["plan"], _WORKER_RUN["run"])


def _simulate_and_score(
    plan: Floorplan,
    config,
    dataset: Path | None,
    meanwhile: Callable[[], None] = lambda: None,
    worker: bool = True,
):
    """The run to map (``dataset`` read, or a simulation of ``plan``) and its :class:`TruthScorer`.

    With ``worker`` and where the system can fork, the simulation runs in a worker process while
    ``meanwhile`` runs here (the recorder's start-up, about half a second, on the other core); the
    run is the same bits as in this process (the same code and seeds, the arrays sent back whole).
    The worker stays for the observable walls (:class:`TruthScorer`).
    """
    from sim_lidar.run import SimulatedRun, simulate
    from sim_lidar.trajectory import AUTO_WAYPOINTS

    tolerance = config.comparison.tolerance_cells
    if dataset is not None:
        run = SimulatedRun.load(dataset)
        if run.plan_name and run.plan_name != plan.name:
            log.warning("the dataset was simulated on plan %r, mapping it on %r", run.plan_name, plan.name)
        meanwhile()
        return run, TruthScorer(plan, run, tolerance)
    pool = None
    if worker and _fork_is_safe():
        # numba's code generator set up once, before the fork, for both processes; the objects of
        # the imports frozen, so that the worker's garbage collector neither walks nor copies them.
        # They stay frozen in this process too (and so do those of ``meanwhile``'s imports): they
        # live as long as the command, and the mapper loop's full collections would walk them
        # again and again (0.2-0.5 s of a lab run).
        load_code_generator()
        gc.freeze()
        # the worker's errors (a plan the movers do not fit, ...) are raised here by result()
        pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("fork"))
        try:
            pending = pool.submit(_simulate_kept, plan, config.simulation)
            meanwhile()
            gc.freeze()
            run = pending.result()
        except BaseException:
            pool.shutdown(cancel_futures=True)
            raise
    else:
        run = simulate(plan, config.simulation)
        meanwhile()
    used = run.waypoints.shape[0]
    if config.simulation.trajectory.waypoints == "auto" and used != AUTO_WAYPOINTS:
        # A small plan does not hold the default number of waypoints: the simulator took fewer; say so.
        print(f"note: {AUTO_WAYPOINTS} waypoints do not fit in plan '{plan.name}'; using {used}")
    return run, TruthScorer(plan, run, tolerance, pool)


def _fork_is_safe() -> bool:
    """Whether a worker process may be forked from this one: it can fork, has two cores or more,
    and runs no thread besides this one yet (no other Python thread, rerun's not loaded, numba's
    thread pool not started), as at the start of the command; a process that has threads (a test
    session, a second run in one process) simulates in-process instead."""
    cores = usable_cores()
    if "fork" not in multiprocessing.get_all_start_methods() or cores < 2:
        return False
    if threading.active_count() > 1 or "rerun" in sys.modules:
        return False
    from numba.np.ufunc import parallel

    return not parallel._is_initialized


def _start_up(record: bool) -> None:
    """What the mapper and the recorder load on first use: rerun and pyarrow (0.5 s) and numba's
    code generator. The recording's arrow buffers come from the system allocator, which hands freed
    memory back, not from pyarrow's default (mimalloc), which keeps it: 11 MB less at the peak."""
    if record:
        os.environ.setdefault("ARROW_DEFAULT_MEMORY_POOL", "system")  # read when pyarrow is first imported
        import mapping.outputs.recording  # noqa: F401
    load_code_generator()
    _load_scan_step()


def _load_scan_step() -> None:
    """Load the scan step's compiled kernel from numba's cache (0.1 s) while the worker simulates:
    two steps of a mapper on a small empty grid, which nothing reads."""
    from mapping.estimation.mapper import GridSpec, Mapper, MapperConfig

    mapper = Mapper(MapperConfig(), GridSpec(shape=(40, 40), resolution=0.05, origin=(0.0, 0.0, 0.0)), np.ones(3))
    angles = np.linspace(-np.pi, np.pi, 8, endpoint=False)
    for u in (np.zeros(3), np.array([0.01, 0.0, 0.0])):
        mapper.step(np.full(8, 0.5), angles, u)


def _run_mapper(
    plan: Floorplan, run, mapper_config, recorder, args: argparse.Namespace, gate_name: str
) -> ScanRunResult:
    """The scan loop over the simulated run with gate ``gate_name``; the truth only reaches the recorder."""
    cfg = dataclasses.replace(mapper_config, gate=dataclasses.replace(mapper_config.gate, name=gate_name))
    from mapping.evaluation.dynamics import ForgetTracker, final_layout, leave_events
    from mapping.outputs.recorder import ForgetRecorder

    dt = float(run.times[1] - run.times[0]) if run.times.shape[0] > 1 else 0.1
    tracker = ForgetTracker(leave_events(final_layout(plan, run), run), dt)
    watching = ForgetRecorder(recorder, tracker, cfg.occupancy.occupied_thresh)
    source = ScanSource.from_simulated_run(run, name=plan.name)
    bar = progress_bar(len(source), f"mapping ({gate_name})", args)
    result = run_scans(source, cfg, plan, watching, truth=ScanTruth.from_simulated_run(run), progress=bar.update)
    bar.close()
    return result, tracker.summary()


def observable_walls(plan: Floorplan, run) -> NDArray[np.bool_]:
    """True wall cells of the final layout that some beam of the true run hit (scoring only: uses
    the true poses); :func:`mapping.evaluation.dynamics.observable_walls`."""
    from mapping.evaluation.dynamics import final_layout
    from mapping.evaluation.dynamics import observable_walls as layout_walls

    return layout_walls(final_layout(plan, run), run)


def gate_scores(gate_labels: NDArray[np.int8], truth_classes: NDArray[np.int8]) -> dict[str, Any]:
    """Precision, recall and false-positive rate of the gate on returned beams, and per beam class.

    A beam is *flagged* when its gate label is MOVING; it is *moving* when the simulator's class says
    it hit an object moving now. Precision, recall and FPR count moving and static beams; semi-static
    beams (standing objects that move at another time) are scored in ``per_label`` only.
    """
    from mapping.estimation.gate import MOVING
    from mapping.evaluation.dynamics import CLASS_MOVING, CLASS_STATIC, gate_label_scores
    from mapping.evaluation.trajectory_metrics import gate_counts

    moving = truth_classes == CLASS_MOVING
    c = gate_counts(gate_labels == MOVING, moving, judged=moving | (truth_classes == CLASS_STATIC))
    return {
        "precision": c.precision,
        "recall": c.recall,
        "false_positive_rate": c.false_positive_rate,
        "moving_points": c.moving,
        "static_points": c.static,
        "per_label": gate_label_scores(gate_labels, truth_classes),
    }


def _evaluate(
    plan: Floorplan, run, result: ScanRunResult, observed: NDArray[np.bool_], scorer: TruthScorer
) -> tuple[dict[str, Any], NDArray[np.uint8]]:
    """The run's metrics, and the picture comparing its map with the plan (:meth:`TruthScorer.score_map`)."""
    from mapping.evaluation.trajectory_metrics import aligned_ate, ate_rmse, final_error, iae

    cmp_, image = scorer.score_map(result.mapper.occupancy_grid().to_floorplan(f"{plan.name}_constructed"))
    steps = np.linalg.norm(np.diff(run.poses[:, :2], axis=0), axis=1)
    aligned = aligned_ate(result.poses, run.poses)
    return {
        "ate_rmse_m": ate_rmse(result.poses, run.poses),
        "ate_aligned": False,  # ate_rmse_m compares the poses as estimated, both starting at the known first pose
        "ate_rmse_aligned_m": aligned["rmse_m"],  # after the best SE(2) motion (evo_ape -a)
        "iae_m_s": iae(run.times, result.poses, run.poses),
        "final_error_m": final_error(result.poses, run.poses),
        "gate": {"name": result.mapper.config.gate.name, **gate_scores(result.gate_labels, run.classes)},
        "map": {
            "precision": cmp_.precision,
            "recall": cmp_.recall,
            "f1": cmp_.f1,
            "coverage": cmp_.coverage,
            "iou": cmp_.iou,
            "chamfer_mean_m": cmp_.chamfer_mean_m,
            "chamfer_p95_m": cmp_.chamfer_p95_m,
            "ghost_cells": cmp_.ghost_cells,
            "unexplored_fraction": cmp_.unexplored_fraction,
            "observable_wall_cells": int(observed.sum()),
        },
        "ms_per_scan": {
            "median": float(np.median(result.total_ms)),
            "p95": float(np.percentile(result.total_ms, 95)),
            **{f"{k}_median": float(np.median(v)) for k, v in result.stage_ms.items()},
        },
        "scans": int(run.ranges.shape[0]),
        "beams": int(run.ranges.shape[1]),
        "distance_m": float(steps.sum()),
        "duration_s": float(run.times[-1] - run.times[0]),
        "seed": int(run.config.get("seed", 0)) if isinstance(run.config, dict) else None,
    }, image


def _write_outputs(
    out: Path,
    plan: Floorplan,
    run,
    result: ScanRunResult,
    metrics: dict,
    config,
    comparison: NDArray[np.uint8],
    observed: NDArray[np.bool_],
) -> list[Path]:
    from mapping.outputs.export import write_map, write_map_png, write_png, write_point_cloud, write_tum

    grid = result.mapper.occupancy_grid()
    written: list[Path] = []
    written += list(write_map(out / "map", grid))
    written.append(write_map_png(out / "map.png", grid))
    written.append(write_point_cloud(out / "points.ply", result.mapper.static_points()))
    written.append(write_tum(out / "estimate.tum", run.times, result.poses))
    written.append(write_tum(out / "groundtruth.tum", run.times, run.poses))
    written.append(write_png(out / "comparison.png", comparison))
    # the cells the F1 was scored on, on the plan's grid (top row first): compare --observed reads it
    written.append(write_png(out / "observed.png", np.where(observed[::-1], 255, 0).astype(np.uint8)))
    write_json(out / "metrics.json", metrics)
    written.append(out / "metrics.json")
    write_yaml_config(out / "config.yaml", config)
    written.append(out / "config.yaml")
    return written


def _summary(metrics: dict) -> str:
    g, m, t = metrics["gate"], metrics["map"], metrics["ms_per_scan"]
    f = _fmt
    rows = [
        ("scans", f"{metrics['scans']} ({metrics['beams']} beams), {metrics['distance_m']:.1f} m"),
        ("ATE RMSE", f"{metrics['ate_rmse_m']:.4f} m (unaligned), {metrics['ate_rmse_aligned_m']:.4f} m SE(2)-aligned"),
        ("IAE", f"{metrics['iae_m_s']:.3f} m s"),
        ("final error", f"{metrics['final_error_m']:.4f} m"),
        (
            f"gate {g['name']}",
            f"precision {f(g['precision'], '.3f')}, recall {f(g['recall'], '.3f')}, FPR {f(g['false_positive_rate'], '.4f')}",
        ),
        (
            "map",
            f"F1 {m['f1']:.3f} (P {m['precision']:.3f}, R {m['recall']:.3f}), coverage {m['coverage']:.3f}, IoU {m['iou']:.3f}",
        ),
        (
            "map chamfer",
            f"mean {m['chamfer_mean_m']:.3f} m, p95 {m['chamfer_p95_m']:.3f} m, ghost cells {m['ghost_cells']}",
        ),
        ("time per scan", f"median {t['median']:.3f} ms, p95 {t['p95']:.3f} ms"),
        *(
            [
                (
                    "forgetting",
                    f"{metrics['forget']['forgotten']} of {metrics['forget']['mapped']} objects that left cleared, "
                    f"median {f(metrics['forget']['forget_s_median'], '.1f')} s",
                )
            ]
            if metrics.get("forget", {}).get("events")
            else []
        ),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def _compare_gates_outputs(
    out: Path, plan: Floorplan, run, results: list[ScanRunResult], all_metrics: dict, tolerance: int
) -> list[Path]:
    """Write gates.json, gates.md and gates.png (the constructed maps side by side)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mapping.core.fileio import atomic_path
    from mapping.evaluation.map_compare import comparison_image

    write_json(out / "gates.json", all_metrics)
    lines = [
        "| gate | ATE RMSE (m) | IAE (m s) | recall | FPR | map F1 | ghost cells | ms/scan (median) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, m in all_metrics.items():
        lines.append(
            f"| {name} | {m['ate_rmse_m']:.4f} | {m['iae_m_s']:.3f} | {_fmt(m['gate']['recall'])} | "
            f"{_fmt(m['gate']['false_positive_rate'], '.4f')} | {m['map']['f1']:.3f} | {m['map']['ghost_cells']} | "
            f"{m['ms_per_scan']['median']:.3f} |"
        )
    with atomic_write(out / "gates.md") as fh:
        fh.write("\n".join(lines) + "\n")
    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 4.2), constrained_layout=True)
    for ax, res in zip(np.atleast_1d(axes), results, strict=True):
        img = comparison_image(res.mapper.occupancy_grid().to_floorplan("c"), plan, tolerance_cells=tolerance)
        x0, x1, y0, y1 = plan.extent
        ax.imshow(img, extent=(x0, x1, y0, y1), interpolation="nearest")
        ax.plot(run.poses[:, 0], run.poses[:, 1], lw=0.6, color="tab:blue", label="truth")
        ax.plot(res.poses[:, 0], res.poses[:, 1], lw=0.6, color="tab:orange", label="estimate")
        m = all_metrics[res.mapper.config.gate.name]
        ax.set_title(
            f"{res.mapper.config.gate.name}: F1 {m['map']['f1']:.3f}, ghosts {m['map']['ghost_cells']}, ATE {m['ate_rmse_m']:.3f} m"
        )
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    np.atleast_1d(axes)[0].legend(loc="lower left", fontsize=7)
    with atomic_path(out / "gates.png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return [out / "gates.json", out / "gates.md", out / "gates.png"]


def _fmt(v: Any, fmt: str = ".3f") -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, fmt)


def _map_and_score(
    plan: Floorplan, sim, scorer: TruthScorer, config, args: argparse.Namespace, record: bool, sim_s: float, out: Path
) -> tuple[list[Path], dict[str, dict], list[ScanRunResult]]:
    """Map the run with each gate (the chosen one recorded), score each and write the chosen one's outputs."""
    from mapping.outputs.recorder import BackgroundRecorder, NullRecorder

    gates = list(gate_mod.GATES) if args.compare_gates else [config.mapper.gate.name]
    if record:  # rerun (and pyarrow) cost about 1 s and 60 MB to import; a run without a recording never loads them
        from mapping.outputs.recording import RerunRecorder
    dt = float(np.median(np.diff(sim.times))) if len(sim.times) > 1 else 0.1
    every = max(1, round(config.recording.occupancy_every_s / dt))
    written: list[Path] = []
    all_metrics: dict[str, dict] = {}
    results: list[ScanRunResult] = []
    main_gate = config.mapper.gate.name
    for name in gates:
        # Only the run with the chosen gate is recorded; the others are for the side-by-side table.
        # The recording runs on its own thread (BackgroundRecorder): the mapper's compiled steps
        # release the GIL, so the recorder's Python work overlaps them on the second core.
        recorder = (
            BackgroundRecorder(
                RerunRecorder(
                    out / "recording.rrd",
                    recording_name=f"{plan.name} ({name})",
                    occupancy_every=every,
                    spawn=args.spawn,
                    full_detail_scans=config.recording.full_detail_scans,
                    thin_every=config.recording.thin_every,
                )
            )
            if record and name == main_gate
            else NullRecorder()
        )
        with recorder:
            recorder.log_plan(plan)
            result, forget = _run_mapper(plan, sim, config.mapper, recorder, args, name)
            observed = scorer.observed()
            metrics, comparison = _evaluate(plan, sim, result, observed, scorer)
            metrics["forget"] = forget
            if name == main_gate:
                from mapping.outputs.export import map_image

                grid = result.mapper.occupancy_grid()
                recorder.log_final(
                    map_image(grid, probability=False),
                    grid.resolution,
                    grid.origin,
                    result.mapper.static_points(),
                    comparison,
                )
                recorder.close()  # a BackgroundRecorder finishes the file while the outputs are written
                metrics["simulation_s"] = sim_s
                written += _write_outputs(out, plan, sim, result, metrics, config, comparison, observed)
        if name == main_gate and record:
            written.append(out / "recording.rrd")
        all_metrics[name] = metrics
        results.append(result)
    return written, all_metrics, results


def run(args: argparse.Namespace) -> int:
    """Run the whole pipeline; returns the exit code."""
    t_start = time.perf_counter()
    plan = load_floorplan(args.plan, resolution=args.resolution)
    user = user_config(args)
    config = build_config(args, user)
    out = ensure_dir(args.out if args.out is not None else Path("out") / plan.name)
    print(f"{plan}")
    record = config.recording.enabled and not args.no_record
    t0 = time.perf_counter()
    sim, scorer = _simulate_and_score(plan, config, args.dataset, lambda: _start_up(record))
    try:
        sim_s = time.perf_counter() - t0
        if sim.ranges.ndim != 2 or sim.ranges.shape[0] < 2:
            raise DataFormatError(
                f"{args.dataset or 'simulation'}: the run has fewer than 2 scans; simulate more steps"
            )
        print(f"simulated {sim.ranges.shape[0]} scans of {sim.ranges.shape[1]} beams in {sim_s:.1f} s")
        written, all_metrics, results = _map_and_score(plan, sim, scorer, config, args, record, sim_s, out)
    finally:
        scorer.close()
    main_gate = config.mapper.gate.name
    tolerance = config.comparison.tolerance_cells
    if args.compare_gates:
        written += _compare_gates_outputs(out, plan, sim, results, all_metrics, tolerance)
        print("gate comparison (same simulated run):")
        for name, m in all_metrics.items():
            print(
                f"  {name:<10} ATE {m['ate_rmse_m']:.4f} m, map F1 {m['map']['f1']:.3f}, ghost cells {m['map']['ghost_cells']}, "
                f"recall {_fmt(m['gate']['recall'])}, FPR {_fmt(m['gate']['false_positive_rate'], '.4f')}"
            )
    print(f"results with gate '{main_gate}':")
    print(_summary(all_metrics[main_gate]))
    print(f"wall time {time.perf_counter() - t_start:.1f} s; files written to {out}:")
    for p in written:
        print(f"  {p}")
    return 0
