"""The orient stage: any registered orienter (``auto``, ``mst``, ``viewpoint``, ``oracle``, ``none``, …).

It records ``orientation_uncertainty`` (no ground truth needed) and, with ground truth at hand,
``orientation_error_rate`` and ``orientation_flip_rate`` (sign errors only: normals within 60° of the
reference line); the run's record gets what the orienter decided (``details``: e.g. ``propagate``'s
``coarse_factor``).
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field

from cmgpipe.core.data import State
from cmgpipe.core.errors import InputError
from cmgpipe.core.registry import ORIENTERS, STAGES
from cmgpipe.core.stage import Stage
from cmgpipe.geometry.closest import reference_normals
from cmgpipe.geometry.metrics import orientation_error_rate, orientation_flip_rate, orientation_uncertainty


@STAGES.register("orient")
@dataclass(frozen=True)
class Orient(Stage):
    """Orient the cloud's normals with ``method`` (see ``cmgpipe.models.orient``) and its ``params``;
    the scan's sensor origin, when it has one, is the orienter's viewpoint."""

    method: str = "auto"
    params: dict = field(default_factory=dict)
    type_name = "orient"

    def validate(self):
        ORIENTERS.build(self.method, self.params)

    def apply(self, state: State) -> State:
        orienter = ORIENTERS.build(self.method, self.params)
        cloud = state.require_cloud()
        if cloud.normals is None:
            raise InputError("orient: the cloud has no normals (add a normals stage first)")
        ref = reference_normals(state) if getattr(orienter, "needs_reference", False) else None
        kw = {"reference": ref} if ref is not None else {}
        stats: dict = {}
        if "stats" in inspect.signature(orienter.orient).parameters:
            kw["stats"] = stats
        n = orienter.orient(cloud.points, cloud.normals, viewpoint=cloud.origin, **kw)
        meta = {**cloud.meta, "orient_stats": stats, "oriented": self.method != "none"}  # denoise reads it
        state = state.replace(cloud=cloud.replace(normals=n, meta=meta))
        if len(n) > 1:
            state = state.with_metrics(orientation_uncertainty=orientation_uncertainty(cloud.points, n))
        if self.method != "none":
            ref = ref if ref is not None else reference_normals(state)
            if ref is not None:
                state = state.with_metrics(
                    orientation_error_rate=orientation_error_rate(n, ref),
                    orientation_flip_rate=orientation_flip_rate(n, ref),
                )
        return state

    def details(self, state):
        return dict(state.cloud.meta.get("orient_stats", {}))

    def summary(self, state):
        orienter = ORIENTERS.build(self.method, self.params)
        choice = orienter.choice(state.cloud.origin) if hasattr(orienter, "choice") else self.method
        e, u = state.metrics.get("orientation_error_rate"), state.metrics.get("orientation_uncertainty")
        f = self.details(state).get("coarse_factor", 1)
        return (
            choice
            + (f", signs from 1 in {f} points" if f > 1 else "")
            + (f", {100 * u:.2f}% uncertain" if u is not None else "")
            + (f", {100 * e:.2f}% against ground truth" if e is not None else "")
        )
