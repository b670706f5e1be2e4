"""Choose CMG-Net's patch narrowing on sparse noisy clouds (``models/cmgnet/support.py``) on the validation
shapes (prints a table; ``--json``; ``--update-metadata`` writes ``narrow_target`` / ``narrow_clean`` into the
weights' ``inference.support``).

Clouds: the validation shapes and ``--cad-parts`` procedural CAD parts (sharp edges, a seed no shipped weights
were trained on) at the training density (100k points) and at ``--points`` (sparser), each also as a
simulated multi-view laser scan (``scan:``, which keeps about 40 % of the points), PCPNet's noise
levels. Each cloud's median noise ratio over the weights' support (``ratio``) and over ``fine_k`` neighbours
(``fine``) are measured once. A candidate (target, clean, fine_max) narrows a cloud's patches to
``max(ratio / target, dense)`` of the support when clean <= ``fine`` < fine_max and ``ratio`` < target
(``narrow_scale``); each resulting support is scored by the CND of the weights' default (every point on the
network, default views) at ``--queries`` random points. Rule: the lowest mean CND among candidates that
leave every cloud at the training density as it is (the views and refinement were chosen there; a rule
without the fine_max bound narrowed 100k-point test clouds at σ = 0.006 and cost 0.6° CND there) and make
no other cloud worse by more than ``--tolerance`` degrees; ties go to the least narrowing (smaller
fine_max, then smaller target, then larger clean).

    python benchmarks/select_support_narrowing.py [--points 30000] [--targets 0.06,0.08,0.1,0.15,0.2]
        [--cleans 0.03,0.05] [--fine-maxes 0.15,0.2,0.3,inf] [--update-metadata]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from heldout import VAL_SEED, cad_specs, val_specs

TRAINING_POINTS = 100_000
FINE_K = 64
STEP = 16  # supports rounded to this many ranks (fewer distinct networks to score)


def _floats(text):
    return [float(x) for x in text.split(",")]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=30_000)
    ap.add_argument("--noise", default="0,0.00125,0.006,0.012")
    ap.add_argument("--targets", default="0.06,0.08,0.1,0.15,0.2")
    ap.add_argument("--cleans", default="0.03,0.05")
    ap.add_argument("--fine-maxes", default="0.15,0.2,0.3,inf")
    ap.add_argument("--queries", type=int, default=800)
    ap.add_argument("--tolerance", type=float, default=0.5)
    ap.add_argument(
        "--cad-parts", type=int, default=2, help="procedural CAD parts (seed 99, none trained on) added"
    )
    ap.add_argument("--weights", default=None)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--update-metadata", action="store_true")
    a = ap.parse_args()

    from cmgpipe.geometry.metrics import rms, unoriented_angles_deg
    from cmgpipe.models.cmgnet.data import load_sources
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.models.cmgnet.patches import PatchIndex
    from cmgpipe.models.cmgnet.runtime import tune_allocator
    from cmgpipe.models.cmgnet.support import median_noise_ratio, narrow_scale
    from cmgpipe.models.cmgnet.weights import shipped_weights

    tune_allocator()
    weights = str(a.weights or shipped_weights("fast"))
    cfg = CMGNetEstimator(weights=weights, device="cpu").load()[0].cfg
    k, dense = cfg.neighbours_needed, cfg.patch_size / cfg.neighbours_needed
    noises = tuple(_floats(a.noise))
    candidates = [
        (t, c, f) for f in _floats(a.fine_maxes) for t in _floats(a.targets) for c in _floats(a.cleans)[::-1]
    ]  # least narrowing first: np.argmin keeps the first of equal means
    val = val_specs() + cad_specs(a.cad_parts)
    specs = val + ["scan:" + s for s in val]
    sizes = [TRAINING_POINTS] + ([a.points] if a.points != TRAINING_POINTS else [])
    rows = []
    for n in sizes:
        for c in load_sources(specs, n, noises, seed=VAL_SEED):
            index = PatchIndex(c.points)
            ratio, fine = median_noise_ratio(index, k), median_noise_ratio(index, FINE_K)
            q = np.sort(
                np.random.default_rng(3).choice(len(c.points), min(a.queries, len(c.points)), replace=False)
            )
            scores = {}

            def score(scale):
                s = 1.0 if scale >= 1 else max(dense, round(scale * k / STEP) * STEP / k)
                if s not in scores:
                    est = CMGNetEstimator(weights=weights, device="cpu", seeds=1.0, support_scale=s)
                    scores[s] = rms(unoriented_angles_deg(est.estimate(c.points, q), c.cnd[q]))
                return s, scores[s]

            base = score(1.0)[1]
            scaled = [score(narrow_scale(fine, ratio, t, cl, dense, f)) for t, cl, f in candidates]
            row = {
                "cloud": f"{c.name} ({len(c.points)} points)",
                "training_density": n == TRAINING_POINTS and not c.name.startswith("scan:"),
                "noise_ratio": ratio,
                "fine_noise_ratio": fine,
                "trained": base,
                "scale": [s for s, _ in scaled],
                "cnd": [v for _, v in scaled],
            }
            rows.append(row)
            print(
                f"{row['cloud']}: ratio {ratio:.3g} fine {fine:.3g}, CND {base:.2f} as trained, "
                + " ".join(f"{v:.2f}@{s:.2f}" for s, v in scaled),
                file=sys.stderr,
                flush=True,
            )
    cnd = np.array([r["cnd"] for r in rows])
    base = np.array([r["trained"] for r in rows])
    ok = (cnd - base[:, None] <= a.tolerance).all(axis=0)
    at_training = np.array([r["training_density"] for r in rows])
    ok &= (np.array([r["scale"] for r in rows])[at_training] == 1.0).all(axis=0)
    means = cnd.mean(axis=0)
    best = int(np.flatnonzero(ok)[np.argmin(means[ok])]) if ok.any() else None
    labels = [f"target {t:g}, clean {c:g}, fine < {f:g}" for t, c, f in candidates]
    result = {
        "k": k,
        "fine_k": FINE_K,
        "candidates": labels,
        "rows": rows,
        "mean_cnd_trained": float(base.mean()),
        "mean_cnd": means.tolist(),
        "allowed": ok.tolist(),
        "chosen": None if best is None or means[best] >= base.mean() else candidates[best],
    }
    if a.json:
        print(json.dumps(result))
    else:
        print("| cloud | ratio | fine | as trained | " + " | ".join(labels) + " |")
        print("|---|---|---|---|" + "---|" * len(labels))
        for r in rows:
            cells = " | ".join(f"{v:.2f} (×{s:.2f})" for v, s in zip(r["cnd"], r["scale"]))
            print(
                f"| {r['cloud']} | {r['noise_ratio']:.3g} | {r['fine_noise_ratio']:.3g} | {r['trained']:.2f} "
                f"| {cells} |"
            )
        print(
            f"| mean CND | | | {base.mean():.3f} | "
            + " | ".join(f"{v:.3f}{'' if o else ' (x)'}" for v, o in zip(means, ok))
            + " |"
        )
        print(
            f"chosen: {result['chosen']} ((x): a cloud at 100k changed, or another worse by "
            f"> {a.tolerance:g} deg)"
        )
    if a.update_metadata:
        update_metadata(weights, result, a.tolerance, " ".join(sys.argv[1:]))


def update_metadata(weights: str, result: dict, tolerance: float, args: str) -> None:
    """Write ``result``'s choice into the weights' ``inference.support`` (no narrowing when none won)."""
    path = Path(weights).with_suffix(".json")
    m = json.loads(path.read_text())
    support = m.setdefault("inference", {}).setdefault("support", {})
    for key in ("narrow_target", "narrow_clean", "narrow_fine_max", "fine_k", "narrow"):
        support.pop(key, None)
    if result["chosen"] is not None:
        target, clean, fine_max = result["chosen"]
        best = result["candidates"].index(f"target {target:g}, clean {clean:g}, fine < {fine_max:g}")
        support.update(
            narrow_target=target,
            narrow_clean=clean,
            narrow_fine_max=fine_max if np.isfinite(fine_max) else None,
            fine_k=result["fine_k"],
            narrow={
                "selected_by": f"python benchmarks/select_support_narrowing.py {args}".strip(),
                "rule": "lowest mean validation CND (plain and scanned validation shapes at 100k and fewer "
                f"points), the clouds at 100k points unchanged, no other worse by > {tolerance:g} deg",
                "mean_cnd": {"as trained": result["mean_cnd_trained"], "chosen": result["mean_cnd"][best]},
            },
        )
    path.write_text(json.dumps(m, indent=2))


if __name__ == "__main__":
    main()
