"""Choose the fast weights' inference ``patch_support`` on the validation shapes (prints mean
validation CND per candidate; the weights are the same, only the neighbour ranks of a patch change).

    python benchmarks/select_patch_support.py [--weights PATH] [--supports 700,500,400,300] [--queries 1000]
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "meshes"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default=None)
    ap.add_argument("--supports", default="700,500,400,300")
    ap.add_argument("--queries", type=int, default=1000)
    a = ap.parse_args()

    import numpy as np

    from models.cmgnet.data import load_sources
    from models.cmgnet.evaluate import query_indices
    from models.cmgnet.inference import predict_cloud
    from models.cmgnet.network import CMGNet
    from models.cmgnet.weights import load_weights, shipped_weights
    from stages.score import rms, unoriented_angles_deg

    model, _ = load_weights(a.weights or shipped_weights("fast"))
    specs = ["builtin:star"] + ([str(SHARED / "spot.obj")] if SHARED.exists() else [])
    val = load_sources(specs, 100_000, (0.0, 0.00125, 0.006, 0.012), seed=200)  # eval_normals' validation clouds
    for support in (int(s) for s in a.supports.split(",")):
        m = CMGNet(dataclasses.replace(model.cfg, patch_support=support)).eval()
        m.load_state_dict(model.state_dict())
        per = {}
        for c in val:
            q = query_indices(c, a.queries, 0)
            per.setdefault(c.noise, []).append(rms(unoriented_angles_deg(predict_cloud(m, c.points, q, 64, progress=False),
                                                                         c.cnd[q])))
        means = {k: float(np.mean(v)) for k, v in per.items()}
        print(f"patch_support {support}: " + " ".join(f"σ={k:g} {v:.2f}" for k, v in means.items())
              + f"  mean {np.mean(list(means.values())):.3f}")


if __name__ == "__main__":
    main()
