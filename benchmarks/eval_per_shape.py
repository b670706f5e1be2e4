"""Per-shape CND of the shipped CMG-Net weights against PCA (k = 128, 256) at the high noise levels
(prints one line per held-out cloud): where does the network lose?

    python benchmarks/eval_per_shape.py [--weights PATH] [--queries 500] [--noise 0.006,0.012]
"""
from __future__ import annotations

import argparse
from pathlib import Path

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "meshes"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default=None)
    ap.add_argument("--queries", type=int, default=500)
    ap.add_argument("--noise", default="0.006,0.012")
    a = ap.parse_args()

    from models.cmgnet.data import load_sources
    from models.cmgnet.estimator import CMGNetEstimator
    from models.cmgnet.evaluate import query_indices
    from models.pca import PCAEstimator
    from stages.score import rms, unoriented_angles_deg

    specs = ["builtin:sphere,cylinder,genus2"]
    if SHARED.exists():
        specs += [str(SHARED / "rocker-arm.obj"), str(SHARED / "libigl_fandisk.off")]
    noise = tuple(float(x) for x in a.noise.split(","))
    clouds = load_sources(specs, 100_000, noise, seed=100)  # the clouds eval_normals.py scores
    ests = {"pca k=256": PCAEstimator(k=256), "pca k=128": PCAEstimator(k=128),
            "cmgnet": CMGNetEstimator(weights=a.weights, device="cpu")}
    print("cloud".ljust(22) + "".join(n.rjust(12) for n in ests) + "   (CND, degrees)")
    for c in clouds:
        q = query_indices(c, a.queries, 0)
        vals = [rms(unoriented_angles_deg(e.estimate(c.points, q), c.cnd[q])) for e in ests.values()]
        print(c.name.ljust(22) + "".join(f"{v:12.2f}" for v in vals))


if __name__ == "__main__":
    main()
