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
from cmgpipe.geometry.neighbours import edge_rise, knn, tangent_neighbours

log = logging.getLogger(__name__)
EDGE_BLOCK = 1 << 20  # edges per block of the tree's weight computation
ROW_BLOCK = 1 << 16  # points per block of the sign vote


def _mst(points: np.ndarray, normals: np.ndarray, idx: np.ndarray, rise: np.ndarray):
    """Symmetric minimum spanning tree (CSR) of the graph joining each point to its neighbours ``idx``
    (N, K). Edge weight 1 − |<n_i, n_j>| (Hoppe), plus ``rise`` (N, K) (``edge_rise``: an edge through a thin
    part joins its two sides, whose normals are parallel but opposite), plus a tiny length term so that
    planar regions keep distinct weights."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import minimum_spanning_tree

    n, k = idx.shape
    index = np.int32 if n < 2**31 else np.int64
    rows = np.repeat(np.arange(n, dtype=index), k)
    cols = idx.ravel().astype(index)
    cos = np.empty(n * k, np.float32)
    length = np.empty(n * k, np.float32)
    for s in range(0, n * k, EDGE_BLOCK):  # blocks: temporaries of EDGE_BLOCK × 3, not N·K × 3
        r, c = rows[s : s + EDGE_BLOCK], cols[s : s + EDGE_BLOCK]
        cos[s : s + EDGE_BLOCK] = np.abs(np.sum(normals[r] * normals[c], axis=1))
        length[s : s + EDGE_BLOCK] = np.linalg.norm(points[c] - points[r], axis=1)
    w = (1.0 - cos) + rise.ravel() + 1e-6 + 1e-3 * length / max(length.max(), 1e-30)
    del cos, length
    g = coo_matrix((w, (rows, cols)), shape=(n, n)).tocsr()
    tree = minimum_spanning_tree(g.maximum(g.T))
    return tree.maximum(tree.T).tocsr()


def _neighbourhood(points: np.ndarray, normals: np.ndarray, k: int):
    """(idx (N, k−1), rise (N, k−1)): the one kNN query every step of an orientation shares."""
    idx = knn(points, points, int(min(k, len(points))))[:, 1:]
    return idx, edge_rise(points, normals, idx)


def propagate_signs(points: np.ndarray, normals: np.ndarray, tree) -> Tuple[np.ndarray, np.ndarray]:
    """Consistent signs by propagation over a spanning ``tree`` of the points (``_mst``; Hoppe et al. 1992).

    Each connected part is rooted at its highest point, whose normal is set to face +z, and every other
    point takes its parent's sign times the sign of their normals' dot product. One breadth-first pass over
    all parts (a virtual root joins the part roots), so many small parts cost no more than one.
    points, normals (N, 3) → ((N, 3) oriented normals, (N,) part label of each point)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, connected_components

    n = len(points)
    _, labels = connected_components(tree, directed=False)
    order = np.lexsort((points[:, 2], labels))  # by part, then height: the last of each part is its top
    roots = order[np.r_[np.flatnonzero(np.diff(labels[order])), n - 1]]
    root_sign = np.zeros(n, np.int8)
    root_sign[roots] = np.where(normals[roots, 2] < 0, -1, 1)
    virtual = coo_matrix((np.ones(len(roots)), (np.full(len(roots), n), roots)), shape=(n + 1, n + 1))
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
        sign[node] = root_sign[node] if parent == n else sign[parent] * f
    return (normals * sign[:n, None]).astype(np.float32), labels


def orient_mst(points: np.ndarray, normals: np.ndarray, k: int = 16) -> np.ndarray:
    """Consistent orientation over a minimum spanning tree (Hoppe et al. 1992): signs flow from each
    connected part's highest point, whose normal is set to point up (+z). points, normals (N, 3) → (N, 3).
    (Open3D's orient_normals_consistent_tangent_plane does the same but can stall on planes.)"""
    return propagate_signs(points, normals, _mst(points, normals, *_neighbourhood(points, normals, k)))[0]


def sign_vote(
    points: np.ndarray, normals: np.ndarray, k: int = 16, rounds: int = 5, neighbours=None
) -> np.ndarray:
    """Flip each normal that disagrees with the sum of its k nearest neighbours' near its tangent plane
    (|cos|-weighted vote; ``tangent_neighbours``, or ``neighbours`` when the caller has them), ``rounds``
    times or until none flips: removes isolated sign errors. (N, 3) → (N, 3)."""
    idx, near = neighbours if neighbours is not None else tangent_neighbours(points, normals, k)
    out = normals.astype(np.float32).copy()
    flip = np.zeros(len(out), bool)
    for _ in range(rounds):
        for s in range(0, len(out), ROW_BLOCK):  # blocks: temporaries of ROW_BLOCK × k × 3
            blk = slice(s, s + ROW_BLOCK)
            flip[blk] = (np.einsum("nd,nkd->nk", out[blk], out[idx[blk]]) * near[blk]).sum(1) < 0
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
    idx, rise = _neighbourhood(points, normals, k)
    near = (idx, rise < 0.5)  # tangent_neighbours, from the same query
    out, labels = propagate_signs(points, normals, _mst(points, normals, idx, rise))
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
