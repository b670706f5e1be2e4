"""Area-uniform sampling of triangle meshes with exact normals."""

from __future__ import annotations

from typing import Optional, Tuple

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


def voxel_budget(points: np.ndarray, normals: np.ndarray, budget: int) -> Tuple[np.ndarray, np.ndarray]:
    """(N, 3) oriented points and normals → at most about ``budget`` of them: one per voxel, the voxel's
    mean point and its normals' mean direction, the voxel edge chosen so that the count comes near the
    budget (three refinements of an area estimate: points on a surface scale as 1 / edge²)."""
    import open3d as o3d

    if len(points) <= budget:
        return points, normals
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    pc.normals = o3d.utility.Vector3dVector(normals.astype(np.float64))
    diag = float(np.linalg.norm(points.max(0).astype(np.float64) - points.min(0)))
    edge = diag / np.sqrt(budget)
    down = pc
    for _ in range(4):
        down = pc.voxel_down_sample(edge)
        if len(down.points) <= budget and len(down.points) > 0.8 * budget:
            break
        edge *= np.sqrt(len(down.points) / budget) * (1.02 if len(down.points) > budget else 1.0)
    if len(down.points) > budget:
        down = pc.voxel_down_sample(edge * np.sqrt(len(down.points) / budget) * 1.05)
    n = np.asarray(down.normals)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return np.asarray(down.points, np.float32), n.astype(np.float32)


DENSITY_VARIANTS = ("stripes", "gradient")


def density_keep_probability(
    points: np.ndarray, kind: str, axis: np.ndarray, low: float = 0.1, stripes: int = 8
) -> np.ndarray:
    """(N, 3) points → (N,) probability of keeping each one, for PCPNet-style density variants along the unit
    ``axis``: ``gradient`` falls linearly from 1 at one end of the cloud's extent to ``low`` at the other;
    ``stripes`` cuts the extent into ``stripes`` equal bands, every second one kept at ``low``."""
    if kind not in DENSITY_VARIANTS:
        raise ConfigError(f"density variant must be one of {', '.join(DENSITY_VARIANTS)}, got {kind!r}")
    if not 0 < low <= 1:
        raise ConfigError(f"low density must be in (0, 1], got {low!r}")
    t = points.astype(np.float64) @ np.asarray(axis, np.float64)
    t = (t - t.min()) / max(float(np.ptp(t)), 1e-300)
    if kind == "gradient":
        return 1.0 - (1.0 - low) * t
    band = np.minimum((t * stripes).astype(np.int64), stripes - 1)
    return np.where(band % 2 == 1, low, 1.0)


def sample_mesh_varying_density(
    mesh: Mesh,
    n: int,
    kind: str,
    rng: np.random.Generator,
    low: float = 0.1,
    stripes: int = 8,
    axis: Optional[np.ndarray] = None,
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` points on ``mesh`` whose density varies along ``axis`` (a random direction when None;
    ``density_keep_probability``): a uniform sample thinned point by point, dense enough that ``n``
    survive, then ``n`` of the survivors.

    Returns:
        points (n, 3) float32, normals (n, 3) float32 (exact face normals), face ids (n,) int64.
    """
    axis = rng.normal(size=3) if axis is None else np.asarray(axis, np.float64)
    axis = axis / np.linalg.norm(axis)
    over = int(3.0 * n / (1.0 + low)) + 16  # 1.5 × what a mean kept share of (1 + low) / 2 needs
    for _ in range(4):
        pts, nrm, fid = sample_mesh(mesh, over, rng)
        keep = np.flatnonzero(rng.random(over) < density_keep_probability(pts, kind, axis, low, stripes))
        if len(keep) >= n:
            keep = np.sort(rng.choice(keep, size=n, replace=False))
            return pts[keep], nrm[keep], fid[keep]
        over *= 2
    raise ConfigError(f"could not draw {n} points at varying density from this mesh")
