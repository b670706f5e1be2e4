"""PCA normals (Hoppe et al. 1992) through Open3D's KD-tree: k nearest or a radius."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from cmgpipe.core.data import bbox_diagonal
from cmgpipe.core.errors import ConfigError
from cmgpipe.core.registry import ESTIMATORS
from cmgpipe.geometry.points import check_points, normalize


@ESTIMATORS.register("pca")
@dataclass(frozen=True)
class PCAEstimator:
    """Smallest-eigenvector normal of the k-nearest (or radius) neighbourhood.

    Args:
        k: neighbourhood size (self included), used when ``radius`` is None; with a radius, the
            maximum number of neighbours (Open3D hybrid search).
        radius: search radius as a fraction of the points' bbox diagonal, or None for pure kNN.
    """

    k: int = 32
    radius: Optional[float] = None
    name = "pca"

    def __post_init__(self):
        if int(self.k) < 3:
            raise ConfigError("pca: k must be at least 3")
        if self.radius is not None and not self.radius > 0:
            raise ConfigError("pca: radius must be positive")

    def support(self) -> int:
        """Neighbours each normal reads (tiled runs size their halo by it)."""
        if self.radius is not None:
            raise ConfigError("pca: a radius neighbourhood cannot run in tiles; give k instead")
        return int(self.k)

    def estimate(self, points: np.ndarray, query: Optional[np.ndarray] = None) -> np.ndarray:
        """(N, 3) points → (Q, 3) float32 unit normals (unoriented)."""
        import open3d as o3d

        pts = check_points(points, int(self.k))
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
        if self.radius is None:
            param = o3d.geometry.KDTreeSearchParamKNN(int(self.k))
        else:
            param = o3d.geometry.KDTreeSearchParamHybrid(float(self.radius) * bbox_diagonal(pts), int(self.k))
        pc.estimate_normals(param, fast_normal_computation=False)
        n = np.asarray(pc.normals, dtype=np.float32)
        n = n if query is None else n[query]
        return normalize(n).astype(np.float32)
