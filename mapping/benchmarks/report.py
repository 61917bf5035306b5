"""The summary of a benchmark run: the flat headline figures, the targets and the printed table."""

from __future__ import annotations

from typing import Any

from mapping.benchmarks.common import (
    PAPER_SLAM_MS,
    TARGET_BEST_ATE_RATIO,
    TARGET_BEST_MS_RATIO,
    TARGET_MAP_WALL_S,
    TARGET_MAPPER_MS,
    TARGET_MRAYS,
    TARGET_OPEN3D_RATIO,
    TARGET_SLAM_MS,
    spread,
)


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


def table(results: dict[str, Any]) -> str:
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
