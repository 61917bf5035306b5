"""The main job end to end: every output exists and parses, metrics are in bounds, bad input is one line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from floorplans import load_floorplan
from mapping.cli import main

pytestmark = pytest.mark.simd  # re-run with numpy's AVX-512 paths off (scripts/run_tests.sh)

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "scripts" / "map_floorplan.py"


@pytest.fixture(scope="module")
def office_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("office")
    cfg = out / "cfg.yaml"
    cfg.write_text("simulation:\n  trajectory:\n    waypoints: 6\n")
    code = main(["map", "office.png", "--out", str(out), "--steps", "300", "--seed", "3", "--config", str(cfg)])
    assert code == 0
    return out


def test_every_output_exists_and_parses(office_run):
    out = office_run
    for name in (
        "recording.rrd",
        "map.pgm",
        "map.yaml",
        "map.png",
        "points.ply",
        "estimate.tum",
        "groundtruth.tum",
        "metrics.json",
        "comparison.png",
        "observed.png",
        "config.yaml",
    ):
        assert (out / name).is_file(), name
        assert (out / name).stat().st_size > 0, name
    plan = load_floorplan(out / "map.yaml")
    truth = load_floorplan("office.png")
    assert plan.occupancy.shape == truth.occupancy.shape
    assert plan.origin == truth.origin
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(out / "points.ply"))
    assert len(cloud.points) > 100
    est = np.loadtxt(out / "estimate.tum")
    gt = np.loadtxt(out / "groundtruth.tum")
    assert est.shape == gt.shape == (300, 8)
    assert np.array_equal(est[:, 0], gt[:, 0])
    config = yaml.safe_load((out / "config.yaml").read_text())
    assert config["simulation"]["trajectory"]["waypoints"] == 6
    assert config["simulation"]["seed"] == 3
    assert not list(out.glob(".*tmp*")), "temporary files were left behind"


def test_metrics_within_bounds(office_run):
    m = json.loads((office_run / "metrics.json").read_text())
    for key in ("ate_rmse_m", "iae_m_s", "final_error_m", "gate", "map", "ms_per_scan", "scans", "distance_m", "seed"):
        assert key in m
    for key in ("precision", "recall", "f1", "coverage", "iou", "chamfer_mean_m", "ghost_cells"):
        assert key in m["map"]
    for key in ("name", "precision", "recall", "false_positive_rate"):
        assert key in m["gate"]
    assert m["scans"] == 300 and m["seed"] == 3
    est = np.loadtxt(office_run / "estimate.tum")
    gt = np.loadtxt(office_run / "groundtruth.tum")
    ate = float(np.sqrt(np.mean(np.sum((est[:, 1:3] - gt[:, 1:3]) ** 2, axis=1))))
    assert m["ate_rmse_m"] == pytest.approx(ate, rel=1e-6, abs=1e-9)
    assert m["ate_rmse_m"] < 0.15
    assert m["map"]["f1"] > 0.7
    assert 0.0 <= m["map"]["coverage"] <= m["map"]["recall"] + 1e-12
    assert m["distance_m"] > 5.0


def test_recording_reads_back_with_one_scan_step_per_scan(office_run):
    rrd = office_run / "recording.rrd"
    verify = subprocess.run(
        [sys.executable, "-m", "rerun", "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120
    )
    assert verify.returncode == 0, verify.stderr[-500:]
    from rerun.chunk import RrdReader

    from mapping.outputs import recorder

    steps: set[int] = set()
    paths: set[str] = set()
    for chunk in RrdReader(rrd).stream().to_chunks():
        path = chunk.entity_path.lstrip("/")
        paths.add(path)
        table = chunk.to_record_batch()
        if path == recorder.ENTITY_SCAN and recorder.TIMELINE_SCAN in table.schema.names:
            steps.update(v for v in table.column(recorder.TIMELINE_SCAN).to_pylist() if v is not None)
    assert steps == set(range(300))
    for entity in (
        recorder.ENTITY_PLAN,
        recorder.ENTITY_SCAN,
        recorder.ENTITY_POSE_EST,
        recorder.ENTITY_MAP,
        recorder.ENTITY_CLOUD,
        recorder.ENTITY_COMPARISON,
        recorder.ENTITY_TRAJ_EST,
    ):
        assert entity in paths, entity


def test_bad_plan_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.png"
    bad.write_text("not an image")
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), str(bad), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1
    assert "bad.png" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    ("option", "value"),
    [("--beams", "0"), ("--max-range", "-1"), ("--range-noise", "-0.1"), ("--gate", "magic"), ("--fov", "400")],
)
def test_invalid_option_gives_its_range(capsys, option, value):
    with pytest.raises(SystemExit) as exc:
        main(["map", "lab.png", option, value])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and option in err


def test_unwritable_output_folder(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code = main(["map", "lab.png", "--out", str(blocker / "sub"), "--steps", "5"])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "output folder" in err


def test_bad_config_key_is_one_line(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("simulation:\n  lidar:\n    beamz: 10\n")
    code = main(["map", "lab.png", "--config", str(cfg), "--out", str(tmp_path / "o")])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "beamz" in err


def test_config_file_options_reach_the_run_and_the_command_line_wins(tmp_path):
    import argparse

    from mapping.commands.map_floorplan import add_arguments, build_config

    cfg = tmp_path / "c.yaml"
    cfg.write_text(
        "simulation:\n  movers: {count: 3, mode: crossing}\n  lidar: {beams: 90}\nmapper:\n  gate: {name: euclidean}\n"
    )
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    config = build_config(parser.parse_args(["lab.png", "--config", str(cfg)]))
    assert config.mapper.gate.name == "euclidean"
    assert config.simulation.movers.count == 3 and config.simulation.movers.mode == "crossing"
    assert config.simulation.lidar.beams == 90
    config = build_config(parser.parse_args(["lab.png", "--config", str(cfg), "--gate", "none", "--beams", "45"]))
    assert config.mapper.gate.name == "none" and config.simulation.lidar.beams == 45
    assert build_config(parser.parse_args(["lab.png"])).mapper.gate.name == "adaptive"


def test_ctrl_c_leaves_no_partial_file_under_a_final_name(tmp_path):
    import signal
    import time

    out = tmp_path / "run"
    code = (
        "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler)\n"
        "from mapping.cli import script_main\n"
        f"sys.exit(script_main('mapping.commands.map_floorplan', ['lab.png', '--out', {str(out)!r}]))\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # wait until the mapper is running (the output folder exists), then interrupt
    deadline = time.monotonic() + 120
    while not out.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    names = {p.name for p in out.iterdir()} if out.exists() else set()
    assert not any(".tmp" in n for n in names), names
    if proc.returncode == 130:
        assert "interrupted" in err and len(err.strip().splitlines()) == 1
        assert "recording.rrd" not in names and "metrics.json" not in names
    else:  # the run finished before the signal arrived: then every output is complete
        assert proc.returncode == 0
        assert json.loads((out / "metrics.json").read_text())["scans"] > 0


def test_auto_waypoints_in_a_small_plan_say_how_many_and_replay_from_config_yaml(tmp_path, capsys):
    from PIL import Image

    from floorplans.floorplan import FREE
    from tests.conftest import box_world

    plan = tmp_path / "box.png"  # the 4 m x 3 m conftest room: 20 waypoints do not fit
    Image.fromarray(np.where(box_world().occupancy == FREE, 254, 0).astype(np.uint8)).save(plan)
    common = ["--steps", "30", "--beams", "60", "--no-record"]
    assert main(["map", str(plan), "--out", str(tmp_path / "a"), *common]) == 0
    notes = [line for line in capsys.readouterr().out.splitlines() if line.startswith("note:")]
    assert len(notes) == 1 and notes[0].startswith("note: 20 waypoints do not fit in plan 'box'; using ")
    used = int(notes[0].rsplit(" ", 1)[1])
    assert 3 <= used < 20
    written = tmp_path / "a" / "config.yaml"
    assert yaml.safe_load(written.read_text())["simulation"]["trajectory"]["waypoints"] == "auto"
    # the written config.yaml replays the run bit for bit, and so does the count "auto" chose
    assert main(["map", str(plan), "--out", str(tmp_path / "b"), "--config", str(written), *common]) == 0
    assert f"using {used}" in capsys.readouterr().out
    explicit = tmp_path / "explicit.yaml"
    explicit.write_text(f"simulation:\n  trajectory:\n    waypoints: {used}\n")
    assert main(["map", str(plan), "--out", str(tmp_path / "c"), "--config", str(explicit), *common]) == 0
    assert "note:" not in capsys.readouterr().out
    first = (tmp_path / "a" / "estimate.tum").read_bytes()
    assert (tmp_path / "b" / "estimate.tum").read_bytes() == first
    assert (tmp_path / "c" / "estimate.tum").read_bytes() == first
    # an explicit count that does not fit is a one-line error, not a retry
    explicit.write_text("simulation:\n  trajectory:\n    waypoints: 20\n")
    assert main(["map", str(plan), "--out", str(tmp_path / "d"), "--config", str(explicit), *common]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert "TrajectoryConfig.waypoints=20" in err and len(err.splitlines()) == 1
    assert "note:" not in captured.out


def test_compare_with_the_runs_observed_mask_reproduces_its_f1(office_run, capsys):
    """`compare OUT/map.yaml PLAN --observed OUT/observed.png` gives metrics.json's F1 (the same walls scored)."""
    metrics = json.loads((office_run / "metrics.json").read_text())
    capsys.readouterr()
    json_out = office_run / "compare.json"
    observed = str(office_run / "observed.png")
    code = main(
        ["compare", str(office_run / "map.yaml"), "office.png", "--observed", observed, "--json", str(json_out)]
    )
    assert code == 0
    assert "scored against the true walls in" in capsys.readouterr().out
    assert abs(json.loads(json_out.read_text())["f1"] - metrics["map"]["f1"]) <= 0.005
    assert main(["compare", str(office_run / "map.yaml"), "office.png"]) == 0
    assert "bordering free space" in capsys.readouterr().out


def test_metrics_say_the_ate_is_unaligned_and_give_the_aligned_one(office_run):
    from mapping.evaluation.trajectory_metrics import aligned_ate

    metrics = json.loads((office_run / "metrics.json").read_text())
    assert metrics["ate_aligned"] is False
    est = np.loadtxt(office_run / "estimate.tum")
    gt = np.loadtxt(office_run / "groundtruth.tum")
    # the aligned figure from the written files (translation columns) equals the run's
    again = aligned_ate(
        np.column_stack([est[:, 1:3], np.zeros(len(est))]), np.column_stack([gt[:, 1:3], np.zeros(len(gt))])
    )
    assert abs(again["rmse_m"] - metrics["ate_rmse_aligned_m"]) < 1e-6
    assert metrics["ate_rmse_aligned_m"] <= metrics["ate_rmse_m"] + 1e-12


def test_help_names_each_default_once(capsys):
    """No option's help says its default twice (the formatter adds one only where the text has none)."""
    for command in ("map", "map-log", "experiments", "simulate", "compare", "evaluate-gates"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        for chunk in text.split(" -"):
            assert chunk.count("default") <= 1, f"{command}: {chunk}"


WORKER_PROBE = """
import numpy as np
import mapping.commands.map_floorplan as command
from floorplans import load_floorplan
from mapping.config import RunConfig

plan = load_floorplan("lab.png")
config = RunConfig()
config.simulation.trajectory.steps = 80
config.simulation.movers.count = 3
assert command._fork_is_safe()  # a fresh process: the first run forks its worker
forked = command._simulate(plan, config, None)
here = command._simulate(plan, config, None, worker=False)
names = ("poses", "odometry", "compass", "ranges", "labels", "classes", "mover_positions", "waypoints")
print(all(np.array_equal(getattr(forked, n), getattr(here, n), equal_nan=n == "ranges") for n in names))
"""


def test_the_simulation_worker_returns_the_in_process_run_bit_for_bit():
    out = subprocess.run([sys.executable, "-c", WORKER_PROBE], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["True"], out
