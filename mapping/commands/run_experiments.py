"""Run the paper's four landmark experiments and write summary.csv, trials.csv, figures and report.md.

E1 (moving landmarks), E2 (landmarks), E3 (waypoints) and E4 (time per step) of
``mapping.study.experiments``; every method runs on the same generated data per trial. The outputs go
into ``--out``: ``summary.csv`` (one row per experiment point and method), ``trials.csv`` (one
row per trial and method), ``E1.png`` ... ``E4.png`` (mean with 95 % band per method),
``report.md`` (the tables, the acceptance check, the paper's Fig. 3 case) and ``config.json``.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import logging
import math
import os
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np

from mapping.commands.argtypes import add_backend_options
from mapping.core.errors import ConfigError
from mapping.core.fileio import atomic_path, atomic_write, ensure_dir
from mapping.study import experiments as ex
from mapping.study.landmark_slam import METHODS, SlamConfig

log = logging.getLogger(__name__)

SUMMARY_FIELDS = (
    "experiment", "parameter", "value", "method", "trials", "mean_iae", "ci95_iae", "mean_ate_m",
    "mean_final_m", "win_rate_vs_conventional", "win_rate_vs_chi2", "mean_ms_per_step", "median_ms_per_step",
    "mean_map_rmse_m", "mean_movers_in_map", "gate_precision", "gate_recall", "mean_steps", "failures",
)  # fmt: skip
TRIAL_FIELDS = (
    "experiment", "parameter", "value", "trial", "method", "iae", "ate_m", "final_m", "map_rmse_m",
    "movers_in_map", "gate_precision", "gate_recall", "ms_per_step", "steps", "failed_step",
)  # fmt: skip
COLORS = {
    "conventional": "tab:red", "chi2": "tab:orange", "proposed": "tab:blue", "adaptive": "tab:green", "ekf": "tab:gray",
}  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``euclid-slam experiments``."""
    parser.add_argument("--out", required=True, help="output folder (created if missing)")
    parser.add_argument(
        "--experiments", nargs="+", default=list(ex.EXPERIMENTS), choices=list(ex.EXPERIMENTS), help="which experiments"
    )
    parser.add_argument("--trials", type=int, default=100, help="trials per experiment point")
    parser.add_argument(
        "--jobs", type=int, default=os.cpu_count() or 1, help="worker processes, local or in the Dask LocalCluster"
    )
    add_backend_options(parser)
    parser.add_argument("--seed", type=int, default=0, help="base seed of the study")
    parser.add_argument(
        "--max-points",
        type=int,
        default=None,
        help="use at most this many evenly spaced points per experiment (smoke runs)",
    )
    parser.add_argument("--circling-seeds", type=int, default=5, help="trials of the paper's Fig. 3 circling case")


def _cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children, seconds."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _fmt(v) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.6g}"
    return str(v)


def _csv_text(rows, fields) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: _fmt(r.get(k)) for k in fields})
    return buf.getvalue()


def _run_trials(args, tasks):
    from tqdm import tqdm

    quiet = not sys.stderr.isatty()
    with tqdm(total=len(tasks), desc="trials", unit="trial", disable=quiet) as bar:
        return ex.run_tasks(tasks, jobs=args.jobs, progress=bar.update, backend=args.backend, scheduler=args.scheduler)


def _plot(summary, name: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    exp = ex.EXPERIMENTS[name]
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    timing = name == "E4"
    for method in exp.methods:
        rs = [r for r in summary if r["experiment"] == name and r["method"] == method]
        if not rs:
            continue
        xs = np.array([r["value"] for r in rs], dtype=float)
        if timing:
            ys = np.array([r["mean_ms_per_step"] for r in rs])
            band = np.array([r.get("ci95_ms_per_step", np.nan) for r in rs])
        else:
            ys = np.array([r["mean_iae"] for r in rs])
            band = np.array([r["ci95_iae"] for r in rs])
        style = "s--" if method == "ekf" else "o-"  # ekf overlaps conventional: dashed
        ax.plot(xs, ys, style, color=COLORS.get(method), label=method, ms=3)
        ok = np.isfinite(band)
        if ok.any():
            ax.fill_between(xs[ok], (ys - band)[ok], (ys + band)[ok], color=COLORS.get(method), alpha=0.2, lw=0)
    ax.set_xlabel(exp.label)
    if timing:
        ax.set_ylabel("filter time per step (ms), mean and 95 % band")
    else:
        ax.set_ylabel("IAE of the xy trajectory (m s), mean and 95 % band")
        ax.set_yscale("log")
    ax.set_title(exp.title, fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def _timing_ci(rows, summary) -> None:
    """Add the 95 % band of the per-step time to the summary rows (for the E4 figure)."""
    groups: dict[tuple, list[float]] = {}
    for r in rows:
        groups.setdefault((r["experiment"], r["value"], r["method"]), []).append(r["ms_per_step"])
    for s in summary:
        v = np.array(groups[(s["experiment"], s["value"], s["method"])])
        s["ci95_ms_per_step"] = float(1.96 * v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else float("nan")


def _table(summary, name: str) -> str:
    exp = ex.EXPERIMENTS[name]
    rs = [r for r in summary if r["experiment"] == name]
    values = sorted({r["value"] for r in rs})
    idx = {(r["value"], r["method"]): r for r in rs}
    lines = []
    if name == "E4":
        head = f"| {exp.parameter} | " + " | ".join(f"{m} ms/step (mean, median)" for m in exp.methods) + " |"
        lines += [head, "|" + "---|" * (1 + len(exp.methods))]
        for v in values:
            cells = [
                f"{idx[(v, m)]['mean_ms_per_step']:.4f}, {idx[(v, m)]['median_ms_per_step']:.4f}" for m in exp.methods
            ]
            lines.append(f"| {v} | " + " | ".join(cells) + " |")
        return "\n".join(lines)
    head = f"| {exp.parameter} | " + " | ".join(f"{m} IAE ± CI95" for m in exp.methods)
    chi2 = "chi2" in exp.methods
    head += " | proposed ATE m | conventional ATE m | proposed win rate |"
    head += " proposed win rate vs chi2 | chi2 gate P / R |" if chi2 else ""
    head += " proposed gate P / R |"
    lines += [head, "|" + "---|" * (1 + len(exp.methods) + 4 + 2 * chi2)]
    for v in values:
        cells = [f"{idx[(v, m)]['mean_iae']:.2f} ± {idx[(v, m)]['ci95_iae']:.2f}" for m in exp.methods]
        p = idx[(v, "proposed")]
        c = idx[(v, "conventional")]
        cells += [f"{p['mean_ate_m']:.3f}", f"{c['mean_ate_m']:.3f}", f"{p['win_rate_vs_conventional']:.2f}"]
        if chi2:
            q = idx[(v, "chi2")]
            cells += [f"{p['win_rate_vs_chi2']:.2f}", f"{q['gate_precision']:.3f} / {q['gate_recall']:.3f}"]
        cells.append(f"{p['gate_precision']:.3f} / {p['gate_recall']:.3f}")
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _report(args, summary, accept, circling, seconds, n_tasks) -> str:
    out = ["# Landmark study: results", ""]
    out.append(
        f"Command: `euclid-slam experiments --out {args.out} --trials {args.trials} --jobs {args.jobs} "
        f"--seed {args.seed} --experiments {' '.join(args.experiments)}"
        + (f" --max-points {args.max_points}" if args.max_points else "")
        + (f" --backend {args.backend}" if args.backend != "local" else "")
        + (f" --scheduler {args.scheduler}" if args.scheduler else "")
        + "`"
    )
    where = (
        f"the Dask cluster at {args.scheduler}" if args.scheduler else f"{args.jobs} {args.backend} worker process(es)"
    )
    out.append(
        f"Wall time {seconds:.1f} s (CPU time {getattr(args, 'cpu_seconds', float('nan')):.1f} s) for {n_tasks} "
        f"trials on {where}, {os.cpu_count()} CPU(s), Python {platform.python_version()}; "
        f"system load average at the end {os.getloadavg()[0]:.1f}."
    )
    out.append("")
    out.append(
        "IAE: integral of the xy position error over time (m s, trapezoidal); ATE: RMSE of the xy error (m); "
        "win rate: fraction of trials in which the method's IAE is below the conventional UKF's on the same data "
        "(vs chi2: below the chi-square gated UKF's, the textbook baseline); "
        "gate P / R: precision and recall of the 'moving' label on moving landmarks over judged observations."
    )
    for name in args.experiments:
        exp = ex.EXPERIMENTS[name]
        out += ["", f"## {exp.title}", "", f"![{name}]({name}.png)", "", _table(summary, name)]
    if accept:
        failed = [a for a in accept if not a["passed"]]
        out += ["", "## Acceptance: proposed mean IAE below conventional at every E1-E3 point with N_d >= 1", ""]
        out.append(
            f"{len(accept) - len(failed)} of {len(accept)} points pass."
            + ("" if not failed else " Failing: " + ", ".join(f"{a['experiment']}={a['value']}" for a in failed))
        )
    if circling:
        out += ["", "## The paper's Fig. 3 case: a landmark circling the robot", ""]
        out.append(
            "One landmark rotates 0.2 rad per step about the robot's new position, so its distance always equals "
            "the stationary prediction; six static landmarks, no other movers. Fraction of the circling "
            "landmark's observations used in an update, and trajectory errors, mean over "
            f"{len(circling)} seeds:"
        )
        out += ["", "| method | used fraction | IAE m s | ATE m |", "|---|---|---|---|"]
        for m in ("proposed", "adaptive"):
            u = np.mean([c[m]["used_fraction"] for c in circling])
            i = np.mean([c[m]["iae"] for c in circling])
            a = np.mean([c[m]["ate_m"] for c in circling])
            out.append(f"| {m} | {u:.3f} | {i:.2f} | {a:.3f} |")
        out.append("")
        out.append("The Euclidean test keeps the circling landmark; the adaptive chi-square gate drops it.")
    out.append("")
    return "\n".join(out)


def run(args: argparse.Namespace) -> int:
    """Run the experiments and write the outputs."""
    if args.trials < 1:
        raise ConfigError(f"--trials={args.trials}: must be at least 1")
    if args.jobs < 1:
        raise ConfigError(f"--jobs={args.jobs}: must be at least 1")
    if args.max_points is not None and args.max_points < 1:
        raise ConfigError(f"--max-points={args.max_points}: must be at least 1")
    out = ensure_dir(args.out)
    tasks = ex.tasks_for(args.experiments, args.trials, args.seed, max_points=args.max_points)
    t0 = time.perf_counter()
    cpu0 = _cpu_seconds()
    rows = _run_trials(args, tasks)
    seconds = time.perf_counter() - t0
    args.cpu_seconds = _cpu_seconds() - cpu0
    summary = ex.summarise(rows)
    _timing_ci(rows, summary)
    accept = ex.acceptance(summary)
    circling = [ex.circling_case(seed) for seed in range(args.circling_seeds)]
    written = []
    with atomic_write(out / "trials.csv") as fh:
        fh.write(_csv_text(rows, TRIAL_FIELDS))
    written.append(out / "trials.csv")
    with atomic_write(out / "summary.csv") as fh:
        fh.write(_csv_text(summary, SUMMARY_FIELDS))
    written.append(out / "summary.csv")
    for name in args.experiments:
        _plot(summary, name, out / f"{name}.png")
        written.append(out / f"{name}.png")
    with atomic_write(out / "report.md") as fh:
        fh.write(_report(args, summary, accept, circling, seconds, len(tasks)))
    written.append(out / "report.md")
    config = {
        "experiments": {n: {"parameter": e.parameter, "values": list(e.values), "fixed": e.fixed, "methods": list(e.methods)}
                        for n, e in ex.EXPERIMENTS.items() if n in args.experiments},
        "trials": args.trials, "seed": args.seed, "jobs": args.jobs, "max_points": args.max_points,
        "backend": args.backend, "scheduler": args.scheduler,
        "slam": SlamConfig().__dict__, "methods": list(METHODS), "wall_seconds": seconds,
        "cpu_seconds": args.cpu_seconds,
    }  # fmt: skip
    with atomic_write(out / "config.json") as fh:
        json.dump(config, fh, indent=2)
    written.append(out / "config.json")
    n_fail = sum(not a["passed"] for a in accept)
    print(f"{len(tasks)} trials in {seconds:.1f} s; acceptance: {len(accept) - n_fail}/{len(accept)} points pass")
    for p in written:
        print(f"  wrote {p}")
    return 0
