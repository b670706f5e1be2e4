"""Choose the fast weights' inference ``patch_support`` on the validation shapes (prints mean
validation CND per candidate; the weights are the same, only the neighbour ranks of a patch change).

    python benchmarks/select_patch_support.py [--weights PATH] [--supports 700,500,400,300] [--queries 1000]
"""
from __future__ import annotations

import argparse
import dataclasses

from heldout import VAL_SEED, val_specs


class _Model:
    """A loaded network as an estimator (what ``score_estimator`` calls)."""

    def __init__(self, model):
        self.model = model

    def estimate(self, points, query):
        from models.cmgnet.inference import predict_cloud

        return predict_cloud(self.model, points, query, 64, progress=False)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default=None)
    ap.add_argument("--supports", default="700,500,400,300")
    ap.add_argument("--queries", type=int, default=1000)
    a = ap.parse_args()

    import numpy as np

    from models.cmgnet.data import load_sources
    from models.cmgnet.evaluate import score_estimator
    from models.cmgnet.network import CMGNet
    from models.cmgnet.weights import load_weights, shipped_weights

    model, _ = load_weights(a.weights or shipped_weights("fast"))
    val = load_sources(val_specs(), 100_000, (0.0, 0.00125, 0.006, 0.012), seed=VAL_SEED)  # eval_normals' clouds
    for support in (int(s) for s in a.supports.split(",")):
        m = CMGNet(dataclasses.replace(model.cfg, patch_support=support)).eval()
        m.load_state_dict(model.state_dict())
        means = {k: v["cnd"] for k, v in score_estimator(_Model(m), val, a.queries).items()}
        print(f"patch_support {support}: " + " ".join(f"σ={k:g} {v:.2f}" for k, v in means.items())
              + f"  mean {np.mean(list(means.values())):.3f}")


if __name__ == "__main__":
    main()
