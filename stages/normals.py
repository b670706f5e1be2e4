"""The normals stage: any registered estimator, on all points or only the query points."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from cmgpipe.core.data import State
from cmgpipe.core.registry import STAGES
from cmgpipe.core.stage import Stage, describe
from cmgpipe.geometry.closest import reference_normals
from cmgpipe.stages.providers import build_estimator
from cmgpipe.stages.tiled import tiled_normals

__all__ = ["EstimateNormals", "build_estimator"]


@STAGES.register("normals")
@dataclass(frozen=True)
class EstimateNormals(Stage):
    """Estimate unoriented normals with ``method`` (pca, jet, cmgnet, gt, …) and its ``params``.

    ``queries_only``: estimate only at the cloud's query indices (PCPNet sparse evaluation);
    the other points keep no normal (zeros) and the cloud is not fit for reconstruction.
    ``tile_points``: a larger cloud is processed in tiles of about this many points
    (``cmgpipe.stages.tiled``; the same normals, bounded memory per tile).
    """

    method: str = "pca"
    params: dict = field(default_factory=dict)
    queries_only: bool = False
    tile_points: Optional[int] = None
    type_name = "normals"

    def validate(self):
        build_estimator(self.method, self.params)

    def apply(self, state: State) -> State:
        cloud = state.require_cloud()
        est = build_estimator(self.method, self.params, state.device)
        query = cloud.indices if self.queries_only else None
        if self.tile_points and len(cloud) > self.tile_points and query is None:
            normals = tiled_normals(
                cloud.points, self.method, self.params, self.tile_points, device=state.device
            )
        elif getattr(est, "needs_reference", False):
            normals = est.estimate(cloud.points, query, reference=reference_normals(state))
        else:
            normals = est.estimate(cloud.points, query)
        if query is not None:
            full = np.zeros_like(cloud.points)
            full[query] = normals
            normals = full
        return state.replace(
            cloud=cloud.replace(normals=normals, meta={**cloud.meta, "normals": self.method})
        )

    def summary(self, state):
        return f"{describe(self.method, self.params)} normals for {len(state.cloud)} points"
