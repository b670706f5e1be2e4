"""The reconstruct stage: any registered reconstructor (``open3d``, ``meshlab``, …) with its parameters."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from cmgpipe.core.data import State
from cmgpipe.core.errors import ConfigError, InputError
from cmgpipe.core.registry import RECONSTRUCTORS, STAGES
from cmgpipe.core.stage import Stage
from cmgpipe.geometry.neighbours import knn
from cmgpipe.geometry.sampling import voxel_budget

log = logging.getLogger(__name__)


def transfer_colors(points: np.ndarray, colors: np.ndarray, vertices: np.ndarray, k: int = 4) -> np.ndarray:
    """(V, 3) vertex colours: the inverse-distance mean colour of each vertex's ``k`` nearest points."""
    k = min(k, len(points))
    idx = knn(points, vertices, k)
    d = np.linalg.norm(points[idx] - vertices[:, None, :], axis=2)
    w = 1.0 / np.maximum(d, 1e-12)
    return (np.einsum("vk,vkc->vc", w, colors[idx]) / w.sum(1, keepdims=True)).astype(np.float32)


@STAGES.register("reconstruct")
@dataclass(frozen=True)
class Reconstruct(Stage):
    """Surface from the oriented cloud with ``method`` (``cmgpipe.models.reconstruct``) and its ``params``.

    ``max_points``: a larger cloud is voxel-downsampled to about this many points first (each voxel's mean
    point and mean normal; ``geometry.sampling.voxel_budget``), bounding Poisson's time and memory; None
    keeps every point."""

    method: str = "open3d"
    params: dict = field(default_factory=dict)
    max_points: Optional[int] = 2_000_000
    type_name = "reconstruct"

    def validate(self):
        RECONSTRUCTORS.build(self.method, self.params)
        if self.max_points is not None and self.max_points < 1000:
            raise ConfigError("reconstruct: max_points must be at least 1000 (or None for no limit)")

    def apply(self, state: State) -> State:
        backend = RECONSTRUCTORS.build(self.method, self.params)
        cloud = state.require_cloud()
        if cloud.normals is None or not np.abs(cloud.normals).sum(axis=1).all():
            raise InputError("reconstruct: every point needs an oriented normal (normals + orient stages)")
        points, normals = cloud.points, cloud.normals
        if self.max_points is not None and len(points) > self.max_points:
            points, normals = voxel_budget(points, normals, self.max_points)
            log.info("reconstruct: %d points voxel-downsampled to %d", len(cloud), len(points))
        mesh = backend.reconstruct(points, normals)
        if len(mesh.faces) == 0:
            raise InputError("reconstruct: Poisson produced an empty mesh")
        if cloud.colors is not None:
            mesh = mesh.replace(vertex_colors=transfer_colors(cloud.points, cloud.colors, mesh.vertices))
        return state.replace(mesh=mesh.replace(offset=cloud.offset) if cloud.offset is not None else mesh)

    def summary(self, state):
        m = state.mesh
        return f"{self.method} {self.params or ''}: {len(m.vertices)} vertices, {len(m.faces)} faces"
