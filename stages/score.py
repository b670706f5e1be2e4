"""Scoring stages: normal accuracy at the query points and surface metrics against the GT mesh.

The definitions are in ``cmgpipe.geometry.metrics`` and in the metric table
(``cmgpipe.core.metric_table``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cmgpipe.core.data import State
from cmgpipe.core.errors import ConfigError, InputError
from cmgpipe.core.registry import STAGES
from cmgpipe.core.stage import Stage
from cmgpipe.geometry.closest import reference_normals
from cmgpipe.geometry.metrics import normal_metrics, surface_metrics, unoriented_angles_deg


def per_point_errors(normals: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(Q,) unoriented angle errors in degrees, NaN where the (Q, 3) reference is unknown."""
    valid = np.isfinite(reference).all(axis=1)
    err = np.full(len(normals), np.nan)
    err[valid] = unoriented_angles_deg(normals[valid], reference[valid])
    return err


@STAGES.register("score_normals")
@dataclass(frozen=True)
class ScoreNormals(Stage):
    """Normal metrics of the current normals at the query points (needs annotated normals or GT).

    Leaves the per-point CND errors in ``state.extras``: ``angle_error_deg`` (Q,) at the points
    ``angle_error_index`` (Q,), for plots.
    """

    type_name = "score_normals"

    def apply(self, state: State) -> State:
        cloud = state.require_cloud()
        if cloud.normals is None:
            raise InputError("score_normals: the cloud has no normals")
        q = cloud.query_indices
        ref = reference_normals(state, cloud.points[q])
        ann = cloud.gt_normals[q] if cloud.gt_normals is not None else None
        if ref is None and ann is None:
            return state
        state = state.with_metrics(**normal_metrics(cloud.normals[q], ann, ref))
        if ref is not None:
            state = state.replace(
                extras={
                    **state.extras,
                    "angle_error_index": q,
                    "angle_error_deg": per_point_errors(cloud.normals[q], ref),
                }
            )
        return state

    def summary(self, state):
        m = state.metrics
        return ", ".join(f"{k} {m[k]:.3f}" for k in ("normal_rmse_deg", "normal_cnd_deg") if k in m)


@STAGES.register("score")
@dataclass(frozen=True)
class ScoreSurface(Stage):
    """Surface metrics of the reconstruction (or the cloud when there is no mesh) vs the GT mesh."""

    samples: int = 100_000
    tau: float = 0.01
    type_name = "score"

    def validate(self):
        if self.samples < 1 or not self.tau > 0:
            raise ConfigError("score: samples >= 1 and tau > 0 required")

    def apply(self, state: State) -> State:
        self.validate()
        if state.gt_mesh is None:
            return state
        target = state.mesh if state.mesh is not None else state.require_cloud().points
        return state.with_metrics(
            **surface_metrics(target, state.gt_mesh, self.samples, self.tau, state.seed)
        )

    def summary(self, state):
        m = state.metrics
        return ", ".join(f"{k} {m[k]:.5f}" for k in ("cd", "smd", "hausdorff", "fscore") if k in m)
