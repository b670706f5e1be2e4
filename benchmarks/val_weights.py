"""Weights entries side by side on the validation shapes (never the test shapes): CND per sampling density
and noise level, one view, the entry's own patch support (widened where its support rule says so), the
same query points for every entry. What "ship when validation improves" is decided on.

    python benchmarks/val_weights.py --weights OLD.pt,NEW.pt [--points 100000,20000] [--queries 1000]
    python benchmarks/val_weights.py --weights models/cmgnet/weights/cmgnet_fast.pt,runs/r/w.pt --json
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from heldout import VAL_SEED, val_specs

NOISE = (0.0, 0.00125, 0.006, 0.012)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", required=True, help="comma-separated weights files")
    ap.add_argument("--points", default="100000,20000", help="points per validation shape, one or several")
    ap.add_argument("--queries", type=int, default=1000)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    from cmgpipe.core.registry import ESTIMATORS
    from cmgpipe.geometry.metrics import rms, unoriented_angles_deg
    from cmgpipe.models.cmgnet.data import load_sources

    weights = [w for w in a.weights.split(",") if w]
    cells = {w: {} for w in weights}
    for n in (int(x) for x in a.points.split(",")):
        for c in load_sources(val_specs(), n, NOISE, seed=VAL_SEED):
            rng = np.random.default_rng([7, len(c.points)])
            q = np.sort(rng.choice(len(c.points), min(a.queries, len(c.points)), replace=False))
            for w in weights:
                est = ESTIMATORS.build("cmgnet", {"device": "cpu", "weights": w, "views": 1})
                err = rms(unoriented_angles_deg(est.estimate(c.points, q), c.cnd[q]))
                cells[w].setdefault(f"{n}@{c.noise:g}", []).append(err)
    table = {w: {k: float(np.mean(v)) for k, v in sorted(cells[w].items())} for w in weights}
    for row in table.values():
        row["mean"] = float(np.mean(list(row.values())))
    if a.json:
        print(json.dumps(table))
        return
    keys = list(next(iter(table.values())))
    print("| weights | " + " | ".join(keys) + " |\n|---|" + "---|" * len(keys))
    for w, row in table.items():
        print(f"| {w} | " + " | ".join(f"{row[k]:.2f}" for k in keys) + " |")


if __name__ == "__main__":
    main()
