"""Choose the fast weights' inference ``patch_support`` and test-time ``views`` on the validation
shapes (prints mean validation RMSE and CND per candidate; the weights are the same, only which
neighbours form a patch and how many subsamplings are averaged change).

    python benchmarks/select_patch_support.py [--weights PATH] [--supports 700,500,400,300]
        [--views 1] [--queries 1000]
"""

from __future__ import annotations

import argparse

from heldout import VAL_SEED, val_specs


class _Model:
    """A loaded network as an estimator (what ``score_estimator`` calls)."""

    def __init__(self, model, views):
        self.model, self.views = model, views

    def estimate(self, points, query):
        from cmgpipe.models.cmgnet.inference import predict_cloud

        return predict_cloud(self.model, points, query, 64, progress=False, views=self.views)


def _ints(text):
    return [int(s) for s in text.split(",")]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default=None)
    ap.add_argument("--supports", default="700,500,400,300")
    ap.add_argument("--views", default="1")
    ap.add_argument("--queries", type=int, default=1000)
    a = ap.parse_args()

    import numpy as np

    from cmgpipe.app.evaluate import score_estimator
    from cmgpipe.models.cmgnet.data import load_sources
    from cmgpipe.models.cmgnet.network import with_patch_support
    from cmgpipe.models.cmgnet.weights import load_weights, shipped_weights

    model, _ = load_weights(a.weights or shipped_weights("fast"))
    val = load_sources(
        val_specs(), 100_000, (0.0, 0.00125, 0.006, 0.012), seed=VAL_SEED
    )  # eval_normals' clouds
    best = None
    for support in _ints(a.supports):
        m = with_patch_support(model, support).eval()
        for views in _ints(a.views):
            res = score_estimator(_Model(m, views), val, a.queries)
            cnd = float(np.mean([v["cnd"] for v in res.values()]))
            print(
                f"patch_support {support} views {views}: "
                + " ".join(f"σ={k:g} {v['rmse']:.2f}/{v['cnd']:.2f}" for k, v in res.items())
                + f"  mean RMSE {np.mean([v['rmse'] for v in res.values()]):.3f} CND {cnd:.3f}",
                flush=True,
            )
            best = min(best or (cnd, support, views), (cnd, support, views))
    print(
        f"lowest mean validation CND: patch_support {best[1]} views {best[2]} "
        f"({best[0]:.3f}; RMSE/CND per level)"
    )


if __name__ == "__main__":
    main()
