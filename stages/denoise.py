"""The denoise stage: any registered denoiser (``bilateral``, ``laplacian``, …) with its parameters."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from cmgpipe.core.data import State
from cmgpipe.core.errors import InputError
from cmgpipe.core.registry import DENOISERS, STAGES
from cmgpipe.core.stage import Stage, describe
from cmgpipe.stages.tiled import tiled_denoise


@STAGES.register("denoise")
@dataclass(frozen=True)
class Denoise(Stage):
    """Denoise the cloud with ``method`` (see ``cmgpipe.models.denoise``) and its ``params``;
    ``tile_points``: a larger cloud is denoised in tiles of about this many points (``stages.tiled``)."""

    method: str = "bilateral"
    params: dict = field(default_factory=dict)
    tile_points: Optional[int] = None
    type_name = "denoise"

    def validate(self):
        DENOISERS.build(self.method, self.params)

    def apply(self, state: State) -> State:
        denoiser = DENOISERS.build(self.method, self.params)
        cloud = state.require_cloud()
        k = getattr(denoiser, "k", 2)
        if len(cloud) < k:
            raise InputError(f"denoise: {len(cloud)} points is fewer than k={k}")
        if denoiser.needs_normals and cloud.normals is None:
            raise InputError(f"denoise {self.method}: the cloud has no normals (add a normals stage first)")
        if self.tile_points and len(cloud) > self.tile_points:
            points, normals = tiled_denoise(
                cloud.points, cloud.normals, self.method, self.params, state.unit, self.tile_points
            )
        else:
            points, normals = denoiser.denoise(cloud.points, cloud.normals, state.unit)
        return state.replace(cloud=cloud.replace(points=points, normals=normals))

    def summary(self, state):
        return describe(self.method, self.params)
