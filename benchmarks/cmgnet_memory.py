"""Peak memory of CMG-Net inference on a large cloud (prints figures; ``--json`` one object).

Builds a ``--points`` cloud (default 1M, a noisy built-in shape), then runs the shipped ``fast``
weights through ``--chunks`` chunks of queries, as the estimator does, and reports the process's
peak resident memory before and after. Chunking bounds memory by the chunk, not by the cloud, so
the figure barely changes with more chunks; the full cloud costs only time (see cmgnet_speed.py).

    python benchmarks/cmgnet_memory.py [--points 1000000] [--chunks 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import resource
import time


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--chunks", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    import numpy as np

    from cmgpipe.core.data import State
    from cmgpipe.models.cmgnet.estimator import auto_batch_size
    from cmgpipe.models.cmgnet.inference import predict_cloud
    from cmgpipe.models.cmgnet.patches import PatchIndex
    from cmgpipe.models.cmgnet.weights import load_weights, shipped_weights
    from cmgpipe.stages.corrupt import Corrupt
    from cmgpipe.stages.load import LoadShape

    model, _ = load_weights(shipped_weights("fast"))
    s = Corrupt(noise=0.006).apply(LoadShape("fandisk", a.points).apply(State(seed=0)))
    pts = s.cloud.points
    res = {"points": len(pts), "cloud_mb": pts.nbytes / 2**20, "rss_after_cloud_mb": peak_rss_mb()}
    t = time.perf_counter()
    index = PatchIndex(pts)
    res["kdtree_seconds"] = time.perf_counter() - t
    chunk = 8192
    q = np.random.default_rng(0).choice(len(pts), size=min(len(pts), a.chunks * chunk), replace=False)
    t = time.perf_counter()
    predict_cloud(model, pts, q, auto_batch_size(model.cfg), chunk=chunk, progress=False, index=index)
    res.update({"queries": len(q), "seconds": time.perf_counter() - t, "peak_rss_mb": peak_rss_mb()})
    if a.json:
        print(json.dumps(res))
    else:
        print("\n".join(f"{k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}" for k, v in res.items()))


if __name__ == "__main__":
    main()
