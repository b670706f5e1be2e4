"""Screened Poisson reconstruction through Open3D or pymeshlab (needs oriented normals)."""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from pipeline.data import Mesh, State
from pipeline.errors import ConfigError, InputError
from pipeline.registry import STAGES
from pipeline.stage import Stage

log = logging.getLogger(__name__)
DEPTH_RANGE = (1, 12)


def poisson_open3d(points: np.ndarray, normals: np.ndarray, depth: int = 8, scale: float = 1.1,
                   linear_fit: bool = False, trim_quantile: float = 0.0) -> Mesh:
    """Open3D screened Poisson. points, normals (N, 3) → Mesh; vertices whose density is below
    the ``trim_quantile`` quantile are removed (0 keeps all)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    pc.normals = o3d.utility.Vector3dVector(normals.astype(np.float64))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pc, depth=int(depth), scale=float(scale), linear_fit=bool(linear_fit), n_threads=-1)
    dens = np.asarray(dens)
    if trim_quantile > 0 and len(dens):
        mesh.remove_vertices_by_mask(dens < np.quantile(dens, trim_quantile))
        mesh.remove_unreferenced_vertices()
    out = Mesh.from_open3d(mesh, reconstructor="open3d", depth=int(depth))
    return out


def poisson_meshlab(points: np.ndarray, normals: np.ndarray, depth: int = 8, scale: float = 1.1,
                    point_weight: float = 4.0) -> Mesh:
    """pymeshlab screened Poisson (``generate_surface_reconstruction_screened_poisson``)."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=points.astype(np.float64), v_normals_matrix=normals.astype(np.float64)))
    ms.generate_surface_reconstruction_screened_poisson(depth=int(depth), scale=float(scale),
                                                        pointweight=float(point_weight), preclean=True)
    m = ms.current_mesh()
    return Mesh(m.vertex_matrix(), m.face_matrix(), meta={"reconstructor": "meshlab", "depth": int(depth)})


@dataclass(frozen=True)
class Reconstruct(Stage):
    """Poisson surface from the oriented cloud. ``reconstructor``: open3d or meshlab."""

    reconstructor: str = "open3d"
    depth: int = 8
    scale: float = 1.1
    linear_fit: bool = False
    trim_quantile: float = 0.0
    point_weight: float = 4.0
    type_name = "reconstruct"

    def validate(self):
        if self.reconstructor not in ("open3d", "meshlab"):
            raise ConfigError(f"unknown reconstructor {self.reconstructor!r}; valid: open3d, meshlab")
        if not DEPTH_RANGE[0] <= int(self.depth) <= DEPTH_RANGE[1]:
            raise ConfigError(f"depth {self.depth} out of range {DEPTH_RANGE[0]}..{DEPTH_RANGE[1]}")
        if not 0 <= self.trim_quantile < 1:
            raise ConfigError("trim_quantile must be in [0, 1)")

    def apply(self, state: State) -> State:
        self.validate()
        cloud = state.require_cloud()
        if cloud.normals is None or not np.abs(cloud.normals).sum(axis=1).all():
            raise InputError("reconstruct: every point needs an oriented normal (normals + orient stages)")
        if self.reconstructor == "open3d":
            mesh = poisson_open3d(cloud.points, cloud.normals, self.depth, self.scale, self.linear_fit,
                                  self.trim_quantile)
        else:
            mesh = poisson_meshlab(cloud.points, cloud.normals, self.depth, self.scale, self.point_weight)
        if len(mesh.faces) == 0:
            raise InputError("reconstruct: Poisson produced an empty mesh")
        return state.replace(mesh=mesh)

    def summary(self, state):
        return f"{self.reconstructor} depth {self.depth}: {len(state.mesh.vertices)} vertices, {len(state.mesh.faces)} faces"


STAGES.register("reconstruct")(Reconstruct)
