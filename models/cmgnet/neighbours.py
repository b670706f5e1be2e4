"""k nearest neighbours inside each patch of a batch: the native kernel on CPU, PyTorch otherwise.

``PatchNeighbours(p)`` answers every kNN query of one forward pass over patches p (B, N, 3).
On CPU it runs ``native_kernels.c`` (see ``native.py``) on PyTorch's OpenMP threads: one
distance pass and a threshold select per query row, no (B, N, N) matrix. Elsewhere, or without a
C compiler, it builds the (B, N, N) squared distances once and uses ``topk``. Both are exact; they
may order exactly tied neighbours differently; ``benchmarks/native_speed.py`` times the two.
"""

from __future__ import annotations

import torch

from cmgpipe.models.cmgnet.native import native_library

MIN_ROWS_PER_THREAD = 512


def pairwise_sq_dist(p: torch.Tensor) -> torch.Tensor:
    """p (B, N, 3) → (B, N, N) squared distances (‖a‖² + ‖b‖² − 2ab, clamped at 0; 0 on the diagonal)."""
    p = p.float()
    sq = (p * p).sum(-1)
    with torch.autocast(p.device.type, enabled=False):  # bf16 distances would change the kNN graphs
        d = sq[:, :, None] + sq[:, None, :] - 2.0 * p @ p.transpose(1, 2)
    d = d.clamp_min_(0.0)
    d.diagonal(dim1=1, dim2=2).zero_()
    return d


def native_knn(lib, pt: torch.Tensor, m: int, n: int, k: int, include_self: bool) -> torch.Tensor:
    """pt (B, 3, N) float32 contiguous on CPU → (B, m, k) int64 via the native kernel, on
    ``torch.get_num_threads()`` threads."""
    b, _, big_n = pt.shape
    out = torch.empty(b, m, k, dtype=torch.int64)
    threads = max(1, min(torch.get_num_threads(), b * m // MIN_ROWS_PER_THREAD))
    lib.cmg_knn(pt.data_ptr(), b, big_n, m, n, k, int(include_self), threads, out.data_ptr())
    return out


class PatchNeighbours:
    """kNN queries within patches p (B, N, 3): ``self(m, n, k, include_self)`` → (B, m, k) int64,
    the k nearest of each patch's first n points to each of its first m points.

    ``include_self``: ranks 0…k−1 nearest first, the point itself at rank 0. Otherwise the k nearest
    other points, nearest first with ``ordered`` and in an order consumers must not rely on without
    it (they pool over k)."""

    def __init__(self, p: torch.Tensor, native: bool = True):
        self.p = p
        lib = native_library() if native and p.device.type == "cpu" else None
        self.lib = lib if lib is not None and p.shape[1] <= lib.cmg_knn_max_n() else None
        self._pt = None  # native path: p as (B, 3, N), made once for all queries
        self._d = None  # PyTorch path: (B, N, N) distances, diagonal 0 until a query excludes self
        self._self_excluded = False

    @property
    def uses_native(self) -> bool:
        return self.lib is not None

    def __call__(
        self, m: int, n: int, k: int, include_self: bool = False, ordered: bool = False
    ) -> torch.Tensor:
        if not (0 < m <= n <= self.p.shape[1] and 0 < k <= n - (0 if include_self else 1)):
            raise ValueError(
                f"kNN query m={m}, n={n}, k={k} does not fit patches of {self.p.shape[1]} points"
            )
        if self.lib is not None and k <= self.lib.cmg_knn_max_k():
            if self._pt is None:
                self._pt = self.p.detach().float().transpose(1, 2).contiguous()
            return native_knn(self.lib, self._pt, m, n, k, include_self)  # always nearest first
        if self._d is None:
            self._d = pairwise_sq_dist(self.p)
        if include_self == self._self_excluded:  # flip the diagonal in place: 0 (self first) or +inf
            self._d.diagonal(dim1=1, dim2=2).fill_(float("inf") if not include_self else 0.0)
            self._self_excluded = not include_self
        return self._d[:, :m, :n].topk(k, dim=-1, largest=False, sorted=include_self or ordered).indices
