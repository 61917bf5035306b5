"""euclid-slam bench-logs: every real-log run of the BENCHMARKS table, on short slices of the logs."""

from __future__ import annotations

import json
import math
import shutil

from mapping.cli import main
from mapping.commands.bench_logs import plan_runs
from tests.conftest import log_head


def test_plan_lists_the_table_rows(tmp_path):
    names = [name for name, *_ in plan_runs(tmp_path, [1, 2], sweep=False)]
    assert names == ["intel_perturbed_s1", "intel_perturbed_s2", "intel_none", "intel_kiss_icp", "csail_log"]
    swept = plan_runs(tmp_path, [1], sweep=True)
    assert len(swept) == 4 + 12 and swept[-1][3]["prealign"]["local_scans"] == 40


def test_missing_logs_are_one_line_and_exit_2(tmp_path, capsys):
    assert main(["bench-logs", "--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "intel.gfs.log" in err[0] and "--data" in err[0]


def test_slices_run_and_are_scored(tmp_path, shared_lidar, capsys):
    data = tmp_path / "data"
    data.mkdir()
    log_head(shared_lidar / "intel.gfs.log", data / "intel.gfs.log", 1200)  # about 50 scans
    shutil.copy(shared_lidar / "intel.relations", data / "intel.relations")
    log_head(shared_lidar / "csail.corrected.gfs", data / "csail.corrected.gfs", 490)
    out_json = tmp_path / "table.json"
    assert (
        main(["bench-logs", "--data", str(data), "--out", str(tmp_path / "o"), "--seeds", "1", "--json", str(out_json)])
        == 0
    )
    rows = {row["run"]: row for row in json.loads(out_json.read_text())}
    assert list(rows) == ["intel_perturbed_s1", "intel_none", "intel_kiss_icp", "csail_log"]
    for name in ("intel_perturbed_s1", "intel_none"):
        est, kiss = rows[name]["estimate"], rows[name]["kiss_icp"]
        assert est["count"] > 50 and est["count"] == kiss["count"]  # the relations within the slice
        assert 0.0 < est["trans_mean_m"] < 0.5 and math.isfinite(kiss["trans_mean_m"])
    assert rows["intel_kiss_icp"]["estimate"]["count"] > 50
    csail = rows["csail_log"]
    assert 0.0 <= csail["estimate"]["mean_m"] <= csail["estimate"]["max_m"] < 1.0
    assert csail["log_poses"]["count"] == csail["estimate"]["count"] > 0
    printed = capsys.readouterr().out
    assert "intel_none" in printed and "KISS-ICP" in printed and "raw odometry" in printed
    # each run writes map-log's own outputs, through the same library (mapping.log_mapping)
    metrics = json.loads((tmp_path / "o" / "intel_none" / "metrics.json").read_text())
    assert metrics["odometry"] == "none" and metrics["scans"] > 40
    assert (tmp_path / "o" / "intel_none" / "estimate.tum").is_file()


def _scans(n: int = 6, beams: int = 5):
    import numpy as np

    from mapping.sources.logreader import Scans

    rng = np.random.default_rng(3)
    ranges = rng.uniform(0.5, 20.0, (n, beams))
    poses = np.column_stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)])
    return Scans(
        times=np.arange(n, dtype=float),
        ranges=ranges,
        angles=np.linspace(-1.0, 1.0, beams),
        poses=poses,
        odom_poses=poses + 0.1,
        max_range=30.0,
        kind="FLASER",
    )


def test_variants_make_the_logs_of_other_robots():
    import numpy as np

    from mapping.commands.bench_logs import SLAM_VARIANTS, variant_scans

    scans = _scans()
    assert variant_scans(scans, None) is scans
    half = variant_scans(scans, "every-2nd-scan")
    assert half.times.tolist() == [0.0, 2.0, 4.0] and np.array_equal(half.poses, scans.poses[::2])
    assert np.array_equal(half.ranges, scans.ranges[::2]) and np.array_equal(half.odom_poses, scans.odom_poses[::2])
    short = variant_scans(scans, "range-10m")
    far = scans.ranges > 10.0
    assert far.any() and np.isnan(short.ranges[far]).all() and np.array_equal(short.ranges[~far], scans.ranges[~far])
    assert short.max_range == 10.0
    noisy, again = variant_scans(scans, "noise-2cm"), variant_scans(scans, "noise-2cm")
    assert np.array_equal(noisy.ranges, again.ranges)  # seeded: the same noise every run
    d = noisy.ranges - scans.ranges
    assert 0.005 < float(np.std(d)) < 0.05 and np.array_equal(noisy.poses, scans.poses)
    held = variant_scans(_scans(n=45), "stops")  # scans 19 and 39 held for 10 more
    assert len(held) == 45 + 2 * 10 and np.all(np.diff(held.times) >= 0.0)
    assert np.array_equal(held.poses[19:30], np.tile([19.0, 0.0, 0.0], (11, 1)))
    d = held.ranges[20:30] - held.ranges[19]
    assert np.all(np.abs(d) > 0.0) and 0.003 < float(np.std(d)) < 0.03  # fresh 1 cm noise on each held scan
    assert held.times[19:30].tolist() == [19.0] * 11 and held.times[30] == 20.0
    assert set(SLAM_VARIANTS) == {"every-2nd-scan", "range-10m", "noise-2cm", "stops"}


def test_a_variant_without_slam_is_one_line_and_exit_2(tmp_path, capsys):
    assert main(["bench-logs", "--data", str(tmp_path), "--variant", "range-10m"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--slam" in err[0]
