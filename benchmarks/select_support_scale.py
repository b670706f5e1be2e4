"""Choose CMG-Net's density-aware patch support (``models/cmgnet/support.py``) on the validation shapes
(prints a table; ``--json``; ``--update-metadata`` writes ``inference.support`` into the weights' JSON).

The reference is the largest median patch noise ratio (``support.noise_ratio``) of the validation
clouds at the training density (100k points, PCPNet's noise levels): the noisiest patches the weights
were validated on.
Candidates: that reference × each ``--factors`` value, and no widening. Each is scored by the CND of
the weights' default (every point on the network, default views) at ``--queries`` random points of the
validation clouds at 100k and at ``--points`` points, every noise level. Rule: the lowest mean CND
over those clouds among candidates no worse than no widening by more than ``--tolerance`` degrees
on any cloud and, unless ``--allow-training-density``, leaving the clouds at the training density as
they are (widening is for clouds denser or noisier than those the weights were validated on; the
factor 0.5 also widened 100k-point clouds at σ = 0.012, where the two validation shapes disagreed,
−0.86° and +0.49°, and the test table lost 0.37° CND).

    python benchmarks/select_support_scale.py [--points 500000] [--factors 0.5,1,2] [--update-metadata]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from heldout import VAL_SEED, val_specs

TRAINING_POINTS = 100_000
MAX_SCALE, MIN_SCALE = 16.0, 1.5


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=500_000)
    ap.add_argument("--noise", default="0,0.00125,0.006,0.012")
    ap.add_argument("--factors", default="0.5,1,2")
    ap.add_argument("--queries", type=int, default=1500)
    ap.add_argument("--tolerance", type=float, default=0.5)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--allow-training-density", action="store_true")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--update-metadata", action="store_true")
    a = ap.parse_args()

    from cmgpipe.geometry.metrics import rms, unoriented_angles_deg
    from cmgpipe.models.cmgnet.data import load_sources
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.models.cmgnet.patches import PatchIndex
    from cmgpipe.models.cmgnet.runtime import tune_allocator
    from cmgpipe.models.cmgnet.support import choose_scale, median_noise_ratio
    from cmgpipe.models.cmgnet.weights import shipped_weights

    tune_allocator()
    weights = str(a.weights or shipped_weights("fast"))
    k = CMGNetEstimator(weights=weights, device="cpu").load()[0].cfg.neighbours_needed
    noises = tuple(float(x) for x in a.noise.split(","))
    factors = [float(x) for x in a.factors.split(",")]
    sizes = [TRAINING_POINTS] + ([a.points] if a.points != TRAINING_POINTS else [])
    clouds = [(n, c) for n in sizes for c in load_sources(val_specs(), n, noises, seed=VAL_SEED)]
    ratios = [median_noise_ratio(PatchIndex(c.points), k) for _, c in clouds]
    ref = max(f for (n, _), f in zip(clouds, ratios) if n == TRAINING_POINTS)
    candidates = [None] + [ref * f for f in factors]  # None: no widening
    rows = []
    for (n, c), ratio in zip(clouds, ratios):
        q = np.sort(
            np.random.default_rng(3).choice(len(c.points), min(a.queries, len(c.points)), replace=False)
        )
        scores = {}
        row = {"cloud": f"{c.name} ({n} points)", "noise_ratio": ratio, "scale": [], "cnd": []}
        for cand in candidates:
            scale = 1.0 if cand is None else choose_scale(ratio, cand, MAX_SCALE, MIN_SCALE)
            if scale not in scores:
                est = CMGNetEstimator(weights=weights, device="cpu", seeds=1.0, support_scale=scale)
                scores[scale] = rms(unoriented_angles_deg(est.estimate(c.points, q), c.cnd[q]))
            row["scale"].append(scale)
            row["cnd"].append(scores[scale])
        rows.append(row)
        print(
            f"{row['cloud']}: noise ratio {ratio:.3g}, CND {row['cnd']} at scales {row['scale']}",
            file=sys.stderr,
        )
    cnd = np.array([r["cnd"] for r in rows])  # (clouds, candidates)
    ok = (cnd - cnd[:, :1] <= a.tolerance).all(axis=0)
    if not a.allow_training_density:
        at_training = [i for i, (n, _) in enumerate(clouds) if n == TRAINING_POINTS]
        ok &= (np.array([r["scale"] for r in rows])[at_training] == 1.0).all(axis=0)
    best = int(np.flatnonzero(ok)[np.argmin(cnd.mean(axis=0)[ok])])
    labels = ["no widening"] + [f"reference × {f:g}" for f in factors]
    result = {
        "reference_noise_ratio": ref,
        "k": k,
        "candidates": labels,
        "factors": factors,
        "rows": rows,
        "mean_cnd": cnd.mean(axis=0).tolist(),
        "chosen": labels[best],
        "allow_training_density": a.allow_training_density,
    }
    if a.json:
        print(json.dumps(result))
    else:
        print("| cloud | noise ratio | " + " | ".join(labels) + " |")
        print("|---|---|" + "---|" * len(labels))
        for r in rows:
            cells = " | ".join(f"{v:.2f} (×{s:.3g})" for v, s in zip(r["cnd"], r["scale"]))
            print(f"| {r['cloud']} | {r['noise_ratio']:.3g} | {cells} |")
        print("| mean CND | | " + " | ".join(f"{v:.3f}" for v in cnd.mean(axis=0)) + " |")
        print(f"reference noise ratio {ref:.4g} (k = {k}); chosen: {labels[best]}")
    if a.update_metadata:
        update_metadata(weights, result, a.tolerance, " ".join(sys.argv[1:]))


def update_metadata(weights: str, result: dict, tolerance: float, args: str) -> None:
    """Write ``result``'s choice into the weights' ``inference.support`` (none when no widening won)."""
    path = Path(weights).with_suffix(".json")
    m = json.loads(path.read_text())
    inference = m.setdefault("inference", {})
    best = result["candidates"].index(result["chosen"])
    if best == 0:
        inference.pop("support", None)
    else:
        inference["support"] = {
            "noise_ratio_ref": result["reference_noise_ratio"] * result["factors"][best - 1],
            "max_scale": MAX_SCALE,
            "min_scale": MIN_SCALE,
            "selected_by": f"python benchmarks/select_support_scale.py {args}".strip(),
            "rule": "the largest median patch noise ratio of the validation clouds at 100k points × the "
            f"factor with the lowest mean validation CND, no cloud worse by > {tolerance:g} deg"
            + ("" if result.get("allow_training_density") else ", the clouds at 100k points unchanged"),
            "validation": {
                "mean_cnd": dict(zip(result["candidates"], result["mean_cnd"])),
                "chosen": result["chosen"],
                "reference_noise_ratio": result["reference_noise_ratio"],
            },
        }
    path.write_text(json.dumps(m, indent=2))


if __name__ == "__main__":
    main()
