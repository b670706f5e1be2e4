"""What geodesic patches cost (prints figures; ``--json``): CMG-Net with the weights' default settings on the
same query points of one cloud, once with Euclidean patches and once with the weights' geodesic degree,
in one run: seconds, CND, and the fraction of patches the sheet test changed.

Clouds: ``fandisk`` (noisy fandisk, 100k points, σ = 0.006) or ``rocker-arm`` (a 6-scanner simulated
scan of ../shared's rocker-arm, ~15k points, range noise 0.006, as in ``orientation.py``; thin walls).

    python benchmarks/geodesic_cost.py [--cloud fandisk|rocker-arm] [--queries 10000] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def cloud(name: str):
    """((N, 3) points, (N, 3) reference normals)."""
    if name == "fandisk":
        from cmgnet_speed import noisy_fandisk

        return noisy_fandisk(100_000)
    import orientation

    from cmgpipe.geometry.closest import closest_on_mesh

    for scan, c, mesh in orientation.scans(30_000, 0.006):
        if scan == name:
            return c.points, closest_on_mesh(mesh, c.points)[1]
    raise SystemExit(f"geodesic_cost: no cloud {name!r} (../shared missing?)")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cloud", default="fandisk")
    ap.add_argument("--queries", type=int, default=10_000)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    from cmgpipe.geometry.metrics import rms, unoriented_angles_deg
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.models.cmgnet.weights import default_geodesic

    pts, ref = cloud(a.cloud)
    q = np.sort(np.random.default_rng(0).choice(len(pts), min(a.queries, len(pts)), replace=False))
    degree = default_geodesic(CMGNetEstimator().load()[1]) or 10
    res = {"cloud": a.cloud, "points": len(pts), "queries": len(q), "degree": degree}
    rows = {}
    for label, d in (("euclidean", 0), ("geodesic", degree)):
        est = CMGNetEstimator(device="cpu", geodesic=d)
        index = est.patch_index(pts)
        t = time.perf_counter()
        n = est.estimate(pts, q, index=index)
        res[f"{label}_seconds"] = time.perf_counter() - t
        res[f"{label}_cnd_deg"] = float(rms(unoriented_angles_deg(n, ref[q])))
        rows[label] = index.neighbors(q, est.support())
    res["patches_changed"] = float(np.mean((rows["euclidean"] != rows["geodesic"]).any(axis=1)))
    res["seconds_ratio"] = res["geodesic_seconds"] / res["euclidean_seconds"]
    if a.json:
        print(json.dumps(res))
        return
    for k, v in res.items():
        print(f"{k}: {round(v, 4) if isinstance(v, float) else v}")


if __name__ == "__main__":
    main()
