"""Orientation: Poisson needs consistently oriented normals; estimators give unoriented ones.

``mst`` (Open3D consistent tangent plane), ``viewpoint`` (towards a sensor position),
``oracle`` (sign from ground truth, for fair estimator comparisons) and ``none``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from pipeline.data import State
from pipeline.errors import ConfigError, InputError
from pipeline.registry import STAGES
from pipeline.stage import Stage
from stages.reference import reference_normals

log = logging.getLogger(__name__)
METHODS = ("auto", "mst", "viewpoint", "oracle", "none")


def orient_mst(points: np.ndarray, normals: np.ndarray, k: int = 16) -> np.ndarray:
    """Consistent orientation by propagation over a minimum spanning tree (Hoppe et al. 1992).

    Edges join k nearest neighbours with weight 1 − |<n_i, n_j>| (plus a tiny length term so
    planar regions keep distinct weights); signs flow from each component's highest point,
    whose normal is set to point up (+z). points, normals (N, 3) → (N, 3) oriented normals.
    (Open3D's orient_normals_consistent_tangent_plane does the same but can stall on planes.)
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

    from models.base import knn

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


def orientation_error_rate(normals: np.ndarray, reference: np.ndarray) -> float:
    """Fraction of (N, 3) normals pointing against the reference (negative dot)."""
    ok = np.isfinite(reference).all(axis=1) & (np.abs(normals).sum(axis=1) > 0)
    return float(np.mean(np.sum(normals[ok] * reference[ok], axis=1) < 0)) if ok.any() else float("nan")


@dataclass(frozen=True)
class Orient(Stage):
    """Orient the cloud's normals. ``viewpoint`` defaults to the cloud's sensor origin; ``auto`` is
    ``viewpoint`` when the scan carries a sensor origin (PCD VIEWPOINT) and ``mst`` otherwise."""

    method: str = "auto"
    k: int = 16
    viewpoint: Optional[Sequence[float]] = None
    type_name = "orient"

    def validate(self):
        if self.method not in METHODS:
            raise ConfigError(f"unknown orientation {self.method!r}; valid: {', '.join(METHODS)}")

    def apply(self, state: State) -> State:
        self.validate()
        cloud = state.require_cloud()
        if cloud.normals is None:
            raise InputError("orient: the cloud has no normals (add a normals stage first)")
        n = cloud.normals
        ref = None
        method = self.resolved(cloud)
        if method == "mst":
            n = orient_mst(cloud.points, n, self.k)
        elif method == "viewpoint":
            vp = self.viewpoint if self.viewpoint is not None else cloud.origin
            if vp is None:
                raise InputError("orient viewpoint: the scan has no sensor origin; give a viewpoint x,y,z")
            n = orient_viewpoint(cloud.points, n, np.asarray(vp, np.float32))
        elif method == "oracle":
            ref = reference_normals(state)
            if ref is None:
                raise InputError("orient oracle: needs ground truth (a built-in shape or --gt MESH)")
            n = orient_oracle(n, np.nan_to_num(ref))
        state = state.replace(cloud=cloud.replace(normals=n))
        if self.method != "none":
            ref = ref if ref is not None else reference_normals(state)
            if ref is not None:
                state = state.with_metrics(orientation_error_rate=orientation_error_rate(n, ref))
        return state

    def resolved(self, cloud) -> str:
        if self.method == "auto":
            return "viewpoint" if (self.viewpoint is not None or cloud.origin is not None) else "mst"
        return self.method

    def summary(self, state):
        e = state.metrics.get("orientation_error_rate")
        return f"{self.resolved(state.cloud)}" + (f", {100 * e:.2f}% against ground truth" if e is not None else "")


STAGES.register("orient")(Orient)
