"""Compiled searches on the simulator's grids: shortest paths on the navigation graph and the
exact Euclidean feature transform.

Both reproduce, bit for bit, the scipy routines the simulator used before (``scipy.sparse.csgraph.dijkstra``
and ``scipy.ndimage.distance_transform_edt``), so a simulated run does not change; they exist so that
the simulator imports neither ``scipy.sparse`` nor ``scipy.ndimage`` (with scipy's array-API layer,
about 0.4 s and 40 MB of a run) and so that a search can stop once its targets are settled.

- :func:`grid_graph_csr` builds the 8-connected grid graph in compressed sparse row form, rows and
  the columns within a row in increasing order, as ``coo_matrix(...).tocsr()`` stores it.
- :func:`dijkstra` gives the distances and predecessors of scipy's (1.15 and later) lazy-deletion
  Dijkstra. scipy settles nodes from a priority queue of ``(-distance, node)`` pairs, largest first
  (the smallest distance, and among equal distances the largest node), and relaxes ``v`` from ``u``
  when ``d(u) + w <= limit`` and ``d(u) + w < d(v)``: so ``d(v)`` is the smallest rounded sum
  ``d(u) + w`` over its neighbours (any label-setting order gives the same), and ``v``'s predecessor
  is the first settled of the neighbours attaining it, i.e. the one with the smallest ``d(u)`` and,
  among equal ones, the largest index. Here the queue is a ring of buckets narrower than half the
  shortest edge (Dial's queue): the nodes of one bucket cannot relax each other, so a bucket is
  complete when its turn comes and its nodes are settled in any order, the predecessor being chosen
  by that rule when two neighbours attain the same sum. A node's distance and predecessor are final
  when it is settled, and so are those of the nodes on its path: stopping once every target is
  settled leaves the targets' distances and paths exactly as a full search gives them.
- :func:`feature_transform` is the exact Euclidean feature transform of Maurer, Qi and Raghavan as
  ``scipy.ndimage`` implements it (``_VoronoiFT``, one pass along each axis, the same comparisons,
  so the same nearest feature where two are equally near); :func:`distance_transform` its distances.

References
----------
E. W. Dijkstra, "A note on two problems in connexion with graphs", Numerische Mathematik 1, 1959.
R. B. Dial, "Algorithm 360: shortest-path forest with topological ordering", CACM 12(11), 632-633, 1969.
C. R. Maurer, R. Qi, V. Raghavan, "A linear time algorithm for computing exact Euclidean distance
transforms of binary images in arbitrary dimensions", IEEE Trans. PAMI 25(2), 265-270, 2003.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from mapping.core.jit_cache import drop_stale_kernels

NO_PREDECESSOR = -9999  # scipy's NULL_IDX: the predecessor of a source or of an unreached node
_SQRT2 = math.sqrt(2.0)


# ---------------------------------------------------------------------- the grid graph
def grid_graph_csr(
    mask: NDArray[np.bool_], index: NDArray[np.int64], resolution: float
) -> tuple[NDArray[np.int64], NDArray[np.int32], NDArray[np.float64]]:
    """The 8-connected graph of the ``True`` cells of ``mask`` in CSR form, edges both ways.

    Parameters
    ----------
    mask
        ``(H, W)`` cells that are nodes.
    index
        ``(H, W)`` node number of each mask cell (row-major order of the mask cells), -1 elsewhere.
    resolution
        Metres per cell: edge lengths are ``resolution`` (4-neighbours) and ``sqrt(2) resolution``
        (diagonal neighbours), computed as ``length * resolution`` in that order.

    Returns
    -------
    indptr, indices, weights
        Row ``i``'s neighbours are ``indices[indptr[i]:indptr[i + 1]]`` in increasing order, with the
        edge lengths ``weights`` (metres), the layout of ``scipy.sparse.coo_matrix(...).tocsr()``.
    """
    h, w = mask.shape
    rows, cols, weights = [], [], []
    for dx, dy, length in ((1, 0, 1.0), (0, 1, 1.0), (1, 1, _SQRT2), (1, -1, _SQRT2)):
        ys0, ys1 = (slice(0, h - dy), slice(dy, h)) if dy >= 0 else (slice(-dy, h), slice(0, h + dy))
        xs0, xs1 = slice(0, w - dx), slice(dx, w)
        both = mask[ys0, xs0] & mask[ys1, xs1]
        a = index[ys0, xs0][both]
        b = index[ys1, xs1][both]
        rows.append(a)
        cols.append(b)
        weights.append(np.full(a.size, length * resolution))
    r = np.concatenate([*rows, *cols])
    c = np.concatenate([*cols, *rows])
    wts = np.concatenate([*weights, *weights])
    order = np.lexsort((c, r))  # by row, then by column (each pair occurs once)
    n = int(mask.sum())
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(r, minlength=n), out=indptr[1:])
    return indptr, c[order].astype(np.int32), wts[order]


# ---------------------------------------------------------------------- Dijkstra
@njit(cache=True, nogil=True)
def _dijkstra_one(indptr, indices, weights, source, limit, is_target, n_targets, dist, pred, inv_width, n_buckets):
    """One search from ``source`` into the rows ``dist``/``pred`` (filled with inf / NO_PREDECESSOR).

    The queue is a ring of ``n_buckets`` (a power of two) buckets of width ``1 / inv_width`` (at most half the
    shortest edge, so a node settled from bucket ``b`` queues its neighbours in later buckets only).
    Stops when the queue is empty or, with ``n_targets > 0``, once that many nodes flagged in
    ``is_target`` are settled; then every reached node that is not settled is reset to unreached,
    so the rows hold the settled nodes only.
    """
    settled = np.zeros(dist.shape[0], dtype=np.bool_)
    touched = np.empty(1024, dtype=np.int64)
    cap = 256
    bd = np.empty((n_buckets, cap))  # bucket b % n_buckets: distances ...
    bi = np.empty((n_buckets, cap), dtype=np.int64)  # ... and nodes
    bc = np.zeros(n_buckets, dtype=np.int64)  # pairs in each bucket
    dist[source] = 0.0
    touched[0] = source
    n_touched = 1
    bd[0, 0] = 0.0
    bi[0, 0] = source
    bc[0] = 1
    queued = 1
    found = 0
    done = False
    b = 0
    slot = 0
    while queued > 0 and not done:
        m = bc[slot]
        if m > 0:
            queued -= m
            for t in range(m):
                du = bd[slot, t]
                u = bi[slot, t]
                if dist[u] < du:
                    continue  # a stale pair: u was queued again with a smaller distance
                settled[u] = True
                if n_targets > 0 and is_target[u]:
                    found += 1
                    if found == n_targets:
                        done = True
                        break
                for e in range(indptr[u], indptr[u + 1]):
                    v = indices[e]
                    next_val = du + weights[e]
                    if next_val > limit:
                        continue
                    dv = dist[v]
                    if dv > next_val:
                        if dv == np.inf:
                            if n_touched == touched.shape[0]:
                                grown = np.empty(2 * n_touched, dtype=np.int64)
                                grown[:n_touched] = touched
                                touched = grown
                            touched[n_touched] = v
                            n_touched += 1
                        dist[v] = next_val
                        pred[v] = u
                        s = int(next_val * inv_width) & (n_buckets - 1)
                        k = bc[s]
                        if k == cap:
                            bd2 = np.empty((n_buckets, 2 * cap))
                            bi2 = np.empty((n_buckets, 2 * cap), dtype=np.int64)
                            bd2[:, :cap] = bd
                            bi2[:, :cap] = bi
                            bd = bd2
                            bi = bi2
                            cap *= 2
                        bd[s, k] = next_val
                        bi[s, k] = v
                        bc[s] = k + 1
                        queued += 1
                    elif dv == next_val:
                        # a tie: scipy keeps the neighbour it settled first, the smaller distance
                        # and among equal distances the larger node
                        p = pred[v]
                        if du < dist[p] or (du == dist[p] and u > p):
                            pred[v] = u
            bc[slot] = 0
        b += 1
        slot = b & (n_buckets - 1)
    if done:  # stopped early: only the settled nodes are final
        for t in range(n_touched):
            v = touched[t]
            if not settled[v]:
                dist[v] = np.inf
                pred[v] = -9999


@njit(cache=True, nogil=True)
def _dijkstra_rows(indptr, indices, weights, sources, limit, targets, dist, pred, inv_width, n_buckets):
    n = dist.shape[1]
    is_target = np.zeros(n, dtype=np.bool_)
    for t in targets:
        is_target[t] = True
    n_targets = int(is_target.sum())
    for s in range(sources.shape[0]):
        _dijkstra_one(
            indptr, indices, weights, sources[s], limit, is_target, n_targets, dist[s], pred[s], inv_width, n_buckets
        )


def dijkstra(
    graph: tuple[NDArray[np.int64], NDArray[np.int32], NDArray[np.float64]],
    sources: ArrayLike,
    limit: float = np.inf,
    targets: ArrayLike | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.int32]]:
    """Shortest paths from each of ``sources`` on a graph from :func:`grid_graph_csr`.

    Parameters
    ----------
    graph
        ``(indptr, indices, weights)``, non-negative edge lengths.
    sources
        ``(S,)`` source nodes; each is searched on its own.
    limit
        Nodes farther than this are not reached (scipy's ``limit``).
    targets
        Optional nodes: each search stops once all of them that it can reach are settled, and
        then reports the settled nodes only (the targets among them, exactly as a full search).

    Returns
    -------
    dist
        ``(S, N)`` metres, inf where not reached (or, with ``targets``, not settled).
    pred
        ``(S, N)`` int32 predecessor on the shortest path, ``NO_PREDECESSOR`` for the source and
        nodes not reached; the same ties as ``scipy.sparse.csgraph.dijkstra(..., directed=True)``.
    """
    indptr, indices, weights = graph
    src = np.atleast_1d(np.asarray(sources, dtype=np.int64))
    n = indptr.shape[0] - 1
    dist = np.full((src.shape[0], n), np.inf)
    pred = np.full((src.shape[0], n), NO_PREDECESSOR, dtype=np.int32)
    tgt = np.zeros(0, dtype=np.int64) if targets is None else np.atleast_1d(np.asarray(targets, dtype=np.int64))
    if weights.size == 0:
        return dist, pred
    w_min, w_max = float(weights.min()), float(weights.max())
    if not w_min > 0.0:
        raise ValueError("dijkstra needs positive edge lengths")
    width = 0.5 * w_min  # a bucket of the queue: half the shortest edge (a margin for rounding)
    # in flight: from the bucket being settled to one edge beyond; a power of two (a mask, not a division)
    n_buckets = 1 << (int(w_max / width) + 2).bit_length()
    _dijkstra_rows(indptr, indices, weights, src, float(limit), tgt, dist, pred, 1.0 / width, n_buckets)
    return dist, pred


# ---------------------------------------------------------------------- feature transform
@njit(cache=True, nogil=True)
def _voronoi_line(f0, f1, coor_other, d):
    """scipy.ndimage's ``_VoronoiFT`` on one line of a 2-D feature field, in place.

    ``f0``/``f1`` are the line's feature rows and columns (``f0 < 0``: no feature yet); ``d`` is
    the axis the line runs along (0: rows vary, 1: columns vary) and ``coor_other`` the line's
    coordinate on the other axis.
    """
    n = f0.shape[0]
    g0 = f0.copy()  # the features as read, before the line is overwritten
    g1 = f1.copy()
    g = np.empty(n, dtype=np.int64)
    l = -1  # scipy's names: l the last kept feature, g their positions
    for ii in range(n):
        if g0[ii] >= 0:
            if d == 0:
                fd = float(g0[ii])
                t = float(g1[ii]) - coor_other
            else:
                fd = float(g1[ii])
                t = float(g0[ii]) - coor_other
            wR = t * t
            while l >= 1:
                idx1 = g[l]
                idx2 = g[l - 1]
                if d == 0:
                    f1d, f2d = float(g0[idx1]), float(g0[idx2])
                    tu, tv = float(g1[idx2]) - coor_other, float(g1[idx1]) - coor_other
                else:
                    f1d, f2d = float(g1[idx1]), float(g1[idx2])
                    tu, tv = float(g0[idx2]) - coor_other, float(g0[idx1]) - coor_other
                a = f1d - f2d
                b = fd - f1d
                c = a + b
                uR = tu * tu
                vR = tv * tv
                if c * vR - b * uR - a * wR - a * b * c <= 0.0:
                    break
                l -= 1
            l += 1
            g[l] = ii
    maxl = l
    if maxl >= 0:
        l = 0
        for ii in range(n):
            k = g[l]
            if d == 0:
                ta, tb = float(g0[k]) - ii, float(g1[k]) - coor_other
            else:
                ta, tb = float(g0[k]) - coor_other, float(g1[k]) - ii
            delta1 = ta * ta + tb * tb
            while l < maxl:
                k = g[l + 1]
                if d == 0:
                    ta, tb = float(g0[k]) - ii, float(g1[k]) - coor_other
                else:
                    ta, tb = float(g0[k]) - coor_other, float(g1[k]) - ii
                delta2 = ta * ta + tb * tb
                if delta1 <= delta2:
                    break
                delta1 = delta2
                l += 1
            k = g[l]
            f0[ii] = g0[k]
            f1[ii] = g1[k]


@njit(cache=True, nogil=True)
def _feature_transform(features):
    h, w = features.shape
    f0 = np.empty((h, w), dtype=np.int32)  # row of each cell's nearest feature cell
    f1 = np.zeros((h, w), dtype=np.int32)  # its column (left 0 where no feature is known yet, as scipy)
    col0 = np.empty(h, dtype=np.int32)
    col1 = np.empty(h, dtype=np.int32)
    for x in range(w):  # along axis 0, one column at a time
        for y in range(h):
            if features[y, x]:
                col0[y] = y
                col1[y] = x
            else:
                col0[y] = -1
                col1[y] = f1[y, x]
        _voronoi_line(col0, col1, float(x), 0)
        for y in range(h):
            f0[y, x] = col0[y]
            f1[y, x] = col1[y]
    for y in range(h):  # then along axis 1, one row at a time
        r0 = f0[y].copy()
        r1 = f1[y].copy()
        _voronoi_line(r0, r1, float(y), 1)
        f0[y] = r0
        f1[y] = r1
    return f0, f1


def feature_transform(features: NDArray[np.bool_]) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
    """Row and column of the nearest ``True`` cell of ``features`` for every cell (exact Euclidean).

    Equal to ``scipy.ndimage.distance_transform_edt(~features, return_distances=False,
    return_indices=True)`` (the same cell where two are equally near).

    Parameters
    ----------
    features
        ``(H, W)`` bool, at least one ``True``.

    Returns
    -------
    iy, ix
        ``(H, W)`` int32 each.
    """
    mask = np.ascontiguousarray(features, dtype=np.bool_)
    if mask.ndim != 2 or not mask.any():
        raise ValueError("feature_transform needs a 2-D mask with at least one feature cell")
    return _feature_transform(mask)


def distance_transform(features: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Distance in cells from every cell centre to the nearest ``True`` cell centre (exact).

    Equal to ``scipy.ndimage.distance_transform_edt(~features)``: ``sqrt(dy^2 + dx^2)`` of the
    offset to the cell of :func:`feature_transform`.
    """
    iy, ix = feature_transform(features)
    h, w = iy.shape
    dy = (iy - np.arange(h, dtype=np.int32)[:, None]).astype(np.float64)
    dx = (ix - np.arange(w, dtype=np.int32)[None, :]).astype(np.float64)
    return np.sqrt(dy * dy + dx * dx)


drop_stale_kernels(__name__)
