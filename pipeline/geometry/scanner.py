"""Simulated laser scans of a mesh: several scanner positions, error along the viewing ray, density
falling with range, and a small misregistration between the views.

Each scanner sits on a sphere around the mesh (``distance`` × the bbox diagonal from its centre) and
casts rays on a regular angular grid towards it (Open3D RaycastingScene); a hit becomes a point,
moved along its ray by Gaussian range noise of ``range_noise`` × the diagonal × (range / mean range).
Each view is then rigidly perturbed (rotation of ``misalignment`` radians about a random axis through
the centre, translation of ``misalignment`` × the diagonal), as a registration error would.
"""

from __future__ import annotations

from typing import Dict

import numpy as np

from cmgpipe.core.data import Mesh
from cmgpipe.geometry.closest import raycasting_scene


def scanner_positions(center: np.ndarray, radius: float, views: int, rng: np.random.Generator) -> np.ndarray:
    """(V, 3) positions spread around ``center`` (a Fibonacci sphere, randomly rotated, z in [-0.6, 0.9])."""
    i = np.arange(views) + 0.5
    z = 0.9 - 1.5 * i / views
    phi = i * np.pi * (3 - np.sqrt(5)) + rng.uniform(0, 2 * np.pi)
    r = np.sqrt(1 - z * z)
    dirs = np.c_[r * np.cos(phi), r * np.sin(phi), z]
    return center + radius * dirs


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


JUMP = 0.02  # a range step, as a fraction of the diagonal, that makes a ray a silhouette ray
JUMP_MISS = 0.25  # how far behind a silhouette that borders empty space a mixed return may lie


def _mix_silhouettes(t: np.ndarray, normals: np.ndarray, diag: float, chance: float, rng) -> tuple:
    """(side, side) ranges (inf: miss), (side², 3) normals → (side², ) ranges with mixed returns at
    silhouettes, normals NaN there (see ``simulate_scan``)."""
    pad = np.pad(t, 1, constant_values=np.inf)
    behind = np.stack([pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]]).max(0)
    miss = ~np.isfinite(behind)
    with np.errstate(invalid="ignore"):  # inf - inf where the ray itself misses
        edge = np.isfinite(t) & (miss | (behind - t > JUMP * diag))
        mixed = edge & (rng.random(t.shape) < chance)
        far = np.where(miss, t + JUMP_MISS * diag, behind)
        out = np.where(mixed, t + rng.random(t.shape) * (far - t), t).reshape(-1)
    normals = normals.copy()
    normals[mixed.reshape(-1)] = np.nan
    return out, normals


def simulate_scan(
    mesh: Mesh,
    points: int = 60_000,
    views: int = 6,
    range_noise: float = 0.002,
    misalignment: float = 0.001,
    distance: float = 1.5,
    seed: int = 0,
    mixed_pixels: float = 0.0,
) -> Dict[str, np.ndarray]:
    """A merged multi-view scan of ``mesh``, about ``points`` points in all.

    ``mixed_pixels``: the chance that a ray at a silhouette (a grid neighbour misses the part, or hits it
    more than ``JUMP`` of the diagonal further away) returns a range between its own hit and what lies behind
    (the farther neighbour's range, or up to ``JUMP_MISS`` of the diagonal behind when a neighbour misses), as
    a beam that straddles an edge does: the "veil" of points trailing behind silhouettes in real scans. Such
    a point has no surface; its normal is NaN.

    Returns ``points`` (N, 3) float32, ``normals`` (N, 3) float32 (the hit faces' normals, outward for a
    consistently oriented mesh), ``origins`` (N, 3) float32 (the scanner that saw each point, moved
    with its view's misregistration) and ``view`` (N,) int64."""
    import open3d as o3d

    rng = np.random.default_rng(seed)
    v = mesh.vertices.astype(np.float64)
    center = 0.5 * (v.min(0) + v.max(0))
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    radius = distance * diag
    scene = raycasting_scene(mesh)
    positions = scanner_positions(center, radius, views, rng)
    half = np.arcsin(min(0.99, 0.5 * diag / radius)) * 1.1  # the cone that holds the bounding sphere
    side = int(np.ceil(np.sqrt(points / views / 0.35)))  # about a third of a square grid hits the part
    out = {"points": [], "normals": [], "origins": [], "view": []}
    for k, s in enumerate(positions):
        fwd = (center - s) / radius
        up = np.array([0.0, 0.0, 1.0]) if abs(fwd[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        right = np.cross(fwd, up)
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        a = np.tan(np.linspace(-half, half, side))
        gx, gy = np.meshgrid(a, a)
        d = fwd + gx.reshape(-1, 1) * right + gy.reshape(-1, 1) * up
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        rays = np.c_[np.repeat(s[None], len(d), 0), d].astype(np.float32)
        ans = scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t)
        n = ans["primitive_normals"].numpy().astype(np.float64)
        if mixed_pixels > 0:
            t, n = _mix_silhouettes(t.reshape(side, side), n, diag, mixed_pixels, rng)
        t, d, n = t[hit], d[hit], n[hit]
        t_noisy = t + rng.normal(0, range_noise * diag, len(t)) * (t / t.mean())
        p = s + t_noisy[:, None] * d
        rot = _rotation(rng.normal(size=3), misalignment)
        shift = rng.normal(size=3) * misalignment * diag / np.sqrt(3)
        p = (p - center) @ rot.T + center + shift
        out["points"].append(p)
        out["normals"].append(n @ rot.T)
        out["origins"].append(np.repeat(((s - center) @ rot.T + center + shift)[None], len(p), 0))
        out["view"].append(np.full(len(p), k))
    return {
        "points": np.concatenate(out["points"]).astype(np.float32),
        "normals": np.concatenate(out["normals"]).astype(np.float32),
        "origins": np.concatenate(out["origins"]).astype(np.float32),
        "view": np.concatenate(out["view"]).astype(np.int64),
    }
