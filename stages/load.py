"""Load stages: a built-in shape sampled from its exact mesh, or a file (with optional GT mesh)."""
from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from pipeline.data import PointCloud, State, rng_for
from pipeline.errors import ConfigError
from pipeline.io import is_mesh_file, read_cloud, read_mesh
from pipeline.registry import STAGES
from pipeline.stage import Stage
from stages.shapes import SHAPES, make_shape, sample_mesh

log = logging.getLogger(__name__)
NOISY_NAME = re.compile(r"^(?P<clean>.+)_noise_white_[0-9.eE+-]+$")


def sampled_state(mesh, points: int, seed: int, tag: str) -> State:
    """State with ``points`` samples of ``mesh`` (exact normals), the mesh as ground truth."""
    pts, nrm, _ = sample_mesh(mesh, points, rng_for(seed, tag))
    cloud = PointCloud(pts, gt_normals=nrm, meta=dict(mesh.meta))
    return State(cloud=cloud, gt_mesh=mesh, clean=cloud, scale=mesh.bbox_diagonal(), seed=seed)


@dataclass(frozen=True)
class LoadShape(Stage):
    """Sample ``points`` points from the built-in shape ``shape`` (see ``cmgpipe shapes``)."""

    shape: str = "fandisk"
    points: int = 100_000
    type_name = "shape"

    def validate(self):
        if self.shape not in SHAPES:
            raise ConfigError(f"unknown shape {self.shape!r}; valid names: {', '.join(SHAPES)}")
        if int(self.points) < 1:
            raise ConfigError("points must be positive")

    def apply(self, state: State) -> State:
        self.validate()
        s = sampled_state(make_shape(self.shape), int(self.points), state.seed, f"shape:{self.shape}")
        return s.replace(seed=state.seed, metrics=state.metrics)

    def summary(self, state):
        return f"{len(state.cloud)} points sampled from {self.shape}"


@dataclass(frozen=True)
class LoadFile(Stage):
    """Read a scan (cloud file, or a mesh file to sample ``points`` from) and an optional GT mesh.

    PCPNet shapes named ``NAME_noise_white_S.xyz`` find their clean ``NAME.xyz``/``.normals``
    beside them; it becomes the CND reference.
    """

    path: str = ""
    gt: Optional[str] = None
    points: int = 100_000
    type_name = "read"

    def validate(self):
        if not self.path:
            raise ConfigError("read: 'path' is required")

    def apply(self, state: State) -> State:
        self.validate()
        path = Path(self.path)
        gt_mesh = read_mesh(self.gt) if self.gt else None
        if is_mesh_file(path):
            mesh = read_mesh(path)
            s = sampled_state(mesh, int(self.points), state.seed, f"file:{path.name}")
            if gt_mesh is not None:
                s = s.replace(gt_mesh=gt_mesh, scale=gt_mesh.bbox_diagonal())
            return s.replace(metrics=state.metrics)
        cloud = read_cloud(path)
        clean = cloud if cloud.gt_normals is not None else None
        m = NOISY_NAME.match(path.stem)
        if m:
            clean_path = path.with_name(m.group("clean") + path.suffix)
            if clean_path.exists():
                clean = read_cloud(clean_path)
                if clean.gt_normals is not None and len(clean) == len(cloud):
                    cloud = cloud.replace(gt_normals=clean.gt_normals)
        scale = gt_mesh.bbox_diagonal() if gt_mesh is not None else (clean or cloud).bbox_diagonal()
        return State(cloud=cloud, gt_mesh=gt_mesh, clean=clean, scale=scale, seed=state.seed, metrics=state.metrics)

    def summary(self, state):
        c = state.cloud
        extra = f", {c.meta['dropped_invalid']} invalid dropped" if "dropped_invalid" in c.meta else ""
        return f"{len(c)} points from {Path(self.path).name}{extra}"


STAGES.register("shape")(LoadShape)
STAGES.register("read")(LoadFile)
