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


class KnnIndex:
    """One Open3D search index over (N, 3) ``points``, queried as often as needed (no rebuild per query).
    Open3D's multithreaded NearestNeighborSearch, float32 arithmetic (distances to ~1e-7 relative)."""

    def __init__(self, points: np.ndarray):
        import open3d as o3d

        self._nns = o3d.core.nns.NearestNeighborSearch(f32_tensor(points))
        self._nns.knn_index()

    def _search(self, query_points: np.ndarray, k: int):
        return self._nns.knn_search(f32_tensor(query_points), int(k))

    def indices(self, query_points: np.ndarray, k: int) -> np.ndarray:
        """(Q, 3) → (Q, k) int64 indices, nearest first (a query that is a point finds itself first)."""
        idx, _ = self._search(query_points, k)
        return idx.numpy().astype(np.int64).reshape(len(query_points), k)

    def query(self, query_points: np.ndarray, k: int) -> tuple:
        """(Q, 3) → ((Q, k) int64 indices, (Q, k) float64 distances), nearest first."""
        idx, d2 = self._search(query_points, k)
        q = len(query_points)
        return (
            idx.numpy().astype(np.int64).reshape(q, k),
            np.sqrt(d2.numpy().astype(np.float64).reshape(q, k)),
        )


def knn(points: np.ndarray, query_points: np.ndarray, k: int) -> np.ndarray:
    """(Q, k) int64 indices of the k nearest ``points`` of each query (nearest first; a query
    that is in ``points`` finds itself first); one ``KnnIndex`` built for the call."""
    return KnnIndex(points).indices(query_points, k)


def kth_distance(points: np.ndarray, query_points: np.ndarray, k: int) -> np.ndarray:
    """(Q,) float64 distance from each query to its k-th nearest of ``points`` (itself counted when it is
    one of them); one ``KnnIndex`` built for the call."""
    return KnnIndex(points).query(query_points, k)[1][:, -1]


def smallest_eigvec(cov: np.ndarray) -> np.ndarray:
    """(M, 3, 3) symmetric matrices → (M, 3) eigenvectors of the smallest eigenvalue."""
    _, vec = np.linalg.eigh(cov)
    return vec[..., :, 0]


NOISE_SAMPLE = 2000  # neighbourhoods measured per cloud


def noise_ratio(points: np.ndarray, nb: np.ndarray) -> np.ndarray:
    """(P, 3) points, (Q, K) neighbour indices → (Q,) λ3 / (λ1 + λ2 − 2λ3) of each neighbourhood's
    covariance (λ1 ≥ λ2 ≥ λ3): 0 on a plane, 2σ²/r² on a plane with noise σ in a patch of radius r
    (both tangent variances are r²/4 + σ², the normal one σ²), infinite for an isotropic ball."""
    p = points[nb].astype(np.float64)
    c = p - p.mean(axis=1, keepdims=True)
    cov = np.einsum("qki,qkj->qij", c, c) / nb.shape[1]
    return eigen_noise_ratio(np.linalg.eigvalsh(cov))


def eigen_noise_ratio(ev: np.ndarray) -> np.ndarray:
    """(Q, 3) ascending covariance eigenvalues → (Q,) λ3 / (λ1 + λ2 − 2λ3) (``noise_ratio``; inf where the
    neighbourhood has no spread)."""
    spread = ev[:, 1] + ev[:, 2] - 2 * ev[:, 0]
    return np.where(spread > 1e-12 * ev[:, 2], ev[:, 0] / np.maximum(spread, 1e-300), np.inf)


def cloud_noise_ratio(
    points: np.ndarray, k: int = 32, sample: int = NOISE_SAMPLE, seed: int = 0, max_points: int = 2_000_000
) -> float:
    """Median ``noise_ratio`` of the k-nearest neighbourhoods of ``sample`` random points of a (N, 3)
    cloud: how noisy the cloud is for the size of its k-neighbourhoods, with no ground truth (a few
    thousandths on clean sampled surfaces, where curvature alone bends a neighbourhood; 2σ²/r² on a
    plane with noise σ). A cloud of more than ``max_points`` (a memmap, say) is measured on a random
    ``max_points`` of it, the ratio scaled back by N / max_points (r² grows as the density falls)."""
    rng = np.random.default_rng(seed)
    n, factor = len(points), 1.0
    if n > max_points:
        points = np.asarray(points[np.sort(rng.choice(n, size=max_points, replace=False))], np.float32)
        factor, n = n / max_points, max_points
    k = min(k, n)
    return factor * sampled_noise_ratio(points, lambda pick: knn(points, points[pick], k), sample, rng)


def sampled_noise_ratio(points: np.ndarray, neighbours, sample: int, rng: np.random.Generator) -> float:
    """Median ``noise_ratio`` over ``sample`` random points of (N, 3) ``points``; ``neighbours(pick)``
    gives the (Q, K) neighbour indices of the picked rows."""
    n = len(points)
    pick = rng.choice(n, size=min(sample, n), replace=False)
    return float(np.median(noise_ratio(points, neighbours(pick))))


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
