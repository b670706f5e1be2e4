"""CMG-Net inference speed and arithmetic efficiency (prints figures; ``--json`` one object).

For the presets (``official`` is ``paper`` as the authors coded it), fp32 and bf16, batch sizes
1/64/256 and the one ``--normals cmgnet`` uses (16 for
``paper``): patches per second (after two warm-up batches, timed for at least a second), nominal
GFLOP per patch (FlopCounterMode on the literal concatenate-then-GEMM form, i.e. the spec's count),
achieved GFLOPS (nominal GFLOP × patches/s), and efficiency = achieved ÷ fp32 GFLOPS of a 4096×4096
matmul measured in the same run (the faster of one measurement before and one after the table). The
network runs its factorised form, which computes the same function with fewer operations, so
efficiency > 1 is possible. Also: seconds for a 100k-point cloud with ``fast`` (all points, one view),
sparse inference on it (seed fractions 1/32 and 1/16 with the weights' refinement rule: seconds,
CND, the fraction of points that ran the network), bf16's mean angle change, the time and CND of 1,
2 and 4 test-time views on 10k of the cloud's points and of the weights' default views, and the
default (``--normals cmgnet`` as shipped) on a 1M-point cloud: seconds, network fraction, and its
CND minus that of the network on every point (default views) at 4,000 random points
(``default_1m_*``, with the support scale, the sparse views, the noise ratio and the normal filter's k it
chose, and the points to refine that took the support plane, kept a seed's normal or were refined;
``--no-million`` skips it,
``--million-only`` runs only it). ``--time-budget S`` adds the same cloud under
``CMGNetEstimator(time_budget=S)`` (``budget_1m_*``, with the points to refine the time skipped and
how many of those took a seed's normal; ``--no-default`` leaves out the default run). The 1M-point
cloud is fandisk at noise 0.006 (``--million-noise`` another level, e.g. 0 for a clean scan). The
network on every point at the 4,000 points (about 800 s here) is kept under ``--reference-cache DIR``
when given, keyed by a digest of the cloud's points and of the weights file (``all_points_1m_cached``).

    python benchmarks/cmgnet_speed.py [--json] [--quick] [--no-million | --million-only]
        [--time-budget S] [--million-noise 0.006] [--weights-fast PATH] [--reference-cache DIR]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def matmul_gflops(n=4096, reps=3) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t) / 1e9


def nominal_gflop(model) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    model.set_factorized(False)
    with torch.inference_mode(), FlopCounterMode(display=False) as fc:
        model(torch.randn(1, model.cfg.patch_size, 3))
    model.set_factorized(True)
    return fc.get_total_flops() / 1e9


def patches_per_s(model, batch, precision, min_patches) -> float:
    from cmgpipe.models.cmgnet.inference import _autocast

    x = torch.randn(batch, model.cfg.patch_size, 3)
    x = x / x.norm(dim=-1).amax(1)[:, None, None]
    with torch.inference_mode(), _autocast(torch.device("cpu"), precision):
        for _ in range(2):  # steady state from the third call on (allocator, oneDNN primitives)
            model(x)
        n, t = 0, time.perf_counter()
        while n < min_patches or time.perf_counter() - t < 1.0:  # one call alone can catch a stall
            model(x)
            n += batch
    return n / (time.perf_counter() - t)


def noisy_fandisk(n_points: int, noise: float = 0.006):
    """((N, 3) points, (N, 3) reference normals) of the benchmark cloud: fandisk at ``noise``."""
    from cmgpipe.core.data import State
    from cmgpipe.geometry.closest import reference_normals
    from cmgpipe.stages.corrupt import Corrupt
    from cmgpipe.stages.load import LoadShape

    s = Corrupt(noise=noise).apply(LoadShape("fandisk", n_points).apply(State(seed=0)))
    return s.cloud.points, reference_normals(s)


def network_rows(est, pts, q) -> int:
    """Rows the network ran on for ``est.estimate(pts, q)``: ``q``, or with the normal filter their
    neighbour rings (``normal_filter.filtered_at``), which a whole-cloud run does not pay per point."""
    from cmgpipe.geometry.normal_filter import query_rings

    smooth = est.filter_settings(pts)
    if not smooth:
        return len(np.unique(q))
    return len(query_rings(pts, q, int(smooth["k"]), int(smooth["iterations"]))[0][-1])


def all_points_reference(wpath, pts, q, cache=None):
    """((Q, 3) normals, seconds, cached) of the network on every point (default views) at ``q`` of (N, 3)
    ``pts``; kept under ``cache`` (a folder) by digests of the points and the weights file, the seconds
    those of the run that computed them."""
    import hashlib
    from pathlib import Path

    from cmgpipe.core.io import atomic_path
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.models.cmgnet.weights import sha256

    points_digest = hashlib.sha256(np.ascontiguousarray(pts).tobytes()).hexdigest()[:12]
    f = Path(cache) / f"all_points_{points_digest}_{sha256(wpath)[:12]}.npz" if cache else None
    if f and f.exists():
        z = np.load(f)
        return z["normals"], float(z["seconds"]), True
    t = time.perf_counter()
    dense = CMGNetEstimator(weights=str(wpath), device="cpu", seeds=1.0).estimate(pts, q)
    seconds = time.perf_counter() - t
    if f:
        with atomic_path(f) as tmp:  # an interrupted run leaves no partial cache file
            np.savez(tmp, normals=dense, seconds=seconds)
    return dense, seconds, False


def million(wpath, time_budget=None, default=True, noise=0.006, cache=None) -> dict:
    """The shipped default on 1M points of fandisk (at ``noise``): seconds, network fraction, and CND
    against the network on every point with the default views, both at 4,000 random points; with
    ``time_budget`` the same under that budget (``budget_1m_*``; ``default=False``: only that).
    ``cache``: a folder for the every-point reference (``all_points_reference``)."""
    from cmgpipe.geometry.metrics import rms, unoriented_angles_deg
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.models.cmgnet.weights import default_views

    pts, ref = noisy_fandisk(1_000_000, noise)
    q = np.sort(np.random.default_rng(3).choice(len(pts), 4000, replace=False))
    dense, dense_seconds, cached = all_points_reference(wpath, pts, q, cache)
    every = CMGNetEstimator(weights=str(wpath), device="cpu", seeds=1.0)
    cnd_dense = rms(unoriented_angles_deg(dense, ref[q]))
    res = {
        "million_noise": noise,
        "all_points_1m_cnd_deg": cnd_dense,
        "all_points_1m_seconds_estimate": dense_seconds * len(pts) / network_rows(every, pts, q),
        "all_points_1m_cached": cached,
    }
    runs = (["default"] if default else []) + (["budget"] if time_budget else [])
    for run in runs:
        est = CMGNetEstimator(
            weights=str(wpath), device="cpu", time_budget=time_budget if run == "budget" else None
        )
        st = {}
        t = time.perf_counter()
        n = est.estimate(pts, stats=st)
        seconds = time.perf_counter() - t
        cnd = rms(unoriented_angles_deg(n[q], ref[q]))
        meta = est.load()[1]
        seed_views, refine_views = est.sparse_views(meta, default_views(meta))
        res.update(
            {
                f"{run}_1m_seconds": seconds,
                f"{run}_1m_network_fraction": st["network_fraction"],
                f"{run}_1m_cnd_deg": cnd,
                f"{run}_1m_cnd_delta_deg": cnd - cnd_dense,
                f"{run}_1m_support_scale": st["support_scale"],
                f"{run}_1m_seed_views": seed_views,
                f"{run}_1m_refine_views": refine_views,
                f"{run}_1m_filter_noise_ratio": st.get("filter_noise_ratio"),
                f"{run}_1m_normal_filter_k": st.get("normal_filter_k"),
                f"{run}_1m_support_plane": st.get("support_plane", 0),
                f"{run}_1m_seed_kept": st.get("seed_kept", 0),
                f"{run}_1m_refined": st.get("refined", 0),
                f"{run}_1m_plane_noise_ratio": st.get("plane_noise_ratio"),
            }
        )
        if run == "budget":
            res.update(
                budget_1m_time_budget=time_budget,
                budget_1m_refine_skipped=st["refine_skipped"],
                budget_1m_seed_picked=st["seed_picked"],
            )
    return res


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--quick", action="store_true", help="fewer patches per timing, 20k-point cloud")
    ap.add_argument("--weights-fast", default=None)
    ap.add_argument("--no-million", action="store_true", help="skip the 1M-point default run")
    ap.add_argument("--million-only", action="store_true", help="only the 1M-point default run")
    ap.add_argument("--time-budget", type=float, help="also the 1M-point cloud under this time budget (s)")
    ap.add_argument("--no-default", action="store_true", help="with --time-budget: skip the 1M default run")
    ap.add_argument("--million-noise", type=float, default=0.006, help="the 1M-point cloud's noise level")
    ap.add_argument("--reference-cache", help="a folder keeping the 1M-point every-point reference")
    a = ap.parse_args()
    if a.million_only:
        from cmgpipe.models.cmgnet.runtime import tune_allocator
        from cmgpipe.models.cmgnet.weights import shipped_weights

        tune_allocator()
        res = {
            "matmul_gflops": matmul_gflops(),
            **million(
                a.weights_fast or shipped_weights("fast"),
                a.time_budget,
                not a.no_default,
                a.million_noise,
                a.reference_cache,
            ),
        }
        print(json.dumps(res) if a.json else "\n".join(f"{k}: {v:.4g}" for k, v in res.items()))
        return

    from cmgpipe.geometry.metrics import rms, unoriented_angles_deg
    from cmgpipe.models.cmgnet.config import get_preset
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator, auto_batch_size
    from cmgpipe.models.cmgnet.inference import predict_cloud
    from cmgpipe.models.cmgnet.network import CMGNet
    from cmgpipe.models.cmgnet.runtime import tune_allocator
    from cmgpipe.models.cmgnet.weights import default_refine_deg, default_views, load_weights, shipped_weights

    torch.manual_seed(0)
    tune_allocator()  # what the product's inference does (models/cmgnet/runtime.py)
    mm_start = matmul_gflops()
    from cmgpipe.models.cmgnet.native import native_library

    res = {
        "matmul_gflops": mm_start,
        "torch_threads": torch.get_num_threads(),
        "native_kernels": native_library() is not None,
        "table": [],
    }
    for preset in (
        "paper",
        "official",
        "fast",
    ):  # official: the authors' network, as convert-weights loads it
        model = CMGNet(get_preset(preset)).eval()
        g = nominal_gflop(model)
        for precision in ("fp32", "bf16"):
            for batch in sorted({1, 64, 256, auto_batch_size(model.cfg)}):  # + the batch the product uses
                if a.quick and batch == 256 and preset != "fast":
                    continue
                need = batch if preset != "fast" else 2 * batch
                pps = patches_per_s(model, batch, precision, need)
                res["table"].append(
                    {
                        "preset": preset,
                        "precision": precision,
                        "batch": batch,
                        "patches_per_s": pps,
                        "gflop_per_patch": g,
                        "achieved_gflops": g * pps,
                        "efficiency": g * pps / res["matmul_gflops"],
                    }
                )
    # the machine's matmul speed drifts: use the faster of two measurements (the stricter efficiency)
    res["matmul_gflops"] = max(mm_start, matmul_gflops())
    for r in res["table"]:
        r["efficiency"] = r["achieved_gflops"] / res["matmul_gflops"]
    best = lambda p, prec: max(
        (r for r in res["table"] if r["preset"] == p and r["precision"] == prec),  # noqa
        key=lambda r: r["patches_per_s"],
    )
    res.update(
        {
            "paper_fp32_patches_per_s": best("paper", "fp32")["patches_per_s"],
            "paper_fp32_efficiency": best("paper", "fp32")["efficiency"],
            "paper_bf16_patches_per_s": best("paper", "bf16")["patches_per_s"],
            "fast_fp32_patches_per_s": best("fast", "fp32")["patches_per_s"],
        }
    )

    wpath = a.weights_fast or shipped_weights("fast")
    model, meta = load_weights(wpath) if wpath else (CMGNet(get_preset("fast")).eval(), {})
    res["fast_weights"] = str(wpath) if wpath else "random init (no shipped weights)"
    n_pts = 20_000 if a.quick else 100_000
    pts, ref = noisy_fandisk(n_pts)
    bs = res["fast_cloud_batch_size"] = auto_batch_size(model.cfg)  # what `--normals cmgnet` uses
    t = time.perf_counter()
    full = predict_cloud(model, pts, batch_size=bs, progress=False)
    res["fast_100k_seconds" if n_pts == 100_000 else "fast_20k_seconds"] = time.perf_counter() - t
    res["fast_all_points_cnd_deg"] = rms(unoriented_angles_deg(full, ref))
    res["sparse"] = {}
    for label, seeds in (("seeds 1/32", 1 / 32), ("seeds 1/16", 1 / 16)) if wpath else ():
        est, st = CMGNetEstimator(weights=str(wpath), device="cpu", seeds=seeds), {}
        t = time.perf_counter()
        n = est.estimate(pts, stats=st)
        cnd = rms(unoriented_angles_deg(n, ref))
        res["sparse"][label] = {
            "setting": est.sparse_settings(meta, len(pts)),
            "seconds": time.perf_counter() - t,
            "network_fraction": st["network_fraction"],
            "cnd_deg": cnd,
        }
    q = np.random.default_rng(1).choice(len(pts), 2000, replace=False)
    n32 = predict_cloud(model, pts, q, bs, progress=False)
    n16 = predict_cloud(model, pts, q, bs, precision="bf16", progress=False)
    res["bf16_mean_angle_delta_deg"] = float(unoriented_angles_deg(n16, n32).mean())
    # test-time views (the weights' default is in their metadata): time and CND on 10k query points
    res["fast_default_views"] = default_views(meta)
    res["fast_default_refine_deg"] = refine = default_refine_deg(meta)
    res["views"] = {}
    qv = np.sort(np.random.default_rng(2).choice(len(pts), min(10_000, len(pts)), replace=False))
    settings = [(v, None) for v in ((1, 2, 4) if model.cfg.has_views else (1,))]
    if model.cfg.has_views and refine is not None and res["fast_default_views"] > 2:
        settings.append((res["fast_default_views"], refine))  # the product's default: adaptive views
    for v, r in settings:
        t, st = time.perf_counter(), {}
        n = predict_cloud(model, pts, qv, bs, progress=False, views=v, refine_deg=r, stats=st)
        res["views"][str(v) if r is None else f"{v}, refine {r:g}"] = {
            "seconds": time.perf_counter() - t,
            "queries": len(qv),
            "passes_per_point": st["passes"],
            "cnd_deg": rms(unoriented_angles_deg(n, ref[qv])),
        }
    if wpath and not a.no_million:
        res.update(million(wpath, a.time_budget, not a.no_default, a.million_noise, a.reference_cache))
    if a.json:
        print(json.dumps(res))
        return
    print(
        f"matmul 4096² fp32: {res['matmul_gflops']:.1f} GFLOPS on {res['torch_threads']} threads; "
        f"native CPU kernels {'on' if res['native_kernels'] else 'off (no C compiler: PyTorch paths)'}"
    )
    print(f"{'preset':<7}{'prec':<6}{'batch':>6}{'patch/s':>10}{'GFLOP/p':>9}{'GFLOPS':>9}{'effic.':>8}")
    for r in res["table"]:
        print(
            f"{r['preset']:<7}{r['precision']:<6}{r['batch']:>6}{r['patches_per_s']:>10.2f}"
            f"{r['gflop_per_patch']:>9.3f}{r['achieved_gflops']:>9.1f}{r['efficiency']:>8.3f}"
        )
    for k, v in res.items():
        if k not in ("table", "sparse", "views") and not isinstance(v, (dict, list)):
            print(f"{k}: {v if isinstance(v, str) else round(v, 4)}")
    for f, v in res["sparse"].items():
        print(
            f"sparse {f} (stride, refine deg, rel, max: {v['setting']}) on {n_pts} points: "
            f"{v['seconds']:.1f} s, "
            f"network on {100 * v['network_fraction']:.1f}% of the points, CND {v['cnd_deg']:.2f} deg "
            f"({v['cnd_deg'] - res['fast_all_points_cnd_deg']:+.2f} vs one view on every point)"
        )
    for v, r in res["views"].items():
        print(
            f"views {v}: {r['seconds']:.1f} s for {r['queries']} query points "
            f"({r['passes_per_point']:.2f} passes per point), CND {r['cnd_deg']:.2f} deg"
        )


if __name__ == "__main__":
    main()
