"""Orientation across sharp creases: ``propagate`` (smooth patches, votes between them) against one
minimum spanning tree over every neighbour edge (Hoppe et al. 1992, with the same edge weights and the same
final sign vote), on built-in shapes and procedural CAD parts (seed 123, none trained on), area-sampled,
with exact normals (sharp everywhere: the hard case for a tree) and with estimated ones (PCA by default;
CMG-Net's are sharp at creases too). Prints a markdown table of orientation error rates and their means;
``--json`` one object.

    python benchmarks/orient_creases.py [--points 30000,8000] [--noise 0,0.004] [--parts 4]
        [--normals exact,pca,cmgnet:views=1]
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def hoppe_tree(points, normals, k: int = 16):
    """One MST over all kNN edges, signs by <n_i, n_j>, then the local sign vote: the orienter before
    the patches. points, normals (N, 3) → (N, 3)."""
    from cmgpipe.models.orient import _mst, _neighbourhood, propagate_signs, sign_vote

    idx, rise = _neighbourhood(points, normals, k)
    out = propagate_signs(points, normals, _mst(points, normals, idx, rise))[0]
    return sign_vote(points, out, k, 5, neighbours=(idx, rise < 0.5))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", default="30000,8000")
    ap.add_argument("--noise", default="0,0.004", help="Gaussian noise, fractions of the bbox diagonal")
    ap.add_argument("--parts", type=int, default=4)
    ap.add_argument("--normals", default="exact,pca", help="exact, or estimator specs")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    from cmgpipe.core.registry import ESTIMATORS
    from cmgpipe.core.specs import parse_spec, split_specs
    from cmgpipe.geometry.metrics import orientation_error_rate
    from cmgpipe.geometry.procedural import random_cad_parts
    from cmgpipe.geometry.sampling import sample_mesh
    from cmgpipe.geometry.shapes import make_shape
    from cmgpipe.models.orient import orient_propagate

    kinds = split_specs(a.normals)
    estimators = {}
    for spec in kinds:
        if spec != "exact":
            method, params = parse_spec(spec)
            estimators[spec] = ESTIMATORS.build(
                method, {"device": "cpu", **params} if method == "cmgnet" else params
            )

    meshes = [(s, make_shape(s)) for s in ("box", "fandisk", "cylinder", "torus", "star")]
    meshes += [(f"cad123_{i}", m) for i, m in enumerate(random_cad_parts(a.parts, 123))]
    rows = []
    for name, mesh in meshes:
        for count in map(int, a.points.split(",")):
            p, g, _ = sample_mesh(mesh, count, np.random.default_rng(3))
            for noise in map(float, a.noise.split(",")):
                q = (p + np.random.default_rng(4).normal(0, noise * mesh.bbox_diagonal(), p.shape)).astype(
                    np.float32
                )
                for normals in kinds:
                    n = g.astype(np.float32) if normals == "exact" else estimators[normals].estimate(q)
                    rows.append(
                        {
                            "shape": name,
                            "points": count,
                            "noise": noise,
                            "normals": normals,
                            "hoppe_tree": orientation_error_rate(hoppe_tree(q, n), g),
                            "propagate": orientation_error_rate(orient_propagate(q, n), g),
                        }
                    )
    if a.json:
        print(json.dumps(rows, indent=1))
        return
    print("| shape | points | noise | normals | one tree (Hoppe) | propagate |\n|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['shape']} | {r['points']} | {r['noise']} | {r['normals']} | "
            f"{100 * r['hoppe_tree']:.2f} % | {100 * r['propagate']:.2f} % |"
        )
    for normals in kinds:
        sel = [r for r in rows if r["normals"] == normals]
        h, pr = ([100 * r[m] for r in sel] for m in ("hoppe_tree", "propagate"))
        print(
            f"| **mean (max)** | | | {normals} | {np.mean(h):.2f} % ({np.max(h):.2f} %) | "
            f"{np.mean(pr):.2f} % ({np.max(pr):.2f} %) |"
        )


if __name__ == "__main__":
    main()
