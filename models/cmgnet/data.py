"""Training clouds for CMG-Net: from meshes (built-in shapes, mesh files or folders) and from
PCPNet folders with list files; each with CND and annotated normal targets.

Targets:
  ``cnd``: for a mesh, the face normal at the closest point of the clean surface to the noisy
  point (exact, RaycastingScene); for PCPNet, the annotated normal of the nearest clean point
  (the paper's definition).
  ``annotated``: the point's own normal before noise (the "w/o CND" ablation).
PCPNet noisy variants ``NAME_noise_white_S`` are generated when absent with sigma = 0.12·S of the
bbox diagonal (so S = 1e-2, 5e-2, 1e-1 give the paper's 0.12 %, 0.6 %, 1.2 %) and cached.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Sequence, Union

import numpy as np
import torch
from scipy.spatial import cKDTree

from cmgpipe.core import pcpnet
from cmgpipe.core.data import bbox_diagonal, rng_for
from cmgpipe.core.errors import InputError
from cmgpipe.core.io import MESH_READERS, read_cloud, read_mesh, suffixes
from cmgpipe.geometry.closest import closest_on_mesh, raycasting_scene
from cmgpipe.geometry.procedural import random_cad_parts
from cmgpipe.geometry.sampling import sample_mesh
from cmgpipe.geometry.scanner import simulate_scan
from cmgpipe.geometry.shapes import make_shape
from cmgpipe.models.cmgnet.patches import PatchIndex, gather_patch_points, normalize_patches

log = logging.getLogger(__name__)
DEFAULT_NOISE = (0.0, 0.00125, 0.006, 0.012)


@dataclass
class TrainingCloud:
    """One cloud: points (N, 3), CND targets (N, 3), annotated targets (N, 3)."""

    name: str
    points: np.ndarray
    cnd: np.ndarray
    annotated: np.ndarray
    noise: float = 0.0
    density: int = 0  # points per shape it was sampled at when training draws several densities (0: one)
    variant: str = ""  # a density variant's name (``geometry.sampling.DENSITY_VARIANTS``); "" otherwise
    geodesic: int = 0  # neighbour-graph degree of its patches (``PatchIndex.geodesic``; 0: Euclidean)
    _index: Optional[object] = field(default=None, repr=False)

    def targets(self, kind: str) -> np.ndarray:
        return self.cnd if kind == "cnd" else self.annotated

    @property
    def index(self):
        if self._index is None:
            self._index = PatchIndex(self.points)
        self._index.geodesic = self.geodesic
        return self._index


def clouds_from_mesh(
    mesh, name: str, points: int = 100_000, noise_levels=DEFAULT_NOISE, seed: int = 0
) -> List[TrainingCloud]:
    """Sample ``mesh`` once, then one TrainingCloud per noise level (sigma × GT diagonal). The levels'
    noise is drawn in their order from one generator: a level's cloud is the same only where the levels
    before it are (σ = 0 draws none)."""
    rng = rng_for(seed, f"train:{name}")
    clean, ann, _ = sample_mesh(mesh, points, rng)
    diag = mesh.bbox_diagonal()
    scene = raycasting_scene(mesh)
    out = []
    for s in noise_levels:
        pts = clean if s == 0 else (clean + rng.normal(0, s * diag, clean.shape)).astype(np.float32)
        cnd = ann if s == 0 else closest_on_mesh(mesh, pts, scene)[1]
        out.append(TrainingCloud(f"{name}@{s:g}", pts, cnd, ann, s))
    return out


def clouds_from_pcpnet(
    folder: Path, names: List[str], cache: Optional[Path] = None, seed: int = 0
) -> List[TrainingCloud]:
    """PCPNet shapes ``names`` in ``folder`` (noisy variants generated and cached when absent)."""
    out = []
    clean_cache = {}
    for name in names:
        split = pcpnet.split_noisy(name)
        clean_name = split[0] if split else name
        if clean_name not in clean_cache:
            c = read_cloud(folder / f"{clean_name}.xyz")
            if c.gt_normals is None:
                raise InputError(f"{folder / clean_name}.normals: PCPNet shapes need their .normals")
            clean_cache[clean_name] = c
        clean = clean_cache[clean_name]
        if not split:
            out.append(TrainingCloud(name, clean.points, clean.gt_normals, clean.gt_normals, 0.0))
            continue
        sigma = split[1]
        path = folder / f"{name}.xyz"
        cached = cache / f"{name}.xyz" if cache else None
        if path.exists():
            pts = read_cloud(path).points
        elif cached is not None and cached.exists():
            pts = read_cloud(cached).points
        else:
            rng = rng_for(seed, f"pcpnet:{name}")
            pts = (
                clean.points + rng.normal(0, sigma * bbox_diagonal(clean.points), clean.points.shape)
            ).astype(np.float32)
            if cached is not None:
                cached.parent.mkdir(parents=True, exist_ok=True)
                np.savetxt(cached, pts, fmt="%.6f")
        _, nearest = cKDTree(clean.points).query(pts, k=1, workers=-1)
        out.append(TrainingCloud(name, pts, clean.gt_normals[nearest], clean.gt_normals, sigma))
    return out


def shapes_in_both(train: Sequence[TrainingCloud], val: Sequence[TrainingCloud]) -> List[str]:
    """The shapes that clouds of both lists are drawn from, by the clouds' names (``scan:box:3000@0.01``
    and ``box@0`` are both the shape ``box``), sorted."""

    def shape(name: str) -> str:
        return re.split(r"[:@]", name.removeprefix("scan:"), maxsplit=1)[0]

    return sorted({shape(c.name) for c in train} & {shape(c.name) for c in val})


def load_sources(
    specs: List[str],
    points: Union[int, Sequence[int]] = 100_000,
    noise_levels=DEFAULT_NOISE,
    cache: Optional[Path] = None,
    seed: int = 0,
) -> List[TrainingCloud]:
    """Training clouds from source specs:

    ``builtin:NAME[,NAME...]`` built-in shapes; ``procedural:cad:COUNT[:SEED]`` random CAD-like
    parts (``cmgpipe.geometry.procedural``); a mesh file; a folder of meshes; ``LIST.txt`` in a PCPNet folder
    (its shapes); a PCPNet ``.xyz`` file (that shape, clean); ``scan:`` before any mesh source: those
    meshes as simulated multi-view laser scans (``clouds_from_scans``).

    ``points``: points per mesh, or several counts: each mesh source then gives its clouds at every
    count (named ``NAME:COUNT``, ``density`` set), so the network sees sparse and dense sampling of
    the same surfaces. PCPNet clouds keep their own points.
    """
    counts = (int(points),) if np.ndim(points) == 0 else tuple(int(n) for n in points)
    if not counts or min(counts) < 1:
        raise InputError(f"points per mesh must be at least 1, got {points!r}")
    several = len(counts) > 1
    clouds: List[TrainingCloud] = []
    for spec in specs:
        scan = spec.startswith("scan:")
        mesh_spec = spec[len("scan:") :] if scan else spec
        p = Path(spec)
        if not scan and not spec.startswith(("builtin:", "procedural:")) and p.suffix in (".txt", ".xyz"):
            if not p.exists():
                raise InputError(f"{p}: training data not found")
            if p.suffix == ".txt":
                clouds += clouds_from_pcpnet(pcpnet.list_folder(p), pcpnet.read_list(p), cache, seed)
            else:
                clouds += clouds_from_pcpnet(p.parent, [p.stem], cache, seed)
            continue
        make = clouds_from_scans if scan else clouds_from_mesh
        for mesh, name in meshes_from_spec(mesh_spec):
            for n in counts:
                made = make(mesh, f"{name}:{n}" if several else name, n, noise_levels, seed)
                for c in made:
                    c.density = n if several else 0
                clouds += made
    if not clouds:
        raise InputError("no training clouds")
    return clouds


def meshes_from_spec(spec: str) -> List[tuple]:
    """(mesh, name) pairs of a mesh source spec: ``builtin:NAMES``, ``procedural:cad:COUNT[:SEED]``, a mesh
    file or a folder of meshes."""
    if spec.startswith("builtin:"):
        return [(make_shape(name), name) for name in filter(None, spec[len("builtin:") :].split(","))]
    if spec.startswith("procedural:"):
        kind, *args = spec[len("procedural:") :].split(":")
        try:
            count, part_seed = int(args[0]), int(args[1]) if len(args) > 1 else 0
        except (IndexError, ValueError):
            raise InputError(f"{spec!r}: expected procedural:cad:COUNT[:SEED]") from None
        if kind != "cad" or count < 1:
            raise InputError(f"{spec!r}: expected procedural:cad:COUNT[:SEED] with COUNT ≥ 1")
        return [(mesh, mesh.meta["shape"]) for mesh in random_cad_parts(count, part_seed)]
    p = Path(spec)
    if not p.exists():
        raise InputError(f"{p}: training data not found")
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.suffix.lower() in suffixes(MESH_READERS))
        if not files:
            raise InputError(f"{p}: no meshes ({', '.join(suffixes(MESH_READERS))}) in this folder")
        return [(read_mesh(f), f.stem) for f in files]
    return [(read_mesh(p), p.stem)]


def clouds_from_scans(
    mesh, name: str, points: int = 100_000, noise_levels=DEFAULT_NOISE, seed: int = 0
) -> List[TrainingCloud]:
    """One simulated multi-view scan of ``mesh`` per noise level (``geometry.scanner``: range noise σ ×
    the diagonal, misregistration σ/3, 4–8 scanners), with CND targets (the normal of the closest
    surface point) and the hit faces' normals as annotated targets."""
    rng = rng_for(seed, f"scan:{name}")
    scene = raycasting_scene(mesh)
    out = []
    for s in noise_levels:
        scan = simulate_scan(
            mesh,
            points,
            views=int(rng.integers(4, 9)),
            range_noise=s,
            misalignment=s / 3,
            seed=int(rng.integers(2**31)),
        )
        cnd = scan["normals"] if s == 0 else closest_on_mesh(mesh, scan["points"], scene)[1]
        out.append(TrainingCloud(f"scan:{name}@{s:g}", scan["points"], cnd, scan["normals"], s))
    return out


class PatchSampler:
    """Per epoch, ``iters × batch`` (cloud, point) pairs drawn uniformly without replacement over
    all points of all clouds (spec §8), reproducible from (seed, epoch)."""

    def __init__(self, clouds: List[TrainingCloud], batch_size: int, iters: int, seed: int):
        self.clouds, self.batch_size, self.iters, self.seed = clouds, batch_size, iters, seed
        self.offsets = np.cumsum([0] + [len(c.points) for c in clouds])

    def epoch_draw(self, epoch: int) -> np.ndarray:
        rng = np.random.default_rng([self.seed, epoch])
        total = int(self.offsets[-1])
        n = min(self.iters * self.batch_size, total)
        return rng.choice(total, size=n, replace=False)

    def patches(self, flat: np.ndarray, ranks: np.ndarray, target: str = "cnd"):
        """Flat point ids (B,) and (N,) patch ranks → (patches (B, N, 3), targets (B, 3) in the PCA
        frame, U (B, 3, 3))."""
        cid = np.searchsorted(self.offsets, flat, side="right") - 1
        raw = np.empty((len(flat), len(ranks), 3), np.float32)
        tgt = np.empty((len(flat), 3), np.float32)
        for c in np.unique(cid):
            sel = np.flatnonzero(cid == c)
            cloud = self.clouds[c]
            local = flat[sel] - self.offsets[c]
            raw[sel] = gather_patch_points(cloud.index, local, ranks)
            tgt[sel] = cloud.targets(target)[local]
        p, u = normalize_patches(torch.from_numpy(raw))
        t = (torch.from_numpy(tgt).unsqueeze(1) @ u).squeeze(1)
        return p, t, u
