"""Choose the bilateral normal filter applied after an estimator (``geometry.normal_filter``) on the
validation shapes (prints a table; ``--json``).

Clouds: the validation shapes (``heldout.val_specs``) and the seed-99 procedural CAD parts (``--cad-parts``;
none trained on), as ``--points`` area samples with Gaussian noise σ and as simulated multi-view laser
scans (``scan:`` sources), for each σ of ``--noise``. Normals at every point from each estimator of
``--estimators`` (CMG-Net: the weights' default inference without the filter their metadata may already
name; cached under ``--cache``), then every
candidate filter (k neighbours, range angle θ₀, passes) with every noise gate (filter only a cloud whose
``cloud_noise_ratio`` is at least the gate), scored by CND (RMS angle to the CND target over all points).
Rule, per estimator: the lowest mean CND over every cloud; within 0.01° of it, the candidate that changes
least (no filter, then the smaller k, fewer passes, the smaller θ₀, the higher gate).

    python benchmarks/select_normal_filter.py [--points 20000] [--noise 0,0.00125,0.006,0.012]
        [--cad-parts 2] [--estimators cmgnet,pca] [--cache runs/nf] [--weights W.pt] [--update-metadata]

``--update-metadata`` writes CMG-Net's choice into the weights' ``inference.normal_filter`` (which the
``cmgnet`` estimator applies by default); no filter chosen removes it.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np
from heldout import VAL_SEED, cached_normals, cad_specs, val_specs

KS = (8, 16, 32)
ANGLES = (15, 30, 45)
PASSES = (1, 2)
GATES = (0.0, 0.02, 0.05, 0.1)
TIE_DEG = 0.01


def candidates():
    """[(name, params or None, gate, changes)]: ``changes`` orders ties (fewer first)."""
    out = [("none", None, 0.0, (0,))]
    for k, a, it, g in itertools.product(KS, ANGLES, PASSES, GATES):
        p = {"k": k, "angle_deg": a, "iterations": it}
        out.append((f"k={k} θ₀={a} passes={it} gate={g:g}", p, g, (1, k, it, a, -g)))
    return out


def validation_clouds(points, noise, cad_parts):
    from cmgpipe.models.cmgnet.data import load_sources

    specs = val_specs() + cad_specs(cad_parts)
    return load_sources(specs + [f"scan:{s}" for s in specs], points, noise, seed=VAL_SEED)


def default_weights() -> Path:
    from cmgpipe.models.cmgnet.weights import shipped_weights

    return shipped_weights("fast")


def rms_cnd(normals, cloud) -> float:
    from cmgpipe.geometry.metrics import rms, unoriented_angles_deg

    return rms(unoriented_angles_deg(normals, cloud.cnd))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=20_000)
    ap.add_argument("--noise", default="0,0.00125,0.006,0.012")
    ap.add_argument("--cad-parts", type=int, default=2)
    ap.add_argument("--estimators", default="cmgnet,pca")
    ap.add_argument("--weights", help="CMG-Net weights (default: the shipped entry)")
    ap.add_argument("--cache", help="folder for the estimators' normals (reused across runs)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--update-metadata", action="store_true", help="write CMG-Net's choice into the weights")
    a = ap.parse_args()

    from cmgpipe.geometry.neighbours import cloud_noise_ratio, knn
    from cmgpipe.geometry.normal_filter import bilateral_normal_filter
    from cmgpipe.stages.denoise import NOISE_K

    noise = [float(x) for x in a.noise.split(",") if x]
    clouds = validation_clouds(a.points, noise, a.cad_parts)
    ratios = [cloud_noise_ratio(c.points, NOISE_K) for c in clouds]
    neighbours = [knn(c.points, c.points, max(KS)) for c in clouds]
    cands = candidates()
    result = {"clouds": [c.name for c in clouds], "noise_ratio": ratios, "estimators": {}}
    for name in a.estimators.split(","):
        params = {"device": "cpu", "normal_filter": False} if name == "cmgnet" else {}
        if name == "cmgnet" and a.weights:
            params["weights"] = a.weights
        scores = {c[0]: [] for c in cands}
        for cloud, ratio, nb in zip(clouds, ratios, neighbours):
            base = cached_normals(name, params, cloud.points, a.cache, f"{cloud.name}_{len(cloud.points)}")
            filtered = {}
            for cname, p, gate, _ in cands:
                if p is None or ratio < gate:
                    scores[cname].append(rms_cnd(base, cloud))
                    continue
                key = tuple(sorted(p.items()))
                if key not in filtered:
                    filtered[key] = rms_cnd(
                        bilateral_normal_filter(cloud.points, base, neighbours=nb, **p), cloud
                    )
                scores[cname].append(filtered[key])
        means = {c: float(np.mean(v)) for c, v in scores.items()}
        best = min(means.values())
        order = {c[0]: c[3] for c in cands}
        chosen = min((c for c in means if means[c] <= best + TIE_DEG), key=lambda c: order[c])
        result["estimators"][name] = {
            "per_cloud": scores,
            "mean": means,
            "chosen": chosen,
            "params": next({**c[1], "skip_below": c[2]} if c[1] else None for c in cands if c[0] == chosen),
        }
    if a.update_metadata and "cmgnet" in result["estimators"]:
        update_metadata(a.weights or default_weights(), result, " ".join(sys.argv[1:]))
    if a.json:
        print(json.dumps(result))
        return
    print("| cloud | noise ratio |\n|---|---|")
    for c, r in zip(clouds, ratios):
        print(f"| {c.name} | {r:.4f} |")
    for name, res in result["estimators"].items():
        print(f"\n{name}: chosen {res['chosen']!r}\n")
        top = sorted(res["mean"], key=res["mean"].get)[:12]
        shown = ["none"] + [c for c in top if c != "none"]
        levels = sorted({c.noise for c in clouds})
        print("| candidate | " + " | ".join(f"σ={s:g}" for s in levels) + " | mean CND |")
        print("|---|" + "---|" * (len(levels) + 1))
        for c in shown:
            per = res["per_cloud"][c]
            by = [np.mean([v for v, cl in zip(per, clouds) if cl.noise == s]) for s in levels]
            print(f"| {c} | " + " | ".join(f"{v:.2f}" for v in by) + f" | {res['mean'][c]:.3f} |")


def update_metadata(weights, result: dict, args: str) -> None:
    """Write CMG-Net's chosen filter into the weights' ``inference.normal_filter`` (none: removed)."""
    path = Path(weights).with_suffix(".json")
    m = json.loads(path.read_text())
    res = result["estimators"]["cmgnet"]
    inference = m.setdefault("inference", {})
    inference.pop("normal_filter", None)
    if res["params"] is not None:
        inference["normal_filter"] = {
            **res["params"],
            "selected_by": f"python benchmarks/select_normal_filter.py {args}".strip(),
            "rule": f"lowest mean validation CND over every cloud; within {TIE_DEG:g} deg, fewest changes",
            "validation_mean_cnd": {"none": res["mean"]["none"], "chosen": res["mean"][res["chosen"]]},
        }
    path.write_text(json.dumps(m, indent=2))


if __name__ == "__main__":
    main()
