"""Geodesic patches: each query's k nearest points in space among those on its own sheet, so a patch
does not reach across to another surface that passes closer than the patch's radius (the far side of
a thin wall or plate, a narrow gap), and is exactly the Euclidean patch everywhere else.

The cloud's neighbour graph joins every point to its ``degree`` nearest (both ways), each edge
weighted by its length. From a query, Dijkstra settles points in order of path length g, up to
``LIMIT`` × the query's Euclidean patch radius; a settled point at Euclidean distance e is on the
query's sheet when g ≤ ``RATIO`` × e + ``SLACK`` × the median edge length (paths across a noisy
sheet are a little longer than the straight line; a point reached only around a rim or an edge is
much farther along the graph than in space). The patch is the k nearest of those, nearest first; a
query with fewer than k of them keeps its Euclidean patch. The search stops as soon as the k
Euclidean nearest are all found on the sheet (the patch is then the Euclidean one), so a cloud of
single sheets costs little more than its Euclidean patches.

The native kernel (``native_kernels.c``, ``cmg_sheet_knn``) runs it; without it, scipy's Dijkstra
gives the same patches, slower.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RATIO = 1.5
SLACK = 2.0
LIMIT = 2.0
CAP = 8192  # at most this many points settled per query
_EPS = 1e-12  # added to edge weights on the scipy path, where a stored 0 (duplicates) reads as no edge


@dataclass(frozen=True)
class NeighbourGraph:
    """A symmetric kNN graph over (N, 3) points in CSR form: ``indptr`` (N+1,), ``indices`` (E,) int64,
    ``weights`` (E,) float32 edge lengths; ``edge`` the median edge length."""

    points: np.ndarray
    indptr: np.ndarray
    indices: np.ndarray
    weights: np.ndarray
    edge: float


def neighbour_graph(points: np.ndarray, tree, degree: int) -> NeighbourGraph:
    """(N, 3) float32 points and their cKDTree → every point joined to its ``degree`` nearest (both ways)."""
    from scipy.sparse import csr_matrix

    n = len(points)
    kk = min(degree + 1, n)
    d, i = tree.query(points, k=kk, workers=-1)
    d, i = np.asarray(d).reshape(n, kk)[:, 1:], np.asarray(i, np.int64).reshape(n, kk)[:, 1:]
    rows = np.repeat(np.arange(n, dtype=np.int64), kk - 1)
    g = csr_matrix((d.ravel().astype(np.float64) + _EPS, (rows, i.ravel())), shape=(n, n))
    g = g.maximum(g.T).tocsr()
    g.sort_indices()
    w = (g.data - _EPS).astype(np.float32)
    return NeighbourGraph(
        points,
        g.indptr.astype(np.int64),
        g.indices.astype(np.int64),
        w,
        float(np.median(w)) if len(w) else 0.0,
    )


def sheet_knn(graph: NeighbourGraph, query: np.ndarray, radius: np.ndarray, k: int, native: bool = True):
    """(Q,) query indices (graph points), (Q,) Euclidean patch radii → ((Q, k) int64 the k nearest
    points on each query's sheet, nearest first (ties by index), (Q,) how many were found (< k: the
    row is undefined past that count))."""
    from cmgpipe.models.cmgnet.native import native_library

    query = np.ascontiguousarray(query, np.int64)
    radius = np.ascontiguousarray(radius, np.float32)
    limit = np.ascontiguousarray(LIMIT * radius, np.float32)
    slack = SLACK * graph.edge
    lib = native_library() if native else None
    if lib is not None:
        import torch

        out = np.zeros((len(query), k), np.int64)
        count = np.zeros(len(query), np.int64)
        pts = np.ascontiguousarray(graph.points, np.float32)
        lib.cmg_sheet_knn(
            pts.ctypes.data,
            graph.indptr.ctypes.data,
            graph.indices.ctypes.data,
            graph.weights.ctypes.data,
            len(pts),
            query.ctypes.data,
            radius.ctypes.data,
            limit.ctypes.data,
            len(query),
            RATIO,
            slack,
            k,
            CAP,
            torch.get_num_threads(),
            out.ctypes.data,
            count.ctypes.data,
        )
        if (count >= 0).all():
            return out, count
    return _sheet_knn_scipy(graph, query, limit, slack, k)


def _sheet_knn_scipy(graph: NeighbourGraph, query, limit, slack: float, k: int):
    """``sheet_knn`` by scipy's Dijkstra, one query at a time on the graph cut to the ball of radius
    ``limit`` around it (a path that leaves the ball is longer than the limit)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra
    from scipy.spatial import cKDTree

    n = len(graph.points)
    g = csr_matrix((graph.weights.astype(np.float64) + _EPS, graph.indices, graph.indptr), shape=(n, n))
    tree = cKDTree(graph.points)
    out = np.zeros((len(query), k), np.int64)
    count = np.zeros(len(query), np.int64)
    for j, (qi, lim) in enumerate(zip(query, limit)):
        ball = np.asarray(tree.query_ball_point(graph.points[qi], float(lim)), np.int64)
        ball = np.union1d(ball, [qi])
        sub = g[ball][:, ball]
        dist = dijkstra(sub, directed=True, indices=int(np.searchsorted(ball, qi)), limit=float(lim))
        reach = np.flatnonzero(dist <= lim)
        cand = ball[reach]
        e = np.sqrt(((graph.points[cand] - graph.points[qi]) ** 2).sum(1, dtype=np.float32))
        on = dist[reach] <= RATIO * e + slack
        cand, e = cand[on], e[on]
        cand = cand[np.lexsort((cand, e))][:k]
        out[j, : len(cand)], count[j] = cand, len(cand)
    return out, count
