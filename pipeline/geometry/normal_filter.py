"""Bilateral filtering of unoriented normals over k-nearest neighbourhoods.

Each normal becomes the normalised weighted sum of its k nearest points' normals (itself included),
each flipped to agree with it (unoriented input), weighted by a spatial Gaussian, exp(−(d / h)²) with h
the point's own distance to its k-th neighbour (so the filter adapts to the local density), times a
range Gaussian in the angle between the two normals, exp(−(θ / θ₀)²): noise-driven scatter among
similar normals averages out, while a neighbour across a sharp edge (θ large) contributes little, so
creases stay sharp. The point-cloud form of bilateral normal filtering for meshes (Zheng et al., TVCG
2011).
"""

from __future__ import annotations

from typing import Callable, Optional

import numpy as np

CHUNK = 65_536  # rows per block: temporaries of CHUNK × k × 3


def filter_pass(
    points: np.ndarray, normals: np.ndarray, rows: np.ndarray, nb: np.ndarray, angle_deg: float
) -> np.ndarray:
    """One pass at ``rows`` (R,) of (N, 3) points: (R, 3) float32 filtered unit normals from the
    normals of their (R, k) nearest-first neighbours ``nb`` (the row itself first). Only the normals
    of ``rows`` and ``nb`` are read. A row whose weighted sum vanishes keeps its normal."""
    out = np.empty((len(rows), 3), np.float32)
    inv_theta = 1.0 / np.radians(angle_deg)
    for s in range(0, len(rows), CHUNK):
        r, j = rows[s : s + CHUNK], nb[s : s + CHUNK]
        d = np.linalg.norm(points[j] - points[r, None], axis=2)
        h = np.maximum(d[:, -1:], 1e-30)
        nj, ni = normals[j], normals[r]
        dot = np.einsum("bkc,bc->bk", nj, ni)
        theta = np.arccos(np.clip(np.abs(dot), 0.0, 1.0))
        w = np.exp(-((d / h) ** 2) - (theta * inv_theta) ** 2) * np.where(dot < 0, -1.0, 1.0)
        m = np.einsum("bk,bkc->bc", w.astype(np.float32), nj)
        norm = np.linalg.norm(m, axis=1, keepdims=True)
        out[s : s + CHUNK] = np.where(norm > 1e-12, m / np.maximum(norm, 1e-30), ni)
    return out


def bilateral_normal_filter(
    points: np.ndarray,
    normals: np.ndarray,
    k: int = 16,
    angle_deg: float = 30.0,
    iterations: int = 1,
    neighbours: Optional[np.ndarray] = None,
) -> np.ndarray:
    """(N, 3) points and unoriented unit normals → (N, 3) float32 filtered unit normals, signs as given.

    ``neighbours``: (N, ≥k) nearest-first neighbour indices when the caller has them (else Open3D's
    kNN). ``iterations`` passes, each over the previous pass's normals."""
    from cmgpipe.geometry.neighbours import knn

    pts = np.asarray(points, np.float32)
    n = np.asarray(normals, np.float32).copy()
    if len(pts) != len(n):
        raise ValueError(f"{len(pts)} points but {len(n)} normals")
    k = int(min(k, len(pts)))
    if k < 2 or iterations < 1:
        return n
    nb = knn(pts, pts, k) if neighbours is None else np.asarray(neighbours)[:, :k]
    rows = np.arange(len(pts))
    for _ in range(iterations):
        n = filter_pass(pts, n, rows, nb, angle_deg)
    return n


def filtered_at(
    points: np.ndarray,
    query: np.ndarray,
    estimate: Callable[[np.ndarray], np.ndarray],
    k: int = 16,
    angle_deg: float = 30.0,
    iterations: int = 1,
    rings: Optional[tuple] = None,
) -> np.ndarray:
    """(Q, 3) filtered normals at ``query`` indices of (N, 3) ``points``, the same as
    ``bilateral_normal_filter`` of every point's normals at those rows, where ``estimate(idx)`` gives
    the unfiltered (len(idx), 3) normals and is asked only for the rows the passes read: the query's
    neighbours, and for each further pass their neighbours (rings grow by up to k per pass).
    ``rings``: ``query_rings(points, query, k, iterations)`` when the caller has it."""
    pts = np.asarray(points, np.float32)
    k = int(min(k, len(pts)))
    query = np.asarray(query, np.int64)
    if k < 2 or iterations < 1:
        return estimate(query)
    rings, tables = rings or query_rings(pts, query, k, iterations)
    normals = np.zeros((len(pts), 3), np.float32)
    normals[rings[-1]] = estimate(rings[-1])
    for i in range(iterations - 1, -1, -1):
        normals[rings[i]] = filter_pass(pts, normals, rings[i], tables[i], angle_deg)
    return normals[query]


def query_rings(points: np.ndarray, query: np.ndarray, k: int, iterations: int):
    """(rings, tables) for ``iterations`` filter passes at ``query`` rows of (N, 3) ``points``: rings[0]
    the unique query rows, rings[i + 1] rings[i] with their k nearest neighbours (tables[i], (len(rings[i]),
    k)). Pass ``iterations − i`` produces rings[i]; the last ring is every row the passes read."""
    from cmgpipe.geometry.neighbours import knn

    rings, tables = [np.unique(np.asarray(query, np.int64))], []
    for _ in range(iterations):
        nb = knn(points, points[rings[-1]], k)
        tables.append(nb)
        rings.append(np.union1d(rings[-1], nb.ravel()))
    return rings, tables


def pass_seconds_per_row(points: np.ndarray, nb: np.ndarray, angle_deg: float = 30.0) -> float:
    """Seconds one filter pass takes per row on this machine now, timed on up to one block of the
    (R, k) neighbour table ``nb`` of (N, 3) ``points`` (the work does not depend on the normals)."""
    import time

    m = int(min(len(nb), CHUNK, max(1024, len(nb) // 16)))
    rows = np.arange(m)
    normals = np.zeros((len(points), 3), np.float32)
    normals[:, 2] = 1.0
    t = time.perf_counter()
    filter_pass(points, normals, rows, np.asarray(nb[:m]), angle_deg)
    return (time.perf_counter() - t) / max(m, 1)
