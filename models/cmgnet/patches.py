"""Patch extraction for CMG-Net: nearest-first, centred on the query, scaled to the unit ball,
rotated into the PCA frame (spec §1). Batched: one KD-tree query for a whole chunk of queries."""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
import torch


class PatchIndex:
    """A KD-tree (scipy cKDTree, all cores) over one cloud's (N, 3) points, or over the points a
    ``keep`` mask (N,) selects: each query's patch is then the query itself and its nearest kept
    points (``support.py``: wider patches on dense noisy clouds). Its ``support`` attribute, when set,
    names the neighbour ranks a patch spans where they are fewer than the network's (``support.py``:
    narrower patches); None: the network's own. Its ``geodesic`` attribute, when set, is the degree of
    the neighbour graph along which patches are gathered instead (``geodesic.py``: a patch stays on
    its own sheet); 0: Euclidean nearest neighbours.

    scipy rather than Open3D here: it answers CMG-Net's many-neighbour queries faster."""

    def __init__(self, points: np.ndarray, keep: Optional[np.ndarray] = None):
        from scipy.spatial import cKDTree

        self.points = np.ascontiguousarray(points, dtype=np.float32)
        self.support: Optional[int] = None
        self.geodesic = 0
        self._graph = None
        self.kept = None if keep is None else np.flatnonzero(keep)
        tree_points = self.points if self.kept is None else self.points[self.kept]
        self._tree = cKDTree(tree_points, balanced_tree=False, compact_nodes=False)

    def neighbors(self, query: np.ndarray, k: int, euclidean: bool = False) -> np.ndarray:
        """(Q,) query indices → (Q, k) int64 nearest-first neighbour indices (query first);
        ``euclidean``: nearest in space even where patches are gathered geodesically."""
        query = np.asarray(query, np.int64)
        size = len(self.points) if self.kept is None else len(self.kept) + 1
        k = min(int(k), size)
        if self.kept is not None:
            idx = self._kept_neighbors(query, k)
        else:
            _, idx = self._tree.query(self.points[query], k=max(k, 1), workers=-1)
            idx = np.asarray(idx, np.int64).reshape(len(query), -1)[:, :k]
            # a duplicate point may come before the query itself: put the query at rank 0
            idx[:, 0] = query
        return self._geodesic_neighbors(query, idx) if self.geodesic and k > 1 and not euclidean else idx

    def halo_reach(self) -> dict:
        """How far a patch reads beyond its k nearest points, as ``tiling.halo_shortfall``'s ``scale`` and
        ``extra``: geodesic patches search ``geodesic.LIMIT`` × the k-th neighbour distance along a
        graph whose every point's edges must be its untiled ones (its ``geodesic``-th neighbour
        distance more); {} for Euclidean patches."""
        from cmgpipe.geometry.neighbours import kth_distance
        from cmgpipe.models.cmgnet.geodesic import LIMIT

        if not self.geodesic or self.kept is not None or len(self.points) < 2:
            return {}
        k = min(self.geodesic + 1, len(self.points))
        return {"scale": LIMIT, "extra": float(kth_distance(self.points, self.points, k).max()) * (1 + 1e-5)}

    def _geodesic_neighbors(self, query: np.ndarray, euclidean: np.ndarray) -> np.ndarray:
        """The rows of ``euclidean`` (Q, k) restricted to each query's own sheet (``geodesic.py``): the
        query, then its k − 1 nearest points reached along the neighbour graph without a detour.
        Patches from a kept subsample stay Euclidean."""
        from cmgpipe.models.cmgnet.geodesic import neighbour_graph, sheet_knn

        if self.kept is not None:
            return euclidean
        if self._graph is None:
            self._graph = neighbour_graph(self.points, self._tree, self.geodesic)
        k = euclidean.shape[1]
        radius = np.linalg.norm(self.points[euclidean[:, -1]] - self.points[query], axis=1)
        got, count = sheet_knn(self._graph, query, radius, k)
        others = np.take_along_axis(got, np.argsort(got == query[:, None], axis=1, kind="stable"), axis=1)
        full = count >= k  # else fewer than k points on the query's sheet within the limit: Euclidean
        out = euclidean.copy()
        out[full, 1:] = others[full, : k - 1]
        return out

    def _kept_neighbors(self, query: np.ndarray, k: int) -> np.ndarray:
        """The query, then its k − 1 nearest kept points other than itself."""
        out = np.empty((len(query), k), np.int64)
        out[:, 0] = query
        if k > 1:
            _, idx = self._tree.query(self.points[query], k=min(k, len(self.kept)), workers=-1)
            idx = self.kept[np.asarray(idx, np.int64).reshape(len(query), -1)]
            other = idx != query[:, None]  # a kept query is among its own neighbours once
            order = np.argsort(~other, axis=1, kind="stable")
            out[:, 1:] = np.take_along_axis(idx, order, axis=1)[:, : k - 1]
        return out


def support_pca_normals(index: PatchIndex, query: np.ndarray, k: int, chunk: int = 4096) -> np.ndarray:
    """(Q,) query indices → (Q, 3) float32 PCA normals of each query's ``k`` nearest points in
    ``index`` (its kept subsample where it has one; in space, not along the graph): the plane of the
    support a patch of ``k`` neighbour ranks spans, a noise-robust estimate at the network's scale."""
    from cmgpipe.geometry.neighbours import pca_normals_from_neighbors

    q = np.asarray(query, np.int64)
    out = np.empty((len(q), 3), np.float32)
    for s in range(0, len(q), chunk):  # bounded (chunk, k, 3) temporaries
        nb = index.neighbors(q[s : s + chunk], k, euclidean=True)
        out[s : s + chunk] = pca_normals_from_neighbors(index.points[nb])
    return out


def normalize_patches(raw: torch.Tensor, frame: str = "canonical") -> Tuple[torch.Tensor, torch.Tensor]:
    """(B, N, 3) raw neighbourhoods (query first) → (PCA-frame patches (B, N, 3), U (B, 3, 3)).

    Centre on the query, divide by the largest distance (farthest point has norm 1), then P·U with
    U's columns the principal directions by decreasing variance (z ≈ the PCA normal). Each column's
    sign is fixed so the patch's third moment along it is positive, making the frame (and hence
    the prediction) follow any rotation of the input; U may then be a reflection, which is harmless
    because every loss and metric is unoriented and the inverse is always Uᵀ.

    ``frame="official"``: the authors' ``PCATrans`` instead, U the left singular vectors of the
    mean-centred patch (3, N) in float64, with the signs LAPACK gives them (not rotation-equivariant).
    """
    p = raw - raw[:, :1]
    r = p.norm(dim=-1).amax(dim=1).clamp_min(1e-12)
    p = p / r[:, None, None]
    c = p - p.mean(dim=1, keepdim=True)
    if frame == "official":  # in float64, as their data loader gives it: LAPACK's signs depend on it
        u = torch.linalg.svd(c.double().transpose(1, 2), full_matrices=False).U.to(p.dtype)
        return p @ u, u
    cov = c.transpose(1, 2) @ c
    _, u = torch.linalg.eigh(cov.double())
    u = u.flip(-1).to(p.dtype)
    skew = ((c @ u) ** 3).sum(dim=1)  # (B, 3)
    u = u * torch.where(skew < 0, -1.0, 1.0).unsqueeze(1)
    return p @ u, u


def gather_patch_points(index: PatchIndex, query: np.ndarray, ranks: np.ndarray) -> np.ndarray:
    """(Q,) queries → (Q, N, 3) raw neighbourhoods at the given neighbour ``ranks`` (N,), nearest first.

    A cloud with fewer points than the ranks need repeats its farthest neighbour."""
    return select_ranks(index.points, index.neighbors(query, int(np.max(ranks)) + 1), ranks)


def select_ranks(points: np.ndarray, nb: np.ndarray, ranks: np.ndarray) -> np.ndarray:
    """(P, 3) points, (Q, K) nearest-first neighbour indices, (N,) ranks → (Q, N, 3) raw patches
    (ranks past K repeat the farthest neighbour)."""
    return points[nb[:, np.minimum(ranks, nb.shape[1] - 1)]]


def make_patches(
    index: PatchIndex, query: np.ndarray, ranks, frame: str = "canonical"
) -> Tuple[torch.Tensor, torch.Tensor]:
    """PCA-frame patches (Q, N, 3) float32 and U (Q, 3, 3) for (Q,) query indices.

    ``ranks``: (N,) neighbour ranks (``CMGNetConfig.patch_ranks()``), or an int N for the N nearest."""
    ranks = np.arange(ranks) if np.isscalar(ranks) else np.asarray(ranks)
    return normalize_patches(torch.from_numpy(gather_patch_points(index, query, ranks)), frame)
