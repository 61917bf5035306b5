"""What keeps the lab demo's process small (BENCHMARKS, "Demo time and memory (session 12, demo)"): the
scan step's 3 x 3 algebra, the first scan in the same kernel, the exact nearest neighbours, the
recording's annotation context and the background recorder each give what the library calls or
the previous code gave, bit for bit."""

from __future__ import annotations

import subprocess
import sys
import threading

import numpy as np
import pytest
from numba import njit

from floorplans import load_floorplan
from mapping.config import RunConfig
from mapping.estimation.compiled_step import _cholesky3, _matmul3
from mapping.estimation.mapper import Mapper
from mapping.evaluation.map_compare import nearest_distances
from mapping.outputs.recorder import BackgroundRecorder
from sim_lidar.run import simulate


@njit(cache=False)
def _library(A, B):  # pragma: no cover - compiled
    """What numba's ``@`` and ``np.linalg.cholesky`` give (OpenBLAS dgemm and dpotrf)."""
    return A @ B, np.linalg.cholesky(A)


@njit(cache=False)
def _written_out(A, B):  # pragma: no cover - compiled
    L = np.empty((3, 3))
    ok = _cholesky3(A, L)
    return _matmul3(A, B), L, ok


def test_the_written_out_3x3_algebra_is_the_librarys_bit_for_bit():
    rng = np.random.default_rng(12)
    for _ in range(20000):
        M = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-6, 0, size=3)
        A = M @ M.T + np.diag(10.0 ** rng.uniform(-14, -3, 3))
        A = 0.5 * (A + A.T)
        B = rng.normal(size=(3, 3))
        AB, L = _library(A, B)
        AB2, L2, ok = _written_out(A, B)
        assert ok and np.array_equal(AB, AB2) and np.array_equal(L, L2)
    L = np.empty((3, 3))
    assert not _cholesky3(np.diag([1.0, -1.0, 1.0]), L)  # not positive definite: refused, as LAPACK refuses it


def test_nearest_distances_are_the_kd_trees_bit_for_bit():
    cKDTree = pytest.importorskip("scipy.spatial").cKDTree
    rng = np.random.default_rng(5)
    for k in range(200):
        n, m = rng.integers(1, 1500, 2)
        if k % 3 == 0:  # arbitrary points
            p, q = rng.normal(0, 3, (n, 2)), rng.normal(0, 3, (m, 2))
        else:  # cell centres of two grids (many equal distances), one shifted by a fraction of a cell
            res = rng.choice([0.025, 0.05, 0.1])
            p = (rng.integers(0, 300, (n, 2)) + 0.5) * res
            q = (rng.integers(0, 300, (m, 2)) + 0.5) * res + (k % 2) * rng.uniform(-0.5, 0.5, 2) * res
        assert np.array_equal(nearest_distances(q, p), cKDTree(p).query(q)[0])


def test_the_first_scan_in_the_compiled_kernel_equals_the_staged_one():
    plan = load_floorplan("lab.png")
    cfg = RunConfig()
    cfg.simulation.trajectory.steps = 6
    run = simulate(plan, cfg.simulation)
    compiled = Mapper(cfg.mapper, plan, run.poses[0].copy())
    staged_first = Mapper(cfg.mapper, plan, run.poses[0].copy())
    staged_first.compiled = False  # the first scan stage by stage (the previous code), the rest compiled
    for k in range(run.ranges.shape[0]):
        u = run.odometry[k] if k else np.zeros(3)
        a = compiled.step(run.ranges[k], run.angles, u)
        b = staged_first.step(run.ranges[k], run.angles, u)
        staged_first.compiled = True
        assert np.array_equal(a.pose, b.pose) and np.array_equal(a.covariance, b.covariance)
        assert np.array_equal(a.labels, b.labels)
    assert np.array_equal(compiled.grid._L, staged_first.grid._L)
    assert np.array_equal(compiled.static_points(), staged_first.static_points())


def test_the_recordings_annotation_context_is_rerun_s_own():
    rr = pytest.importorskip("rerun")
    from mapping.outputs.rerun_scene import annotation_context_array

    infos = [rr.AnnotationInfo(id=k, label=f"class {k}", color=(10 * k, 20, 30, 255)) for k in range(4)]
    ours = annotation_context_array(infos)
    assert ours.equals(rr.AnnotationContext(infos).context.pa_array)


class _Calls:
    """A recorder that notes its calls and the thread they ran on."""

    draws_scans = True

    def __init__(self, fail_at: int | None = None) -> None:
        self.calls: list[tuple] = []
        self.threads: set[str] = set()
        self.fail_at = fail_at
        self.closed = self.discarded = False

    def log_scan(self, step, *rest):
        self.threads.add(threading.current_thread().name)
        if step == self.fail_at:
            raise ValueError(f"scan {step}")
        self.calls.append(("scan", step))

    def wants_occupancy(self, step):
        return step % 3 == 0

    def log_occupancy(self, step, time, p, resolution, origin):
        self.calls.append(("occupancy", step, float(np.asarray(p).sum())))

    def close(self):
        self.closed = True

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.discarded = True


def test_the_background_recorder_keeps_the_order_and_reads_the_grid_at_its_scan():
    inner = _Calls()
    grid = np.zeros(4)
    with BackgroundRecorder(inner, max_pending=2) as rec:
        for k in range(10):
            grid += 1.0  # the grid changes every scan: the snapshot must be the one at scan k
            rec.log_scan(k, 0.0)
            rec.log_occupancy(k, 0.0, grid.copy, 0.05, (0.0, 0.0))
    want = []
    for k in range(10):
        want.append(("scan", k))
        if k % 3 == 0:
            want.append(("occupancy", k, 4.0 * (k + 1)))
    assert inner.calls == want and inner.closed and inner.threads == {"recorder"}
    inner = _Calls()
    with BackgroundRecorder(inner) as rec:
        rec.log_scan(0, 0.0)
        rec.close()  # queued: carried out on the thread, after the scan
        rec.log_scan(1, 0.0)  # (a recorder closed on the thread refuses more; this one notes it)
    assert inner.closed and inner.calls == [("scan", 0), ("scan", 1)]


def test_the_background_recorders_error_reaches_the_caller_and_discards_the_file():
    inner = _Calls(fail_at=3)
    with pytest.raises(ValueError, match="scan 3"):
        with BackgroundRecorder(inner) as rec:
            for k in range(10):
                rec.log_scan(k, 0.0)
    assert inner.calls == [("scan", k) for k in range(3)] and inner.discarded and not inner.closed


DEMO_PROBE = """
import sys
from mapping.cli import script_main
code = script_main("mapping.commands.map_floorplan", ["lab.png", "--steps", "40", "--quiet", "--out", sys.argv[1]])
print(code, *sorted(m for m in ("scipy.linalg", "scipy.spatial", "pyarrow.compute") if m in sys.modules))
"""


def test_the_demo_process_loads_no_scipy_linalg_spatial_or_arrow_compute(tmp_path):
    # numba's BLAS probe answered from the installed packages, no BLAS or LAPACK call in the scan step,
    # the chamfer distances without the k-d tree, the annotation context without a cast
    out = subprocess.run(
        [sys.executable, "-c", DEMO_PROBE, str(tmp_path / "out")], capture_output=True, text=True, check=True
    ).stdout.split()
    assert out == ["0"], out
