"""Weights entries side by side on the validation shapes (never the test shapes): CND per sampling density
and noise level, one view, no normal filter, the entry's own patch support (widened where its support rule
says so), the same query points for every entry. What "ship when validation improves" is decided on.
``--scans`` adds the validation shapes as simulated multi-view laser scans (``scan:`` sources,
columns ``scan_N@σ``).

    python benchmarks/val_weights.py --weights OLD.pt,NEW.pt [--points 100000,20000] [--queries 1000]
    [--scans] [--sources procedural:cad:2:99]
    python benchmarks/val_weights.py --weights models/cmgnet/weights/cmgnet_fast.pt,runs/r/w.pt --json

Besides the columns: ``mean@σ``, the mean over one noise level's columns, and ``mean``, over every column.

``--sources`` scores other held-out sources instead of the validation shapes (``procedural:cad:2:99``:
the two procedural CAD parts of seed 99 that the ``select_*`` scripts validate on; no weights were
trained on them).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
from heldout import VAL_SEED, val_specs

NOISE = (0.0, 0.00125, 0.006, 0.012)
QUERY_SEED = 7  # the query points (``evaluate.query_indices``), the same for every entry


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", required=True, help="comma-separated weights files")
    ap.add_argument("--points", default="100000,20000", help="points per validation shape, one or several")
    ap.add_argument("--queries", type=int, default=1000)
    ap.add_argument(
        "--scans", action="store_true", help="also score simulated scans of the validation shapes"
    )
    ap.add_argument("--sources", help="comma-separated sources instead of the validation shapes")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    from cmgpipe.app.evaluate import score_estimator
    from cmgpipe.core.registry import ESTIMATORS
    from cmgpipe.models.cmgnet.data import load_sources

    weights = [w for w in a.weights.split(",") if w]
    # the network alone: views and the normal filter are inference settings an entry inherits from its init
    net = {"device": "cpu", "views": 1, "normal_filter": False}
    estimators = {w: ESTIMATORS.build("cmgnet", {**net, "weights": w}) for w in weights}
    table = {w: {} for w in weights}
    specs = a.sources.split(",") if a.sources else val_specs()
    kinds = [("", specs)] + ([("scan_", [f"scan:{v}" for v in specs])] if a.scans else [])
    for kind, specs in kinds:
        for n in (int(x) for x in a.points.split(",")):
            clouds = load_sources(specs, n, NOISE, seed=VAL_SEED)
            for w, est in estimators.items():
                scores = score_estimator(est, clouds, a.queries, seed=QUERY_SEED)
                table[w].update({f"{kind}{n}@{s:g}": v["cnd"] for s, v in scores.items()})
    for row in table.values():
        columns, by_noise = list(row.values()), {}
        for key, v in row.items():  # "scan_20000@0.006" → σ 0.006
            by_noise.setdefault(key.split("@")[1], []).append(v)
        row.update({f"mean@{s}": float(np.mean(v)) for s, v in by_noise.items()})
        row["mean"] = float(np.mean(columns))
    if a.json:
        print(json.dumps(table))
        return
    keys = list(next(iter(table.values())))
    print("| weights | " + " | ".join(keys) + " |\n|---|" + "---|" * len(keys))
    for w, row in table.items():
        print(f"| {w} | " + " | ".join(f"{row[k]:.2f}" for k in keys) + " |")


if __name__ == "__main__":
    from cmgpipe.core.errors import CmgpipeError

    try:
        main()
    except CmgpipeError as e:  # a bad --weights entry: one line, exit 2
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
