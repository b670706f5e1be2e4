"""Paper-style table of the shipped CMG-Net weights against PCA (validated k) and jet on held-out
shapes (prints markdown; ``--json`` for the raw result; ``--update-metadata`` writes it into the
weights' JSON metadata: ``evaluation`` for seed 0, ``evaluation_seedN`` for another draw).

    python benchmarks/eval_normals.py [--weights PATH] [--queries 2000] [--points 100000] [--views 1,4]
    [--seed 0] [--noise 0,0.00125,0.006,0.012] [--density stripes,gradient] [--no-filter-row]

Columns: PCPNet's four noise levels (``--noise``), then the noise-free density variants (``--density``;
``""``: none).

The CMG-Net row "default" uses the weights' own inference settings (test-time views, adaptive
``refine_deg``, the normal filter where the cloud's noise ratio reaches its gate; with query points the
network also runs on the neighbours the filter reads, up to k times the network time of the filter-free
row). ``--views``: one more row per view count, every view on every point, otherwise the default.
``--no-filter-row``: one more row, the default without its normal filter.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from heldout import test_specs, val_specs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default=None)
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--queries", type=int, default=2000)
    ap.add_argument("--views", default=None, help="comma-separated view counts, one cmgnet row each")
    ap.add_argument(
        "--seed", type=int, default=0, help="another noise draw and query sample (0: the documented one)"
    )
    ap.add_argument(
        "--noise", default="0,0.00125,0.006,0.012", help="comma-separated noise levels (σ × diagonal)"
    )
    ap.add_argument(
        "--density", default="stripes,gradient", help="comma-separated density variants, one column each"
    )
    ap.add_argument(
        "--no-filter-row",
        action="store_true",
        help="one more cmgnet row: the default without its normal filter",
    )
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--update-metadata", action="store_true")
    a = ap.parse_args()

    from cmgpipe.app.evaluate import evaluate, markdown_table
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.models.cmgnet.predenoise import entry_filter, entry_setting
    from cmgpipe.models.cmgnet.weights import (
        default_normal_filter,
        default_refine_deg,
        default_views,
        load_weights,
        shipped_weights,
    )
    from cmgpipe.models.jet import JetEstimator

    weights = a.weights or str(shipped_weights("fast"))
    meta = load_weights(weights)[1]
    views, refine = default_views(meta), default_refine_deg(meta)
    label = f"{views} view{'s' if views > 1 else ''}"
    if refine is not None and views > 2:
        label += f", refine ≥ {refine:g}°"
    smooth = default_normal_filter(meta)
    if smooth:
        label += f", normal filter k={smooth['k']} where noise ratio ≥ {smooth.get('skip_below', 0):g}"
        for t in smooth.get("tiers", []):
            label += f", k={t['k']}×{t['iterations']} where ≥ {t.get('skip_below', 0):g}"
    pre = entry_setting(meta)
    if pre:
        label += f", points pre-denoised where ≥ {pre.get('gate', 0):g}"
        after = entry_filter(meta)
        if after:
            label += f" (then filter k={after['k']} θ₀={after['angle_deg']:g}°)"
    est = {
        "jet (k=64)": JetEstimator(k=64),
        f"cmgnet fast, default ({label})": CMGNetEstimator(weights=weights, device="cpu"),
    }
    if a.no_filter_row and smooth:
        est["cmgnet fast, default without the normal filter"] = CMGNetEstimator(
            weights=weights, device="cpu", normal_filter=False
        )
    for v in [int(x) for x in a.views.split(",")] if a.views else []:
        est[f"cmgnet fast, {v} view{'s' if v > 1 else ''}"] = CMGNetEstimator(
            weights=weights, device="cpu", views=v, refine_deg=0.0
        )
    density = [d for d in a.density.split(",") if d]
    noise = tuple(float(x) for x in a.noise.split(",") if x)
    res = evaluate(
        test_specs(),
        val_specs(),
        est,
        points=a.points,
        queries=a.queries,
        seed=a.seed,
        noise_levels=noise,
        density=density,
    )
    res["weights"] = weights
    if a.json:
        print(json.dumps(res))
    else:
        print(markdown_table(res))
        print(f"test shapes: {', '.join(res['test_clouds'])}; validation: {', '.join(res['val_clouds'])}")
    if a.update_metadata:
        meta_path = Path(weights).with_suffix(".json")
        meta = json.loads(meta_path.read_text())
        key = "evaluation" if a.seed == 0 else f"evaluation_seed{a.seed}"  # each noise draw its own table
        meta[key] = {
            **res,
            "markdown": markdown_table(res),
            "command": "python benchmarks/eval_normals.py " + " ".join(sys.argv[1:]),
        }
        meta_path.write_text(json.dumps(meta, indent=2))


if __name__ == "__main__":
    main()
