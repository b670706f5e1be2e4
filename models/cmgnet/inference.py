"""Batched full-cloud CMG-Net inference with bounded memory.

Queries are processed in chunks: one KD-tree query per chunk, patches built in torch, the network
run in mini-batches under ``torch.inference_mode`` (optionally bf16 autocast on CPU), predictions
rotated back n_world = n'·Rᵀ·Uᵀ. Peak memory ≈ chunk × patch_size × 3 floats plus one batch of
activations, independent of the cloud size.
"""

from __future__ import annotations

import contextlib
import logging
from typing import Callable, Optional

import numpy as np
import torch

from cmgpipe.core.errors import ConfigError
from cmgpipe.core.progress import Meter
from cmgpipe.models.cmgnet.network import CMGNet
from cmgpipe.models.cmgnet.patches import PatchIndex, normalize_patches, select_ranks

log = logging.getLogger(__name__)


def resolve_device(device: str = "auto") -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda requested but CUDA is not available")
    return torch.device(device)


def _autocast(device: torch.device, precision: str):
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


@torch.inference_mode()
def predict_patches(
    model: CMGNet,
    patches: torch.Tensor,
    batch_size: int = 256,
    precision: str = "fp32",
    done: Optional[Callable[[int], None]] = None,
) -> torch.Tensor:
    """(Q, N, 3) PCA-frame patches → (Q, 3) float32 normals in the PCA frame (``done(n)`` after each
    batch of n)."""
    dev = next(model.parameters()).device
    out = []
    for s in range(0, len(patches), batch_size):
        x = patches[s : s + batch_size].to(dev)
        with _autocast(dev, precision):
            n = model.predict_pca_frame(x)
        out.append(torch.nn.functional.normalize(n.float(), dim=-1).cpu())
        if done is not None:
            done(len(x))
    return torch.cat(out) if out else torch.zeros((0, 3))


def view_order(views: int) -> list:
    """Indices into ``view_ranks(views)`` in the order they are run: phase 0, then the phase nearest
    0.5 (the subsampling that shares least with phase 0), then the others in phase order."""
    first = [0] + ([views // 2] if views > 1 else [])
    return first + [v for v in range(views) if v not in first]


def add_aligned(acc: Optional[torch.Tensor], n: torch.Tensor) -> torch.Tensor:
    """Running sum of unoriented normals (Q, 3): ``n`` is sign-flipped to agree with ``acc``."""
    return n if acc is None else acc + n * torch.where((n * acc).sum(-1, keepdim=True) < 0, -1.0, 1.0)


def disagreement_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(Q,) unoriented angle in degrees between two (Q, 3) sets of unit normals."""
    c = (a * b).sum(-1).abs().clamp(max=1.0)
    return torch.rad2deg(torch.acos(c))


def refined_rows(
    first: torch.Tensor, second: torch.Tensor, views: int, refine_deg: Optional[float]
) -> torch.Tensor:
    """(Q,) bool: the points that get the views past the first two (all of them unless adaptive)."""
    if refine_deg is None or views <= 2:
        return torch.ones(first.shape[0], dtype=torch.bool)
    return disagreement_deg(first, second) >= refine_deg


def combine_views(preds: torch.Tensor, refine_deg: Optional[float] = None):
    """(V, Q, 3) per-view world-frame normals, in ``view_order`` → ((Q, 3) summed normals, (Q,) bool
    which points used all V views). What ``predict_cloud`` computes, given every view up front
    (``predict_cloud`` runs the views past the second only where they are used)."""
    first, second = preds[0], preds[min(1, len(preds) - 1)]
    acc = add_aligned(first, second) if len(preds) > 1 else first.clone()
    rows = refined_rows(first, second, len(preds), refine_deg)
    sub = acc[rows]
    for p in preds[2:]:
        sub = add_aligned(sub, p[rows])
    acc[rows] = sub
    return acc, rows


def _ordered_ranks(cfg, views: int) -> list:
    """The ``views`` patch rank sets in ``view_order``."""
    sets = cfg.view_ranks(views)
    return [sets[v] for v in view_order(views)]


def _check_views(cfg, views: int, refine_deg: Optional[float] = None):
    if views < 1 or (views > 1 and not cfg.has_views):
        raise ConfigError(
            f"cmgnet: views={views}: needs views >= 1, and views > 1 needs a strided patch "
            f"(patch_support {cfg.patch_support} > patch_size {cfg.patch_size})"
        )
    if refine_deg is not None and not refine_deg >= 0:
        raise ConfigError(f"cmgnet: refine_deg must be an angle >= 0 degrees, got {refine_deg!r}")


def _view_normals(
    model: CMGNet,
    index: PatchIndex,
    nb: np.ndarray,
    ranks: np.ndarray,
    batch_size: int,
    precision: str,
    done: Optional[Callable[[int], None]] = None,
) -> torch.Tensor:
    """(Q, K) neighbour lists, nearest first → (Q, 3) world-frame normals of the patches at ``ranks``;
    ``done(n)`` is called after each network batch of n patches."""
    patches, u = normalize_patches(torch.from_numpy(select_ranks(index.points, nb, ranks)), model.cfg.frame)
    n = predict_patches(model, patches, batch_size, precision, done)
    return (n.unsqueeze(1) @ u.transpose(1, 2)).squeeze(1)


def predict_views(
    model: CMGNet,
    points: np.ndarray,
    query: np.ndarray,
    views: int,
    batch_size: int = 256,
    chunk: int = 8192,
    precision: str = "fp32",
    index: Optional[PatchIndex] = None,
) -> torch.Tensor:
    """(N, 3) points, (Q,) query indices → (V, Q, 3) float32 world-frame normals of every view, in
    ``view_order`` (unnormalised signs; ``combine_views`` sums them as ``predict_cloud`` does)."""
    cfg = model.cfg
    _check_views(cfg, views)
    model.eval()
    index = index or PatchIndex(points)
    rank_sets = _ordered_ranks(cfg, views)
    q = np.asarray(query, np.int64)
    out = torch.empty((views, len(q), 3))
    for s in range(0, len(q), chunk):
        nb = index.neighbors(q[s : s + chunk], cfg.neighbours_needed)
        for v, ranks in enumerate(rank_sets):
            out[v, s : s + len(nb)] = _view_normals(model, index, nb, ranks, batch_size, precision)
    return out


def predict_cloud(
    model: CMGNet,
    points: np.ndarray,
    query: Optional[np.ndarray] = None,
    batch_size: int = 256,
    chunk: int = 8192,
    precision: str = "fp32",
    progress: bool = True,
    index: Optional[PatchIndex] = None,
    views: int = 1,
    refine_deg: Optional[float] = None,
    stats: Optional[dict] = None,
    view_pairs: Optional[np.ndarray] = None,
) -> np.ndarray:
    """(N, 3) points → (Q, 3) float32 unoriented unit normals at ``query`` (all points when None).

    ``views`` > 1 (strided patches only): a test-time ensemble. Each query's patch is subsampled
    from the same support at ``views`` phases (``CMGNetConfig.view_ranks``, run in ``view_order``),
    and the world-frame predictions are summed, each sign-flipped to agree with the running sum.
    Costs ``views`` forward passes per point.

    ``refine_deg`` (with ``views`` > 2): adaptive views. Every point gets the first two views; only
    points where those two disagree by at least ``refine_deg`` degrees get the remaining ones
    (0: every view on every point, as with None; over 90: two views everywhere).

    ``stats``: a dict that receives ``passes`` (network passes per query point, averaged).
    ``view_pairs``: a (Q, 2, 3) float32 array that receives the first two views' world-frame normals
    (the first twice with one view): what one view would give, and where adaptive views refine."""
    cfg = model.cfg
    _check_views(cfg, views, refine_deg)
    model.eval()
    index = index or PatchIndex(points)
    q = np.arange(len(points)) if query is None else np.asarray(query, np.int64)
    rank_sets = _ordered_ranks(cfg, views)
    adaptive = refine_deg is not None and views > 2
    out = np.empty((len(q), 3), np.float32)
    # phase 1: the first two views of every point (a fixed total, counted per network batch)
    first_two = min(views, 2)
    desc = "cmgnet" if views == 1 else "cmgnet views 1-2"
    meter = Meter(len(q) * first_two, desc, "patch", bar=progress)
    pairs = view_pairs
    if pairs is None and views > 2:  # where adaptive views decide which points get the others
        pairs = np.empty((len(q), 2, 3), np.float32)
    for s in range(0, len(q), chunk):
        sel = q[s : s + chunk]
        nb = index.neighbors(sel, cfg.neighbours_needed)  # every view's ranks lie below this
        first = _view_normals(model, index, nb, rank_sets[0], batch_size, precision, meter.update)
        second = (
            _view_normals(model, index, nb, rank_sets[1], batch_size, precision, meter.update)
            if views > 1
            else first
        )
        out[s : s + len(sel)] = (add_aligned(first, second) if views > 1 else first).numpy()
        if pairs is not None:
            pairs[s : s + len(sel), 0], pairs[s : s + len(sel), 1] = first.numpy(), second.numpy()
    meter.close()
    refined = 0
    if views > 2:  # phase 2: the other views, on every point or (adaptive) where the first two disagree
        rows = np.flatnonzero(
            refined_rows(
                torch.from_numpy(pairs[:, 0]), torch.from_numpy(pairs[:, 1]), views, refine_deg
            ).numpy()
        )
        refined = len(rows)
        meter = Meter(
            refined * (views - 2),
            f"cmgnet views 3-{views}" if views > 3 else "cmgnet view 3",
            "patch",
            bar=progress and refined > 0,
        )
        for s in range(0, refined, chunk):
            sub_rows = rows[s : s + chunk]
            nb = index.neighbors(q[sub_rows], cfg.neighbours_needed)
            acc = torch.from_numpy(out[sub_rows])
            for ranks in rank_sets[2:]:
                acc = add_aligned(
                    acc, _view_normals(model, index, nb, ranks, batch_size, precision, meter.update)
                )
            out[sub_rows] = acc.numpy()
        meter.close()
    if stats is not None:
        stats["passes"] = 2 + (views - 2) * refined / max(len(q), 1) if views > 2 else float(views)
    if adaptive:
        log.info(
            "cmgnet: %d of %d points (%.1f%%) got all %d views (first two views disagreed by >= %g°)",
            refined,
            len(q),
            100.0 * refined / max(len(q), 1),
            views,
            refine_deg,
        )
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
