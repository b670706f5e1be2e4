"""CMG-Net (Wu et al., AAAI 2024), implemented from ../shared/design/cmgnet-spec.md.

Shapes: B patches, N points per patch (nearest first, query at index 0, PCA frame), C channels,
k neighbours. Points are row vectors; a rotation R acts as P·R.

Parts (paper names): QSTN → two-scale Local Feature Extraction (LFE) fused by Attentional Feature
Fusion (AFF) → four-stage Hierarchical Geometric Information Fusion (odd stages geometric, even
stages semantic local features) → Position Feature Fusion (PFF) → Weighted Normal Prediction (WNP).
"""

from __future__ import annotations

import dataclasses
from typing import Tuple

import torch
import torch.nn.functional as F
from torch import nn

from cmgpipe.models.cmgnet.config import CMGNetConfig
from cmgpipe.models.cmgnet.layers import (
    EDGE_CHUNK,
    ChannelBN,
    Dense,
    _native_for,
    affine_relu,
    flat_neighbours,
    float32_on_cpu,
    gather,
    gather_add_max,
    in_chunks,
    linear_relu,
    max_neighbour_distance,
    max_over_points,
    pool_max,
    rows_at,
    scaled_offsets,
)
from cmgpipe.models.cmgnet.neighbours import PatchNeighbours


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """q (B, 4) = (w, x, y, z), any non-zero scale → (B, 3, 3) rotation (s = 2/|q|² normalises)."""
    w, x, y, z = q.unbind(-1)
    s = 2.0 / (q * q).sum(-1).clamp_min(1e-12)
    return torch.stack(
        [
            1 - s * (y * y + z * z),
            s * (x * y - w * z),
            s * (x * z + w * y),
            s * (x * y + w * z),
            1 - s * (x * x + z * z),
            s * (y * z - w * x),
            s * (x * z - w * y),
            s * (y * z + w * x),
            1 - s * (x * x + y * y),
        ],
        dim=-1,
    ).view(-1, 3, 3)


class QSTN(nn.Module):
    """Quaternion spatial transformer: (B, N, 3) → R (B, 3, 3). Max over all N points, or over the
    first ``pool`` only (the authors' window)."""

    def __init__(self, widths=(64, 128, 1024, 512, 256), pool: int = 0):
        super().__init__()
        c1, c2, c3, f1, f2 = widths
        self.pool = pool
        self.point_mlp = nn.Sequential(Dense(3, c1), Dense(c1, c2), Dense(c2, c3))
        self.fc = nn.Sequential(Dense(c3, f1), Dense(f1, f2))
        self.out = nn.Linear(f2, 4)
        self.register_buffer("identity_q", torch.tensor([1.0, 0.0, 0.0, 0.0]), persistent=False)

    edge_chunk = EDGE_CHUNK  # eval: the 1024-wide point features are max-pooled this many rows at a time
    native = True  # the native max over points where it loads (CMGNet.set_native)

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        if self.pool:
            p = p[:, : self.pool]
        if self.training:
            g = pool_max(self.point_mlp(p), 1)
        else:
            g = max_over_points(self.point_mlp, p, max(1, self.edge_chunk // p.shape[0]), self.native)
        return quaternion_to_matrix(self.out(self.fc(g)) + self.identity_q)


class EdgeBlock(nn.Module):
    """One LFE block: transition to T channels, edge features, dense edge MLP, max over k.

    x (B, N, C_in), pos (B, N, 3), idx (B, N, k) → (B, N, T + L·G).
    Block 0 edges: [p_j − p_i, h_j − h_i]; later blocks: [h_i, h_j, h_j − h_i].
    """

    def __init__(self, c_in: int, transition: int, growth: int, layers: int, first: bool):
        super().__init__()
        self.first = first
        self.transition = Dense(c_in, transition)
        c = (3 + transition) if first else 3 * transition
        mlp = []
        for i in range(layers):
            last = i == layers - 1
            mlp.append(Dense(c, growth, bn=not last, relu=not last))
            c = growth + (transition if i == 0 else c)
        self.mlp = nn.ModuleList(mlp)

    factorized = True

    def forward(self, x, pos, idx):
        if self.factorized:
            return self._forward_channels_first(x, pos, idx)
        h = self.transition(x)
        hj = gather(h, idx)
        hi = h.unsqueeze(2).expand_as(hj)
        if self.first:
            e = torch.cat([gather(pos, idx) - pos.unsqueeze(2), hj - hi], dim=-1)
        else:
            e = torch.cat([hi, hj, hj - hi], dim=-1)
        u = hi
        for i, layer in enumerate(self.mlp):
            a = layer(e if i == 0 else u)
            u = torch.cat([a, u], dim=-1)
        return pool_max(u, 2)

    edge_chunk = EDGE_CHUNK

    def _forward_channels_first(self, x, pos, idx):
        """The literal form's arithmetic without materialising edge concatenations: the first
        layer acts on per-point projections (W[h_i, h_j, h_j − h_i] = (W₁ − W₃)h_i + (W₂ + W₃)h_j),
        and every h_i term of the dense layers is computed once per point instead of once per edge.

        Per-edge tensors are laid out (C, k, R) for R centres: the edge layers are only 6–36
        channels wide, so channels-last they would make every add, BN and max over k a short
        strided loop. This way each layer is one wide GEMM (C_out × C_in)·(C_in × k·R) accumulated
        in place over the dense inputs, adds and the max over k run along contiguous rows of R
        points (8× faster than a max over an inner k), and BN sees a (1, C, L) tensor. The last
        layer (no BN, no ReLU) adds its per-point term after the max. In eval mode the B·N
        centres go ``edge_chunk`` edges at a time (``in_chunks``); in training all at once (BN
        statistics over the whole batch)."""
        h = self.transition(x)  # (B, N, T)
        b_, n, t = h.shape
        k = idx.shape[-1]
        bn = b_ * n
        nb_all = flat_neighbours(idx, n)  # (B·N, k)
        h_cf = h.reshape(bn, t).t().contiguous()  # (T, B·N)

        w, b = self.mlp[0].weight_bias()
        if self.first:  # W[p_j − p_i, h_j − h_i] + b = g_j + (b − g_i), g = W[p, h]
            proj = w @ torch.cat([pos.reshape(bn, 3).t(), h_cf])  # (G, B·N)
            centre0 = b[:, None] - proj
        else:
            w1, w2, w3 = w[:, :t], w[:, t : 2 * t], w[:, 2 * t :]
            proj, centre0 = (w2 + w3) @ h_cf, torch.addmm(b[:, None], w1 - w3, h_cf)
        specs = []  # per dense layer: (layer, weight columns per input, per-point term, is last)
        for i, layer in enumerate(self.mlp[1:], start=1):
            w, b = layer.weight_bias()
            # W·[a_{i−1}, …, a_0, h_i]: one GEMM per dense input accumulated in place (no concatenation)
            cols = torch.split(w, [self.mlp[j].linear.out_features for j in reversed(range(i))] + [t], dim=1)
            last = i == len(self.mlp) - 1 and not layer.relu and layer.bn is None
            specs.append((layer, cols, torch.addmm(b[:, None], cols[-1], h_cf), last))

        def pooled(sl):
            flat = nb_all[sl].t().reshape(-1)  # (k·R), k-major
            r = flat.numel() // k
            pre = proj.index_select(1, flat).view(-1, k, r).add_(centre0[:, sl].unsqueeze(1))
            acts = [self.mlp[0].finish(pre, channels_first=True)]
            tops = []
            for layer, cols, centre, last in specs:
                pre = (cols[0] @ acts[-1].view(acts[-1].shape[0], -1)).view(-1, k, r)
                for wc, a in zip(cols[1:-1], acts[-2::-1]):
                    pre = _wmm_acc(pre, wc, a)
                if last:
                    tops.append(pool_max(pre, 1) + centre[:, sl])
                    break
                acts.append(layer.finish(pre.add_(centre[:, sl].unsqueeze(1)), channels_first=True))
            return torch.cat(tops + [pool_max(a, 1) for a in acts[::-1]], dim=0)  # (C_out − T, R)

        step = bn if self.training else max(1, self.edge_chunk // k)
        return torch.cat([in_chunks(pooled, bn, step, dim=1), h_cf], dim=0).t().reshape(b_, n, -1)

    def native_fits(self, lib) -> bool:
        """Whether ``cmg_edge_block`` computes this block: equal widths within its limits, ReLU on
        every layer but the last, the last without BN or ReLU (how __init__ builds it)."""
        g = {layer.linear.out_features for layer in self.mlp}
        return (
            len(g) == 1
            and g.pop() <= lib.cmg_edge_block_max_g()
            and len(self.mlp) <= lib.cmg_edge_block_max_layers()
            and all(layer.relu for layer in self.mlp[:-1])
            and not self.mlp[-1].relu
            and self.mlp[-1].bn is None
            and self.transition.relu
        )

    def forward_native_cf(self, lib, x_cf, pos_cf, nb_all):
        """Eval with the native kernel, channels-first throughout: x_cf (C_in, B·N), pos_cf (3, B·N),
        nb_all (B·N, k) → (C_out, B·N) float32, rows [max a_{L−1}, …, max a_0, h] as ``forward``.
        The kernel (``native_kernels.c: cmg_edge_block``) writes the pooled rows and every per-point
        term goes straight into its buffer, so a block costs its GEMMs, the kernel and nothing else."""
        g, nl, bn = self.mlp[0].linear.out_features, len(self.mlp), x_cf.shape[1]
        wt, bt = self.transition.weight_bias()
        t = wt.shape[0]
        out = torch.empty(nl * g + t, bn)
        h_cf = torch.addmm(bt[:, None], wt, x_cf, out=out[nl * g :]).relu_()  # (T, B·N)
        centre = torch.empty(nl, g, bn)
        w, b = self.mlp[0].weight_bias()
        if self.first:  # W[p_j − p_i, h_j − h_i] + b = g_j + (b − g_i)
            proj = torch.addmm(torch.mm(w[:, 3:], h_cf), w[:, :3], pos_cf)
            torch.sub(b[:, None], proj, out=centre[0])
        else:
            proj = torch.mm(w[:, t : 2 * t] + w[:, 2 * t :], h_cf)
            torch.addmm(b[:, None], w[:, :t] - w[:, 2 * t :], h_cf, out=centre[0])
        packed = []
        for i, layer in enumerate(self.mlp[1:], start=1):
            w, b = layer.weight_bias()
            packed.append(w[:, : i * g].reshape(-1))  # columns a_{i−1}, …, a_0
            torch.addmm(b[:, None], w[:, i * g :], h_cf, out=centre[i])
        w_all = torch.cat(packed).contiguous() if packed else torch.zeros(1)
        nb_all, proj = nb_all.contiguous(), proj.contiguous()
        lib.cmg_edge_block(
            proj.data_ptr(),
            centre.data_ptr(),
            w_all.data_ptr(),
            nb_all.data_ptr(),
            bn,
            g,
            nl,
            nb_all.shape[1],
            torch.get_num_threads(),
            out.data_ptr(),
        )
        return out


class LFEBranch(nn.Module):
    """Local feature extraction at one scale: ``blocks`` EdgeBlocks on a static kNN graph."""

    def __init__(self, cfg: CMGNetConfig):
        super().__init__()
        t, g, n = cfg.lfe_transition, cfg.lfe_growth, cfg.lfe_layers
        self.blocks = nn.ModuleList(
            [EdgeBlock(3 if b == 0 else cfg.lfe_out, t, g, n, first=b == 0) for b in range(cfg.lfe_blocks)]
        )

    native = True  # channels-first blocks on the native kernel in eval where it loads (CMGNet.set_native)

    def forward(self, pos, idx):
        """pos (B, N, 3), idx (B, N, k) → (B, N, C_lfe)."""
        lib = _native_for(pos, self.native) if not self.training else None
        fits = lib is not None and all(blk.factorized and blk.native_fits(lib) for blk in self.blocks)
        if fits and pos.dtype == torch.float32:
            b, n, _ = pos.shape
            nb_all, pos_cf = flat_neighbours(idx, n), pos.reshape(b * n, 3).t()
            x = pos_cf
            for blk in self.blocks:
                x = blk.forward_native_cf(lib, x, pos_cf, nb_all)
            return x.t().reshape(b, n, -1)
        x = pos
        for blk in self.blocks:
            x = blk(x, pos, idx)
        return x


class AFF(nn.Module):
    """Attentional feature fusion: one sigmoid weight per channel from the mean of both scales."""

    def __init__(self, c: int, reduction: int = 4):
        super().__init__()
        self.squeeze = nn.Linear(c, c // reduction, bias=False)
        self.excite = nn.Linear(c // reduction, c, bias=False)

    def forward(self, y1, y2):
        """y1, y2 (B, N, C) → (B, N, C) = a·y1 + (1 − a)·y2."""
        a = torch.sigmoid(self.excite(F.relu(self.squeeze((y1 + y2).mean(dim=1))))).unsqueeze(1)
        return a * y1 + (1 - a) * y2


class HierarchicalStage(nn.Module):
    """One stage of hierarchical geometric information fusion (the code's HierarchicalLayer).

    F (B, N_h, C) and QSTN-frame positions (B, N, 3) → F' (B, M_h, C) and the global G_h (B, C_g).
    Odd stages use geometric local features [p_i, d̂_ij, φ(d̂_ij)]; even stages semantic ones
    [p_i, d̂_ij, Δ̂f_ij]; both normalised per centre by their largest neighbour length (+eps).
    """

    def __init__(
        self, c: int, c_global_in: int, c_global: int, geometric: bool, has_previous: bool, eps: float
    ):
        super().__init__()
        self.geometric, self.has_previous, self.eps = geometric, has_previous, eps
        self.global_conv = Dense(c, c_global_in)
        self.global_fc = Dense(c_global_in, c_global)
        if geometric:
            self.phi_in = Dense(3, 64)
            self.phi_res = Dense(64, 64)
            c_edge = 3 + 3 + 64
        else:
            c_edge = 3 + 3 + c
        self.local = Dense(c_edge, c)
        self.fuse = Dense(c_global * (2 if has_previous else 1) + c, c)

    factorized = True
    edge_chunk = EDGE_CHUNK
    native = True  # eval: native offsets, radii, gather-add-max, fuse and max-pool where they load

    def forward(self, f, pos, idx, m: int, g_prev=None):
        """f (B, N_h, C), pos (B, N, 3), idx (B, m, k) into the first N_h points."""
        if self.training:
            g = pool_max(self.global_conv(f), 1)
        else:
            g = max_over_points(self.global_conv, f, max(1, self.edge_chunk // f.shape[0]), self.native)
        g = self.global_fc(g)  # (B, C_g)
        if not self.factorized:
            local = self._local_direct(f, pos, idx, m)
        else:
            local = (self._local_factorized if self.training else self._local_chunked)(f, pos, idx, m)
        if self.factorized and not self.training:
            return self._fuse_eval(local, g, g_prev) + f[:, :m], g
        parts = [g.unsqueeze(1).expand(-1, m, -1)]
        if self.has_previous:
            parts.append(g_prev.unsqueeze(1).expand(-1, m, -1))
        z = torch.cat(parts + [local], dim=-1)
        return self.fuse(z) + f[:, :m], g

    def _fuse_eval(self, local, g, g_prev):
        """fuse([G, G_prev, local]) without tiling the globals over the m centres: their part of
        the GEMM is a per-patch term, the fuse layer's bias, entering the affine-ReLU as a
        per-patch shift (BN folded)."""
        w, b = self.fuse.weight_bias()
        cg = g.shape[-1]
        per_patch = F.linear(g, w[:, :cg], b).float()  # (B, C)
        if self.has_previous:
            per_patch = per_patch + F.linear(g_prev, w[:, cg : 2 * cg]).float()
        pre = F.linear(local, w[:, (2 if self.has_previous else 1) * cg :])  # (B, m, C)
        return affine_relu(pre, torch.ones_like(per_patch[0]), per_patch, self.native)

    def _local_direct(self, f, pos, idx, m):
        pi = pos[:, :m]
        d = gather(pos, idx) - pi.unsqueeze(2)
        d = d / (pool_max(d.norm(dim=-1, keepdim=True), 2, keepdim=True) + self.eps)
        tiled = pi.unsqueeze(2).expand_as(d)
        if self.geometric:
            t = self.phi_in(d)
            edge = torch.cat([tiled, d, self.phi_res(t) + t], dim=-1)
        else:
            delta = gather(f, idx) - f[:, :m].unsqueeze(2)
            delta = delta / (pool_max(delta.norm(dim=-1, keepdim=True), 2, keepdim=True) + self.eps)
            edge = torch.cat([tiled, d, delta], dim=-1)
        return pool_max(self.local(edge), 2) + f[:, :m]

    def _local_factorized(self, f, pos, idx, m):
        """Training form, same arithmetic as ``_local_direct``: the p_i term is computed once per
        centre, and for semantic stages W·(f_j − f_i)/r_i = (Q_j − Q_i)/r_i with Q = W·f computed
        once per point; the per-centre normaliser r_i comes from a Gram matrix instead of gathered
        differences. BN needs the per-edge values, so nothing moves past the max here (eval:
        ``_local_chunked``)."""
        w, b = self.local.weight_bias()
        pi = pos[:, :m]
        d = gather(pos, idx) - pi.unsqueeze(2)
        d = d / (pool_max(d.norm(dim=-1, keepdim=True), 2, keepdim=True) + self.eps)
        centre = F.linear(pi, w[:, :3], b)  # (B, m, C)
        if self.geometric:
            t = self.phi_in(d)
            pre = _addmm_(F.linear(self.phi_res(t) + t, w[:, 6:]), d, w[:, 3:6])
        else:
            q = F.linear(f, w[:, 6:])
            r = self._feature_radius(f, idx, m)[..., None]  # (B, m, 1)
            pre = _addmm_(gather(q, idx), d * r.unsqueeze(2), w[:, 3:6])  # (B, m, k, C)
            pre = (pre - q[:, :m].unsqueeze(2)) / r.unsqueeze(2)
        pre = pre + centre.unsqueeze(2)
        if self.local.bn is not None:
            pre = self.local.bn(pre)
        return F.relu(pool_max(pre, 2)) + f[:, :m]

    def _local_chunked(self, f, pos, idx, m):
        """Eval form of ``_local_factorized`` (BN folded): every per-centre term moves past the max
        over k, which commutes with adding a constant and with dividing by r_i > 0. All B·m centres
        go ``edge_chunk`` edges at a time (``in_chunks``): only the pooled (B·m, C) rows are kept,
        never the (B, m, k, C) edges."""
        w, b = self.local.weight_bias()
        bsz, n_h, c = f.shape
        k = idx.shape[-1]
        nb_all = flat_neighbours(idx, n_h)  # (B·m, k)
        pos_h = pos[:, :n_h].reshape(-1, 3).float().contiguous()  # (B·N_h, 3), once for all slices
        pi = pos[:, :m].reshape(-1, 3)
        fi = f[:, :m].reshape(-1, c)
        centre = F.linear(pi, w[:, :3], b)  # (B·m, C)
        if not self.geometric:
            q = F.linear(f, w[:, 6:])
            r = max_neighbour_distance(f, nb_all, m, self.native)
            r = (r + self.eps if r is not None else self._feature_radius(f, idx, m)).reshape(
                -1, 1
            )  # (B·m, 1)
            centre = centre - q[:, :m].reshape(-1, c) / r
            q = q.reshape(-1, c)

        def pooled(sl):
            nb = nb_all[sl]
            d = scaled_offsets(pos_h, n_h, nb, m, self.eps, sl.start, self.native)  # (R, k, 3)
            if self.geometric:
                t = self.phi_in(d)
                edges = F.linear(self.phi_res(t).add_(t), w[:, 6:])  # (R, k, C)
                top = gather_add_max(edges.view(-1, c), None, d, w[:, 3:6], self.native)
            else:
                top = gather_add_max(q, nb, d * r[sl].unsqueeze(1), w[:, 3:6], self.native) / r[sl]
            return F.relu(top + centre[sl]) + fi[sl]

        return in_chunks(pooled, bsz * m, max(1, self.edge_chunk // k)).view(bsz, m, c)

    def _feature_radius(self, f, idx, m):
        """r_i = max_j ‖f_j − f_i‖ + eps (B, m) from a Gram matrix, always in float32: in bf16 the
        cancellation in ‖a‖² + ‖b‖² − 2ab would wreck small radii."""
        with torch.autocast(f.device.type, enabled=False):
            f = f.float()
            sq = (f * f).sum(-1)
            gram = torch.gather(f[:, :m] @ f.transpose(1, 2), 2, idx)
            dist2 = sq[:, :m, None] + torch.gather(sq.unsqueeze(1).expand(-1, m, -1), 2, idx) - 2 * gram
            return pool_max(dist2.clamp_min(0), 2).sqrt() + self.eps


def _gemm_acc(out: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """out + a·b for 2-D ``out`` as one GEMM with beta = 1: in place when no gradient is recorded
    (in place on a view would make autograd copy the whole tensor in backward); in out's dtype
    (in-place ops are outside autocast's casting)."""
    a, b = a.to(out.dtype), b.to(out.dtype)
    if torch.is_grad_enabled() and (out.requires_grad or a.requires_grad or b.requires_grad):
        return torch.addmm(out, a, b)
    return out.addmm_(a, b)


def _addmm_(out: torch.Tensor, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Channels-last: out (..., C_out) + x (..., C_in) · wᵀ → (..., C_out), ``out`` contiguous."""
    return _gemm_acc(out.view(-1, out.shape[-1]), x.reshape(-1, x.shape[-1]), w.t()).view(out.shape)


def _wmm_acc(out: torch.Tensor, w: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """Channels-first: out (C_out, ...) + w (C_out, C_in) · a (C_in, ...) → (C_out, ...)."""
    return _gemm_acc(out.view(out.shape[0], -1), w, a.reshape(a.shape[0], -1)).view(out.shape)


class Encoder(nn.Module):
    """QSTN + LFE/AFF + hierarchy + head: patch (B, N, 3) → code (B, M3, C_code), R, P', kNN lists."""

    def __init__(self, cfg: CMGNetConfig):
        super().__init__()
        self.cfg = cfg
        self.qstn = QSTN(cfg.qstn, cfg.qstn_pool)
        self.lfe_small = LFEBranch(cfg)
        self.lfe_large = LFEBranch(cfg)
        self.aff = AFF(cfg.lfe_out, cfg.aff_reduction)
        self.phi3 = nn.Sequential(Dense(cfg.lfe_out, cfg.phi3[0]), Dense(cfg.phi3[0], cfg.phi3[1]))
        c, (cgi, cg) = cfg.phi3[1], cfg.hier_global
        self.stages = nn.ModuleList(
            [
                HierarchicalStage(c, cgi, cg, geometric=h % 2 == 0, has_previous=h > 0, eps=cfg.eps)
                for h in range(4)
            ]
        )
        self.head_res = Dense(c, c)
        self.head_code = Dense(c, cfg.code)

    native = True  # False (CMGNet.set_native): PyTorch distances + top-k even on CPU

    def forward(self, p):
        cfg = self.cfg
        counts = cfg.point_counts
        knn = PatchNeighbours(p, native=self.native)  # on the input: kNN is rotation-invariant
        k_all = max(cfg.knn_small, cfg.knn_large, cfg.decoder_k - 1, cfg.hier_k[0])
        full = knn(counts[0], counts[0], k_all + 1, include_self=True)  # ranks 0…k_all, one query
        idx_s, idx_l = full[..., 1 : cfg.knn_small + 1], full[..., 1 : cfg.knn_large + 1]
        r = self.qstn(p)
        with float32_on_cpu(p):  # see float32_on_cpu: the LFE's 6–36-channel edge layers lose in bf16
            pr = p.float() @ r.float()
            f_s, f_l = self.lfe_small(pr, idx_s), self.lfe_large(pr, idx_l)
        f = self.phi3(self.aff(f_s, f_l))
        g = None
        first = 2 if cfg.hier_skip_nearest else 1  # the authors' code drops the nearest neighbour too
        for h, stage in enumerate(self.stages):
            if h == 0:  # candidates = the whole patch: the first stage's neighbours are ranks 1…k of ``full``
                idx = full[:, : counts[1], first : cfg.hier_k[0] + 1]
            else:
                idx = knn(counts[h + 1], counts[h], cfg.hier_k[h], ordered=first > 1)[..., first - 1 :]
            f, g = stage(f, pr, idx, counts[h + 1], g)
        f = self.head_res(f) + f
        return self.head_code(f), r, pr, full[:, : counts[3], : cfg.decoder_k]


class PFF(nn.Module):
    """Position feature fusion: per innermost point, a conditioned pre-activation ResNet over its
    k nearest patch points (self included), max-pooled → (B, M3, H)."""

    def __init__(self, cfg: CMGNetConfig):
        super().__init__()
        h, c_in = cfg.decoder_hidden, 3 + cfg.pos_dim + cfg.code
        self.pos = nn.Sequential(nn.Linear(3, cfg.pos_dim), nn.ReLU(), nn.Linear(cfg.pos_dim, cfg.pos_dim))
        self.inp = nn.Linear(c_in, h)
        self.blocks = nn.ModuleList(
            [
                nn.ModuleDict(
                    {
                        "bn1": ChannelBN(h),
                        "fc1": nn.Linear(h, h),
                        "bn2": ChannelBN(h),
                        "fc2": nn.Linear(h, h),
                        "cond": nn.Linear(c_in, h),
                    }
                )
                for _ in range(cfg.decoder_blocks)
            ]
        )
        self.out_bn = ChannelBN(h)
        self.out = nn.Linear(h, h)

    factorized = True
    edge_chunk = EDGE_CHUNK
    native = True  # the native affine-ReLU kernel where it loads (CMGNet.set_native)

    def forward(self, code, pr, idx):
        """code (B, M, C_code), pr (B, N, 3), idx (B, M, k) → (B, M, H)."""
        if not self.training and self.factorized:
            return self._forward_eval(code, pr, idx)
        delta = gather(pr, idx) - pr[:, : idx.shape[1]].unsqueeze(2)
        pf = torch.cat([delta, self.pos(delta)], dim=-1)
        if self.factorized:  # input and conditioning layers: code terms once per point, not per edge
            lins = [self.inp] + [b["cond"] for b in self.blocks]
            npf = pf.shape[-1]
            w_pf = torch.cat([lin.weight[:, :npf] for lin in lins])
            w_code = torch.cat([lin.weight[:, npf:] for lin in lins])
            bias = torch.cat([lin.bias for lin in lins])
            allx = (F.linear(pf, w_pf) + F.linear(code, w_code, bias).unsqueeze(2)).split(
                self.inp.out_features, -1
            )
            net, conds = allx[0], allx[1:]
        else:
            xi = torch.cat([pf, code.unsqueeze(2).expand(-1, -1, idx.shape[2], -1)], dim=-1)
            net, conds = self.inp(xi), [b["cond"](xi) for b in self.blocks]
        for b, c in zip(self.blocks, conds):
            y = b["fc1"](F.relu(b["bn1"](net)))
            net = net + b["fc2"](F.relu(b["bn2"](y))) + c
        return pool_max(self.out(F.relu(self.out_bn(net))), 2)

    def _forward_eval(self, code, pr, idx):
        """Eval mode, in place on one (R, k, H) residual stream per slice of ``edge_chunk`` edges
        (``in_chunks``): the input and conditioning layers split into a per-edge GEMM on the
        position features, accumulated into the stream (beta = 1), and a per-point code term (with
        fc2's bias) broadcast over k; bn2 folded into fc1; the output layer's bias added after the
        max (it is constant over k)."""
        bsz, m, k = idx.shape
        npf = 3 + self.pos[0].out_features
        lins = [self.inp] + [b["cond"] for b in self.blocks]
        biases = [self.inp.bias] + [b["cond"].bias + b["fc2"].bias for b in self.blocks]
        per_point = F.linear(code, torch.cat([lin.weight[:, npf:] for lin in lins]), torch.cat(biases))
        per_point = per_point.reshape(bsz * m, -1).split(self.inp.out_features, -1)  # (B·M, H) each
        layers = []  # per block: bn1 (scale, shift), fc1 with bn2 folded, fc2, the block's position weights
        for b, lin in zip(self.blocks, lins[1:]):
            s2, t2 = _bn_affine(b["bn2"])
            layers.append(
                (
                    _bn_affine(b["bn1"]),
                    b["fc1"].weight * s2[:, None],
                    b["fc1"].bias * s2 + t2,
                    b["fc2"].weight,
                    lin.weight[:, :npf],
                )
            )
        s_out, t_out = _bn_affine(self.out_bn)
        nb_all = flat_neighbours(idx, pr.shape[1])
        pr_flat, centres = pr.reshape(-1, 3), pr[:, :m].reshape(-1, 3)

        def pooled(sl):
            delta = rows_at(pr_flat, nb_all[sl]) - centres[sl].unsqueeze(1)  # (R, k, 3)
            pos_f = self.pos(delta)
            pf = torch.cat(
                [delta.to(pos_f.dtype), pos_f], dim=-1
            )  # in the GEMM dtype: cast once, not per GEMM
            # the stream without its per-point terms; their running sum ``held`` (R, H) enters as a
            # per-centre shift of each affine-ReLU: relu((net + held)·s + t) = relu(net·s + held·s + t)
            net = F.linear(pf, self.inp.weight[:, :npf])
            held = per_point[0][sl].float()
            for ((s1, t1), w1, b1, w2, w_pf), pp in zip(layers, per_point[1:]):
                y = linear_relu(
                    affine_relu(net, s1, torch.addcmul(t1, held, s1), self.native), w1, b1, relu=True
                )
                net = _addmm_(_addmm_(net, y, w2), pf, w_pf)
                held = held + pp[sl]
            return F.linear(
                affine_relu(net, s_out, torch.addcmul(t_out, held, s_out), self.native), self.out.weight
            ).amax(dim=1)

        return in_chunks(pooled, bsz * m, max(1, self.edge_chunk // k)).view(bsz, m, -1) + self.out.bias


def _bn_affine(bn: nn.BatchNorm1d):
    """(scale, shift) of an eval-mode BatchNorm: bn(x) = x·scale + shift."""
    s = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    return s, bn.bias - bn.running_mean * s


class WNP(nn.Module):
    """Weighted normal prediction: per-point weights w = 0.01 + sigmoid(·), weighted features,
    max over points, Linear → unit normal (B, 3) and weights (B, M)."""

    def __init__(self, h: int):
        super().__init__()
        self.conv1 = Dense(h, h)
        self.weight = nn.Linear(h, 1)
        self.conv2 = Dense(h, h)
        self.normal = nn.Linear(h, 3)

    def forward(self, f):
        hf = self.conv1(f)
        w = 0.01 + torch.sigmoid(self.weight(hf))  # (B, M, 1)
        n = self.normal(pool_max(self.conv2(hf * w), 1))
        return F.normalize(n, dim=-1, eps=1e-12), w.squeeze(-1)


class CMGNet(nn.Module):
    """The whole network. forward(patch (B, N, 3) in the PCA frame) →
    (normal n' (B, 3) in the QSTN frame, weights (B, M3), R (B, 3, 3)).

    The normal in the PCA frame is n'·Rᵀ (``predict_pca_frame``)."""

    def __init__(self, cfg: CMGNetConfig = CMGNetConfig()):
        super().__init__()
        self.cfg = cfg.validate()
        self.encoder = Encoder(cfg)
        self.pff = PFF(cfg)
        self.wnp = WNP(cfg.decoder_hidden)

    def forward(self, p: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if p.dim() != 3 or p.shape[1:] != (self.cfg.patch_size, 3):
            raise ValueError(f"expected patches (B, {self.cfg.patch_size}, 3), got {tuple(p.shape)}")
        code, r, pr, idx = self.encoder(p)  # idx: decoder neighbourhoods (self + k − 1 nearest)
        n, w = self.wnp(self.pff(code, pr, idx))
        return n, w, r

    def set_factorized(self, on: bool = True) -> "CMGNet":
        """Factorised edge layers (default, fast) or the literal concatenate-then-GEMM form (the
        spec's FLOP count). Both compute the same function."""
        for mod in self.modules():
            if hasattr(type(mod), "factorized"):
                mod.factorized = on
        return self

    def set_edge_chunk(self, edges: int = EDGE_CHUNK) -> "CMGNet":
        """Edges per slice of the eval-mode per-edge pipelines (``layers.in_chunks``); the result
        does not depend on it beyond float rounding."""
        for mod in self.modules():
            if hasattr(type(mod), "edge_chunk"):
                mod.edge_chunk = int(edges)
        return self

    def set_native(self, on: bool = True) -> "CMGNet":
        """Use the native CPU kernels where they load (``native.py``: patch kNN, LFE edge blocks, the
        stages' offsets, radii, gather-add-max and fuse, PFF's affine-ReLU, max over points); off:
        PyTorch only. Same results up to float rounding and kNN ties."""
        for mod in self.modules():
            if hasattr(type(mod), "native"):
                mod.native = bool(on)
        return self

    def predict_pca_frame(self, p: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) → (B, 3) unit normals in the input (PCA) frame: n'·Rᵀ."""
        n, _, r = self(p)
        return (n.unsqueeze(1) @ r.transpose(1, 2)).squeeze(1)


def with_patch_support(model: "CMGNet", support: int) -> "CMGNet":
    """``model`` drawing its patches from ``support`` neighbour ranks: itself when it already does, else
    a copy with the same weights (the support changes no weight) on the same device."""
    if support == model.cfg.patch_support:
        return model
    device = next(model.parameters()).device
    view = CMGNet(dataclasses.replace(model.cfg, patch_support=support)).to(device)
    view.load_state_dict(model.state_dict())
    return view.train(model.training)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
