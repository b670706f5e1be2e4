"""Choose the default denoising before Poisson on the validation shapes: which denoiser settings give the
best reconstructed surface from PCA and from CMG-Net normals (prints a table; ``--json``).

Clouds: the validation shapes (``heldout.val_specs``) and ``--cad-parts`` procedural CAD parts (seed 99,
none trained on), each as a simulated 6-scanner laser scan (range noise σ, misregistration σ/3) and as
``--points`` area samples with Gaussian noise σ, for each σ of ``--noise`` (``--scans-only``: the scans).
Normals: PCA (k = 32) and CMG-Net (the shipped weights' default), oriented with ``propagate`` (the
default). Then each candidate denoiser (``CANDIDATES``: the filter's defaults under the candidate's
parameters; ``default`` and its gated variants are the denoise stage's defaults for the estimator's oriented
normals (``FOR_NORMALS``: ``bilateral, symmetric, k 64 x2`` for CMG-Net's; ``oriented``), all others name
their height rule and k and compare normals unsigned, so a name means the same filter whatever the defaults
are),
Open3D Poisson depth 8, and SMD and F-score against the exact mesh; also the CND of the normals handed to
Poisson. A candidate with ``skip_below`` T is the denoise stage's noise gate: the cloud is denoised (the
candidate's filter) only when its noise ratio (``cloud_noise_ratio``, printed per cloud) is T or more; every
other candidate runs on every cloud (``skip_below`` 0), or with ``--gate T`` behind the gate T too. Rule:
the highest mean F-score over every cloud and both estimators; ties (within 0.0001) go to the lower mean
SMD (F-score at τ = 1 % is 1 on every clean cloud, whatever a filter does to it; SMD is not), then to the
candidate that changes fewest of the current defaults. ``--per-estimator`` also applies the rule to each
estimator's rows alone (would its normals be better served by settings of their own?).

    python benchmarks/select_denoise.py [--points 30000] [--noise 0,0.00125,0.006,0.012] [--cad-parts 2]
        [--cache DIR] [--estimators pca,cmgnet] [--gate 0.1] [--per-estimator] [--scans-only] [--plates 0.03]

``--plates T[,T]`` adds thin plates (``heldout.thin_plate``, 1 × 1 × T) to the validation meshes: walls
thinner than a filter's neighbourhood, which none of the others has.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np
from heldout import cached_normals, cad_specs, thin_plate, val_specs

from cmgpipe.geometry.neighbours import cloud_noise_ratio
from cmgpipe.stages.denoise import NOISE_K, SKIP_BELOW

GATES = (0.01, 0.02, 0.03, 0.05, 0.1, 0.2)
MEAN32 = {"fit": "mean", "k": 32}  # the filter's first settings: the mean height over 32 neighbours
CANDIDATES = {  # bilateral parameters (skip_below: the stage's noise gate); None: no denoising
    "none": None,
    "default": {},  # the stage's current defaults for the estimator's normals (FOR_NORMALS over the filter's)
    **{f"default, skipped below noise ratio {t:g}": {"skip_below": t} for t in GATES},
    "default, unoriented": {"oriented": False},  # opposite normals alike (the filter before ``oriented``)
    **{
        f"default, unoriented, skipped below noise ratio {t:g}": {"oriented": False, "skip_below": t}
        for t in GATES
    },
    # the first filter (mean height, k 32, 3 passes) and variants of it
    "bilateral": {**MEAN32, "reestimate_normals": False},
    **{f"bilateral, skipped below noise ratio {t:g}": {**MEAN32, "skip_below": t} for t in GATES},
    "bilateral, PCA re-estimated": {**MEAN32, "reestimate_normals": True},
    "bilateral, re-estimated, keep normals": {**MEAN32, "reestimate_normals": True, "keep_normals": True},
    "bilateral x1": {**MEAN32, "iterations": 1, "reestimate_normals": False},
    "bilateral x2": {**MEAN32, "iterations": 2},
    "bilateral x5": {**MEAN32, "iterations": 5},
    "bilateral, k 16": {**MEAN32, "k": 16},
    "bilateral, k 16 x2": {**MEAN32, "k": 16, "iterations": 2},
    "bilateral, k 64": {**MEAN32, "k": 64},
    "bilateral, σ_n 35°": {**MEAN32, "sigma_normal_deg": 35.0},
    "bilateral, σ_n 45°": {**MEAN32, "sigma_normal_deg": 45.0},
    "bilateral x5, σ_n 35°": {**MEAN32, "iterations": 5, "sigma_normal_deg": 35.0},
    "bilateral, shift ≤ 1": {**MEAN32, "reestimate_normals": False, "max_shift": 1.0},
    "bilateral, shift ≤ 2": {**MEAN32, "reestimate_normals": False, "max_shift": 2.0},
    "bilateral, re-estimated, shift ≤ 1": {**MEAN32, "reestimate_normals": True, "max_shift": 1.0},
    "bilateral, re-estimated, keep normals, shift ≤ 1": {
        **MEAN32,
        "reestimate_normals": True,
        "keep_normals": True,
        "max_shift": 1.0,
    },
    # other heights (models/denoise.py) and neighbourhoods
    "bilateral, plane fit": {"fit": "plane", "k": 32},
    "bilateral, quadric fit": {"fit": "quadric", "k": 32},
    "bilateral, quadric fit x5": {"fit": "quadric", "k": 32, "iterations": 5},
    "bilateral, quadric fit, k 64": {"fit": "quadric", "k": 64},
    "bilateral, symmetric": {"fit": "symmetric", "k": 32},
    "bilateral, symmetric x5": {"fit": "symmetric", "k": 32, "iterations": 5},
    "bilateral, symmetric, k 64": {"fit": "symmetric", "k": 64},
    "bilateral, symmetric, k 64 x2": {"fit": "symmetric", "k": 64, "iterations": 2},
    "bilateral, symmetric, k 64 x5": {"fit": "symmetric", "k": 64, "iterations": 5},
    "bilateral, symmetric, k 128": {"fit": "symmetric", "k": 128},
    "bilateral, symmetric, k 256": {"fit": "symmetric", "k": 256},
}


def clouds(points_list, noises, cad_parts: int, scans_only: bool = False, plates=()):
    """(name, PointCloud, mesh) for every validation mesh × points × {scan, samples} × σ (scans alone
    with ``scans_only``); ``plates``: thicknesses of thin plates (``heldout.thin_plate``) added."""
    from cmgpipe.core.data import PointCloud
    from cmgpipe.geometry.sampling import sample_mesh
    from cmgpipe.geometry.scanner import simulate_scan
    from cmgpipe.models.cmgnet.data import meshes_from_spec

    specs = val_specs() + cad_specs(cad_parts)
    meshes = [m for spec in specs for m in meshes_from_spec(spec)]
    meshes += [(m, m.meta["shape"]) for m in map(thin_plate, plates)]
    for i, (mesh, name) in enumerate(meshes):
        diag = mesh.bbox_diagonal()
        for points, s in itertools.product(points_list, noises):
            tag = f"{name} {points // 1000}k σ={s:g}"
            scan = simulate_scan(mesh, points, 6, s, s / 3, seed=100 + i)
            yield f"scan {tag}", PointCloud(scan["points"], origin=scan["origins"]), mesh
            if scans_only:
                continue
            rng = np.random.default_rng([i, int(s * 1e6)])
            p, _, _ = sample_mesh(mesh, points, rng)
            p = (p + rng.normal(0, s * diag, p.shape)).astype(np.float32)
            yield tag, PointCloud(p), mesh


def run(points, noises, cad_parts, cache, estimators, candidates, gate=0.0, scans_only=False, plates=()):
    from cmgpipe.core.data import State
    from cmgpipe.core.stage import stage_from_config as S
    from cmgpipe.geometry.closest import closest_on_mesh, raycasting_scene
    from cmgpipe.geometry.metrics import unoriented_angles_deg

    rows = []
    for name, cloud, mesh in clouds(points, noises, cad_parts, scans_only, plates):
        scene = raycasting_scene(mesh)
        base = State(cloud=cloud, gt_mesh=mesh, scale=mesh.bbox_diagonal())
        ratio = cloud_noise_ratio(cloud.points, NOISE_K)
        for est in estimators:
            n = cached_normals(est, {"device": "cpu"} if est == "cmgnet" else {}, cloud.points, cache, name)
            oriented = S("orient", {"method": "propagate"}).apply(
                base.replace(cloud=cloud.replace(normals=n))
            )
            # "default…" candidates see the normals stage's record, so the denoise stage applies its own
            # settings for them (FOR_NORMALS, oriented); the named ones run on a cloud without it
            recorded = oriented.replace(
                cloud=oriented.cloud.replace(meta={**oriented.cloud.meta, "normals": est})
            )
            done = {}  # the filter each candidate amounts to on this cloud → its figures
            for cand in candidates:
                cand_gate, params = _gate_and_params(cand, gate)
                if params is not None and ratio < cand_gate:
                    params = None  # the gate leaves this cloud as it is
                own = params is not None and cand.startswith("default")
                key = json.dumps([own, params], sort_keys=True)
                if key not in done:
                    st = recorded if own else oriented
                    if params is not None:
                        st = S("denoise", {"method": "bilateral", "params": params, "skip_below": 0}).apply(
                            st
                        )
                    target = closest_on_mesh(mesh, st.cloud.points, scene)[1]
                    cnd = float(np.mean(unoriented_angles_deg(st.cloud.normals, target)))
                    st = S("reconstruct").apply(st)
                    m = S("score", {"samples": 50_000}).apply(st).metrics
                    done[key] = {
                        "normals_cnd_deg": cnd,
                        "smd": m["smd"],
                        "fscore": m["fscore"],
                        "fscore_t005": m["fscore_t005"],
                    }
                rows.append(
                    {"cloud": name, "points": len(cloud), "noise_ratio": ratio, "estimator": est}
                    | {"denoise": cand, **done[key]}
                )
                print(json.dumps(rows[-1], ensure_ascii=False), file=sys.stderr, flush=True)
    return rows


def _gate_and_params(cand: str, gate: float = 0.0):
    """A candidate → (its noise gate, ``gate`` unless it names one, 0 for none; its bilateral parameters
    over the stage's own for ``default…`` candidates, None: no denoising)."""
    params = CANDIDATES[cand]
    if params is None:
        return 0.0, None
    if not cand.startswith("default"):  # the named filters compare normals unsigned, as when they were named
        params = {"oriented": False, **params}
    params = dict(params)
    return params.pop("skip_below", gate), params


def _changed(cand: str, gate: float = 0.0) -> int:
    """How many of the denoise stage's current defaults (the bilateral filter's, the gate) a candidate
    changes, run with ``gate`` unless it names one (no denoising counts as one)."""
    from cmgpipe.models.denoise import BilateralDenoiser

    cand_gate, params = _gate_and_params(cand, gate)
    if params is None:
        return 1
    default = BilateralDenoiser(oriented=True)  # the stage's filter on oriented normals
    return int(cand_gate != SKIP_BELOW) + sum(getattr(default, k) != v for k, v in params.items())


def choose(rows, gate: float = 0.0, per_estimator: bool = False) -> dict:
    """The rule (module docstring) over ``rows``; ``per_estimator``: also applied to each estimator's rows
    alone (``chosen_by_estimator``)."""
    if per_estimator:
        ests = dict.fromkeys(r["estimator"] for r in rows)
        by = {e: choose([r for r in rows if r["estimator"] == e], gate) for e in ests}
        return {**choose(rows, gate), "chosen_by_estimator": {e: b["chosen"] for e, b in by.items()}}
    means = {}
    for cand in dict.fromkeys(r["denoise"] for r in rows):
        sel = [r for r in rows if r["denoise"] == cand]
        means[cand] = {
            "fscore": float(np.mean([r["fscore"] for r in sel])),
            "smd": float(np.mean([r["smd"] for r in sel])),
        }
    top = max(m["fscore"] for m in means.values())
    tied = [c for c, m in means.items() if m["fscore"] >= top - 1e-4]
    return {"means": means, "chosen": min(tied, key=lambda c: (means[c]["smd"], _changed(c, gate)))}


def markdown(rows, result) -> str:
    lines = [
        "| cloud | points | noise ratio | normals | denoise | normals CND | SMD | F-score |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['cloud']} | {r['points']} | {r['noise_ratio']:.4f} | {r['estimator']} | {r['denoise']} | "
            f"{r['normals_cnd_deg']:.2f}° | {r['smd']:.5f} | {r['fscore']:.4f} |"
        )
    kinds = {"": (True, False), " scans": (True,), " samples": (False,)}  # which is_scan values count
    for kind, scan in kinds.items():
        for est in dict.fromkeys(r["estimator"] for r in rows):
            for cand in dict.fromkeys(r["denoise"] for r in rows):
                sel = [
                    r
                    for r in rows
                    if r["estimator"] == est
                    and r["denoise"] == cand
                    and r["cloud"].startswith("scan ") in scan
                ]
                if not sel:
                    continue
                cnd, smd, f = (np.mean([r[key] for r in sel]) for key in ("normals_cnd_deg", "smd", "fscore"))
                lines.append(f"| **mean{kind}** | | | {est} | {cand} | {cnd:.2f}° | {smd:.5f} | {f:.4f} |")
    lines.append("")
    lines.append(
        f"chosen: {result['chosen']} (highest mean F-score over every cloud and estimator; within 0.0001: "
        "lower mean SMD, then fewest changed defaults)"
    )
    for est, cand in result.get("chosen_by_estimator", {}).items():
        lines.append(f"chosen for {est}: {cand} (the same rule over its rows alone)")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", default="30000", help="points per cloud (a scan keeps about half)")
    ap.add_argument("--noise", default="0,0.00125,0.006,0.012")
    ap.add_argument("--cad-parts", type=int, default=2)
    ap.add_argument("--estimators", default="pca,cmgnet")
    ap.add_argument(
        "--candidates", default=";".join(CANDIDATES), help="names from CANDIDATES, separated by ;"
    )
    ap.add_argument("--cache", type=Path, default=None, help="folder for the estimated normals (reruns)")
    ap.add_argument("--gate", type=float, default=0.0, help="noise gate of the candidates that name none")
    ap.add_argument("--per-estimator", action="store_true", help="also choose for each estimator alone")
    ap.add_argument("--scans-only", action="store_true", help="the simulated scans, not the area samples")
    ap.add_argument("--plates", default="", help="thicknesses of thin 1 x 1 plates to add, e.g. 0.03")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    points = [int(x) for x in a.points.split(",")]
    cands = a.candidates.split(";")
    unknown = [c for c in cands if c not in CANDIDATES]
    if unknown:
        sys.exit(f"unknown candidates {unknown}; known: {list(CANDIDATES)}")
    noises = [float(x) for x in a.noise.split(",")]
    plates = [float(t) for t in a.plates.split(",") if t.strip()]
    est = a.estimators.split(",")
    rows = run(points, noises, a.cad_parts, a.cache, est, cands, a.gate, a.scans_only, plates)
    result = choose(rows, a.gate, a.per_estimator)
    print(json.dumps({"rows": rows, **result}, ensure_ascii=False) if a.json else markdown(rows, result))


if __name__ == "__main__":
    main()
