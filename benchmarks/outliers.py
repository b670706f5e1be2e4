"""Outlier filters on clouds whose outliers are known: how many stray points each finds, how many surface
points it takes, and the surface `cmgpipe reconstruct` then makes (PCA normals, the default chain).
Prints tables; not a test.

    python benchmarks/outliers.py [--filters none,statistical,robust] [--no-surface] [--million]

Clouds: built-in shapes sampled or scanned (6 scanners), with Gaussian or range noise, PCPNet's density
variants (the corrupt stage's: sparse parts keep a quarter of the points) and uniform outliers in the
bounding box grown by 10 % (``corrupt``). An outlier counts as *far* when it lies more than max(0.02, 4σ)
of the diagonal from the surface (nearer ones are indistinguishable from noise); *taken* are surface
points removed. ``--million``: seconds of each filter on 1M points of noisy fandisk with 1 % outliers.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

CLOUDS = [  # (shape, options of reconstruct_pipeline)
    ("fandisk", dict(points=100_000, noise=0.006, outliers=0.1)),
    ("fandisk", dict(points=100_000, noise=0.006, outliers=0.05)),
    ("fandisk", dict(points=100_000, noise=0.006, outliers=0.01)),
    ("fandisk", dict(points=100_000, noise=0.006)),
    ("fandisk", dict(points=100_000)),
    ("star", dict(points=20_000, density="stripes", outliers=0.01)),
    ("torus", dict(points=100_000, density="gradient", outliers=0.01)),
    ("fandisk", dict(points=30_000, noise=0.006, scan=6, outliers=0.05)),
    ("cylinder", dict(points=30_000, noise=0.006, scan=6)),
    ("fandisk", dict(points=30_000, noise=0.006, scan=6, mixed_pixels=0.5)),
    ("cylinder", dict(points=30_000, noise=0.006, scan=6, mixed_pixels=0.5)),
    ("box", dict(points=10_000, noise=0.012, outliers=0.05)),
]


def describe(shape: str, kw: dict) -> str:
    bits = [f"{kw['points'] // 1000}k", "scan" if kw.get("scan") else ""]
    bits += [f"σ {kw['noise']:g}" if kw.get("noise") else "", kw.get("density") or ""]
    bits += [f"{100 * kw['outliers']:g} % outliers" if kw.get("outliers") else ""]
    bits += ["mixed pixels at half the silhouette rays" if kw.get("mixed_pixels") else ""]
    bits += ["no outliers" if not (kw.get("outliers") or kw.get("mixed_pixels")) else ""]
    return f"{shape} " + ", ".join(b for b in bits if b)


def load(shape: str, kw: dict) -> list:
    """The load steps of a cloud: ``recipes.load_steps``, or a scan stage with mixed pixels."""
    from cmgpipe.app.recipes import load_steps
    from cmgpipe.core.stage import stage_from_config as S

    if not kw.get("mixed_pixels"):
        return load_steps(shape, **kw)
    scan = {"shape": shape, "points": kw["points"], "views": kw["scan"], "range_noise": kw["noise"]}
    scan.update(misalignment=kw["noise"] / 3, mixed_pixels=kw["mixed_pixels"])
    return [("load", S("scan", scan))]


def loaded(shape: str, kw: dict):
    from cmgpipe.core.composition import Pipeline

    state, _ = Pipeline(load(shape, kw), seed=0).run()
    return state


def detection(state, flt) -> tuple:
    """(outliers, far outliers, share of far found, surface points taken, seconds)."""
    from cmgpipe.geometry.closest import closest_on_mesh

    p = state.cloud.points
    stray = np.arange(len(p)) >= len(p) - state.cloud.meta.get("outliers", 0)
    stray |= ~np.isfinite(state.cloud.gt_normals).all(axis=1)  # mixed returns
    sigma = state.cloud.meta.get("noise") or state.cloud.meta.get("range_noise") or 0.0
    far = stray & (closest_on_mesh(state.gt_mesh, p)[0] / state.unit > max(0.02, 4 * sigma))
    t = time.perf_counter()
    flagged = flt.outliers(p)
    seconds = time.perf_counter() - t
    found = flagged[far].mean() if far.any() else float("nan")
    return int(stray.sum()), int(far.sum()), found, int(flagged[~stray].sum()), seconds


def surface(shape: str, kw: dict, name: str) -> dict:
    from cmgpipe.app import recipes
    from cmgpipe.core.composition import Pipeline

    steps = load(shape, kw) + recipes.outlier_steps(name) + recipes.normal_steps() + recipes.surface_steps()
    _, rep = Pipeline(steps, seed=0).run()
    return rep.metrics


def million(names) -> None:
    from cmgpipe.core.data import State
    from cmgpipe.core.registry import OUTLIER_FILTERS
    from cmgpipe.stages.corrupt import Corrupt
    from cmgpipe.stages.load import LoadShape

    s = Corrupt(noise=0.006, outliers=0.01).apply(LoadShape("fandisk", 1_000_000).apply(State(seed=0)))
    print(f"\n1M points of fandisk, σ 0.006, 1 % outliers ({len(s.cloud)} points):")
    for name in names:
        t = time.perf_counter()
        flagged = OUTLIER_FILTERS.build(name).outliers(s.cloud.points)
        print(f"  {name:<12} {time.perf_counter() - t:6.1f} s, {int(flagged.sum())} flagged")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--filters", default="none,statistical,robust")
    ap.add_argument("--no-surface", action="store_true", help="detection only")
    ap.add_argument("--million", action="store_true")
    a = ap.parse_args()

    from cmgpipe.core.registry import OUTLIER_FILTERS

    names = a.filters.split(",")
    print(
        "| cloud | filter | outliers | far | far found | surface points taken | s |"
        + ("" if a.no_surface else " errors | SMD | Hausdorff | F@1% | F@0.5% |")
    )
    print("|---" * (7 if a.no_surface else 12) + "|")
    for shape, kw in CLOUDS:
        state = loaded(shape, kw)
        for name in names:
            m, far, found, taken, sec = detection(state, OUTLIER_FILTERS.build(name))
            row = f"| {describe(shape, kw)} | {name} | {m} | {far} | {found:.3f} | {taken} | {sec:.1f} |"
            if not a.no_surface:
                s = surface(shape, kw, name)
                err = 100 * s.get("orientation_error_rate", 0)
                row += f" {err:.2f} % | {s['smd']:.5f} | {s['hausdorff']:.4f} | {s['fscore']:.4f}"
                row += f" | {s['fscore_t005']:.4f} |"
            print(row, flush=True)
    if a.million:
        million([n for n in names if n != "none"])


if __name__ == "__main__":
    main()
