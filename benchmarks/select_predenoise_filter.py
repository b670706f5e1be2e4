"""Choose the normal filter CMG-Net applies after its pre-denoising pass
(``inference.pre_denoise.normal_filter``) on the validation shapes.

The pass lowers a cloud's noise ratio, so the filter's noise gates, chosen on clouds that were not moved,
would give a moved cloud a weaker tier. Clouds: the validation shapes (``heldout.val_specs``) and the
seed-99 procedural CAD parts at ``--points`` points and each σ of ``--noise`` that the weights' pass
reaches (by its gate). Each is moved by the pass, the network (default inference, no filter) runs at the
``--queries`` query points and their ``max(KS)`` nearest neighbours, and every candidate filter (k, range
angle, one pass) is applied at the queries; scored by CND and RMSE (RMS angle to the CND target and to the
annotated normal). Rule: the lowest mean CND with no cloud worse in CND than under the filter the gates give
it by more than 0.5°, and mean RMSE no higher than under it.

    python benchmarks/select_predenoise_filter.py [--points 100000] [--noise 0.006,0.012] [--queries 500]
        [--weights W.pt] [--update-metadata]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from heldout import VAL_SEED, cad_specs, val_specs

QUERY_SEED = 7
WORSE_DEG = 0.5
KS = (16, 32, 48, 64)
ANGLES = (30.0, 45.0, 60.0)


def moved_cloud(est, cloud, queries: int) -> dict | None:
    """The network's view of one validation cloud after the pass (None: the pass does not reach it)."""
    from cmgpipe.app.evaluate import query_indices
    from cmgpipe.geometry.normal_filter import query_rings
    from cmgpipe.models.cmgnet.predenoise import pre_denoise

    pts = np.asarray(cloud.points, np.float32)
    setting = est.pre_denoise_settings(pts, {}, est.noise_gauge(pts))
    if not setting:
        return None
    pts = pre_denoise(pts, **setting).astype(np.float32)
    q = query_indices(cloud, queries, QUERY_SEED)
    rings, tables = query_rings(pts, q, max(KS), 1)
    n = np.zeros((len(pts), 3), np.float32)
    n[rings[-1]] = replace(est, pre_denoise=False, normal_filter=False).estimate(pts, rings[-1])
    gated = est.filter_settings(pts)  # what the noise gates alone would give the moved points
    return dict(pts=pts, n=n, q=q, nb=tables[0], ann=cloud.annotated[q], cnd=cloud.cnd[q], gated=gated)


def scores(c: dict, k: int, angle: float) -> tuple:
    """(RMSE, CND) at the queries of one moved cloud under one filter (k 0: none)."""
    from cmgpipe.geometry.metrics import rms, unoriented_angles_deg
    from cmgpipe.geometry.normal_filter import filter_pass

    n = c["n"][c["q"]] if k < 2 else filter_pass(c["pts"], c["n"], c["q"], c["nb"][:, :k], angle)
    return rms(unoriented_angles_deg(n, c["ann"])), rms(unoriented_angles_deg(n, c["cnd"]))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--noise", default="0.006,0.012")
    ap.add_argument("--queries", type=int, default=500)
    ap.add_argument("--weights", help="CMG-Net weights (default: the shipped entry)")
    ap.add_argument("--update-metadata", action="store_true", help="write the choice into the weights")
    a = ap.parse_args()

    from cmgpipe.models.cmgnet.data import load_sources
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.models.cmgnet.weights import shipped_weights

    weights = a.weights or str(shipped_weights("fast"))
    est = CMGNetEstimator(weights=weights, device="cpu")
    noise = tuple(float(x) for x in a.noise.split(","))
    clouds = load_sources(val_specs() + cad_specs(2), a.points, noise, seed=VAL_SEED)
    moved = {c.name: m for c in clouds if (m := moved_cloud(est, c, a.queries)) is not None}
    if not moved:
        sys.exit("error: the weights' pre-denoising pass reaches none of the validation clouds")
    base = {
        name: scores(m, int(m["gated"].get("k", 0)), float(m["gated"].get("angle_deg", 0)))
        for name, m in moved.items()
    }
    cands = {f"k={k} θ₀={ang:g}": (k, ang) for k, ang in itertools.product(KS, ANGLES)}
    rows = {label: {name: scores(m, *ka) for name, m in moved.items()} for label, ka in cands.items()}

    def mean(v, i):
        return float(np.mean([x[i] for x in v.values()]))

    ok = {
        label: v
        for label, v in rows.items()
        if max(v[n][1] - base[n][1] for n in base) <= WORSE_DEG and mean(v, 0) <= mean(base, 0)
    }
    chosen = min(ok, key=lambda label: mean(ok[label], 1)) if ok else None
    print("| filter | mean RMSE | mean CND | worst CND change | " + " | ".join(moved) + " (CND) |")
    print("|---|---|---|---|" + "---|" * len(moved))
    for label, v in {"as gated": base, **rows}.items():
        worst = max(v[n][1] - base[n][1] for n in base)
        cells = " | ".join(f"{v[n][1]:.2f}" for n in moved)
        print(f"| {label} | {mean(v, 0):.3f} | {mean(v, 1):.3f} | {worst:+.2f} | {cells} |")
    print(f"\nchosen: {chosen or 'none (the gated filter stays)'}")
    if a.update_metadata:
        update_metadata(weights, cands.get(chosen), base, rows.get(chosen), " ".join(sys.argv[1:]))


def update_metadata(weights, chosen, base: dict, row, args: str) -> None:
    """Write the chosen filter into the weights' ``inference.pre_denoise.normal_filter`` (none: removed)."""
    path = Path(weights).with_suffix(".json")
    m = json.loads(path.read_text())
    pd = m.get("inference", {}).get("pre_denoise")
    if pd is None:
        sys.exit("error: the weights name no pre-denoising pass")
    pd.pop("normal_filter", None)
    if chosen is not None:

        def table(v):
            return {n: {"rmse": round(r, 2), "cnd": round(c, 2)} for n, (r, c) in v.items()}

        pd["normal_filter"] = {
            "k": chosen[0],
            "angle_deg": chosen[1],
            "iterations": 1,
            "selected_by": f"python benchmarks/select_predenoise_filter.py {args}".strip(),
            "rule": f"lowest mean validation CND over the moved clouds, no cloud worse in CND than under the "
            f"gated filter by > {WORSE_DEG} deg, mean RMSE no higher",
            "validation": {"as_gated": table(base), "chosen": table(row)},
        }
    path.write_text(json.dumps(m, indent=2))


if __name__ == "__main__":
    main()
