"""Orienters: Poisson needs consistently oriented normals; estimators give unoriented ones.

- ``mst``: sign propagation over a minimum spanning tree of the kNN graph (Hoppe et al. 1992). Assumes a
  sampled surface whose neighbours agree; O(N k log N). Each connected part's highest point faces +z.
- ``propagate``: ``mst``, then each part's sign from its scanners when they are known (the |cos|-weighted
  majority of its points faces the scanner that saw them), then a local sign vote that removes isolated
  flips; parts whose signs stay uncertain are named in a warning. Same cost as ``mst`` plus two kNN passes.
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
from cmgpipe.geometry.neighbours import knn, tangent_neighbours

log = logging.getLogger(__name__)


def _mst(points: np.ndarray, normals: np.ndarray, k: int):
    """Symmetric minimum spanning tree (CSR) of the kNN graph. Edge weight 1 − |<n_i, n_j>| (Hoppe), plus how
    steeply the edge leaves the tangent plane, |<p_j − p_i, n_i>| / |p_j − p_i| (an edge through a thin
    part joins its two sides, whose normals are parallel but opposite), plus a tiny length term so that
    planar regions keep distinct weights."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import minimum_spanning_tree

    n = len(points)
    k = int(min(k, n))
    idx = knn(points, points, k)[:, 1:]
    rows = np.repeat(np.arange(n), k - 1)
    cols = idx.ravel()
    cos = np.abs(np.sum(normals[rows] * normals[cols], axis=1))
    d = points[cols] - points[rows]
    length = np.linalg.norm(d, axis=1)
    rise = np.abs(np.sum(d * normals[rows], axis=1)) / np.maximum(length, 1e-30)  # leaves the tangent plane
    w = (1.0 - cos) + rise + 1e-6 + 1e-3 * length / max(length.max(), 1e-30)
    g = coo_matrix((w, (rows, cols)), shape=(n, n)).tocsr()
    tree = minimum_spanning_tree(g.maximum(g.T))
    return tree.maximum(tree.T).tocsr()


def propagate_signs(
    points: np.ndarray,
    normals: np.ndarray,
    k: int = 16,
    anchors: Optional[np.ndarray] = None,
    anchor_signs: Optional[np.ndarray] = None,
    tree=None,
) -> Tuple[np.ndarray, np.ndarray]:
    """Consistent signs by propagation over the kNN graph's minimum spanning tree (Hoppe et al. 1992).

    With ``anchors`` ((A,) indices whose sign is known: ``anchor_signs`` (A,) ±1 times the given normal),
    every anchor is a source and every other point takes its sign from the nearest anchor along the tree,
    so an error cannot travel far. A part of the tree without anchors is rooted at its highest point,
    whose normal is set to face +z. One breadth-first pass over all parts (a virtual root joins the
    sources). points, normals (N, 3) → ((N, 3) oriented normals, (N,) part label of each point)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, connected_components

    n = len(points)
    tree = _mst(points, normals, k) if tree is None else tree
    ncomp, labels = connected_components(tree, directed=False)
    src_sign = np.zeros(n, np.int8)
    if anchors is not None and len(anchors):
        src_sign[anchors] = np.where(np.asarray(anchor_signs) < 0, -1, 1)
    has_anchor = np.zeros(ncomp, bool)
    has_anchor[labels[src_sign != 0]] = True
    order = np.lexsort((points[:, 2], labels))  # by part, then height: the last of each part is its top
    last = np.r_[np.flatnonzero(np.diff(labels[order])), n - 1]
    tops = order[last]
    tops = tops[~has_anchor[labels[tops]]]
    src_sign[tops] = np.where(normals[tops, 2] < 0, -1, 1)
    sources = np.flatnonzero(src_sign)
    virtual = coo_matrix((np.ones(len(sources)), (np.full(len(sources), n), sources)), shape=(n + 1, n + 1))
    t = tree.tocoo()
    graph = (coo_matrix((t.data, (t.row, t.col)), shape=(n + 1, n + 1)) + virtual + virtual.T).tocsr()
    bfs, pred = breadth_first_order(graph, n, directed=False, return_predecessors=True)
    sign = np.zeros(n + 1, np.int8)
    nodes = bfs[1:]
    parents = pred[nodes]
    same = np.ones(len(nodes), np.int8)
    inner = parents != n
    same[inner] = np.where(np.sum(normals[nodes[inner]] * normals[parents[inner]], axis=1) < 0, -1, 1)
    for node, parent, f in zip(nodes.tolist(), parents.tolist(), same.tolist()):
        sign[node] = src_sign[node] if parent == n else sign[parent] * f
    return (normals * sign[:n, None]).astype(np.float32), labels


def orient_mst(points: np.ndarray, normals: np.ndarray, k: int = 16) -> np.ndarray:
    """Consistent orientation over a minimum spanning tree (Hoppe et al. 1992): signs flow from each
    connected part's highest point, whose normal is set to point up (+z). points, normals (N, 3) → (N, 3).
    (Open3D's orient_normals_consistent_tangent_plane does the same but can stall on planes.)"""
    return propagate_signs(points, normals, k)[0]


def sign_vote(points: np.ndarray, normals: np.ndarray, k: int = 16, rounds: int = 5) -> np.ndarray:
    """Flip each normal that disagrees with the sum of its k nearest neighbours' near its tangent plane
    (|cos|-weighted vote; ``tangent_neighbours``), ``rounds`` times or until none flips: removes isolated
    sign errors. (N, 3) → (N, 3)."""
    idx, near = tangent_neighbours(points, normals, k)
    out = normals.astype(np.float32).copy()
    for _ in range(rounds):
        flip = (np.einsum("nd,nkd->nk", out, out[idx]) * near).sum(1) < 0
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


def orient_propagate(
    points: np.ndarray,
    normals: np.ndarray,
    viewpoint: Optional[np.ndarray] = None,
    k: int = 16,
    vote_rounds: int = 5,
    warn_above: float = 0.25,
) -> np.ndarray:
    """Minimum-spanning-tree propagation per connected part; each part's sign then comes from its scanners
    when they are known (the |cos|-weighted majority of its points faces the scanner that saw them), else
    from its highest point facing +z; then a local sign vote. (Letting scanners decide smaller patches cut
    at weak links of the tree measured worse: grazing views outvote the tree.) A part with more than
    ``warn_above`` of its points uncertain (``orientation_uncertainty``) is named in a warning.
    points, normals (N, 3); viewpoint (3,) or (N, 3) or None → (N, 3)."""
    tree = _mst(points, normals, k)
    out, labels = propagate_signs(points, normals, k, tree=tree)
    if viewpoint is not None:  # each connected part takes the sign its scanners give
        cos = view_cosines(points, out, viewpoint)
        score = np.bincount(labels, weights=cos * np.abs(cos), minlength=labels.max() + 1)
        out = np.where((score[labels] < 0)[:, None], -out, out)
    out = sign_vote(points, out, k, vote_rounds)
    bad = orientation_uncertainty(points, out, k, per_point=True)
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
    """Propagation over a minimum spanning tree of the k-nearest-neighbour graph (Hoppe et al.)."""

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

    def __post_init__(self):
        MSTOrienter(self.k)
        if self.vote_rounds < 0:
            raise ConfigError("orient propagate: vote_rounds must be >= 0")

    def orient(self, points, normals, viewpoint=None, **kw) -> np.ndarray:
        return orient_propagate(points, normals, viewpoint, self.k, self.vote_rounds)


@ORIENTERS.register("auto")
@dataclass(frozen=True)
class AutoOrienter:
    """The default: ``propagate``, which uses the scan's sensor positions (PCD VIEWPOINT, per-point scanners)
    when it has them."""

    k: int = 16

    def __post_init__(self):
        MSTOrienter(self.k)

    def choice(self, viewpoint) -> str:
        return "propagate with sensor positions" if viewpoint is not None else "propagate"

    def orient(self, points, normals, viewpoint=None, **kw) -> np.ndarray:
        return orient_propagate(points, normals, viewpoint, self.k)


@ORIENTERS.register("none")
@dataclass(frozen=True)
class NoOrienter:
    """Signs left as the estimator gave them."""

    def orient(self, points, normals, viewpoint=None, **kw) -> np.ndarray:
        return normals
