"""Neighbourhoods: k nearest neighbours (Open3D's KD-tree) and PCA normals of neighbourhoods."""

from __future__ import annotations

import numpy as np


def f32_tensor(a: np.ndarray):
    """An Open3D float32 tensor of ``a``. Arrays rebuilt on a buffer of another object (a Dask task's
    arguments) export the format ``=f``, which Open3D refuses: those are copied first."""
    import open3d as o3d

    a = np.ascontiguousarray(a, dtype=np.float32)
    if memoryview(a).format != "f":
        a = a.copy()
    return o3d.core.Tensor(a)


def knn(points: np.ndarray, query_points: np.ndarray, k: int) -> np.ndarray:
    """(Q, k) int64 indices of the k nearest ``points`` of each query (nearest first; a query
    that is in ``points`` finds itself first). Open3D's multithreaded NearestNeighborSearch."""
    import open3d as o3d

    nns = o3d.core.nns.NearestNeighborSearch(f32_tensor(points))
    nns.knn_index()
    idx, _ = nns.knn_search(f32_tensor(query_points), int(k))
    return idx.numpy().astype(np.int64).reshape(len(query_points), k)


def kth_distance(points: np.ndarray, query_points: np.ndarray, k: int) -> np.ndarray:
    """(Q,) float64 distance from each query to its k-th nearest of ``points`` (itself counted when it is
    one of them); Open3D's multithreaded search, float32 arithmetic (relative error ~1e-7)."""
    import open3d as o3d

    nns = o3d.core.nns.NearestNeighborSearch(f32_tensor(points))
    nns.knn_index()
    _, d2 = nns.knn_search(f32_tensor(query_points), int(k))
    return np.sqrt(d2.numpy().astype(np.float64).reshape(len(query_points), k)[:, -1])


def smallest_eigvec(cov: np.ndarray) -> np.ndarray:
    """(M, 3, 3) symmetric matrices → (M, 3) eigenvectors of the smallest eigenvalue."""
    _, vec = np.linalg.eigh(cov)
    return vec[..., :, 0]


def pca_normals_from_neighbors(nbrs: np.ndarray) -> np.ndarray:
    """(M, k, 3) neighbourhoods → (M, 3) float32 PCA normals (smallest covariance eigenvector)."""
    x = nbrs.astype(np.float64) - nbrs.mean(axis=1, keepdims=True)
    cov = np.einsum("mki,mkj->mij", x, x)
    return smallest_eigvec(cov).astype(np.float32)


def edge_rise(points: np.ndarray, normals: np.ndarray, idx: np.ndarray, chunk: int = 65_536) -> np.ndarray:
    """(N, K) how steeply each edge to a neighbour leaves the point's tangent plane,
    |<p_j − p_i, n_i>| / |p_j − p_i|, for (N, K) neighbour indices ``idx`` (sign-free in the normals);
    computed in blocks of ``chunk`` points (temporaries of chunk × K × 3)."""
    out = np.empty(idx.shape, np.float32)
    for s in range(0, len(idx), chunk):
        d = points[idx[s : s + chunk]] - points[s : s + chunk, None, :]
        rise = np.abs(np.sum(d * normals[s : s + chunk, None, :], axis=2))
        out[s : s + chunk] = rise / np.maximum(np.linalg.norm(d, axis=2), 1e-30)
    return out


def tangent_neighbours(points: np.ndarray, normals: np.ndarray, k: int = 16, max_rise: float = 0.5):
    """The k nearest neighbours of each point (self excluded) and a (N, k−1) mask of those that lie near
    its tangent plane (``edge_rise`` < ``max_rise``). The others are across a thin part or a sharp edge,
    where the normals need not agree. → ((N, k−1) int64, (N, k−1) bool)."""
    idx = knn(points, points, min(k, len(points)))[:, 1:]
    return idx, edge_rise(points, normals, idx) < max_rise
