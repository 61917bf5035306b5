"""Score every moving-point gate on the same simulated runs.

For each seed one run is simulated (the bundled lab by default, one mover at 1 m/s, the default
noise, a run of ``--distance`` metres) and mapped once per gate (``none``, ``euclidean``,
``adaptive``). Per gate the command prints the ATE RMSE (mean and worst over the seeds), the
recall of mover points (fraction of the simulator's mover beams labelled moving), the static
false-positive rate (fraction of static beams labelled moving) and the median milliseconds per
scan of gate + pose update + occupancy update. The filter gets only the simulated measurements
and its configured noise levels; the simulator's truth only scores.

With ``--scenario`` (one or more of :data:`sim_lidar.scenarios.SCENARIOS`, or ``all``) and/or
several plans (positional, or ``--plans DIR`` or a comma-separated list; ``euclid-slam
generate-plans`` writes a set), the study crosses plans x scenarios x seeds and reports per
scenario and gate the means of ghost cells and map F1 against the final true layout, the ATE, the
pooled recall of moving beams and false-positive rate of static beams, the gate per beam class,
the forget times and the fraction of runs with map F1 >= 0.97. ``--out DIR`` writes
``summary.json``, ``runs.csv``, ``table.md`` and one ``gates_<scenario>.png`` per scenario.
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import replace
from typing import Any

import numpy as np

from floorplans.loader import IMAGE_SUFFIXES, YAML_SUFFIXES, load_floorplan
from mapping.commands.argtypes import add_backend_options
from mapping.core.errors import ConfigError, FloorplanError
from mapping.core.fileio import atomic_write, write_json
from mapping.estimation.gate import GATES, MOVING, GateConfig
from mapping.estimation.mapper import MapperConfig
from mapping.evaluation.dynamics import (
    CLASS_MOVING,
    CLASS_STATIC,
    ForgetTracker,
    final_layout,
    gate_label_scores,
    ghost_mask,
    leave_events,
    observable_walls,
    pool_label_scores,
)
from mapping.evaluation.map_compare import compare_maps
from mapping.evaluation.trajectory_metrics import GateCounts, ate_rmse, gate_counts
from mapping.outputs.recorder import ForgetRecorder, NullRecorder
from mapping.pipeline import run_scans
from mapping.sources.scan_source import ScanSource
from mapping.study.backend import map_trials
from sim_lidar.scenarios import SCENARIOS, scenario_overrides

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``euclid-slam evaluate-gates``."""
    parser.add_argument(
        "plan", metavar="PLAN", nargs="*", help="floor plan(s): image, map_server YAML or a bundled name (lab.png)"
    )
    parser.add_argument(
        "--plans", default=None, help="a folder of plans (its .yaml files, else its images) or a comma-separated list"
    )
    parser.add_argument(
        "--scenario",
        default=None,
        help=f"comma-separated scenarios or 'all' ({', '.join(SCENARIOS)}); crosses plans x scenarios x seeds",
    )
    parser.add_argument("--out", default=None, help="folder for summary.json, runs.csv, table.md and the plots")
    parser.add_argument("--seeds", type=int, default=10, help="number of simulated runs (seeds 0..N-1)")
    parser.add_argument(
        "--first-seed",
        type=int,
        default=0,
        help="with --scenario or several plans: seeds K..K+N-1 (a study split into parts, one seed each)",
    )
    parser.add_argument("--distance", type=float, default=100.0, help="metres driven per run")
    parser.add_argument("--beams", type=int, default=360, help="lidar beams per 360-degree scan")
    parser.add_argument("--movers", type=int, default=None, help="number of movers (default 1, or the scenario's)")
    parser.add_argument("--mover-speed", type=float, default=1.0, help="mover speed, m/s")
    parser.add_argument(
        "--mover-mode", default="random_walk", help="mover behaviour: random_walk, crossing or circling"
    )
    parser.add_argument("--gates", default=",".join(GATES), help="comma-separated gates to score")
    parser.add_argument("--workers", type=int, default=2, help="processes, local or in the Dask LocalCluster")
    add_backend_options(parser)
    parser.add_argument("--json", metavar="FILE", default=None, help="write the per-gate summary as JSON here")
    parser.add_argument(
        "--config",
        metavar="FILE",
        default=None,
        help="YAML with a mapper: section (e.g. mapper.occupancy.p_miss_far) for every run of the study",
    )


def map_run(plan: Any, run: Any, gate: str, config: MapperConfig | None = None) -> dict[str, Any]:
    """Map one simulated run with one gate through the scan loop and score it against the simulator's truth.

    The map is scored against the final true layout (:mod:`mapping.evaluation.dynamics`): ghost
    cells, F1 on the observable walls, the forget times of objects that left; the gate per beam
    class, and ``gate_counts`` over moving (positive) and static beams (semi-static beams aside).
    """
    base = config or MapperConfig()
    cfg = replace(base, gate=replace(base.gate, name=gate))
    layout = final_layout(plan, run)
    dt = float(run.times[1] - run.times[0]) if run.times.shape[0] > 1 else 0.1
    tracker = ForgetTracker(leave_events(layout, run), dt)
    recorder = ForgetRecorder(NullRecorder(), tracker, cfg.occupancy.occupied_thresh)
    res = run_scans(ScanSource.from_simulated_run(run), cfg, plan, recorder)
    parts = np.column_stack([res.stage_ms["gate"], res.stage_ms["update"], res.stage_ms["occupancy"]])
    cmp_ = compare_maps(
        res.mapper.occupancy_grid().to_floorplan("constructed"),
        layout,
        tolerance_cells=2,
        observed=observable_walls(layout, run),
    )
    # ghost cells of objects that left a place the robot never saw again (no beam crossed them since)
    con = res.mapper.occupancy_grid().to_trinary()
    unseen = tracker.unseen_cells(cfg.occupancy.occupied_thresh)
    far = ghost_mask(con, layout)
    ghost_unseen = int(far[unseen[:, 0], unseen[:, 1]].sum()) if unseen.size else 0
    classes = run.classes
    return {
        "ate_rmse_m": ate_rmse(res.poses, run.poses),
        # returned beams of objects moving now (positive) and of static walls; semi-static aside
        "gate_counts": gate_counts(
            res.gate_labels == MOVING,
            classes == CLASS_MOVING,
            judged=(classes == CLASS_MOVING) | (classes == CLASS_STATIC),
        ),
        "gate_per_label": gate_label_scores(res.gate_labels, classes),
        "map_f1": cmp_.f1,
        "ghost_cells": cmp_.ghost_cells,
        "ghost_cells_unseen": ghost_unseen,
        "forget": tracker.summary(),
        "ms_per_scan_median": float(np.median(res.total_ms[1:])),
        "ms_stage_median": [float(v) for v in np.median(parts[1:], axis=0)],
        "scans": int(run.poses.shape[0]),
    }


def _one_seed(job: tuple[str, int, dict[str, Any], tuple[str, ...]]) -> dict[str, dict[str, Any]]:
    from sim_lidar.run import SimulationConfig, simulate

    plan_source, seed, sim_kwargs, gates = job
    plan = load_floorplan(plan_source)
    sim_cfg = SimulationConfig.from_dict({**sim_kwargs, "seed": seed})
    t0 = time.perf_counter()
    run = simulate(plan, sim_cfg)
    log.info("seed %d: simulated %d scans in %.1f s", seed, run.poses.shape[0], time.perf_counter() - t0)
    return {g: map_run(plan, run, g) for g in gates}


def evaluate(
    plan_source: str,
    seeds: int,
    distance: float,
    beams: int,
    movers: int,
    mover_speed: float,
    mover_mode: str,
    gates: tuple[str, ...],
    workers: int,
    backend: str = "local",
    scheduler: str | None = None,
) -> dict[str, dict[str, Any]]:
    """Simulate ``seeds`` runs, map each with every gate; the per-gate summary and per-seed results."""
    sim_kwargs = {
        "trajectory": {"distance_m": float(distance)},
        "lidar": {"beams": int(beams)},
        "movers": {"count": int(movers), "speed": float(mover_speed), "mode": mover_mode},
    }
    jobs = [(plan_source, s, sim_kwargs, gates) for s in range(seeds)]
    per_seed = map_trials(_one_seed, jobs, backend=backend, scheduler=scheduler, workers=workers)
    summary: dict[str, dict[str, Any]] = {}
    for g in gates:
        ate = np.array([r[g]["ate_rmse_m"] for r in per_seed])
        counts = GateCounts.pooled(r[g]["gate_counts"] for r in per_seed)
        entry: dict[str, Any] = {
            "ghost_cells_mean": float(np.mean([r[g].get("ghost_cells", np.nan) for r in per_seed])),
            "map_f1_mean": float(np.mean([r[g].get("map_f1", np.nan) for r in per_seed])),
            "ate_rmse_m_mean": float(ate.mean()),
            "ate_rmse_m_max": float(ate.max()),
            "recall": counts.recall,
            "false_positive_rate": counts.false_positive_rate,
            "ms_per_scan_median": float(np.median([r[g]["ms_per_scan_median"] for r in per_seed])),
            "ms_stage_median": [float(v) for v in np.median([r[g]["ms_stage_median"] for r in per_seed], axis=0)],
            "ate_rmse_m_per_seed": [float(v) for v in ate],
        }
        if "none" in gates:
            base = np.array([r["none"]["ate_rmse_m"] for r in per_seed])
            entry["beats_none_in_all_seeds"] = bool(g != "none" and np.all(ate < base))
        summary[g] = entry
    return summary


F1_GOOD = 0.97  # map F1 a run must reach to count as good (issue acceptance)


def plan_sources(positional: list[str], plans: str | None) -> list[str]:
    """The plans to study: the positional ones, then ``--plans`` (a folder or a comma-separated list)."""
    out = list(positional)
    if plans:
        from pathlib import Path

        folder = Path(plans)
        if folder.is_dir():
            found = sorted(p for p in folder.iterdir() if p.suffix.lower() in YAML_SUFFIXES)
            if not found:
                found = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                raise FloorplanError(f"{folder}: no plans (.yaml or images) in the folder; pass another --plans")
            out += [str(p) for p in found]
        else:
            out += [p.strip() for p in plans.split(",") if p.strip()]
    return out or ["lab.png"]


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for k, v in extra.items():
        out[k] = {**out.get(k, {}), **v} if isinstance(v, dict) else v
    return out


def mapper_config(user: dict[str, Any]) -> MapperConfig:
    """The mapper configuration of a study from the ``--config`` YAML (its ``mapper:`` section only)."""
    from mapping.outputs.configio import from_dict

    other = sorted(set(user) - {"mapper"})
    if other:
        raise ConfigError(f"evaluate-gates --config: only a mapper: section is read, not {other[0]!r}")
    return from_dict(MapperConfig, user.get("mapper") or {}, "mapper")


def _one_run(job: tuple[str, str, int, dict[str, Any], tuple[str, ...], dict[str, Any]]) -> dict[str, Any]:
    """Simulate one (plan, scenario, seed) and map it with every gate."""
    from sim_lidar.run import SimulationConfig, simulate

    plan_source, scenario, seed, user, gates, mapper_user = job
    plan = load_floorplan(plan_source)
    sim_cfg = SimulationConfig.from_dict({**_merge(scenario_overrides(scenario), user), "seed": seed})
    config = mapper_config(mapper_user)
    t0 = time.perf_counter()
    run = simulate(plan, sim_cfg)
    log.info("%s %s seed %d: %d scans in %.1f s", plan.name, scenario, seed, run.steps, time.perf_counter() - t0)
    maps = {g: map_run(plan, run, g, config) for g in gates}
    return {"plan": plan.name, "scenario": scenario, "seed": seed, "gates": maps}


def study(
    plans: list[str],
    scenarios: tuple[str, ...],
    seeds: int,
    user: dict[str, Any],
    gates: tuple[str, ...],
    workers: int,
    backend: str = "local",
    scheduler: str | None = None,
    mapper_user: dict[str, Any] | None = None,
    first_seed: int = 0,
) -> tuple[dict[str, dict[str, dict[str, Any]]], list[dict[str, Any]]]:
    """Plans x scenarios x seeds, each mapped with every gate: the summary per scenario and gate, and the runs.

    ``mapper_user`` is the ``--config`` YAML (a ``mapper:`` section; the defaults when None); the
    seeds are ``first_seed .. first_seed + seeds - 1``.
    """
    mapper_user = mapper_user or {}
    mapper_config(mapper_user)  # validates before any run starts
    seed_list = range(first_seed, first_seed + seeds)
    jobs = [(p, sc, s, user, gates, mapper_user) for sc in scenarios for p in plans for s in seed_list]
    runs = map_trials(_one_run, jobs, backend=backend, scheduler=scheduler, workers=workers)
    summary: dict[str, dict[str, dict[str, Any]]] = {}
    for sc in scenarios:
        mine = [r for r in runs if r["scenario"] == sc]
        summary[sc] = {}
        for g in gates:
            rows = [r["gates"][g] for r in mine]
            counts = GateCounts.pooled(x["gate_counts"] for x in rows)
            f1 = np.array([x["map_f1"] for x in rows])
            forget = [x["forget"] for x in rows]
            medians = [f["forget_s_median"] for f in forget if np.isfinite(f["forget_s_median"])]
            summary[sc][g] = {
                "runs": len(rows),
                "ghost_cells_mean": float(np.mean([x["ghost_cells"] for x in rows])),
                "ghost_cells_max": int(np.max([x["ghost_cells"] for x in rows])),
                "ghost_cells_unseen_mean": float(np.mean([x["ghost_cells_unseen"] for x in rows])),
                "map_f1_mean": float(f1.mean()),
                "map_f1_min": float(f1.min()),
                "map_f1_good_fraction": float(np.mean(f1 >= F1_GOOD)),
                "ate_rmse_m_mean": float(np.mean([x["ate_rmse_m"] for x in rows])),
                "ate_rmse_m_max": float(np.max([x["ate_rmse_m"] for x in rows])),
                "recall": counts.recall,
                "false_positive_rate": counts.false_positive_rate,
                "gate_per_label": pool_label_scores([x["gate_per_label"] for x in rows]),
                "forget": {
                    "events_mapped": int(sum(f["mapped"] for f in forget)),
                    "events_forgotten": int(sum(f["forgotten"] for f in forget)),
                    "forget_s_median": float(np.median(medians)) if medians else float("nan"),
                    "forget_s_max": float(np.nanmax([f["forget_s_max"] for f in forget]))
                    if any(np.isfinite(f["forget_s_max"]) for f in forget)
                    else float("nan"),
                },
                "ms_per_scan_median": float(np.median([x["ms_per_scan_median"] for x in rows])),
            }
    return summary, runs


def _study_table(summary: dict[str, dict[str, dict[str, Any]]]) -> str:
    lines = [
        "| scenario | gate | runs | ghost cells (mean) | of them never seen again | map F1 (mean) | F1 >= 0.97 | "
        "ATE mean (m) | recall | FPR | forgotten / mapped | forget median (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for sc, per_gate in summary.items():
        for g, e in per_gate.items():
            f = e["forget"]
            lines.append(
                f"| {sc} | {g} | {e['runs']} | {e['ghost_cells_mean']:.1f} | {e['ghost_cells_unseen_mean']:.1f} | "
                f"{e['map_f1_mean']:.3f} | "
                f"{100 * e['map_f1_good_fraction']:.0f} % | {e['ate_rmse_m_mean']:.4f} | {e['recall']:.3f} | "
                f"{e['false_positive_rate']:.4f} | {f['events_forgotten']} / {f['events_mapped']} | "
                f"{f['forget_s_median']:.1f} |"
            )
    return "\n".join(lines) + "\n"


def _write_study(out: str, summary: dict, runs: list[dict[str, Any]], gates: tuple[str, ...]) -> list[str]:
    """summary.json, runs.csv, table.md and a box plot per scenario (ghost cells, map F1, ATE per gate)."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mapping.core.fileio import atomic_path, ensure_dir

    folder = ensure_dir(Path(out))
    written = [folder / "summary.json", folder / "runs.csv", folder / "table.md"]
    write_json(written[0], summary)
    with atomic_write(written[1]) as fh:
        fh.write(
            "plan,scenario,seed,gate,ate_rmse_m,map_f1,ghost_cells,ghost_cells_unseen,recall,false_positive_rate,"
            "forget_s_median\n"
        )
        for r in runs:
            for g, x in r["gates"].items():
                c = x["gate_counts"]
                fh.write(
                    f"{r['plan']},{r['scenario']},{r['seed']},{g},{x['ate_rmse_m']:.6f},{x['map_f1']:.6f},"
                    f"{x['ghost_cells']},{x['ghost_cells_unseen']},{c.recall:.6f},{c.false_positive_rate:.6f},{x['forget']['forget_s_median']:.3f}\n"
                )
    with atomic_write(written[2]) as fh:
        fh.write(_study_table(summary))
    for sc in summary:
        mine = [r for r in runs if r["scenario"] == sc]
        fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), constrained_layout=True)
        for ax, key, title in zip(
            axes, ("ghost_cells", "map_f1", "ate_rmse_m"), ("ghost cells", "map F1", "ATE RMSE (m)"), strict=True
        ):
            ax.boxplot([[r["gates"][g][key] for r in mine] for g in gates], tick_labels=list(gates))
            ax.set_title(f"{sc}: {title}")
            if key == "ghost_cells":
                ax.set_yscale("symlog")
        path = folder / f"gates_{sc}.png"
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=100, format="png")
        plt.close(fig)
        written.append(path)
    return [str(p) for p in written]


def _run_study(args: argparse.Namespace, gates: tuple[str, ...]) -> int:
    names = (
        SCENARIOS if args.scenario in (None, "all") else tuple(s.strip() for s in args.scenario.split(",") if s.strip())
    )
    for name in names:
        scenario_overrides(name)  # validates the name
    plans = plan_sources(args.plan, args.plans)
    user: dict[str, Any] = {"trajectory": {"distance_m": float(args.distance)}, "lidar": {"beams": int(args.beams)}}
    user["movers"] = {"speed": float(args.mover_speed)}
    if args.movers is not None:
        user["movers"]["count"] = int(args.movers)
    t0 = time.perf_counter()
    n_runs = len(plans) * len(names) * args.seeds
    from mapping.outputs.configio import read_yaml_config

    mapper_user = read_yaml_config(args.config) if args.config else {}
    summary, runs = study(
        plans,
        names,
        args.seeds,
        user,
        gates,
        min(args.workers, n_runs),
        backend=args.backend,
        scheduler=args.scheduler,
        mapper_user=mapper_user,
        first_seed=args.first_seed,
    )
    print(
        f"{len(plans)} plan(s) x {len(names)} scenario(s) x {args.seeds} seed(s) = {n_runs} runs, "
        f"{args.distance:g} m each; {time.perf_counter() - t0:.0f} s"
    )
    print(_study_table(summary), end="")
    if args.out:
        for p in _write_study(args.out, summary, runs, gates):
            print(f"wrote {p}")
    if args.json:
        write_json(args.json, summary)
        print(f"wrote {args.json}")
    return 0


def run(args: argparse.Namespace) -> int:
    """Entry point of ``euclid-slam evaluate-gates``."""
    gates = tuple(g.strip() for g in args.gates.split(",") if g.strip())
    for g in gates:
        GateConfig(name=g)  # validates the name
    if args.seeds < 1:
        raise ConfigError(f"--seeds={args.seeds}: give at least 1 seed")
    if args.first_seed < 0:
        raise ConfigError(f"--first-seed={args.first_seed}: give a seed >= 0")
    if args.workers < 1:
        raise ConfigError(f"--workers={args.workers}: give at least 1 process")
    if (
        args.scenario is not None
        or args.plans is not None
        or len(args.plan) > 1
        or args.out is not None
        or args.config is not None
    ):
        return _run_study(args, gates)
    args.plan = args.plan[0] if args.plan else "lab.png"
    args.movers = 1 if args.movers is None else args.movers
    t0 = time.perf_counter()
    summary = evaluate(
        args.plan,
        args.seeds,
        args.distance,
        args.beams,
        args.movers,
        args.mover_speed,
        args.mover_mode,
        gates,
        min(args.workers, args.seeds),
        backend=args.backend,
        scheduler=args.scheduler,
    )
    print(
        f"{args.seeds} seeds, {args.distance:g} m per run, {args.beams} beams, "
        f"{args.movers} mover(s) at {args.mover_speed:g} m/s ({args.mover_mode}); {time.perf_counter() - t0:.0f} s"
    )
    header = (
        f"{'gate':<10} {'ATE mean m':>10} {'ATE max m':>10} {'recall':>7} {'FP rate':>8} {'ms/scan':>8}  beats none"
    )
    print(header)
    for g, e in summary.items():
        beats = "-" if g == "none" or "beats_none_in_all_seeds" not in e else str(e["beats_none_in_all_seeds"])
        print(
            f"{g:<10} {e['ate_rmse_m_mean']:>10.4f} {e['ate_rmse_m_max']:>10.4f} {e['recall']:>7.3f} "
            f"{e['false_positive_rate']:>8.4f} {e['ms_per_scan_median']:>8.3f}  {beats}"
        )
    if args.json:
        write_json(args.json, summary)
        print(f"wrote {args.json}")
    return 0
