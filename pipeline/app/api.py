"""One-call functions for notebooks: the same providers and recipes as the CLI.

import cmgpipe
normals = cmgpipe.estimate_normals(points, method="cmgnet")          # (N, 3) in, (N, 3) out
stray = cmgpipe.find_outliers(points)                                # (N, 3) in, (N,) bool out
state, report = cmgpipe.reconstruct("fandisk", noise=0.006, estimator="jet")
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from cmgpipe.app import recipes
from cmgpipe.core.data import State
from cmgpipe.core.registry import ESTIMATORS, ORIENTERS, OUTLIER_FILTERS
from cmgpipe.core.report import Report
from cmgpipe.geometry.points import check_points


def estimate_normals(
    points,
    method: str = "pca",
    orient: Optional[str] = None,
    viewpoint: Optional[np.ndarray] = None,
    **params,
) -> np.ndarray:
    """Unit normals (N, 3) float32 of ``points`` ((N, 3) array, an ``open3d.geometry.PointCloud`` or a
    cmgpipe ``PointCloud``) with estimator ``method`` and its ``params`` (e.g. ``k=64``, ``views=1``);
    oriented with ``orient`` (e.g. ``"auto"``; ``viewpoint`` (3,) or (N, 3) sensor positions) when given,
    else unoriented."""
    pts = check_points(points, 3)
    normals = ESTIMATORS.build(method, params).estimate(pts)
    if orient is None:
        return normals
    vp = viewpoint if viewpoint is not None else getattr(points, "origin", None)
    return ORIENTERS.build(orient).orient(pts, normals, viewpoint=vp)


def find_outliers(points, method: str = "robust", **params) -> np.ndarray:
    """(N,) bool, True for the points of ``points`` ((N, 3) array, an ``open3d.geometry.PointCloud`` or a
    cmgpipe ``PointCloud``) that the outlier filter ``method`` (``robust``, ``statistical``, ``radius``)
    with its ``params`` flags; ``points[~mask]`` is what the ``outliers`` stage keeps."""
    return np.asarray(OUTLIER_FILTERS.build(method, params).outliers(check_points(points, 1)), bool)


def reconstruct(source: str, **options) -> Tuple[State, Report]:
    """The whole chain of ``cmgpipe reconstruct`` on a built-in shape's name or a file → (final state,
    report). ``options``: those of ``recipes.reconstruct_pipeline`` (``points``, ``noise``, ``scan``,
    ``outlier_filter``, ``estimator``, ``estimator_params``, ``orient``, ``denoise``, ``reconstructor``,
    ``depth``, ``seed``…)."""
    return recipes.reconstruct_pipeline(source, **options).run()
