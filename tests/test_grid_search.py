"""The simulator's grid searches: Dijkstra and the distance transform equal scipy's to the last bit,
the nearest cells and nearest distances a brute-force search."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra as scipy_dijkstra

from floorplans import load_floorplan
from mapping.evaluation.map_compare import nearest_distances
from sim_lidar.grid_search import dijkstra, distance_transform, grid_graph_csr, nearest_cells
from sim_lidar.trajectory import NavigationGrid


def _scipy_graph(mask: np.ndarray, index: np.ndarray, resolution: float):
    """The grid graph as the simulator built it before: COO of the four edge directions, both ways, to CSR."""
    h, w = mask.shape
    rows, cols, weights = [], [], []
    for dx, dy, length in ((1, 0, 1.0), (0, 1, 1.0), (1, 1, math.sqrt(2.0)), (1, -1, math.sqrt(2.0))):
        ys0, ys1 = (slice(0, h - dy), slice(dy, h)) if dy >= 0 else (slice(-dy, h), slice(0, h + dy))
        xs0, xs1 = slice(0, w - dx), slice(dx, w)
        both = mask[ys0, xs0] & mask[ys1, xs1]
        rows.append(index[ys0, xs0][both])
        cols.append(index[ys1, xs1][both])
        weights.append(np.full(rows[-1].size, length * resolution))
    r, c, wts = np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)
    n = int(mask.sum())
    return coo_matrix(
        (np.concatenate([wts, wts]), (np.concatenate([r, c]), np.concatenate([c, r]))), shape=(n, n)
    ).tocsr()


@pytest.fixture(scope="module")
def lab_grid() -> NavigationGrid:
    return NavigationGrid(load_floorplan("lab.png"), 0.33, "a mover")


def test_grid_graph_is_scipys_csr(lab_grid: NavigationGrid) -> None:
    indptr, indices, weights = lab_grid.graph
    ref = _scipy_graph(lab_grid.mask, lab_grid.index, lab_grid.resolution)
    np.testing.assert_array_equal(indptr, ref.indptr)
    np.testing.assert_array_equal(indices, ref.indices)
    np.testing.assert_array_equal(weights, ref.data)


@pytest.mark.parametrize("limit", [np.inf, 3.0, 7.25])
def test_dijkstra_equals_scipy_bit_for_bit(lab_grid: NavigationGrid, limit: float) -> None:
    # distances and predecessors, ties included (the 8-connected grid has many equal-length paths)
    ref = _scipy_graph(lab_grid.mask, lab_grid.index, lab_grid.resolution)
    sources = np.random.default_rng(4).integers(0, lab_grid.size, 12)
    d_ref, p_ref = scipy_dijkstra(ref, directed=True, indices=sources, return_predecessors=True, limit=limit)
    d, p = dijkstra(lab_grid.graph, sources, limit)
    np.testing.assert_array_equal(d, d_ref)
    np.testing.assert_array_equal(p, p_ref)


def test_dijkstra_stopping_at_targets_keeps_their_paths(lab_grid: NavigationGrid) -> None:
    rng = np.random.default_rng(5)
    sources = rng.integers(0, lab_grid.size, 8)
    targets = rng.integers(0, lab_grid.size, 3)
    d_full, p_full = dijkstra(lab_grid.graph, sources)
    d, p = dijkstra(lab_grid.graph, sources, targets=targets)
    np.testing.assert_array_equal(d[:, targets], d_full[:, targets])
    settled = np.isfinite(d)
    assert settled.mean() < 0.95  # the searches stopped early
    np.testing.assert_array_equal(d[settled], d_full[settled])
    np.testing.assert_array_equal(p[settled], p_full[settled])
    for s in range(sources.size):  # every node on a target's path is settled
        for t in targets:
            node = int(t)
            while node != sources[s]:
                node = int(p[s, node])
                assert node >= 0 and settled[s, node]


def test_dijkstra_limit_and_disconnected_nodes() -> None:
    # a graph of two grids with no edge between them: the second is never reached, and the
    # limit cuts the first
    mask = np.zeros((20, 41), dtype=bool)
    mask[:, :20] = True
    mask[:, 21:] = True
    index = np.full(mask.shape, -1, dtype=np.int64)
    index[mask] = np.arange(int(mask.sum()))
    graph = grid_graph_csr(mask, index, 0.05)
    d, p = dijkstra(graph, [0], limit=0.5)
    reached = np.isfinite(d[0])
    assert reached.sum() > 1 and d[0, reached].max() <= 0.5
    assert not reached[index[:, 21:].ravel()].any()
    assert (p[0, ~reached] == -9999).all() and p[0, 0] == -9999
    d_ref, p_ref = scipy_dijkstra(
        _scipy_graph(mask, index, 0.05), directed=True, indices=[0], return_predecessors=True, limit=0.5
    )
    np.testing.assert_array_equal(d, d_ref)
    np.testing.assert_array_equal(p, p_ref)


def test_distance_transform_equals_scipy_bit_for_bit() -> None:
    rng = np.random.default_rng(6)
    for _ in range(200):
        h, w = rng.integers(1, 120, 2)
        mask = rng.random((h, w)) < rng.choice([0.0005, 0.005, 0.05, 0.3, 0.8])
        mask[rng.integers(h), rng.integers(w)] = True
        np.testing.assert_array_equal(distance_transform(mask), distance_transform_edt(~mask))


def test_distance_transform_far_from_the_features_is_within_float32() -> None:
    # beyond 2^11 cells cv2's float32 distance is kept: relative error below 1e-7
    mask = np.zeros((1800, 2400), dtype=bool)
    mask[0, 0] = True
    d, ref = distance_transform(mask), distance_transform_edt(~mask)
    near = ref < 2000.0
    np.testing.assert_array_equal(d[near], ref[near])
    assert (~near).any() and np.max(np.abs(d - ref) / np.maximum(ref, 1.0)) < 1e-7


def test_nearest_cells_is_the_brute_force_nearest() -> None:
    rng = np.random.default_rng(7)
    for _ in range(100):
        h, w = rng.integers(1, 60, 2)
        mask = rng.random((h, w)) < rng.choice([0.002, 0.05, 0.5])
        mask[rng.integers(h), rng.integers(w)] = True
        qy, qx = rng.integers(0, h, 30), rng.integers(0, w, 30)
        ny, nx = nearest_cells(mask, qy, qx)
        cy, cx = np.nonzero(mask)
        for i in range(qy.size):
            d2 = (cy - qy[i]) ** 2 + (cx - qx[i]) ** 2
            j = np.lexsort((cy, cx, d2))[0]  # nearest, then the smallest column, then the smallest row
            assert (ny[i], nx[i]) == (cy[j], cx[j])
        _, (iy_ref, ix_ref) = distance_transform_edt(~mask, return_indices=True)
        np.testing.assert_array_equal(ny, iy_ref[qy, qx])  # scipy's feature transform picks the same cell
        np.testing.assert_array_equal(nx, ix_ref[qy, qx])
        on = mask[qy, qx]
        np.testing.assert_array_equal(ny[on], qy[on])
        np.testing.assert_array_equal(nx[on], qx[on])


def test_nearest_distances_equal_a_brute_force_search() -> None:
    rng = np.random.default_rng(8)
    for k in range(60):
        n, m = rng.integers(1, 200, 2)
        if k % 2 == 0:  # cell centres: many equal distances
            a = (rng.integers(-10, 50, (n, 2)) + 0.5) * 0.05
            b = (rng.integers(0, 40, (m, 2)) + 0.5) * 0.05
        else:  # queries far outside the points' box
            a = rng.random((n, 2)) * 200.0 - 100.0
            b = rng.random((m, 2))
        brute = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2)).min(axis=1)
        np.testing.assert_allclose(nearest_distances(a, b), brute, rtol=0, atol=1e-12)
