"""Choose CMG-Net's sparse-inference setting on large validation clouds (prints a table; ``--json``).

Each validation shape (``heldout.val_specs``) is sampled to each of ``--points`` (comma-separated)
at each ``--noise`` level (by default the smallest clouds the setting applies to, ``min_points``, at
PCPNet's noise levels: interpolating between seeds is hardest on the least dense clouds). The
reference is the network on every point (the weights' default views and patch support) at 4,000
random points. The network runs once on the finest seed lattice and once at those points, keeping
the first view apart, so every rule is scored without running it again: seed stride, the views of the
seeds and of the refined points (the weights' default; with ``--one-view`` also one), and the refinement rule
(``refine_deg``, ``refine_rel``, ``refine_max``). For each, the CND at the same points, the fraction of
points that ran the network (seeds + refined) and the network passes per point (the cost). Rule: the
fewest passes whose CND is within ``--tolerance`` (0.5°, the bound the setting is meant to keep on
1M-point scans) of the reference on every validation cloud. ``--cache DIR`` keeps each cloud's
network normals, so a rerun (another grid, another tolerance) skips the network. ``--update-metadata``
writes the rule into the weights' ``inference.sparse`` (with ``min_points`` = ``--min-points``).

    python benchmarks/select_sparse.py [--points 500000] [--noise 0,0.00125,0.006,0.012] [--cache DIR]
        [--update-metadata]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np
import torch
from heldout import VAL_SEED, val_specs

STRIDES = (32, 64)
REFINE_DEG = (4.0, 6.0, 8.0, 12.0)
REFINE_REL = (0.0, 1.5, 2.0, 3.0)
REFINE_MAX = (0.03, 0.1, 0.2, 0.3, 1.0)


def choose(delta: np.ndarray, cost: np.ndarray, tolerance: float) -> int:
    """Index of the rule with the lowest mean cost (e.g. network passes per point) whose CND is within
    ``tolerance`` degrees of the reference on every cloud ((clouds, rules) arrays); if none is, the
    rule with the smallest worst-case CND increase."""
    ok = (delta <= tolerance).all(axis=0)
    if not ok.any():
        return int(np.argmin(delta.max(axis=0)))
    return int(np.flatnonzero(ok)[np.argmin(cost.mean(axis=0)[ok])])


def chosen_details(result: dict, best: int) -> dict:
    """Per validation cloud: the network fraction, CND change and reference CND of rule ``best``."""
    names = [c["name"] for c in result["clouds"]]
    d, f = np.array(result["delta_cnd"]), np.array(result["network_fraction"])
    cost = np.array(result["network_passes"])
    return {
        "network_fraction": dict(zip(names, f[:, best].tolist())),
        "network_passes": dict(zip(names, cost[:, best].tolist())),
        "delta_cnd_deg": dict(zip(names, d[:, best].tolist())),
        "reference_cnd_deg": {c["name"]: c["reference_cnd_deg"] for c in result["clouds"]},
    }


def cached(path, compute):
    """``compute()`` → ((normals, passes), (normals, passes)) dicts keyed by view count, kept in the
    ``.npz`` at ``path`` (None: not kept)."""
    if path and path.exists():
        z = np.load(path)
        return tuple(
            tuple(
                {int(k.split("_")[-1]): z[k] for k in z.files if k.startswith(f"{w}{part}_")} for part in "np"
            )
            for w in ("dense", "finest")
        )
    out = compute()
    if path:
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {
            f"{w}{part}_{v}": arr
            for w, pair in zip(("dense", "finest"), out)
            for part, d in zip("np", pair)
            for v, arr in d.items()
        }
        np.savez(path, **arrays)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", default="500000", help="cloud sizes, comma-separated")
    ap.add_argument("--noise", default="0,0.00125,0.006,0.012")
    ap.add_argument("--min-points", type=int, default=500_000)
    ap.add_argument(
        "--tolerance", type=float, default=0.5, help="CND increase allowed on any validation cloud (deg)"
    )
    ap.add_argument("--weights", default=None, help="a weights entry (default: the shipped fast)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument(
        "--one-view",
        action="store_true",
        help="also score one view on the seeds and/or the refined points (default: the weights' views)",
    )
    ap.add_argument("--cache", help="a folder keeping each cloud's network normals (reruns skip the network)")
    ap.add_argument("--rows", type=int, default=40, help="table rows (the cheapest rules)")
    ap.add_argument("--update-metadata", action="store_true")
    a = ap.parse_args()

    from cmgpipe.geometry.metrics import rms, unoriented_angles_deg
    from cmgpipe.geometry.points import spatial_order
    from cmgpipe.models.cmgnet.data import load_sources
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator, auto_batch_size
    from cmgpipe.models.cmgnet.inference import disagreement_deg, predict_cloud
    from cmgpipe.models.cmgnet.runtime import tune_allocator
    from cmgpipe.models.cmgnet.sparse import fill_from_seeds, refine_threshold
    from cmgpipe.models.cmgnet.weights import default_refine_deg, default_views, shipped_weights

    tune_allocator()
    weights = a.weights or shipped_weights("fast")
    model, meta = CMGNetEstimator(weights=str(weights), device="cpu").load()
    views, refine_deg = default_views(meta), default_refine_deg(meta)
    kw = dict(views=views, refine_deg=refine_deg, progress=False)
    view_options = sorted({1, views}) if a.one_view else [views]
    bs = auto_batch_size(model.cfg)
    noises = tuple(float(x) for x in a.noise.split(","))
    sizes = [int(x) for x in a.points.split(",")]
    rules = list(itertools.product(STRIDES, view_options, view_options, REFINE_DEG, REFINE_REL, REFINE_MAX))
    result = {"clouds": [], "rules": [list(r) for r in rules], "delta_cnd": [], "network_fraction": []}
    result["network_passes"] = []
    est = CMGNetEstimator(weights=str(weights), device="cpu")

    def network(index, pts, idx):
        """{views: (len, 3) normals} and {views: (len,) passes per point} at ``idx``, from one run."""
        pairs = np.empty((len(idx), 2, 3), np.float32)
        full = predict_cloud(model, pts, idx, bs, index=index, view_pairs=pairs, **kw)
        one = pairs[:, 0] / np.linalg.norm(pairs[:, 0], axis=1, keepdims=True)
        gap = disagreement_deg(torch.from_numpy(pairs[:, 0]), torch.from_numpy(pairs[:, 1])).numpy()
        passes = np.full(len(idx), float(min(views, 2)))
        if views > 2:
            passes += (views - 2) * (gap >= (refine_deg if refine_deg is not None else -1.0))
        return {views: full, 1: one}, {views: passes, 1: np.ones(len(idx))}

    for size in sizes:
        for c in load_sources(val_specs(), size, noises, seed=VAL_SEED):
            name = c.name if len(sizes) == 1 else f"{c.name}/{size // 1000}k"
            index = est.patch_index(c.points)  # the weights' own patch support, widened where it applies
            q = np.sort(np.random.default_rng(3).choice(len(c.points), 4000, replace=False))
            order = spatial_order(c.points)
            finest = order[:: min(STRIDES)]
            (dense, dense_passes), (finest_normals, finest_passes) = cached(
                a.cache and Path(a.cache) / f"{name.replace('/', '_')}.npz",
                lambda: (network(index, c.points, q), network(index, c.points, finest)),
            )  # dense: the reference, and the refined points' normals
            ref = rms(unoriented_angles_deg(dense[views], c.cnd[q]))
            sub = np.sort(
                np.random.default_rng(4).choice(len(c.points), min(len(c.points), 100_000), replace=False)
            )
            deltas, fractions, passes = [], [], []
            for stride, sv, rv in itertools.product(STRIDES, view_options, view_options):
                pick = np.arange(0, len(finest), stride // min(STRIDES))  # order[::stride] within the finest
                o = np.argsort(finest[pick])
                seeds, sn = finest[pick][o], finest_normals[sv][pick][o]
                seed_cost = float(finest_passes[sv][pick].sum()) / len(c.points)
                nq, spread_q = fill_from_seeds(c.points, seeds, sn, q)
                _, spread_sub = fill_from_seeds(c.points, seeds, sn, sub)
                for deg, rel, cap in itertools.product(REFINE_DEG, REFINE_REL, REFINE_MAX):  # ``rules`` order
                    thr = refine_threshold(spread_sub, deg, rel, cap)
                    hard = spread_q >= thr
                    n = np.where(hard[:, None], dense[rv], nq)
                    deltas.append(rms(unoriented_angles_deg(n, c.cnd[q])) - ref)
                    frac = float((spread_sub >= thr).mean())
                    fractions.append(len(seeds) / len(c.points) + frac)
                    # passes per refined point: those of the evaluation points that reach the threshold
                    per_refined = float(dense_passes[rv][hard].mean()) if hard.any() else float(min(rv, 2))
                    passes.append(seed_cost + frac * per_refined)
            result["clouds"].append({"name": name, "reference_cnd_deg": ref})
            result["delta_cnd"].append(deltas)
            result["network_fraction"].append(fractions)
            result["network_passes"].append(passes)
            print(f"{name}: reference CND {ref:.2f}", file=sys.stderr, flush=True)
    d, f = np.array(result["delta_cnd"]), np.array(result["network_fraction"])
    cost = np.array(result["network_passes"])
    best = choose(d, cost, a.tolerance)
    stride, sv, rv, deg, rel, cap = rules[best]
    result["chosen"] = {
        "stride": stride,
        "seed_views": sv,
        "refine_views": rv,
        "refine_deg": deg,
        "refine_rel": rel,
        "refine_max": cap,
        "mean_network_fraction": float(f[:, best].mean()),
        "mean_network_passes": float(cost[:, best].mean()),
        **chosen_details(result, best),
    }
    if a.json:
        print(json.dumps(result))
    else:
        print(
            "| stride | seed views | refined views | refine deg | refine rel | refine max "
            "| mean network fraction | mean passes per point | worst ΔCND (deg) |"
        )
        print("|---|---|---|---|---|---|---|---|---|")
        for i in np.argsort(cost.mean(axis=0))[: a.rows]:
            s_, v1, v2, dg, rl, cp = rules[i]
            mark = " **chosen**" if i == best else ""
            print(
                f"| {s_} | {v1} | {v2} | {dg:g} | {rl:g} | {cp:g} | {f[:, i].mean():.3f} "
                f"| {cost[:, i].mean():.3f} | {d[:, i].max():+.2f}{mark} |"
            )
        print(json.dumps(result["chosen"]))
    if a.update_metadata:
        update_metadata(weights, result, a.min_points, a.tolerance, " ".join(sys.argv[1:]))


def update_metadata(weights, result: dict, min_points: int, tolerance: float, args: str) -> None:
    """Write ``result``'s chosen rule into the weights' ``inference.sparse``."""
    path = Path(weights).with_suffix(".json")
    m = json.loads(path.read_text())
    m.setdefault("inference", {})["sparse"] = {
        "min_points": min_points,
        **{
            k: result["chosen"][k]
            for k in ("stride", "seed_views", "refine_views", "refine_deg", "refine_rel", "refine_max")
        },
        "selected_by": f"python benchmarks/select_sparse.py {args}".strip(),
        "rule": f"fewest network passes per point with CND within {tolerance:g} deg of the network on every "
        "point, on every validation cloud",
        "validation": result["chosen"],
    }
    path.write_text(json.dumps(m, indent=2))


if __name__ == "__main__":
    main()
