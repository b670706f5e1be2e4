"""Orientation on noisy multi-view scans: shapes × estimators × orientation methods → orientation errors,
uncertainty (no ground truth needed), and the reconstructed surface (each ``--denoise`` setting: ``gated``,
the default bilateral denoising skipped on clouds below the stage's noise gate, ``always``, ``unsigned`` (as
``gated``, its normal kernel comparing normals unsigned) or ``none``, with denoise stage settings after a
colon, e.g. ``gated:skip_below=0.01``;
Open3D Poisson depth 8; SMD and F-score against the exact mesh, F at 1 % of the diagonal and at the tighter
0.5 % and 0.2%, where the headline one saturates).
Prints a markdown table; ``--json`` one object.

Scans are simulated (``cmgpipe.geometry.scanner``: 6 scanners, range noise and misregistration as given)
from meshes that no shipped weights were trained on: ``--split test`` (the default) the built-in cylinder
and genus2, the shared fandisk and rocker arm and ``--cad`` procedural CAD parts (``SPLITS``), plus the
Stanford bunny's real range scans (``bun.conf``, subsampled) when ``../shared`` is present; ``--split val``
the validation shapes (star, spot, CAD parts of the validation seed) that orientation settings are
selected on. ``--orient`` takes orienter specs (``propagate:vote_rounds=0``). ``--outliers F``: F × N
stray points uniform in each scan's bounding box grown by 10 % (each seen by one of the scan's scanners, as
the ``corrupt`` stage adds them), removed by ``--outlier-filter`` (default ``robust`` with ``--outliers``,
else no filter step) before the normals. ``--million``: seconds to
orient a 1M-point cloud with ``propagate`` and with Open3D's ``orient_normals_consistent_tangent_plane``
(same k), each in its own process with a time limit. ``--seed S`` draws other scans of the same meshes
(scanner positions, range noise, misregistration, the bunny's subsample and the stray points; 0, the default,
is the draw of the docs' tables). ``--cache DIR`` keeps each scan's estimated normals
(``heldout.cached_normals``, keyed by the scan, the draw and the estimator's settings) for reruns; a row
read from it has no normals seconds.

    python benchmarks/orientation.py [--points 40000] [--noise 0.006] [--estimators pca,cmgnet] [--million]
        [--cad 4] [--split test|val] [--seed 1]
    python benchmarks/orientation.py --estimators "pca:k=64,cmgnet:views=1,cmgnet:weights=my.pt"
    python benchmarks/orientation.py --million --no-table
    python benchmarks/orientation.py --orient propagate,oracle --denoise gated,always,none
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from heldout import CAD_SEED, cached_normals

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SPLITS = {  # split → (built-in shapes, ../shared meshes, seed of its procedural CAD parts)
    "test": (("cylinder", "genus2"), ("meshes/libigl_fandisk.off", "meshes/rocker-arm.obj"), 2027),
    "val": (("star",), ("meshes/spot.obj",), CAD_SEED),
}  # no training stage draws any of them; the test parts' seed (2027) no selection script draws either


DRAW_STRIDE = 10_000  # seeds of one draw's scans lie apart from every other draw's


def scans(points: int, noise: float, cad: int = 0, split: str = "test", draw: int = 0):
    from cmgpipe.core.data import PointCloud
    from cmgpipe.core.io import read_cloud, read_mesh
    from cmgpipe.geometry.procedural import random_cad_parts
    from cmgpipe.geometry.scanner import simulate_scan
    from cmgpipe.geometry.shapes import make_shape

    builtin, shared, cad_seed = SPLITS[split]
    meshes = [(name, make_shape(name)) for name in builtin]
    meshes += [(Path(m).stem, read_mesh(SHARED / m)) for m in shared if (SHARED / m).exists()]
    meshes += [(m.meta["shape"], m) for m in random_cad_parts(cad, cad_seed)]
    for i, (name, mesh) in enumerate(meshes):
        seed = (10 if split == "test" else 1010) + i + DRAW_STRIDE * draw
        s = simulate_scan(mesh, points, 6, noise, noise / 3, seed=seed)
        yield name, PointCloud(s["points"], gt_normals=s["normals"], origin=s["origins"]), mesh
    if split != "test":
        return
    conf = SHARED / "scans" / "stanford_bunny_range" / "bun.conf"
    if conf.exists():
        c = read_cloud(conf)
        keep = np.random.default_rng(draw).choice(len(c), size=min(points, len(c)), replace=False)
        yield (
            "stanford bunny (real scans)",
            c.subset(np.sort(keep)),
            read_mesh(SHARED / "meshes" / "bun_zipper.ply"),
        )


DENOISE = {  # --denoise names → denoise stage settings ("none": no stage)
    "gated": {},  # the default: bilateral unless the cloud's noise ratio is below the stage's gate
    "always": {"skip_below": 0},
    "unsigned": {"params": {"oriented": False}},  # as gated, opposite normals alike (the filter before)
}


def denoise_settings(spec: str) -> dict:
    """A ``--denoise`` spec (``gated``, ``gated:skip_below=0.01``) → the denoise stage's settings."""
    from cmgpipe.core.specs import parse_spec

    name, params = parse_spec(spec)
    return {**DENOISE[name], **params}


def run(
    points: int,
    noise: float,
    estimators,
    orienters,
    denoisers=("gated",),
    cad: int = 0,
    split="test",
    outliers: float = 0.0,
    outlier_filter: str = "none",
    draw: int = 0,
    cache=None,
):
    from cmgpipe.app.recipes import outlier_steps
    from cmgpipe.core.composition import Pipeline
    from cmgpipe.core.data import State
    from cmgpipe.core.metric_table import FSCORE_THRESHOLDS, fscore_key
    from cmgpipe.core.registry import ESTIMATORS
    from cmgpipe.core.specs import parse_spec
    from cmgpipe.core.stage import stage_from_config as S
    from cmgpipe.stages.corrupt import add_outliers

    rows = []
    for i, (name, cloud, mesh) in enumerate(scans(points, noise, cad, split, draw)):
        base = State(cloud=cloud, gt_mesh=mesh, scale=mesh.bbox_diagonal())
        if outliers > 0:  # the stray points, then the product's outliers stage
            base = base.replace(
                cloud=add_outliers(cloud, outliers, np.random.default_rng(500 + i + DRAW_STRIDE * draw))
            )
            base, _ = Pipeline(outlier_steps(*parse_spec(outlier_filter))).run(base)
        cloud, stray = base.cloud, int(base.metrics.get("outliers_removed", 0))
        key = f"{split}_{name}_{points}_σ{noise:g}_draw{draw}" + (
            f"_out{outliers:g}_{outlier_filter}" if outliers else ""
        )
        for est in estimators:
            method, params = parse_spec(est)
            params = {"device": "cpu", **params} if method == "cmgnet" else params
            t = time.perf_counter()
            if cache is None:
                normals = ESTIMATORS.build(method, params).estimate(cloud.points)
                est_s = time.perf_counter() - t
            else:
                normals, est_s = cached_normals(method, params, cloud.points, cache, key), None
            meta = {**cloud.meta, "normals": method}  # as the normals stage records it (denoise reads it)
            with_normals = base.replace(cloud=cloud.replace(normals=normals, meta=meta))
            for orient, denoise in itertools.product(orienters, denoisers):
                steps = [
                    ("orient", S("orient", dict(zip(("method", "params"), parse_spec(orient))))),
                    ("score_normals", S("score_normals")),
                    *([] if denoise == "none" else [("denoise", S("denoise", denoise_settings(denoise)))]),
                    ("reconstruct", S("reconstruct")),
                    ("score", S("score", {"samples": 50_000})),
                ]
                state, rep = Pipeline(steps).run(with_normals)
                m = state.metrics
                rows.append(
                    {
                        "scan": name,
                        "points": len(cloud),
                        "outliers_removed": stray,
                        "estimator": est,
                        "orient": orient,
                        "denoise": denoise,
                        "normal_cnd_deg": m.get("normal_cnd_deg"),
                        "normals_seconds": est_s,
                        "orient_seconds": rep.stages[0].seconds,
                        "orientation_error_rate": m.get("orientation_error_rate"),
                        "orientation_flip_rate": m.get("orientation_flip_rate"),
                        "orientation_uncertainty": m.get("orientation_uncertainty"),
                        "smd": m.get("smd"),
                        "fscore": m.get("fscore"),
                        **{fscore_key(t): m.get(fscore_key(t)) for t in FSCORE_THRESHOLDS},
                    }
                )
                print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


def markdown(rows) -> str:
    from cmgpipe.core.metric_table import FSCORE_THRESHOLDS, fscore_key

    tight = [fscore_key(t) for t in sorted(FSCORE_THRESHOLDS, reverse=True)]
    head = (
        "| scan | points | normals | CND | normals s | orientation | denoise | errors | flips | uncertain | "
        "orient s | SMD | F-score | "
        + " | ".join(f"F@{t * 100:g}%" for t in sorted(FSCORE_THRESHOLDS, reverse=True))
        + " |\n|"
        + "---|" * (13 + len(tight))
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"| {r['scan']} | {r['points']} | {r['estimator']} | {r['normal_cnd_deg']:.1f}° | "
            f"{'–' if r['normals_seconds'] is None else format(r['normals_seconds'], '.1f')} | "
            f"{r['orient']} | {r['denoise']} | "
            f"{100 * r['orientation_error_rate']:.2f} % | {100 * r['orientation_flip_rate']:.2f} % | "
            f"{100 * r['orientation_uncertainty']:.2f} % | {r['orient_seconds']:.2f} | {r['smd']:.5f} | "
            f"{r['fscore']:.4f} | " + " | ".join(f"{r[k]:.4f}" for k in tight) + " |"
        )
    for est in dict.fromkeys(r["estimator"] for r in rows):
        for orient, den in dict.fromkeys((r["orient"], r["denoise"]) for r in rows):
            sel = [r for r in rows if (r["estimator"], r["orient"], r["denoise"]) == (est, orient, den)]
            lines.append(
                f"| **mean** | | {est} | {np.mean([r['normal_cnd_deg'] for r in sel]):.1f}° | | "
                f"{orient} | {den} | "
                f"{100 * np.mean([r['orientation_error_rate'] for r in sel]):.2f} % | "
                f"{100 * np.mean([r['orientation_flip_rate'] for r in sel]):.2f} % | "
                f"{100 * np.mean([r['orientation_uncertainty'] for r in sel]):.2f} % | | "
                f"{np.mean([r['smd'] for r in sel]):.5f} | {np.mean([r['fscore'] for r in sel]):.4f} | "
                + " | ".join(f"{np.mean([r[k] for r in sel]):.4f}" for k in tight)
                + " |"
            )
    return "\n".join(lines)


MILLION = """
import sys, time, numpy as np
from cmgpipe.geometry.sampling import sample_mesh
from cmgpipe.geometry.shapes import make_shape
from cmgpipe.models.pca import PCAEstimator
from cmgpipe.geometry.metrics import orientation_error_rate
p, g, _ = sample_mesh(make_shape("fandisk"), 1_000_000, np.random.default_rng(0))
p = (p + np.random.default_rng(1).normal(0, 0.002 * 2.2, p.shape)).astype(np.float32)
n = PCAEstimator(k=16).estimate(p)
t = time.perf_counter()
if sys.argv[1] == "propagate":
    from cmgpipe.models.orient import orient_propagate
    out = orient_propagate(p, n)
else:
    import open3d as o3d
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.astype(np.float64)))
    pc.normals = o3d.utility.Vector3dVector(n.astype(np.float64))
    pc.orient_normals_consistent_tangent_plane(16)
    out = np.asarray(pc.normals)
print(time.perf_counter() - t, orientation_error_rate(out, g))
"""


def million(limit: float) -> dict:
    """Seconds to orient 1M noisy fandisk points (PCA k = 16 normals) with ``propagate`` and with Open3D's
    MST, and the orientation error rate each leaves (against the exact normals of the sampled points)."""
    out = {}
    for method in ("propagate", "open3d"):
        try:
            r = subprocess.run(
                [sys.executable, "-c", MILLION, method], capture_output=True, text=True, timeout=limit
            )
            if r.returncode == 0:
                seconds, errors = map(float, r.stdout.strip().splitlines()[-1].split())
                out[method], out[f"{method}_error_rate"] = seconds, errors
            else:
                out[method] = f"failed: {r.stderr[-200:]}"
        except subprocess.TimeoutExpired:
            out[method] = f"> {limit:.0f} s (stopped)"
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=40_000)
    ap.add_argument("--noise", type=float, default=0.006)
    ap.add_argument("--estimators", default="pca,cmgnet")
    ap.add_argument("--orient", default="mst,viewpoint,propagate")
    ap.add_argument("--denoise", default="gated", help="gated (the default), always, none; comma-separated")
    ap.add_argument("--cad", type=int, default=4, help="held-out procedural CAD parts to scan (0: none)")
    ap.add_argument("--split", choices=sorted(SPLITS), default="test", help="val: the shapes to select on")
    ap.add_argument("--outliers", type=float, default=0.0, help="stray points, fraction of each scan's count")
    ap.add_argument("--outlier-filter", help="spec (default: robust with --outliers, else no filter step)")
    ap.add_argument("--seed", type=int, default=0, help="draw of the simulated scans (0: the docs' tables)")
    ap.add_argument("--million", action="store_true")
    ap.add_argument("--no-table", action="store_true", help="only the 1M-point timing (with --million)")
    ap.add_argument("--limit", type=float, default=600.0, help="seconds allowed per 1M-point orientation")
    ap.add_argument("--cache", type=Path, help="folder for the estimated normals (reruns)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    from cmgpipe.core.specs import parse_spec, split_specs
    from cmgpipe.models.cmgnet.runtime import tune_allocator

    denoisers = split_specs(a.denoise)
    unknown = {parse_spec(d)[0] for d in denoisers} - {*DENOISE, "none"}
    if unknown:
        sys.exit(f"unknown --denoise {sorted(unknown)}; known: {[*DENOISE, 'none']}")
    tune_allocator()
    rows = (
        []
        if a.no_table
        else run(
            a.points,
            a.noise,
            split_specs(a.estimators),
            split_specs(a.orient),
            denoisers,
            a.cad,
            a.split,
            a.outliers,
            a.outlier_filter or ("robust" if a.outliers > 0 else "none"),
            a.seed,
            a.cache,
        )
    )
    res = {"rows": rows}
    if a.million:
        res["million_seconds"] = million(a.limit)
    if a.json:
        print(json.dumps(res, indent=1))
    else:
        if rows:
            print(markdown(rows))
        if a.outliers > 0:
            removed = {r["scan"]: r["outliers_removed"] for r in rows}
            print(f"\nstray points added: {a.outliers:g} x each scan's count; removed: {removed}")
        if a.million:
            print(f"\n1M points, seconds to orient (and error rates): {res['million_seconds']}")


if __name__ == "__main__":
    main()
