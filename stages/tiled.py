"""Normals tile by tile: each tile of a ``TileGrid`` with a halo is one task (on any executor), the
owned points' normals are stitched back. The halo grows until every owned point's neighbourhood lies
inside it, so interior and border points get the normals of the untiled run."""

from __future__ import annotations

import logging
from typing import Optional

import numpy as np

from cmgpipe.core.errors import ConfigError
from cmgpipe.core.executors import InProcess
from cmgpipe.geometry.tiling import TileIndex, halo_shortfall, iter_chunks, plan_grid
from cmgpipe.stages.normals import build_estimator

log = logging.getLogger(__name__)


def estimate_tile(
    method: str,
    params: dict,
    device: Optional[str],
    points: np.ndarray,
    owned: np.ndarray,
    box: np.ndarray,
    bounds: np.ndarray,
    k: int,
) -> dict:
    """One tile's task. points: (M, 3) float32 candidates; owned: (m,) positions in them → {"normals":
    (m, 3) float32, "reach"} or, when the halo is too narrow, {"short": width lacking, "reach"}."""
    short, reach = halo_shortfall(points, owned, box, bounds, k)
    if short > 0:
        return {"short": short, "reach": reach}
    est = build_estimator(method, params, device)
    return {"normals": est.estimate(points, owned), "reach": reach}


def bounding_box(points: np.ndarray, chunk: int = 4_000_000) -> np.ndarray:
    """(2, 3) float64 min and max corners of (N, 3) points, read in chunks (memmaps stay on disk)."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for sl in iter_chunks(len(points), chunk):
        p = np.asarray(points[sl], np.float64)
        lo, hi = np.minimum(lo, p.min(0)), np.maximum(hi, p.max(0))
    return np.stack([lo, hi])


def first_halo(index: TileIndex, k: int, samples: int = 2000) -> float:
    """A starting halo width: 1.5 × the largest k-th neighbour distance of sampled points in the fullest
    tile (tasks whose halo falls short are rerun wider)."""
    from scipy.spatial import cKDTree

    tiles = index.tiles()
    fullest = tiles[np.argmax(np.diff(index.starts)[tiles])]
    own = np.asarray(index.points[index.owned(fullest)], np.float64)
    if len(own) <= k:
        return float(np.linalg.norm(index.grid.cell))
    pick = np.random.default_rng(0).choice(len(own), size=min(samples, len(own)), replace=False)
    d, _ = cKDTree(own).query(own[pick], k=k)
    return 1.5 * float(d[:, -1].max())


def tiled_normals(
    points: np.ndarray,
    method: str,
    params: Optional[dict] = None,
    tile_points: int = 1_000_000,
    executor=None,
    device: Optional[str] = None,
    out: Optional[np.ndarray] = None,
    progress: bool = False,
    stats: Optional[dict] = None,
) -> np.ndarray:
    """(N, 3) float32 points (array or memmap) → (N, 3) float32 unoriented normals, computed in tiles of
    about ``tile_points`` points, each a task on ``executor`` (default: this process).

    ``out``: an (N, 3) float32 array (e.g. a memmap) to write into. ``stats`` receives ``tiles``,
    ``reruns`` (tasks rerun with a wider halo) and ``halo`` (the widest halo used)."""
    from tqdm.auto import tqdm

    params = dict(params or {})
    est = build_estimator(method, params, device)
    if not hasattr(est, "support"):
        raise ConfigError(f"{method}: cannot run in tiles (it reads no bounded neighbourhood)")
    k = est.support()
    executor = executor or InProcess()
    bounds = bounding_box(points)
    grid = plan_grid(bounds[0], bounds[1], len(points), tile_points)
    index = TileIndex(points, grid)
    out = np.zeros((len(points), 3), np.float32) if out is None else out
    halo = first_halo(index, k)
    tiles = [int(t) for t in index.tiles()]
    log.info("%d points in %d tiles (grid %s), halo %.4g", len(points), len(tiles), grid.dims.tolist(), halo)
    info = {"tiles": len(tiles), "reruns": 0, "halo": halo}
    queue = [(t, halo) for t in tiles][::-1]
    pending = {}
    window = 2 * executor.workers
    bar = tqdm(total=len(tiles), unit="tile", disable=not progress, leave=False)
    while queue or pending:
        while queue and len(pending) < window:
            tile, width = queue.pop()
            cand, owned, box = index.tile_with_halo(tile, width)
            pts = np.ascontiguousarray(points[cand], np.float32)
            task = executor.submit(estimate_tile, method, params, device, pts, owned, box, bounds, k)
            pending[task] = (tile, width, cand[owned])
        task = executor.next_done(set(pending))
        tile, width, owned_global = pending.pop(task)
        ok, res = executor.outcome(task)
        if not ok:
            raise res
        if "short" in res:
            info["reruns"] += 1
            wider = width + 1.25 * res["short"] + 0.01 * width
            info["halo"] = max(info["halo"], wider)
            queue.append((tile, wider))
            continue
        out[owned_global] = res["normals"]
        bar.update(1)
    bar.close()
    if stats is not None:
        stats.update(info)
    return out
