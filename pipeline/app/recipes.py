"""Ready-made runs: every command and every ``compare`` cell is built from these step lists.

load → [corrupt] → [outliers] → normals → orient → score_normals → [denoise] → reconstruct → score
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import List, Optional, Union

from cmgpipe.core import pcpnet
from cmgpipe.core.composition import Pipeline, Step
from cmgpipe.core.io import is_mesh_file
from cmgpipe.core.stage import stage_from_config as S
from cmgpipe.geometry.shapes import SHAPES

log = logging.getLogger(__name__)


def load_steps(
    source: str,
    points: int = 100_000,
    gt: Optional[str] = None,
    indices: Optional[str] = None,
    noise: float = 0.0,
    density: Optional[str] = None,
    outliers: float = 0.0,
    scan: int = 0,
) -> List[Step]:
    """Load a built-in shape (``source`` names one) or a file, then corrupt it when asked.

    ``scan`` > 0: a simulated laser scan of the shape or mesh from that many scanners instead of area
    samples; ``noise`` is then the range noise (and a third of it the views' misregistration).
    A PCPNet noisy shape (``NAME_noise_white_S.xyz``) is corrupted already: no noise is added to it."""
    if scan:
        where = {"shape": source} if source in SHAPES and not Path(source).exists() else {"path": str(source)}
        steps = [
            (
                "load",
                S(
                    "scan",
                    {
                        **where,
                        "points": points,
                        "views": scan,
                        "range_noise": noise,
                        "misalignment": noise / 3,
                    },
                ),
            )
        ]
        if density or outliers:
            steps.append(("corrupt", S("corrupt", {"density": density, "outliers": outliers})))
        return steps
    if source in SHAPES and not Path(source).exists():
        steps = [("load", S("shape", {"shape": source, "points": points}))]
    else:
        steps = [("load", S("read", {"path": str(source), "gt": gt, "points": points, "indices": indices}))]
        if not is_mesh_file(source) and pcpnet.split_noisy(Path(source).stem):
            if noise or density or outliers:
                log.warning(
                    "%s is a PCPNet noisy shape: it is used as it is, without the corruption asked for",
                    source,
                )
            return steps
    if noise or density or outliers:
        steps.append(("corrupt", S("corrupt", {"noise": noise, "density": density, "outliers": outliers})))
    return steps


def outlier_steps(method: Optional[str] = "robust", params: Optional[dict] = None) -> List[Step]:
    """Remove outliers with the filter ``method`` (None or "none": no step)."""
    if method in (None, "none"):
        return []
    return [("outliers", S("outliers", {"method": method, "params": dict(params or {})}))]


def normal_steps(
    estimator: str = "pca",
    estimator_params: Optional[dict] = None,
    orient: str = "auto",
    orient_params: Optional[dict] = None,
    queries_only: bool = False,
    score: bool = True,
    tile_points: Optional[int] = None,
) -> List[Step]:
    """Estimate normals (in tiles of ``tile_points`` when given), orient them (``orient`` "none" skips
    it), score them against ground truth."""
    params = {"method": estimator, "params": dict(estimator_params or {}), "queries_only": queries_only}
    steps = [("normals", S("normals", {**params, "tile_points": tile_points}))]
    if orient != "none" or orient_params:
        steps.append(("orient", S("orient", {"method": orient, "params": dict(orient_params or {})})))
    if score:
        steps.append(("score_normals", S("score_normals")))
    return steps


def surface_steps(
    denoise: Union[bool, str, None] = True,
    denoise_params: Optional[dict] = None,
    reconstructor: str = "open3d",
    reconstructor_params: Optional[dict] = None,
    samples: int = 100_000,
    tau: float = 0.01,
    max_points: Optional[int] = 2_000_000,
    tile_points: Optional[int] = None,
    denoise_skip_below: Optional[float] = None,
) -> List[Step]:
    """Denoise (a denoiser's name, True for bilateral, False/None to skip; in tiles of ``tile_points``
    when given; clouds whose noise ratio is below ``denoise_skip_below`` are left as they are, None: the
    stage's default gate), reconstruct (clouds above ``max_points`` voxel-downsampled first), score the
    surface against the GT mesh."""
    steps = []
    if denoise:
        method = "bilateral" if denoise is True else denoise
        params = {"method": method, "params": dict(denoise_params or {}), "tile_points": tile_points}
        if denoise_skip_below is not None:
            params["skip_below"] = float(denoise_skip_below)
        steps.append(("denoise", S("denoise", params)))
    steps.append(
        (
            "reconstruct",
            S(
                "reconstruct",
                {
                    "method": reconstructor,
                    "params": dict(reconstructor_params or {}),
                    "max_points": max_points,
                },
            ),
        )
    )
    steps.append(("score", S("score", {"samples": samples, "tau": tau})))
    return steps


def reconstruct_pipeline(
    source: str,
    points: int = 100_000,
    gt: Optional[str] = None,
    noise: float = 0.0,
    density: Optional[str] = None,
    outliers: float = 0.0,
    estimator: str = "pca",
    estimator_params: Optional[dict] = None,
    orient: str = "auto",
    orient_params: Optional[dict] = None,
    denoise: Union[bool, str, None] = True,
    denoise_params: Optional[dict] = None,
    reconstructor: str = "open3d",
    reconstructor_params: Optional[dict] = None,
    depth: Optional[int] = None,
    samples: int = 100_000,
    tau: float = 0.01,
    seed: int = 0,
    scan: int = 0,
    max_points: Optional[int] = 2_000_000,
    tile_points: Optional[int] = None,
    denoise_skip_below: Optional[float] = None,
    outlier_filter: Optional[str] = "robust",
    outlier_params: Optional[dict] = None,
) -> Pipeline:
    """The whole chain of ``cmgpipe reconstruct``: load → [corrupt] → [outliers] → normals → orient →
    score_normals → [denoise] → reconstruct → score. ``source``: a built-in shape's name or a file;
    ``outlier_filter``: the outlier filter's name (None or "none": every point kept); ``depth`` is
    shorthand for the reconstructor's ``depth`` parameter; ``max_points``: Poisson's point budget;
    ``tile_points``: normals and denoising in tiles of about this many points."""
    rparams = {**(reconstructor_params or {}), **({"depth": depth} if depth is not None else {})}
    return Pipeline(
        load_steps(source, points, gt, None, noise, density, outliers, scan)
        + outlier_steps(outlier_filter, outlier_params)
        + normal_steps(estimator, estimator_params, orient, orient_params, tile_points=tile_points)
        + surface_steps(
            denoise,
            denoise_params,
            reconstructor,
            rparams,
            samples,
            tau,
            max_points,
            tile_points,
            denoise_skip_below=denoise_skip_below,
        ),
        seed=seed,
    )


def normals_pipeline(
    source: str,
    estimator: str = "pca",
    estimator_params: Optional[dict] = None,
    orient: str = "none",
    orient_params: Optional[dict] = None,
    indices: Optional[str] = None,
    seed: int = 0,
) -> Pipeline:
    """``cmgpipe normals``: load → normals (at the query points when ``indices`` is given) → [orient]."""
    return Pipeline(
        load_steps(source, indices=indices)
        + normal_steps(
            estimator, estimator_params, orient, orient_params, queries_only=indices is not None, score=False
        ),
        seed=seed,
    )


def score_pipeline(
    result: str, gt: str, samples: int = 100_000, tau: float = 0.01, seed: int = 0
) -> Pipeline:
    """``cmgpipe score``: read a finished mesh or cloud and its GT mesh → surface metrics."""
    return Pipeline(
        [
            ("load", S("read_result", {"path": str(result), "gt": str(gt)})),
            ("score", S("score", {"samples": samples, "tau": tau})),
        ],
        seed=seed,
    )
