"""Choose on which clouds sparse inference's points to refine take their patch support's PCA normal instead of
the network's (``inference.support_plane.min_noise_ratio``; ``sparse.predict_sparse``'s ``plane``).

Sparse CMG-Net inference runs the network on a lattice of seeds and again at the points whose seeds
disagree (the points to refine), within a time budget as far as it reaches (the rest keep the seeds'
average, or a seed's normal where its plane fits far better: ``pick_seed_normals``). With the plane, the
points to refine that took no seed's normal take the PCA plane of the patch support the network would
read (``patches.support_pca_normals``) and the network refines none, on clouds whose noise ratio
(``cloud_noise_ratio``, 32 neighbours) reaches a gate. This script scores both on large validation
clouds (``heldout.val_specs`` and the validation CAD parts at ``--points``, each ``--noise``): without
the plane when the network reaches a fraction (``--reached``; 1: the default without a budget) of the
points to refine in ``predict_sparse``'s order, and where none is reached also after the normal filter
(the weights' settings for that cloud); with the plane, before and after the filter. The network
normals come from ``select_budget_fill.py``'s cache (``--cache``). Each cloud is judged on what the
product gives it: the filtered column where the weights' filter runs on it, else the unfiltered ones.
Rule: of the gates with no cloud worse than without the plane by more than ``--tolerance`` (0.1°) in
those columns, the highest whose mean CND over the clouds is within 0.01° of the lowest (fewest clouds
changed). The network on every point is printed beside (sparse inference's own rule keeps every cloud
within 0.5° of it, ``select_sparse.py``).

    python benchmarks/select_support_plane.py [--points 500000] [--noise 0,0.00125,0.006,0.012]
        [--reached 0,0.04,0.16,1] [--gates 0.02,0.1,0.2,0.3,0.5] [--cache DIR] [--json] [--update-metadata]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from heldout import VAL_SEED, cad_specs, val_specs
from select_budget_fill import network_normals, picked_fill, reached_cnd


def leave(points, seeds, seed_normals, rows, threshold, pca=None):
    """(R, 3) normals at ``rows`` before the network refines any: filled, picked (the shipped rule), and
    with ``pca`` the hard rows that took no seed's normal given ``pca(rows)`` → (normals, spread, hard
    positions, picked flags)."""
    from cmgpipe.models.cmgnet.sparse import PICK_GAIN, PICK_K

    n, spread, hard, picked = picked_fill(points, seeds, seed_normals, rows, threshold, (PICK_K, PICK_GAIN))
    own = hard[~picked]
    if pca is not None and len(own):
        n[own] = pca(rows[own])
    return n, spread, hard, picked


def score_cloud(est, shipped, c, reached, cache):
    """((2, columns) CND of cloud ``c`` without and with the plane, its noise ratio, whether the weights'
    normal filter runs on it, the network on every point's CND)."""
    from cmgpipe.geometry.metrics import rms, unoriented_angles_deg
    from cmgpipe.geometry.neighbours import cloud_noise_ratio
    from cmgpipe.geometry.normal_filter import filtered_at
    from cmgpipe.models.cmgnet.estimator import FILTER_NOISE_K
    from cmgpipe.models.cmgnet.patches import support_pca_normals
    from cmgpipe.models.cmgnet.sparse import fill_from_seeds, lattice_seeds, refine_order, refine_threshold

    model, meta = est.load()
    stride, deg, rel, cap = est.sparse_settings(meta, len(c.points))
    q = np.sort(np.random.default_rng(3).choice(len(c.points), 4000, replace=False))
    seeds = lattice_seeds(c.points, stride)
    dense, seed_normals = network_normals(est, c, q, seeds, cache)
    sub = np.sort(np.random.default_rng(4).choice(len(c.points), min(len(c.points), 100_000), replace=False))
    thr = refine_threshold(fill_from_seeds(c.points, seeds, seed_normals, sub)[1], deg, rel, cap)
    index = est.patch_index(c.points)
    k = index.support or model.cfg.neighbours_needed
    smooth = shipped.filter_settings(c.points)
    out = []
    for pca in (None, lambda rows: support_pca_normals(index, rows, k)):
        base, spread, hard, picked = leave(c.points, seeds, seed_normals, q, thr, pca)
        order = hard[refine_order(spread[hard], picked)]
        if pca is None:
            row = reached_cnd(base, order, len(hard), dense, c.cnd[q], reached)
        else:  # the network refines none
            row = [rms(unoriented_angles_deg(base, c.cnd[q]))] * len(reached)
        n = base
        if smooth:
            n = filtered_at(
                c.points, q, lambda r, p=pca: leave(c.points, seeds, seed_normals, r, thr, p)[0], **smooth
            )
        row.append(rms(unoriented_angles_deg(n, c.cnd[q])))
        out.append(row)
    every = rms(unoriented_angles_deg(dense, c.cnd[q]))
    return np.array(out), cloud_noise_ratio(c.points, FILTER_NOISE_K), bool(smooth), every


def choose(cnd: np.ndarray, ratios: np.ndarray, filtered: np.ndarray, gates, tolerance: float):
    """(clouds, 2, columns) CND without / with the plane (the last column filtered), (clouds,) noise
    ratios and whether the filter runs → (per gate: (gate, mean CND, worst increase over no plane,
    clouds changed), the chosen gate or None)."""
    rows = []
    for g in [None] + list(gates):
        on = np.zeros(len(ratios), bool) if g is None else ratios >= g
        means, worst = [], -np.inf
        for c, f, o in zip(cnd, filtered, on):
            cols = slice(-1, None) if f else slice(0, -1)  # what the product gives the cloud
            means.append(c[int(o), cols].mean())
            worst = max(worst, float((c[int(o), cols] - c[0, cols]).max()))
        rows.append((g, float(np.mean(means)), worst, int(on.sum())))
    ok = [r for r in rows if r[2] <= tolerance]
    low = min(r[1] for r in ok)
    near = [r for r in ok if r[1] <= low + 0.01]
    return rows, max(near, key=lambda r: np.inf if r[0] is None else r[0])[0]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=500_000)
    ap.add_argument("--noise", default="0,0.00125,0.006,0.012")
    ap.add_argument("--cad-parts", type=int, default=2)
    ap.add_argument("--gates", default="0.02,0.1,0.2,0.3,0.5")
    ap.add_argument(
        "--reached", default="0,0.04,0.16,1", help="fractions of the points to refine the network reaches"
    )
    ap.add_argument("--tolerance", type=float, default=0.1, help="CND increase allowed on any cloud (deg)")
    ap.add_argument("--cache", help="select_budget_fill.py's folder of each cloud's network normals")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--update-metadata", action="store_true", help="write the chosen gate into the weights")
    a = ap.parse_args()

    from cmgpipe.models.cmgnet.data import load_sources
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.models.cmgnet.runtime import tune_allocator
    from cmgpipe.models.cmgnet.weights import shipped_weights

    tune_allocator()
    est = CMGNetEstimator(device="cpu", normal_filter=False)
    shipped = CMGNetEstimator(device="cpu")
    noise = tuple(float(x) for x in a.noise.split(","))
    reached = tuple(float(x) for x in a.reached.split(","))
    gates = tuple(float(x) for x in a.gates.split(","))
    names, cnd, ratios, filtered, everywhere = [], [], [], [], []
    for c in load_sources(val_specs() + cad_specs(a.cad_parts), a.points, noise, seed=VAL_SEED):
        scores, ratio, on, every = score_cloud(est, shipped, c, reached, a.cache)
        filtered.append(on)
        everywhere.append(every)
        names.append(c.name)
        cnd.append(scores)
        ratios.append(ratio)
        print(
            f"{c.name} (noise ratio {ratio:.3f}): without "
            + " / ".join(f"{x:.2f}" for x in scores[0])
            + ", with "
            + " / ".join(f"{x:.2f}" for x in scores[1])
            + f", network everywhere {every:.2f}",
            file=sys.stderr,
            flush=True,
        )
    cnd, ratios = np.array(cnd), np.array(ratios)
    rows, gate = choose(cnd, ratios, np.array(filtered), gates, a.tolerance)
    columns = [f"{f:g} reached" for f in reached] + ["0 reached, filtered"]
    result = {
        "clouds": names,
        "noise_ratio": ratios.tolist(),
        "filtered": filtered,
        "network_everywhere": everywhere,
        "columns": columns,
        "cnd_without": cnd[:, 0].tolist(),
        "cnd_with": cnd[:, 1].tolist(),
        "gates": [{"gate": g, "mean_cnd": m, "worst_delta": w, "clouds_on": n} for g, m, w, n in rows],
        "chosen": gate,
    }
    if a.json:
        print(json.dumps(result))
    else:
        print("| gate | clouds with the plane | mean CND (columns the product gives) | worst Δ vs none |")
        print("|---|---|---|---|")
        for g, m, w, n in rows:
            print(f"| {'none' if g is None else f'{g:g}'} | {n} | {m:.3f} | {w:+.2f} |")
        print(
            f"\nchosen: {'none' if gate is None else f'{gate:g}'} (CND per cloud: " + ", ".join(columns) + ")"
        )
        for name, r, s, e in zip(names, ratios, cnd, everywhere):
            print(
                f"  {name} ({r:.3f}): without "
                + " / ".join(f"{x:.2f}" for x in s[0])
                + ", with "
                + " / ".join(f"{x:.2f}" for x in s[1])
                + f", network everywhere {e:.2f}"
            )
    if a.update_metadata:
        update_metadata(shipped_weights("fast"), result, a.tolerance, " ".join(sys.argv[1:]))


def update_metadata(weights, result: dict, tolerance: float, args: str) -> None:
    """Write the chosen gate into the weights' ``inference.support_plane`` (removed when none)."""
    path = Path(weights).with_suffix(".json")
    m = json.loads(path.read_text())
    inf = m.setdefault("inference", {})
    inf.pop("support_plane", None)
    if result["chosen"] is not None:
        inf["support_plane"] = {
            "method": "support_pca",
            "min_noise_ratio": result["chosen"],
            "selected_by": f"python benchmarks/select_support_plane.py {args}".strip(),
            "rule": f"no validation cloud worse by > {tolerance:g} deg (filtered where the filter runs); "
            "within 0.01 deg of the lowest mean CND, the highest gate",
            "validation": {
                k: result[k]
                for k in (
                    "clouds",
                    "noise_ratio",
                    "filtered",
                    "network_everywhere",
                    "columns",
                    "cnd_without",
                    "cnd_with",
                    "gates",
                )
            },
        }
    path.write_text(json.dumps(m, indent=2))


if __name__ == "__main__":
    main()
