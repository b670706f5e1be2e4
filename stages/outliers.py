"""The outliers stage: remove the points a registered outlier filter (``robust``, …) flags."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from cmgpipe.core.data import State
from cmgpipe.core.errors import InputError
from cmgpipe.core.registry import OUTLIER_FILTERS, STAGES
from cmgpipe.core.stage import Stage, describe

log = logging.getLogger(__name__)
MAX_SHARE = 0.5  # a filter that would remove more than this share of the cloud is refused


@STAGES.register("outliers")
@dataclass(frozen=True)
class RemoveOutliers(Stage):
    """Remove the points the outlier filter ``method`` (see ``cmgpipe.models.outliers``) flags, with its
    ``params``; records ``outliers_removed`` (how many) and ``outlier_share`` (their share of the cloud).
    A filter that flags more than half of the cloud is an input error (the cloud is not a sampled surface,
    or the filter's parameters do not fit it), never a silent loss of the scan."""

    method: str = "robust"
    params: dict = field(default_factory=dict)
    type_name = "outliers"

    def validate(self):
        OUTLIER_FILTERS.build(self.method, self.params)

    def apply(self, state: State) -> State:
        flt = OUTLIER_FILTERS.build(self.method, self.params)
        cloud = state.require_cloud()
        out = np.asarray(flt.outliers(cloud.points), bool)
        share = float(out.mean()) if len(out) else 0.0
        if share > MAX_SHARE:
            raise InputError(
                f"outliers {self.method}: {out.sum()} of {len(out)} points flagged ({share:.0%}); the cloud "
                "does not look like a sampled surface (--outlier-filter none keeps every point)"
            )
        state = state.with_metrics(outliers_removed=int(out.sum()), outlier_share=share)
        if not out.any():
            return state
        log.info("outliers %s: %d of %d points removed", self.method, out.sum(), len(out))
        return state.replace(cloud=cloud.subset(~out))

    def summary(self, state):
        removed = state.metrics.get("outliers_removed")
        text = describe(self.method, self.params)
        return text if removed is None else f"{text}: {removed} removed"
