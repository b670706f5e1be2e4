"""Building blocks: every point-wise layer is one large GEMM, channels-last (..., C) by default.

``Dense`` = Linear → BatchNorm → ReLU (the repository's Conv1D / Conv2D / FC / FCL units, which
are the same arithmetic on 1×1 kernels). In eval mode the BatchNorm is folded into the Linear
weights, so inference runs GEMM + ReLU only. Narrow per-edge layers may hold their tensors
channels-first (C, ...) and apply the same weights from the left (``Dense.finish(channels_first=True)``).
"""

from __future__ import annotations

import contextlib
import functools

import torch
import torch.nn.functional as F
from torch import nn

from cmgpipe.models.cmgnet.native import native_library


def float32_on_cpu(t: torch.Tensor):
    """Context that turns CPU autocast off (a no-op elsewhere), for code whose inputs are cast with
    ``.float()``. Used where bf16 autocast is slower than float32 on CPU: GEMMs with 6–36 output
    channels gain little from AMX, while PyTorch's bf16 CPU kernels for adds, index_select and
    in-place ops take 1.5–3× the float32 time (``benchmarks/bf16_breakdown.py``)."""
    if t.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
        return torch.autocast("cpu", enabled=False)
    return contextlib.nullcontext()


class ChannelBN(nn.BatchNorm1d):
    """BatchNorm over the last axis of a (..., C) tensor; statistics over all other axes."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        return super().forward(x.reshape(-1, shape[-1])).reshape(shape)


class Dense(nn.Module):
    """(..., C_in) → (..., C_out): Linear, optional BatchNorm (folded in eval), optional ReLU."""

    def __init__(self, c_in: int, c_out: int, bn: bool = True, relu: bool = True, bias: bool = True):
        super().__init__()
        self.linear = nn.Linear(c_in, c_out, bias=bias)
        self.bn = ChannelBN(c_out) if bn else None
        self.relu = relu

    def pre_activation(self, x: torch.Tensor) -> torch.Tensor:
        """Linear + BN without the ReLU."""
        if self.bn is None:
            return self.linear(x)
        if self.training:
            return self.bn(self.linear(x))
        w, b = self.folded()
        return F.linear(x, w, b)

    _fold_cache = None

    def folded(self):
        """(weight, bias) of Linear∘BN with BN's running statistics (eval mode). Without autograd the
        pair is cached until a parameter or statistic changes (in place: its version; replaced: its
        storage), so inference does not refold every layer on every batch."""
        bn, lin = self.bn, self.linear
        key = None
        if not torch.is_grad_enabled():
            srcs = (lin.weight, lin.bias, bn.weight, bn.bias, bn.running_mean, bn.running_var)
            key = tuple((t.data_ptr(), t._version) for t in srcs if t is not None) + (
                torch.is_inference_mode_enabled(),
            )
            if self._fold_cache is not None and self._fold_cache[0] == key:
                return self._fold_cache[1]
        s = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
        b = lin.bias if lin.bias is not None else torch.zeros_like(bn.running_mean)
        out = lin.weight * s[:, None], (b - bn.running_mean) * s + bn.bias
        if key is not None:
            self._fold_cache = (key, out)
        return out

    def weight_bias(self):
        """Effective (weight, bias) to apply before ``finish``: raw in training, BN-folded in eval."""
        if self.bn is not None and not self.training:
            return self.folded()
        b = self.linear.bias if self.linear.bias is not None else torch.zeros_like(self.linear.weight[:, 0])
        return self.linear.weight, b

    def finish(self, pre: torch.Tensor, relu: bool = True, channels_first: bool = False) -> torch.Tensor:
        """BN (training only; folded otherwise) then ReLU on a pre-activation built from ``weight_bias``.

        ``channels_first``: ``pre`` is (C, ...) instead of (..., C); BN then runs on a (1, C, L)
        view, which PyTorch's CPU kernels reduce faster than (L, C) (same statistics)."""
        if self.bn is not None and self.training:
            if channels_first:
                pre = nn.BatchNorm1d.forward(self.bn, pre.reshape(1, pre.shape[0], -1)).view_as(pre)
            else:
                pre = self.bn(pre)
        return F.relu(pre, inplace=True) if (relu and self.relu) else pre

    factorized = True  # False (CMGNet.set_factorized): plain F.linear + ReLU, as FlopCounterMode counts

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.factorized and not self.training:
            return linear_relu(x, *self.weight_bias(), relu=self.relu)
        y = self.pre_activation(x)
        return F.relu(y, inplace=True) if self.relu else y


@functools.lru_cache(maxsize=None)
def onednn_bf16() -> bool:
    """Whether oneDNN runs bf16 inner products on this CPU (AVX-512 BF16 or AMX; not on AVX2-only CPUs,
    where it cannot create the primitive and F.linear's own bf16 path is used)."""
    check = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    return bool(check()) if check is not None else False


def fused_linear_applies(x: torch.Tensor) -> bool:
    """Whether ``fused_linear`` should run on ``x`` (..., C_in): CPU, no autograd, oneDNN in this
    PyTorch build, and either bf16 autocast (where oneDNN has bf16 on this CPU) or at least 2048 rows
    (below that, in float32, oneDNN's per-call overhead loses to F.linear)."""
    if x.device.type != "cpu" or torch.is_grad_enabled() or not torch.backends.mkldnn.is_available():
        return False
    if not hasattr(torch.ops.mkldnn, "_linear_pointwise"):
        return False
    if torch.is_autocast_enabled("cpu"):
        return torch.get_autocast_dtype("cpu") != torch.bfloat16 or onednn_bf16()
    return x.numel() >= 2048 * x.shape[-1]


def linear_relu(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, relu: bool) -> torch.Tensor:
    """ReLU(x·wᵀ + b) (or without ReLU): ``fused_linear`` where it applies, else F.linear (+ ReLU)."""
    if fused_linear_applies(x):
        return fused_linear(x, w, b, relu)
    y = F.linear(x, w, b)
    return F.relu_(y) if relu else y


def fused_linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, relu: bool) -> torch.Tensor:
    """(..., C_in) → (..., C_out): ReLU(x·wᵀ + b) (or without ReLU) as one oneDNN inner product with
    bias and ReLU fused, in the CPU autocast dtype when autocast is on. ``F.linear`` + ReLU instead
    makes two extra passes over the output (copying the bias into it, then the ReLU). Inference only
    (no autograd)."""
    dt = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else x.dtype
    return torch.ops.mkldnn._linear_pointwise(
        x.to(dt), w.to(dt), b.to(dt), "relu" if relu else "none", [], ""
    )


EDGE_CHUNK = 32768
"""Edges per slice of an eval-mode per-edge pipeline (see ``in_chunks``). Whole, the paper preset's
first hierarchy stage writes a (238,592 × 256) GEMM product per batch of 16 patches to memory and
reads it back for the max over k; a slice stays in cache. Much smaller slices lose to per-call
overhead, much larger ones to memory traffic."""


def in_chunks(fn, rows: int, step: int, dim: int = 0) -> torch.Tensor:
    """``fn(slice)`` over consecutive slices of ``step`` rows covering 0…rows, concatenated along ``dim``.

    Eval-mode per-edge pipelines (gather → GEMMs → max over k) run slice by slice so that their
    per-edge tensors never leave the cache; only the pooled (rows, C) results are kept."""
    if rows <= step:
        return fn(slice(0, rows))
    return torch.cat([fn(slice(s, min(s + step, rows))) for s in range(0, rows, step)], dim=dim)


def _native_for(x: torch.Tensor, native: bool):
    """The native kernels if they apply to x: asked for, CPU, no autograd, float32 or bf16; else None."""
    if not native or x.device.type != "cpu" or torch.is_grad_enabled():
        return None
    if x.dtype not in (torch.float32, torch.bfloat16):
        return None
    return native_library()


def max_neighbour_distance(f: torch.Tensor, nb: torch.Tensor, m: int, native: bool = True):
    """f (B, N_h, C), nb (B·m, k) flat rows of f (``flat_neighbours``) → (B·m,) float32
    max_j ‖f_j − f_i‖ over each centre i's neighbours (centres: the first m points of each patch),
    natively (``cmg_max_dist``), or None where the kernel does not apply (caller's own path)."""
    lib = _native_for(f, native)
    if lib is None:
        return None
    b, nh, c = f.shape
    f, nb = f.contiguous(), nb.contiguous()
    out = torch.empty(nb.shape[0])
    lib.cmg_max_dist(
        f.data_ptr(),
        int(f.dtype == torch.bfloat16),
        c,
        nb.data_ptr(),
        nb.shape[0],
        nb.shape[1],
        m,
        nh,
        torch.get_num_threads(),
        out.data_ptr(),
    )
    return out


def scaled_offsets(
    flat: torch.Tensor, nh: int, nb: torch.Tensor, m: int, eps: float, first: int = 0, native: bool = True
) -> torch.Tensor:
    """flat (B·N_h, 3) float32 contiguous positions, N_h = ``nh`` per patch; nb (R, k) flat rows of
    them (``flat_neighbours``) for centres first … first+R−1 (centre r is point r mod m of patch
    r div m) → (R, k, 3) float32 d_ij = (p_j − p_i) / (max_j ‖p_j − p_i‖ + eps), in one native
    pass where it applies."""
    lib = _native_for(flat, native)
    if lib is None:
        rr = torch.arange(first, first + nb.shape[0], device=flat.device)
        d = rows_at(flat, nb) - flat[(rr // m) * nh + rr % m].unsqueeze(1)
        return d / (d.norm(dim=-1, keepdim=True).amax(dim=1, keepdim=True) + eps)
    nb = nb.contiguous()
    out = torch.empty(*nb.shape, 3)
    lib.cmg_scaled_offsets(
        flat.data_ptr(),
        nb.data_ptr(),
        first,
        nb.shape[0],
        nb.shape[1],
        m,
        nh,
        float(eps),
        torch.get_num_threads(),
        out.data_ptr(),
    )
    return out


def max_mid(x: torch.Tensor, native: bool = True) -> torch.Tensor:
    """x (B, N, C) → (B, C) = x.amax(dim=1); natively on CPU without autograd (``cmg_max_mid``: PyTorch's
    bf16 reduction over a middle dimension is slow on CPU)."""
    lib = _native_for(x, native) if x.dim() == 3 else None
    if lib is None:
        return x.amax(dim=1)
    x = x.contiguous()
    out = torch.empty(x.shape[0], x.shape[2], dtype=x.dtype)
    lib.cmg_max_mid(
        x.data_ptr(), int(x.dtype == torch.bfloat16), *x.shape, out.data_ptr(), torch.get_num_threads()
    )
    return out


def max_over_points(fn, x: torch.Tensor, step: int, native: bool = True) -> torch.Tensor:
    """x (B, N, C) → (B, C') = fn(x).amax(dim=1), evaluated ``step`` points at a time (a running max),
    so that fn's (B, N, C') output is never held whole. fn acts point-wise."""
    n = x.shape[1]
    if n <= step:
        return max_mid(fn(x), native)
    out = max_mid(fn(x[:, :step]), native)
    for s in range(step, n, step):
        out = torch.maximum(out, max_mid(fn(x[:, s : s + step]), native))
    return out


def pool_max(x: torch.Tensor, dim: int, keepdim: bool = False) -> torch.Tensor:
    """``x.amax(dim)`` (max pooling) with a cheaper backward under autograd: ``torch.max``'s values,
    whose backward scatters each output's gradient to its arg-max, where amax's backward makes four
    passes over the whole input (compare with the maximum, cast the mask, divide by the tie count,
    multiply). Ties (measure zero for real-valued activations; after a ReLU, tied zeros get no
    gradient either way) send the gradient to one of them instead of splitting it. Without
    autograd: ``amax`` (no indices to write)."""
    if torch.is_grad_enabled() and x.requires_grad:
        return x.max(dim=dim, keepdim=keepdim).values
    return x.amax(dim=dim, keepdim=keepdim)


def flat_neighbours(idx: torch.Tensor, n: int) -> torch.Tensor:
    """idx (B, M, k) into N = ``n`` points per patch → (B·M, k) indices into the (B·N, ...) flattening."""
    b = idx.shape[0]
    return (idx + (torch.arange(b, device=idx.device) * n).view(b, 1, 1)).reshape(-1, idx.shape[-1])


def rows_at(x: torch.Tensor, ii: torch.Tensor) -> torch.Tensor:
    """x (L, C), ii (R, k) int64 → (R, k, C) = x[ii] (one index_select)."""
    return x.index_select(0, ii.reshape(-1)).view(*ii.shape, x.shape[-1])


def affine_relu(
    x: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor, native: bool = True
) -> torch.Tensor:
    """ReLU(x·scale + shift) (an eval BatchNorm, then ReLU) in the dtype the next GEMM wants: the CPU
    autocast dtype when autocast is on, else x's dtype. x (..., C), scale (C,); shift (C,), or
    (R, C) for x (R, k, C): a per-centre shift broadcast over k.

    Native on CPU without autograd: one pass (``cmg_affine_relu``) instead of addcmul, relu_ and a
    cast (the first two at float32 width, since addcmul promotes bf16 x with float32 scale)."""
    lib = _native_for(x, native)
    out_dtype = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else x.dtype
    per_centre = shift.dim() == 2
    if lib is None or out_dtype not in (torch.float32, torch.bfloat16):
        return F.relu_(torch.addcmul(shift.unsqueeze(1) if per_centre else shift, x, scale)).to(out_dtype)
    x = x.contiguous()
    s, t = scale.float().contiguous(), shift.float().contiguous()
    out = torch.empty(x.shape, dtype=out_dtype)
    lib.cmg_affine_relu(
        x.data_ptr(),
        int(x.dtype == torch.bfloat16),
        s.data_ptr(),
        t.data_ptr(),
        x.shape[1] if per_centre else 0,
        x.numel() // x.shape[-1],
        x.shape[-1],
        out.data_ptr(),
        int(out_dtype == torch.bfloat16),
        torch.get_num_threads(),
    )
    return out


def gather_add_max(
    q: torch.Tensor, nb, d: torch.Tensor, w: torch.Tensor, native: bool = True
) -> torch.Tensor:
    """(R, C) in q's dtype: max over j of q[row(r, j)] + d[r, j]·wᵀ, with q (L, C), d (R, k, 3),
    w (C, 3); row(r, j) = nb[r, j] for nb (R, k) int64, or r·k + j when nb is None (q holds R·k
    per-edge rows; overwritten on the PyTorch path).

    On CPU without autograd, the native kernel (``native_kernels.c: cmg_gather_add_max``) does it
    in one pass that never writes the (R, k, C) edge tensor; otherwise gather, addmm and amax."""
    r, k = d.shape[:2]
    lib = _native_for(q, native)
    if lib is None:
        edges = rows_at(q, nb) if nb is not None else q.view(r, k, q.shape[-1])
        return _edge_addmm_(edges, d, w).amax(dim=1)
    q, d = q.contiguous(), d.float().contiguous()
    wt = w.float().t().contiguous()  # (3, C)
    nb = nb.contiguous() if nb is not None else None
    top = torch.empty(r, q.shape[-1], dtype=torch.float32)
    lib.cmg_gather_add_max(
        q.data_ptr(),
        int(q.dtype == torch.bfloat16),
        q.shape[-1],
        nb.data_ptr() if nb is not None else None,
        d.data_ptr(),
        wt.data_ptr(),
        r,
        k,
        torch.get_num_threads(),
        top.data_ptr(),
    )
    return top.to(q.dtype)


def _edge_addmm_(edges: torch.Tensor, d: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """edges (R, k, C) += d (R, k, 3) · wᵀ, in place and in edges' dtype."""
    flat = edges.view(-1, edges.shape[-1])
    return flat.addmm_(d.reshape(-1, 3).to(flat.dtype), w.t().to(flat.dtype)).view(edges.shape)


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, N, C), idx (B, M, k) int64 → (B, M, k, C): x[b, idx[b, m, j]]."""
    b, n, c = x.shape
    return rows_at(x.reshape(b * n, c), flat_neighbours(idx, n)).view(*idx.shape, c)
