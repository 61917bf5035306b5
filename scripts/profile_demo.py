"""Wall time, CPU time and memory of ``map_floorplan.py`` stage by stage (the issue-15 table).

Runs the command in this process with its steps wrapped in timers and prints one row per
stage: wall seconds, CPU seconds (``time.process_time``, the figure that means something on a
shared machine), the resident set size after the stage and the peak so far::

    .venv/bin/python scripts/profile_demo.py -- lab.png --quiet --out /tmp/demo
    .venv/bin/python scripts/profile_demo.py --source /tmp/main -- lab.png --quiet --out /tmp/demo_main

``--source DIR`` imports the project from another checkout (``git archive main | tar -x -C DIR``)
instead of this one, for an A/B comparison in alternating runs; that checkout's numba kernels
compile into its own cache on its first run. The recorder's rows (``rec ...``) are inside the
mapper loop's time; the ``imports`` row includes rerun unless ``--no-record`` is given. The
simulation runs in this process, not in the command's worker process, so the stages add up
to the command's CPU time (not to its wall time, which overlaps them).
"""

from __future__ import annotations

import inspect
import resource
import sys
import time
from typing import Any

T_WALL0, T_CPU0 = time.perf_counter(), time.process_time()


def _rss_mb() -> tuple[float, float]:
    """(current, peak) resident set size of this process, MB."""
    current = 0.0
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS"):
                current = int(line.split()[1]) / 1024
    return current, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main(argv: list[str]) -> int:
    """Parse ``[--source DIR] -- ARGS`` and run ``map_floorplan.py ARGS`` with timed stages."""
    if "--" in argv:
        split = argv.index("--")
        own, args = argv[:split], argv[split + 1 :]
    else:
        own, args = [], argv
    if own[:1] == ["--source"] and len(own) == 2:
        # another checkout first on the path, and not the editable install's finder
        sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in repr(f).lower()]
        sys.path.insert(0, own[1])
    elif own:
        print("usage: profile_demo.py [--source DIR] -- MAP_FLOORPLAN_ARGS", file=sys.stderr)
        return 2

    import mapping.cli
    import mapping.commands.map_floorplan as command
    from mapping.estimation import mapper as mapper_mod
    from sim_lidar import run as run_mod

    stages: dict[str, list[Any]] = {}

    def wrap(owner: Any, name: str, label: str, **fixed: Any) -> None:
        inner = getattr(owner, name)

        def timed(*a: Any, **k: Any) -> Any:
            k.update(fixed)
            w, c = time.perf_counter(), time.process_time()
            try:
                return inner(*a, **k)
            finally:
                row = stages.setdefault(label, [0.0, 0.0, (0.0, 0.0)])
                row[0] += time.perf_counter() - w
                row[1] += time.process_time() - c
                row[2] = _rss_mb()

        setattr(owner, name, timed)

    if "--no-record" not in args:
        from mapping.outputs import recording

        for name in ("__init__", "log_scan", "log_occupancy", "flush", "log_final", "close"):
            wrap(recording.RerunRecorder, name, f"rec {name.strip('_')}")
    stages["imports"] = [time.perf_counter() - T_WALL0, time.process_time() - T_CPU0, _rss_mb()]
    wrap(command, "load_floorplan", "plan load")
    wrap(run_mod, "plan_trajectory", "sim: trajectory")
    wrap(run_mod, "simulate_movers", "sim: movers")
    wrap(run_mod.Raycaster, "cast", "sim: ray casting")
    # the simulation in this process (not in map_floorplan's worker process), so that its stages are timed
    simulate = "_simulate_and_score" if hasattr(command, "_simulate_and_score") else "_simulate"
    serial = {"worker": False} if "worker" in inspect.signature(getattr(command, simulate)).parameters else {}
    wrap(command, simulate, "simulation (all)", **serial)
    wrap(command, "observable_walls", "observable walls")
    wrap(mapper_mod.Mapper, "step", "mapper steps")
    wrap(command, "_run_mapper", "mapper loop (all)")
    wrap(command, "_evaluate", "evaluation")
    wrap(command, "_write_outputs", "outputs")
    try:
        code = mapping.cli.script_main("mapping.commands.map_floorplan", args)
    finally:
        print(f"{'stage':22s} {'wall s':>7s} {'CPU s':>7s} {'RSS MB':>7s} {'peak MB':>8s}", file=sys.stderr)
        for label, (w, c, (now, peak)) in stages.items():
            print(f"{label:22s} {w:7.2f} {c:7.2f} {now:7.0f} {peak:8.0f}", file=sys.stderr)
        now, peak = _rss_mb()
        w, c = time.perf_counter() - T_WALL0, time.process_time() - T_CPU0
        print(f"{'total':22s} {w:7.2f} {c:7.2f} {now:7.0f} {peak:8.0f}", file=sys.stderr)
    return code


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
