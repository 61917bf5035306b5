"""The compiled kernels against plain numpy references on random inputs, and the one-call step.

Each kernel that had no reference gets one here, written from the formula rather than from the
kernel's loops. The compiled mapper step is compared, bit for bit, with the staged path that
calls each stage from Python. The last test runs this module again with ``NUMBA_DISABLE_JIT=1``,
so the kernels' Python bodies run (and coverage sees inside them).
"""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from floorplans.loader import load_floorplan
from mapping.core.se2 import wrap_angle
from mapping.estimation.compiled_step import _try_sigmas, free_at, map_evidence
from mapping.estimation.gate import GateConfig, _propagate, _threshold
from mapping.estimation.mapper import Mapper, MapperConfig
from mapping.estimation.point_map import PointMap
from mapping.estimation.scan_filter import (
    FilterNoise,
    ScanFilterConfig,
    _compass_update,
    _predict_fast,
)
from mapping.estimation.ukf import MerweScaledSigmaPoints
from sim_lidar.run import SimulationConfig, simulate
from sim_lidar.scenarios import scenario_overrides

JIT_DISABLED = os.environ.get("NUMBA_DISABLE_JIT", "0") not in ("", "0")
TRIALS = 3 if JIT_DISABLED else 20


def _random_cov(rng: np.random.Generator, scale: float = 0.1) -> np.ndarray:
    A = rng.normal(scale=scale, size=(3, 3))
    return A @ A.T + 1e-4 * np.eye(3)


# ---------------------------------------------------------------------------------- UKF pieces
def test_compass_update_is_the_kalman_update_with_h_theta(rng):
    for _ in range(TRIALS):
        x = np.array([rng.normal(), rng.normal(), rng.uniform(-math.pi, math.pi)])
        P = _random_cov(rng)
        heading = float(rng.uniform(-math.pi, math.pi))
        var_c = float(rng.uniform(1e-4, 1e-1))
        H = np.array([[0.0, 0.0, 1.0]])
        S = H @ P @ H.T + var_c
        K = P @ H.T / S
        nu = wrap_angle(heading - x[2])
        x_ref = x + (K * nu).ravel()
        x_ref[2] = wrap_angle(x_ref[2])
        P_ref = (np.eye(3) - K @ H) @ P
        x_new, P_new = _compass_update(x, P, heading, var_c)
        np.testing.assert_allclose(x_new, x_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(P_new, P_ref, rtol=0, atol=1e-12)
        assert -math.pi < x_new[2] <= math.pi


def test_predict_fast_is_the_unscented_transform_of_the_compounding(rng):
    points = MerweScaledSigmaPoints(0.5, 2.0, 0.0)
    Wm, Wc = (np.array(w) for w in points.weights(3))
    for _ in range(TRIALS):
        x = np.array([rng.normal(), rng.normal(), rng.uniform(-math.pi, math.pi)])
        P = _random_cov(rng, 0.05)
        u = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.05, 0.05), rng.uniform(-0.3, 0.3)])
        Q = _random_cov(rng, 0.01)
        sig = points.sigma_points(x, P)
        # x (+) u for every sigma point, vectorised
        c, s = np.cos(sig[:, 2]), np.sin(sig[:, 2])
        f = np.column_stack([sig[:, 0] + c * u[0] - s * u[1], sig[:, 1] + s * u[0] + c * u[1], sig[:, 2] + u[2]])
        mean = np.array([Wm @ f[:, 0], Wm @ f[:, 1], math.atan2(Wm @ np.sin(f[:, 2]), Wm @ np.cos(f[:, 2]))])
        d = f - mean
        d[:, 2] = wrap_angle(d[:, 2])
        P_ref = Q + (d * Wc[:, None]).T @ d
        x_new, P_new = _predict_fast(sig, u, Q, Wm, Wc)
        np.testing.assert_allclose(x_new, mean, rtol=0, atol=1e-12)
        np.testing.assert_allclose(P_new, P_ref, rtol=1e-10, atol=1e-14)


# ---------------------------------------------------------------------------------- gate pieces
def _ref_free_at(L: np.ndarray, gx: float, gy: float, reach: int, below: float) -> bool:
    H, W = L.shape
    ix, iy = math.floor(gx), math.floor(gy)
    if ix < reach or iy < reach or ix >= W - reach or iy >= H - reach:
        return False
    return bool(np.all(L[iy - reach : iy + reach + 1, ix - reach : ix + reach + 1] < below))


def test_free_at_is_the_neighbourhood_test(rng):
    L = rng.uniform(-2.0, 0.5, size=(12, 15))
    L[rng.random(L.shape) < 0.6] = -1.5  # enough free neighbourhoods to test both outcomes
    outcomes = set()
    for _ in range(30 * TRIALS):
        gx, gy = rng.uniform(-1.0, 16.0), rng.uniform(-1.0, 13.0)
        reach = int(rng.integers(0, 3))
        below = float(rng.uniform(-1.6, -0.5))
        got = free_at(L, gx, gy, reach, below)
        assert got == _ref_free_at(L, gx, gy, reach, below)
        outcomes.add(got)
    assert outcomes == {True, False}


def test_threshold_is_first_order_propagation(rng):
    B = 50
    d = rng.uniform(0.2, 10.0, size=B)
    d[rng.random(B) < 0.1] = np.nan
    a = np.sort(rng.uniform(-math.pi, math.pi, size=B))
    slope = rng.normal(scale=2.0, size=B)
    Q = _random_cov(rng, 0.02)
    var0, chi2 = 2.0 * 0.01**2 + 0.01**2, 10.83
    e = np.column_stack([np.cos(a), np.sin(a)])  # the beam's unit vector
    n = np.column_stack([-np.sin(a), np.cos(a)])  # its normal
    Qxy = Q[:2, :2]
    var_along = np.einsum("bi,ij,bj->b", e, Qxy, e)
    dd = np.where(np.isfinite(d) & (d > 0), d, 1.0)
    var_bearing = np.einsum("bi,ij,bj->b", n, Qxy, n) / dd**2 + Q[2, 2]
    ref = np.sqrt(chi2 * (var0 + var_along + slope**2 * var_bearing))
    out = np.empty(B)
    _threshold(d, np.cos(a), np.sin(a), slope, Q, var0, chi2, out)
    np.testing.assert_allclose(out, ref, rtol=1e-12)


def _ref_propagate(r, a, labels, full, jump_abs, jump_rel, max_extent, min_fraction):
    """Segments by the jump rule (wrapping round a full circle), whole small objects set moving."""
    B = r.shape[0]
    fin = np.isfinite(r)
    nxt = np.roll(np.arange(B), -1)
    with np.errstate(invalid="ignore"):
        conn = fin & fin[nxt] & (np.abs(r - r[nxt]) <= jump_abs + jump_rel * np.minimum(r, r[nxt]))
    if not full:
        conn[-1] = False
    breaks = np.flatnonzero(~conn)
    start = 0 if (not full or breaks.size == 0) else (breaks[0] + 1) % B
    order = (start + np.arange(B)) % B
    # a segment ends at every beam not connected to its successor
    seg_id = np.concatenate([[0], np.cumsum(~conn[order[:-1]])])
    out = labels.copy()
    ca, sa = np.cos(a), np.sin(a)
    for sid in np.unique(seg_id):
        members = order[seg_id == sid]
        members = members[fin[members]]
        if members.size == 0:
            continue
        moving = int(np.count_nonzero(labels[members] == 1))
        j0, j1 = members[0], members[-1]
        extent = math.hypot(r[j1] * ca[j1] - r[j0] * ca[j0], r[j1] * sa[j1] - r[j0] * sa[j0])
        if moving >= 2 and moving >= min_fraction * members.size and extent <= max_extent:
            out[members] = 1
    return out


@pytest.mark.parametrize("full", [False, True])
def test_propagate_matches_a_segment_by_segment_reference(rng, full):
    B = 120
    for _ in range(TRIALS):
        a = -math.pi + (2.0 * math.pi / B) * np.arange(B) if full else np.linspace(-1.5, 1.5, B)
        # piecewise-smooth ranges: surfaces with jumps, a few no-returns
        r = np.cumsum(rng.normal(scale=0.02, size=B)) + 3.0
        jumps = rng.random(B) < 0.08
        r += np.cumsum(jumps * rng.uniform(-1.5, 1.5, size=B))
        r = np.abs(r) + 0.3
        r[rng.random(B) < 0.05] = np.nan
        labels = rng.choice(np.array([0, 1, 2, 3], dtype=np.int8), size=B, p=[0.6, 0.25, 0.1, 0.05])
        out = np.empty_like(labels)
        _propagate(r, np.cos(a), np.sin(a), labels, full, 0.10, 0.10, 1.2, 0.1, out)
        np.testing.assert_array_equal(out, _ref_propagate(r, a, labels, full, 0.10, 0.10, 1.2, 0.1))


def test_map_evidence_matches_a_brute_force_reference(rng):
    pm = PointMap((0.0, 6.0, 0.0, 5.0), 0.05)
    pm.insert(rng.uniform([0.5, 0.5], [5.5, 4.5], size=(400, 2)), stamp=0)
    pm.insert(rng.uniform([0.5, 0.5], [5.5, 4.5], size=(200, 2)), stamp=7)
    L = rng.uniform(-2.0, 1.0, size=(50, 60))  # the grid: 0.1 m cells over the same area
    L[rng.random(L.shape) < 0.5] = -1.8
    B = 90
    x = np.array([3.0, 2.5, rng.uniform(-math.pi, math.pi)])
    a = np.linspace(-math.pi, math.pi, B, endpoint=False)
    r = rng.uniform(0.3, 2.5, size=B)
    r[::17] = np.nan
    map_far, free_l, strict_l, min_count, born_before = 0.2, -1.0, -1.6, 2.0, 3
    out = (np.empty(B), np.empty(B, np.bool_), np.empty(B, np.bool_), np.empty(B, np.int64))
    map_evidence(
        x, r, np.cos(a), np.sin(a), *pm.origin, 1.0 / pm.voxel_size, pm.voxel_size, pm._index, pm._means,
        pm._counts, pm._born, L, 0.0, 0.0, 10.0, map_far, free_l, strict_l, min_count, born_before, *out,
    )  # fmt: skip
    dist, established, free, stale = out
    live = np.flatnonzero(pm._counts[: pm._n] > 0)
    means = pm._means[live]
    seen = set()
    for j in range(B):
        if not np.isfinite(r[j]):
            assert dist[j] == np.inf and not established[j] and not free[j] and stale[j] == -1
            continue
        h = x[2] + a[j]
        p = x[:2] + r[j] * np.array([math.cos(h), math.sin(h)])
        d = np.hypot(*(means - p).T)
        k = int(np.argmin(d))
        g = p * 10.0
        assert free[j] == (_ref_free_at(L, g[0], g[1], 1, free_l) or _ref_free_at(L, g[0], g[1], 0, strict_l))
        if d[k] > map_far:
            assert stale[j] == -1 and dist[j] == np.inf
            continue
        idx = live[k]
        if _ref_free_at(L, means[k, 0] * 10.0, means[k, 1] * 10.0, 1, free_l):
            assert stale[j] == idx and dist[j] == np.inf
        else:
            assert stale[j] == -1
            np.testing.assert_allclose(dist[j], d[k], rtol=1e-12)
            assert established[j] == (pm._counts[idx] >= min_count or pm._born[idx] <= born_before)
        seen.add(bool(stale[j] >= 0))
    assert seen == {True, False}


# ---------------------------------------------------------------------------------- the point map
def test_compaction_keeps_the_points_in_order_and_the_index_consistent(rng):
    pm = PointMap((0.0, 10.0, 0.0, 10.0), 0.1)
    pm.insert(rng.uniform(0.0, 10.0, size=(3000, 2)))
    pts = pm.points()
    drop = rng.random(pts.shape[0]) < 0.5
    pm.remove_where(drop)
    before = pm.points()
    cap = pm._counts.shape[0]
    pm.reserve(cap - pm._n + 1)  # no room left: the removed slots are reclaimed first
    assert pm._n == pm._live == len(before) and pm._counts.shape[0] == cap
    np.testing.assert_array_equal(pm.points(), before)
    idx, dist = pm.nearest(before, 0.05)
    np.testing.assert_array_equal(pm._means[idx], before)  # every point finds itself through the index
    assert np.all(dist == 0.0)


# ---------------------------------------------------------------------------------- the one-call step
@pytest.fixture(scope="module")
def short_run():
    plan = load_floorplan("lab")
    steps = 12 if JIT_DISABLED else 80
    beams = 90 if JIT_DISABLED else 360
    cfg = SimulationConfig.from_dict({"trajectory": {"steps": steps}, "lidar": {"beams": beams}, "seed": 5})
    return plan, simulate(plan, cfg)


def _run(plan, run, config: MapperConfig, compiled: bool):
    mapper = Mapper(config, plan, run.poses[0], compiled=compiled)
    res = [
        mapper.step(run.ranges[k], run.angles, run.odometry[k], run.compass[k] if k % 3 else None)
        for k in range(run.steps)
    ]
    return mapper, res


@pytest.mark.parametrize(
    "config",
    [
        MapperConfig(gate=GateConfig(name="adaptive")),
        MapperConfig(gate=GateConfig(name="euclidean")),
        MapperConfig(gate=GateConfig(name="euclidean", epsilon=0.05), use_unconfirmed=True, prune_every=3),
        MapperConfig(gate=GateConfig(name="none"), filter=ScanFilterConfig(max_points=50, use_compass=False)),
    ],
    ids=["adaptive", "euclidean", "euclidean-fixed-unconfirmed", "none-subsampled"],
)
def test_compiled_step_gives_the_staged_path_bit_for_bit(short_run, config):
    plan, run = short_run
    fast, a = _run(plan, run, config, compiled=True)
    slow, b = _run(plan, run, config, compiled=False)
    for ra, rb in zip(a, b, strict=True):
        assert np.array_equal(ra.pose, rb.pose) and np.array_equal(ra.covariance, rb.covariance)
        assert np.array_equal(ra.labels, rb.labels) and ra.points_used == rb.points_used
        assert ra.gate_ms >= 0.0 and ra.update_ms >= 0.0 and ra.occupancy_ms >= 0.0
    assert np.array_equal(fast.static_points(), slow.static_points())
    assert np.array_equal(fast.occupancy_grid().log_odds, slow.occupancy_grid().log_odds)
    assert np.array_equal(fast.occupancy_grid().observed(), slow.occupancy_grid().observed())
    assert sum(r.points_used for r in a) > 0


@pytest.fixture(scope="module")
def stop_and_go_run():
    plan = load_floorplan("lab")
    data = scenario_overrides("stop_and_go")
    data.setdefault("trajectory", {})["steps"] = 12 if JIT_DISABLED else 400
    data["seed"] = 2
    return plan, simulate(plan, SimulationConfig.from_dict(data))


# the default gate, and one that coasts readily (a wider reach and window, a lax shape test), so that
# the coasting and the shape test run in this short run
_COASTING = GateConfig(
    name="adaptive", hold_coast_m=3.0, hold_coast_scans=300, person_width_m=1.2, person_line_sigmas=0.2
)


@pytest.mark.parametrize("gate", [GateConfig(name="adaptive"), _COASTING], ids=["default", "coasting"])
def test_compiled_step_gives_the_staged_path_bit_for_bit_while_tracks_coast(stop_and_go_run, gate):
    # walkers who stop, go out of view and come back (lab stop_and_go, seed 2)
    plan, run = stop_and_go_run
    fast, a = _run(plan, run, MapperConfig(gate=gate), compiled=True)
    slow, b = _run(plan, run, MapperConfig(gate=gate), compiled=False)
    for ra, rb in zip(a, b, strict=True):
        assert np.array_equal(ra.pose, rb.pose) and np.array_equal(ra.labels, rb.labels)
    assert np.array_equal(fast.occupancy_grid().log_odds, slow.occupancy_grid().log_odds)
    if gate is _COASTING and not JIT_DISABLED:  # a track coasted: without coasting the labels differ
        _, c = _run(plan, run, MapperConfig(gate=dataclasses.replace(gate, hold_coast_scans=0)), compiled=True)
        assert any(not np.array_equal(ra.labels, rc.labels) for ra, rc in zip(a, c, strict=True))


def test_compiled_step_hands_a_broken_covariance_back_to_the_repaired_path(short_run):
    plan, run = short_run
    config = MapperConfig(noise=FilterNoise())
    fast = Mapper(config, plan, run.poses[0])
    slow = Mapper(config, plan, run.poses[0], compiled=False)
    for m in (fast, slow):
        m.step(run.ranges[0], run.angles, run.odometry[0])
        # slightly indefinite (eigenvalue -1e-9): the plain Cholesky factor fails, the repaired one does not
        m.filter.P = np.diag([1e-6, 1e-6, 1e-6])
        m.filter.P[0, 1] = m.filter.P[1, 0] = 1.001e-6
    assert not _try_sigmas(fast.filter.x, fast.filter.P, fast.filter._scale)[0]
    a = fast.step(run.ranges[1], run.angles, run.odometry[1])
    b = slow.step(run.ranges[1], run.angles, run.odometry[1])
    assert np.array_equal(a.pose, b.pose) and np.array_equal(a.covariance, b.covariance)
    assert np.all(np.isfinite(a.pose)) and np.all(np.linalg.eigvalsh(a.covariance) > 0)


@pytest.mark.skipif(JIT_DISABLED, reason="already running without the JIT")
def test_kernel_tests_pass_without_the_jit():
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
    root = Path(__file__).resolve().parent.parent
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-n", "0", "-p", "no:cacheprovider", str(Path(__file__))],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert " passed" in proc.stdout and "failed" not in proc.stdout


@pytest.mark.parametrize("shape, depth", [((13, 19), 3), ((3, 40), 5), ((40, 2), 6), ((1, 1), 2)])
def test_pyramid_levels_are_block_maxima_of_the_padded_field(rng, shape, depth):
    # reference from the formula: level h at (r, c) is the maximum of the padded field over the
    # 2^h x 2^h cells from (r, c) upwards, cells past the edge counting as 0 (blocks wider than the field too)
    from mapping.estimation.correlative import field_pyramid

    L = rng.random(shape).astype(np.float32)
    P = field_pyramid(L, (0.5, -1.0), 0.05, depth)
    pad = 1 << depth
    padded = np.zeros((shape[0] + pad, shape[1] + pad), np.float32)
    padded[pad:, pad:] = L
    R, W = padded.shape
    for h in range(depth + 1):
        b = 1 << h
        ref = np.array([[padded[r : r + b, c : c + b].max() for c in range(W)] for r in range(R)], np.float32)
        assert np.array_equal(P.levels[h], ref)
