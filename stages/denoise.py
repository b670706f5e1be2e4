"""Normal-guided denoising: bilateral point filtering (Digne & de Franchis 2017, with a normal-
similarity range kernel), and plain Laplacian smoothing as the baseline it is measured against.

Bilateral step for point p_i with unit normal n_i and its k nearest neighbours p_j:
    h_ij = <n_i, p_j − p_i>                                  (offset to p_i's tangent plane)
    w_ij = exp(−|p_j − p_i|² / 2σ_s²) · exp(−((1 − |<n_i, n_j>|) / (1 − cos σ_n))²)
    p_i ← p_i + (Σ_j w_ij h_ij / Σ_j w_ij) · n_i
The normal kernel stops neighbours across a sharp edge from pulling the point, so edges survive;
Laplacian smoothing moves each point to its neighbours' mean and rounds them off.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from models.base import knn, normalize, pca_normals_from_neighbors
from pipeline.data import State
from pipeline.errors import ConfigError, InputError
from pipeline.registry import STAGES
from pipeline.stage import Stage


def auto_sigma_spatial(points: np.ndarray, idx: np.ndarray) -> float:
    """Default spatial sigma: the median distance to the k-th neighbour, halved (density-adaptive)."""
    far = np.linalg.norm(points[idx[:, -1]] - points, axis=1)
    return float(np.median(far)) / 2.0


def bilateral_step(points: np.ndarray, normals: np.ndarray, idx: np.ndarray, sigma_s: float,
                   sigma_n_deg: float) -> np.ndarray:
    """One bilateral iteration. points, normals (N, 3); idx (N, k) neighbours → new (N, 3) points."""
    d = points[idx] - points[:, None, :]  # (N, k, 3)
    h = np.einsum("nkd,nd->nk", d, normals)
    ws = np.exp(-np.einsum("nkd,nkd->nk", d, d) / (2.0 * sigma_s ** 2))
    cos = np.abs(np.einsum("nkd,nd->nk", normals[idx], normals))
    wn = np.exp(-((1.0 - cos) / (1.0 - np.cos(np.radians(sigma_n_deg)))) ** 2)
    w = ws * wn
    delta = (w * h).sum(1) / np.maximum(w.sum(1), 1e-12)
    return (points + delta[:, None] * normals).astype(np.float32)


def bilateral_filter(points: np.ndarray, normals: np.ndarray, iterations: int = 3, k: int = 32,
                     sigma_spatial: Optional[float] = None, sigma_normal_deg: float = 25.0,
                     reestimate_normals: bool = False, normal_k: int = 32) -> tuple:
    """Bilateral point filtering. points, normals (N, 3) → (points (N, 3), normals (N, 3)).

    ``sigma_spatial`` is absolute (None: density-adaptive); normals may be unoriented.
    """
    p = np.asarray(points, np.float32)
    n = normalize(np.asarray(normals, np.float32))
    for _ in range(int(iterations)):
        idx = knn(p, p, k)
        s = sigma_spatial if sigma_spatial else auto_sigma_spatial(p, idx)
        p = bilateral_step(p, n, idx, s, sigma_normal_deg)
        if reestimate_normals:
            new = pca_normals_from_neighbors(p[knn(p, p, normal_k)])
            n = np.where((np.sum(new * n, axis=1) < 0)[:, None], -new, new)
    return p, n


def laplacian_smooth(points: np.ndarray, iterations: int = 3, k: int = 16, lam: float = 0.5) -> np.ndarray:
    """Move each of (N, 3) points a fraction ``lam`` towards the mean of its k neighbours."""
    p = np.asarray(points, np.float32)
    for _ in range(int(iterations)):
        idx = knn(p, p, k)
        p = ((1 - lam) * p + lam * p[idx].mean(axis=1)).astype(np.float32)
    return p


@dataclass(frozen=True)
class Denoise(Stage):
    """Denoise the cloud. ``method``: bilateral (uses normals) or laplacian (baseline).

    Args:
        sigma_spatial: spatial kernel width as a fraction of the bbox diagonal; None = adaptive.
        sigma_normal_deg: normal kernel width in degrees.
        reestimate_normals: re-estimate PCA normals between iterations (signs kept); on by default
            because it measured better (benchmarks/denoise_quality.py).
    """

    method: str = "bilateral"
    iterations: int = 3
    k: int = 32
    sigma_spatial: Optional[float] = None
    sigma_normal_deg: float = 25.0
    reestimate_normals: bool = True
    lam: float = 0.5
    type_name = "denoise"

    def validate(self):
        if self.method not in ("bilateral", "laplacian"):
            raise ConfigError(f"unknown denoise method {self.method!r}; valid: bilateral, laplacian")
        if int(self.iterations) < 0 or int(self.k) < 2:
            raise ConfigError("denoise: iterations >= 0 and k >= 2 required")

    def apply(self, state: State) -> State:
        self.validate()
        cloud = state.require_cloud()
        if len(cloud) < self.k:
            raise InputError(f"denoise: {len(cloud)} points is fewer than k={self.k}")
        if self.method == "laplacian":
            return state.replace(cloud=cloud.replace(points=laplacian_smooth(cloud.points, self.iterations,
                                                                             self.k, self.lam)))
        if cloud.normals is None:
            raise InputError("denoise bilateral: the cloud has no normals (add a normals stage first)")
        sigma = self.sigma_spatial * state.unit if self.sigma_spatial else None
        p, n = bilateral_filter(cloud.points, cloud.normals, self.iterations, self.k, sigma,
                                self.sigma_normal_deg, self.reestimate_normals)
        return state.replace(cloud=cloud.replace(points=p, normals=n))

    def summary(self, state):
        return f"{self.method}, {self.iterations} iterations"


STAGES.register("denoise")(Denoise)
