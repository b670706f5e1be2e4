"""Choose when sparse inference's points to refine take a seed's normal instead of the network's second pass
(``inference.seed_pick``: ``pick_seed_normals``'s ``k`` and ``gain``).

Sparse CMG-Net inference runs the network on a lattice of seeds, fills the other points from them, and
runs it again at the points whose seeds disagree (the points to refine). On a crease between seeds, one
seed's plane through the point often fits the point's cloud neighbours far better than the average does
(``pick_seed_normals``); where it fits ``gain`` times better, the point can take that seed's normal and
skip the network. This script scores that on large validation clouds (``heldout.val_specs`` and
``--cad-parts`` validation CAD parts, sampled to ``--points`` at each ``--noise``; with ``--scans``
simulated multi-view laser scans of them instead, which keep fewer points; clouds below sparse
inference's ``min_points`` are left out, as the rule does not reach them) at 20,000 random
points: every point to refine run through the network (no picking, the rule before this setting) against
each (k, gain) of the grid, where the points that took a seed's normal keep it and the network refines
the rest. CND is scored before the normal filter. The network's normals (the seeds, and the points to
refine among the queries, with the seeds' views) are kept under ``--cache``.

Rule: of the candidates with no cloud worse than no picking by more than ``--tolerance`` (0.1°), those
whose mean CND is within 0.01° of the lowest; of those, the smallest network fraction (the points that
run the network, seeds included, per point; mean over clouds).

    python benchmarks/select_seed_pick.py [--points 500000] [--noise 0,0.00125] [--cad-parts 6] [--scans]
        [--cache DIR] [--json] [--update-metadata]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np
from heldout import VAL_SEED, cad_specs, val_specs
from select_budget_fill import cache_file, cloud_network

KS = (16, 32, 64)
GAINS = (10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0)
QUERIES = 20_000


def network_at(est, cloud, seeds, query, thr, cache):
    """(S, 3) network normals at ``seeds`` and at the ``query`` points whose fill spread reaches
    ``thr(seed normals)`` → (seed normals, (Q, 3) fill, (H,) positions to refine, (H, 3) their network
    normals); cached under ``cache`` (``select_budget_fill.cache_file``)."""
    from cmgpipe.models.cmgnet.sparse import fill_from_seeds

    f = cache_file(cache, cloud)
    z = np.load(f) if f and f.exists() else None
    network = None if z is not None else cloud_network(est, cloud)
    seed_normals = z["seeds"] if z is not None else network(seeds)
    fill, spread = fill_from_seeds(cloud.points, seeds, seed_normals, query)
    hard = np.flatnonzero(spread >= thr(seed_normals))
    net = z["net"] if z is not None else network(query[hard])
    if f and z is None:
        f.parent.mkdir(parents=True, exist_ok=True)
        np.savez(f, seeds=seed_normals, net=net)
    return seed_normals, fill, hard, net


def score_cloud(est, c, rules, cache):
    """(rules,) CND and (rules,) network fraction of cloud ``c`` (rule None: no picking)."""
    from cmgpipe.geometry.metrics import rms, unoriented_angles_deg
    from cmgpipe.models.cmgnet.sparse import (
        fill_from_seeds,
        lattice_seeds,
        pick_seed_normals,
        refine_threshold,
    )

    stride, deg, rel, cap = est.sparse_settings(est.load()[1], len(c.points))
    q = np.sort(np.random.default_rng(5).choice(len(c.points), min(QUERIES, len(c.points)), replace=False))
    seeds = lattice_seeds(c.points, stride)
    sub = np.sort(np.random.default_rng(4).choice(len(c.points), min(len(c.points), 100_000), replace=False))

    def thr(seed_normals):
        return refine_threshold(fill_from_seeds(c.points, seeds, seed_normals, sub)[1], deg, rel, cap)

    seed_normals, fill, hard, net = network_at(est, c, seeds, q, thr, cache)
    cnd, fraction = [], []
    for rule in rules:
        n, took = fill.copy(), np.zeros(len(hard), bool)
        if rule is not None:
            n[hard], took = pick_seed_normals(c.points, seeds, seed_normals, q[hard], fill[hard], *rule)
        n[hard[~took]] = net[~took]
        cnd.append(rms(unoriented_angles_deg(n, c.cnd[q])))
        fraction.append(len(seeds) / len(c.points) + (~took).sum() / len(q))
    return np.array(cnd), np.array(fraction)


def choose(cnd: np.ndarray, fraction: np.ndarray, tolerance: float) -> int:
    """(clouds, rules) CND and network fraction, rule 0 no picking → the chosen rule's position."""
    worst = (cnd - cnd[:, :1]).max(axis=0)
    mean = cnd.mean(axis=0)
    ok = [i for i in range(cnd.shape[1]) if worst[i] <= tolerance]
    low = min(mean[i] for i in ok)
    return min((i for i in ok if mean[i] <= low + 0.01), key=lambda i: fraction[:, i].mean())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=500_000)
    ap.add_argument("--noise", default="0,0.00125")
    ap.add_argument("--cad-parts", type=int, default=6)
    ap.add_argument("--scans", action="store_true", help="simulated multi-view scans of the shapes instead")
    ap.add_argument("--tolerance", type=float, default=0.1, help="CND increase allowed on any cloud (deg)")
    ap.add_argument("--cache", help="a folder keeping each cloud's network normals")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--update-metadata", action="store_true", help="write the chosen rule into the weights")
    a = ap.parse_args()

    from cmgpipe.models.cmgnet.data import load_sources
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.models.cmgnet.runtime import tune_allocator
    from cmgpipe.models.cmgnet.weights import shipped_weights

    tune_allocator()
    est = CMGNetEstimator(device="cpu", normal_filter=False)
    noise = tuple(float(x) for x in a.noise.split(","))
    rules = [None] + list(itertools.product(KS, GAINS))
    label = ["no picking"] + [f"k {k}, gain {g:g}" for k, g in rules[1:]]
    names, cnd, fraction = [], [], []
    specs = val_specs() + cad_specs(a.cad_parts)
    specs = [f"scan:{s}" for s in specs] if a.scans else specs
    for c in load_sources(specs, a.points, noise, seed=VAL_SEED):
        if est.sparse_settings(est.load()[1], len(c.points))[0] <= 1:
            print(f"{c.name}: {len(c.points)} points, no sparse inference: left out", file=sys.stderr)
            continue
        s, p = score_cloud(est, c, rules, a.cache)
        names.append(c.name)
        cnd.append(s)
        fraction.append(p)
        i = int(np.argmin(s))
        print(
            f"{c.name}: no picking {s[0]:.3f} (network on {p[0]:.3f}), "
            f"lowest {label[i]} {s[i]:.3f} ({p[i]:.3f})",
            file=sys.stderr,
            flush=True,
        )
    if not names:
        sys.exit("select_seed_pick: no cloud reaches sparse inference's min_points; raise --points")
    cnd, fraction = np.array(cnd), np.array(fraction)
    best = choose(cnd, fraction, a.tolerance)
    worst = (cnd - cnd[:, :1]).max(axis=0)
    result = {
        "clouds": names,
        "rules": label,
        "cnd": cnd.round(4).tolist(),
        "network_fraction": fraction.round(4).tolist(),
        "mean_cnd": cnd.mean(0).round(4).tolist(),
        "mean_network_fraction": fraction.mean(0).round(4).tolist(),
        "worst_delta": worst.round(4).tolist(),
        "chosen": label[best],
    }
    if a.json:
        print(json.dumps(result))
    else:
        print("| rule | mean CND | worst Δ vs no picking | network fraction |")
        print("|---|---|---|---|")
        for i in sorted(range(len(rules)), key=lambda i: cnd[:, i].mean()):
            print(f"| {label[i]} | {cnd[:, i].mean():.3f} | {worst[i]:+.3f} | {fraction[:, i].mean():.4f} |")
        print(f"\nchosen: {label[best]} (per cloud: CND, network fraction)")
        for name, s, p in zip(names, cnd, fraction):
            print(f"  {name}: no picking {s[0]:.3f}, {p[0]:.4f}; chosen {s[best]:.3f}, {p[best]:.4f}")
    if a.update_metadata:
        update_metadata(shipped_weights("fast"), result, rules[best], a.tolerance, " ".join(sys.argv[1:]))


def update_metadata(weights, result: dict, rule, tolerance: float, args: str) -> None:
    """Write the chosen rule into the weights' ``inference.seed_pick`` (removed when no picking won)."""
    path = Path(weights).with_suffix(".json")
    m = json.loads(path.read_text())
    inf = m.setdefault("inference", {})
    inf.pop("seed_pick", None)
    if rule is not None:
        inf["seed_pick"] = {
            "k": int(rule[0]),
            "gain": float(rule[1]),
            "selected_by": f"python benchmarks/select_seed_pick.py {args}".strip(),
            "rule": f"no validation cloud worse than no picking by > {tolerance:g} deg; within 0.01 deg of "
            "the lowest mean CND, the smallest network fraction",
            "validation": {k: v for k, v in result.items() if k != "chosen"},
        }
    path.write_text(json.dumps(m, indent=2))


if __name__ == "__main__":
    main()
