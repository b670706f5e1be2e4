"""Built-in shapes with exact triangle meshes (the embedded default; no files needed).

Every builder returns a ``Mesh`` in its natural units; lengths given by users are fractions
of the mesh's bbox diagonal, so the scale does not matter.
"""

from __future__ import annotations

from typing import Callable, Dict, Tuple

import numpy as np

from cmgpipe.core.data import Mesh
from cmgpipe.core.errors import ConfigError


def _icosphere(subdivisions: int = 5) -> Tuple[np.ndarray, np.ndarray]:
    """(V, 3) unit-sphere vertices and (F, 3) faces: an icosahedron, midpoint-subdivided."""
    t = (1 + 5**0.5) / 2
    v = np.array(
        [
            [-1, t, 0],
            [1, t, 0],
            [-1, -t, 0],
            [1, -t, 0],
            [0, -1, t],
            [0, 1, t],
            [0, -1, -t],
            [0, 1, -t],
            [t, 0, -1],
            [t, 0, 1],
            [-t, 0, -1],
            [-t, 0, 1],
        ],
        float,
    )
    f = np.array(
        [
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ]
    )
    for _ in range(subdivisions):
        edges = np.sort(np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = len(v) + inv.reshape(3, -1).T  # (F, 3): midpoints of edges 01, 12, 20
        v = np.vstack([v, 0.5 * (v[uniq[:, 0]] + v[uniq[:, 1]])])
        a, b, c = f.T
        ab, bc, ca = mid.T
        f = np.vstack([np.c_[a, ab, ca], np.c_[ab, b, bc], np.c_[ca, bc, c], np.c_[ab, bc, ca]])
    return v / np.linalg.norm(v, axis=1, keepdims=True), f


def sphere() -> Mesh:
    v, f = _icosphere(5)
    return Mesh(v, f, meta={"shape": "sphere"})


def torus() -> Mesh:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_torus(
        torus_radius=1.0, tube_radius=0.35, radial_resolution=160, tubular_resolution=64
    )
    return Mesh.from_open3d(m, shape="torus")


def box() -> Mesh:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_box(2.0, 1.4, 1.0)
    m.translate((-1.0, -0.7, -0.5))
    return Mesh.from_open3d(m, shape="box")


def cylinder() -> Mesh:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_cylinder(radius=0.6, height=2.0, resolution=160, split=8)
    return Mesh.from_open3d(m, shape="cylinder")


def _extrude(profile: np.ndarray, centre: np.ndarray, z0: float, z1: float) -> Tuple[np.ndarray, np.ndarray]:
    """Extrude a closed, counter-clockwise 2-D profile (P, 2), star-shaped about ``centre``."""
    p = len(profile)
    bottom = np.c_[profile, np.full(p, z0)]
    top = np.c_[profile, np.full(p, z1)]
    verts = np.vstack([bottom, top, [[*centre, z0], [*centre, z1]]])
    cb, ct = 2 * p, 2 * p + 1
    i = np.arange(p)
    j = (i + 1) % p
    sides = np.vstack([np.c_[i, j, p + j], np.c_[i, p + j, p + i]])
    caps = np.vstack([np.c_[np.full(p, cb), j, i], np.c_[np.full(p, ct), p + i, p + j]])
    return verts, np.vstack([sides, caps])


def fandisk() -> Mesh:
    """CAD part: extruded profile with a smooth bump, creases, a chamfer and 90° edges."""
    arc_t = np.linspace(0.0, np.pi, 96)
    cx, half = 0.2, 0.6
    arc = np.c_[
        cx + half * np.cos(arc_t), 0.7 + 0.3 * np.sin(arc_t)
    ]  # smooth elliptic bump, (0.8,0.7)→(-0.4,0.7)
    profile = np.vstack(
        [[[-1.0, 0.0], [1.0, 0.0], [1.0, 0.5], [0.8, 0.7]], arc[1:-1], [[-0.4, 0.7], [-1.0, 0.7]]]
    )
    v, f = _extrude(profile, np.array([0.0, 0.35]), -0.6, 0.6)
    return Mesh(v, f, meta={"shape": "fandisk"})


def star() -> Mesh:
    """Smooth star: a sphere with six rounded spikes along the axes."""
    v, f = _icosphere(5)
    axes = np.vstack([np.eye(3), -np.eye(3)])
    r = 1.0 + 0.9 * (np.clip(v @ axes.T, 0, None) ** 8).sum(axis=1)
    return Mesh(v * r[:, None], f, meta={"shape": "star"})


def sheet() -> Mesh:
    """Open height-field sheet z = 0.15 sin(πx) cos(1.5πy) over [-1, 1]²."""
    n = 160
    x, y = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n), indexing="ij")
    z = 0.15 * np.sin(np.pi * x) * np.cos(1.5 * np.pi * y)
    v = np.c_[x.ravel(), y.ravel(), z.ravel()]
    a = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    f = np.vstack([np.c_[a, a + n, a + n + 1], np.c_[a, a + n + 1, a + 1]])
    return Mesh(v, f, meta={"shape": "sheet"})


def genus2() -> Mesh:
    """Genus-2 closed surface: a double torus, the zero set of an implicit polynomial."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.create_implicit_surface(
        voxelsize=0.025,
        minx=-1.6,
        miny=-1.0,
        minz=-0.5,
        maxx=1.6,
        maxy=1.0,
        maxz=0.5,
        expr="((x*x+y*y)^2 - 1.5*x*x + y*y)^2 + 4*z*z - 0.12",
    )
    ms.meshing_remove_duplicate_vertices()
    m = ms.current_mesh()
    return Mesh(m.vertex_matrix(), m.face_matrix(), meta={"shape": "genus2"})


SHAPES: Dict[str, Tuple[Callable[[], Mesh], str]] = {
    "sphere": (sphere, "unit sphere (icosphere, 20k faces): normals are the positions"),
    "torus": (torus, "torus R=1, r=0.35: smooth, two curvature signs"),
    "box": (box, "2 x 1.4 x 1 box: planar faces and 90-degree sharp edges"),
    "cylinder": (cylinder, "capped cylinder r=0.6, h=2: smooth side, sharp circular rims"),
    "fandisk": (
        fandisk,
        "fandisk-like CAD part: extruded profile with a smooth bump, creases, a chamfer and sharp edges",
    ),
    "star": (star, "smooth star: sphere with six rounded spikes (high curvature)"),
    "sheet": (sheet, "open height-field sheet z = 0.15 sin(pi x) cos(1.5 pi y): boundary, no inside"),
    "genus2": (genus2, "genus-2 double torus (implicit surface, marching cubes)"),
}


def shape_names() -> list:
    return list(SHAPES)


def make_shape(name: str) -> Mesh:
    """Build the built-in shape ``name`` → Mesh; unknown names list the valid ones."""
    try:
        builder, _ = SHAPES[name]
    except KeyError:
        raise ConfigError(f"unknown shape {name!r}; valid names: {', '.join(SHAPES)}") from None
    return builder()
