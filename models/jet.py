"""n-jet fitting normals (Cazals & Pouget 2005), vectorised over points in chunks.

For each query point: take its k nearest neighbours, express them in the neighbourhood's PCA
frame with the query at the origin (coordinates scaled by the neighbourhood radius), fit the
height function w = Σ a_ij u^i v^j (i + j ≤ degree) by least squares, and return the normal of
the fitted surface at the origin, (−a_10, −a_01, 1), rotated back.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from cmgpipe.core.errors import ConfigError
from cmgpipe.core.registry import ESTIMATORS
from cmgpipe.geometry.neighbours import knn
from cmgpipe.geometry.points import check_points, normalize


def monomial_exponents(degree: int) -> np.ndarray:
    """(T, 2) exponents (i, j) with i + j ≤ degree, constant term first, then u, v."""
    return np.array([(d - j, j) for d in range(degree + 1) for j in range(d + 1)], dtype=np.int64)


def jet_normals(nbrs: np.ndarray, degree: int = 2, ridge: float = 1e-6) -> np.ndarray:
    """(M, k, 3) neighbourhoods, query point first → (M, 3) float32 unit normals.

    No Python loop over points: batched PCA (eigh) and batched normal equations (solve).
    """
    x = nbrs.astype(np.float64) - nbrs[:, :1].astype(np.float64)  # query at origin
    r = np.sqrt((x * x).sum(axis=2)).max(axis=1)
    x /= np.maximum(r, 1e-300)[:, None, None]
    xc = x - x.mean(axis=1, keepdims=True)
    _, frame = np.linalg.eigh(xc.transpose(0, 2, 1) @ xc)  # columns: ascending variance
    frame = frame[:, :, ::-1]  # u, v = tangent axes, w = normal axis
    local = x @ frame
    u, v, w = local[..., 0], local[..., 1], local[..., 2]
    exps = monomial_exponents(degree)
    A = np.stack([u**i * v**j for i, j in exps], axis=-1)  # (M, k, T)
    At = A.transpose(0, 2, 1)
    coef = np.linalg.solve(At @ A + ridge * np.eye(len(exps)), At @ w[..., None])[..., 0]
    n_local = np.stack([-coef[:, 1], -coef[:, 2], np.ones(len(coef))], axis=1)
    n = (frame @ n_local[..., None])[..., 0]
    bad = ~np.isfinite(n).all(axis=1) | (r <= 0)
    n[bad] = frame[bad, :, 2]
    return normalize(n).astype(np.float32)


@ESTIMATORS.register("jet")
@dataclass(frozen=True)
class JetEstimator:
    """Jet-fitting estimator. ``degree`` 1–4 (2 by default), ``k`` neighbours (self included)."""

    k: int = 32
    degree: int = 2
    chunk: int = 16384
    name = "jet"

    def __post_init__(self):
        if not 1 <= int(self.degree) <= 4:
            raise ConfigError("jet: degree must be 1..4")
        need = len(monomial_exponents(int(self.degree)))
        if int(self.k) < need:
            raise ConfigError(f"jet: degree {self.degree} needs k >= {need}")

    def support(self) -> int:
        """Neighbours each normal reads (tiled runs size their halo by it)."""
        return int(self.k)

    def estimate(self, points: np.ndarray, query: Optional[np.ndarray] = None) -> np.ndarray:
        """(N, 3) points → (Q, 3) float32 unit normals (unoriented)."""
        pts = check_points(points, int(self.k))
        q = np.arange(len(pts)) if query is None else np.asarray(query, np.int64)
        idx = knn(pts, pts[q], int(self.k))
        out = np.empty((len(q), 3), np.float32)
        for s in range(0, len(q), self.chunk):
            out[s : s + self.chunk] = jet_normals(pts[idx[s : s + self.chunk]], int(self.degree))
        return out
