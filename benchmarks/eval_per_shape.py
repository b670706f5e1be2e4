"""Per-shape CND of the shipped CMG-Net weights against PCA (k = 128, 256) at the high noise levels
(prints one line per held-out cloud): where does the network lose?

    python benchmarks/eval_per_shape.py [--weights PATH] [--queries 500] [--noise 0.006,0.012]
"""

from __future__ import annotations

import argparse

from heldout import TEST_SEED, test_specs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default=None)
    ap.add_argument("--queries", type=int, default=500)
    ap.add_argument("--noise", default="0.006,0.012")
    a = ap.parse_args()

    from cmgpipe.app.evaluate import score_estimator
    from cmgpipe.models.cmgnet.data import load_sources
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.models.pca import PCAEstimator

    noise = tuple(float(x) for x in a.noise.split(","))
    clouds = load_sources(test_specs(), 100_000, noise, seed=TEST_SEED)  # the clouds eval_normals.py scores
    ests = {
        "pca k=256": PCAEstimator(k=256),
        "pca k=128": PCAEstimator(k=128),
        "cmgnet": CMGNetEstimator(weights=a.weights, device="cpu"),
    }
    print("cloud".ljust(22) + "".join(n.rjust(12) for n in ests) + "   (CND, degrees)")
    for c in clouds:
        vals = [score_estimator(e, [c], a.queries)[c.noise]["cnd"] for e in ests.values()]
        print(c.name.ljust(22) + "".join(f"{v:12.2f}" for v in vals))


if __name__ == "__main__":
    main()
