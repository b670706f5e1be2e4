"""Corruptions: Gaussian noise, PCPNet-style density variation (stripes, gradient), outliers.

All lengths are fractions of the clean shape's bbox diagonal (``State.unit``). PCPNet's noise
levels are 0.00125, 0.006 and 0.012.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from cmgpipe.core.data import PointCloud, State, rng_for
from cmgpipe.core.errors import ConfigError
from cmgpipe.core.registry import STAGES
from cmgpipe.core.stage import Stage


def gaussian_noise(points: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) points plus isotropic Gaussian noise of standard deviation ``sigma`` (absolute)."""
    return (points + rng.normal(0.0, sigma, size=points.shape)).astype(np.float32)


def density_mask(
    points: np.ndarray,
    mode: str,
    rng: np.random.Generator,
    keep: float = 0.25,
    stripes: int = 6,
    axis: int = 0,
) -> np.ndarray:
    """(N,) bool mask of kept points for PCPNet-like density variation.

    ``stripes``: alternate bands along ``axis`` keep only a fraction ``keep`` of their points.
    ``gradient``: the keep probability falls linearly from 1 to ``keep`` along ``axis``.
    """
    x = points[:, axis].astype(np.float64)
    t = (x - x.min()) / max(np.ptp(x), 1e-12)
    if mode == "stripes":
        prob = np.where((np.floor(t * stripes * 2) % 2) == 1, keep, 1.0)
    elif mode == "gradient":
        prob = 1.0 - (1.0 - keep) * t
    else:
        raise ConfigError(f"unknown density mode {mode!r}; valid: stripes, gradient")
    return rng.random(len(points)) < prob


def uniform_outliers(
    points: np.ndarray, fraction: float, rng: np.random.Generator, margin: float = 0.1
) -> np.ndarray:
    """(M, 3) outliers uniform in the bbox of ``points`` grown by ``margin``, M = round(fraction * N)."""
    lo, hi = points.min(0), points.max(0)
    pad = margin * (hi - lo)
    m = int(round(fraction * len(points)))
    return rng.uniform(lo - pad, hi + pad, size=(m, 3)).astype(np.float32)


def _extend_origins(origin, extra: int, rng: np.random.Generator):
    """Per-point sensor origins for ``extra`` added outliers: each seen by a scanner drawn from the scan's."""
    if origin is None or origin.ndim == 1:
        return origin
    return np.vstack([origin, origin[rng.integers(0, len(origin), extra)]])


def add_outliers(cloud: PointCloud, fraction: float, rng: np.random.Generator) -> PointCloud:
    """``cloud`` with ``uniform_outliers`` appended (no annotated normal; each seen by one of the scan's
    scanners when it has them); ``meta["outliers"]`` counts them."""
    extra = uniform_outliers(cloud.points, fraction, rng)
    gt = None
    if cloud.gt_normals is not None:
        gt = np.vstack([cloud.gt_normals, np.full((len(extra), 3), np.nan, np.float32)])
    return PointCloud(
        np.vstack([cloud.points, extra]),
        gt_normals=gt,
        indices=cloud.indices,
        origin=_extend_origins(cloud.origin, len(extra), rng),
        meta={**cloud.meta, "outliers": len(extra)},
        offset=cloud.offset,
    )


@STAGES.register("corrupt")
@dataclass(frozen=True)
class Corrupt(Stage):
    """Apply density variation, then Gaussian noise (``noise`` × diagonal), then outliers.

    Args:
        noise: noise sigma as a fraction of the clean bbox diagonal.
        density: None, ``stripes`` or ``gradient``.
        density_keep: fraction of points kept in the sparse regions.
        outliers: number of uniform outliers as a fraction of the point count.
    """

    noise: float = 0.0
    density: Optional[str] = None
    density_keep: float = 0.25
    outliers: float = 0.0
    type_name = "corrupt"

    def validate(self):
        if self.noise < 0 or self.outliers < 0:
            raise ConfigError("noise and outliers must be non-negative")
        if self.density not in (None, "stripes", "gradient"):
            raise ConfigError(f"unknown density mode {self.density!r}; valid: stripes, gradient")
        if not 0 < self.density_keep <= 1:
            raise ConfigError("density_keep must be in (0, 1]")

    def apply(self, state: State) -> State:
        self.validate()
        cloud = state.require_cloud()
        rng = rng_for(state.seed, "corrupt")
        if self.density:
            cloud = cloud.subset(density_mask(cloud.points, self.density, rng, self.density_keep))
        if self.noise > 0:
            cloud = cloud.replace(points=gaussian_noise(cloud.points, self.noise * state.unit, rng))
        if self.outliers > 0:
            cloud = add_outliers(cloud, self.outliers, rng)
        meta = {**cloud.meta, "noise": self.noise, "density": self.density, "outlier_fraction": self.outliers}
        return state.replace(cloud=cloud.replace(normals=None, meta=meta))

    def summary(self, state):
        return f"{len(state.cloud)} points, noise {self.noise:g} of diagonal"
