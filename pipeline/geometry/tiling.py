"""Spatial tiles for clouds processed piece by piece: a grid of boxes, each owning the points inside it,
read with a halo around it.

A method that reads the k nearest points of each point gives the same answer on a tile as on the whole
cloud when, for every owned point, its k-th neighbour lies nearer than the halo's border
(``halo_shortfall``): the tile's candidate set then holds every point that could be among the k nearest.
Borders on the cloud's own bounding box do not count (nothing lies beyond them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Optional, Tuple

import numpy as np

from cmgpipe.geometry.neighbours import kth_distance


@dataclass(frozen=True)
class TileGrid:
    """A regular grid over a bounding box.

    Attributes:
        lo, hi: (3,) float64 corners of the cloud's bounding box.
        dims: (3,) int64 cells per axis.
    """

    lo: np.ndarray
    hi: np.ndarray
    dims: np.ndarray

    @property
    def cell(self) -> np.ndarray:
        """(3,) cell edge lengths (float64)."""
        return np.maximum(self.hi - self.lo, 1e-12) / self.dims

    @property
    def count(self) -> int:
        return int(np.prod(self.dims))

    def cell_ids(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points → (N,) int64 flat cell ids (points on the upper border go to the last cell)."""
        ijk = np.floor((np.asarray(points, np.float64) - self.lo) / self.cell).astype(np.int64)
        ijk = np.clip(ijk, 0, self.dims - 1)
        return (ijk[:, 0] * self.dims[1] + ijk[:, 1]) * self.dims[2] + ijk[:, 2]

    def box(self, cell_id: int) -> Tuple[np.ndarray, np.ndarray]:
        """(lo (3,), hi (3,)) of one cell."""
        ijk = np.array(np.unravel_index(int(cell_id), tuple(self.dims)))
        lo = self.lo + ijk * self.cell
        return lo, lo + self.cell

    def cells_overlapping(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Flat ids of the cells that meet the box [lo, hi]."""
        a = np.clip(np.floor((lo - self.lo) / self.cell).astype(np.int64), 0, self.dims - 1)
        b = np.clip(np.floor((hi - self.lo) / self.cell).astype(np.int64), 0, self.dims - 1)
        grids = np.meshgrid(*[np.arange(a[i], b[i] + 1) for i in range(3)], indexing="ij")
        i, j, k = (g.reshape(-1) for g in grids)
        return (i * self.dims[1] + j) * self.dims[2] + k


def plan_grid(lo, hi, n_points: int, tile_points: int) -> TileGrid:
    """A grid of about ``n_points / tile_points`` near-cubic cells over [lo, hi]; thin axes (a LiDAR
    strip's height) get one cell."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    ext = np.maximum(hi - lo, 1e-12)
    want = max(1, int(np.ceil(n_points / max(1, tile_points))))
    if want == 1:
        return TileGrid(lo, hi, np.ones(3, np.int64))
    a, b = 1e-9 * ext.max(), ext.max()  # the cell edge s: cells(s) = prod(ceil(ext / s)) falls with s
    for _ in range(100):
        s = np.sqrt(a * b)
        if np.prod(np.ceil(ext / s)) > want:
            a = s
        else:
            b = s
    return TileGrid(lo, hi, np.ceil(ext / b).astype(np.int64))


class TileIndex:
    """Points sorted by grid cell: the owned points of a cell and the points inside any box, by index.

    Args:
        points: (N, 3) coordinates (an array or a read-only memmap; read in chunks).
        grid: the TileGrid.
    """

    def __init__(self, points: np.ndarray, grid: TileGrid, chunk: int = 4_000_000):
        self.points, self.grid = points, grid
        ids = np.empty(len(points), np.int64)
        for s in range(0, len(points), chunk):
            ids[s : s + chunk] = grid.cell_ids(points[s : s + chunk])
        self.order = np.argsort(ids, kind="stable")
        sorted_ids = ids[self.order]
        self.starts = np.searchsorted(sorted_ids, np.arange(grid.count + 1))

    def tiles(self) -> np.ndarray:
        """Flat ids of the cells that own at least one point."""
        return np.flatnonzero(np.diff(self.starts) > 0)

    def owned(self, cell_id: int) -> np.ndarray:
        """(M,) sorted int64 indices of the points in the cell."""
        return np.sort(self.order[self.starts[cell_id] : self.starts[cell_id + 1]])

    def inside(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """(M,) sorted int64 indices of the points in the box [lo, hi]."""
        cells = self.grid.cells_overlapping(lo, hi)
        idx = np.concatenate([self.order[self.starts[c] : self.starts[c + 1]] for c in cells])
        idx.sort()
        p = np.asarray(self.points[idx], np.float64)
        keep = ((p >= lo) & (p <= hi)).all(axis=1)
        return idx[keep]

    def tile_with_halo(self, cell_id: int, halo: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(candidates (M,) sorted indices, owned (m,) positions of the owned points within candidates,
        (2, 3) the halo box) for one cell read with a halo of width ``halo``."""
        lo, hi = self.grid.box(cell_id)
        box = np.stack([lo - halo, hi + halo])
        cand = self.inside(*box)
        owned = self.owned(cell_id)
        return cand, np.searchsorted(cand, owned), box


def border_distance(p: np.ndarray, box: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """(M,) distance from each of (M, 3) points to the nearest face of the halo ``box`` (2, 3) that counts:
    faces on the cloud's ``bounds`` (2, 3) have nothing beyond them and are infinitely far."""
    lo = np.where(box[0] <= bounds[0], -np.inf, box[0])
    hi = np.where(box[1] >= bounds[1], np.inf, box[1])
    return np.minimum(p - lo, hi - p).min(axis=1)


def halo_shortfall(
    points: np.ndarray,
    owned: np.ndarray,
    box: np.ndarray,
    bounds: np.ndarray,
    k: int,
    among: Optional[np.ndarray] = None,
    scale: float = 1.0,
    extra: float = 0.0,
) -> Tuple[float, float]:
    """How far the halo falls short for k-nearest reads, and the largest k-th neighbour distance.

    Args:
        points: (M, 3) the candidates (a tile and its halo). owned: (m,) positions of the owned points.
        box: (2, 3) the halo box. bounds: (2, 3) the whole cloud's bounding box. k: neighbours read
            (the point itself included). among: (M',) positions of the candidates neighbours are read
            from (None: all of them). scale, extra: a read reaches ``scale`` × the k-th neighbour
            distance + ``extra`` (CMG-Net's geodesic patches search a wider ball along a graph).
    Returns:
        (shortfall, reach): 0 when every owned point's k nearest candidates are its k nearest in the whole
        cloud, else the width the halo lacks; reach = max k-th neighbour distance (float64).
    """
    if len(owned) == 0:
        return 0.0, 0.0
    p = np.asarray(points, np.float64)
    source = points if among is None else points[among]
    if len(source) == 0:
        return 0.0, 0.0
    dk = kth_distance(source, points[owned], min(int(k), len(source))) * (1 + 1e-5)  # float32: margin
    short = scale * dk + extra - border_distance(p[owned], box, bounds)
    return float(max(0.0, short.max())), float(dk.max())


def iter_chunks(n: int, chunk: int) -> Iterator[slice]:
    for s in range(0, n, chunk):
        yield slice(s, min(n, s + chunk))


def chain_shortfall(
    points: np.ndarray, owned: np.ndarray, box: np.ndarray, bounds: np.ndarray, k: int, hops: int
) -> Tuple[float, float]:
    """``halo_shortfall`` for iterated methods: ``hops`` rounds of k-nearest reads (a denoiser's passes)
    carry information ``hops`` neighbourhoods inwards, so the halo must be ``hops`` neighbourhood reaches
    wide. The reach R is the largest k-th neighbour distance among the candidates whose own
    neighbourhood is complete; returns (max(0, 1.1 · hops · R − halo width), R)."""
    p = np.asarray(points, np.float64)
    if len(owned) == 0:
        return 0.0, 0.0
    dk = kth_distance(points, points, min(int(k), len(p))) * (1 + 1e-5)
    border = border_distance(p, box, bounds)
    reach = float(dk[dk <= border].max()) if (dk <= border).any() else float(dk.max())
    width = float(border[owned].min())  # the owned points' nearest border that counts
    return max(0.0, 1.1 * hops * reach - width), reach
