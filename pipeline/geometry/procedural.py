"""Random CAD-like parts with exact triangle meshes, for training data with many sharp features.

A part is a stack of rings extruded from a random profile: a star-shaped polygon whose edges are
straight or bulged into smooth arcs (convex or concave), with an optional taper (slanted side walls,
so dihedral angles other than 90°) and an optional chamfer on the top rim; randomly rotated.
Everything is seeded: the same seed gives the same part.
"""

from __future__ import annotations

from typing import List, Tuple

import numpy as np

from cmgpipe.core.data import Mesh


def random_profile(rng: np.random.Generator, arc_points: int = 24) -> np.ndarray:
    """(P, 2) closed counter-clockwise profile, star-shaped about the origin."""
    n = int(rng.integers(4, 9))
    gaps = rng.uniform(0.5, 1.5, n)
    ang = np.cumsum(gaps / gaps.sum() * 2 * np.pi) + rng.uniform(0, 2 * np.pi)
    rad = rng.uniform(0.55, 1.0, n)
    corners = np.c_[rad * np.cos(ang), rad * np.sin(ang)]
    pts: List[np.ndarray] = []
    for i in range(n):
        a, b = corners[i], corners[(i + 1) % n]
        if rng.random() < 0.35:  # a smooth bulge between two creases
            t = np.linspace(0, 1, arc_points, endpoint=False)
            edge = b - a
            out = np.array([edge[1], -edge[0]]) / np.linalg.norm(edge)  # outward for a CCW polygon
            h = rng.uniform(-0.12, 0.2) * np.linalg.norm(edge)
            pts.append(a + t[:, None] * edge + (h * np.sin(np.pi * t))[:, None] * out)
        else:
            pts.append(a[None])
    profile = np.vstack(pts)
    theta = np.unwrap(np.arctan2(profile[:, 1], profile[:, 0]))
    if np.any(np.diff(theta) <= 0):  # a deep concave bulge broke star-shapedness: use the corners
        return corners
    return profile


def _rings_mesh(profile: np.ndarray, rings: List[Tuple[float, float]]) -> Tuple[np.ndarray, np.ndarray]:
    """Side walls between consecutive (z, scale) rings of ``profile`` plus two fan caps."""
    p = len(profile)
    verts = [np.c_[s * profile, np.full(p, z)] for z, s in rings]
    r = len(rings)
    verts = np.vstack(verts + [[[0.0, 0.0, rings[0][0]], [0.0, 0.0, rings[-1][0]]]])
    i = np.arange(p)
    j = (i + 1) % p
    faces = []
    for k in range(r - 1):
        lo, hi = k * p, (k + 1) * p
        faces += [np.c_[lo + i, lo + j, hi + j], np.c_[lo + i, hi + j, hi + i]]
    cb, ct = r * p, r * p + 1
    top = (r - 1) * p
    faces += [np.c_[np.full(p, cb), j, i], np.c_[np.full(p, ct), top + i, top + j]]
    return verts, np.vstack(faces)


def random_cad_part(rng: np.random.Generator, name: str = "cad") -> Mesh:
    """One random part (see the module docstring) → Mesh."""
    profile = random_profile(rng)
    height = rng.uniform(0.3, 1.2)
    taper = rng.uniform(0.6, 1.0) if rng.random() < 0.5 else 1.0
    rings = [(0.0, 1.0)]
    if rng.random() < 0.5:  # chamfered top rim
        c = rng.uniform(0.05, 0.2) * height
        rings += [
            (height - c, 1.0 - (1.0 - taper) * (height - c) / height),
            (height, taper - rng.uniform(0.05, 0.15)),
        ]
    else:
        rings += [(height, taper)]
    v, f = _rings_mesh(profile, rings)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return Mesh((v - v.mean(0)) @ q.T, f, meta={"shape": name})


def random_cad_parts(count: int, seed: int = 0) -> List[Mesh]:
    """``count`` parts from one seed, named cad<seed>_<i>."""
    rng = np.random.default_rng([seed, 8191])
    return [random_cad_part(rng, f"cad{seed}_{i}") for i in range(count)]
