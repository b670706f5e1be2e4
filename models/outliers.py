"""Outlier filters: points that are not samples of the surface (stray returns, dust, mixed pixels).

- ``robust`` (the default; ``robust_outliers``): a point is an outlier when it is *isolated* (its 8th-
  neighbour distance is ``density_ratio`` times its 32 neighbours' median), *scattered* (that distance is
  ``global_ratio`` times the cloud's median and its 16 neighbours fill a volume rather than a surface:
  noise ratio above ``volume_ratio``), or *off the surface* (its offset from its 16 neighbours' plane
  exceeds ``offset_ratio`` times their spread plus one neighbour spacing). Lengths are relative to the
  cloud's spacing there, so density that falls along a scan, and noise, are left alone; repeated for up to
  ``rounds`` rounds (outliers that flank each other hide each other). O(N k log N).
- ``statistical``: Open3D's statistical outlier removal (mean distance to ``k`` neighbours beyond the
  cloud's mean + ``std_ratio`` standard deviations); a global test: it also takes the noise tail and
  sparse regions.
- ``radius``: Open3D's radius outlier removal (fewer than ``min_points`` neighbours within ``radius``
  times the cloud's median 8th-neighbour distance).
- ``none``: every point kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cmgpipe.core.errors import ConfigError
from cmgpipe.core.registry import OUTLIER_FILTERS
from cmgpipe.geometry.neighbours import KnnIndex, eigen_noise_ratio, kth_distance

SPACING_RANK = 8  # the neighbour whose distance is a point's spacing
REFERENCE_K = 32  # neighbours whose median spacing a point is compared with
PLANE_K = 16  # neighbours whose plane a point's offset is measured from
BLOCK = 1 << 17  # queries per block (temporaries of BLOCK × REFERENCE_K)


def plane_offsets(points: np.ndarray, query: np.ndarray, idx: np.ndarray) -> tuple:
    """(N, 3) float64 points, (Q, 3) queries, (Q, K) their neighbour indices (self first) → ((Q,) |offset|
    of each query from the least-squares plane of its other K − 1 neighbours, (Q,) RMS offset of those
    neighbours from that plane, (Q,) their noise ratio λ3 / (λ1 + λ2 − 2λ3): 0 on a plane, 2σ²/r² on a
    noisy one, large for a ball of scattered points)."""
    nb = points[idx[:, 1:]]
    centre = nb.mean(axis=1)
    c = nb - centre[:, None]
    w, v = np.linalg.eigh(np.einsum("qki,qkj->qij", c, c) / nb.shape[1])
    offset = np.abs(np.einsum("qi,qi->q", query - centre, v[:, :, 0]))
    return offset, np.sqrt(np.maximum(w[:, 0], 0.0)), eigen_noise_ratio(w)


def _flags(p, spacing, far, rows, idx, ratios) -> np.ndarray:
    """The three tests for the points ``rows`` (Q,) of ``p``, whose neighbours (self first) are ``idx``."""
    density_ratio, offset_ratio, volume_ratio = ratios
    reference = np.median(spacing[idx[:, 1:]], axis=1)
    own = spacing[rows]
    offset, spread, ratio = plane_offsets(p, p[rows], idx[:, : PLANE_K + 1])
    isolated = own > density_ratio * reference
    scattered = (own > far) & (ratio > volume_ratio)
    return isolated | scattered | (offset > offset_ratio * spread + reference)


def robust_outliers(
    points: np.ndarray,
    density_ratio: float = 3.0,
    global_ratio: float = 3.0,
    offset_ratio: float = 3.0,
    volume_ratio: float = 0.1,
    rounds: int = 3,
) -> np.ndarray:
    """(N, 3) points → (N,) bool, True for an outlier (see the module docstring). Repeated positions are
    tested once (a duplicate shares its point's verdict), so stacked returns cannot make a spacing of 0.
    Each round tests the points kept so far; after the first, only the 64 nearest of each point it removed
    (those that may have lost a neighbour; a removal only widens the references of points further away),
    and it stops when a round finds none. Queries run in blocks of ``BLOCK`` against one search index per
    round."""
    uniq, inverse = np.unique(np.asarray(points, np.float64), axis=0, return_inverse=True)
    n = len(uniq)
    out = np.zeros(n, bool)
    if n <= REFERENCE_K:
        return out[inverse.reshape(-1)]
    ratios = (density_ratio, offset_ratio, volume_ratio)
    index = KnnIndex(uniq)
    spacing = np.concatenate(
        [index.query(uniq[s : s + BLOCK], SPACING_RANK + 1)[1][:, -1] for s in range(0, n, BLOCK)]
    )
    far = global_ratio * float(np.median(spacing))
    test = np.arange(n)
    for r in range(rounds):
        live = np.flatnonzero(~out)
        if len(live) <= REFERENCE_K or len(test) == 0:
            break
        p, where = uniq[live], np.full(n, -1, np.int64)
        where[live] = np.arange(len(live))
        q = where[test]
        if r > 0:  # a new index, and the spacings a removal may have widened before any reference reads them
            index = KnnIndex(p)
            for s in range(0, len(q), BLOCK):
                spacing[test[s : s + BLOCK]] = index.query(p[q[s : s + BLOCK]], SPACING_RANK + 1)[1][:, -1]
        local_spacing = spacing[live]
        found = []
        for s in range(0, len(q), BLOCK):
            rows = q[s : s + BLOCK]
            idx = index.indices(p[rows], REFERENCE_K + 1)
            found.append(rows[_flags(p, local_spacing, far, rows, idx, ratios)])
        hit = live[np.concatenate(found)]
        if len(hit) == 0:
            break
        out[hit] = True
        near = index.indices(uniq[hit], 2 * REFERENCE_K + 1)  # the points that may have lost a neighbour
        test = np.unique(live[near.reshape(-1)])
        test = test[~out[test]]
    return out[inverse.reshape(-1)]


@OUTLIER_FILTERS.register("robust")
@dataclass(frozen=True)
class RobustOutliers:
    """Isolated for its neighbourhood, scattered in a sparse volume, or off its neighbours' plane."""

    density_ratio: float = 3.0
    global_ratio: float = 3.0
    offset_ratio: float = 3.0
    volume_ratio: float = 0.1
    rounds: int = 3

    def __post_init__(self):
        if not (self.density_ratio > 1 and self.global_ratio > 1 and self.offset_ratio > 0):
            raise ConfigError("robust outliers: density_ratio > 1, global_ratio > 1 and offset_ratio > 0")
        if not self.volume_ratio > 0:
            raise ConfigError("robust outliers: volume_ratio must be > 0")
        if self.rounds < 1:
            raise ConfigError("robust outliers: rounds must be >= 1")

    def outliers(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) → (N,) bool mask of outliers."""
        return robust_outliers(
            points, self.density_ratio, self.global_ratio, self.offset_ratio, self.volume_ratio, self.rounds
        )


def _o3d_cloud(points: np.ndarray):
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))


def _mask_from_kept(n: int, kept) -> np.ndarray:
    out = np.ones(n, bool)
    out[np.asarray(kept, np.int64)] = False
    return out


@OUTLIER_FILTERS.register("statistical")
@dataclass(frozen=True)
class StatisticalOutliers:
    """Open3D statistical outlier removal: mean ``k``-neighbour distance beyond mean + ``std_ratio`` std."""

    k: int = 20
    std_ratio: float = 2.0

    def __post_init__(self):
        if self.k < 1 or not self.std_ratio > 0:
            raise ConfigError("statistical outliers: k >= 1 and std_ratio > 0")

    def outliers(self, points: np.ndarray) -> np.ndarray:
        _, kept = _o3d_cloud(points).remove_statistical_outlier(self.k, self.std_ratio)
        return _mask_from_kept(len(points), kept)


@OUTLIER_FILTERS.register("radius")
@dataclass(frozen=True)
class RadiusOutliers:
    """Open3D radius outlier removal: fewer than ``min_points`` within ``radius`` × the median spacing."""

    radius: float = 3.0
    min_points: int = 8

    def __post_init__(self):
        if not self.radius > 0 or self.min_points < 1:
            raise ConfigError("radius outliers: radius > 0 and min_points >= 1")

    def outliers(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, np.float64)
        if len(p) <= SPACING_RANK:
            return np.zeros(len(p), bool)
        r = self.radius * float(np.median(kth_distance(p, p, SPACING_RANK + 1)))
        _, kept = _o3d_cloud(p).remove_radius_outlier(self.min_points, r)
        return _mask_from_kept(len(p), kept)


@OUTLIER_FILTERS.register("none")
@dataclass(frozen=True)
class NoOutliers:
    """Every point kept."""

    def outliers(self, points: np.ndarray) -> np.ndarray:
        return np.zeros(len(points), bool)
