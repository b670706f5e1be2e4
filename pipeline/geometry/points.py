"""Point-array checks and vector helpers shared by every layer above."""

from __future__ import annotations

import numpy as np

from cmgpipe.core.errors import InputError


def check_points(points: np.ndarray, k: int = 3, what: str = "points") -> np.ndarray:
    """Validate (N, 3) finite, non-degenerate points with at least ``k`` of them; return float32.

    ``points`` may also be anything with a ``points`` attribute (an ``open3d.geometry.PointCloud``, a
    cmgpipe PointCloud)."""
    if not isinstance(points, np.ndarray) and hasattr(points, "points"):
        points = points.points
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"{what} must have shape (N, 3), got {pts.shape}")
    if len(pts) == 0:
        raise InputError(f"{what}: the cloud is empty")
    if not np.isfinite(pts).all():
        raise InputError(f"{what}: NaN/Inf coordinates")
    if len(pts) < k:
        raise InputError(f"{what}: {len(pts)} points is fewer than the neighbourhood size k={k}")
    c = pts.astype(np.float64) - pts.mean(0)
    sv = np.linalg.svd(c[:: max(1, len(c) // 20000)], compute_uv=False)
    if sv[0] <= 1e-12 * max(1.0, np.abs(pts).max()):
        raise InputError(f"{what}: degenerate input, all points are equal")
    if sv[1] <= 1e-5 * sv[0]:  # float32 coordinates of a straight line still spread ~1e-7 across it
        raise InputError(f"{what}: degenerate input, the points are collinear (no surface normal)")
    return pts


def normalize(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Row-normalise (..., 3) vectors; zero rows stay zero."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, eps)


def spatial_order(points: np.ndarray, bits: int = 10) -> np.ndarray:
    """(N,) int64 permutation that sorts (N, 3) points along a Morton (Z-order) curve on a 2^bits grid:
    neighbours in space end up near each other in memory, so gathers of k-nearest neighbourhoods stay in
    cache on large clouds."""
    p = np.asarray(points, np.float64)
    if len(p) == 0:
        return np.zeros(0, np.int64)
    lo, hi = p.min(0), p.max(0)
    q = ((p - lo) / np.maximum(hi - lo, 1e-30).max() * (2**bits - 1)).astype(np.int64)
    code = np.zeros(len(p), np.int64)
    for b in range(bits):
        for axis in range(3):
            code |= ((q[:, axis] >> b) & 1) << (3 * b + axis)
    return np.argsort(code, kind="stable")
