"""Choose whether CMG-Net's patches keep to their own sheet along the neighbour graph (geodesic patches,
``models/cmgnet/geodesic.py``), on validation clouds only (prints a table; ``--json``).

Clouds: the validation shapes (``heldout.val_specs``) and 2 procedural CAD parts (seed 99, none
trained on), each plain and as a simulated 6-scanner scan, at each of ``--points`` and PCPNet's noise
levels; the same 1000 query points for every candidate; one view; the weights' own patch support.
Candidates: graph degrees (``--degrees``; 0 = Euclidean patches). Rule: the lowest mean CND among
candidates no cloud of which is worse than Euclidean patches by more than ``--tolerance`` (0.5°); 0
unless one beats it. ``--update-metadata`` writes the choice into the weights' ``inference.geodesic``.

    python benchmarks/select_geodesic.py [--points 100000,20000] [--degrees 0,10] [--update-metadata]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from heldout import VAL_SEED, val_specs

NOISE = (0.0, 0.00125, 0.006, 0.012)
QUERY_SEED = 7


def specs() -> list:
    base = val_specs() + ["procedural:cad:2:99"]
    return base + [f"scan:{s}" for s in base]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default=None)
    ap.add_argument("--points", default="100000,20000")
    ap.add_argument("--degrees", default="0,10")
    ap.add_argument("--queries", type=int, default=1000)
    ap.add_argument("--tolerance", type=float, default=0.5)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--update-metadata", action="store_true")
    a = ap.parse_args()

    from cmgpipe.app.evaluate import query_indices
    from cmgpipe.geometry.metrics import rms, unoriented_angles_deg
    from cmgpipe.models.cmgnet.data import load_sources
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.models.cmgnet.weights import shipped_weights

    weights = a.weights or str(shipped_weights("fast"))
    degrees = [int(x) for x in a.degrees.split(",")]
    if 0 not in degrees:
        degrees = [0] + degrees
    table = {}
    for n in (int(x) for x in a.points.split(",")):
        for c in load_sources(specs(), n, NOISE, seed=VAL_SEED):
            q = query_indices(c, a.queries, QUERY_SEED)
            name = f"{n}:{c.name}"
            table[name] = {
                d: float(
                    rms(
                        unoriented_angles_deg(
                            CMGNetEstimator(weights=weights, device="cpu", views=1, geodesic=d).estimate(
                                c.points, q
                            ),
                            c.cnd[q],
                        )
                    )
                )
                for d in degrees
            }
            print(
                name,
                " ".join(f"{d}: {v:.2f}" for d, v in table[name].items()),
                file=sys.stderr,
                flush=True,
            )
    mean = {d: float(np.mean([row[d] for row in table.values()])) for d in degrees}
    worst = {d: float(max(row[d] - row[0] for row in table.values())) for d in degrees}
    ok = [d for d in degrees if worst[d] <= a.tolerance]
    chosen = min(ok, key=lambda d: (mean[d], d))
    result = {"clouds": table, "mean_cnd": mean, "worst_increase": worst, "chosen": chosen}
    if a.json:
        print(json.dumps(result))
    else:
        print("| cloud | " + " | ".join(f"degree {d}" for d in degrees) + " |\n|---|" + "---|" * len(degrees))
        for name, row in table.items():
            print(f"| {name} | " + " | ".join(f"{row[d]:.2f}" for d in degrees) + " |")
        print("| **mean** | " + " | ".join(f"{mean[d]:.3f}" for d in degrees) + " |")
        print("| worst increase | " + " | ".join(f"{worst[d]:+.2f}" for d in degrees) + " |")
        print(f"chosen: degree {chosen}")
    if a.update_metadata:
        path = Path(weights).with_suffix(".json")
        meta = json.loads(path.read_text())
        meta.setdefault("inference", {})["geodesic"] = {
            "degree": chosen,
            "selected_by": "python benchmarks/select_geodesic.py " + " ".join(sys.argv[1:]),
            "rule": "lowest mean validation CND, no cloud worse than Euclidean patches by > "
            f"{a.tolerance} deg",
            "validation": {"mean_cnd": mean, "worst_increase": worst},
        }
        path.write_text(json.dumps(meta, indent=2))


if __name__ == "__main__":
    main()
