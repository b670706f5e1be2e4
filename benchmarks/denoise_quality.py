"""Bilateral (normal-guided) denoising vs Laplacian smoothing on noisy built-in shapes with sharp
edges: mean distance to the clean surface, overall and on points near sharp edges (units of the
bbox diagonal). Prints a table; not a test.

    python benchmarks/denoise_quality.py [--points 50000] [--noise 0.006]
"""

from __future__ import annotations

import argparse

import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=50_000)
    ap.add_argument("--noise", type=float, default=0.006)
    ap.add_argument("--shapes", default="box,fandisk,cylinder")
    a = ap.parse_args()

    from cmgpipe.core.data import State
    from cmgpipe.geometry.closest import closest_on_mesh
    from cmgpipe.geometry.neighbours import knn
    from cmgpipe.models.denoise import bilateral_filter, laplacian_smooth
    from cmgpipe.models.pca import PCAEstimator
    from cmgpipe.stages.corrupt import Corrupt
    from cmgpipe.stages.load import LoadShape

    print(f"{'shape':<10}{'method':<22}{'mean dist':>11}{'edge dist':>11}   (x 1e-3 of diagonal)")
    for shape in a.shapes.split(","):
        s = Corrupt(noise=a.noise).apply(LoadShape(shape, a.points).apply(State(seed=0)))
        pts, unit = s.cloud.points, s.unit
        clean, gt = s.clean.points, s.clean.gt_normals
        edge = (np.abs(np.einsum("nkd,nd->nk", gt[knn(clean, clean, 24)], gt)) < 0.9).any(1)
        n = PCAEstimator(k=32).estimate(pts)
        runs = {
            "noisy input": pts,
            "laplacian x3": laplacian_smooth(pts, 3),
            "bilateral x3": bilateral_filter(pts, n, 3)[0],
            "bilateral x3 + reest.": bilateral_filter(pts, n, 3, reestimate_normals=True)[0],
        }
        for name, p in runs.items():
            d = closest_on_mesh(s.gt_mesh, p)[0] / unit
            print(f"{shape:<10}{name:<22}{1e3 * d.mean():11.3f}{1e3 * d[edge].mean():11.3f}")


if __name__ == "__main__":
    main()
