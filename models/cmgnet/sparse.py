"""Sparse CMG-Net inference: the network on a lattice of seed points, the rest filled in.

Seeds are every ``stride``-th point along a Morton curve (an even spread at any density). Every other
point takes the inverse-square-distance mean of its ``k`` nearest seeds' normals (signs aligned to
the nearest); its *spread* is the largest angle between that mean and one of those seeds. Where
the spread reaches ``max(refine_deg, refine_rel × median spread)`` — an edge or fine detail between
the seeds, not just the seeds' own noise — the point gets its own network pass, the largest spreads
first and at most a fraction ``refine_max`` of the points (a bound on the time). A point much
closer to an edge than the seed spacing whose nearest seeds all lie across that edge takes their
(agreeing) normal, undetected: 2 of 30,000 points of a sampled cube at 1 seed in 32 were off by more
than 0.5°, one of them 0.0003 from the edge.
"""

from __future__ import annotations

import logging
from typing import Optional, Tuple

import numpy as np

from cmgpipe.geometry.neighbours import knn
from cmgpipe.geometry.points import normalize, spatial_order

log = logging.getLogger(__name__)

FILL_K = 6  # seeds each filled point averages


def lattice_seeds(points: np.ndarray, stride: int) -> np.ndarray:
    """(S,) sorted indices of every ``stride``-th of the (N, 3) points along a Morton curve."""
    order = spatial_order(points)
    return np.sort(order[:: max(1, int(stride))])


def fill_from_seeds(
    points: np.ndarray, seeds: np.ndarray, seed_normals: np.ndarray, query: np.ndarray, k: int = FILL_K
) -> Tuple[np.ndarray, np.ndarray]:
    """Normals at (Q,) ``query`` from the k nearest of the (S,) ``seeds`` with (S, 3) unit normals →
    ((Q, 3) float32 unit normals, (Q,) float32 spread in degrees: the largest angle between the
    result and one of the seeds it averaged). A query that is a seed keeps its normal, spread 0."""
    k = min(k, len(seeds))
    sp, qp = points[seeds], points[query]
    out_n = np.empty((len(query), 3), np.float32)
    out_s = np.empty(len(query), np.float32)
    for s in range(0, len(query), 65_536):  # bounded (chunk, k, 3) temporaries
        q = qp[s : s + 65_536]
        near = knn(sp, q, k)
        d2 = ((sp[near] - q[:, None]).astype(np.float64) ** 2).sum(-1)
        w = 1.0 / np.maximum(d2, 1e-12 * max(float(d2.mean()), 1e-300))
        w /= w.max(axis=1, keepdims=True)  # ∝ 1/d², largest weight 1 (a seed itself dominates)
        nb = seed_normals[near].astype(np.float64)
        nb *= np.sign(np.einsum("qkd,qd->qk", nb, nb[:, 0]) + 1e-12)[..., None]
        n = normalize(np.einsum("qk,qkd->qd", w, nb))
        cos = np.abs(np.einsum("qkd,qd->qk", nb, n)).min(axis=1)
        exact = d2[:, 0] == 0
        n[exact], cos[exact] = nb[exact, 0], 1.0
        out_n[s : s + len(q)] = n
        out_s[s : s + len(q)] = np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))
    return out_n, out_s


def refine_threshold(
    spread: np.ndarray, refine_deg: float, refine_rel: float, refine_max: float = 1.0
) -> float:
    """Spread (degrees) from which a filled point gets its own network pass: at least ``refine_deg``
    and ``refine_rel`` × the median spread, and high enough that at most a fraction ``refine_max`` of
    the points reach it."""
    if not len(spread):
        return float(refine_deg)
    thr = max(float(refine_deg), float(refine_rel) * float(np.median(spread)))
    if refine_max < 1:
        thr = max(thr, float(np.nextafter(np.quantile(spread, 1.0 - refine_max), np.inf)))
    return thr


def predict_sparse(
    predict,
    points: np.ndarray,
    query: np.ndarray,
    stride: int,
    refine_deg: float,
    refine_rel: float,
    refine_max: float = 1.0,
    stats: Optional[dict] = None,
) -> np.ndarray:
    """(N, 3) points → (Q, 3) float32 unit normals at (Q,) ``query``, running ``predict(indices) →
    (len, 3) normals`` (the network) on the lattice seeds and on the filled points whose spread
    reaches ``refine_threshold`` (at most ``refine_max`` of them). ``stats`` receives
    ``network_fraction`` (points that ran the network, per query point), ``seeds``, ``refined`` and
    ``threshold_deg``."""
    q = np.asarray(query, np.int64)
    seeds = lattice_seeds(points, stride)
    seed_normals = predict(seeds)
    normals, spread = fill_from_seeds(points, seeds, seed_normals, q)
    thr = refine_threshold(spread, refine_deg, refine_rel, refine_max)
    hard = np.flatnonzero(spread >= thr)
    if len(hard):
        normals[hard] = predict(q[hard])
    ran = len(seeds) + len(hard)
    log.info(
        "cmgnet: network on %d seeds (1 in %d points) and %d points whose seeds disagree by >= %.1f° "
        "(%.1f%% of %d queried points); the rest filled from their %d nearest seeds",
        len(seeds),
        stride,
        len(hard),
        thr,
        100.0 * len(hard) / max(len(q), 1),
        len(q),
        FILL_K,
    )
    if stats is not None:
        stats.update(
            network_fraction=ran / max(len(q), 1), seeds=len(seeds), refined=len(hard), threshold_deg=thr
        )
    return normals
