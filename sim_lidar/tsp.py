"""Closed travelling-salesman tours over a distance matrix.

- ``M <= 12``: the exact Held-Karp dynamic programme (Held & Karp 1962; Bellman 1962), O(2^M M^2)
  time and O(2^M M) memory.
- ``M > 12``: nearest-neighbour construction from node 0 followed by 2-opt improvement
  (Croes 1958) until no exchange shortens the tour. Deterministic: ties go to the lowest index and
  the first improving exchange of each sweep is the best one for its first edge.

Every tour starts at node 0 and is closed (the edge from the last node back to 0 counts).

References
----------
M. Held and R. M. Karp, "A dynamic programming approach to sequencing problems", J. SIAM 10(1), 1962.
G. A. Croes, "A method for solving traveling-salesman problems", Operations Research 6(6), 1958.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapping.core.errors import ConfigError

EXACT_MAX_NODES = 12


def _check_matrix(D: ArrayLike) -> NDArray[np.float64]:
    d = np.asarray(D, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] != d.shape[1] or d.shape[0] < 1:
        raise ConfigError(f"the TSP distance matrix must be square (M, M) with M >= 1, got shape {d.shape}")
    if not np.isfinite(d).all() or (d < 0).any():
        raise ConfigError(
            "the TSP distance matrix must hold finite, non-negative distances; check for unreachable nodes"
        )
    return d


def tour_length(D: ArrayLike, order: ArrayLike) -> float:
    """Length of the closed tour ``order`` (the edge back to ``order[0]`` included).

    Parameters
    ----------
    D
        ``(M, M)`` distance matrix.
    order
        ``(M,)`` node indices, a permutation.

    Returns
    -------
    The sum of ``D[order[i], order[i + 1]]`` over the closed cycle.
    """
    d = np.asarray(D, dtype=np.float64)
    o = np.asarray(order, dtype=np.int64)
    if o.size <= 1:
        return 0.0
    return float(d[o, np.roll(o, -1)].sum())


def _held_karp(d: NDArray[np.float64]) -> NDArray[np.int64]:
    """Exact tour by Held-Karp: ``C[S, j]`` is the shortest path from 0 through the set S ending at j."""
    m = d.shape[0]
    n = m - 1  # nodes 1..m-1 are the subset bits 0..n-1
    full = 1 << n
    C = np.full((full, n), np.inf)
    parent = np.full((full, n), -1, dtype=np.int64)
    C[1 << np.arange(n), np.arange(n)] = d[0, 1:]
    dd = d[1:, 1:]  # (n, n) distances between non-start nodes
    bits = 1 << np.arange(n)
    for S in range(1, full):
        row = C[S]
        if not np.isfinite(row).any():
            continue
        outside = (S & bits) == 0
        if not outside.any():
            continue
        # extend every end j in S by every k outside S: cost row[j] + dd[j, k]
        cand = row[:, None] + dd  # (j, k)
        best_j = np.argmin(cand, axis=0)
        best = cand[best_j, np.arange(n)]
        for k in np.flatnonzero(outside):
            T = S | (1 << k)
            if best[k] < C[T, k]:
                C[T, k] = best[k]
                parent[T, k] = best_j[k]
    last = C[full - 1] + d[1:, 0]
    j = int(np.argmin(last))
    order = []
    S = full - 1
    while j >= 0:
        order.append(j + 1)
        pj = int(parent[S, j])
        S &= ~(1 << j)
        j = pj
    return np.array([0, *order[::-1]], dtype=np.int64)


def _nearest_neighbour(d: NDArray[np.float64]) -> NDArray[np.int64]:
    m = d.shape[0]
    visited = np.zeros(m, dtype=bool)
    order = [0]
    visited[0] = True
    for _ in range(m - 1):
        row = np.where(visited, np.inf, d[order[-1]])
        nxt = int(np.argmin(row))
        order.append(nxt)
        visited[nxt] = True
    return np.array(order, dtype=np.int64)


def _two_opt(d: NDArray[np.float64], order: NDArray[np.int64]) -> NDArray[np.int64]:
    """2-opt: reverse ``order[i+1..j]`` while it shortens the closed tour."""
    tour = order.copy()
    m = tour.size
    if m < 4:
        return tour
    improved = True
    while improved:
        improved = False
        for i in range(m - 2):
            a, b = tour[i], tour[i + 1]
            j = np.arange(i + 2, m if i > 0 else m - 1)
            c = tour[j]
            e = tour[(j + 1) % m]
            delta = d[a, c] + d[b, e] - d[a, b] - d[c, e]
            k = int(np.argmin(delta))
            if delta[k] < -1e-12 * max(1.0, d[a, b]):
                jj = int(j[k])
                tour[i + 1 : jj + 1] = tour[i + 1 : jj + 1][::-1].copy()
                improved = True
    return tour


def tsp_tour(D: ArrayLike) -> NDArray[np.int64]:
    """A short closed tour through all nodes, starting at node 0.

    Parameters
    ----------
    D
        ``(M, M)`` matrix of non-negative finite distances (need not be symmetric for the exact
        solver; 2-opt assumes symmetry).

    Returns
    -------
    ``(M,)`` int64 permutation with ``order[0] == 0``. Exact (Held-Karp) for ``M <= 12``,
    nearest neighbour + 2-opt above (see the module docstring).

    Raises
    ------
    ConfigError
        For a non-square matrix or infinite/negative entries.
    """
    d = _check_matrix(D)
    m = d.shape[0]
    if m <= 2:
        return np.arange(m, dtype=np.int64)
    if m <= EXACT_MAX_NODES:
        return _held_karp(d)
    return _two_opt(d, _nearest_neighbour(d))
