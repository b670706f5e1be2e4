"""Choose how a time budget's unreached points take a seed's normal (``sparse.PICK_K``, ``PICK_GAIN``).

Under ``CMGNetEstimator(time_budget=...)`` the points to refine that the time does not reach keep a
normal filled from their seeds. This script scores, on large validation clouds (``heldout.val_specs``
and the validation CAD parts, sampled to ``--points`` at each ``--noise``), what those points get: the
seeds' average (no picking) or ``pick_seed_normals`` with each (k, gain) of the grid, when the budget
reaches a fraction (``--reached``) of the points to refine, in the order ``predict_sparse`` runs them
(``sparse.refine_order``).
The network runs once per cloud, at the weights' seed lattice and at 4,000 random points (the
refined points' normals; with the seeds' views), kept under ``--cache``. CND is scored before the
normal filter, and where none of the points to refine is reached also after it, as the weights' filter
settings run on that cloud (its rows read only filled and picked normals, so no more network). Rule:
the lowest mean CND over clouds and columns with no cloud worse than no picking by more than
``--tolerance`` (0.1°) in any column.

    python benchmarks/select_budget_fill.py [--points 500000] [--noise 0,0.00125,0.006,0.012]
        [--cache DIR] [--json]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np
from heldout import VAL_SEED, cad_specs, val_specs

KS = (16, 32)
GAINS = (3.0, 5.0, 10.0, 20.0)


def cloud_network(est, cloud):
    """(R,) rows → (R, 3) network normals on ``cloud`` with the sparse seeds' views (the weights' views
    and ``refine_deg``), as sparse inference runs them."""
    from cmgpipe.models.cmgnet.estimator import auto_batch_size
    from cmgpipe.models.cmgnet.inference import predict_cloud
    from cmgpipe.models.cmgnet.weights import default_refine_deg, default_views

    model, meta = est.load()
    views = est.sparse_views(meta, default_views(meta))[0]
    kw = dict(
        views=views, refine_deg=default_refine_deg(meta), progress=False, index=est.patch_index(cloud.points)
    )
    bs = auto_batch_size(model.cfg)
    return lambda rows: predict_cloud(model, cloud.points, rows, bs, **kw)


def cache_file(cache, cloud):
    """The ``.npz`` under ``cache`` (None: none) for ``cloud``: its name and a digest of its points (a
    cloud drawn with other noise levels differs)."""
    import hashlib

    digest = hashlib.sha256(np.ascontiguousarray(cloud.points).tobytes()).hexdigest()[:12]
    return cache and Path(cache) / f"{cloud.name}_{digest}.npz"


def network_normals(est, cloud, q, seeds, cache):
    """(4000, 3) and (S, 3) network normals at ``q`` and at ``seeds`` (``cloud_network``), cached under
    ``cache`` (``cache_file``)."""
    f = cache_file(cache, cloud)
    if f and f.exists():
        z = np.load(f)
        return z["dense"], z["seeds"]
    network = cloud_network(est, cloud)
    dense, seed_normals = network(q), network(seeds)
    if f:
        f.parent.mkdir(parents=True, exist_ok=True)
        np.savez(f, dense=dense, seeds=seed_normals)
    return dense, seed_normals


def picked_fill(points, seeds, seed_normals, rows, threshold, rule):
    """(R, 3) normals at ``rows`` as a deadline reaching none of them leaves them: filled from the seeds,
    and where the spread reaches ``threshold`` picked by ``pick_seed_normals`` with ``rule`` = (k, gain)
    (None: not picked) → (normals, spread, hard rows (sorted positions), picked flags of those or None)."""
    from cmgpipe.models.cmgnet.sparse import fill_from_seeds, pick_seed_normals

    fill, spread = fill_from_seeds(points, seeds, seed_normals, rows)
    hard, picked = np.flatnonzero(spread >= threshold), None
    if rule is not None:
        fill[hard], picked = pick_seed_normals(points, seeds, seed_normals, rows[hard], fill[hard], *rule)
    return fill, spread, hard, picked


def reached_cnd(base, order, n_hard, dense, truth, reached) -> list:
    """CND of (Q, 3) ``base`` normals against (Q, 3) ``truth`` when the network (``dense``) replaces
    them at the first fraction f of the ``n_hard`` positions in ``order``, one figure per f in ``reached``."""
    from cmgpipe.geometry.metrics import rms, unoriented_angles_deg

    out = []
    for f in reached:
        n = base.copy()
        top = order[: int(round(f * n_hard))]
        n[top] = dense[top]
        out.append(rms(unoriented_angles_deg(n, truth)))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=500_000)
    ap.add_argument("--noise", default="0,0.00125,0.006,0.012")
    ap.add_argument("--cad-parts", type=int, default=2)
    ap.add_argument(
        "--reached", default="0,0.04,0.16", help="fractions of the points to refine the time reaches"
    )
    ap.add_argument("--tolerance", type=float, default=0.1, help="CND increase allowed on any cloud (deg)")
    ap.add_argument("--cache", help="a folder keeping each cloud's network normals")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    from cmgpipe.geometry.metrics import rms, unoriented_angles_deg
    from cmgpipe.geometry.normal_filter import filtered_at
    from cmgpipe.models.cmgnet.data import load_sources
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.models.cmgnet.runtime import tune_allocator
    from cmgpipe.models.cmgnet.sparse import fill_from_seeds, lattice_seeds, refine_order, refine_threshold

    tune_allocator()
    est = CMGNetEstimator(device="cpu", normal_filter=False)
    shipped = CMGNetEstimator(device="cpu")  # the weights' normal filter settings for each cloud
    meta = est.load()[1]
    noise = tuple(float(x) for x in a.noise.split(","))
    reached = tuple(float(x) for x in a.reached.split(","))
    rules = [None] + list(itertools.product(KS, GAINS))
    names, cnd = [], []  # cnd: (clouds, rules, columns)
    for c in load_sources(val_specs() + cad_specs(a.cad_parts), a.points, noise, seed=VAL_SEED):
        stride, deg, rel, cap = est.sparse_settings(meta, len(c.points))
        q = np.sort(np.random.default_rng(3).choice(len(c.points), 4000, replace=False))
        seeds = lattice_seeds(c.points, stride)
        dense, seed_normals = network_normals(est, c, q, seeds, a.cache)
        sub = np.sort(
            np.random.default_rng(4).choice(len(c.points), min(len(c.points), 100_000), replace=False)
        )
        thr = refine_threshold(fill_from_seeds(c.points, seeds, seed_normals, sub)[1], deg, rel, cap)
        smooth = shipped.filter_settings(c.points)
        rows = []
        for rule in rules:
            base, spread, hard, picked = picked_fill(c.points, seeds, seed_normals, q, thr, rule)
            order = hard[refine_order(spread[hard], np.zeros(len(hard), bool) if picked is None else picked)]
            row = reached_cnd(base, order, len(hard), dense, c.cnd[q], reached)
            if smooth:
                n = filtered_at(
                    c.points,
                    q,
                    lambda r: picked_fill(c.points, seeds, seed_normals, r, thr, rule)[0],
                    **smooth,
                )
            row.append(rms(unoriented_angles_deg(n if smooth else base, c.cnd[q])))
            rows.append(row)
        names.append(c.name)
        cnd.append(rows)
        every = rms(unoriented_angles_deg(dense, c.cnd[q]))
        print(
            f"{c.name}: no picking "
            + " / ".join(f"{x:.2f}" for x in rows[0])
            + f", network everywhere {every:.2f}",
            file=sys.stderr,
            flush=True,
        )
    cnd = np.array(cnd)
    worse = (cnd - cnd[:, :1]).max(axis=(0, 2))  # per rule: the worst increase over no picking
    mean = cnd.mean(axis=(0, 2))
    ok = [i for i in range(len(rules)) if worse[i] <= a.tolerance]
    best = min(ok, key=lambda i: mean[i])
    columns = [f"{f:g} reached" for f in reached] + ["0 reached, filtered"]
    label = ["no picking"] + [f"k {k}, gain {g:g}" for k, g in rules[1:]]
    if a.json:
        out = {
            "clouds": names,
            "rules": label,
            "columns": columns,
            "cnd": cnd.tolist(),
            "chosen": label[best],
        }
        print(json.dumps(out))
        return
    print("| rule | " + " | ".join(f"mean CND, {x}" for x in columns) + " | worst Δ vs no picking |")
    print("|---|" + "---|" * (len(columns) + 1))
    for i in sorted(range(len(rules)), key=lambda i: mean[i]):
        print(
            f"| {label[i]} | " + " | ".join(f"{x:.3f}" for x in cnd[:, i].mean(0)) + f" | {worse[i]:+.2f} |"
        )
    print(f"\nchosen: {label[best]} (per cloud, CND in the columns above):")
    for name, rows in zip(names, cnd):
        print(
            f"  {name}: no picking "
            + " / ".join(f"{x:.2f}" for x in rows[0])
            + ", chosen "
            + " / ".join(f"{x:.2f}" for x in rows[best])
        )


if __name__ == "__main__":
    main()
