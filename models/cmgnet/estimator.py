"""The ``cmgnet`` normal estimator: shipped or user weights, device, precision, test-time views,
density-aware patch support and sparse inference (the network on a lattice of seed points and where
those seeds disagree)."""

from __future__ import annotations

import functools
import logging
import time
from dataclasses import dataclass
from typing import Callable, Optional, Tuple

import numpy as np

from cmgpipe.core.errors import ConfigError, InputError
from cmgpipe.core.progress import interactive
from cmgpipe.core.registry import ESTIMATORS
from cmgpipe.geometry.points import check_points
from cmgpipe.models.cmgnet.predenoise import check_setting, pre_denoise

log = logging.getLogger(__name__)
FILL_MIN_SEEDS = 64  # fewer seeds than this: the network runs on every point
FILTER_NOISE_K = 32  # neighbours of the normal filter's noise gate (the denoise gate's)
FILTER_DEFAULTS = {"k": 16, "angle_deg": 30.0, "iterations": 1}  # normal_filter=True, weights naming none
FILTER_SET = {"k", "angle_deg", "iterations"}  # a normal_filter given as settings (tiles: decided per cloud)
FILTER_MARGIN = 1.5  # a time budget leaves the filter's passes this multiple of their timed cost


def auto_batch_size(cfg, budget_bytes: float = 256e6) -> int:
    """Patches per batch so that stage 1's per-edge tensor (M1 × k × C floats per patch) would stay
    within ``budget_bytes`` even unsliced (training), at most 64: 16 for ``paper``, 64 for ``fast``.
    In eval those tensors are sliced (``layers.EDGE_CHUNK``), so larger batches buy little speed
    (``benchmarks/cmgnet_speed.py`` times batch sizes) and the smaller footprint is kept."""
    per_patch = cfg.point_counts[1] * cfg.hier_k[0] * cfg.phi3[1] * 4
    return int(max(8, min(64, budget_bytes // per_patch)))


@ESTIMATORS.register("cmgnet")
@dataclass(frozen=True)
class CMGNetEstimator:
    """CMG-Net normals.

    Args:
        weights: a weights file (``.pt`` with ``.json`` metadata); None = the shipped ``preset``.
        preset: which shipped weights to use when ``weights`` is None (``fast`` or ``paper``).
        device: auto | cpu | cuda. precision: fp32 | bf16 (autocast).
        seeds: sparse inference (``models/cmgnet/sparse.py``): the network runs on this fraction of
            the points, evenly spread (seeds), every other point takes the mean of its nearest seeds'
            normals, and points whose seeds disagree by ``refine_spread`` degrees or more (or by
            ``refine_rel`` × the cloud's median disagreement, whichever is larger; at most
            ``refine_max`` of the points) get their own network pass; on clouds at least as noisy as
            the weights' ``inference.support_plane`` gate they take instead a seed's normal where its
            plane fits far better, else the PCA plane of their patch support; with ``seed_pick``, those
            whose seed's plane fits cleanly better take its normal first. 1: the network on every
            point. None: the weights' metadata ``inference.sparse`` (chosen on validation shapes) on
            clouds of at least its ``min_points`` points, else 1.
        refine_spread: the disagreement above (degrees); None: the weights' metadata, else 12.
        refine_max: at most this fraction of the points get their own pass (the largest spreads
            first; a bound on the time); None: the weights' metadata, else no bound.
        time_budget: seconds for one ``estimate`` call (tiled runs share it among tiles): sparse inference
            at any cloud size, the refined points largest spread first until the time is spent; the
            rest keep their filled normals, or a seed's where its plane fits far better; the seed
            lattice thinned to what the time affords where timing the first seeds says it would not fit
            in the budget.
        support_scale: the patch's area against the weights' (``models/cmgnet/support.py``): above 1,
            patches from a subsample keeping 1/``support_scale`` of the points; below 1, each patch spans
            ``support_scale`` × the weights' neighbour ranks (at least the dense patch of ``patch_size``
            nearest points); 1: as trained. None: the weights' metadata ``inference.support``, which
            widens patches on clouds whose patches are noisier relative to their size than the
            validation clouds at the training density, and narrows them where its rule has
            ``narrow_target`` (the shipped weights' has none).
        geodesic: patches gathered along the cloud's neighbour graph of this degree instead of in space
            (``models/cmgnet/geodesic.py``: a patch stays on its own sheet where two surfaces pass closer
            than the patch's radius); 0: Euclidean nearest neighbours, as in training. None: the
            weights' metadata ``inference.geodesic`` (chosen on validation shapes), else 0.
        batch_size: patches per forward pass (0: ``auto_batch_size``, which bounds one batch's
            largest edge tensor for any preset).
        views: test-time ensemble size (each point's patch subsampled ``views`` ways from the same
            support, predictions averaged; ``views``× the network time). None: the weights'
            metadata ``inference.views`` (chosen on validation shapes), else 1; with sparse
            inference, its ``seed_views`` and ``refine_views`` where the metadata sets them.
        refine_deg: adaptive views (``views`` > 2): every point gets two views, the others only where
            those two disagree by at least this many degrees. None: the weights' metadata
            ``inference.refine_deg`` (chosen on validation shapes), else every view everywhere;
            0 runs every view on every point.
        normal_filter: the bilateral normal filter after the network (``geometry.normal_filter``, with
            the weights' metadata ``inference.normal_filter``: k, angle, passes, chosen on validation
            shapes) on clouds whose noise ratio (``cloud_noise_ratio``, 32 neighbours) is at least its
            ``skip_below``, and a stronger tier of it (``tiers``) on clouds whose ratio reaches the tier's
            own gate. None: as the metadata says (no filter when it names none); True: on whatever the
            cloud's noise (the metadata's k, angle and passes, else 16, 30° and 1; a tier where the noise
            reaches it); False: off; a dict of ``k``, ``angle_deg``, ``iterations``: those settings on
            every cloud (tiled runs pass the whole cloud's choice this way). None on points the
            pre-denoising pass moved: the filter the metadata's ``inference.pre_denoise.normal_filter``
            names for them, where it names one. With query points, the network also runs on the
            neighbours the filter reads.
        pre_denoise: one PCA-guided bilateral pass over the points before the network
            (``models/cmgnet/predenoise.py``); the normals are estimated at the moved points. None: the
            weights' metadata ``inference.pre_denoise`` on clouds whose noise ratio (``cloud_noise_ratio``,
            32 neighbours) reaches its ``gate``, that get no sparse inference and whose patches are not
            widened (no pass when it names none); True: on whatever the
            cloud's noise (the metadata's settings, else ``predenoise.DEFAULTS``); False: off; a dict of
            ``pca_k``, ``k``, ``angle_deg``, ``fit`` (and ``sigma``, absolute): those settings on every
            cloud (tiled runs denoise the whole cloud in tiles first and pass False).
    """

    weights: Optional[str] = None
    preset: str = "fast"
    device: str = "auto"
    precision: str = "fp32"
    seeds: Optional[float] = None
    refine_spread: Optional[float] = None
    refine_max: Optional[float] = None
    support_scale: Optional[float] = None
    time_budget: Optional[float] = None
    geodesic: Optional[int] = None
    batch_size: int = 0
    views: Optional[int] = None
    refine_deg: Optional[float] = None
    normal_filter: Optional[object] = None  # None, True, False or a dict of settings (FILTER_SET)
    pre_denoise: Optional[object] = None  # None, True, False or a dict of settings (predenoise.KEYS, sigma)
    support_plane: Optional[bool] = None
    seed_pick: Optional[bool] = None
    name = "cmgnet"

    def __post_init__(self):
        if self.precision not in ("fp32", "bf16"):
            raise ConfigError("cmgnet: precision must be fp32 or bf16")
        if self.seeds is not None and not 0 < self.seeds <= 1:
            raise ConfigError("cmgnet: seeds must be a fraction in (0, 1]")
        if self.refine_spread is not None and (
            not isinstance(self.refine_spread, (int, float)) or not self.refine_spread >= 0
        ):
            raise ConfigError(
                f"cmgnet: refine_spread must be an angle >= 0 degrees, got {self.refine_spread!r}"
            )
        if self.refine_max is not None and (
            not isinstance(self.refine_max, (int, float)) or not 0 <= self.refine_max <= 1
        ):
            raise ConfigError(f"cmgnet: refine_max must be a fraction in [0, 1], got {self.refine_max!r}")
        if self.support_scale is not None and (
            not isinstance(self.support_scale, (int, float)) or not 0 < self.support_scale < float("inf")
        ):
            raise ConfigError(f"cmgnet: support_scale must be a number > 0, got {self.support_scale!r}")
        if self.time_budget is not None and (
            not isinstance(self.time_budget, (int, float)) or not 0 < self.time_budget < float("inf")
        ):
            raise ConfigError(
                f"cmgnet: time_budget must be a number of seconds > 0, got {self.time_budget!r}"
            )
        if self.geodesic is not None and (
            isinstance(self.geodesic, bool) or not isinstance(self.geodesic, int) or self.geodesic < 0
        ):
            raise ConfigError(f"cmgnet: geodesic must be a graph degree >= 0 (0: off), got {self.geodesic!r}")
        if self.views is not None and (not isinstance(self.views, int) or self.views < 1):
            raise ConfigError(f"cmgnet: views must be a whole number >= 1, got {self.views!r}")
        if self.refine_deg is not None and (
            not isinstance(self.refine_deg, (int, float)) or not self.refine_deg >= 0
        ):
            raise ConfigError(f"cmgnet: refine_deg must be an angle >= 0 degrees, got {self.refine_deg!r}")
        if self.support_plane is not None and not isinstance(self.support_plane, bool):
            raise ConfigError(f"cmgnet: support_plane must be true or false, got {self.support_plane!r}")
        if self.seed_pick is not None and not isinstance(self.seed_pick, bool):
            raise ConfigError(f"cmgnet: seed_pick must be true or false, got {self.seed_pick!r}")
        nf = self.normal_filter
        if (
            nf is not None
            and not isinstance(nf, bool)
            and not (isinstance(nf, dict) and set(nf) <= FILTER_SET)
        ):
            raise ConfigError(
                f"cmgnet: normal_filter must be true, false or settings of {sorted(FILTER_SET)}, got {nf!r}"
            )
        pd = self.pre_denoise
        if isinstance(pd, dict):
            check_setting(pd)
        elif pd is not None and not isinstance(pd, bool):
            raise ConfigError(f"cmgnet: pre_denoise must be true, false or settings, got {pd!r}")

    def load(self):
        """(model, metadata) of the weights, from the process's model cache (``weights.MODELS``)."""
        from cmgpipe.models.cmgnet.inference import resolve_device  # torch: imported when first used
        from cmgpipe.models.cmgnet.weights import MODELS, shipped_weights

        path = self.weights or shipped_weights(self.preset)
        if path is None:
            raise InputError(
                f"cmgnet: no trained weights are shipped for preset {self.preset!r}; "
                f"train with `cmgpipe train` and pass --weights PATH"
            )
        return MODELS.load(path, str(resolve_device(self.device)))

    def support(self) -> int:
        """Neighbours a patch spans (tiled runs size their halo by it)."""
        return int(self.load()[0].cfg.neighbours_needed)

    def patch_index(self, points: np.ndarray, stats: Optional[dict] = None):
        """``_support_index`` with the geodesic degree (given, or the weights') set on it."""
        from cmgpipe.models.cmgnet.weights import default_geodesic

        index = self._support_index(points, stats)
        index.geodesic = self.geodesic if self.geodesic is not None else default_geodesic(self.load()[1])
        if stats is not None:
            stats["geodesic"] = index.geodesic
        return index

    def _widens(self, points: np.ndarray) -> bool:
        """Whether patches of (N, 3) ``points`` are drawn from a subsample (support scale above 1)."""
        from cmgpipe.models.cmgnet.patches import PatchIndex
        from cmgpipe.models.cmgnet.support import rule_scale
        from cmgpipe.models.cmgnet.weights import default_support

        if self.support_scale is not None:
            return float(self.support_scale) > 1
        model, meta = self.load()
        cfg, rule = model.cfg, default_support(meta)
        k = cfg.neighbours_needed
        if not rule or len(points) <= k:
            return False
        return rule_scale(PatchIndex(points), rule, k, cfg.patch_size / k) > 1

    def _support_index(self, points: np.ndarray, stats: Optional[dict] = None):
        """The ``PatchIndex`` patches of (N, 3) ``points`` are drawn from: over every point, or over the
        kept subsample when the support scale (given, or measured against the weights'
        ``inference.support``) exceeds 1; below 1 its ``support`` names the fewer neighbour ranks a patch
        spans. ``stats`` receives ``support_scale`` (and ``noise_ratio``, ``fine_noise_ratio``)."""
        from cmgpipe.models.cmgnet.patches import PatchIndex
        from cmgpipe.models.cmgnet.support import keep_mask, narrowed_support, rule_scale
        from cmgpipe.models.cmgnet.weights import default_support

        model, meta = self.load()
        cfg, rule = model.cfg, default_support(meta)
        k, dense = cfg.neighbours_needed, cfg.patch_size / cfg.neighbours_needed
        full, scale = None, self.support_scale
        if scale is None and rule and len(points) > k:
            full = PatchIndex(points)
            scale = rule_scale(full, rule, k, dense, stats)
        scale = max(1.0 if scale is None else float(scale), dense)
        if stats is not None:
            stats["support_scale"] = scale
        if scale < 1:
            support = narrowed_support(scale, k, cfg.patch_size)
            log.info("cmgnet: patches span the %d nearest points (support scale %.3g)", support, scale)
            index = full or PatchIndex(points)
            index.support = support
            return index
        if scale == 1:
            return full or PatchIndex(points)
        log.info("cmgnet: patches from 1/%.3g of the points (support scale)", scale)
        return PatchIndex(points, keep=keep_mask(points, scale))

    def sparse_settings(self, meta: dict, n_points: int = 0) -> Tuple[int, float, float, float]:
        """(stride, refine_deg, refine_rel, refine_max) of sparse inference on a cloud of ``n_points``;
        stride 1: the network on every point. Without ``seeds``, the weights' ``inference.sparse``
        applies to clouds of at least its ``min_points`` (to any cloud with a ``time_budget``)."""
        from cmgpipe.models.cmgnet.weights import default_sparse

        d = default_sparse(meta)
        if self.seeds is not None:
            stride = round(1.0 / self.seeds)
        elif d and (n_points >= int(d.get("min_points", 0)) or self.time_budget is not None):
            stride = int(d.get("stride", 1))
        else:
            stride = 1
        refine = self.refine_spread if self.refine_spread is not None else float(d.get("refine_deg", 12.0))
        cap = self.refine_max if self.refine_max is not None else float(d.get("refine_max", 1.0))
        return max(1, stride), float(refine), float(d.get("refine_rel", 0.0)), float(cap)

    def sparse_views(self, meta: dict, views: int) -> Tuple[int, int]:
        """(seed views, refined points' views) of sparse inference: ``views`` when set, else the
        weights' ``inference.sparse`` ``seed_views`` / ``refine_views``, else ``views``."""
        from cmgpipe.models.cmgnet.weights import default_sparse

        if self.views is not None:
            return views, views
        d = default_sparse(meta)
        return int(d.get("seed_views") or views), int(d.get("refine_views") or views)

    @staticmethod
    def noise_gauge(points: np.ndarray) -> Callable[[], float]:
        """() → the (N, 3) cloud's noise ratio (``cloud_noise_ratio``, 32 neighbours), measured on the
        first call only: the normal filter's and the support plane's gates read the same figure."""
        from cmgpipe.geometry.neighbours import cloud_noise_ratio

        return functools.cache(lambda: cloud_noise_ratio(points, FILTER_NOISE_K))

    def filter_settings(
        self,
        points: np.ndarray,
        stats: Optional[dict] = None,
        noise: Optional[Callable[[], float]] = None,
        moved: bool = False,
    ) -> dict:
        """The normal filter's parameters for (N, 3) ``points`` ({} when it does not run): the weights'
        ``inference.normal_filter`` unless ``normal_filter`` is False, and (``normal_filter`` None) only
        where the cloud's noise ratio (``noise()``, else ``noise_gauge``'s) reaches its ``skip_below``;
        ``moved`` (the points were pre-denoised) with ``normal_filter`` None: the pass's own filter where the
        weights name one (``predenoise.entry_filter``). ``stats`` receives ``normal_filter`` and, when
        measured, ``filter_noise_ratio``."""
        from cmgpipe.models.cmgnet.predenoise import entry_filter
        from cmgpipe.models.cmgnet.weights import default_normal_filter, reached_normal_filter

        after_pass = entry_filter(self.load()[1]) if moved and self.normal_filter is None else {}
        if after_pass:
            d = after_pass
        elif isinstance(self.normal_filter, dict):
            d = {**FILTER_DEFAULTS, **self.normal_filter}
        else:
            d = {} if self.normal_filter is False else default_normal_filter(self.load()[1])
        if self.normal_filter is True:
            d = {**FILTER_DEFAULTS, **d, "skip_below": 0.0}
        if d and (d.get("skip_below", 0.0) > 0 or d.get("tiers")) and len(points) > 2:
            ratio = (noise or self.noise_gauge(points))()
            if stats is not None:
                stats["filter_noise_ratio"] = ratio
            d = reached_normal_filter(d, ratio)
        d = {key: v for key, v in d.items() if key in FILTER_SET}
        if stats is not None:
            stats["normal_filter"] = bool(d)
            if d:
                stats["normal_filter_k"], stats["normal_filter_passes"] = int(d["k"]), int(d["iterations"])
        return d

    def pre_denoise_settings(self, points: np.ndarray, stats: Optional[dict] = None, noise=None) -> dict:
        """The pre-denoising pass (``models/cmgnet/predenoise.py``) the (N, 3) cloud gets: {} (none) or its
        settings with the cloud's ``sigma`` fixed. ``noise``: the cloud's ``noise_gauge``. ``stats``
        receives ``pre_denoise`` and, when measured, ``pre_denoise_noise_ratio``."""
        from cmgpipe.models.cmgnet.predenoise import decide, entry_setting

        if self.pre_denoise is False:
            out = {}
        elif isinstance(self.pre_denoise, dict):
            out = decide(points, self.pre_denoise)
        else:
            meta = self.load()[1]
            entry = entry_setting(meta)
            on = self.pre_denoise is True
            # by default only where the network runs on every point (the pass costs more than sparse
            # seeds) and on patches as trained (widened ones answer the same noise, and did better)
            if not on and entry and self.sparse_settings(meta, len(points))[0] == 1:
                ratio = (noise or self.noise_gauge(points))()
                on = ratio >= float(entry.get("gate", 0.0)) and not self._widens(points)
                if stats is not None:
                    stats["pre_denoise_noise_ratio"] = ratio
            out = decide(points, entry) if on else {}
        if stats is not None:
            stats["pre_denoise"] = bool(out)
        return out

    def estimate(
        self,
        points: np.ndarray,
        query: Optional[np.ndarray] = None,
        stats: Optional[dict] = None,
        index=None,
    ):
        """(N, 3) points → (Q, 3) float32 unit normals (unoriented). ``stats`` receives
        ``network_fraction`` (network runs per queried point), ``support_scale``, ``normal_filter``, and
        with sparse inference ``seeds``, ``refined`` and ``threshold_deg``. ``index``:
        ``self.patch_index(points)`` when the caller already built it."""
        from cmgpipe.geometry.neighbours import knn
        from cmgpipe.geometry.normal_filter import (
            bilateral_normal_filter,
            filtered_at,
            pass_seconds_per_row,
            query_rings,
        )

        start = time.perf_counter()  # a time budget counts from here, torch's first import included
        pts = check_points(points, 3)
        noise = self.noise_gauge(pts)
        moved = self.pre_denoise_settings(pts, stats, noise)
        if moved:  # the network, its filter and their gates see the moved points; point i keeps normal i
            pts, index = pre_denoise(pts, **moved), None
            noise = self.noise_gauge(pts)
        smooth = self.filter_settings(pts, stats, noise, moved=bool(moved))
        k, passes = int(min(smooth.get("k", 0), len(pts))), int(smooth.get("iterations", 0))
        if k < 2 or passes < 1:
            return self._network_normals(pts, query, stats, index, start, noise)
        # The filter's neighbours come first, inside a time budget; its passes are timed and left their time.
        if query is None:
            nb = knn(pts, pts, k).astype(np.int32)  # held through the network: half the bytes
            table, pass_rows = nb, passes * len(pts)
        else:
            q = np.asarray(query, np.int64)
            rings = query_rings(pts, q, k, passes)
            table, pass_rows = rings[1][0], sum(len(r) for r in rings[0][:-1])
        if self.time_budget is not None:
            start -= FILTER_MARGIN * pass_rows * pass_seconds_per_row(pts, table, smooth["angle_deg"])

        def network(rows):
            return self._network_normals(pts, rows, stats, index, start, noise)

        if query is None:
            return bilateral_normal_filter(pts, network(None), **smooth, neighbours=nb)
        return filtered_at(pts, q, network, **smooth, rings=rings)

    def _network_normals(self, points, query, stats, index, start, noise=None):
        """``estimate`` without the normal filter: the network (sparse where it applies) at ``query``;
        a time budget counts from ``start``; ``noise``: the cloud's ``noise_gauge``."""
        from cmgpipe.models.cmgnet.inference import predict_cloud  # torch: imported when first used
        from cmgpipe.models.cmgnet.network import with_patch_support
        from cmgpipe.models.cmgnet.sparse import predict_sparse
        from cmgpipe.models.cmgnet.weights import default_refine_deg, default_views

        model, meta = self.load()
        cfg = model.cfg
        views = self.views or default_views(meta)
        refine = self.refine_deg if self.refine_deg is not None else default_refine_deg(meta)
        batch = self.batch_size or auto_batch_size(cfg)
        pts = check_points(points, 3)
        q = np.arange(len(pts)) if query is None else np.asarray(query, np.int64)
        if len(pts) < cfg.neighbours_needed:
            log.warning(
                "cmgnet: the cloud has %d points, fewer than the %d neighbours a patch spans; patches "
                "repeat points and the normals are unreliable (pca suits clouds this small)",
                len(pts),
                cfg.neighbours_needed,
            )
        progress = interactive() and log.getEffectiveLevel() <= logging.WARNING  # else INFO lines
        index = index or self.patch_index(pts, stats)
        one_view = False
        if getattr(index, "support", None):  # a narrowed patch: the same weights, fewer neighbour ranks
            model = with_patch_support(model, index.support)
            one_view = index.support <= cfg.patch_size  # the dense patch: one subsample, so one view
            views = 1 if one_view else views
        kw = dict(precision=self.precision, progress=progress, views=views, refine_deg=refine, index=index)
        stride, *refine_rule = self.sparse_settings(meta, len(pts))
        if stride <= 1 or len(pts) < stride * FILL_MIN_SEEDS:
            if self.time_budget is not None:
                log.warning(
                    "cmgnet: the time budget applies to sparse inference, which this cloud does not get "
                    "(%d points, seed stride %d); the network runs on every point",
                    len(pts),
                    stride,
                )
            if stats is not None:
                stats["network_fraction"] = 1.0
            return predict_cloud(model, pts, q, batch, **kw)
        seed_views, refine_views = (1, 1) if one_view else self.sparse_views(meta, views)

        def network(n_views):
            return lambda idx: predict_cloud(model, pts, idx, batch, **dict(kw, views=n_views))

        return predict_sparse(
            network(seed_views),
            pts,
            q,
            stride,
            *refine_rule,
            stats=stats,
            predict_refined=network(refine_views),
            deadline=None if self.time_budget is None else start + self.time_budget,
            plane=self._support_plane(pts, index, stats, noise),
            pick=self.pick_rule(),
        )

    def pick_rule(self) -> Optional[Tuple[int, float]]:
        """(k, gain) of ``pick_seed_normals`` by which sparse inference's points to refine take a seed's
        normal and skip the network: the weights' ``inference.seed_pick`` unless ``seed_pick`` is False
        (``seed_pick`` True where the weights name none: ``sparse.PICK_K``, ``PICK_GAIN``); None: off."""
        from cmgpipe.models.cmgnet.sparse import PICK_GAIN, PICK_K
        from cmgpipe.models.cmgnet.weights import default_seed_pick

        if self.seed_pick is False:
            return None
        rule = default_seed_pick(self.load()[1])
        return rule or ((PICK_K, PICK_GAIN) if self.seed_pick else None)

    def plane_on(
        self, points: np.ndarray, stats: Optional[dict] = None, noise: Optional[Callable[[], float]] = None
    ) -> bool:
        """Whether sparse inference on (N, 3) ``points`` gives its points to refine that took no seed's
        normal their patch support's plane (``patches.support_pca_normals``) instead of the network's pass:
        ``support_plane`` when set, else where the cloud's noise ratio (``noise()``, else
        ``noise_gauge``'s) reaches the weights' ``inference.support_plane`` gate. ``stats`` receives
        ``plane_noise_ratio`` when measured."""
        from cmgpipe.models.cmgnet.weights import default_support_plane

        if self.support_plane is not None:
            return self.support_plane
        gate = default_support_plane(self.load()[1])
        if gate is None or len(points) < 3:
            return False
        ratio = (noise or self.noise_gauge(points))()
        if stats is not None:
            stats["plane_noise_ratio"] = ratio
        return ratio >= gate

    def _support_plane(self, points, index, stats, noise=None):
        """``plane_on``'s plane for ``predict_sparse``: (R,) rows → (R, 3) normals, or None."""
        from cmgpipe.models.cmgnet.patches import support_pca_normals

        if not self.plane_on(points, stats, noise):
            return None
        k = index.support or self.load()[0].cfg.neighbours_needed
        return lambda rows: support_pca_normals(index, rows, k)
