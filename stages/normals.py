"""The normals stage: any registered estimator, on all points or only the query points."""

from __future__ import annotations

import inspect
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
    The run's record gets what the estimator measured and decided (``details``: e.g. CMG-Net's
    ``normal_filter``, ``filter_noise_ratio``, ``support_scale``, ``network_fraction``; with tiles,
    ``tiles``, ``reruns`` and ``halo``).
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
        stats: dict = {}
        if self.tile_points and len(cloud) > self.tile_points and query is None:
            normals = tiled_normals(
                cloud.points, self.method, self.params, self.tile_points, device=state.device, stats=stats
            )
        elif getattr(est, "needs_reference", False):
            normals = est.estimate(cloud.points, query, reference=reference_normals(state))
        elif "stats" in inspect.signature(est.estimate).parameters:
            normals = est.estimate(cloud.points, query, stats=stats)
        else:
            normals = est.estimate(cloud.points, query)
        if query is not None:
            full = np.zeros_like(cloud.points)
            full[query] = normals
            normals = full
        meta = {k: v for k, v in cloud.meta.items() if k != "oriented"}  # new normals: not oriented yet
        meta.update(normals=self.method, normals_stats=stats)
        return state.replace(cloud=cloud.replace(normals=normals, meta=meta))

    def details(self, state):
        return dict(state.cloud.meta.get("normals_stats", {}))

    def summary(self, state):
        line = f"{describe(self.method, self.params)} normals for {len(state.cloud)} points"
        facts = _facts(self.details(state))
        return f"{line} ({facts})" if facts else line


def _facts(stats: dict) -> str:
    """The estimator's decisions in words, e.g. ``"normal filter on (k 16 ×1, noise ratio R), network on F
    %"``."""
    out = []
    if stats.get("pre_denoise"):
        ratio = stats.get("pre_denoise_noise_ratio")
        out.append(
            "points denoised before the network"
            + (f" (noise ratio {ratio:.3g})" if ratio is not None else "")
        )
    if "normal_filter" in stats:
        ratio = stats.get("filter_noise_ratio")
        said = (
            [f"k {stats['normal_filter_k']} ×{stats['normal_filter_passes']}"]
            if "normal_filter_k" in stats
            else []
        )
        said += [f"noise ratio {ratio:.3g}"] if ratio is not None else []
        measured = f" ({', '.join(said)})" if said else ""
        out.append(f"normal filter {'on' if stats['normal_filter'] else 'off'}{measured}")
    if stats.get("support_scale", 1) != 1:
        out.append(f"support ×{stats['support_scale']:.3g}")
    if "network_fraction" in stats and stats["network_fraction"] < 1:
        out.append(f"network on {100 * stats['network_fraction']:.1f} % of the points")
    if stats.get("seed_kept"):
        out.append(
            f"{stats['seed_kept']} points to refine took a seed's normal whose plane fits them cleanly"
        )
    plane = stats.get("support_plane", 0)
    if plane:
        out.append(
            f"{plane} points to refine took their patch support's plane, {stats.get('seed_picked', 0)} "
            "a seed's normal"
        )
    if stats.get("refine_skipped"):
        out.append(
            f"time budget: {stats['refine_skipped']} points to refine not reached"
            + ("" if plane else f", {stats.get('seed_picked', 0)} of them took a seed's normal")
        )
    if stats.get("tiles"):
        out.append(f"{stats['tiles']} tiles")
    return ", ".join(out)
