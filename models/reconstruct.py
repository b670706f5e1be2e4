"""Reconstructors: screened Poisson through Open3D or pymeshlab (both need oriented normals)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cmgpipe.core.data import Mesh
from cmgpipe.core.errors import ConfigError
from cmgpipe.core.registry import RECONSTRUCTORS

DEPTH_RANGE = (1, 12)


def poisson_open3d(
    points: np.ndarray,
    normals: np.ndarray,
    depth: int = 8,
    scale: float = 1.1,
    linear_fit: bool = False,
    trim_quantile: float = 0.0,
    threads: int = 1,
) -> Mesh:
    """Open3D screened Poisson. points, normals (N, 3) → Mesh; vertices whose density is below
    the ``trim_quantile`` quantile are removed (0 keeps all). ``threads`` 1 gives the same mesh on
    every run; more threads (-1: all) sum in a varying order, so the mesh varies in its last digits."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    pc.normals = o3d.utility.Vector3dVector(normals.astype(np.float64))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pc, depth=int(depth), scale=float(scale), linear_fit=bool(linear_fit), n_threads=int(threads)
        )
    dens = np.asarray(dens)
    if trim_quantile > 0 and len(dens):
        mesh.remove_vertices_by_mask(dens < np.quantile(dens, trim_quantile))
        mesh.remove_unreferenced_vertices()
    return Mesh.from_open3d(mesh, reconstructor="open3d", depth=int(depth))


def poisson_meshlab(
    points: np.ndarray, normals: np.ndarray, depth: int = 8, scale: float = 1.1, point_weight: float = 4.0
) -> Mesh:
    """pymeshlab screened Poisson (``generate_surface_reconstruction_screened_poisson``)."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(
        pymeshlab.Mesh(vertex_matrix=points.astype(np.float64), v_normals_matrix=normals.astype(np.float64))
    )
    ms.generate_surface_reconstruction_screened_poisson(
        depth=int(depth), scale=float(scale), pointweight=float(point_weight), preclean=True
    )
    m = ms.current_mesh()
    return Mesh(m.vertex_matrix(), m.face_matrix(), meta={"reconstructor": "meshlab", "depth": int(depth)})


def _check_common(name: str, depth: int, scale: float) -> None:
    if not DEPTH_RANGE[0] <= depth <= DEPTH_RANGE[1]:
        raise ConfigError(f"{name}: depth {depth} out of range {DEPTH_RANGE[0]}..{DEPTH_RANGE[1]}")
    if not scale >= 1.0:
        raise ConfigError(f"{name}: scale must be >= 1 (the octree's size relative to the cloud's box)")


@RECONSTRUCTORS.register("open3d")
@dataclass(frozen=True)
class Open3DPoisson:
    """Open3D screened Poisson; ``trim_quantile`` removes the lowest-density vertices (0 keeps all).

    ``threads``: 1 (default) is deterministic; -1 uses every core, and the mesh then varies slightly
    from run to run."""

    depth: int = 8
    scale: float = 1.1
    linear_fit: bool = False
    trim_quantile: float = 0.0
    threads: int = 1

    def __post_init__(self):
        _check_common("open3d", self.depth, self.scale)
        if not 0 <= self.trim_quantile < 1:
            raise ConfigError("open3d: trim_quantile must be in [0, 1)")
        if self.threads == 0 or self.threads < -1:
            raise ConfigError("open3d: threads must be -1 (all cores) or a count >= 1")

    def reconstruct(self, points, normals) -> Mesh:
        return poisson_open3d(
            points, normals, self.depth, self.scale, self.linear_fit, self.trim_quantile, self.threads
        )


@RECONSTRUCTORS.register("meshlab")
@dataclass(frozen=True)
class MeshlabPoisson:
    """pymeshlab screened Poisson; ``point_weight`` is the screening weight (interpolation vs smoothness)."""

    depth: int = 8
    scale: float = 1.1
    point_weight: float = 4.0

    def __post_init__(self):
        _check_common("meshlab", self.depth, self.scale)
        if not self.point_weight >= 0:
            raise ConfigError("meshlab: point_weight must be >= 0")

    def reconstruct(self, points, normals) -> Mesh:
        return poisson_meshlab(points, normals, self.depth, self.scale, self.point_weight)
