"""The normal-estimator protocol and shared array helpers."""
from __future__ import annotations

from typing import Optional, Protocol

import numpy as np

from pipeline.errors import InputError


class NormalEstimator(Protocol):
    """points (N, 3) float32 → unit normals (Q, 3) float32 at ``query`` (all points when None).

    Normals are unoriented: the sign is arbitrary.
    """

    name: str

    def estimate(self, points: np.ndarray, query: Optional[np.ndarray] = None) -> np.ndarray: ...


def check_points(points: np.ndarray, k: int = 3, what: str = "points") -> np.ndarray:
    """Validate (N, 3) finite, non-degenerate points with at least ``k`` of them; return float32."""
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"{what} must have shape (N, 3), got {pts.shape}")
    if len(pts) == 0:
        raise InputError(f"{what}: the cloud is empty")
    if not np.isfinite(pts).all():
        raise InputError(f"{what}: NaN/Inf coordinates")
    if len(pts) < k:
        raise InputError(f"{what}: {len(pts)} points is fewer than the neighbourhood size k={k}")
    c = pts.astype(np.float64) - pts.mean(0)
    sv = np.linalg.svd(c[:: max(1, len(c) // 20000)], compute_uv=False)
    if sv[0] <= 1e-12 * max(1.0, np.abs(pts).max()):
        raise InputError(f"{what}: degenerate input, all points are equal")
    if sv[1] <= 1e-9 * sv[0]:
        raise InputError(f"{what}: degenerate input, the points are collinear (no surface normal)")
    return pts


def normalize(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Row-normalise (..., 3) vectors; zero rows stay zero."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, eps)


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
