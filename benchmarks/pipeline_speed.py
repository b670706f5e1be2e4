"""Seconds per stage on a 100k-point noisy built-in shape (prints figures; not a test).

Targets on the 2-core dev machine: PCA ≤ 0.5 s (and within 10 % of calling Open3D directly, same
run), jet ≤ 3 s, denoise ≤ 5 s, Open3D Poisson depth 8 ≤ 10 s, scoring ≤ 2 s, whole reconstruct
with PCA ≤ 30 s.

    python benchmarks/pipeline_speed.py [--shape fandisk] [--points 100000] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def best_of(fn, repeat=3):
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return min(ts), out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--shape", default="fandisk")
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    import open3d as o3d

    from cmgpipe.app.recipes import reconstruct_pipeline
    from cmgpipe.core.data import State
    from cmgpipe.geometry.metrics import surface_metrics
    from cmgpipe.models.jet import JetEstimator
    from cmgpipe.models.pca import PCAEstimator
    from cmgpipe.models.reconstruct import poisson_open3d
    from cmgpipe.stages.corrupt import Corrupt
    from cmgpipe.stages.denoise import Denoise
    from cmgpipe.stages.load import LoadShape

    s = Corrupt(noise=0.006).apply(LoadShape(a.shape, a.points).apply(State(seed=0)))
    pts = s.cloud.points
    r = {}

    def o3d_direct():
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(32))
        return np.asarray(pc.normals)

    # interleave to share machine noise
    t_direct, _ = best_of(o3d_direct)
    r["pca_s"], normals = best_of(lambda: PCAEstimator(k=32).estimate(pts))
    t_direct2, _ = best_of(o3d_direct)
    r["open3d_direct_pca_s"] = min(t_direct, t_direct2)
    r["pca_overhead_ratio"] = r["pca_s"] / r["open3d_direct_pca_s"]
    r["jet_s"], _ = best_of(lambda: JetEstimator(k=32).estimate(pts), 1)
    st = s.replace(cloud=s.cloud.replace(normals=normals))
    r["denoise_s"], _ = best_of(lambda: Denoise().apply(st), 1)
    from cmgpipe.geometry.closest import reference_normals
    from cmgpipe.models.orient import orient_oracle

    oriented = orient_oracle(normals, reference_normals(s))
    r["poisson_open3d_d8_s"], mesh = best_of(lambda: poisson_open3d(pts, oriented, depth=8), 1)
    r["score_s"], _ = best_of(lambda: surface_metrics(mesh, s.gt_mesh, 100_000), 1)
    t = time.perf_counter()
    _, rep = reconstruct_pipeline(a.shape, points=a.points, noise=0.006).run()
    r["reconstruct_pca_total_s"] = time.perf_counter() - t
    r["reconstruct_stage_s"] = {st.name: round(st.seconds, 3) for st in rep.stages}
    if a.json:
        print(json.dumps(r))
        return
    targets = {
        "pca_s": 0.5,
        "jet_s": 3,
        "denoise_s": 5,
        "poisson_open3d_d8_s": 10,
        "score_s": 2,
        "reconstruct_pca_total_s": 30,
        "pca_overhead_ratio": 1.10,
    }
    print(f"{a.points} points, shape {a.shape}, noise 0.006")
    for k, v in r.items():
        if isinstance(v, dict):
            print(f"  {k}: " + ", ".join(f"{n} {x:.2f}s" for n, x in v.items()))
        else:
            tgt = targets.get(k)
            flag = "" if tgt is None else ("  ok" if v <= tgt else f"  MISSES target {tgt}")
            print(f"  {k:<26} {v:8.3f}{flag}")


if __name__ == "__main__":
    main()
