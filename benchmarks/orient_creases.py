"""Orientation across sharp creases: ``propagate`` (smooth patches, votes between them) against one
minimum spanning tree over every neighbour edge (Hoppe et al. 1992, with the same edge weights and the same
final sign vote), on built-in shapes and procedural CAD parts (seed 123, none trained on), area-sampled,
with exact normals (sharp everywhere: the hard case for a tree) and with estimated ones (PCA by default;
CMG-Net's are sharp at creases too). Prints a markdown table of orientation error rates and their means;
``--json`` one object.

    python benchmarks/orient_creases.py [--points 30000,8000] [--noise 0,0.004] [--parts 4]
        [--normals exact,pca,cmgnet:views=1] [--surface] [--orient propagate:coarse=1]
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def hoppe_tree(points, normals, k: int = 16):
    """One MST over all kNN edges, signs by <n_i, n_j>, then the local sign vote: the orienter before
    the patches. points, normals (N, 3) → (N, 3)."""
    from cmgpipe.models.orient import _mst, _neighbourhood, edge_cos, propagate_signs, sign_vote

    idx, rise = _neighbourhood(points, normals, k)
    out = propagate_signs(points, normals, _mst(points, idx, rise, edge_cos(normals, idx)))[0]
    return sign_vote(points, out, k, 5, neighbours=(idx, rise < 0.5))


def surface(points, normals, mesh) -> dict:
    """SMD and F-score (τ = 0.01) of the default denoise + Poisson surface from oriented normals."""
    from cmgpipe.core.composition import Pipeline
    from cmgpipe.core.data import PointCloud, State
    from cmgpipe.core.stage import stage_from_config as S

    steps = [
        ("denoise", S("denoise")),
        ("reconstruct", S("reconstruct")),
        ("score", S("score", {"samples": 50_000})),
    ]
    state = State(cloud=PointCloud(points, normals=normals), gt_mesh=mesh, scale=mesh.bbox_diagonal())
    m = Pipeline(steps).run(state)[0].metrics
    return {"smd": m["smd"], "fscore": m["fscore"]}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", default="30000,8000")
    ap.add_argument("--noise", default="0,0.004", help="Gaussian noise, fractions of the bbox diagonal")
    ap.add_argument("--parts", type=int, default=4)
    ap.add_argument("--normals", default="exact,pca", help="exact, or estimator specs")
    ap.add_argument("--surface", action="store_true", help="also SMD and F-score of the surface from each")
    ap.add_argument(
        "--orient", default="propagate", help="the orienter against one tree, e.g. propagate:coarse=1"
    )
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    from cmgpipe.core.registry import ESTIMATORS, ORIENTERS
    from cmgpipe.core.specs import parse_spec, split_specs
    from cmgpipe.geometry.metrics import orientation_error_rate
    from cmgpipe.geometry.procedural import random_cad_parts
    from cmgpipe.geometry.sampling import sample_mesh
    from cmgpipe.geometry.shapes import make_shape

    orienter = ORIENTERS.build(*parse_spec(a.orient))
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
                    tree, patches = hoppe_tree(q, n), orienter.orient(q, n)
                    row = {
                        "shape": name,
                        "points": count,
                        "noise": noise,
                        "normals": normals,
                        "hoppe_tree": orientation_error_rate(tree, g),
                        "propagate": orientation_error_rate(patches, g),
                    }
                    if a.surface:
                        row["hoppe_tree_surface"] = surface(q, tree, mesh)
                        same = np.array_equal(tree, patches)
                        row["propagate_surface"] = (
                            row["hoppe_tree_surface"] if same else surface(q, patches, mesh)
                        )
                    rows.append(row)
    if a.json:
        print(json.dumps(rows, indent=1))
        return
    cols = f" SMD, F (one tree) | SMD, F ({a.orient}) |" if a.surface else ""
    print(f"| shape | points | noise | normals | one tree (Hoppe) | {a.orient} |{cols}")
    print("|---" * (8 if a.surface else 6) + "|")
    for r in rows:
        extra = "".join(
            f" {r[k]['smd']:.5f}, {r[k]['fscore']:.4f} |"
            for k in ("hoppe_tree_surface", "propagate_surface")
            if k in r
        )
        print(
            f"| {r['shape']} | {r['points']} | {r['noise']} | {r['normals']} | "
            f"{100 * r['hoppe_tree']:.2f} % | {100 * r['propagate']:.2f} % |{extra}"
        )
    for normals in kinds:
        sel = [r for r in rows if r["normals"] == normals]
        h, pr = ([100 * r[m] for r in sel] for m in ("hoppe_tree", "propagate"))
        extra = "".join(
            f" {np.mean([r[k]['smd'] for r in sel]):.5f}, {np.mean([r[k]['fscore'] for r in sel]):.4f} |"
            for k in ("hoppe_tree_surface", "propagate_surface")
            if a.surface
        )
        print(
            f"| **mean (max)** | | | {normals} | {np.mean(h):.2f} % ({np.max(h):.2f} %) | "
            f"{np.mean(pr):.2f} % ({np.max(pr):.2f} %) |{extra}"
        )


if __name__ == "__main__":
    main()
