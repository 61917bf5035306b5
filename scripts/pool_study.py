"""Pool the ``runs.csv`` of a gate study run in parts (one ``evaluate-gates --first-seed K`` per part).

    python scripts/pool_study.py study/s*/*/runs.csv [--gate adaptive] [--out table.md]

Prints, per scenario and gate: runs, the means of ghost cells (and of those never seen again),
map F1, ATE, the fraction of runs with map F1 >= 0.97, the worst F1, and recall and false-positive
rate averaged over runs (each run's own rates; ``summary.json`` of one part pools beam counts
instead). Then the runs with F1 >= 0.97 by plan kind (the ``_kind`` suffix of a generated plan's
name) and the list of runs below 0.97.
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from mapping.commands.evaluate_gates import F1_GOOD


def read_runs(paths: list[str]) -> list[dict[str, str]]:
    """Every row of the given ``runs.csv`` files; a (plan, scenario, seed, gate) seen twice is an error."""
    rows: list[dict[str, str]] = []
    seen: set[tuple[str, str, str, str]] = set()
    for p in paths:
        with open(p, newline="") as fh:
            for row in csv.DictReader(fh):
                key = (row["plan"], row["scenario"], row["seed"], row["gate"])
                if key in seen:
                    raise SystemExit(f"{p}: run {key} is in two parts; pass each part once")
                seen.add(key)
                rows.append(row)
    return rows


def kind(plan: str) -> str:
    """A generated plan's kind: the last ``_`` part of its name (plan_017_corridors -> corridors)."""
    return plan.rsplit("_", 1)[-1] if "_" in plan else plan


def tables(rows: list[dict[str, str]]) -> str:
    """The pooled table, the table by plan kind and the runs below F1_GOOD, as markdown."""
    groups: dict[tuple[str, str], list[dict[str, str]]] = defaultdict(list)
    for r in rows:
        groups[(r["scenario"], r["gate"])].append(r)
    out = [
        "| scenario | gate | runs | seeds | ghost cells (mean) | of them never seen again | map F1 (mean) | "
        f"F1 >= {F1_GOOD} | worst F1 | ATE mean (m) | recall | FPR |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    total_good = defaultdict(int)
    total = defaultdict(int)
    for (sc, g), rs in groups.items():
        f1 = np.array([float(r["map_f1"]) for r in rs])
        seeds = sorted({int(r["seed"]) for r in rs})
        total_good[g] += int(np.sum(f1 >= F1_GOOD))
        total[g] += f1.size
        out.append(
            f"| {sc} | {g} | {len(rs)} | {','.join(map(str, seeds))} | "
            f"{np.mean([float(r['ghost_cells']) for r in rs]):.1f} | "
            f"{np.mean([float(r['ghost_cells_unseen']) for r in rs]):.1f} | {f1.mean():.3f} | "
            f"{100 * np.mean(f1 >= F1_GOOD):.1f} % | {f1.min():.3f} | "
            f"{np.mean([float(r['ate_rmse_m']) for r in rs]):.4f} | "
            f"{np.mean([float(r['recall']) for r in rs]):.3f} | "
            f"{np.mean([float(r['false_positive_rate']) for r in rs]):.4f} |"
        )
    for g in total:
        out.append(f"| all | {g} | {total[g]} | | | | | {100 * total_good[g] / total[g]:.1f} % | | | | |")
    kinds = sorted({kind(r["plan"]) for r in rows})
    out += ["", "| scenario | gate | " + " | ".join(kinds) + " |", "|---|---|" + "---|" * len(kinds)]
    for (sc, g), rs in groups.items():
        cells = []
        for k in kinds:
            mine = [float(r["map_f1"]) >= F1_GOOD for r in rs if kind(r["plan"]) == k]
            cells.append(f"{sum(mine)} / {len(mine)}")
        out.append(f"| {sc} | {g} | " + " | ".join(cells) + " |")
    low = sorted((r for r in rows if float(r["map_f1"]) < F1_GOOD), key=lambda r: (r["plan"], r["scenario"], r["seed"]))
    out += ["", f"Runs below F1 {F1_GOOD} ({len(low)}):", ""]
    out += [
        f"- {r['plan']} {r['scenario']} seed {r['seed']} {r['gate']}: F1 {float(r['map_f1']):.3f}, "
        f"ghost cells {r['ghost_cells']}, ATE {float(r['ate_rmse_m']):.4f} m"
        for r in low
    ]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="runs.csv files of the parts")
    parser.add_argument("--gate", default=None, help="only this gate")
    parser.add_argument("--out", default=None, help="also write the tables to this markdown file")
    args = parser.parse_args(argv)
    missing = [p for p in args.runs if not Path(p).is_file()]
    if missing:
        print(f"pool_study: {missing[0]}: no such runs.csv; pass the parts' runs.csv files", file=sys.stderr)
        return 2
    rows = read_runs(args.runs)
    if args.gate:
        rows = [r for r in rows if r["gate"] == args.gate]
    if not rows:
        print("pool_study: no runs in these files; run evaluate-gates with --out first", file=sys.stderr)
        return 2
    text = tables(rows)
    print(text, end="")
    if args.out:
        from mapping.core.fileio import atomic_write

        with atomic_write(Path(args.out)) as fh:
            fh.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
