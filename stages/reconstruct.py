"""The reconstruct stage: any registered reconstructor (``open3d``, ``meshlab``, …) with its parameters."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cmgpipe.core.data import State
from cmgpipe.core.errors import InputError
from cmgpipe.core.registry import RECONSTRUCTORS, STAGES
from cmgpipe.core.stage import Stage


@STAGES.register("reconstruct")
@dataclass(frozen=True)
class Reconstruct(Stage):
    """Surface from the oriented cloud with ``method`` (``cmgpipe.models.reconstruct``) and its ``params``."""

    method: str = "open3d"
    params: dict = field(default_factory=dict)
    type_name = "reconstruct"

    def validate(self):
        RECONSTRUCTORS.build(self.method, self.params)

    def apply(self, state: State) -> State:
        backend = RECONSTRUCTORS.build(self.method, self.params)
        cloud = state.require_cloud()
        if cloud.normals is None or not np.abs(cloud.normals).sum(axis=1).all():
            raise InputError("reconstruct: every point needs an oriented normal (normals + orient stages)")
        mesh = backend.reconstruct(cloud.points, cloud.normals)
        if len(mesh.faces) == 0:
            raise InputError("reconstruct: Poisson produced an empty mesh")
        return state.replace(mesh=mesh.replace(offset=cloud.offset) if cloud.offset is not None else mesh)

    def summary(self, state):
        m = state.mesh
        return f"{self.method} {self.params or ''}: {len(m.vertices)} vertices, {len(m.faces)} faces"
