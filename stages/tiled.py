"""Normals tile by tile: each tile of a ``TileGrid`` with a halo is one task (on any executor), the
owned points' normals are stitched back. The halo grows until every owned point's neighbourhood lies
inside it, so interior and border points get the normals of the untiled run."""

from __future__ import annotations

import logging
from typing import Optional

import numpy as np

from cmgpipe.core.errors import ConfigError
from cmgpipe.core.executors import InProcess
from cmgpipe.core.registry import DENOISERS, parameter_names
from cmgpipe.geometry.tiling import TileIndex, chain_shortfall, halo_shortfall, iter_chunks, plan_grid
from cmgpipe.models.denoise import adaptive_sigma
from cmgpipe.stages.providers import build_estimator

log = logging.getLogger(__name__)


def estimate_tile(
    method: str,
    params: dict,
    device: Optional[str],
    k: int,
    budget_per_point: Optional[float],
    points: np.ndarray,
    owned: np.ndarray,
    box: np.ndarray,
    bounds: np.ndarray,
) -> dict:
    """One tile's task (``k``: the estimator's ``support()``). points: (M, 3) float32 candidates; owned: (m,)
    positions in them → {"normals": (m, 3) float32, "reach"} or, when the halo is too narrow, {"short":
    width lacking, "reach"}. ``budget_per_point``: the tile's ``time_budget``, in seconds per owned
    point (None: the estimator has none)."""
    if budget_per_point:
        params = {**params, "time_budget": budget_per_point * len(owned)}
    est = build_estimator(method, params, device)
    # an estimator that reads its neighbours from a subsample (CMG-Net's support scale) names it; the
    # index it builds for that serves the estimate too
    index = est.patch_index(points) if hasattr(est, "patch_index") else None
    reach_kw = index.halo_reach() if index is not None and hasattr(index, "halo_reach") else {}
    reads, filter_short = filter_reads(est, points, owned, box, bounds)
    short, reach = halo_shortfall(
        points, reads, box, bounds, k, None if index is None else index.kept, **reach_kw
    )
    short = max(short, filter_short)
    if short > 0:
        return {"short": short, "reach": reach}
    kw = {} if index is None else {"index": index}
    return {"normals": est.estimate(points, owned, **kw), "reach": reach}


def filter_reads(est, points: np.ndarray, owned: np.ndarray, box: np.ndarray, bounds: np.ndarray):
    """(rows, shortfall) for an estimator that filters its normals over neighbour rings (CMG-Net's normal
    filter, decided before the tiles): the candidate rows whose estimate the owned points' filtered
    normals read, and how far the halo falls short for the filter's own neighbour reads; (owned, 0.0)
    for an estimator without one."""
    from cmgpipe.geometry.normal_filter import query_rings

    smooth = est.filter_settings(points) if hasattr(est, "filter_settings") else {}
    if not smooth or len(owned) == 0:
        return owned, 0.0
    k = int(min(smooth["k"], len(points)))
    rings, _ = query_rings(points, owned, k, int(smooth["iterations"]))
    short, _ = halo_shortfall(points, rings[-2], box, bounds, k)
    return rings[-1], short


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


def run_tiles(
    points: np.ndarray,
    task,
    args: tuple,
    k: int,
    tile_points: int,
    executor=None,
    progress: bool = False,
    stats: Optional[dict] = None,
    per_point: tuple = (),
    hops: int = 1,
):
    """Drive ``task(*args, points, *per_point, owned, box, bounds)`` over the tiles of ``points`` (each
    per-point (N, …) array cut to the tile's candidates like the points) → yields (owned global indices,
    the task's result) per tile. A task answers {"short": width} when its halo is too narrow; it is then
    rerun with a wider one. ``k``: the neighbours a point reads and ``hops`` how many rounds of reads a
    result depends on (they size the first halo)."""
    from tqdm.auto import tqdm

    executor = executor or InProcess()
    bounds = bounding_box(points)
    grid = plan_grid(bounds[0], bounds[1], len(points), tile_points)
    index = TileIndex(points, grid)
    halo = hops * first_halo(index, k)
    tiles = [int(t) for t in index.tiles()]
    log.info("%d points in %d tiles (grid %s), halo %.4g", len(points), len(tiles), grid.dims.tolist(), halo)
    info = {"tiles": len(tiles), "reruns": 0, "halo": halo}
    queue = [(t, halo) for t in tiles][::-1]
    pending = {}
    bar = tqdm(total=len(tiles), unit="tile", disable=not progress, leave=False)
    while queue or pending:
        while queue and len(pending) < 2 * executor.workers:
            tile, width = queue.pop()
            cand, owned, box = index.tile_with_halo(tile, width)
            cut = [np.ascontiguousarray(points[cand], np.float32)] + [np.asarray(a[cand]) for a in per_point]
            pending[executor.submit(task, *args, *cut, owned, box, bounds)] = (tile, width, cand[owned])
        done = executor.next_done(set(pending))
        tile, width, owned_global = pending.pop(done)
        ok, res = executor.outcome(done)
        if not ok:
            raise res
        if "short" in res:
            info["reruns"] += 1
            wider = width + 1.25 * res["short"] + 0.01 * width
            info["halo"] = max(info["halo"], wider)
            queue.append((tile, wider))
            continue
        yield owned_global, res
        bar.update(1)
    bar.close()
    if stats is not None:
        stats.update(info)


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
    about ``tile_points`` points, each a task on ``executor`` (default: this process); equal to the
    untiled run's.

    ``out``: an (N, 3) float32 array (e.g. a memmap) to write into. ``stats`` receives ``tiles``,
    ``reruns`` (tasks rerun with a wider halo) and ``halo`` (the widest halo used), and for CMG-Net
    ``normal_filter``: whether its normal filter runs, decided (with its settings) once on the whole cloud,
    as is whether its sparse inference uses the support plane (``plane_noise_ratio`` when measured).
    An estimator's ``time_budget`` is shared among the tiles by their owned points, as many at a time as the
    executor has workers."""
    params = dict(params or {})
    est = build_estimator(method, params, device)
    if not hasattr(est, "support"):
        raise ConfigError(f"{method}: cannot run in tiles (it reads no bounded neighbourhood)")
    k = est.support()
    noise = est.noise_gauge(points) if hasattr(est, "noise_gauge") else None  # measured once for all gates
    moved = {}
    if hasattr(est, "pre_denoise_settings"):  # CMG-Net's pre-denoising: the whole cloud, in tiles, first
        moved = est.pre_denoise_settings(points, stats, noise)
        params["pre_denoise"] = False
        if moved:
            points = tiled_pre_denoise(points, moved, tile_points, executor, progress)
            noise = est.noise_gauge(points)
    if hasattr(est, "filter_settings"):  # one decision for the whole cloud, not one per tile
        settings = est.filter_settings(points, stats, noise, moved=bool(moved))
        params["normal_filter"] = settings or False
        if stats is not None:
            stats["normal_filter"] = bool(settings)
        if hasattr(est, "plane_on"):  # likewise whether sparse inference uses the support plane
            params["support_plane"] = est.plane_on(points, stats, noise)
    per_point = None
    if params.get("time_budget"):
        executor = executor or InProcess()
        per_point = float(params.pop("time_budget")) * executor.workers / max(len(points), 1)
    out = np.zeros((len(points), 3), np.float32) if out is None else out
    task_args = (method, params, device, k, per_point)
    for owned, res in run_tiles(points, estimate_tile, task_args, k, tile_points, executor, progress, stats):
        out[owned] = res["normals"]
    return out


def tiled_pre_denoise(points: np.ndarray, setting: dict, tile_points: int, executor=None, progress=False):
    """(N, 3) points → (N, 3) float32 points after CMG-Net's pre-denoising pass (``setting``: a
    ``predenoise.decide`` result, sigma fixed), in tiles: PCA normals, then one bilateral pass. Equal to
    ``predenoise.pre_denoise`` on the whole cloud; held in memory (N × 3 float32 each)."""
    from cmgpipe.models.cmgnet.predenoise import bilateral_params

    pca = {"k": int(min(setting["pca_k"], len(points)))}
    normals = tiled_normals(points, "pca", pca, tile_points, executor, progress=progress)
    bilateral = bilateral_params(setting)
    moved, _ = tiled_denoise(points, normals, "bilateral", bilateral, 1.0, tile_points, executor, progress)
    return moved


def denoise_tile(
    method: str, params: dict, unit: float, hops: int, k: int, points, normals, owned, box, bounds
):
    """One tile's denoising task: (points, normals) of the candidates → the owned points' (points,
    normals), or {"short": ...} when the halo is narrower than ``hops`` neighbourhood reaches."""
    short, reach = chain_shortfall(points, owned, box, bounds, k, hops)
    if short > 0:
        return {"short": short, "reach": reach}
    p, n = DENOISERS.build(method, params).denoise(points, normals, unit)
    return {"points": p[owned], "normals": None if n is None else n[owned], "reach": reach}


def tiled_denoise(
    points: np.ndarray,
    normals: Optional[np.ndarray],
    method: str,
    params: Optional[dict],
    unit: float,
    tile_points: int = 1_000_000,
    executor=None,
    progress: bool = False,
    stats: Optional[dict] = None,
):
    """Denoise (N, 3) points (and normals) tile by tile → (points, normals). A denoiser runs
    ``iterations`` passes over ``k`` neighbours (and ``normal_k`` when it re-estimates normals), so the
    halo spans that many neighbourhoods. An adaptive spatial sigma is fixed once for the whole cloud (from
    the fullest tile's first pass), so tiles agree; with the same ``sigma_spatial`` the result equals the
    untiled run's."""
    params = dict(params or {})
    den = DENOISERS.build(method, params)
    reestimate = bool(getattr(den, "reestimate_normals", False))
    k = max(int(getattr(den, "k", 16)), 32 if reestimate else 0)  # bilateral re-estimates over 32
    iterations = int(getattr(den, "iterations", 1))
    hops = iterations * (2 if reestimate else 1) + 1
    if "sigma_spatial" in parameter_names(type(den)) and den.sigma_spatial is None:
        params["sigma_spatial"] = adaptive_sigma(points, int(den.k)) / unit
    out_p = np.empty((len(points), 3), np.float32)
    out_n = None if normals is None else np.empty((len(points), 3), np.float32)
    task = denoise_tile if normals is not None else _denoise_points_task
    extra = () if normals is None else (normals,)
    task_args = (method, params, unit, hops, k)
    tiles = run_tiles(points, task, task_args, k, tile_points, executor, progress, stats, extra, hops)
    for owned, res in tiles:
        out_p[owned] = res["points"]
        if out_n is not None:
            out_n[owned] = res["normals"]
    return out_p, out_n


def _denoise_points_task(method, params, unit, hops, k, points, owned, box, bounds):
    return denoise_tile(method, params, unit, hops, k, points, None, owned, box, bounds)
