"""CMG-Net loss (spec §7): 0.1·sine(n'·Rᵀ, n_t) + MSE(weights, w_true) + 0.1·MSE(RRᵀ, I)
+ 0.5·sine(normalize(z·Rᵀ), n_t). Every term ignores the sign of the target."""

from __future__ import annotations

from typing import Dict

import torch
import torch.nn.functional as F


def sine_loss(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean over the batch of ‖a × b‖ for (B, 3) vectors (a unit, b the target)."""
    return torch.linalg.cross(a, b, dim=-1).norm(dim=-1).mean()


def true_weights(patch: torch.Tensor, target: torch.Tensor, m: int) -> torch.Tensor:
    """(B, N, 3) PCA-frame patch, (B, 3) target → (B, m) w = exp(−d/σ) for the first m points,
    d = (p·n_t)² (squared distance to the query's tangent plane), σ = max(0.05², 0.3·mean d + 1e-5)."""
    d = (patch[:, :m] @ target.unsqueeze(-1)).squeeze(-1) ** 2
    sigma = (0.3 * d.mean(dim=1, keepdim=True) + 1e-5).clamp_min(0.05**2)
    return torch.exp(-d / sigma)


def cmgnet_loss(
    normal: torch.Tensor, weights: torch.Tensor, rot: torch.Tensor, target: torch.Tensor, patch: torch.Tensor
) -> Dict[str, torch.Tensor]:
    """normal (B, 3) QSTN frame, weights (B, M), rot (B, 3, 3), target (B, 3) PCA frame,
    patch (B, N, 3) PCA frame → dict of the four pre-scaled terms and their sum ``total``."""
    n_pca = (normal.unsqueeze(1) @ rot.transpose(1, 2)).squeeze(1)
    z_pca = F.normalize(rot[:, :, 2], dim=-1)  # z·Rᵀ = third column of R
    eye = torch.eye(3, device=rot.device, dtype=rot.dtype).expand_as(rot)
    terms = {
        "normal": 0.1 * sine_loss(n_pca, target),
        "weight": F.mse_loss(weights, true_weights(patch, target, weights.shape[1])),
        "ortho": 0.1 * F.mse_loss(rot @ rot.transpose(1, 2), eye),
        "zdir": 0.5 * sine_loss(z_pca, target),
    }
    terms["total"] = terms["normal"] + terms["weight"] + terms["ortho"] + terms["zdir"]
    return terms
