"""Orienters: Poisson needs consistently oriented normals; estimators give unoriented ones.

- ``mst``: sign propagation over a minimum spanning tree of the kNN graph (Hoppe et al. 1992) within each
  smooth patch (neighbours within 32°, less where the normals are accurate, near each other's tangent planes);
  across creases and thin parts, each pair of patches takes the sign that the reflection rule votes for over
  all the edges between them (``orient_patches``). Assumes a sampled surface; O(N k log N). Each connected
  part faces +z at its top: its highest 5 % of points' normals point up on the whole.
- ``propagate``: ``mst``, then each part's sign from its scanners when they are known (the |cos|-weighted
  majority of its points faces the scanner that saw them), then a local sign vote that removes isolated flips;
  parts whose signs stay uncertain are named in a warning. Where the noise is large against the point spacing,
  all of it runs on 1 in f points (``coarse_factor``) and every point takes the sign of its nearest oriented
  ones. Same cost as ``mst`` plus two kNN passes.
- ``viewpoint``: each normal faces a sensor position: one for the cloud (PCD ``VIEWPOINT``, or given) or
  the scanner that saw each point. Assumes every normal is well away from the viewing ray's tangent
  plane; O(N). On noisy multi-view scans it is wrong at grazing views (benchmarks/orientation.py).
- ``oracle``: the sign of the ground-truth normal, for comparing estimators' directions fairly.
- ``auto`` (default): ``propagate``.
- ``none``: signs left as estimated.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np

from cmgpipe.core.errors import ConfigError, InputError
from cmgpipe.core.registry import ORIENTERS
from cmgpipe.geometry.metrics import orientation_uncertainty
from cmgpipe.geometry.neighbours import cloud_noise_ratio, edge_rise, knn, tangent_neighbours
from cmgpipe.geometry.points import spatial_order

log = logging.getLogger(__name__)
CREASE_COS = 0.85  # neighbours whose normals are more than 32° apart never join one patch tree (``tree_cos``)
CREASE_SIN = float(np.sqrt(1.0 - CREASE_COS**2))
INTERIOR = 0.5  # a point joins a patch's tree only with at least min(INTERIOR · k, the cloud's median)
# smoothly joined neighbours (``interior_points``)
TOP_CAP = 0.05  # each part's highest 5 % of points decide which way is up
EDGE_BLOCK = 1 << 20  # edges per block of the tree's weight computation
ROW_BLOCK = 1 << 16  # points per block of the sign vote
VOTE_COS = 0.5  # neighbours more than 60° apart (as lines) do not vote on a sign
TREE_SPREAD = 4.0  # a patch tree's edge is within 4× the cloud's typical neighbour angle (``tree_cos``)
TREE_MIN_DEG = 12.0  # ... and within 12° at least
COARSE_RATIO = 0.15  # a cloud whose noise ratio (32 neighbours) is f × this is oriented on 1 in f points
COARSE_MIN_POINTS = 5000  # ... keeping at least this many


def edge_cos(normals: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(N, K) |<n_i, n_j>| for each point i and its neighbours ``idx`` (N, K); computed in blocks of
    ``EDGE_BLOCK`` edges (temporaries of EDGE_BLOCK × 3, not N·K × 3)."""
    n, k = idx.shape
    rows = np.repeat(np.arange(n), k)
    cols = idx.ravel()
    cos = np.empty(n * k, np.float32)
    for s in range(0, n * k, EDGE_BLOCK):
        r, c = rows[s : s + EDGE_BLOCK], cols[s : s + EDGE_BLOCK]
        cos[s : s + EDGE_BLOCK] = np.abs(np.sum(normals[r] * normals[c], axis=1))
    return cos.reshape(n, k)


def tree_cos(cos: np.ndarray, near: np.ndarray) -> float:
    """The |cos| an edge of a patch tree needs: its normals within min(32°, max(``TREE_MIN_DEG``,
    ``TREE_SPREAD`` × the 75th percentile of the angles between tangent neighbours)). cos (N, K)
    (``edge_cos``), near (N, K) bool (the tangent neighbours) → float. Where the normals are accurate
    (a learned estimator's on flat faces: 1–2° between neighbours), a 19° step is a crease point's, and a
    chain of such steps turns from one face's normal to the other's negative at an acute edge inside one
    tree; noisy or sparsely sampled normals keep 32°."""
    if not near.any():
        return CREASE_COS
    typical = np.degrees(np.arccos(np.clip(np.percentile(cos[near], 25), 0.0, 1.0)))
    limit = np.clip(TREE_SPREAD * typical, TREE_MIN_DEG, np.degrees(np.arccos(CREASE_COS)))
    return float(np.cos(np.radians(limit)))


def _mst(points: np.ndarray, idx: np.ndarray, rise: np.ndarray, cos: np.ndarray, keep=None):
    """Symmetric minimum spanning tree (forest, CSR) of the graph joining each point to its neighbours
    ``idx`` (N, K), only over the edges ``keep`` (N, K) bool when given. Edge weight 1 − ``cos`` (N, K)
    (``edge_cos``, Hoppe), plus ``rise`` (N, K) (``edge_rise``: an edge through a thin part joins its two
    sides, whose normals are parallel but opposite), plus a tiny length term so that planar regions keep
    distinct weights."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import minimum_spanning_tree

    n, k = idx.shape
    index = np.int32 if n < 2**31 else np.int64
    rows = np.repeat(np.arange(n, dtype=index), k)
    cols = idx.ravel().astype(index)
    length = np.empty(n * k, np.float32)
    for s in range(0, n * k, EDGE_BLOCK):  # blocks: temporaries of EDGE_BLOCK × 3, not N·K × 3
        r, c = rows[s : s + EDGE_BLOCK], cols[s : s + EDGE_BLOCK]
        length[s : s + EDGE_BLOCK] = np.linalg.norm(points[c] - points[r], axis=1)
    w = (1.0 - cos.ravel()) + rise.ravel() + 1e-6 + 1e-3 * length / max(length.max(initial=0.0), 1e-30)
    del length
    if keep is not None:
        keep = keep.ravel()
        rows, cols, w = rows[keep], cols[keep], w[keep]
    g = coo_matrix((w, (rows, cols)), shape=(n, n)).tocsr()
    tree = minimum_spanning_tree(g.maximum(g.T))
    return tree.maximum(tree.T).tocsr()


def _neighbourhood(points: np.ndarray, normals: np.ndarray, k: int):
    """(idx (N, k−1), rise (N, k−1)): the one kNN query every step of an orientation shares."""
    idx = knn(points, points, int(min(k, len(points))))[:, 1:]
    return idx, edge_rise(points, normals, idx)


def reflection_agreement(
    centres: np.ndarray, normals: np.ndarray, r: np.ndarray, c: np.ndarray
) -> np.ndarray:
    """(E,) sign agreement of the normals of points ``r`` and ``c`` (E,) across a crease or a thin part:
    ``w (<n_r, n_c> − 2 <n_r, e> <n_c, e>)``, e the unit edge between their local ``centres`` (N, 3). It is
    <n_r, R n_c> with R the reflection in the plane that bisects the edge: > 0 for consistent signs where the
    surface between the points is symmetric about that plane (an arc, a crease, the two sides of a sheet),
    where Hoppe's <n_r, n_c> is near zero or has the wrong sign (König & Gumhold 2009 reason alike). Centres,
    not the points, give e: on a noisy scan the edge between two neighbours points along the noise. Where the
    normals are a crease apart (more than 32°), e loses its component along the crease line n_r × n_c, and
    w is the fraction of e left: two points hugging an edge lie along it, and their e says nothing of which
    way the surface folds (with all of e the rule falls back to Hoppe's, which is wrong at acute edges)."""
    nr, nc = normals[r], normals[c]
    e = centres[c] - centres[r]
    length = np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-30)
    line = np.cross(nr, nc)
    sin = np.linalg.norm(line, axis=1, keepdims=True)
    line = np.where(sin > CREASE_SIN, line / np.maximum(sin, 1e-30), 0.0)
    e = e - np.sum(e * line, axis=1, keepdims=True) * line
    across = np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-30)
    e /= across
    dots = np.sum(nr * nc, axis=1) - 2.0 * np.sum(nr * e, axis=1) * np.sum(nc * e, axis=1)
    return (across / length).ravel() * dots


def _entries(matrix, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(E,) entries ``matrix[rows, cols]`` of a sparse (M, M) matrix (0 where none), by a sorted search of
    its keys: scipy's fancy indexing scans each row, which is quadratic in a patch with many neighbours."""
    c = matrix.tocoo()
    m = np.int64(matrix.shape[1])
    keys = c.row.astype(np.int64) * m + c.col
    order = np.argsort(keys)
    keys, data = keys[order], c.data[order]
    want = rows.astype(np.int64) * m + cols
    if not len(keys):
        return np.zeros(len(want))
    at = np.minimum(np.searchsorted(keys, want), len(keys) - 1)
    return np.where(keys[at] == want, data[at], 0.0)


def _reverse(flags: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(N, K) bool: ``flags`` of the reverse edge, j → i, for each edge i → idx[i, k] (False where i is not
    among j's neighbours)."""
    from scipy.sparse import coo_matrix

    n, k = idx.shape
    if idx.size == 0:
        return np.zeros(idx.shape, bool)
    rows = np.repeat(np.arange(n), k)
    g = coo_matrix((flags.ravel().astype(np.int8) + 1, (rows, idx.ravel())), shape=(n, n)).tocsr()
    return (np.asarray(g.T.tocsr()[rows, idx.ravel()]).ravel() == 2).reshape(n, k)


def interior_points(joined: np.ndarray, k: int) -> np.ndarray:
    """(N,) bool: the points with enough smoothly joined neighbours (``joined`` (N,) counts of k) to join
    a patch. A crease point's neighbours mix two faces' normals, so fewer join it smoothly; noise alone
    may break most smooth edges, so the count is min(``INTERIOR`` · k, the cloud's median count)."""
    return joined >= min(INTERIOR * k, np.median(joined))


def attach_leaves(
    normals: np.ndarray, patch: np.ndarray, idx: np.ndarray, cos: np.ndarray, leaf_edges: np.ndarray
) -> Tuple[np.ndarray, np.ndarray]:
    """Each point left out of the patches that has a smooth edge (``leaf_edges`` (N, K) bool) to a patch's
    point joins that patch as a leaf: it takes Hoppe's sign from the neighbour it agrees with most (largest
    ``cos`` (N, K)) and passes it to nobody, so a chain of crease points cannot bridge two patches.
    normals (N, 3) signed within their ``patch`` (N,) labels; idx (N, K) → (normals, patch) with leaves."""
    rows = np.flatnonzero(leaf_edges.any(1))
    if not len(rows):
        return normals, patch
    best = idx[rows, np.argmax(np.where(leaf_edges[rows], cos[rows], -1.0), axis=1)]
    out, labels = normals.copy(), patch.copy()
    out[rows[np.sum(out[rows] * out[best], axis=1) < 0]] *= -1
    labels[rows] = patch[best]
    return out, labels


def orient_patches(
    points: np.ndarray, normals: np.ndarray, idx: np.ndarray, rise: np.ndarray
) -> Tuple[np.ndarray, np.ndarray]:
    """Consistent signs in two levels. Smooth patches: connected by the edges whose normals are within 32°, or
    less where the normals are accurate (|cos| ≥ ``tree_cos``), and that lie near both points' tangent
    planes (``rise`` < 0.5), both ways, between interior points (``interior_points``); inside each, Hoppe
    propagation over the minimum spanning tree, which is reliable there. Points along a crease, whose
    normals scatter between the two faces', stay out of the trees: a chain of them turns in small steps
    from one face's normal to the other's negative at an acute edge, and would join the two faces with
    opposite signs. Each of them that has a smooth edge to a patch joins it as a leaf (``attach_leaves``);
    the others are patches of their own. Across creases and thin parts a single edge's dot product is near
    zero or wrong, so each pair of neighbouring patches sums ``reflection_agreement`` over every edge
    between them, and a maximum spanning tree of those sums (most confident first) fixes the patches'
    relative signs. Each connected part then faces +z at its top (``upward_flips``). Normals that turn
    gradually across creases (PCA's) leave few edges between patches, and the result is close to one Hoppe
    tree's.
    points, normals (N, 3); idx, rise (N, K) → ((N, 3) oriented normals, (N,) part label of each point)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components, minimum_spanning_tree

    n, k = idx.shape
    cos = edge_cos(normals, idx)
    near = rise < 0.5
    smooth = (cos >= tree_cos(cos, near)) & near
    smooth &= _reverse(smooth, idx)  # both ways: one point with a wrong normal must not join two patches
    interior = interior_points(smooth.sum(1), k)
    leaf_edges = smooth & ~interior[:, None] & interior[idx]
    smooth &= interior[:, None] & interior[idx]
    inside, patch = propagate_signs(points, normals, _mst(points, idx, rise, cos, keep=smooth))
    inside, patch = attach_leaves(inside, patch, idx, cos, leaf_edges)
    rows = np.repeat(np.arange(n), k)[~smooth.ravel()]
    cols = idx[~smooth]
    across = patch[rows] != patch[cols]
    rows, cols = rows[across], cols[across]
    parts = patch
    sign = np.ones(patch.max() + 1, np.int8)
    if len(rows):
        centres = np.empty(points.shape, np.float32)
        for s in range(0, n, ROW_BLOCK):
            blk = slice(s, s + ROW_BLOCK)
            centres[blk] = (points[blk] + points[idx[blk]].sum(1)) / (k + 1)
        votes = np.concatenate(
            [
                reflection_agreement(centres, inside, rows[s : s + EDGE_BLOCK], cols[s : s + EDGE_BLOCK])
                for s in range(0, len(rows), EDGE_BLOCK)
            ]
        )
        m = len(sign)
        agree = coo_matrix((votes, (patch[rows], patch[cols])), shape=(m, m)).tocsr()
        agree = (agree + agree.T).tocsr()
        strength = agree.copy()  # the most confident sums first: the smallest 1 / |sum|
        strength.data = 1.0 / (np.abs(strength.data) + 1e-9)
        tree = minimum_spanning_tree(strength)
        tree = tree.maximum(tree.T).tocsr()
        _, comp = connected_components(tree, directed=False)
        roots = np.unique(comp, return_index=True)[1]
        sign = _tree_signs(
            tree,
            roots,
            np.ones(len(roots), np.int8),
            lambda a, b: np.where(_entries(agree, b, a) < 0, -1, 1),
        )
        parts = comp[patch]
    out = inside * sign[patch, None]
    flip = upward_flips(points, out, parts)
    return (out * np.where(flip[parts], -1, 1)[:, None]).astype(np.float32), parts


def _tops(points: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Index of the highest point (largest z) of each part, in label order; (N, 3), (N,) labels 0..P−1."""
    order = np.lexsort((points[:, 2], labels))  # by part, then height: the last of each part is its top
    return order[np.r_[np.flatnonzero(np.diff(labels[order])), len(points) - 1]]


def upward_flips(points: np.ndarray, normals: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(P,) bool: the parts (labels 0..P−1 of (N, 3) points) whose normals face down at their top: the
    z-components of the normals of each part's highest ``TOP_CAP`` of points (its highest point at least)
    sum below zero. For outward normals of an evenly sampled closed surface that sum is proportional to
    the area of the part's section at that height (divergence theorem), positive whatever the normals of
    single points near the top (a corner's, a face leaning out below it); on a height field every outward
    normal points up."""
    order = np.lexsort((points[:, 2], labels))  # by part, then height
    counts = np.bincount(labels)
    size = counts[labels[order]]
    rank = np.arange(len(order)) - (np.cumsum(counts) - counts)[labels[order]]  # height rank in its part
    sel = order[rank >= np.floor((1.0 - TOP_CAP) * size)]  # the part's top point always among them
    return np.bincount(labels[sel], weights=normals[sel, 2], minlength=len(counts)) < 0


def _tree_signs(tree, roots: np.ndarray, root_sign: np.ndarray, relation) -> np.ndarray:
    """(M,) ±1 per node of the forest ``tree`` (M × M CSR): each root in ``roots`` takes its ``root_sign``,
    every other node its parent's sign times ``relation(nodes, parents)`` ((E,) ±1). One breadth-first pass
    over all trees (a virtual root joins the roots), so many small trees cost no more than one."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order

    m = tree.shape[0]
    virtual = coo_matrix((np.ones(len(roots)), (np.full(len(roots), m), roots)), shape=(m + 1, m + 1))
    t = tree.tocoo()
    graph = (coo_matrix((t.data, (t.row, t.col)), shape=(m + 1, m + 1)) + virtual + virtual.T).tocsr()
    bfs, pred = breadth_first_order(graph, m, directed=False, return_predecessors=True)
    sign = np.zeros(m + 1, np.int8)
    sign[roots] = root_sign
    nodes = bfs[1:]
    parents = pred[nodes]
    inner = parents != m
    rel = np.ones(len(nodes), np.int8)
    rel[inner] = relation(nodes[inner], parents[inner])
    for node, parent, f in zip(nodes[inner].tolist(), parents[inner].tolist(), rel[inner].tolist()):
        sign[node] = sign[parent] * f
    return sign[:m]


def propagate_signs(points: np.ndarray, normals: np.ndarray, tree) -> Tuple[np.ndarray, np.ndarray]:
    """Consistent signs by propagation over a spanning ``tree`` of the points (``_mst``; Hoppe et al. 1992).

    Each connected part is rooted at its highest point, whose normal is set to face +z, and every other
    point takes its parent's sign times the sign of their normals' dot product.
    points, normals (N, 3) → ((N, 3) oriented normals, (N,) part label of each point)."""
    from scipy.sparse.csgraph import connected_components

    _, labels = connected_components(tree, directed=False)
    roots = _tops(points, labels)
    sign = _tree_signs(
        tree,
        roots,
        np.where(normals[roots, 2] < 0, -1, 1),
        lambda a, b: np.where(np.sum(normals[a] * normals[b], axis=1) < 0, -1, 1),
    )
    return (normals * sign[:, None]).astype(np.float32), labels


def orient_mst(points: np.ndarray, normals: np.ndarray, k: int = 16) -> np.ndarray:
    """Consistent orientation over minimum spanning trees (Hoppe et al. 1992) inside smooth patches, and
    between patches by their votes (``orient_patches``); each part faces up at its top.
    points, normals (N, 3) → (N, 3).
    (Open3D's orient_normals_consistent_tangent_plane does the same but can stall on planes.)"""
    return orient_patches(points, normals, *_neighbourhood(points, normals, k))[0]


def sign_vote(
    points: np.ndarray, normals: np.ndarray, k: int = 16, rounds: int = 5, neighbours=None
) -> np.ndarray:
    """Flip each normal that disagrees with the sum of its k nearest neighbours' near its tangent plane
    (``tangent_neighbours``, or ``neighbours`` when the caller has them), ``rounds`` times or until none
    flips: removes isolated sign errors. A |cos|-weighted vote among the neighbours whose normals lie
    within 60° of the point's as lines (|cos| ≥ ``VOTE_COS``): one further off, across a crease, says
    nothing of the sign, and many of them (a sparse cap's rim among a dense wall's points, each nearly
    perpendicular to the cap's normal) outvote the cap's own. (N, 3) → (N, 3)."""
    idx, near = neighbours if neighbours is not None else tangent_neighbours(points, normals, k)
    out = normals.astype(np.float32).copy()
    flip = np.zeros(len(out), bool)
    for _ in range(rounds):
        for s in range(0, len(out), ROW_BLOCK):  # blocks: temporaries of ROW_BLOCK × k × 3
            blk = slice(s, s + ROW_BLOCK)
            dots = np.einsum("nd,nkd->nk", out[blk], out[idx[blk]])
            flip[blk] = (dots * (near[blk] & (np.abs(dots) >= VOTE_COS))).sum(1) < 0
        if not flip.any():
            break
        out[flip] = -out[flip]
    return out


def view_cosines(points: np.ndarray, normals: np.ndarray, viewpoint: np.ndarray) -> np.ndarray:
    """(N,) cosine between each normal and the direction to its sensor ((3,) or (N, 3) positions)."""
    d = np.asarray(viewpoint, np.float32).reshape(-1, 3) - points
    return np.sum(d * normals, axis=1) / np.maximum(
        np.linalg.norm(d, axis=1) * np.linalg.norm(normals, axis=1), 1e-30
    )


def _orient_every_point(
    points, normals, viewpoint, k: int, vote_rounds: int, warn_above: float
) -> np.ndarray:
    """``orient_propagate`` on every point: minimum-spanning-tree propagation per connected part; each part's
    sign then comes from its scanners when they are known (the |cos|-weighted majority of its points faces
    the scanner that saw them), else from its top facing +z (``upward_flips``); then a local sign vote.
    (Letting scanners decide smaller patches cut at weak links of the tree measured worse: grazing views
    outvote the tree.) A part with more than ``warn_above`` of its points uncertain
    (``orientation_uncertainty``) is named in a warning. points, normals (N, 3); viewpoint (3,) or (N, 3)
    or None → (N, 3)."""
    idx, rise = _neighbourhood(points, normals, k)
    near = (idx, rise < 0.5)  # tangent_neighbours, from the same query
    out, labels = orient_patches(points, normals, idx, rise)
    if viewpoint is not None:  # each connected part takes the sign its scanners give
        cos = view_cosines(points, out, viewpoint)
        score = np.bincount(labels, weights=cos * np.abs(cos), minlength=labels.max() + 1)
        out = np.where((score[labels] < 0)[:, None], -out, out)
    out = sign_vote(points, out, k, vote_rounds, neighbours=near)
    bad = orientation_uncertainty(points, out, k, per_point=True, neighbours=near)
    counts = np.bincount(labels)
    frac = np.bincount(labels, weights=bad, minlength=len(counts)) / np.maximum(counts, 1)
    for part in np.flatnonzero((frac > warn_above) & (counts >= 50)):
        centre = points[labels == part].mean(0)
        log.warning(
            "orientation: part %d (%d points around %s) is uncertain: %.0f%% of its signs are not confirmed "
            "by their neighbours",
            part,
            counts[part],
            np.array2string(centre, precision=3),
            100 * frac[part],
        )
    return out


def coarse_factor(points: np.ndarray) -> int:
    """How many points share one sign decision: f = ⌊noise ratio / ``COARSE_RATIO``⌋ (``cloud_noise_ratio``,
    32 neighbours), at least 1, at most N / ``COARSE_MIN_POINTS``. The ratio is 2σ²/r² for noise σ in
    neighbourhoods of radius r, and r² grows as f on 1 in f points. (N, 3) → int."""
    if len(points) < 2 * COARSE_MIN_POINTS:
        return 1
    f = int(cloud_noise_ratio(points, 32) / COARSE_RATIO)
    return max(1, min(f, len(points) // COARSE_MIN_POINTS))


def normal_axes(normals: np.ndarray) -> np.ndarray:
    """(Q, K, 3) unoriented normals → (Q, 3): the principal axis of each row's Σ n nᵀ, their mean line
    whatever their signs."""
    n = normals.astype(np.float64)
    return np.linalg.eigh(np.einsum("qki,qkj->qij", n, n))[1][..., :, 2].astype(np.float32)


def orient_propagate(
    points: np.ndarray,
    normals: np.ndarray,
    viewpoint: Optional[np.ndarray] = None,
    k: int = 16,
    vote_rounds: int = 5,
    warn_above: float = 0.25,
    coarse: Optional[int] = None,
    stats: Optional[dict] = None,
) -> np.ndarray:
    """``_orient_every_point`` at the scale the noise allows. Where the noise is large against the point
    spacing (a dense noisy scan), a point's 16 nearest neighbours lie across the noisy shell rather than
    along the surface, and propagation between them flips whole regions. Then 1 in f points along a Morton
    curve (f = ``coarse``, or ``coarse_factor``) are oriented, each with the mean line of its 8f nearest
    points' normals (``normal_axes``), and every point takes the sign that agrees with the sum of its 8
    nearest oriented ones. points, normals (N, 3); viewpoint (3,) or (N, 3) or None → (N, 3).
    ``stats``, when given, receives ``coarse_factor``: f (1: every point oriented)."""
    f = coarse_factor(points) if coarse is None else int(coarse)
    if stats is not None:
        stats["coarse_factor"] = max(f, 1)
    if f <= 1:
        return _orient_every_point(points, normals, viewpoint, k, vote_rounds, warn_above)
    sub = np.sort(spatial_order(points)[::f])
    axes = np.empty((len(sub), 3), np.float32)
    step = max(1, 4 * EDGE_BLOCK // (8 * f))  # blocks: temporaries of 4 EDGE_BLOCK × 3 (one tree each)
    for s in range(0, len(sub), step):
        axes[s : s + step] = normal_axes(normals[knn(points, points[sub[s : s + step]], 8 * f)])
    vp = viewpoint
    if vp is not None and np.ndim(vp) == 2 and len(vp) == len(points):
        vp = np.asarray(vp)[sub]
    signs = _orient_every_point(points[sub], axes, vp, k, vote_rounds, warn_above)
    out = np.asarray(normals, np.float32).copy()
    for s in range(0, len(out), EDGE_BLOCK // 8):
        blk = slice(s, s + EDGE_BLOCK // 8)
        ref = signs[knn(points[sub], points[blk], 8)].sum(1)
        out[blk] *= np.where(np.sum(out[blk] * ref, 1) < 0, -1.0, 1.0)[:, None].astype(np.float32)
    log.info("orientation: signs from 1 in %d points (noisy cloud)", f)
    return out


def orient_viewpoint(points: np.ndarray, normals: np.ndarray, viewpoint: np.ndarray) -> np.ndarray:
    """Flip each (N, 3) normal to point towards ``viewpoint``: one (3,) sensor position, or (N, 3), the
    scanner that saw each point."""
    vp = np.asarray(viewpoint, np.float32).reshape(-1, 3)
    s = np.sign(np.sum((vp - points) * normals, axis=1))
    s[s == 0] = 1
    return (normals * s[:, None]).astype(np.float32)


def orient_oracle(normals: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Flip each (N, 3) normal to agree with the (N, 3) ground-truth ``reference``."""
    s = np.sign(np.sum(normals * reference, axis=1))
    s[s == 0] = 1
    return (normals * s[:, None]).astype(np.float32)


@ORIENTERS.register("mst")
@dataclass(frozen=True)
class MSTOrienter:
    """Hoppe propagation over spanning trees inside smooth patches; votes across creases sign the patches."""

    k: int = 16

    def __post_init__(self):
        if self.k < 2:
            raise ConfigError("orient mst: k must be at least 2")

    def orient(self, points, normals, viewpoint=None, **kw) -> np.ndarray:
        return orient_mst(points, normals, self.k)


@ORIENTERS.register("viewpoint")
@dataclass(frozen=True)
class ViewpointOrienter:
    """Each normal faces the sensor: ``viewpoint`` x, y, z, else the scan's own sensor origin."""

    viewpoint: Optional[Sequence[float]] = None

    def __post_init__(self):
        if self.viewpoint is not None and (
            len(self.viewpoint) != 3 or not np.isfinite(np.asarray(self.viewpoint, float)).all()
        ):
            raise ConfigError(
                f"orient viewpoint: expected three finite numbers x, y, z, got {self.viewpoint!r}"
            )

    def orient(self, points, normals, viewpoint=None, **kw) -> np.ndarray:
        vp = self.viewpoint if self.viewpoint is not None else viewpoint
        if vp is None:
            raise InputError("orient viewpoint: the scan has no sensor origin; give a viewpoint x,y,z")
        return orient_viewpoint(points, normals, np.asarray(vp, np.float32))


@ORIENTERS.register("oracle")
@dataclass(frozen=True)
class OracleOrienter:
    """The sign of the ground-truth normal (for comparing estimators, not for scans)."""

    needs_reference = True

    def orient(self, points, normals, viewpoint=None, reference=None, **kw) -> np.ndarray:
        if reference is None:
            raise InputError("orient oracle: needs ground truth (a built-in shape or --gt MESH)")
        return orient_oracle(normals, np.nan_to_num(reference))


@ORIENTERS.register("propagate")
@dataclass(frozen=True)
class PropagateOrienter:
    """MST propagation per part, each part's sign from its scanners when known, then a local sign vote."""

    k: int = 16
    vote_rounds: int = 5
    coarse: Optional[int] = None  # 1 in f points decide the signs; None: from the noise (coarse_factor)

    def __post_init__(self):
        MSTOrienter(self.k)
        if self.vote_rounds < 0:
            raise ConfigError("orient propagate: vote_rounds must be >= 0")
        if self.coarse is not None and (not isinstance(self.coarse, int) or self.coarse < 1):
            raise ConfigError(f"orient propagate: coarse must be a whole number >= 1, got {self.coarse!r}")

    def orient(self, points, normals, viewpoint=None, stats=None, **kw) -> np.ndarray:
        """``stats``, when given, receives what was decided (``coarse_factor``)."""
        return orient_propagate(
            points, normals, viewpoint, self.k, self.vote_rounds, coarse=self.coarse, stats=stats
        )


@ORIENTERS.register("auto")
@dataclass(frozen=True)
class AutoOrienter(PropagateOrienter):
    """The default: ``propagate``, which uses the scan's sensor positions (PCD VIEWPOINT, per-point scanners)
    when it has them."""

    def choice(self, viewpoint) -> str:
        return "propagate with sensor positions" if viewpoint is not None else "propagate"


@ORIENTERS.register("none")
@dataclass(frozen=True)
class NoOrienter:
    """Signs left as the estimator gave them."""

    def orient(self, points, normals, viewpoint=None, **kw) -> np.ndarray:
        return normals
