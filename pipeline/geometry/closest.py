"""Ground-truth reference normals and distances for any (possibly noisy) points.

With a GT mesh: the closest point of the surface (Open3D RaycastingScene), its face normal
(outward for a consistently oriented mesh) and the exact distance. Without a mesh but with a
clean annotated cloud (PCPNet): the nearest clean point and its annotated normal (the paper's CND).
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from cmgpipe.core.data import Mesh, PointCloud, State
from cmgpipe.geometry.neighbours import f32_tensor


def raycasting_scene(mesh: Mesh):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    tm = o3d.t.geometry.TriangleMesh()
    tm.vertex.positions = o3d.core.Tensor(mesh.vertices.astype(np.float32))
    tm.triangle.indices = o3d.core.Tensor(mesh.faces.astype(np.int32))
    scene.add_triangles(tm)
    return scene


def closest_on_mesh(mesh: Mesh, points: np.ndarray, scene=None) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest surface points of (N, 3) ``points`` on ``mesh``.

    Returns:
        distances (N,) float64, face normals at the closest points (N, 3) float32, face ids (N,) int64.
    """

    scene = scene if scene is not None else raycasting_scene(mesh)
    q = f32_tensor(points)
    ans = scene.compute_closest_points(q)
    fid = ans["primitive_ids"].numpy().astype(np.int64)
    closest = ans["points"].numpy().astype(np.float64)
    dist = np.linalg.norm(closest - points.astype(np.float64), axis=1)
    return dist, mesh.face_normals[fid], fid


def nearest_clean(clean: PointCloud, points: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Nearest clean point of each of (N, 3) ``points`` → (distances (N,), indices (N,))."""
    from scipy.spatial import cKDTree

    d, i = cKDTree(clean.points).query(points, k=1, workers=-1)
    return d, i


def reference_normals(state: State, points: Optional[np.ndarray] = None) -> Optional[np.ndarray]:
    """(N, 3) CND reference normals for ``points`` (default: the current cloud), or None if unknown."""
    points = state.require_cloud().points if points is None else points
    if state.gt_mesh is not None:
        return closest_on_mesh(state.gt_mesh, points)[1]
    clean = state.clean
    if clean is not None and clean.gt_normals is not None:
        return clean.gt_normals[nearest_clean(clean, points)[1]]
    return None
