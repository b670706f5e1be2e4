"""Orienters: Poisson needs consistently oriented normals; estimators give unoriented ones.

- ``mst``: sign propagation over a minimum spanning tree of the kNN graph (Hoppe et al. 1992). Assumes a
  sampled surface whose neighbours agree; cost O(N k log N). Each connected part's highest point faces +z.
- ``viewpoint``: each normal faces a sensor position (the scan's, e.g. PCD ``VIEWPOINT``, or one given).
  Assumes one scanner saw every point; O(N).
- ``oracle``: the sign of the ground-truth normal, for comparing estimators' directions fairly.
- ``auto``: ``viewpoint`` when a sensor position is known, else ``mst``.
- ``none``: signs left as estimated.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from cmgpipe.core.errors import ConfigError, InputError
from cmgpipe.core.registry import ORIENTERS
from cmgpipe.geometry.neighbours import knn


def orient_mst(points: np.ndarray, normals: np.ndarray, k: int = 16) -> np.ndarray:
    """Consistent orientation by propagation over a minimum spanning tree (Hoppe et al. 1992).

    Edges join k nearest neighbours with weight 1 − |<n_i, n_j>| (plus a tiny length term so
    planar regions keep distinct weights); signs flow from each component's highest point,
    whose normal is set to point up (+z). points, normals (N, 3) → (N, 3) oriented normals.
    (Open3D's orient_normals_consistent_tangent_plane does the same but can stall on planes.)
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

    n = len(points)
    k = int(min(k, n))
    idx = knn(points, points, k)[:, 1:]
    rows = np.repeat(np.arange(n), k - 1)
    cols = idx.ravel()
    cos = np.abs(np.sum(normals[rows] * normals[cols], axis=1))
    length = np.linalg.norm(points[rows] - points[cols], axis=1)
    w = (1.0 - cos) + 1e-6 + 1e-3 * length / max(length.max(), 1e-30)
    g = coo_matrix((w, (rows, cols)), shape=(n, n)).tocsr()
    g = g.maximum(g.T)
    tree = minimum_spanning_tree(g)
    tree = tree.maximum(tree.T)
    ncomp, labels = connected_components(tree, directed=False)
    out = normals.astype(np.float32).copy()
    for c in range(ncomp):
        members = np.flatnonzero(labels == c)
        root = members[np.argmax(points[members, 2])]
        if out[root, 2] < 0:
            out[root] = -out[root]
        order, pred = breadth_first_order(tree, root, directed=False, return_predecessors=True)
        flip = np.sum(out[order[1:]] * out[pred[order[1:]]], axis=1) < 0  # relative flips, pre-propagation
        sign = np.ones(n, np.int8)
        for node, parent, f in zip(order[1:], pred[order[1:]], flip):
            sign[node] = -sign[parent] if f else sign[parent]
        out[order] *= sign[order, None]
    return out


def orient_viewpoint(points: np.ndarray, normals: np.ndarray, viewpoint: np.ndarray) -> np.ndarray:
    """Flip each (N, 3) normal to point towards ``viewpoint`` (3,)."""
    s = np.sign(np.sum((viewpoint[None] - points) * normals, axis=1))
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


@ORIENTERS.register("auto")
@dataclass(frozen=True)
class AutoOrienter:
    """``viewpoint`` when the scan carries a sensor origin (PCD VIEWPOINT), else ``mst`` with ``k``."""

    k: int = 16

    def __post_init__(self):
        MSTOrienter(self.k)

    def choice(self, viewpoint) -> str:
        return "viewpoint" if viewpoint is not None else "mst"

    def orient(self, points, normals, viewpoint=None, **kw) -> np.ndarray:
        if viewpoint is not None:
            return orient_viewpoint(points, normals, np.asarray(viewpoint, np.float32))
        return orient_mst(points, normals, self.k)


@ORIENTERS.register("none")
@dataclass(frozen=True)
class NoOrienter:
    """Signs left as the estimator gave them."""

    def orient(self, points, normals, viewpoint=None, **kw) -> np.ndarray:
        return normals
