"""Choose CMG-Net's sparse-inference setting on large validation clouds (prints a table; ``--json``).

Each validation shape (``heldout.val_specs``) is sampled to ``--points`` points at each ``--noise``
level (by default the smallest clouds the setting applies to, ``min_points``, at PCPNet's noise
levels: interpolating between seeds is hardest on the least dense clouds). The reference is the
network on every point (the weights' default views and patch support) at 4,000 random points. For
each seed stride the network runs once on the lattice seeds; then, for every refinement rule (``refine_deg``,
``refine_rel``, ``refine_max``), the CND at the same points and the fraction of points that ran the
network (seeds + refined). Rule: the fewest network runs whose CND is within ``--tolerance``
(0.5°, the bound the setting is meant to keep on 1M-point scans) of the reference on every
validation cloud. ``--update-metadata`` writes it into the weights' ``inference.sparse`` (with
``min_points`` = ``--min-points``).

    python benchmarks/select_sparse.py [--points 500000] [--noise 0,0.00125,0.006,0.012] [--update-metadata]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np
from heldout import VAL_SEED, val_specs

STRIDES = (32, 64)
REFINE_DEG = (4.0, 6.0, 8.0, 12.0)
REFINE_REL = (0.0, 1.5, 2.0, 3.0)
REFINE_MAX = (0.03, 0.1, 0.2, 0.3, 1.0)


def choose(delta: np.ndarray, fraction: np.ndarray, tolerance: float) -> int:
    """Index of the rule with the fewest network runs (mean fraction over clouds) whose CND is within
    ``tolerance`` degrees of the reference on every cloud ((clouds, rules) arrays); if none is, the
    rule with the smallest worst-case CND increase."""
    ok = (delta <= tolerance).all(axis=0)
    if not ok.any():
        return int(np.argmin(delta.max(axis=0)))
    return int(np.flatnonzero(ok)[np.argmin(fraction.mean(axis=0)[ok])])


def chosen_details(result: dict, best: int) -> dict:
    """Per validation cloud: the network fraction, CND change and reference CND of rule ``best``."""
    names = [c["name"] for c in result["clouds"]]
    d, f = np.array(result["delta_cnd"]), np.array(result["network_fraction"])
    return {
        "network_fraction": dict(zip(names, f[:, best].tolist())),
        "delta_cnd_deg": dict(zip(names, d[:, best].tolist())),
        "reference_cnd_deg": {c["name"]: c["reference_cnd_deg"] for c in result["clouds"]},
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=500_000)
    ap.add_argument("--noise", default="0,0.00125,0.006,0.012")
    ap.add_argument("--min-points", type=int, default=500_000)
    ap.add_argument(
        "--tolerance", type=float, default=0.5, help="CND increase allowed on any validation cloud (deg)"
    )
    ap.add_argument("--weights", default=None, help="a weights entry (default: the shipped fast)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--update-metadata", action="store_true")
    a = ap.parse_args()

    from cmgpipe.geometry.metrics import rms, unoriented_angles_deg
    from cmgpipe.geometry.points import spatial_order
    from cmgpipe.models.cmgnet.data import load_sources
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator, auto_batch_size
    from cmgpipe.models.cmgnet.inference import predict_cloud
    from cmgpipe.models.cmgnet.runtime import tune_allocator
    from cmgpipe.models.cmgnet.sparse import fill_from_seeds, refine_threshold
    from cmgpipe.models.cmgnet.weights import default_refine_deg, default_views, shipped_weights

    tune_allocator()
    weights = a.weights or shipped_weights("fast")
    model, meta = CMGNetEstimator(weights=str(weights), device="cpu").load()
    kw = dict(views=default_views(meta), refine_deg=default_refine_deg(meta), progress=False)
    bs = auto_batch_size(model.cfg)
    noises = tuple(float(x) for x in a.noise.split(","))
    clouds = load_sources(val_specs(), a.points, noises, seed=VAL_SEED)
    rules = list(itertools.product(STRIDES, REFINE_DEG, REFINE_REL, REFINE_MAX))
    result = {"clouds": [], "rules": [list(r) for r in rules], "delta_cnd": [], "network_fraction": []}
    est = CMGNetEstimator(weights=str(weights), device="cpu")
    for c in clouds:
        index = est.patch_index(c.points)  # the weights' own patch support, widened where it applies
        q = np.sort(np.random.default_rng(3).choice(len(c.points), 4000, replace=False))
        dense = predict_cloud(model, c.points, q, bs, index=index, **kw)  # also the refined points' normals
        ref = rms(unoriented_angles_deg(dense, c.cnd[q]))
        order = spatial_order(c.points)
        finest = order[:: min(STRIDES)]
        finest_normals = predict_cloud(model, c.points, finest, bs, index=index, **kw)
        sub = np.sort(
            np.random.default_rng(4).choice(len(c.points), min(len(c.points), 100_000), replace=False)
        )
        deltas, fractions = [], []
        for stride in STRIDES:
            pick = np.arange(
                0, len(finest), stride // min(STRIDES)
            )  # order[::stride] within the finest lattice
            seeds, sn = finest[pick], finest_normals[pick]
            o = np.argsort(seeds)
            seeds, sn = seeds[o], sn[o]
            nq, spread_q = fill_from_seeds(c.points, seeds, sn, q)
            _, spread_sub = fill_from_seeds(c.points, seeds, sn, sub)
            for deg, rel, cap in itertools.product(REFINE_DEG, REFINE_REL, REFINE_MAX):  # ``rules`` order
                thr = refine_threshold(spread_sub, deg, rel, cap)
                hard = spread_q >= thr
                n = np.where(hard[:, None], dense, nq)
                deltas.append(rms(unoriented_angles_deg(n, c.cnd[q])) - ref)
                fractions.append(1.0 / stride + float((spread_sub >= thr).mean()))
        result["clouds"].append({"name": c.name, "reference_cnd_deg": ref})
        result["delta_cnd"].append(deltas)
        result["network_fraction"].append(fractions)
        print(f"{c.name}: reference CND {ref:.2f}", file=sys.stderr, flush=True)
    d, f = np.array(result["delta_cnd"]), np.array(result["network_fraction"])
    best = choose(d, f, a.tolerance)
    stride, deg, rel, cap = rules[best]
    result["chosen"] = {
        "stride": stride,
        "refine_deg": deg,
        "refine_rel": rel,
        "refine_max": cap,
        "mean_network_fraction": float(f[:, best].mean()),
        **chosen_details(result, best),
    }
    if a.json:
        print(json.dumps(result))
    else:
        print("| stride | refine deg | refine rel | refine max | mean network fraction | worst ΔCND (deg) |")
        print("|---|---|---|---|---|---|")
        for i in np.argsort(f.mean(axis=0)):
            s_, dg, rl, cp = rules[i]
            mark = " **chosen**" if i == best else ""
            print(f"| {s_} | {dg:g} | {rl:g} | {cp:g} | {f[:, i].mean():.3f} | {d[:, i].max():+.2f}{mark} |")
        print(json.dumps(result["chosen"]))
    if a.update_metadata:
        update_metadata(weights, result, a.min_points, a.tolerance, " ".join(sys.argv[1:]))


def update_metadata(weights, result: dict, min_points: int, tolerance: float, args: str) -> None:
    """Write ``result``'s chosen rule into the weights' ``inference.sparse``."""
    path = Path(weights).with_suffix(".json")
    m = json.loads(path.read_text())
    m.setdefault("inference", {})["sparse"] = {
        "min_points": min_points,
        **{k: result["chosen"][k] for k in ("stride", "refine_deg", "refine_rel", "refine_max")},
        "selected_by": f"python benchmarks/select_sparse.py {args}".strip(),
        "rule": f"fewest network runs with CND within {tolerance:g} deg of the network on every "
        "point, on every validation cloud",
        "validation": result["chosen"],
    }
    path.write_text(json.dumps(m, indent=2))


if __name__ == "__main__":
    main()
