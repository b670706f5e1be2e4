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

Under a deadline, every point to refine first tries its nearest seeds' own normals
(``pick_seed_normals``): where one seed's plane through the point fits the point's cloud neighbours far
better than the averaged normal does (a crease between seeds, the point on one side of it), the point
takes that seed's normal. The refinement then runs first on the points no seed fits; those the time
does not reach keep their picked or filled normals.

With a ``pick`` rule (the weights' ``inference.seed_pick``: a clean crease between seeds), the points to
refine whose nearest seeds include one whose plane fits them ``gain`` times better than the average
take that seed's normal first, and leave the points to refine: the network, a deadline and a plane see
only the rest.

With a ``plane`` (a cheap estimate: on noisy clouds the PCA plane of the network's own patch support,
which there scores as well as the network's refinement), the points to refine try the seeds' normals
and those no seed fits take ``plane``'s, deadline or not; the network refines none of them.
"""

from __future__ import annotations

import logging
import time
from typing import Optional, Tuple

import numpy as np

from cmgpipe.geometry.neighbours import KnnIndex, knn
from cmgpipe.geometry.points import normalize, spatial_order

log = logging.getLogger(__name__)

FILL_K = 6  # seeds each filled point averages
FIRST_CHUNK, CHUNK = 512, 4096  # refined points per network call under a deadline (the first times it)
WARM_UP = 32  # seeds run before the timed ones (first calls pay one-off set-up costs)
MIN_SEEDS = 64  # the fewest of the untimed lattice points a deadline keeps (spread over the cloud)
DEADLINE_MARGIN = 0.95  # the last chunk plans on 95 % of the time left (its rate varies, calls cost extra)
PICK_K = 32  # cloud neighbours a seed normal's plane is fitted to (benchmarks/select_budget_fill.py)
PICK_GAIN = 10.0  # how many times better than the averaged normal's a seed's fit must be to replace it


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
    predict_refined=None,
    deadline: Optional[float] = None,
    plane=None,
    pick: Optional[Tuple[int, float]] = None,
) -> np.ndarray:
    """(N, 3) points → (Q, 3) float32 unit normals at (Q,) ``query``, running ``predict(indices) →
    (len, 3) normals`` (the network) on the lattice seeds and on the filled points whose spread
    reaches ``refine_threshold`` (at most ``refine_max`` of them; ``predict_refined`` there when
    given, e.g. the network with fewer views). ``deadline`` (a ``time.perf_counter()`` value): the
    seeds' lattice is thinned if timing its first seeds says it would overrun (``budget_seeds``); the
    points to refine first try their seeds' own normals (``pick_seed_normals``), then those that took
    none run largest spread first, then the others, in chunks, stopping before the chunk that the last
    chunk's rate says would end past it; the rest keep their picked or filled normals. ``plane(indices)
    → (len, 3) normals``: the points to refine try their seeds' normals, and those that took none get
    ``plane``'s instead of the network's (largest spread first, until the deadline when there is one).
    ``pick`` = (k, gain): before any of that, the points to refine that ``pick_seed_normals`` with that
    rule gives a seed's normal keep it and are refined no further. ``stats`` receives
    ``network_fraction`` (points that ran the network, per query point), ``seeds``, ``stride`` (points
    per seed), ``refined``, ``threshold_deg`` and ``refine_skipped`` (points to refine
    the deadline left with their filled or picked normals; with a ``plane``, those the plane did not
    reach), with a deadline or a ``plane`` ``seed_picked`` (of those, or with a ``plane`` of all, the
    points that took a seed's normal), with a ``plane`` ``support_plane`` (the points that took it), and
    ``seed_kept`` (the points to refine that ``pick`` gave a seed's normal)."""
    q = np.asarray(query, np.int64)
    if deadline is None:
        seeds = lattice_seeds(points, stride)
        seed_normals = predict(seeds)
    else:
        seeds, seed_normals, stride, rate = budget_seeds(predict, points, stride, deadline)
    normals, spread = fill_from_seeds(points, seeds, seed_normals, q)
    thr = refine_threshold(spread, refine_deg, refine_rel, refine_max)
    hard = np.flatnonzero(spread >= thr)
    picks = len(hard) > 0 and (pick is not None or plane is not None or deadline is not None)
    cloud = KnnIndex(points) if picks else None  # one search index for every pick below

    def pick_at(rows, rule=()):
        return pick_seed_normals(
            points, seeds, seed_normals, q[rows], normals[rows], *rule, point_index=cloud
        )

    kept = 0
    if pick is not None:
        normals[hard], took = pick_at(hard, pick)
        hard, kept = hard[~took], int(took.sum())
    run = predict_refined or predict
    picked_kept = planed = 0
    if plane is not None:
        normals[hard], picked = pick_at(hard)
        own = hard[refine_order(spread[hard], picked)[: int((~picked).sum())]]  # largest spread first
        planed = refine_until(plane, q, normals, own, deadline)
        refined, skipped, picked_kept = 0, len(own) - planed, int(picked.sum())
    elif deadline is None:
        if len(hard):
            normals[hard] = run(q[hard])
        refined, skipped = len(hard), 0
    else:
        normals[hard], picked = pick_at(hard)
        order = refine_order(spread[hard], picked)
        # the first chunk sized as if a refined point cost twice a seed: edges get more views
        refined = refine_until(run, q, normals, hard[order], deadline, 2 * rate)
        skipped, picked_kept = len(hard) - refined, int(picked[order[refined:]].sum())
    if skipped and plane is not None:
        log.warning(
            "cmgnet: time budget reached: %d of the %d points to refine that took no seed's normal did not "
            "get their patch support's plane (they kept their filled normals)",
            skipped,
            skipped + planed,
        )
    elif skipped:
        log.warning(
            "cmgnet: time budget reached: %d of the %d points to refine were not reached (%d of them "
            "took the normal of the seed whose plane fits them; the rest kept their filled normals)",
            skipped,
            len(hard),
            picked_kept,
        )
    log.info(
        "cmgnet: network on %d seeds (1 in %.0f points) and %d points whose seeds disagree by >= %.1f° "
        "(%.1f%% of %d queried points; %d more took a seed's normal); the rest filled from their %d "
        "nearest seeds",
        len(seeds),
        stride,
        refined,
        thr,
        100.0 * refined / max(len(q), 1),
        len(q),
        kept,
        FILL_K,
    )
    if stats is not None:
        stats.update(
            network_fraction=(len(seeds) + refined) / max(len(q), 1),
            seeds=len(seeds),
            stride=stride,
            refined=refined,
            threshold_deg=thr,
            refine_skipped=skipped,
            seed_picked=picked_kept,
            support_plane=planed,
            seed_kept=kept,
        )
    return normals


def refine_order(spread: np.ndarray, picked: np.ndarray) -> np.ndarray:
    """(H,) positions of the points to refine, with their (H,) ``spread`` and (H,) bool ``picked`` (a seed's
    normal taken), in the order a deadline refines them: those that took none first, then the others,
    each by largest spread (ties in their given order)."""
    by_spread = np.argsort(-np.asarray(spread), kind="stable")
    return np.concatenate([by_spread[~picked[by_spread]], by_spread[picked[by_spread]]])


def pick_seed_normals(
    points: np.ndarray,
    seeds: np.ndarray,
    seed_normals: np.ndarray,
    query: np.ndarray,
    filled: np.ndarray,
    k: int = PICK_K,
    gain: float = PICK_GAIN,
    point_index: Optional[KnnIndex] = None,
) -> Tuple[np.ndarray, np.ndarray]:
    """Normals at (Q,) ``query`` indices of the (N, 3) points whose (Q, 3) ``filled`` normals averaged
    their ``FILL_K`` nearest of the (S,) ``seeds`` ((S, 3) unit normals) → ((Q, 3) float32 unit normals,
    (Q,) bool: a seed's normal was taken). Each candidate (those seeds' normals and the filled one) is
    scored by the plane through the query point: the mean of the smaller half of the squared distances
    of the point's ``k`` nearest cloud points to it. A seed's normal replaces the filled one where its
    score is ``gain`` times lower: on a crease the point's own side wins clearly; where noise or a
    smooth bend makes the fits alike the average stays (on noisy clouds it is the better estimate).
    ``point_index``: a ``KnnIndex`` of ``points`` when the caller has one."""
    out = np.array(filled, np.float32, copy=True)
    took = np.zeros(len(query), bool)
    k = min(int(k), len(points) - 1)
    if not len(query) or k < 2:
        return out, took
    seed_index, point_index = KnnIndex(points[seeds]), point_index or KnnIndex(points)
    half = max(1, k // 2)
    for s in range(0, len(query), 16_384):  # bounded (chunk, candidates, k) temporaries
        qp = points[query[s : s + 16_384]].astype(np.float64)
        near = seed_index.indices(qp, min(FILL_K, len(seeds)))
        cands = np.concatenate([seed_normals[near], out[s : s + len(qp), None]], axis=1).astype(np.float64)
        off = points[point_index.indices(qp, k + 1)[:, 1:]] - qp[:, None]  # the point itself left out
        r2 = np.einsum("qkd,qcd->qck", off, cands) ** 2
        score = np.partition(r2, half - 1, axis=2)[..., :half].mean(axis=2)  # (chunk, candidates)
        best = score[:, :-1].argmin(axis=1)
        rows = np.arange(len(qp))
        take = score[:, -1] > gain * score[rows, best]
        pick = cands[rows, best]
        pick *= np.sign(np.einsum("qd,qd->q", pick, cands[:, -1]) + 1e-12)[:, None]  # the fill's side
        out[s : s + len(qp)][take] = pick[take]
        took[s : s + len(qp)] = take
    return out, took


def budget_seeds(
    predict, points: np.ndarray, stride: int, deadline: float
) -> Tuple[np.ndarray, np.ndarray, float, float]:
    """The lattice seeds of ``stride`` and ``predict``'s normals at them → ((S,) sorted seeds, (S, 3)
    normals, points per seed, seconds per seed). The first ``FIRST_CHUNK`` lattice points are run first
    (timed after ``WARM_UP`` untimed ones); when their rate says the rest would not fit in the time left
    before ``deadline``, the rest are thinned evenly along the curve to as many as ``DEADLINE_MARGIN`` of
    that time affords (at least ``MIN_SEEDS``): the lattice loses only the seeds the time lacks."""
    lattice = spatial_order(points)[:: max(1, int(stride))]
    probe, rest = lattice[:FIRST_CHUNK], lattice[FIRST_CHUNK:]
    warm = predict(probe[:WARM_UP])
    t = time.perf_counter()
    timed = predict(probe[WARM_UP:]) if len(probe) > WARM_UP else np.zeros((0, 3))
    rate = (time.perf_counter() - t) / max(len(probe) - WARM_UP, 1)
    need, left = rate * len(rest), deadline - time.perf_counter()
    if need > left:
        rest = thin_along(rest, int(DEADLINE_MARGIN * max(left, 0.0) / max(rate, 1e-12)))
        log.warning(
            "cmgnet: time budget: %d seeds, 1 in %.0f points (the whole lattice of %d would take about "
            "%.1f s more)",
            len(probe) + len(rest),
            len(points) / (len(probe) + len(rest)),
            len(lattice),
            need,
        )
    seeds = np.concatenate([probe, rest])
    normals = [warm, timed, predict(rest) if len(rest) else np.zeros((0, 3))]
    o = np.argsort(seeds)
    spacing = float(stride) if len(seeds) == len(lattice) else len(points) / len(seeds)
    return seeds[o], np.concatenate([np.asarray(x) for x in normals])[o].astype(np.float32), spacing, rate


def thin_along(rows: np.ndarray, n: int) -> np.ndarray:
    """``n`` of the (R,) ``rows`` (at least ``MIN_SEEDS``, at most all), evenly spaced in their order."""
    n = int(min(len(rows), max(n, MIN_SEEDS)))
    return rows[np.unique(np.linspace(0, len(rows) - 1, n).round().astype(np.int64))]


def refine_until(
    run,
    query: np.ndarray,
    normals: np.ndarray,
    rows: np.ndarray,
    deadline: Optional[float],
    rate: Optional[float] = None,
) -> int:
    """Overwrite ``normals[rows[:m]]`` with ``run(query[rows[:m]])`` chunk by chunk, in the order of
    ``rows``, stopping before a chunk that the previous chunk's rate says would end after
    ``deadline`` (``time.perf_counter()``; None: every row); a shorter last chunk fills
    ``DEADLINE_MARGIN`` of the time left. ``rate``: seconds per point to size the first chunk by (e.g.
    the seeds') → m."""
    done, size = 0, FIRST_CHUNK
    while done < len(rows):
        n = min(size, len(rows) - done)
        if deadline is not None:
            left = deadline - time.perf_counter()
            if rate is not None:
                n = min(n, int(DEADLINE_MARGIN * left / rate))
            if n <= 0 or left <= 0:
                break
        part = np.sort(rows[done : done + n])  # spatial order within the chunk
        t = time.perf_counter()
        normals[part] = run(query[part])
        rate, done, size = (time.perf_counter() - t) / n, done + n, CHUNK
    return done
