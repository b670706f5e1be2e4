"""Ready-made pipelines (what the CLI's ``reconstruct`` and ``normals`` commands run)."""
from __future__ import annotations

from typing import Optional

from pipeline.composition import Pipeline
from pipeline.stage import stage_from_config


def reconstruct_pipeline(input_path: Optional[str] = None, shape: Optional[str] = None, points: int = 100_000,
                         noise: float = 0.0, gt: Optional[str] = None, normals: str = "pca",
                         normal_params: Optional[dict] = None, orient: Optional[str] = None,
                         denoise: bool = True, reconstructor: str = "open3d", depth: int = 8,
                         trim_quantile: float = 0.0, seed: int = 0, density: Optional[str] = None,
                         outliers: float = 0.0) -> Pipeline:
    """load → corrupt → normals → orient → score_normals → denoise → reconstruct → score.

    ``orient`` None (``auto``) picks ``viewpoint`` when the scan carries a sensor origin, else ``mst``.
    """
    steps = []
    if shape is not None:
        steps.append(("load", stage_from_config("shape", {"shape": shape, "points": points})))
    else:
        steps.append(("load", stage_from_config("read", {"path": str(input_path), "gt": gt, "points": points})))
    if noise or density or outliers:
        steps.append(("corrupt", stage_from_config("corrupt", {"noise": noise, "density": density,
                                                               "outliers": outliers})))
    steps.append(("normals", stage_from_config("normals", {"method": normals, "params": dict(normal_params or {})})))
    orient = orient or "auto"
    steps.append(("orient", stage_from_config("orient", {"method": orient})))
    steps.append(("score_normals", stage_from_config("score_normals")))
    if denoise:
        steps.append(("denoise", stage_from_config("denoise")))
    steps.append(("reconstruct", stage_from_config("reconstruct", {"reconstructor": reconstructor, "depth": depth,
                                                                   "trim_quantile": trim_quantile})))
    steps.append(("score", stage_from_config("score")))
    return Pipeline(steps, seed=seed)
