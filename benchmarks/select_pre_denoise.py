"""Choose CMG-Net's pre-denoising pass (``models/cmgnet/predenoise.py``) on the validation shapes.

Clouds: the validation shapes (``heldout.val_specs``) and the seed-99 procedural CAD parts (none trained
on) at ``--points`` points and each σ of ``--noise``. Each candidate pass (PCA normals of ``pca_k``
neighbours guiding one bilateral pass over ``k``; ``fit``) runs before the weights' default inference,
which is otherwise unchanged (views, patches, normal filter decided on the moved points); scored by CND at
``--queries`` query points per cloud, against the default without the pass. Rule: the lowest mean CND
with no cloud worse than without the pass by more than 0.5°; the gate is the lowest noise ratio
(``cloud_noise_ratio``, 32 neighbours) among the clouds, rounded down to 0.05, so the pass runs only on
clouds at least as noisy as those it was chosen on.

    python benchmarks/select_pre_denoise.py [--points 100000] [--noise 0.006,0.012] [--queries 500]
        [--candidates '[{"pca_k": 256, "k": 128, "fit": "symmetric"}]'] [--weights W.pt] [--update-metadata]
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
from pathlib import Path

import numpy as np
from heldout import VAL_SEED, cad_specs, val_specs

QUERY_SEED = 7
WORSE_DEG = 0.5
GRID = [
    {"pca_k": pk, "k": 128, "angle_deg": 25.0, "fit": fit}
    for pk, fit in itertools.product((128, 256), ("symmetric", "plane"))
]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--noise", default="0.006,0.012")
    ap.add_argument("--queries", type=int, default=500)
    ap.add_argument("--candidates", help="JSON list of settings (default: GRID)")
    ap.add_argument("--weights", help="CMG-Net weights (default: the shipped entry)")
    ap.add_argument("--update-metadata", action="store_true", help="write the choice into the weights")
    a = ap.parse_args()

    from cmgpipe.app.evaluate import angles_per_cloud
    from cmgpipe.core.registry import ESTIMATORS
    from cmgpipe.geometry.metrics import rms
    from cmgpipe.geometry.neighbours import cloud_noise_ratio
    from cmgpipe.models.cmgnet.data import load_sources
    from cmgpipe.models.cmgnet.weights import shipped_weights

    weights = a.weights or str(shipped_weights("fast"))
    noise = tuple(float(x) for x in a.noise.split(","))
    clouds = load_sources(val_specs() + cad_specs(2), a.points, noise, seed=VAL_SEED)
    ratios = {c.name: cloud_noise_ratio(c.points, 32) for c in clouds}
    cands = json.loads(a.candidates) if a.candidates else GRID

    def scores(pre) -> dict:
        est = ESTIMATORS.build("cmgnet", {"device": "cpu", "weights": weights, "pre_denoise": pre})
        per = angles_per_cloud(est, clouds, a.queries, QUERY_SEED)
        by_level = {s: [c for c in clouds if c.noise == s] for s in per}
        return {c.name: rms(cnd) for s, got in per.items() for c, (_, cnd) in zip(by_level[s], got)}

    base = scores(False)
    rows = {json.dumps(c, sort_keys=True): scores(c) for c in cands}
    ok = {k: v for k, v in rows.items() if max(v[n] - base[n] for n in base) <= WORSE_DEG}
    chosen = min(ok, key=lambda k: np.mean(list(ok[k].values()))) if ok else None
    gate = math.floor(min(ratios.values()) / 0.05) * 0.05
    print("| cloud | noise ratio | without | " + " | ".join(rows) + " |")
    print("|---|---|---|" + "---|" * len(rows))
    for name in base:
        cells = " | ".join(f"{rows[k][name]:.2f}" for k in rows)
        print(f"| {name} | {ratios[name]:.3f} | {base[name]:.2f} | {cells} |")
    means = " | ".join(f"{np.mean(list(v.values())):.3f}" for v in rows.values())
    print(f"| mean | | {np.mean(list(base.values())):.3f} | {means} |")
    print(f"\nchosen: {chosen or 'none'}; gate {gate:.2f}")
    if a.update_metadata:
        update_metadata(weights, chosen, gate, base, rows, " ".join(sys.argv[1:]))


def update_metadata(weights, chosen, gate: float, base: dict, rows: dict, args: str) -> None:
    """Write the chosen pass into the weights' ``inference.pre_denoise`` (none chosen: removed); its
    ``normal_filter`` stays when the pass is the same."""
    from cmgpipe.models.cmgnet.predenoise import check_setting, entry_setting

    path = Path(weights).with_suffix(".json")
    m = json.loads(path.read_text())
    before = entry_setting(m)
    before.pop("gate", None)
    inference = m.setdefault("inference", {})
    old = inference.pop("pre_denoise", None) or {}
    if chosen is not None:
        setting = json.loads(chosen)
        # the filter after the pass was chosen on points this pass moved: it stays only with the same pass
        same = bool(before) and check_setting(before) == check_setting(setting)
        kept = {"normal_filter": old["normal_filter"]} if same and "normal_filter" in old else {}
        if old.get("normal_filter") and not kept:
            print(
                "note: the pass changed; choose its filter again (select_predenoise_filter.py)",
                file=sys.stderr,
            )
        inference["pre_denoise"] = {
            **setting,
            "gate": round(gate, 2),
            "selected_by": f"python benchmarks/select_pre_denoise.py {args}".strip(),
            "rule": f"lowest mean validation CND, no cloud worse by > {WORSE_DEG} deg; gate: the clouds' "
            "lowest noise ratio, rounded down to 0.05",
            "validation_cnd": {"without": base, "chosen": rows[chosen]},
            **kept,
        }
    path.write_text(json.dumps(m, indent=2))


if __name__ == "__main__":
    main()
