"""Scoring against ground truth.

Surface (all lengths divided by the GT bbox diagonal D; d_RG = distance of each of n seeded
area-uniform samples of the reconstruction R to the GT surface G, d_GR the other way):
    cd        = mean(d_RG²) + mean(d_GR²)                 (paper Eq. 1: squared, summed)
    smd       = ½ (mean(d_RG) + mean(d_GR))
    hausdorff = max(max d_RG, max d_GR)
    fscore    = 2PR / (P + R), P = frac(d_RG < τ), R = frac(d_GR < τ), τ default 0.01
Distances to a mesh are exact point-to-triangle distances (Open3D RaycastingScene); to a cloud,
nearest-point distances.

Normals (unoriented angle θ = arccos|<n, n_ref>| in degrees, over the query points):
    normal_rmse_deg = sqrt(mean θ²) against the annotated normals (before corruption)
    normal_cnd_deg  = sqrt(mean θ²) against the normal of the closest clean-surface point (CND)
    pgp5..pgp30     = fraction with θ_CND < α (strict), pgp_auc = ∫₀³⁰ PGP(α) dα / 30
"""

from __future__ import annotations

from typing import Dict, Optional, Union

import numpy as np

from cmgpipe.core.data import Mesh, rng_for
from cmgpipe.core.errors import InputError
from cmgpipe.core.metric_table import FSCORE_THRESHOLDS, fscore_key
from cmgpipe.geometry.closest import closest_on_mesh
from cmgpipe.geometry.neighbours import tangent_neighbours
from cmgpipe.geometry.sampling import sample_mesh

PGP_THRESHOLDS = (5, 10, 15, 20, 25, 30)


def unoriented_angles_deg(normals: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(N, 3), (N, 3) → (N,) float64 angles in degrees, sign-free; rows with NaN reference dropped."""
    a = np.asarray(normals, np.float64)
    b = np.asarray(reference, np.float64)
    ok = np.isfinite(b).all(axis=1)
    a, b = a[ok], b[ok]
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    return np.degrees(np.arccos(np.clip(np.abs(np.sum(a * b, axis=1)), 0.0, 1.0)))


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")


def pgp_curve(angles: np.ndarray, thresholds) -> np.ndarray:
    """Fraction of ``angles`` strictly below each threshold (degrees)."""
    return (
        np.array([np.mean(angles < t) for t in thresholds])
        if len(angles)
        else np.full(len(thresholds), np.nan)
    )


def normal_metrics(
    normals: np.ndarray, annotated: Optional[np.ndarray] = None, cnd_reference: Optional[np.ndarray] = None
) -> Dict[str, float]:
    """Normal accuracy of (Q, 3) ``normals`` against (Q, 3) annotated and/or CND references."""
    out: Dict[str, float] = {}
    if annotated is not None:
        out["normal_rmse_deg"] = rms(unoriented_angles_deg(normals, annotated))
    ref = cnd_reference if cnd_reference is not None else annotated
    if ref is not None:
        ang = unoriented_angles_deg(normals, ref)
        if cnd_reference is not None:
            out["normal_cnd_deg"] = rms(ang)
        for t, v in zip(PGP_THRESHOLDS, pgp_curve(ang, PGP_THRESHOLDS)):
            out[f"pgp{t}"] = float(v)
        fine = np.linspace(0, 30, 301)
        out["pgp_auc"] = float(np.trapezoid(pgp_curve(ang, fine), fine) / 30.0)
    return out


def distances_to(target: Union[Mesh, np.ndarray], points: np.ndarray, scene=None) -> np.ndarray:
    """(N,) float64 distances from (N, 3) points to a mesh surface (exact) or a point set."""
    if isinstance(target, Mesh):
        return closest_on_mesh(target, points, scene)[0]
    from scipy.spatial import cKDTree

    return cKDTree(target).query(points, k=1, workers=-1)[0]


def surface_metrics(
    recon: Union[Mesh, np.ndarray],
    gt: Mesh,
    samples: int = 100_000,
    tau: float = 0.01,
    seed: int = 0,
    gt_scene=None,
) -> Dict[str, float]:
    """CD, SMD, Hausdorff and F-score of a reconstruction (mesh or (N, 3) cloud) against a GT mesh.

    See the module docstring for the definitions; all values are in units of the GT diagonal.
    """
    if len(gt.faces) == 0:
        raise InputError("ground truth mesh has no faces")
    rng = rng_for(seed, "score")
    diag = gt.bbox_diagonal()
    rec_pts = (
        sample_mesh(recon, samples, rng)[0] if isinstance(recon, Mesh) else np.asarray(recon, np.float32)
    )
    gt_pts = sample_mesh(gt, samples, rng)[0]
    d_rg = distances_to(gt, rec_pts, gt_scene) / diag
    d_gr = distances_to(recon, gt_pts) / diag
    p, r = float(np.mean(d_rg < tau)), float(np.mean(d_gr < tau))
    tight = {
        fscore_key(t): _fscore(float(np.mean(d_rg < t)), float(np.mean(d_gr < t))) for t in FSCORE_THRESHOLDS
    }
    return {
        "cd": float(np.mean(d_rg**2) + np.mean(d_gr**2)),
        "smd": float(0.5 * (d_rg.mean() + d_gr.mean())),
        "hausdorff": float(max(d_rg.max(), d_gr.max())),
        "fscore": _fscore(p, r),
        "precision": p,
        "recall": r,
        "fscore_tau": float(tau),
        **tight,
    }


def _fscore(precision: float, recall: float) -> float:
    return 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0


def _scorable(normals: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(N,) bool: rows with a finite reference and a non-zero normal."""
    return np.isfinite(reference).all(axis=1) & (np.abs(normals).sum(axis=1) > 0)


def orientation_error_rate(normals: np.ndarray, reference: np.ndarray) -> float:
    """Fraction of (N, 3) normals pointing against the (N, 3) reference (negative dot); rows with a
    NaN reference or a zero normal are left out."""
    ok = _scorable(normals, reference)
    return float(np.mean(np.sum(normals[ok] * reference[ok], axis=1) < 0)) if ok.any() else float("nan")


def orientation_flip_rate(normals: np.ndarray, reference: np.ndarray, min_cos: float = 0.5) -> float:
    """Fraction of (N, 3) normals with a flipped sign: pointing against the (N, 3) reference among the
    normals whose line lies within arccos(``min_cos``) (60°) of it. A normal further off (at a crease, the
    adjacent face's normal) has no sign to get wrong: ``orientation_error_rate`` counts it, this does not.
    Rows with a NaN reference or a zero normal are left out."""
    ok = _scorable(normals, reference)
    a = np.asarray(normals[ok], np.float64)
    b = np.asarray(reference[ok], np.float64)
    cos = np.sum(a * b, 1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-30)
    return float(np.mean(cos <= -min_cos)) if ok.any() else float("nan")


def orientation_uncertainty(
    points: np.ndarray, normals: np.ndarray, k: int = 16, per_point: bool = False, neighbours=None
):
    """Orientation confidence without ground truth: the fraction of points whose sign their neighbours do
    not confirm. Agreement a_i = Σ_j <n_i, n_j> / Σ_j |<n_i, n_j>| over the k nearest that lie near its
    tangent plane (``tangent_neighbours``: not across a thin part); a point is uncertain when a_i < 0.5
    (flipped against its neighbourhood, or among neighbours that disagree). 0 on a smooth, consistently
    oriented surface. (N,) bool with ``per_point``. ``neighbours``: ``tangent_neighbours``' result when the
    caller has it (it does not change when signs flip)."""
    idx, near = neighbours if neighbours is not None else tangent_neighbours(points, normals, k)
    bad = np.zeros(len(normals), bool)
    for s in range(0, len(normals), 1 << 16):  # blocks: temporaries of 65k × k × 3
        blk = slice(s, s + (1 << 16))
        dots = np.einsum("nd,nkd->nk", normals[blk], normals[idx[blk]]) * near[blk]
        bad[blk] = dots.sum(1) / np.maximum(np.abs(dots).sum(1), 1e-12) < 0.5
    return bad if per_point else float(bad.mean())
