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

``--tiers``: CMG-Net only, a stronger tier for the noisiest clouds on top of the filter the weights
already name (``TIER_*``: k up to 128, 1 or 2 passes, applied instead of it where the noise ratio reaches
the tier's gate), chosen by the same rule (no tier first among ties). A cloud below every tier gate scores
the same under every candidate, so ``--noise 0.006,0.012`` chooses as all four levels would (the script
checks that the clouds left out lie below the gates) at half the network time; ``--update-metadata``
then writes only ``inference.normal_filter.tiers``. ``--above``: a further tier above the weights' own
tiers instead (the baseline is their whole filter, tiers included; ``--tier-gates`` must lie above their
highest gate); clouds whose noise ratio is below every candidate gate score the same under every
candidate, so they are left out before their network normals are computed, and the mean is over the
clouds that remain; ``--update-metadata`` appends the tier.

    python benchmarks/select_normal_filter.py [--points 20000] [--noise 0,0.00125,0.006,0.012]
        [--cad-parts 2] [--estimators cmgnet,pca] [--cache runs/nf] [--weights W.pt] [--tiers [--above]
        [--tier-gates 0.5,0.6] [--sampled-only]] [--update-metadata]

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
LEVELS = (0.0, 0.00125, 0.006, 0.012)  # the default --noise: PCPNet's levels
TIER_KS = (32, 64, 128)
TIER_ANGLES = (30, 45)
TIER_PASSES = (1, 2)
TIER_GATES = (0.05, 0.1, 0.2, 0.4, 0.8)


def candidates():
    """[(name, params or None, gate, changes)]: ``changes`` orders ties (fewer first)."""
    out = [("none", None, 0.0, (0,))]
    for k, a, it, g in itertools.product(KS, ANGLES, PASSES, GATES):
        p = {"k": k, "angle_deg": a, "iterations": it}
        out.append((f"k={k} θ₀={a} passes={it} gate={g:g}", p, g, (1, k, it, a, -g)))
    return out


def tier_candidates(gates=TIER_GATES):
    """[(name, params or None, gate, changes)] of the stronger tier (None: no tier)."""
    out = [("no tier", None, float("inf"), (0,))]
    for k, a, it, g in itertools.product(TIER_KS, TIER_ANGLES, TIER_PASSES, gates):
        p = {"k": k, "angle_deg": a, "iterations": it}
        out.append((f"from {g:g}: k={k} θ₀={a} passes={it}", p, g, (1, k, it, a, -g)))
    return out


def score_cloud(scores: dict, cands, cloud, ratio: float, base, nb, unfiltered: float) -> None:
    """Append one cloud's CND under every candidate to ``scores``: ``unfiltered`` where the candidate is
    None or its gate is above the cloud's noise ratio, else the candidate's filter of ``base`` (the
    cloud's (N, 3) normals; ``nb`` its nearest-first neighbour lists)."""
    from cmgpipe.geometry.normal_filter import bilateral_normal_filter

    filtered = {}
    for cname, p, gate, _ in cands:
        if p is None or ratio < gate:
            scores[cname].append(unfiltered)
            continue
        key = tuple(sorted(p.items()))
        if key not in filtered:
            filtered[key] = rms_cnd(bilateral_normal_filter(cloud.points, base, neighbours=nb, **p), cloud)
        scores[cname].append(filtered[key])


def choose(scores: dict, cands) -> tuple:
    """({candidate: mean}, the rule's choice, its params with ``skip_below`` or None) for {candidate: [CND
    per cloud]}."""
    means = {c: float(np.mean(v)) for c, v in scores.items()}
    best = min(means.values())
    order = {c[0]: c[3] for c in cands}
    chosen = min((c for c in means if means[c] <= best + TIE_DEG), key=lambda c: order[c])
    params = next({**c[1], "skip_below": c[2]} if c[1] else None for c in cands if c[0] == chosen)
    return means, chosen, params


def validation_clouds(points, noise, cad_parts, scans: bool = True):
    from cmgpipe.models.cmgnet.data import load_sources

    specs = val_specs() + cad_specs(cad_parts)
    return load_sources(specs + ([f"scan:{s}" for s in specs] if scans else []), points, noise, seed=VAL_SEED)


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
    ap.add_argument(
        "--tiers", action="store_true", help="also choose a stronger tier for the noisiest clouds"
    )
    ap.add_argument("--above", action="store_true", help="with --tiers: a tier above the weights' own tiers")
    ap.add_argument("--tier-gates", help="with --tiers: comma-separated noise-ratio gates of the candidates")
    ap.add_argument("--sampled-only", action="store_true", help="leave out the simulated scans")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--update-metadata", action="store_true", help="write CMG-Net's choice into the weights")
    a = ap.parse_args()

    from cmgpipe.geometry.neighbours import cloud_noise_ratio, knn
    from cmgpipe.stages.denoise import NOISE_K

    noise = [float(x) for x in a.noise.split(",") if x]
    if a.tiers:
        return tiers_main(a, noise)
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
            score_cloud(scores, cands, cloud, ratio, base, nb, rms_cnd(base, cloud))
        means, chosen, params = choose(scores, cands)
        result["estimators"][name] = {"per_cloud": scores, "mean": means, "chosen": chosen, "params": params}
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
        print_levels(res, clouds, "none", "candidate")


def tiers_main(a, noise) -> None:
    """``--tiers``: the stronger tier over the weights' filter, on the clouds of ``noise``."""
    from cmgpipe.geometry.neighbours import cloud_noise_ratio, knn
    from cmgpipe.stages.denoise import NOISE_K

    weights = a.weights or default_weights()
    base_filter = weights_filter(weights, keep_tiers=a.above)
    gates = tuple(float(g) for g in a.tier_gates.split(",")) if a.tier_gates else TIER_GATES
    top = max((t["skip_below"] for t in base_filter.get("tiers", [])), default=-1.0)
    if min(gates) <= top:
        sys.exit(f"error: --tier-gates must lie above the weights' highest tier gate {top:g}")
    clouds = validation_clouds(a.points, noise, a.cad_parts, scans=not a.sampled_only)
    ratios = [cloud_noise_ratio(c.points, NOISE_K) for c in clouds]
    low = [a.above and r < min(gates) for r in ratios]  # the same score under every candidate
    below = [(c.name, r) for c, r, out in zip(clouds, ratios, low) if out]
    clouds, ratios = (
        [c for c, out in zip(clouds, low) if not out],
        [r for r, out in zip(ratios, low) if not out],
    )
    left_out = [s for s in LEVELS if s not in noise]
    others = validation_clouds(a.points, left_out, a.cad_parts, not a.sampled_only) if left_out else []
    params = {"device": "cpu", "normal_filter": False, **({"weights": a.weights} if a.weights else {})}
    bases = [cached_normals("cmgnet", params, c.points, a.cache, f"{c.name}_{len(c.points)}") for c in clouds]
    neighbours = [knn(c.points, c.points, max(TIER_KS)) for c in clouds]
    res = choose_tier(base_filter, clouds, ratios, bases, neighbours, gates)
    res["base"], res["below_gates"] = base_filter, below
    res["left_out_max_ratio"] = max((cloud_noise_ratio(c.points, NOISE_K) for c in others), default=0.0)
    res["clouds"], res["noise_ratio"] = [c.name for c in clouds], ratios
    gate = res["params"]["skip_below"] if res["params"] else float("inf")
    if res["left_out_max_ratio"] >= gate:
        print(
            f"warning: a left-out cloud's noise ratio {res['left_out_max_ratio']:.3g} reaches the chosen "
            f"tier's gate {gate:g}: rerun with every noise level",
            file=sys.stderr,
        )
    elif a.update_metadata:
        update_tiers(weights, res, " ".join(sys.argv[1:]), append=a.above)
    if a.json:
        print(json.dumps(res))
        return
    print(
        f"base filter (the weights'): {base_filter}; chosen tier: {res['chosen']!r}; noise ratio of the "
        f"left-out levels at most {res['left_out_max_ratio']:.4f}\n"
    )
    if below:
        print("left out, below every gate: " + ", ".join(f"{n} ({r:.4f})" for n, r in below) + "\n")
    print("| cloud | noise ratio | base | chosen |\n|---|---|---|---|")
    for i, (c, r) in enumerate(zip(clouds, ratios)):
        base, chosen = res["per_cloud"]["no tier"][i], res["per_cloud"][res["chosen"]][i]
        print(f"| {c.name} | {r:.4f} | {base:.2f} | {chosen:.2f} |")
    print()
    print_levels(res, clouds, "no tier", "tier")


def print_levels(res: dict, clouds, baseline: str, header: str) -> None:
    """Markdown: ``baseline`` and the 12 best candidates of ``res`` (``per_cloud``, ``mean``), each with its
    mean CND per noise level of ``clouds`` and over all of them."""
    levels = sorted({c.noise for c in clouds})
    print(f"| {header} | " + " | ".join(f"σ={s:g}" for s in levels) + " | mean CND |")
    print("|---|" + "---|" * (len(levels) + 1))
    top = sorted(res["mean"], key=res["mean"].get)[:12]
    for c in [baseline] + [c for c in top if c != baseline]:
        per = res["per_cloud"][c]
        by = [np.mean([v for v, cl in zip(per, clouds) if cl.noise == s]) for s in levels]
        print(f"| {c} | " + " | ".join(f"{v:.2f}" for v in by) + f" | {res['mean'][c]:.3f} |")


def update_tiers(weights, res: dict, args: str, append: bool = False) -> None:
    """Write the chosen tier into the weights' ``inference.normal_filter.tiers`` (none: removed), or with
    ``append`` add it after the tiers there (none: they stay)."""
    path = Path(weights).with_suffix(".json")
    m = json.loads(path.read_text())
    nf = m["inference"]["normal_filter"]
    tiers = nf.pop("tiers", []) if append else []
    nf.pop("tiers", None)
    if res["params"] is not None:
        tiers.append(
            {
                **res["params"],
                "selected_by": f"python benchmarks/select_normal_filter.py {args}".strip(),
                "rule": f"lowest mean validation CND over the clouds; within {TIE_DEG:g} deg, fewest changes",
                "validation_mean_cnd": {"base": res["mean"]["no tier"], "chosen": res["mean"][res["chosen"]]},
            }
        )
    if tiers:
        nf["tiers"] = tiers
    path.write_text(json.dumps(m, indent=2))


def weights_filter(weights, keep_tiers: bool = False) -> dict:
    """The normal filter the weights' metadata names, without its tiers unless ``keep_tiers`` ({}: none)."""
    from cmgpipe.models.cmgnet.weights import default_normal_filter, load_weights

    d = default_normal_filter(load_weights(str(weights))[1])
    if not keep_tiers:
        d.pop("tiers", None)
    return d


def choose_tier(shipped: dict, clouds, ratios, bases, neighbours, gates=TIER_GATES) -> dict:
    """The stronger tier over the weights' filter ``shipped`` (its own ``tiers`` included, if any): each
    tier candidate replaces it on the clouds whose noise ratio reaches the tier's gate."""
    from cmgpipe.geometry.normal_filter import bilateral_normal_filter
    from cmgpipe.models.cmgnet.weights import reached_normal_filter

    cands = tier_candidates(gates)
    scores = {c[0]: [] for c in cands}
    for cloud, ratio, base, nb in zip(clouds, ratios, bases, neighbours):
        plain = reached_normal_filter(shipped, ratio)
        own = base if not plain else bilateral_normal_filter(cloud.points, base, neighbours=nb, **plain)
        score_cloud(scores, cands, cloud, ratio, base, nb, rms_cnd(own, cloud))
        print(f"tiers: {cloud.name} done", file=sys.stderr, flush=True)
    means, chosen, tier = choose(scores, cands)
    return {"per_cloud": scores, "mean": means, "chosen": chosen, "params": tier}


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
