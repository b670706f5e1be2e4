"""Neighbourhoods: k nearest neighbours (Open3D's KD-tree) and PCA normals of neighbourhoods."""

from __future__ import annotations

import numpy as np


def knn(points: np.ndarray, query_points: np.ndarray, k: int) -> np.ndarray:
    """(Q, k) int64 indices of the k nearest ``points`` of each query (nearest first; a query
    that is in ``points`` finds itself first). Open3D's multithreaded NearestNeighborSearch."""
    import open3d as o3d

    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.ascontiguousarray(points, np.float32)))
    nns.knn_index()
    idx, _ = nns.knn_search(o3d.core.Tensor(np.ascontiguousarray(query_points, np.float32)), int(k))
    return idx.numpy().astype(np.int64).reshape(len(query_points), k)


def smallest_eigvec(cov: np.ndarray) -> np.ndarray:
    """(M, 3, 3) symmetric matrices → (M, 3) eigenvectors of the smallest eigenvalue."""
    _, vec = np.linalg.eigh(cov)
    return vec[..., :, 0]


def pca_normals_from_neighbors(nbrs: np.ndarray) -> np.ndarray:
    """(M, k, 3) neighbourhoods → (M, 3) float32 PCA normals (smallest covariance eigenvector)."""
    x = nbrs.astype(np.float64) - nbrs.mean(axis=1, keepdims=True)
    cov = np.einsum("mki,mkj->mij", x, x)
    return smallest_eigvec(cov).astype(np.float32)
