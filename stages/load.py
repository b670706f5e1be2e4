"""Load stages: a built-in shape sampled from its exact mesh, a scan file (with an optional GT mesh),
or a finished result (mesh or cloud) to score."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from cmgpipe.core import pcpnet
from cmgpipe.core.data import Mesh, PointCloud, State, rng_for
from cmgpipe.core.errors import ConfigError
from cmgpipe.core.io import is_mesh_file, read_cloud, read_indices, read_mesh
from cmgpipe.core.registry import STAGES
from cmgpipe.core.stage import Stage
from cmgpipe.geometry.sampling import sample_mesh
from cmgpipe.geometry.scanner import simulate_scan
from cmgpipe.geometry.shapes import SHAPES, make_shape

log = logging.getLogger(__name__)


def fresh_state(state: State, **fields) -> State:
    """A new State with ``fields``, keeping the run's seed, device and metrics so far."""
    return State(seed=state.seed, device=state.device, metrics=state.metrics, **fields)


def sampled_state(state: State, mesh: Mesh, points: int, tag: str) -> State:
    """State with ``points`` samples of ``mesh`` (exact normals), the mesh as ground truth."""
    pts, nrm, _ = sample_mesh(mesh, points, rng_for(state.seed, tag))
    cloud = PointCloud(pts, gt_normals=nrm, meta=dict(mesh.meta), offset=mesh.offset)
    return fresh_state(state, cloud=cloud, gt_mesh=mesh, clean=cloud, scale=mesh.bbox_diagonal())


def _zero_if_none(offset):
    """A GT mesh takes its scan's offset, none included (it must not pick its own)."""
    return np.zeros(3) if offset is None else offset


def _check_points(points: int) -> None:
    if points < 1:
        raise ConfigError("points must be positive")


@STAGES.register("shape")
@dataclass(frozen=True)
class LoadShape(Stage):
    """Sample ``points`` points from the built-in shape ``shape`` (see ``cmgpipe shapes``)."""

    shape: str = "fandisk"
    points: int = 100_000
    type_name = "shape"

    def validate(self):
        if self.shape not in SHAPES:
            raise ConfigError(f"unknown shape {self.shape!r}; valid names: {', '.join(SHAPES)}")
        _check_points(self.points)

    def apply(self, state: State) -> State:
        self.validate()
        return sampled_state(state, make_shape(self.shape), self.points, f"shape:{self.shape}")

    def summary(self, state):
        return f"{len(state.cloud)} points sampled from {self.shape}"


@STAGES.register("read")
@dataclass(frozen=True)
class LoadFile(Stage):
    """Read a scan (cloud file, or a mesh file to sample ``points`` from) and an optional GT mesh.

    ``indices``: a PCPNet ``.pidx`` file of query points. PCPNet shapes named
    ``NAME_noise_white_S.xyz`` find their clean ``NAME.xyz``/``.normals`` beside them; it becomes the
    CND reference.
    """

    path: str = ""
    gt: Optional[str] = None
    points: int = 100_000
    indices: Optional[str] = None
    type_name = "read"

    def validate(self):
        if not self.path:
            raise ConfigError("read: 'path' is required")
        _check_points(self.points)

    def apply(self, state: State) -> State:
        self.validate()
        path = Path(self.path)
        if is_mesh_file(path):
            mesh = read_mesh(path)
            s = sampled_state(state, mesh, self.points, f"file:{path.name}")
            if self.gt:
                gt_mesh = read_mesh(self.gt, offset=_zero_if_none(mesh.offset))
                s = s.replace(gt_mesh=gt_mesh, scale=gt_mesh.bbox_diagonal())
            return self._with_indices(s)
        cloud = read_cloud(path)
        gt_mesh = read_mesh(self.gt, offset=_zero_if_none(cloud.offset)) if self.gt else None
        clean = cloud if cloud.gt_normals is not None else None
        clean_path = pcpnet.clean_path(path)
        if clean_path is not None and clean_path.exists():
            clean = read_cloud(clean_path)
            if clean.gt_normals is not None and len(clean) == len(cloud):
                cloud = cloud.replace(gt_normals=clean.gt_normals)
        scale = gt_mesh.bbox_diagonal() if gt_mesh is not None else (clean or cloud).bbox_diagonal()
        return self._with_indices(fresh_state(state, cloud=cloud, gt_mesh=gt_mesh, clean=clean, scale=scale))

    def _with_indices(self, state: State) -> State:
        if not self.indices:
            return state
        cloud = state.cloud
        return state.replace(cloud=cloud.replace(indices=read_indices(self.indices, len(cloud))))

    def summary(self, state):
        c = state.cloud
        extra = f", {c.meta['dropped_invalid']} invalid dropped" if "dropped_invalid" in c.meta else ""
        return f"{len(c)} points from {Path(self.path).name}{extra}"


@STAGES.register("read_result")
@dataclass(frozen=True)
class LoadResult(Stage):
    """Read a finished reconstruction (a mesh, or a cloud) and the GT mesh it is scored against."""

    path: str = ""
    gt: str = ""
    type_name = "read_result"

    def validate(self):
        if not self.path or not self.gt:
            raise ConfigError("read_result: 'path' and 'gt' are required")

    def apply(self, state: State) -> State:
        self.validate()
        gt_mesh = read_mesh(self.gt)
        same = _zero_if_none(gt_mesh.offset)
        fields = (
            {"mesh": read_mesh(self.path, same)}
            if is_mesh_file(self.path)
            else {"cloud": read_cloud(self.path, same)}
        )
        return fresh_state(state, gt_mesh=gt_mesh, scale=gt_mesh.bbox_diagonal(), **fields)

    def summary(self, state):
        what = (
            f"mesh of {len(state.mesh.faces)} faces"
            if state.mesh is not None
            else f"{len(state.cloud)} points"
        )
        return f"{what} from {Path(self.path).name}"


@STAGES.register("scan")
@dataclass(frozen=True)
class SimulateScan(Stage):
    """Simulate a merged multi-view laser scan of a built-in ``shape`` or a mesh file ``path``
    (``cmgpipe.geometry.scanner``): ``views`` scanners, range noise ``range_noise`` and misregistration
    ``misalignment`` (fractions of the diagonal), about ``points`` points; ``mixed_pixels``: the chance
    that a ray at a silhouette returns a mixed range behind the edge (``simulate_scan``). The cloud keeps
    each point's scanner position (``origin``) and the hit face's normal (NaN for a mixed return); the mesh
    is the ground truth."""

    shape: str = "fandisk"
    path: Optional[str] = None
    points: int = 100_000
    views: int = 6
    range_noise: float = 0.0
    misalignment: float = 0.0
    distance: float = 1.5
    mixed_pixels: float = 0.0
    type_name = "scan"

    def validate(self):
        if self.path is None and self.shape not in SHAPES:
            raise ConfigError(f"unknown shape {self.shape!r}; valid names: {', '.join(SHAPES)}")
        _check_points(self.points)
        if self.views < 1 or self.range_noise < 0 or self.misalignment < 0 or not self.distance > 0.6:
            raise ConfigError(
                "scan: views >= 1, range_noise >= 0, misalignment >= 0 and distance > 0.6 required"
            )
        if not 0 <= self.mixed_pixels <= 1:
            raise ConfigError("scan: mixed_pixels is a chance, in [0, 1]")

    def apply(self, state: State) -> State:
        self.validate()
        mesh = read_mesh(self.path) if self.path else make_shape(self.shape)
        seed = int(rng_for(state.seed, f"scan:{self.path or self.shape}").integers(2**31))
        s = simulate_scan(
            mesh,
            self.points,
            self.views,
            self.range_noise,
            self.misalignment,
            self.distance,
            seed,
            self.mixed_pixels,
        )
        cloud = PointCloud(
            s["points"],
            gt_normals=s["normals"],
            origin=s["origins"],
            meta={**mesh.meta, "scan_views": self.views, "range_noise": self.range_noise},
        )
        return fresh_state(state, cloud=cloud, gt_mesh=mesh, scale=mesh.bbox_diagonal())

    def summary(self, state):
        return (
            f"{len(state.cloud)} points scanned from {Path(self.path).name if self.path else self.shape}, "
            f"{self.views} views"
        )
