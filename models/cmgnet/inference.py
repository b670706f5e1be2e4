"""Batched full-cloud CMG-Net inference with bounded memory.

Queries are processed in chunks: one KD-tree query per chunk, patches built in torch, the network
run in mini-batches under ``torch.inference_mode`` (optionally bf16 autocast on CPU), predictions
rotated back n_world = n'·Rᵀ·Uᵀ. Peak memory ≈ chunk × patch_size × 3 floats plus one batch of
activations, independent of the cloud size.
"""
from __future__ import annotations

import contextlib
import logging
from typing import Optional

import numpy as np
import torch

from models.cmgnet.network import CMGNet
from models.cmgnet.patches import PatchIndex, normalize_patches, select_ranks
from models.cmgnet.runtime import tune_allocator

log = logging.getLogger(__name__)


def resolve_device(device: str = "auto") -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        from pipeline.errors import ConfigError

        raise ConfigError("--device cuda requested but CUDA is not available")
    return torch.device(device)


def _autocast(device: torch.device, precision: str):
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


@torch.inference_mode()
def predict_patches(model: CMGNet, patches: torch.Tensor, batch_size: int = 256, precision: str = "fp32") -> torch.Tensor:
    """(Q, N, 3) PCA-frame patches → (Q, 3) float32 normals in the PCA frame."""
    dev = next(model.parameters()).device
    if dev.type == "cpu":
        tune_allocator()
    out = []
    for s in range(0, len(patches), batch_size):
        x = patches[s:s + batch_size].to(dev)
        with _autocast(dev, precision):
            n = model.predict_pca_frame(x)
        out.append(torch.nn.functional.normalize(n.float(), dim=-1).cpu())
    return torch.cat(out) if out else torch.zeros((0, 3))


def predict_cloud(model: CMGNet, points: np.ndarray, query: Optional[np.ndarray] = None, batch_size: int = 256,
                  chunk: int = 8192, precision: str = "fp32", progress: bool = True,
                  index: Optional[PatchIndex] = None, views: int = 1) -> np.ndarray:
    """(N, 3) points → (Q, 3) float32 unoriented unit normals at ``query`` (all points when None).

    ``views`` > 1 (strided patches only): a test-time ensemble. Each query's patch is subsampled
    from the same support at ``views`` phases (``CMGNetConfig.view_ranks``), and the world-frame
    predictions are summed, each sign-flipped to agree with the running sum. Costs ``views`` forward
    passes."""
    from tqdm.auto import tqdm

    from pipeline.errors import ConfigError

    cfg = model.cfg
    if views < 1 or (views > 1 and not cfg.has_views):
        raise ConfigError(f"cmgnet: views={views}: needs views >= 1, and views > 1 needs a strided patch "
                          f"(patch_support {cfg.patch_support} > patch_size {cfg.patch_size})")
    model.eval()
    index = index or PatchIndex(points)
    q = np.arange(len(points)) if query is None else np.asarray(query, np.int64)
    rank_sets = cfg.view_ranks(views)
    out = np.empty((len(q), 3), np.float32)
    bar = tqdm(total=len(q) * views, unit="patch", desc="cmgnet", disable=not progress, leave=False,
               mininterval=1.0)
    for s in range(0, len(q), chunk):
        sel = q[s:s + chunk]
        nb = index.neighbors(sel, cfg.neighbours_needed)  # every view's ranks lie below this
        acc = None
        for ranks in rank_sets:
            patches, u = normalize_patches(torch.from_numpy(select_ranks(index.points, nb, ranks)))
            n = (predict_patches(model, patches, batch_size, precision).unsqueeze(1) @ u.transpose(1, 2)).squeeze(1)
            acc = n if acc is None else acc + n * torch.where((n * acc).sum(-1, keepdim=True) < 0, -1.0, 1.0)
            bar.update(len(sel))
        out[s:s + len(sel)] = acc.numpy()
    bar.close()
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
