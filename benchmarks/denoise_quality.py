"""Bilateral (normal-guided) denoising vs Laplacian smoothing on noisy built-in shapes with sharp
edges, and on ``plate`` (``heldout.thin_plate``, 1 × 1 × 0.02: two faces closer than a filter's
neighbourhood): mean distance to the clean surface, overall and on points near sharp edges (units of
the bbox diagonal).
The bilateral rows use PCA (k = 32) normals as estimated (unoriented, the kernel compares them unsigned)
and, in ``oriented`` rows, oriented by ``propagate`` (the kernel compares them signed, as the denoise stage
does after an orient stage). Prints a table; not a test.

    python benchmarks/denoise_quality.py [--points 50000] [--noise 0.006] [--shapes box,plate]
"""

from __future__ import annotations

import argparse

import numpy as np
from heldout import thin_plate


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=50_000)
    ap.add_argument("--noise", type=float, default=0.006)
    ap.add_argument("--shapes", default="box,fandisk,cylinder,plate")
    a = ap.parse_args()

    from cmgpipe.core.data import State
    from cmgpipe.geometry.closest import closest_on_mesh
    from cmgpipe.geometry.neighbours import knn
    from cmgpipe.models.denoise import bilateral_filter, laplacian_smooth
    from cmgpipe.models.orient import orient_propagate
    from cmgpipe.models.pca import PCAEstimator
    from cmgpipe.stages.corrupt import Corrupt
    from cmgpipe.stages.load import LoadShape, sampled_state

    print(f"{'shape':<10}{'method':<26}{'mean dist':>11}{'edge dist':>11}   (x 1e-3 of diagonal)")
    for shape in a.shapes.split(","):
        base = State(seed=0)
        base = (
            sampled_state(base, thin_plate(0.02), a.points, "plate")
            if shape == "plate"
            else LoadShape(shape, a.points).apply(base)
        )
        s = Corrupt(noise=a.noise).apply(base)
        pts, unit = s.cloud.points, s.unit
        clean, gt = s.clean.points, s.clean.gt_normals
        edge = (np.abs(np.einsum("nkd,nd->nk", gt[knn(clean, clean, 24)], gt)) < 0.9).any(1)
        n = PCAEstimator(k=32).estimate(pts)
        signed = orient_propagate(pts, n)
        runs = {
            "noisy input": pts,
            "laplacian x3": laplacian_smooth(pts, 3),
            "bilateral x3": bilateral_filter(pts, n, 3)[0],
            "bilateral x3 + reest.": bilateral_filter(pts, n, 3, reestimate_normals=True)[0],
            "bilateral x3, oriented": bilateral_filter(pts, signed, 3, oriented=True)[0],
        }
        for name, p in runs.items():
            d = closest_on_mesh(s.gt_mesh, p)[0] / unit
            print(f"{shape:<10}{name:<26}{1e3 * d.mean():11.3f}{1e3 * d[edge].mean():11.3f}")


if __name__ == "__main__":
    main()
