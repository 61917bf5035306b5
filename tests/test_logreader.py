"""CARMEN / GMapping log reader: counts on the real logs, round trips, beam layouts, bad lines."""

from __future__ import annotations

import gzip
import math
from pathlib import Path

import numpy as np
import pytest

from mapping.core.errors import ConfigError, DataFormatError
from mapping.sources.logreader import DEFAULT_MAX_RANGE, carmen_angle_increment, read_log, read_relations, write_carmen
from tests.conftest import log_head

# ---------------------------------------------------------------- the real logs


def test_intel_counts_layout_and_no_returns(shared_lidar):
    log = read_log(shared_lidar / "intel.gfs.log")
    assert log.format == "carmen"
    assert log.scans.kind == "FLASER"
    assert len(log.scans) == 910  # grep -c '^FLASER'
    assert len(log.odometry) == 14541  # grep -c '^ODOM'
    assert log.reference is None
    assert log.skipped == 0
    assert log.ignored == {"NEFF": 910}
    assert log.scans.ranges.shape == (910, 180)
    # CARMEN readlog.c: 180 beams start at -90 deg and step 1 deg (the SICK's 181st beam dropped)
    np.testing.assert_allclose(np.degrees(log.scans.angles), np.arange(-90.0, 90.0), atol=1e-12)
    # no PARAM in the log: CARMEN's default maximum range, and the 81.83 m readings are no returns
    assert log.scans.max_range == DEFAULT_MAX_RANGE
    assert np.count_nonzero(np.isnan(log.scans.ranges)) == 4172
    assert np.nanmax(log.scans.ranges) < 80.0
    # first FLASER (line 171): time and the pose attached to it
    assert log.scans.times[0] == pytest.approx(32.9068)
    np.testing.assert_allclose(log.scans.poses[0], [0.600266, -0.0320327, -0.354665])
    np.testing.assert_allclose(log.scans.odom_poses[0], [0.600266, -0.0320327, -0.354665])
    assert log.scans.ranges[0, 0] == pytest.approx(1.09)
    # file order is kept: 4 scans carry a time earlier than the scan before them
    assert np.count_nonzero(np.diff(log.scans.times) <= 0) == 4
    assert log.scans.times[-1] < 2700.0


def test_intel_slice_gzip_equals_plain(shared_lidar, tmp_path):
    plain = read_log(log_head(shared_lidar / "intel.gfs.log", tmp_path / "intel_head.log", 400))
    packed = read_log(log_head(shared_lidar / "intel.gfs.log", tmp_path / "intel_head.log.gz", 400, compress=True))
    head = (tmp_path / "intel_head.log").read_text(encoding="utf-8").splitlines()
    assert len(plain.scans) == sum(line.startswith("FLASER ") for line in head) == 16
    assert len(plain.odometry) == sum(line.startswith("ODOM ") for line in head) == 369
    assert plain.ignored == {"NEFF": 15}
    np.testing.assert_array_equal(plain.scans.ranges, packed.scans.ranges)
    np.testing.assert_array_equal(plain.odometry.poses, packed.odometry.poses)
    # file order is kept: line 27 (4.8909 s) comes before line 28 (4.88503 s)
    assert plain.odometry.times[26] == pytest.approx(4.8909)
    assert plain.odometry.times[27] == pytest.approx(4.88503)


def test_csail_gfs_counts_layout_and_reference(shared_lidar):
    path = shared_lidar / "csail.corrected.gfs"
    log = read_log(path)
    assert log.format == "gfs"
    assert log.scans.kind == "LASER_READING"
    assert len(log.scans) == 406  # grep -c '^LASER_READING' csail.corrected.gfs
    assert len(log.odometry) == 1988  # grep -c '^ODOM'
    assert log.reference is not None and len(log.reference) == 406  # grep -c '^SM_UPDATE'
    assert log.ignored == {"ODO_UPDATE": 1988, "FRAME": 407, "NEFF": 406, "RESAMPLE": 47}
    assert log.scans.ranges.shape == (406, 361)
    np.testing.assert_allclose(np.degrees(log.scans.angles), np.arange(-90.0, 90.25, 0.5), atol=1e-12)
    assert log.scans.max_range == 80.0  # PARAM maxrange 80
    assert np.count_nonzero(np.isnan(log.scans.ranges)) == 3907  # readings >= 80 m (81.91)
    # the first scan (line 162) and the best particle of the SM_UPDATE after it (line 163)
    lines = path.read_text(encoding="utf-8").splitlines()
    scan = lines[161].split()
    assert log.scans.times[0] == pytest.approx(float(scan[-1]))
    np.testing.assert_allclose(log.scans.poses[0], [float(v) for v in scan[-4:-1]])
    particles = np.array(lines[162].split()[2:], dtype=float).reshape(30, 4)
    best = particles[np.argmax(particles[:, 3])]
    np.testing.assert_allclose(log.reference.poses[0], best[:3])
    assert log.reference.times[0] == log.scans.times[0]
    np.testing.assert_array_equal(log.reference.times, log.scans.times)


# ---------------------------------------------------------------- synthetic logs


def _synthetic(rng: np.random.Generator, scans: int = 6, beams: int = 181):
    times = np.arange(scans) * 0.5 + 100.0
    ranges = rng.uniform(0.3, 20.0, size=(scans, beams))
    ranges[rng.uniform(size=ranges.shape) < 0.1] = np.nan
    poses = np.column_stack([np.linspace(0, 2, scans), np.linspace(0, -1, scans), np.linspace(-3.0, 3.0, scans)])
    odom_t = np.arange(3 * scans) * (0.5 / 3) + 99.9
    odom_x = np.column_stack([np.linspace(0, 2, 3 * scans), np.zeros(3 * scans), np.linspace(0, 1, 3 * scans)])
    return times, ranges, poses, odom_t, odom_x


@pytest.mark.parametrize("name", ["synthetic.log", "synthetic.log.gz"])
def test_write_carmen_read_back(tmp_path, rng, name):
    times, ranges, poses, odom_t, odom_x = _synthetic(rng)
    path = write_carmen(tmp_path / name, times, ranges, poses, odom_t, odom_x, max_range=30.0)
    log = read_log(path)
    assert log.format == "carmen"
    assert len(log.scans) == 6 and len(log.odometry) == 18
    np.testing.assert_array_equal(np.isnan(log.scans.ranges), np.isnan(ranges))
    np.testing.assert_allclose(log.scans.ranges, ranges, atol=5e-5, equal_nan=True)
    np.testing.assert_allclose(log.scans.times, times, atol=1e-6)
    np.testing.assert_allclose(log.scans.poses, poses, atol=1e-6)
    np.testing.assert_allclose(log.odometry.times, odom_t, atol=1e-6)
    np.testing.assert_allclose(log.odometry.poses, odom_x, atol=1e-6)
    assert log.scans.max_range == 30.0
    assert log.params["robot_front_laser_max"] == "30"
    # 181 beams: CARMEN's 1-deg guess, -90 .. +90 deg
    np.testing.assert_allclose(np.degrees(log.scans.angles[[0, 90, 180]]), [-90.0, 0.0, 90.0], atol=1e-12)


def test_params_set_field_of_view_resolution_and_max_range(tmp_path, rng):
    times, ranges, poses, _, _ = _synthetic(rng, beams=401)
    params = {"laser_front_laser_fov": "100", "laser_front_laser_resolution": "0.25"}
    log = read_log(write_carmen(tmp_path / "p.log", times, ranges, poses, max_range=5.0, params=params))
    np.testing.assert_allclose(np.degrees(log.scans.angles[[0, 200, 400]]), [-50.0, 0.0, 50.0], atol=1e-12)
    assert np.nanmax(log.scans.ranges) < 5.0
    np.testing.assert_array_equal(np.isnan(log.scans.ranges), np.isnan(ranges) | (ranges >= 5.0))
    # an explicit max_range argument wins over the PARAM
    assert read_log(tmp_path / "p.log", max_range=2.0).scans.max_range == 2.0
    with pytest.raises(ConfigError, match="max_range"):
        read_log(tmp_path / "p.log", max_range=0.0)


def test_carmen_angle_increment_guesses():
    assert carmen_angle_increment(180) == pytest.approx(math.radians(1.0))
    assert carmen_angle_increment(361) == pytest.approx(math.radians(0.5))
    assert carmen_angle_increment(401) == pytest.approx(math.radians(0.25))
    assert carmen_angle_increment(91) == pytest.approx(math.pi / 90)


def test_robotlaser1_and_other_lasers_are_counted(tmp_path):
    ranges = " ".join(["1.5"] * 5)
    robot = f"ROBOTLASER1 0 -0.5 1.0 0.25 4.0 0.01 0 5 {ranges} 0 1.1 2.2 0.3 1.0 2.0 0.3 0 0 0.5 0.2 0 10.5 host 10.5"
    text = "\n".join(
        [
            "PARAM robot_front_laser_max 50",
            robot,
            "FLASER 3 1 2 3 0 0 0 0 0 0 11.0 host 11.0",
            robot.replace("10.5", "12.5").replace("1.5", "9.0", 1),
            "SOMETHING_ELSE 1 2 3",
            "NEFF 12",
        ]
    )
    path = tmp_path / "robot.log"
    path.write_text(text + "\n", encoding="utf-8")
    log = read_log(path)
    assert log.scans.kind == "ROBOTLASER1"
    assert len(log.scans) == 2
    np.testing.assert_allclose(log.scans.angles, [-0.5, -0.25, 0.0, 0.25, 0.5])
    assert log.scans.max_range == 4.0  # the record's own max range
    assert np.isnan(log.scans.ranges[1, 0]) and log.scans.ranges[1, 1] == 1.5
    np.testing.assert_allclose(log.scans.poses[0], [1.1, 2.2, 0.3])
    np.testing.assert_allclose(log.scans.odom_poses[0], [1.0, 2.0, 0.3])
    np.testing.assert_allclose(log.scans.times, [10.5, 12.5])
    assert log.ignored == {"FLASER": 1, "SOMETHING_ELSE": 1, "NEFF": 1}
    # a ROBOTLASER1 with the same beam count but another start angle breaks the layout
    path.write_text(text + "\n" + robot.replace(" -0.5 ", " -0.4 ") + "\n", encoding="utf-8")
    with pytest.raises(DataFormatError, match=r"robot\.log:7: ROBOTLASER1 scan has the angle layout"):
        read_log(path)
    assert len(read_log(path, lenient=True).scans) == 2


# ---------------------------------------------------------------- bad input


def _log_lines(rng: np.random.Generator, tmp_path: Path) -> list[str]:
    times, ranges, poses, odom_t, odom_x = _synthetic(rng, beams=10)
    path = write_carmen(tmp_path / "good.log", times, ranges, poses, odom_t, odom_x)
    return path.read_text(encoding="utf-8").splitlines()


@pytest.mark.parametrize(
    ("kind", "mangle"),
    [
        ("FLASER", lambda t: t[:-2] + t[-1:]),  # a field missing
        ("FLASER", lambda t: [*t[:3], "1.2x", *t[4:]]),  # a range that is not a number
        ("FLASER", lambda t: [t[0], "ten", *t[2:]]),  # a beam count that is not an integer
        ("FLASER", lambda t: [t[0], "9", *t[2:11], *t[12:]]),  # consistent, but another beam count
        ("ODOM", lambda t: t[:5]),  # a CARMEN ODOM with 5 fields
        ("ODOM", lambda t: [*t[:1], "nan", *t[2:]]),  # a pose that is not finite
    ],
)
def test_malformed_line_raises_with_line_number_or_is_counted(tmp_path, rng, kind, mangle):
    lines = _log_lines(rng, tmp_path)
    hits = [i for i, line in enumerate(lines) if line.startswith(kind + " ")]
    k = hits[2]  # not the first scan: the beam-count check compares with the first one
    lines[k] = " ".join(mangle(lines[k].split()))
    bad = tmp_path / "bad.log"
    bad.write_text("\n".join(lines) + "\n", encoding="utf-8")
    with pytest.raises(DataFormatError, match=rf"bad\.log:{k + 1}: {kind}"):
        read_log(bad)
    log = read_log(bad, lenient=True)
    assert log.skipped == 1
    good = read_log(tmp_path / "good.log")
    assert len(log.scans) + len(log.odometry) == len(good.scans) + len(good.odometry) - 1


def test_empty_and_scanless_logs_raise(tmp_path):
    empty = tmp_path / "empty.log"
    empty.write_text("", encoding="utf-8")
    with pytest.raises(DataFormatError, match=r"empty\.log: the log is empty"):
        read_log(empty)
    odom_only = tmp_path / "odom.log"
    odom_only.write_text("PARAM a 1\nODOM 0 0 0 0 0 0 1.0 host 1.0\n", encoding="utf-8")
    with pytest.raises(DataFormatError, match=r"odom\.log: the log holds no scan"):
        read_log(odom_only, lenient=True)
    with pytest.raises(DataFormatError, match="no such log file"):
        read_log(tmp_path / "missing.log")
    truncated = tmp_path / "cut.log.gz"
    truncated.write_bytes(gzip.compress(b"FLASER 1 1.0 0 0 0 0 0 0 1 h 1\n" * 50)[:40])
    with pytest.raises(DataFormatError, match=r"cut\.log\.gz: cannot read the log"):
        read_log(truncated)


# ---------------------------------------------------------------- relations files


def test_read_intel_relations(shared_lidar):
    rel = read_relations(shared_lidar / "intel.relations")
    assert len(rel) == 2984
    assert rel.t1[0] == pytest.approx(976052905.167303)
    assert rel.t2[0] == pytest.approx(976052911.885496)
    np.testing.assert_allclose(rel.delta[0], [-0.056990, -0.128430, -1.682210])


def test_read_relations_rejects_bad_lines(tmp_path):
    path = tmp_path / "r.relations"
    path.write_text("# header\n1 2 0.1 0 0 0 0 0.2\n1 2 0.1 0 0 0 0\n", encoding="utf-8")
    with pytest.raises(DataFormatError, match=r"r\.relations:3: a relation has 7 fields"):
        read_relations(path)
    path.write_text("1 2 0.1 0 0 0 0 yaw\n", encoding="utf-8")
    with pytest.raises(DataFormatError, match=r"r\.relations:1: a relation field is not a number"):
        read_relations(path)
    path.write_text("# nothing\n", encoding="utf-8")
    with pytest.raises(DataFormatError, match="holds no relation"):
        read_relations(path)
