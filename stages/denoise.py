"""The denoise stage: any registered denoiser (``bilateral``, ``laplacian``, …) with its parameters."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from cmgpipe.core.data import State
from cmgpipe.core.errors import ConfigError, InputError
from cmgpipe.core.registry import DENOISERS, STAGES
from cmgpipe.core.stage import Stage, describe
from cmgpipe.geometry.neighbours import cloud_noise_ratio
from cmgpipe.stages.tiled import tiled_denoise

NOISE_K = 32  # neighbourhood of the noise ratio that decides whether to denoise
SKIP_BELOW = 0.1  # benchmarks/select_denoise.py, docs/results.md


@STAGES.register("denoise")
@dataclass(frozen=True)
class Denoise(Stage):
    """Denoise the cloud with ``method`` (see ``cmgpipe.models.denoise``) and its ``params``;
    ``tile_points``: a larger cloud is denoised in tiles of about this many points (``stages.tiled``).

    ``skip_below``: a cloud whose noise ratio (``geometry.neighbours.cloud_noise_ratio``, the median
    over 32-nearest neighbourhoods; recorded as the metric ``noise_ratio``) is below this is left as
    it is: on clean and nearly clean clouds every filter only pulls the points off curved surfaces.
    0 denoises every cloud."""

    method: str = "bilateral"
    params: dict = field(default_factory=dict)
    tile_points: Optional[int] = None
    skip_below: float = SKIP_BELOW
    type_name = "denoise"

    def validate(self):
        DENOISERS.build(self.method, self.params)
        if not self.skip_below >= 0:
            raise ConfigError("denoise: skip_below must be >= 0 (0: denoise every cloud)")

    def apply(self, state: State) -> State:
        denoiser = DENOISERS.build(self.method, self.params)
        cloud = state.require_cloud()
        k = getattr(denoiser, "k", 2)
        if len(cloud) < k:
            raise InputError(f"denoise: {len(cloud)} points is fewer than k={k}")
        if denoiser.needs_normals and cloud.normals is None:
            raise InputError(f"denoise {self.method}: the cloud has no normals (add a normals stage first)")
        ratio = cloud_noise_ratio(cloud.points, NOISE_K)
        state = state.with_metrics(noise_ratio=ratio)
        if ratio < self.skip_below:
            return state
        if self.tile_points and len(cloud) > self.tile_points:
            points, normals = tiled_denoise(
                cloud.points, cloud.normals, self.method, self.params, state.unit, self.tile_points
            )
        else:
            points, normals = denoiser.denoise(cloud.points, cloud.normals, state.unit)
        return state.replace(cloud=cloud.replace(points=points, normals=normals))

    def summary(self, state):
        ratio = state.metrics.get("noise_ratio")
        if ratio is not None and ratio < self.skip_below:
            return f"skipped: noise ratio {ratio:.3g} below {self.skip_below:g}"
        return describe(self.method, self.params) + (
            f" (noise ratio {ratio:.3g})" if ratio is not None else ""
        )
