"""Searches on the simulator's grids: shortest paths on the navigation graph, distances to the
nearest wall, and the nearest navigable cell.

- :func:`grid_graph_csr` builds the 8-connected grid graph in compressed sparse row form, rows and
  the columns within a row in increasing order, as ``coo_matrix(...).tocsr()`` stores it.
- :func:`dijkstra` (compiled) gives the distances and predecessors of scipy's (1.15 and later)
  lazy-deletion Dijkstra, and can stop once its targets are settled, which scipy cannot: the movers'
  routes and the tour need a few targets of a graph of up to a million nodes. It is Dijkstra's
  label-setting search with Dial's bucket queue: a ring of buckets narrower than half the shortest
  edge, so the nodes of one bucket cannot relax each other, a bucket is complete when its turn comes,
  and its nodes are settled in any order. ``d(v)`` is the smallest rounded sum ``d(u) + w`` over its
  neighbours (any label-setting order gives the same), and ``v``'s predecessor is, among the
  neighbours attaining it, the one with the smallest ``d(u)`` and then the largest index: the one
  scipy settles first (its queue pops ``(-distance, node)`` pairs, largest first), so the simulated
  paths are those of ``scipy.sparse.csgraph.dijkstra``. A node's distance and predecessor are final
  when it is settled, and so are those of the nodes on its path: stopping once every target is
  settled leaves the targets' distances and paths exactly as a full search gives them.
- :func:`distance_transform` is OpenCV's exact Euclidean distance transform, made float64.
- :func:`nearest_cells` finds the nearest cell of a mask for a few query cells.

References
----------
E. W. Dijkstra, "A note on two problems in connexion with graphs", Numerische Mathematik 1, 1959.
R. B. Dial, "Algorithm 360: shortest-path forest with topological ordering", CACM 12(11), 632-633, 1969.
"""

from __future__ import annotations

import math

import cv2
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


# ---------------------------------------------------------------------- distances and nearest cells
_CV2_EXACT_SQ = float(1 << 22)  # squared distances (cells^2) below this come out of cv2's float32 exactly


def distance_transform(features: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Distance in cells from every cell centre to the nearest ``True`` cell centre (Euclidean).

    OpenCV's exact Euclidean distance transform (``cv2.distanceTransform`` with ``DIST_MASK_PRECISE``,
    the lower-envelope algorithm of Felzenszwalb and Huttenlocher) gives float32 distances. The
    squared distance between cell centres is an integer, so below ``2^11`` cells (squared distance
    ``2^22``, where float32 keeps the square within 0.5 of it) it is rounded back to that integer and
    its square root taken in float64: these distances equal ``scipy.ndimage.distance_transform_edt(~features)``
    bit for bit. Farther ones are cv2's float32 values (relative error below 1e-7).

    Parameters
    ----------
    features
        ``(H, W)`` bool, at least one ``True``.

    Returns
    -------
    ``(H, W)`` float64 distances in cells (0 on the features).

    References
    ----------
    P. F. Felzenszwalb, D. P. Huttenlocher, "Distance transforms of sampled functions",
    Theory of Computing 8, 415-428, 2012.
    """
    mask = np.asarray(features, dtype=np.bool_)
    if mask.ndim != 2 or not mask.any():
        raise ValueError("distance_transform needs a 2-D mask with at least one feature cell")
    src = np.where(mask, 0, 255).astype(np.uint8)  # cv2 measures the distance to the zero pixels
    d32 = cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float64)
    sq = d32 * d32
    return np.where(sq < _CV2_EXACT_SQ, np.sqrt(np.rint(sq)), d32)


def nearest_cells(mask: NDArray[np.bool_], iy: ArrayLike, ix: ArrayLike) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Row and column of the ``True`` cell of ``mask`` nearest to each query cell ``(iy, ix)``.

    Nearest by the Euclidean distance between cell centres; among equally near cells the one with
    the smallest column, then the smallest row (the cell ``scipy.ndimage.distance_transform_edt``'s
    indices give, so the movers' routes are those of a full feature transform). A query on a ``True`` cell is its own answer. The
    search looks at the square window of half-side ``k`` around the query, ``k = 1, 2, 4, ...``, and
    stops at the first window holding a ``True`` cell no farther than ``k``: every cell outside it is
    farther than ``k``.

    Parameters
    ----------
    mask
        ``(H, W)`` bool, at least one ``True``.
    iy, ix
        ``(N,)`` query cells, inside the grid.

    Returns
    -------
    ny, nx
        ``(N,)`` int64 each.
    """
    qy = np.atleast_1d(np.asarray(iy, dtype=np.int64))
    qx = np.atleast_1d(np.asarray(ix, dtype=np.int64))
    if not mask.any():
        raise ValueError("nearest_cells needs a mask with at least one True cell")
    ny, nx = qy.copy(), qx.copy()
    for i in np.flatnonzero(~mask[qy, qx]):
        y, x = int(qy[i]), int(qx[i])
        k = 1
        while True:
            y0, x0 = max(y - k, 0), max(x - k, 0)
            cy, cx = np.nonzero(mask[y0 : y + k + 1, x0 : x + k + 1])
            cy += y0
            cx += x0
            d2 = (cy - y) ** 2 + (cx - x) ** 2
            if d2.size and d2.min() <= k * k:
                j = np.lexsort((cy, cx, d2))[0]  # nearest, then smallest column, then smallest row
                ny[i], nx[i] = cy[j], cx[j]
                break
            k *= 2
    return ny, nx


drop_stale_kernels(__name__)
