"""CMG-Net configuration and named presets."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Tuple

from cmgpipe.core.errors import ConfigError


@dataclass(frozen=True)
class CMGNetConfig:
    """Every size of the network (defaults = the paper's model, 2,695,880 parameters).

    Attributes:
        patch_size: N, points per patch (nearest first, query at index 0).
        patch_support: 0 for a dense patch (the N nearest points, as in the paper). Otherwise the
            patch spans the ``patch_support`` nearest points: the nearest N/4 densely, then ranks
            spaced evenly up to ``patch_support`` − 1 (still nearest first; see ``patch_ranks``).
        knn_small, knn_large: neighbours of the two LFE branches (self excluded).
        hier_k: neighbours of the four hierarchical stages (self excluded; the paper's
            s = 32, 32, 16, 16, not the official code's rank-2…k off-by-one).
        decoder_k: PFF neighbourhood (self included).
        qstn: QSTN widths (conv1, conv2, conv3, fc1, fc2).
        lfe_transition, lfe_growth, lfe_layers, lfe_blocks: LFE branch sizes.
        aff_reduction: AFF squeeze ratio.
        phi3: widths after AFF; the last is the feature width C of the hierarchy.
        hier_global: (Conv1D width before max, global feature width).
        code: encoder code width.
        pos_dim: position embedding width in the PFF; decoder_hidden, decoder_blocks: PFF ResNet.
        eps: added to the hierarchical stages' normalising lengths (0: none, as the authors' code).
        frame: the patch frame. ``canonical``: principal directions by decreasing variance, each
            column's sign fixed by the patch's third moment (rotation-equivariant). ``official``: the
            authors' ``PCATrans``, U from the SVD of the mean-centred patch, LAPACK's signs.
        hier_skip_nearest: the authors' double-offset kNN in the hierarchical stages: k − 1
            neighbours at ranks 2…k (the point itself and its nearest neighbour dropped).
        qstn_pool: 0 to max-pool the QSTN over all points; otherwise over the first ``qstn_pool``
            points only (the authors' hard-coded 700-point window).
    """

    patch_size: int = 700
    patch_support: int = 0
    knn_small: int = 16
    knn_large: int = 32
    hier_k: Tuple[int, int, int, int] = (32, 32, 16, 16)
    decoder_k: int = 16
    qstn: Tuple[int, int, int, int, int] = (64, 128, 1024, 512, 256)
    lfe_transition: int = 24
    lfe_growth: int = 12
    lfe_layers: int = 3
    lfe_blocks: int = 4
    aff_reduction: int = 4
    phi3: Tuple[int, int] = (128, 256)
    hier_global: Tuple[int, int] = (512, 128)
    code: int = 128
    pos_dim: int = 64
    decoder_hidden: int = 128
    decoder_blocks: int = 3
    eps: float = 1e-8
    frame: str = "canonical"
    hier_skip_nearest: bool = False
    qstn_pool: int = 0

    @property
    def lfe_out(self) -> int:
        return self.lfe_transition + self.lfe_layers * self.lfe_growth

    def patch_ranks(self, phase: float = 0.0):
        """(N,) int64 neighbour ranks that form a patch (0 = the query itself).

        ``phase`` in [0, 1) shifts the evenly spaced ranks by that fraction of their spacing (the
        dense core stays): phase 0 is the patch the network was trained on; other phases give
        other subsamples of the same support, the views of a test-time ensemble."""
        import numpy as np

        n, s = self.patch_size, self.patch_support
        if s <= n:
            return np.arange(n, dtype=np.int64)
        core = n // 4
        step = (s - 1 - core) / (n - core - 1)
        spaced = np.minimum(np.round(core + (np.arange(n - core) + phase) * step), s - 1)
        return np.concatenate([np.arange(core), spaced]).astype(np.int64)

    @property
    def has_views(self) -> bool:
        """Whether patches can be subsampled in several ways (a strided patch, support > N)."""
        return self.patch_support > self.patch_size

    def view_ranks(self, views: int):
        """``views`` rank sets (each (N,)) at evenly spread phases 0, 1/views, …"""
        return [self.patch_ranks(v / views) for v in range(views)]

    @property
    def neighbours_needed(self) -> int:
        return max(self.patch_size, self.patch_support)

    @property
    def point_counts(self) -> Tuple[int, int, int, int, int]:
        """N → M1 → M2 → M3 → M3 (each stage keeps ⌊n/3⌋·2 nearest points; the last keeps all)."""
        n0 = self.patch_size
        m1 = n0 // 3 * 2
        m2 = m1 // 3 * 2
        m3 = m2 // 3 * 2
        return n0, m1, m2, m3, m3

    def validate(self) -> "CMGNetConfig":
        if self.frame not in ("canonical", "official"):
            raise ConfigError(f"frame {self.frame!r}: expected canonical or official")
        if self.qstn_pool and not 0 < self.qstn_pool <= self.patch_size:
            raise ConfigError(
                f"qstn_pool {self.qstn_pool} must be in 1..patch_size {self.patch_size} (or 0: all)"
            )
        n = self.point_counts
        if n[3] < max(self.decoder_k, 2):
            raise ConfigError(f"patch_size {self.patch_size} too small for the hierarchy")
        need = [
            self.knn_large + 1,
            self.hier_k[0] + 1,
            self.hier_k[1] + 1,
            self.hier_k[2] + 1,
            self.hier_k[3] + 1,
        ]
        cands = [n[0], n[0], n[1], n[2], n[3]]
        if any(k > c for k, c in zip(need, cands)):
            raise ConfigError("a neighbourhood is larger than its candidate point set")
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "CMGNetConfig":
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - fields
        if unknown:
            raise ConfigError(f"unknown CMG-Net config keys: {', '.join(sorted(unknown))}")
        d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**d).validate()


PAPER = CMGNetConfig()

FAST = CMGNetConfig(
    patch_size=224,
    patch_support=700,
    knn_small=8,
    knn_large=16,
    hier_k=(16, 16, 8, 8),
    decoder_k=8,
    qstn=(32, 64, 256, 128, 64),
    lfe_transition=12,
    lfe_growth=6,
    phi3=(64, 96),
    hier_global=(192, 48),
    code=48,
    pos_dim=32,
    decoder_hidden=48,
)
"""CPU preset: every module kept; patch 224, k halved, widths about halved (QSTN quartered).

The 224 points are drawn from the 700 nearest (the paper patch's support): the nearest 56 densely,
the rest at evenly spaced ranks. Measured reason: with a dense 224-point patch the network sees
less support than PCA's best k at PCPNet's medium/high noise (k = 256 on our validation shapes:
5.8° CND at σ = 0.006 vs 10.4° for the dense-224 network after 14k samples), so it could not beat it.

Why these numbers (FlopCounterMode): paper 5.54 GFLOP/patch; patch 256 with halved k and widths
0.343 GFLOP (1/16); patch 200 0.268 (1/20.6); this preset 0.205 GFLOP (1/27).
A patch of 224 nearest points on a 100k-point cloud still spans
about three noise sigmas at PCPNet's high noise (0.012 of the diagonal); accuracy of the
shipped weights against PCA and jet is in their metadata. The shipped weights were trained with
this preset but run with ``patch_support`` 400, chosen on the validation shapes
(``benchmarks/select_patch_support.py``): a 700-neighbour support spans both sides of thin parts.
Because the patch is strided, each point can also be predicted from several subsamplings of the
same support (``view_ranks``) and averaged; the weights' metadata names the view count chosen on
validation (``inference.views``).
"""

OFFICIAL = dataclasses.replace(PAPER, eps=0.0, frame="official", hier_skip_nearest=True, qstn_pool=700)
"""The authors' network exactly, as their ``train.py`` builds it: ``paper`` without the fixes
(no epsilons, their PCA frame, hierarchy neighbours at ranks 2…k, the QSTN's 700-point window)."""

PRESETS = {"paper": PAPER, "fast": FAST, "official": OFFICIAL}


def get_preset(name: str) -> CMGNetConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown CMG-Net preset {name!r}; valid: {', '.join(PRESETS)}") from None
