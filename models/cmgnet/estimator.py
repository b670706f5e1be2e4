"""The ``cmgnet`` normal estimator: shipped or user weights, device, precision and a CPU budget
mode (network on a fraction of seed points, the rest from their nearest seeds)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Optional

import numpy as np

from cmgpipe.core.errors import ConfigError, InputError
from cmgpipe.core.progress import interactive
from cmgpipe.core.registry import ESTIMATORS
from cmgpipe.geometry.neighbours import knn
from cmgpipe.geometry.points import check_points, normalize

log = logging.getLogger(__name__)


def choose_seeds(points: np.ndarray, fraction: float, strategy: str, rng: np.random.Generator) -> np.ndarray:
    """(S,) sorted seed indices: ``uniform``, or ``adaptive`` (probability rising with PCA surface
    variation λ₀/(λ₀+λ₁+λ₂) at k=16, so noisy or sharp regions get more seeds)."""
    n = len(points)
    s = max(1, int(round(fraction * n)))
    if strategy == "uniform":
        return np.sort(rng.choice(n, size=s, replace=False))
    if strategy != "adaptive":
        raise ConfigError(f"unknown seed strategy {strategy!r}; valid: uniform, adaptive")
    nb = points[knn(points, points, 16)].astype(np.float64)
    c = nb - nb.mean(axis=1, keepdims=True)
    ev = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", c, c))
    var = ev[:, 0] / np.maximum(ev.sum(axis=1), 1e-30)
    w = 0.5 / n + var / max(var.sum(), 1e-30)  # half uniform, half by variation
    return np.sort(rng.choice(n, size=s, replace=False, p=w / w.sum()))


def spread_from_seeds(
    points: np.ndarray, seeds: np.ndarray, seed_normals: np.ndarray, query: np.ndarray, k: int = 3
) -> np.ndarray:
    """Normals at (Q,) ``query`` interpolated from the k nearest seeds ((S,) indices, (S, 3) normals):
    inverse-square-distance weights, signs aligned to the nearest seed; a query that is a seed
    keeps its own normal."""
    k = min(k, len(seeds))
    sp, qp = points[seeds], points[query]
    near = knn(sp, qp, k)
    d2 = ((sp[near] - qp[:, None]).astype(np.float64) ** 2).sum(-1)
    w = 1.0 / np.maximum(d2, 1e-12 * max(float(d2.mean()), 1e-300))
    w /= w.max(axis=1, keepdims=True)  # ∝ 1/d², largest weight 1 (a seed itself dominates)
    nb = seed_normals[near]
    nb = nb * np.sign(np.einsum("qkd,qd->qk", nb, nb[:, 0]) + 1e-12)[..., None]
    return normalize(np.einsum("qk,qkd->qd", w, nb.astype(np.float64))).astype(np.float32)


def auto_batch_size(cfg, budget_bytes: float = 256e6) -> int:
    """Patches per batch so that stage 1's per-edge tensor (M1 × k × C floats per patch) would stay
    within ``budget_bytes`` even unsliced (training), at most 64: 16 for ``paper``, 64 for ``fast``.
    In eval those tensors are sliced (``layers.EDGE_CHUNK``), so larger batches buy little speed
    (``benchmarks/cmgnet_speed.py`` times batch sizes) and the smaller footprint is kept."""
    per_patch = cfg.point_counts[1] * cfg.hier_k[0] * cfg.phi3[1] * 4
    return int(max(8, min(64, budget_bytes // per_patch)))


@ESTIMATORS.register("cmgnet")
@dataclass(frozen=True)
class CMGNetEstimator:
    """CMG-Net normals.

    Args:
        weights: a weights file (``.pt`` with ``.json`` metadata); None = the shipped ``preset``.
        preset: which shipped weights to use when ``weights`` is None (``fast`` or ``paper``).
        device: auto | cpu | cuda. precision: fp32 | bf16 (autocast).
        seeds: None, or the fraction of points the network runs on (budget mode).
        seed_strategy: uniform | adaptive. batch_size: patches per forward pass (0: ``auto_batch_size``,
            which bounds one batch's largest edge tensor for any preset).
        views: test-time ensemble size (each point's patch subsampled ``views`` ways from the same
            support, predictions averaged; ``views``× the network time). None: the weights'
            metadata ``inference.views`` (chosen on validation shapes), else 1.
        refine_deg: adaptive views (``views`` > 2): every point gets two views, the others only where
            those two disagree by at least this many degrees. None: the weights' metadata
            ``inference.refine_deg`` (chosen on validation shapes), else every view everywhere;
            0 runs every view on every point.
    """

    weights: Optional[str] = None
    preset: str = "fast"
    device: str = "auto"
    precision: str = "fp32"
    seeds: Optional[float] = None
    seed_strategy: str = "adaptive"
    batch_size: int = 0
    seed: int = 0
    views: Optional[int] = None
    refine_deg: Optional[float] = None
    name = "cmgnet"

    def __post_init__(self):
        if self.precision not in ("fp32", "bf16"):
            raise ConfigError("cmgnet: precision must be fp32 or bf16")
        if self.seeds is not None and not 0 < self.seeds <= 1:
            raise ConfigError("cmgnet: seeds must be a fraction in (0, 1]")
        if self.views is not None and (not isinstance(self.views, int) or self.views < 1):
            raise ConfigError(f"cmgnet: views must be a whole number >= 1, got {self.views!r}")
        if self.refine_deg is not None and (
            not isinstance(self.refine_deg, (int, float)) or not self.refine_deg >= 0
        ):
            raise ConfigError(f"cmgnet: refine_deg must be an angle >= 0 degrees, got {self.refine_deg!r}")

    def load(self):
        """(model, metadata) of the weights, from the process's model cache (``weights.MODELS``)."""
        from cmgpipe.models.cmgnet.inference import resolve_device  # torch: imported when first used
        from cmgpipe.models.cmgnet.weights import MODELS, shipped_weights

        path = self.weights or shipped_weights(self.preset)
        if path is None:
            raise InputError(
                f"cmgnet: no trained weights are shipped for preset {self.preset!r}; "
                f"train with `cmgpipe train` and pass --weights PATH"
            )
        return MODELS.load(path, str(resolve_device(self.device)))

    def support(self) -> int:
        """Neighbours a patch spans (tiled runs size their halo by it)."""
        return int(self.load()[0].cfg.neighbours_needed)

    def estimate(self, points: np.ndarray, query: Optional[np.ndarray] = None) -> np.ndarray:
        """(N, 3) points → (Q, 3) float32 unit normals (unoriented)."""
        from cmgpipe.models.cmgnet.inference import predict_cloud  # torch: imported when first used
        from cmgpipe.models.cmgnet.weights import default_refine_deg, default_views

        model, meta = self.load()
        cfg = model.cfg
        views = self.views or default_views(meta)
        refine = self.refine_deg if self.refine_deg is not None else default_refine_deg(meta)
        batch = self.batch_size or auto_batch_size(cfg)
        pts = check_points(points, 3)
        q = np.arange(len(pts)) if query is None else np.asarray(query, np.int64)
        if len(pts) < cfg.neighbours_needed:
            log.warning(
                "cmgnet: the cloud has %d points, fewer than the %d neighbours a patch spans; patches "
                "repeat points and the normals are unreliable (pca suits clouds this small)",
                len(pts),
                cfg.neighbours_needed,
            )
        progress = interactive() and log.getEffectiveLevel() <= logging.WARNING  # else INFO lines
        kw = dict(precision=self.precision, progress=progress, views=views, refine_deg=refine)
        if self.seeds is None or self.seeds >= 1:
            return predict_cloud(model, pts, q, batch, **kw)
        seeds = choose_seeds(pts, self.seeds, self.seed_strategy, np.random.default_rng(self.seed))
        sn = predict_cloud(model, pts, seeds, batch, **kw)
        return spread_from_seeds(pts, seeds, sn, q).astype(np.float32)
