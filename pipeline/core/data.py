"""Data containers that travel between stages.

``PointCloud`` and ``Mesh`` hold numpy arrays (float32 coordinates, plus a float64 ``offset`` for
georeferenced data: world = points + offset); ``State`` bundles the
current cloud, the reconstruction, the ground truth and the metrics so far (PDAL's PointView).
All containers are frozen dataclasses: stages return new objects via ``replace``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from cmgpipe.core.errors import InputError


def _as_points(a, name: str = "points") -> np.ndarray:
    arr = np.asarray(a, dtype=np.float32)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"{name} must have shape (N, 3), got {arr.shape}")
    return np.ascontiguousarray(arr)


@dataclass(frozen=True)
class PointCloud:
    """A point cloud.

    Attributes:
        points: (N, 3) float32 coordinates.
        normals: (N, 3) float32 unit normals, or None (unoriented unless a stage oriented them).
        colors: (N, 3) float32 in [0, 1], or None.
        gt_normals: (N, 3) float32 annotated normals (before corruption), or None.
        indices: (Q,) int64 query indices (PCPNet ``.pidx``), or None for all points.
        origin: float32 sensor position: (3,) for the whole cloud, or (N, 3), the scanner that saw each
            point (merged multi-view scans); None when unknown.
        meta: free-form metadata (source file, corruption record, ...).
        offset: (3,) float64 added to ``points`` (and ``origin``) to give world coordinates, or None.
            Readers subtract it in float64 from coordinates far from zero (UTM), writers add it back.
    """

    points: np.ndarray
    normals: Optional[np.ndarray] = None
    colors: Optional[np.ndarray] = None
    gt_normals: Optional[np.ndarray] = None
    indices: Optional[np.ndarray] = None
    origin: Optional[np.ndarray] = None
    meta: dict = field(default_factory=dict)
    offset: Optional[np.ndarray] = None

    def __post_init__(self):
        pts = _as_points(self.points)
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "offset", _as_offset(self.offset))
        for name in ("normals", "colors", "gt_normals"):
            val = getattr(self, name)
            if val is not None:
                arr = _as_points(val, name)
                if len(arr) != len(pts):
                    raise InputError(f"{name} has {len(arr)} rows but there are {len(pts)} points")
                object.__setattr__(self, name, arr)
        if self.indices is not None:
            idx = np.asarray(self.indices, dtype=np.int64).reshape(-1)
            if idx.size and (idx.min() < 0 or idx.max() >= len(pts)):
                raise InputError(f"query indices out of range [0, {len(pts)})")
            object.__setattr__(self, "indices", idx)
        if self.origin is not None:
            o = np.asarray(self.origin, np.float32).reshape(-1, 3)
            if len(o) not in (1, len(pts)):
                raise InputError(f"origin has {len(o)} rows; expected 1 or one per point ({len(pts)})")
            object.__setattr__(self, "origin", o[0] if len(o) == 1 and len(pts) != 1 else o)

    def __len__(self) -> int:
        return len(self.points)

    @property
    def query_indices(self) -> np.ndarray:
        """(Q,) int64 indices of the query points (all points when none were given)."""
        return self.indices if self.indices is not None else np.arange(len(self.points))

    def replace(self, **changes) -> "PointCloud":
        return dataclasses.replace(self, **changes)

    def subset(self, keep: np.ndarray) -> "PointCloud":
        """Cloud restricted to ``keep`` ((M,) bool mask or int indices); query indices are remapped."""
        keep = np.asarray(keep)
        idx = np.flatnonzero(keep) if keep.dtype == bool else keep.astype(np.int64)
        pick = lambda a: None if a is None else a[idx]  # noqa: E731
        new_indices = None
        if self.indices is not None:
            remap = -np.ones(len(self.points), np.int64)
            remap[idx] = np.arange(len(idx))
            mapped = remap[self.indices]
            new_indices = mapped[mapped >= 0]
        origin = self.origin[idx] if self.origin is not None and self.origin.ndim == 2 else self.origin
        return dataclasses.replace(
            self,
            origin=origin,
            points=self.points[idx],
            normals=pick(self.normals),
            colors=pick(self.colors),
            gt_normals=pick(self.gt_normals),
            indices=new_indices,
        )

    def bbox_diagonal(self) -> float:
        """Length of the axis-aligned bounding-box diagonal (float)."""
        return bbox_diagonal(self.points)

    def world_points(self) -> np.ndarray:
        """(N, 3) float64 coordinates with the offset added back."""
        return world(self.points, self.offset)

    @classmethod
    def from_open3d(cls, pc, **meta) -> "PointCloud":
        """An ``open3d.geometry.PointCloud`` (points, and normals and colours when it has them)."""
        return cls(
            np.asarray(pc.points, np.float32),
            normals=np.asarray(pc.normals, np.float32) if pc.has_normals() else None,
            colors=np.asarray(pc.colors, np.float32) if pc.has_colors() else None,
            meta=dict(meta),
        )

    def to_open3d(self):
        """An ``open3d.geometry.PointCloud`` in world coordinates (offset added, float64)."""
        import open3d as o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.world_points()))
        if self.normals is not None:
            pc.normals = o3d.utility.Vector3dVector(self.normals.astype(np.float64))
        if self.colors is not None:
            pc.colors = o3d.utility.Vector3dVector(self.colors.astype(np.float64))
        return pc


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh.

    Attributes:
        vertices: (V, 3) float32.
        faces: (F, 3) int64 vertex indices.
        vertex_values: (V,) float32 per-vertex scalar (e.g. Poisson density), or None.
        meta: free-form metadata.
        offset: (3,) float64 added to ``vertices`` for world coordinates, or None.
        vertex_colors: (V, 3) float32 in [0, 1], or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_values: Optional[np.ndarray] = None
    meta: dict = field(default_factory=dict)
    offset: Optional[np.ndarray] = None
    vertex_colors: Optional[np.ndarray] = None

    def __post_init__(self):
        object.__setattr__(self, "vertices", _as_points(self.vertices, "vertices"))
        if self.vertex_colors is not None:
            c = _as_points(self.vertex_colors, "vertex_colors")
            if len(c) != len(self.vertices):
                raise InputError(
                    f"vertex_colors has {len(c)} rows but there are {len(self.vertices)} vertices"
                )
            object.__setattr__(self, "vertex_colors", c)
        object.__setattr__(self, "offset", _as_offset(self.offset))
        f = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)
        if f.size and (f.min() < 0 or f.max() >= len(self.vertices)):
            raise InputError("mesh faces reference missing vertices")
        object.__setattr__(self, "faces", f)

    @property
    def face_normals(self) -> np.ndarray:
        """(F, 3) float32 unit face normals (right-hand rule); zero for degenerate faces."""
        v = self.vertices.astype(np.float64)
        n = np.cross(v[self.faces[:, 1]] - v[self.faces[:, 0]], v[self.faces[:, 2]] - v[self.faces[:, 0]])
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        return (n / np.maximum(ln, 1e-300)).astype(np.float32)

    @property
    def face_areas(self) -> np.ndarray:
        """(F,) float64 triangle areas."""
        v = self.vertices.astype(np.float64)
        n = np.cross(v[self.faces[:, 1]] - v[self.faces[:, 0]], v[self.faces[:, 2]] - v[self.faces[:, 0]])
        return 0.5 * np.linalg.norm(n, axis=1)

    def bbox_diagonal(self) -> float:
        return bbox_diagonal(self.vertices)

    def replace(self, **changes) -> "Mesh":
        return dataclasses.replace(self, **changes)

    def to_open3d(self):
        import open3d as o3d

        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(world(self.vertices, self.offset)),
            o3d.utility.Vector3iVector(self.faces.astype(np.int32)),
        )
        m.compute_vertex_normals()
        if self.vertex_colors is not None:
            m.vertex_colors = o3d.utility.Vector3dVector(self.vertex_colors.astype(np.float64))
        return m

    @classmethod
    def from_open3d(cls, m, **meta) -> "Mesh":
        return cls(np.asarray(m.vertices, np.float32), np.asarray(m.triangles, np.int64), meta=dict(meta))


def _as_offset(offset) -> Optional[np.ndarray]:
    if offset is None:
        return None
    o = np.asarray(offset, np.float64).reshape(-1)
    if o.shape != (3,) or not np.isfinite(o).all():
        raise InputError(f"offset must be 3 finite numbers, got {o.tolist()}")
    return None if not o.any() else o


def world(points: np.ndarray, offset: Optional[np.ndarray]) -> np.ndarray:
    """(N, 3) float64 ``points + offset`` (``offset`` None: the points as float64)."""
    p = np.asarray(points, np.float64)
    return p if offset is None else p + offset


def local_offset(points: np.ndarray) -> Optional[np.ndarray]:
    """The offset to subtract (in float64) from (N, 3) coordinates before they become float32: the bbox
    centre rounded to whole units when it lies farther from zero than the cloud is wide (georeferenced
    data, where float32 would lose centimetres), else None."""
    p = np.asarray(points, np.float64)
    if len(p) == 0:
        return None
    lo, hi = p.min(0), p.max(0)
    centre = (lo + hi) / 2
    if np.linalg.norm(centre) <= max(np.linalg.norm(hi - lo), 1.0):
        return None
    return np.round(centre)


def bbox_diagonal(points: np.ndarray) -> float:
    """Bounding-box diagonal of (N, 3) points; the unit for every user-given length."""
    if len(points) == 0:
        return 0.0
    return float(np.linalg.norm(points.max(0).astype(np.float64) - points.min(0)))


@dataclass(frozen=True)
class State:
    """What travels through a pipeline.

    Attributes:
        cloud: the current PointCloud (None before loading).
        mesh: the reconstruction, once there is one.
        gt_mesh: ground-truth surface, when known.
        clean: the clean cloud before corruption (same order as ``cloud`` when no points were
            added or removed), for CND against the nearest clean point when no mesh is known.
        scale: the unit length (bbox diagonal of the clean shape) for fractions given by users.
        metrics: metrics so far (float values).
        seed: the run's seed; stages derive their own generators from it.
        device: torch device for learned providers that are not given one (auto | cpu | cuda).
        extras: per-point arrays that stages leave for reports (e.g. ``angle_error_deg``).
    """

    cloud: Optional[PointCloud] = None
    mesh: Optional[Mesh] = None
    gt_mesh: Optional[Mesh] = None
    clean: Optional[PointCloud] = None
    scale: Optional[float] = None
    metrics: dict = field(default_factory=dict)
    seed: int = 0
    device: str = "auto"
    extras: dict = field(default_factory=dict)

    def replace(self, **changes) -> "State":
        return dataclasses.replace(self, **changes)

    def with_metrics(self, **metrics: Any) -> "State":
        return dataclasses.replace(self, metrics={**self.metrics, **metrics})

    @property
    def unit(self) -> float:
        """The length unit: the clean shape's bbox diagonal (falls back to the current cloud's)."""
        if self.scale:
            return float(self.scale)
        if self.gt_mesh is not None:
            return self.gt_mesh.bbox_diagonal()
        if self.cloud is not None:
            return self.cloud.bbox_diagonal()
        raise InputError("no cloud loaded yet")

    def require_cloud(self) -> PointCloud:
        if self.cloud is None:
            raise InputError("no point cloud: the pipeline needs a load stage first")
        return self.cloud


def rng_for(seed: int, tag: str) -> np.random.Generator:
    """A generator for one stage: independent streams per ``tag``, reproducible per ``seed``."""
    import zlib

    return np.random.default_rng([int(seed), zlib.crc32(tag.encode())])
