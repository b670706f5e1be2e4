"""Density-aware patch support.

A CMG-Net patch is a fixed number of nearest neighbours, so on a cloud much denser than the training
clouds it covers a smaller piece of surface, and a noisy surface fills it with more noise relative
to its size than the network was trained on (at 500k points and σ = 1.2 % of the diagonal, 20.7°
CND on a validation shape against 5.5° at 100k points). A patch's *noise ratio* measures that:
λ3 / (λ1 + λ2 − 2λ3) of the neighbourhood's covariance eigenvalues (λ1 ≥ λ2 ≥ λ3), which is 2σ²/r²
on a plane with noise σ and patch radius r (both tangent variances are r²/4 + σ², the normal one σ²),
so it falls in proportion to the patch's area. When the cloud's median noise ratio exceeds the
weights' reference (the noisiest validation clouds at the training density), patches are drawn from
a subsample keeping 1/scale of the points, which widens each patch's area scale-fold and divides
the ratio by about scale. Whether a point is kept is a hash of its coordinates, so every tile of a
cloud keeps the same points.

The other way, a sparse noisy cloud (a scan of 10–50k points) gives each patch more surface than at
the training density: its noise ratio is low while the same ratio over a few dozen neighbours shows
the noise is there (below a bound that dense noisy clouds exceed). A weights entry whose rule asks for
it (``narrow_target``) then narrows the patch to fewer neighbour ranks (a scale below 1: ``scale`` ×
the weights' support, down to the dense patch of its ``patch_size`` nearest points), which raises its
ratio towards the target. The shipped entry does not: on scanned CAD parts the narrow patch lost
sharp edges (docs/cmgnet.md).
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from cmgpipe.geometry.neighbours import NOISE_SAMPLE as SAMPLE
from cmgpipe.geometry.neighbours import noise_ratio, sampled_noise_ratio  # noqa: F401  (noise_ratio: re-exported)


def median_noise_ratio(index, k: int, sample: int = SAMPLE, seed: int = 0) -> float:
    """Median noise ratio of the k-neighbourhoods (``index.neighbors``) of ``sample`` random points."""
    return sampled_noise_ratio(
        index.points, lambda pick: index.neighbors(pick, k), sample, np.random.default_rng(seed)
    )


def choose_scale(ratio: float, ref: float, max_scale: float, min_scale: float = 1.5) -> float:
    """The subsampling factor: ratio / ref, 1 below ``min_scale`` (the cloud is within the reference),
    at most ``max_scale``."""
    scale = ratio / ref if ref > 0 else 1.0
    return 1.0 if scale < min_scale else float(min(scale, max_scale))


def narrow_scale(
    fine_ratio: float,
    ratio: float,
    target: float,
    clean: float,
    min_scale: float,
    fine_max: float = float("inf"),
) -> float:
    """The narrowing factor (<= 1) of the patch's area: ``ratio / target`` when the cloud is noisy at a fine
    scale (``clean`` <= ``fine_ratio`` < ``fine_max``; the ratio over a fixed number of neighbours grows with
    σ² × density, so a bound keeps dense noisy clouds, which need the wide patch, out) but its patches
    see less noise than ``target``, at least ``min_scale`` (the dense patch); 1 otherwise."""
    if not clean <= fine_ratio < fine_max or not ratio < target or target <= 0:
        return 1.0
    return float(max(ratio / target, min_scale))


def narrowed_support(scale: float, support: int, patch_size: int) -> int:
    """Neighbour ranks a patch spans at ``scale`` (< 1) of the weights' ``support``, at least
    ``patch_size``."""
    return int(max(patch_size, round(support * scale)))


def rule_scale(index, rule: dict, k: int, dense: float, stats: Optional[dict] = None) -> float:
    """The support scale a weights entry's ``inference.support`` ``rule`` gives the cloud of ``index``
    (``PatchIndex``; k: the weights' support, dense: patch_size / k): widening by ``choose_scale``, else
    narrowing by ``narrow_scale`` when the rule has ``narrow_target``, else 1. ``stats`` receives
    ``noise_ratio`` (and ``fine_noise_ratio``)."""
    ratio = median_noise_ratio(index, k)
    scale = choose_scale(
        ratio, rule["noise_ratio_ref"], rule.get("max_scale", 16), rule.get("min_scale", 1.5)
    )
    if stats is not None:
        stats["noise_ratio"] = ratio
    if scale != 1.0 or not rule.get("narrow_target"):
        return scale
    fine = median_noise_ratio(index, int(rule.get("fine_k", 64)))
    if stats is not None:
        stats["fine_noise_ratio"] = fine
    fine_max = rule.get("narrow_fine_max") or float("inf")
    return narrow_scale(fine, ratio, rule["narrow_target"], rule["narrow_clean"], dense, fine_max)


def keep_mask(points: np.ndarray, scale: float) -> np.ndarray:
    """(N, 3) points → (N,) bool, True for about 1/scale of them: a hash of each point's float32
    coordinate bits against 1/scale, so the same point is kept in any cloud or tile that holds it."""
    bits = np.ascontiguousarray(points, np.float32).view(np.uint32).astype(np.uint64)
    h = bits[:, 0] * np.uint64(0x9E3779B97F4A7C15)
    h ^= bits[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F)
    h ^= bits[:, 2] * np.uint64(0x165667B19E3779F9)
    h ^= h >> np.uint64(29)  # splitmix64's finaliser
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(32)
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53) < 1.0 / scale
