"""Whole simulated runs: contents, determinism, stage independence, the .npz format, errors, the CLI."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from floorplans.loader import load_floorplan
from mapping.cli import main
from mapping.core.errors import ConfigError, DataFormatError
from mapping.core.se2 import true_increments
from sim_lidar.lidar import LidarConfig
from sim_lidar.movers import MoverConfig
from sim_lidar.odometry import OdometryConfig
from sim_lidar.raycast import NO_RETURN, STATIC
from sim_lidar.run import FORMAT_VERSION, SimulatedRun, SimulationConfig, simulate
from sim_lidar.trajectory import TrajectoryConfig

ARRAYS = ("times", "poses", "controls", "odometry", "compass", "angles", "ranges", "labels", "mover_positions")


def _config(seed: int = 0, movers: int = 2, steps: int = 120, beams: int = 90) -> SimulationConfig:
    return SimulationConfig(
        trajectory=TrajectoryConfig(waypoints=6, steps=steps),
        lidar=LidarConfig(beams=beams),
        movers=MoverConfig(count=movers),
        seed=seed,
    )


@pytest.fixture(scope="module")
def lab():
    return load_floorplan("lab.png")


@pytest.fixture(scope="module")
def run(lab) -> SimulatedRun:
    return simulate(lab, _config())


def test_run_contents(run: SimulatedRun, lab) -> None:
    T, B = 120, 90
    assert run.poses.shape == (T, 3) and run.ranges.shape == (T, B) and run.labels.shape == (T, B)
    assert run.ranges.dtype == np.float64 and run.labels.dtype == np.int16
    assert run.mover_positions.shape == (T, 2, 2) and run.angles.shape == (B,)
    assert run.plan_name == "lab" and run.plan_source.endswith(("lab.png", "lab.yaml"))
    # labels and no-returns agree; ranges lie within the sensor's limits
    assert np.array_equal(np.isnan(run.ranges), run.labels == NO_RETURN)
    r = run.ranges[np.isfinite(run.ranges)]
    assert r.min() >= 0.1 and r.max() <= 12.0
    assert (run.labels == STATIC).mean() > 0.5
    assert set(np.unique(run.labels)) <= {NO_RETURN, STATIC, 1, 2}
    # odometry is the true increments plus small noise; row 0 zero; compass near the true heading
    assert np.all(run.odometry[0] == 0.0)
    err = run.odometry[1:] - true_increments(run.poses)[1:]
    assert 0.0 < np.abs(err[:, :2]).max() < 0.02
    c_err = np.angle(np.exp(1j * (run.compass - run.poses[:, 2])))
    assert np.abs(c_err).max() < np.radians(5.0)
    assert run.config["seed"] == 0 and run.config["lidar"]["beams"] == B


def test_mover_beams_hit_the_movers(run: SimulatedRun) -> None:
    # a beam labelled mover k ends on mover k's disc (range noise 1 cm)
    hits = np.argwhere(run.labels > 0)
    assert hits.shape[0] > 0
    k, b = hits[:, 0], hits[:, 1]
    theta = run.poses[k, 2] + run.angles[b]
    end = run.poses[k, :2] + run.ranges[k, b][:, None] * np.column_stack([np.cos(theta), np.sin(theta)])
    centre = run.mover_positions[k, run.labels[k, b] - 1]
    d = np.linalg.norm(end - centre, axis=1)
    assert np.all(np.abs(d - run.mover_radius) < 0.06)


def test_same_seed_same_run(lab, run: SimulatedRun) -> None:
    again = simulate(lab, _config())
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(run, name), getattr(again, name), err_msg=name)
    other = simulate(lab, _config(seed=1))
    assert not np.array_equal(other.poses, run.poses)


def test_stages_are_independent(lab, run: SimulatedRun) -> None:
    # changing the movers or the lidar leaves the robot's path, odometry and compass alone
    changed = SimulationConfig(
        trajectory=TrajectoryConfig(waypoints=6, steps=120),
        lidar=LidarConfig(beams=45, range_noise=0.03),
        movers=MoverConfig(count=1, mode="crossing"),
        seed=0,
    )
    other = simulate(lab, changed)
    for name in ("poses", "odometry", "compass"):
        np.testing.assert_array_equal(getattr(run, name), getattr(other, name), err_msg=name)
    no_compass = SimulationConfig(
        trajectory=TrajectoryConfig(waypoints=6, steps=120),
        odometry=OdometryConfig(compass=False),
        lidar=LidarConfig(beams=90),
        movers=MoverConfig(count=2),
        seed=0,
    )
    other = simulate(lab, no_compass)
    assert np.isnan(other.compass).all()
    np.testing.assert_array_equal(run.ranges, other.ranges)


def test_save_load_round_trip(run: SimulatedRun, tmp_path) -> None:
    path = run.save(tmp_path / "run.npz")
    assert path.is_file() and not list(tmp_path.glob(".*tmp*"))
    back = SimulatedRun.load(path)
    for name in (*ARRAYS, "mover_headings", "waypoints"):
        a, b = getattr(run, name), getattr(back, name)
        assert a.dtype == b.dtype, name
        np.testing.assert_array_equal(a, b, err_msg=name)
    assert back.config == run.config
    assert (back.plan_name, back.plan_source, back.mover_shape) == (run.plan_name, run.plan_source, run.mover_shape)
    assert back.mover_radius == run.mover_radius and back.mover_box_size == run.mover_box_size
    # the stored config rebuilds the same configuration
    assert SimulationConfig.from_dict(back.config) == _config()
    s = back.movers.shapes_at(5)
    np.testing.assert_allclose(s.discs[:, :2], run.mover_positions[5])


def test_damaged_files_raise(run: SimulatedRun, tmp_path) -> None:
    good = run.save(tmp_path / "good.npz")
    data = good.read_bytes()
    cases = {
        "garbage.npz": b"this is not a zip file at all",
        "truncated.npz": data[: len(data) // 2],
        "empty.npz": b"",
    }
    for name, payload in cases.items():
        (tmp_path / name).write_bytes(payload)
        with pytest.raises(DataFormatError) as exc:
            SimulatedRun.load(tmp_path / name)
        assert "\n" not in str(exc.value) and name in str(exc.value)
    # a corrupted member inside an intact zip directory
    bad = bytearray(data)
    mid = len(bad) // 2
    bad[mid : mid + 64] = bytes(64)
    (tmp_path / "flipped.npz").write_bytes(bytes(bad))
    with pytest.raises(DataFormatError):
        SimulatedRun.load(tmp_path / "flipped.npz")
    with pytest.raises(DataFormatError, match="no such"):
        SimulatedRun.load(tmp_path / "missing.npz")


def _rewrite_meta(src, dst, **changes) -> None:
    with np.load(src) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(str(arrays["meta"][()]))
    meta.update(changes)
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez_compressed(dst, **arrays)


def test_wrong_version_and_format_raise(run: SimulatedRun, tmp_path) -> None:
    good = run.save(tmp_path / "good.npz")
    _rewrite_meta(good, tmp_path / "v99.npz", version=FORMAT_VERSION + 98)
    with pytest.raises(DataFormatError, match="version") as exc:
        SimulatedRun.load(tmp_path / "v99.npz")
    assert "\n" not in str(exc.value)
    _rewrite_meta(good, tmp_path / "other.npz", format="something else")
    with pytest.raises(DataFormatError, match="not a simulated run"):
        SimulatedRun.load(tmp_path / "other.npz")
    np.savez(tmp_path / "plain.npz", x=np.zeros(3))
    with pytest.raises(DataFormatError, match="not a simulated run"):
        SimulatedRun.load(tmp_path / "plain.npz")
    # a member missing
    with zipfile.ZipFile(good) as zin, zipfile.ZipFile(tmp_path / "partial.npz", "w") as zout:
        for item in zin.infolist():
            if item.filename != "ranges.npy":
                zout.writestr(item, zin.read(item.filename))
    with pytest.raises(DataFormatError, match="ranges"):
        SimulatedRun.load(tmp_path / "partial.npz")


@pytest.mark.parametrize(
    "make",
    [
        lambda: LidarConfig(range_noise=-0.01),
        lambda: LidarConfig(beams=0),
        lambda: LidarConfig(min_range=5.0, max_range=5.0),
        lambda: OdometryConfig(alpha2=-1.0),
        lambda: MoverConfig(speed=0.0),
        lambda: TrajectoryConfig(v_max=0.0),
        lambda: SimulationConfig(seed=-1),
        lambda: SimulationConfig(lidar="fast"),
    ],
)
def test_invalid_parameters_raise_one_line(make) -> None:
    with pytest.raises(ConfigError) as exc:
        make()
    assert "\n" not in str(exc.value)


def test_impossible_runs_raise_one_line(lab) -> None:
    for cfg in (
        SimulationConfig(trajectory=TrajectoryConfig(waypoints=2000)),
        SimulationConfig(trajectory=TrajectoryConfig(waypoints=4, steps=20), movers=MoverConfig(radius=4.0)),
        SimulationConfig(trajectory=TrajectoryConfig(waypoints=4, steps=20), movers=MoverConfig(count=5000)),
    ):
        with pytest.raises(ConfigError) as exc:
            simulate(lab, cfg)
        assert "\n" not in str(exc.value)


def test_cli_writes_a_loadable_run(tmp_path, capsys) -> None:
    out = tmp_path / "cli.npz"
    rc = main(
        ["simulate", "office.png", "--out", str(out), "--steps", "40", "--beams", "60", "--movers", "2", "--seed", "3"]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    assert f"wrote {out}" in printed and "steps" in printed
    back = SimulatedRun.load(out)
    assert back.ranges.shape == (40, 60) and back.mover_positions.shape[1] == 2
    assert back.config["seed"] == 3 and back.plan_name == "office"
    assert main(["simulate", "office.png", "--out", str(tmp_path / "x.npz"), "--beams", "0"]) == 2
    assert main(["simulate", "office.png", "--out", str(tmp_path / "x.npz"), "--max-range", "0.05"]) == 2
    assert not (tmp_path / "x.npz").exists()


def _box_png(path) -> str:
    """The 4 m x 3 m conftest box room as an image file (0.05 m per pixel): 20 waypoints do not fit."""
    from PIL import Image

    from floorplans.floorplan import FREE
    from tests.conftest import box_world

    occ = box_world().occupancy
    Image.fromarray(np.where(occ == FREE, 254, 0).astype(np.uint8)).save(path)
    return str(path)


def test_auto_waypoints_round_trip_through_the_config(tmp_path) -> None:
    import yaml

    from mapping.outputs.configio import from_dict, to_dict

    for waypoints in ("auto", 7):
        cfg = SimulationConfig(trajectory=TrajectoryConfig(waypoints=waypoints))
        assert SimulationConfig.from_dict(cfg.to_dict()).trajectory.waypoints == waypoints
        text = yaml.safe_dump(to_dict(cfg))
        back = from_dict(SimulationConfig, yaml.safe_load(text))
        assert back.trajectory.waypoints == waypoints and type(back.trajectory.waypoints) is type(waypoints)
    with pytest.raises(ConfigError, match="waypoints") as exc:
        from_dict(SimulationConfig, {"trajectory": {"waypoints": "many"}})
    assert "\n" not in str(exc.value)


def test_cli_auto_waypoints_fit_a_small_plan(tmp_path, capsys) -> None:
    plan = _box_png(tmp_path / "box.png")
    out = tmp_path / "auto.npz"
    assert main(["simulate", plan, "--out", str(out), "--steps", "20", "--beams", "30", "--movers", "0"]) == 0
    back = SimulatedRun.load(out)
    assert back.config["trajectory"]["waypoints"] == "auto"
    m = back.waypoints.shape[0]
    assert 3 <= m < 20
    explicit = tmp_path / "explicit.npz"
    args = ["--steps", "20", "--beams", "30", "--movers", "0", "--waypoints", str(m)]
    assert main(["simulate", plan, "--out", str(explicit), *args]) == 0
    np.testing.assert_array_equal(SimulatedRun.load(explicit).poses, back.poses)
    capsys.readouterr()
    assert main(["simulate", plan, "--out", str(tmp_path / "x.npz"), "--waypoints", "20"]) == 2
    err = capsys.readouterr().err.strip()
    assert "TrajectoryConfig.waypoints=20" in err and "\n" not in err
    assert not (tmp_path / "x.npz").exists()


def test_ate_scores_an_estimate_against_a_simulated_runs_true_poses(run: SimulatedRun, tmp_path, capsys) -> None:
    from mapping.outputs.export import write_tum

    path = tmp_path / "run.npz"
    run.save(path)
    est = run.poses.copy()
    est[:, 1] += 0.3  # a shift that the alignment removes, and a bump that it cannot
    est[60, 0] += 0.5
    write_tum(tmp_path / "est.tum", run.times, est)
    assert main(["ate", str(tmp_path / "est.tum"), str(path), "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["count"] == len(run.poses)
    assert 0.5 * 0.5 / np.sqrt(len(run.poses)) < got["rmse_m"] < 0.5 / np.sqrt(len(run.poses)) + 1e-6
    assert got["max_m"] == pytest.approx(0.5, abs=0.02)
