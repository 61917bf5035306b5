"""The rerun recording: written with RerunRecorder, read back with rerun's own RrdReader."""

from __future__ import annotations

import inspect
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from mapping.core.errors import ConfigError, OutputError
from mapping.estimation.gate import MOVING, NO_RETURN, STATIC, UNCONFIRMED
from mapping.evaluation.map_compare import LEGEND
from mapping.outputs.map_images import (
    covariance_ellipse,
    crop_to_walls,
    grid_image,
    plan_outline,
    probability_image,
    timing_range,
)
from mapping.outputs.recorder import (
    ENTITY_CLOUD,
    ENTITY_COMPARISON,
    ENTITY_COMPARISON_LEGEND,
    ENTITY_COUNTS,
    ENTITY_COVARIANCE,
    ENTITY_GRAPH_AFTER,
    ENTITY_GRAPH_BEFORE,
    ENTITY_GRAPH_LOOPS,
    ENTITY_GRAPH_SUBMAPS,
    ENTITY_LEGEND,
    ENTITY_MAP,
    ENTITY_MOVERS,
    ENTITY_MOVING,
    ENTITY_OCCUPANCY,
    ENTITY_OTHER,
    ENTITY_PLAN,
    ENTITY_PLAN_OUTLINE,
    ENTITY_POSE_EST,
    ENTITY_POSE_TRUE,
    ENTITY_SCAN,
    ENTITY_TRAJ_EST,
    ENTITY_TRAJ_ODOM,
    ENTITY_TRAJ_TRUE,
    ENTITY_WORLD,
    SCALAR_HEADING_ERROR,
    SCALAR_MS_PER_SCAN,
    SCALAR_POSITION_ERROR,
    TIMELINE_SCAN,
    TIMELINE_TIME,
    NullRecorder,
)
from mapping.outputs.recording import RerunRecorder
from tests.conftest import box_world

N_SCANS = 20
N_BEAMS = 36
OCC_EVERY = 5


def _scan(k: int, rng: np.random.Generator) -> dict:
    """Made-up inputs of one scan: a robot on a circle in the box world, random beams."""
    th = 0.2 * k
    pose = np.array([2.0 + 0.8 * np.cos(th), 1.5 + 0.8 * np.sin(th), th + np.pi / 2])
    angles = np.linspace(-np.pi, np.pi, N_BEAMS, endpoint=False)
    ranges = rng.uniform(0.3, 1.5, N_BEAMS)
    labels = rng.integers(STATIC, UNCONFIRMED + 1, N_BEAMS)
    no_return = rng.random(N_BEAMS) < 0.2
    ranges[no_return] = np.nan
    labels[no_return] = NO_RETURN
    points = pose[:2] + ranges[:, None] * np.stack([np.cos(angles + pose[2]), np.sin(angles + pose[2])], axis=1)
    return {
        "step": k,
        "time": 0.1 * k,
        "points_world": points,
        "gate_labels": labels,
        "pose_est": pose + 0.01,
        "cov_est": np.diag([0.01, 0.02, 0.001]),
        "pose_true": pose,
        "pose_odom": pose - 0.02,
        "mover_positions": rng.uniform(0.5, 3.5, (k % 3, 2)),
        "scalars": {SCALAR_POSITION_ERROR: 0.01 * k, SCALAR_HEADING_ERROR: 0.001, SCALAR_MS_PER_SCAN: 2.0, "misc": 1.0},
    }


def _write(path: Path, batch_scans: int = 7) -> tuple[list[dict], list[int]]:
    """A synthetic recording; returns the scans logged and the steps whose occupancy was computed."""
    rng = np.random.default_rng(7)
    plan = box_world()
    scans = [_scan(k, rng) for k in range(N_SCANS)]
    computed: list[int] = []
    with RerunRecorder(path, recording_name="test", occupancy_every=OCC_EVERY, batch_scans=batch_scans) as rec:
        rec.log_plan(plan)
        prob = np.full(plan.occupancy.shape, np.nan)
        for s in scans:
            rec.log_scan(**s)
            prob[: s["step"] + 1, :] = 0.2

            def grid(k: int = s["step"]) -> np.ndarray:
                computed.append(k)
                return prob

            rec.log_occupancy(s["step"], s["time"], grid, plan.resolution, plan.origin)
        static = rng.uniform(0.0, 4.0, (50, 2))
        comparison = rng.integers(0, 256, (plan.height, plan.width, 3), dtype=np.uint8)
        rec.log_final(plan.to_image(), plan.resolution, plan.origin, static, comparison)
    return scans, computed


def _read(path: Path) -> dict[str, pa.Table]:
    """Every entity's rows, as one arrow table per entity path (without the leading slash)."""
    tables: dict[str, list[pa.Table]] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        tables.setdefault(chunk.entity_path.lstrip("/"), []).append(pa.Table.from_batches([chunk.to_record_batch()]))
    return {p: pa.concat_tables(t, promote_options="permissive") for p, t in tables.items()}


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict], list[int], dict[str, pa.Table]]:
    path = tmp_path_factory.mktemp("rec") / "recording.rrd"
    scans, computed = _write(path)
    return path, scans, computed, _read(path)


def _steps(table: pa.Table) -> list[int]:
    """The sorted ``scan`` values of an entity's temporal rows (static rows have none)."""
    return sorted(s for s in table.column(TIMELINE_SCAN).to_pylist() if s is not None)


def test_entities_exist_and_scan_timeline_has_one_step_per_scan(recording) -> None:
    path, _, _, tables = recording
    expected = {
        ENTITY_PLAN,
        ENTITY_SCAN,
        ENTITY_MOVERS,
        ENTITY_POSE_EST,
        ENTITY_POSE_TRUE,
        ENTITY_COVARIANCE,
        ENTITY_TRAJ_TRUE,
        ENTITY_TRAJ_ODOM,
        ENTITY_TRAJ_EST,
        ENTITY_OCCUPANCY,
        ENTITY_MAP,
        ENTITY_CLOUD,
        ENTITY_COMPARISON,
        "plots/errors/position_m",
        "plots/errors/heading_rad",
        "plots/timing/ms_per_scan",
        f"{ENTITY_OTHER}/misc",
        f"{ENTITY_COUNTS}/static",
        f"{ENTITY_COUNTS}/no_return",
    }
    assert expected <= set(tables)
    for entity in (ENTITY_SCAN, ENTITY_POSE_EST, ENTITY_COVARIANCE, "plots/errors/position_m"):
        steps = _steps(tables[entity])
        assert steps == list(range(N_SCANS)), entity
    # Trajectories are appended one segment per scan after the first.
    for entity in (ENTITY_TRAJ_TRUE, ENTITY_TRAJ_ODOM, ENTITY_TRAJ_EST):
        assert _steps(tables[entity]) == list(range(1, N_SCANS))
    # The time timeline is in seconds (stored as nanoseconds).
    t = tables[ENTITY_SCAN].column(TIMELINE_TIME).cast(pa.int64()).to_pylist()
    assert sorted(x for x in t if x is not None) == [round(0.1 * k * 1e9) for k in range(N_SCANS)]
    reader = RrdReader(path)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1


def test_scan_points_and_counts_match_the_inputs(recording) -> None:
    _, scans, _, tables = recording
    table = tables[ENTITY_SCAN]
    rows = {s: i for i, s in enumerate(table.column(TIMELINE_SCAN).to_pylist()) if s is not None}
    for s in scans:
        i = rows[s["step"]]
        positions = np.asarray(table.column("Points2D:positions")[i].as_py(), dtype=np.float64)
        class_ids = np.asarray(table.column("Points2D:class_ids")[i].as_py())
        keep = s["gate_labels"] != NO_RETURN
        np.testing.assert_allclose(positions, s["points_world"][keep], atol=1e-5)
        np.testing.assert_array_equal(class_ids, s["gate_labels"][keep])
    # the moving-labelled points again, as halos
    halos = tables[ENTITY_MOVING]
    rows = {s: i for i, s in enumerate(halos.column(TIMELINE_SCAN).to_pylist()) if s is not None}
    for s in scans:
        moving = np.asarray(halos.column("Points2D:positions")[rows[s["step"]]].as_py(), dtype=np.float64)
        np.testing.assert_allclose(moving.reshape(-1, 2), s["points_world"][s["gate_labels"] == MOVING], atol=1e-5)
    moving = tables[f"{ENTITY_COUNTS}/moving"]
    values = dict(
        zip(moving.column(TIMELINE_SCAN).to_pylist(), moving.column("Scalars:scalars").to_pylist(), strict=True)
    )
    for s in scans:
        assert values[s["step"]] == [float(np.sum(s["gate_labels"] == MOVING))]


def _image(table: pa.Table, row: int, shape: tuple[int, int]) -> np.ndarray:
    return np.frombuffer(bytes(table.column("Image:buffer")[row].as_py()[0]), dtype=np.uint8).reshape(shape)


def _first(table: pa.Table, column: str) -> list:
    return next(v for v in table.column(column).to_pylist() if v is not None)


def _place(table: pa.Table, ij: np.ndarray) -> np.ndarray:
    """World xy of image pixel centres ``ij = (col, row)`` through the entity's Transform3D."""
    t = np.asarray(_first(table, "Transform3D:translation")[0])
    scale = np.asarray(_first(table, "Transform3D:scale")[0])
    return t[:2] + (np.asarray(ij, dtype=np.float64) + 0.5) * scale[:2]


def test_plan_image_is_grey_and_placed_in_metres(recording) -> None:
    _, _, _, tables = recording
    plan = box_world()
    table = tables[ENTITY_PLAN]
    row = next(i for i, v in enumerate(table.column("Image:buffer").to_pylist()) if v is not None)
    # Row 0 of the logged image is the top of the map (the plan's last row), in map_server greys.
    np.testing.assert_array_equal(_image(table, row, (plan.height, plan.width)), plan.to_image())
    # pixel (col 0, row 0) is the top-left cell, pixel (W-1, H-1) the bottom-right one
    corners = _place(table, [[0, 0], [plan.width - 1, plan.height - 1]])
    expected = plan.cell_to_world([[0, plan.height - 1], [plan.width - 1, 0]])
    np.testing.assert_allclose(corners, expected, atol=1e-6)
    # the world frame flips y once for the 2D views
    assert _first(tables[ENTITY_WORLD], "Transform3D:scale")[0] == [1.0, -1.0, 1.0]


def test_plan_outline_runs_along_the_walls(recording) -> None:
    _, _, _, tables = recording
    plan = box_world()
    strips = _first(tables[ENTITY_PLAN_OUTLINE], "LineStrips2D:strips")
    assert len(strips) == 3  # the outer wall's outside and inside edges, and the box ...
    for strip in strips:
        xy = np.asarray(strip, dtype=np.float64)
        np.testing.assert_allclose(xy[0], xy[-1])  # closed
        cells = plan.world_to_cell(xy)[:, ::-1]  # (row, col)
        assert plan.occupied[cells[:, 0], cells[:, 1]].all()  # ... through wall cells only
    outline = plan_outline(plan)
    assert sum(len(s) for s in outline) == sum(len(s) for s in strips)


def test_occupancy_is_logged_every_n_scans_and_computed_only_then(recording) -> None:
    _, _, computed, tables = recording
    kept = list(range(0, N_SCANS, OCC_EVERY))
    assert computed == kept
    table = tables[ENTITY_OCCUPANCY]
    images = [
        st
        for st, b in zip(table.column(TIMELINE_SCAN).to_pylist(), table.column("Image:buffer").to_pylist(), strict=True)
        if b
    ]
    assert images == kept
    plan = box_world()
    last = table.column(TIMELINE_SCAN).to_pylist().index(kept[-1])
    # probability 0.2 on the bottom kept[-1] + 1 rows; no walls, so the unknown rows above are
    # cropped to a 5-row margin around the known ones
    known_rows = kept[-1] + 1
    image = _image(table, last, (known_rows + 5, plan.width))
    assert np.all(image[5:] == round(255 * 0.8)) and np.all(image[:5] == 205)
    # the cropped image still starts at the grid's bottom-left corner
    t = table.column("Transform3D:translation")[last].as_py()[0]
    scale = table.column("Transform3D:scale")[last].as_py()[0]
    assert t[0] == pytest.approx(plan.origin[0], abs=1e-6)
    assert t[1] + (known_rows + 5) * scale[1] == pytest.approx(plan.origin[1], abs=1e-6)


def test_rrd_verify_accepts_the_file(recording) -> None:
    path = recording[0]
    done = subprocess.run(
        [sys.executable, "-m", "rerun", "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]


def test_close_renames_and_leaves_no_temporary_file(tmp_path: Path) -> None:
    path = tmp_path / "recording.rrd"
    rec = RerunRecorder(path)
    assert not path.exists()
    assert len(list(tmp_path.iterdir())) == 1  # the temporary file
    rec.log_plan(box_world())
    rec.close()
    rec.close()  # idempotent
    assert [p.name for p in tmp_path.iterdir()] == ["recording.rrd"]
    assert path.stat().st_size > 0


def test_exception_in_with_body_leaves_nothing_under_the_final_name(tmp_path: Path) -> None:
    path = tmp_path / "recording.rrd"
    rng = np.random.default_rng(3)
    with pytest.raises(RuntimeError, match="boom"), RerunRecorder(path) as rec:
        rec.log_plan(box_world())
        for k in range(3):
            rec.log_scan(**_scan(k, rng))
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_exception_keeps_an_older_file_untouched(tmp_path: Path) -> None:
    path = tmp_path / "recording.rrd"
    path.write_bytes(b"old")
    with pytest.raises(OSError), RerunRecorder(path):
        raise OSError("disk on fire")
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["recording.rrd"]


def test_null_recorder_has_the_same_methods_and_accepts_the_calls() -> None:
    public = [n for n, _ in inspect.getmembers(RerunRecorder, inspect.isfunction) if not n.startswith("_")]
    for name in [*public, "__enter__", "__exit__"]:
        if name == "flush":
            continue  # RerunRecorder's own batching detail
        r_params = list(inspect.signature(getattr(RerunRecorder, name)).parameters)
        n_params = list(inspect.signature(getattr(NullRecorder, name)).parameters)
        assert r_params == n_params, name
    rng = np.random.default_rng(5)
    plan = box_world()
    with NullRecorder() as rec:
        rec.log_plan(plan)
        for k in range(3):
            rec.log_scan(**_scan(k, rng))
            assert rec.wants_occupancy(k) is False
            rec.log_occupancy(k, 0.1 * k, lambda: pytest.fail("NullRecorder computed the grid"), 0.05, (0, 0))
        rec.log_final(plan.to_image(), plan.resolution, plan.origin, np.zeros((0, 2)), None)
    rec.close()


def test_covariance_ellipse_lies_on_the_two_sigma_contour() -> None:
    R = np.array([[np.cos(0.6), -np.sin(0.6)], [np.sin(0.6), np.cos(0.6)]])
    P = R @ np.diag([0.09, 0.01]) @ R.T
    mean = np.array([1.0, -2.0])
    ring = covariance_ellipse(mean, P, n_sigma=2.0, n_points=40)
    d = ring - mean
    mahalanobis2 = np.einsum("ni,ij,nj->n", d, np.linalg.inv(P), d)
    np.testing.assert_allclose(mahalanobis2, 4.0, rtol=1e-9)
    np.testing.assert_allclose(ring[0], ring[-1], atol=1e-12)
    # the semi-major axis is 2 * 0.3 m along the rotated x axis
    assert np.max(np.linalg.norm(d, axis=1)) == pytest.approx(0.6, rel=1e-2)


def test_probability_image_flips_rows_and_maps_values() -> None:
    p = np.array([[1.0, 0.0, np.nan], [0.5, 0.25, 0.0]])  # row 0 = bottom
    img = probability_image(p)
    np.testing.assert_array_equal(img, [[128, 191, 255], [0, 255, 205]])


def test_probability_image_and_crop_equal_their_definitions() -> None:
    """The whole-array image and the crop from per-row/column counts give what the direct
    definitions give (known cells only; the quantiles of np.nonzero's rows and columns)."""
    from mapping.outputs.recorder import GREY_UNKNOWN, WALL_QUANTILE

    rng = np.random.default_rng(3)
    for trial in range(60):
        h, w = (int(v) for v in rng.integers(1, 40, 2))
        p = 1.0 - 1.0 / (1.0 + np.exp(rng.normal(0.0, rng.uniform(0.1, 20.0), (h, w))))
        p[rng.random((h, w)) < rng.uniform(0.0, 1.0)] = np.nan
        if trial % 10 == 0:
            p[:] = np.nan
        img = probability_image(p)
        want = np.full((h, w), GREY_UNKNOWN, dtype=np.uint8)
        known = np.isfinite(p)
        want[known] = np.rint(255.0 * (1.0 - np.clip(p[known], 0.0, 1.0))).astype(np.uint8)
        np.testing.assert_array_equal(img, want[::-1])
        crop, corner = crop_to_walls(img, (1.5, -2.0), 0.05, pad=2)
        walls = img < 128
        rows, cols = np.nonzero(walls if walls.any() else img != GREY_UNKNOWN)
        if rows.size == 0:
            assert crop is img and corner == (1.5, -2.0)
            continue
        (ra, rb), (ca, cb) = (np.quantile(v, [WALL_QUANTILE, 1.0 - WALL_QUANTILE]) for v in (rows, cols))
        r0, r1 = max(0, int(ra) - 2), min(h, int(rb) + 3)
        c0, c1 = max(0, int(ca) - 2), min(w, int(cb) + 3)
        np.testing.assert_array_equal(crop, img[r0:r1, c0:c1])
        assert corner == (1.5 + c0 * 0.05, -2.0 + (h - r1) * 0.05)


def test_incremental_snapshots_equal_the_whole_grid() -> None:
    """ProbabilitySnapshots re-evaluates only changed cells; every snapshot equals probability_or_nan."""
    from mapping.estimation.occupancy import OccupancyConfig, OccupancyGrid
    from mapping.pipeline import ProbabilitySnapshots, probability_or_nan

    rng = np.random.default_rng(4)
    grid = OccupancyGrid((50, 70), 0.05, (0.0, 0.0, 0.0), OccupancyConfig())
    snapshots = ProbabilitySnapshots(grid)
    angles = np.linspace(-np.pi, np.pi, 60, endpoint=False)
    for k in range(60):
        pose = np.array([1.7 + rng.uniform(-0.4, 0.4), 1.2 + rng.uniform(-0.3, 0.3), rng.uniform(-3.0, 3.0)])
        r = rng.uniform(0.2, 2.5, 60)
        r[rng.random(60) < 0.1] = np.nan
        grid.update(pose, r, angles, np.isfinite(r))
        if k % 4 == 0:
            first = snapshots()
            np.testing.assert_array_equal(first, probability_or_nan(grid))
            first[:] = 0.0  # a caller changing its snapshot changes nothing for the next
    np.testing.assert_array_equal(snapshots(), probability_or_nan(grid))


def test_grid_image_keeps_one_cell_walls() -> None:
    img = np.full((9, 10), 254, dtype=np.uint8)
    img[4, :] = 0  # a one-cell wall
    small = grid_image(img, 4)
    assert small.shape == (3, 3)
    # padding goes to the top of the picture, so the wall at row 4 (+3 pad) lands in block row 1
    assert np.all(small[1] == 0)
    assert small[0, 0] == 205 and small[2, 0] == 254


def test_bad_parameters_raise_project_errors_and_leave_no_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="occupancy_every"):
        RerunRecorder(tmp_path / "r.rrd", occupancy_every=0)
    with pytest.raises(OutputError):
        RerunRecorder(tmp_path / "missing" / "r.rrd")
    assert list(tmp_path.iterdir()) == []
    with RerunRecorder(tmp_path / "r.rrd") as rec, pytest.raises(ConfigError, match="gate_labels"):
        s = _scan(0, np.random.default_rng(0))
        s["gate_labels"] = s["gate_labels"][:-1]
        rec.log_scan(**s)


def _blueprint_names(path: Path) -> list[str]:
    """The display names of the views in the file's (single) blueprint."""
    reader = RrdReader(path)
    (store,) = reader.blueprints()
    names = []
    for chunk in reader.stream(store=store).to_chunks():
        batch = chunk.to_record_batch()
        if "ViewBlueprint:display_name" in batch.schema.names:
            names += [v[0] for v in batch.column("ViewBlueprint:display_name").to_pylist() if v]
    return names


def test_final_products_are_at_the_last_scan_not_static(recording) -> None:
    _, _, _, tables = recording
    for entity in (ENTITY_MAP, ENTITY_CLOUD, ENTITY_COMPARISON, ENTITY_COMPARISON_LEGEND):
        assert _steps(tables[entity]) == [N_SCANS - 1], entity
    # the final map replaces the live grid at the last scan
    occupancy = tables[ENTITY_OCCUPANCY]
    cleared = [
        st
        for st, c in zip(
            occupancy.column(TIMELINE_SCAN).to_pylist(), occupancy.column("Clear:is_recursive").to_pylist(), strict=True
        )
        if c
    ]
    assert cleared == [N_SCANS - 1]
    labels = _first(tables[ENTITY_COMPARISON_LEGEND], "Points2D:labels")
    assert len(labels) == len(LEGEND) and "wall interior" in labels and "missed wall" in labels


def test_blueprint_has_the_views_of_a_simulated_run(recording) -> None:
    names = _blueprint_names(recording[0])
    for expected in ("Position error (m)", "Heading error (rad)", "Points per gate label", "Follow robot (true scale)"):
        assert expected in names
    assert any(n.startswith("Map comparison") for n in names) and any(n.startswith("Time per scan") for n in names)
    assert "Other" in names  # the test logs a "misc" scalar


def test_real_log_recording_has_no_truth_views_and_fits_the_map(tmp_path: Path) -> None:
    """map-log style: no plan, NaN truth, no comparison: no error plots, no empty Other view."""
    path = tmp_path / "log.rrd"
    rng = np.random.default_rng(2)
    with RerunRecorder(path) as rec:
        for k in range(6):
            s = _scan(k, rng)
            s.update(pose_true=np.full(3, np.nan), mover_positions=np.zeros((0, 2)), scalars={SCALAR_MS_PER_SCAN: 1.0})
            rec.log_scan(**s)
        img = np.full((40, 60), 205, dtype=np.uint8)
        img[10:30, 5:25] = 254
        rec.log_final(img, 0.1, (-1.0, -2.0, 0.0), np.zeros((0, 2)), None)
    names = _blueprint_names(path)
    assert not any("error" in n for n in names) and "Other" not in names
    assert not any(n.startswith("Map comparison") for n in names)
    assert "Points per gate label" in names and any(n.startswith("Map: occupancy") for n in names)
    tables = _read(path)
    for entity in (ENTITY_TRAJ_TRUE, ENTITY_POSE_TRUE, ENTITY_MOVERS):  # styles only, no data
        assert TIMELINE_SCAN not in tables[entity].schema.names, entity
    legend = _first(tables[ENTITY_LEGEND], "Points2D:labels")
    assert "truth" not in legend and "estimate" in legend


def test_real_log_map_is_cropped_to_its_walls(tmp_path: Path) -> None:
    """Free fringes out to the grid's border (rays without a return) do not stretch the view."""
    path = tmp_path / "crop.rrd"
    img = np.full((200, 300), 205, dtype=np.uint8)
    img[0, :] = img[:, 0] = 254  # free cells along the grid's border
    img[50:60, 100:180] = 0  # the building's walls
    img[60:100, 100:180] = 254
    with RerunRecorder(path) as rec:
        rec.log_scan(**_scan(0, np.random.default_rng(0)))
        rec.log_final(img, 0.1, (-10.0, -5.0, 0.0), np.zeros((0, 2)), None)
    table = _read(path)[ENTITY_MAP]
    row = next(i for i, v in enumerate(table.column("Image:buffer").to_pylist()) if v is not None)
    np.testing.assert_array_equal(_image(table, row, (20, 90)), img[45:65, 95:185])
    t = _first(table, "Transform3D:translation")[0]
    assert t[:2] == pytest.approx([-10.0 + 95 * 0.1, -5.0 + (200 - 45) * 0.1])


def test_timing_range_keeps_the_jit_scan_off_scale() -> None:
    ms = np.r_[7000.0, np.full(999, 0.6), 3.0]
    lo, hi, off = timing_range(ms)
    assert lo == 0.0 and 0.6 < hi < 100.0 and off >= 1
    assert timing_range(np.full(10, 2.0)) == (0.0, pytest.approx(2.6), 0)


def test_thinned_recording_keeps_every_nth_scan_after_the_threshold(tmp_path: Path) -> None:
    path = tmp_path / "thin.rrd"
    rng = np.random.default_rng(4)
    with RerunRecorder(path, full_detail_scans=5, thin_every=4, batch_scans=3) as rec:
        for k in range(N_SCANS):
            rec.log_scan(**_scan(k, rng))
    assert rec.n_scans == N_SCANS and rec.n_recorded == 9
    tables = _read(path)
    kept = [0, 1, 2, 3, 4, 5, 9, 13, 17]
    for entity in (ENTITY_SCAN, ENTITY_POSE_EST, "plots/errors/position_m"):
        assert _steps(tables[entity]) == kept, entity
    assert _steps(tables[ENTITY_TRAJ_EST]) == kept[1:]  # the path stays connected over the gaps


def test_covariance_ellipse_is_magnified_by_the_stated_factor(tmp_path: Path) -> None:
    path = tmp_path / "cov.rrd"
    P = np.diag([1e-6, 1e-6, 1e-6])  # 2-sigma radius 2 mm
    with RerunRecorder(path, batch_scans=2) as rec:
        for k in range(3):
            s = _scan(k, np.random.default_rng(k))
            s["cov_est"] = P
            rec.log_scan(**s)
    assert rec.covariance_scale == 100.0
    tables = _read(path)
    ring = np.asarray(_first(tables[ENTITY_COVARIANCE], "LineStrips2D:strips")[0], dtype=np.float64)
    centre = _scan(0, np.random.default_rng(0))["pose_est"][:2]
    np.testing.assert_allclose(np.hypot(*(ring - centre).T), 0.2, rtol=1e-4)
    assert "2-sigma ellipse x100" in _first(tables[ENTITY_LEGEND], "Points2D:labels")


def test_caller_counts_replace_the_recorders_own(tmp_path: Path) -> None:
    path = tmp_path / "counts.rrd"
    with RerunRecorder(path) as rec:
        for k in range(4):
            s = _scan(k, np.random.default_rng(k))
            s["scalars"] = {"counts/static": 7.0}
            rec.log_scan(**s)
    values = _read(path)[f"{ENTITY_COUNTS}/static"].column("Scalars:scalars").to_pylist()
    assert [v for v in values if v is not None] == [[7.0]] * 4


def test_pose_graph_is_logged_under_the_graph_entities(tmp_path: Path) -> None:
    path = tmp_path / "graph.rrd"
    after = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.1], [1.0, 1.0, 0.2], [0.1, 0.9, 0.3]])
    with RerunRecorder(path) as rec:
        rec.log_scan(**_scan(0, np.random.default_rng(0)))
        with pytest.raises(ConfigError, match="loop_edges"):
            rec.log_pose_graph(0, 0.0, after, loop_edges=[[0, 4]])
        rec.log_pose_graph(0, 0.0, after, loop_edges=[[3, 0]], poses_before=after + 0.05, submap_bounds=[[0, 1, 0, 1]])
    tables = _read(path)
    loops = np.asarray(_first(tables[ENTITY_GRAPH_LOOPS], "LineStrips2D:strips"), dtype=np.float64)
    np.testing.assert_allclose(loops, [[[0.1, 0.9], [0.0, 0.0]]])
    np.testing.assert_allclose(np.asarray(_first(tables[ENTITY_GRAPH_AFTER], "LineStrips2D:strips")[0]), after[:, :2])
    assert ENTITY_GRAPH_BEFORE in tables and ENTITY_GRAPH_SUBMAPS in tables


def test_thinning_stride_grows_by_level_so_the_recording_grows_with_the_log_of_the_run(tmp_path: Path) -> None:
    rec = RerunRecorder(tmp_path / "levels.rrd", full_detail_scans=5, thin_every=4, occupancy_every=1)
    with rec:
        kept = [k for k in range(200) if rec._keeps(k)]
        snapshots = [k for k in range(200) if rec.wants_occupancy(k)]
    # level 0: scans 0-4; level 1: 5 scans at stride 4 (5..21); level 2: 5 at 16 (25..89); level 3: at 64
    assert kept == [0, 1, 2, 3, 4, 5, 9, 13, 17, 21, 25, 41, 57, 73, 89, 105, 169]
    assert snapshots[:7] == [0, 1, 2, 3, 4, 8, 12] and 32 in snapshots and 40 not in snapshots
    # each level records full_detail_scans scans: a million scans keep fewer than 60 of them
    assert sum(rec._keeps(k) for k in range(0, 10**6)) < 60


def test_poses_are_recorded_as_they_were_when_logged_not_when_sent(tmp_path: Path) -> None:
    """The recorder draws a batch's poses at flush; a caller reusing its pose array must not change them."""
    path = tmp_path / "reuse.rrd"
    pose = np.zeros(3)
    sent = []
    with RerunRecorder(path, batch_scans=4) as rec:
        for k in range(6):
            s = _scan(k, np.random.default_rng(k))
            pose[:] = s["pose_est"]  # one array, overwritten in place every scan
            sent.append(pose[:2].copy())
            s["pose_est"] = pose
            rec.log_scan(**s)
    table = _read(path)[ENTITY_POSE_EST]
    got = [np.asarray(p, dtype=np.float64)[0] for p in table.column("Points2D:positions").to_pylist() if p]
    np.testing.assert_allclose(got, np.asarray(sent), atol=1e-6)
