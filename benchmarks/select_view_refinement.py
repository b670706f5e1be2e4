"""Choose the adaptive-views threshold ``refine_deg`` on the validation shapes.

Every view is run once per validation query (``predict_views``); each candidate threshold then
combines them exactly as ``predict_cloud`` would (``combine_views``): the first two views
everywhere, the rest only where those two disagree by at least the threshold. Prints mean
validation RMSE / CND and the network passes per point. Rule (``--update-metadata`` records it):
the threshold with the fewest passes whose mean validation CND is within ``--tolerance`` of running
every view everywhere.

    python benchmarks/select_view_refinement.py [--weights PATH] [--views V]
        [--thresholds 0,1,2,3,4,6,8,12] [--queries 1000] [--tolerance 0.05] [--update-metadata]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from heldout import VAL_SEED, val_specs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default=None)
    ap.add_argument("--views", type=int, default=None, help="default: the weights' inference.views")
    ap.add_argument("--thresholds", default="0,1,2,3,4,6,8,12")
    ap.add_argument("--queries", type=int, default=1000)
    ap.add_argument("--tolerance", type=float, default=0.05, help="degrees of mean validation CND")
    ap.add_argument("--update-metadata", action="store_true")
    a = ap.parse_args()

    import numpy as np
    import torch

    from cmgpipe.app.evaluate import query_indices, summarise
    from cmgpipe.geometry.metrics import unoriented_angles_deg
    from cmgpipe.models.cmgnet.data import load_sources
    from cmgpipe.models.cmgnet.inference import combine_views, predict_views
    from cmgpipe.models.cmgnet.weights import default_views, load_weights, shipped_weights

    weights = a.weights or str(shipped_weights("fast"))
    model, meta = load_weights(weights)
    views = a.views or default_views(meta)
    if views < 3:
        sys.exit(f"select_view_refinement: needs at least 3 views, got {views}")
    val = load_sources(
        val_specs(), 100_000, (0.0, 0.00125, 0.006, 0.012), seed=VAL_SEED
    )  # eval_normals' clouds
    runs = []
    for c in val:
        q = query_indices(c, a.queries, 0)  # score_estimator's queries
        runs.append((c, q, predict_views(model, c.points, q, views, 64)))
        print(f"  {c.name}: {views} views at {len(q)} queries", file=sys.stderr, flush=True)

    def score(refine):
        per, used = {}, []
        for c, q, preds in runs:
            acc, rows = combine_views(preds, refine)
            n = torch.nn.functional.normalize(acc, dim=-1).numpy()
            per.setdefault(c.noise, []).append(
                (unoriented_angles_deg(n, c.annotated[q]), unoriented_angles_deg(n, c.cnd[q]))
            )
            used.append(rows.float().mean().item())
        res = summarise(dict(sorted(per.items())))
        passes = 2 + (views - 2) * float(np.mean(used))
        return res, passes, float(np.mean([v["cnd"] for v in res.values()]))

    rows = [(None, *score(None))] + [(float(t), *score(float(t))) for t in a.thresholds.split(",")]
    full = rows[0][3]
    for t, res, passes, cnd in rows:
        name = "all views" if t is None else f"refine ≥ {t:g}°"
        print(
            f"{name:15s} passes/point {passes:.2f}: "
            + " ".join(f"σ={k:g} {v['rmse']:.2f}/{v['cnd']:.2f}" for k, v in res.items())
            + f"  mean RMSE {np.mean([v['rmse'] for v in res.values()]):.3f} CND {cnd:.3f}",
            flush=True,
        )
    ok = [r for r in rows[1:] if r[3] <= full + a.tolerance]
    best = min(ok, key=lambda r: (r[2], -r[0])) if ok else rows[0]
    label = "all views" if best[0] is None else f"refine_deg {best[0]:g}"
    print(
        f"chosen: {label} ({best[2]:.2f} passes per point, mean validation CND {best[3]:.3f} vs {full:.3f} "
        f"with every view; rule: fewest passes within {a.tolerance:g}° of every view)"
    )
    if a.update_metadata and best[0] is not None:
        meta_path = Path(weights).with_suffix(".json")
        meta = json.loads(meta_path.read_text())
        meta.setdefault("inference", {}).update(
            {
                "refine_deg": best[0],
                "refine_passes_per_point_val": round(best[2], 3),
                "refine_chosen_by": "python benchmarks/select_view_refinement.py " + " ".join(sys.argv[1:]),
                "refine_rule": f"fewest passes per point within {a.tolerance:g} degree of the mean "
                f"validation CND "
                f"of every view on every point",
            }
        )
        meta_path.write_text(json.dumps(meta, indent=2))


if __name__ == "__main__":
    main()
