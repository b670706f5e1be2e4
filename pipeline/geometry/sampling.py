"""Area-uniform sampling of triangle meshes with exact normals."""

from __future__ import annotations

from typing import Tuple

import numpy as np

from cmgpipe.core.data import Mesh
from cmgpipe.core.errors import ConfigError


def sample_mesh(mesh: Mesh, n: int, rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample ``n`` points uniformly by area with exact face normals.

    Returns:
        points (n, 3) float32, normals (n, 3) float32 (unit face normals), face ids (n,) int64.
    """
    areas = mesh.face_areas
    total = areas.sum()
    if not total > 0:
        raise ConfigError("cannot sample a mesh with zero area")
    fid = rng.choice(len(areas), size=n, p=areas / total)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.c_[1 - s, s * (1 - r2), s * r2]
    v = mesh.vertices.astype(np.float64)[mesh.faces[fid]]  # (n, 3, 3)
    pts = np.einsum("nk,nkd->nd", bary, v)
    return pts.astype(np.float32), mesh.face_normals[fid], fid
