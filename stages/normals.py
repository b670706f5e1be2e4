"""The normals stage: any registered estimator, on all points or only the query points."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cmgpipe.core.data import State
from cmgpipe.core.registry import ESTIMATORS, STAGES, parameter_names
from cmgpipe.core.stage import Stage, describe
from cmgpipe.geometry.closest import reference_normals


def build_estimator(method: str, params: dict | None = None, device: str | None = None):
    """Instantiate a registered estimator (bad parameters become a ConfigError); an estimator with a
    ``device`` parameter that ``params`` does not set gets ``device``."""
    params = dict(params or {})
    if device is not None and "device" not in params and "device" in parameter_names(ESTIMATORS.get(method)):
        params["device"] = device
    return ESTIMATORS.build(method, params)


@STAGES.register("normals")
@dataclass(frozen=True)
class EstimateNormals(Stage):
    """Estimate unoriented normals with ``method`` (pca, jet, cmgnet, gt, …) and its ``params``.

    ``queries_only``: estimate only at the cloud's query indices (PCPNet sparse evaluation);
    the other points keep no normal (zeros) and the cloud is not fit for reconstruction.
    """

    method: str = "pca"
    params: dict = field(default_factory=dict)
    queries_only: bool = False
    type_name = "normals"

    def validate(self):
        build_estimator(self.method, self.params)

    def apply(self, state: State) -> State:
        cloud = state.require_cloud()
        est = build_estimator(self.method, self.params, state.device)
        query = cloud.indices if self.queries_only else None
        if getattr(est, "needs_reference", False):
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
