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
SKIP_BELOW = 0.01  # benchmarks/select_denoise.py, docs/results.md
SHOWN = ("fit", "k", "iterations")  # the denoiser's settings every summary names, set or not
FOR_NORMALS = {  # bilateral settings per normals estimator, under the user's params (docs/results.md)
    "cmgnet": {"k": 64, "iterations": 2},
}


@STAGES.register("denoise")
@dataclass(frozen=True)
class Denoise(Stage):
    """Denoise the cloud with ``method`` (see ``cmgpipe.models.denoise``) and its ``params``;
    ``tile_points``: a larger cloud is denoised in tiles of about this many points (``stages.tiled``).

    ``skip_below``: a cloud whose noise ratio (``geometry.neighbours.cloud_noise_ratio``, the median
    over 32-nearest neighbourhoods; recorded as the metric ``noise_ratio``) is below this is left as
    it is: on clean and nearly clean clouds every filter only pulls the points off curved surfaces.
    0 denoises every cloud. The bilateral filter takes the settings ``FOR_NORMALS`` names for the
    estimator that gave the cloud its normals (the normals stage records it), ``oriented`` when an orient
    stage has oriented them (so the two sides of a thin wall stay apart), then ``params``."""

    method: str = "bilateral"
    params: dict = field(default_factory=dict)
    tile_points: Optional[int] = None
    skip_below: float = SKIP_BELOW
    type_name = "denoise"

    def validate(self):
        DENOISERS.build(self.method, self.params)
        if not self.skip_below >= 0:
            raise ConfigError("denoise: skip_below must be >= 0 (0: denoise every cloud)")

    def effective_params(self, state: State) -> dict:
        """``params`` over the settings for the cloud's normals estimator (``FOR_NORMALS``) and, after an
        orient stage, ``oriented``; a cloud smaller than the denoiser's k gets k = its size (every point a
        neighbour)."""
        cloud = state.cloud
        own = {}
        if cloud is not None and self.method == "bilateral":
            own = {**FOR_NORMALS.get(cloud.meta.get("normals"), {})}
            if cloud.meta.get("oriented"):  # an orient stage ran: opposite normals are not alike
                own["oriented"] = True
        params = {**own, **self.params}
        k = getattr(DENOISERS.build(self.method, params), "k", 0)
        if cloud is not None and 3 <= len(cloud) < k:
            params["k"] = len(cloud)
        return params

    def _denoiser(self, state: State):
        """(``effective_params``, the denoiser built from them)."""
        params = self.effective_params(state)
        return params, DENOISERS.build(self.method, params)

    def apply(self, state: State) -> State:
        cloud = state.require_cloud()
        if len(cloud) < 3:
            raise InputError(f"denoise: {len(cloud)} points is too few to denoise")
        params, denoiser = self._denoiser(state)
        if denoiser.needs_normals and cloud.normals is None:
            raise InputError(f"denoise {self.method}: the cloud has no normals (add a normals stage first)")
        ratio = cloud_noise_ratio(cloud.points, NOISE_K)
        state = state.with_metrics(noise_ratio=ratio)
        if ratio < self.skip_below:
            return state
        if self.tile_points and len(cloud) > self.tile_points:
            points, normals = tiled_denoise(
                cloud.points, cloud.normals, self.method, params, state.unit, self.tile_points
            )
        else:
            points, normals = denoiser.denoise(cloud.points, cloud.normals, state.unit)
        return state.replace(cloud=cloud.replace(points=points, normals=normals))

    def summary(self, state):
        ratio = state.metrics.get("noise_ratio")
        if ratio is not None and ratio < self.skip_below:
            return f"skipped: noise ratio {ratio:.3g} below {self.skip_below:g}"
        params, denoiser = self._denoiser(state)
        shown = {f: getattr(denoiser, f) for f in SHOWN if hasattr(denoiser, f)}
        return describe(self.method, {**shown, **params}) + (
            f" (noise ratio {ratio:.3g})" if ratio is not None else ""
        )
