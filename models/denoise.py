"""Normal-guided denoising: bilateral point filtering (Digne & de Franchis 2017, with a normal-
similarity range kernel), and plain Laplacian smoothing as the baseline it is measured against.

Bilateral step for point p_i with unit normal n_i and its k nearest neighbours p_j:
    h_ij = <n_i, p_j − p_i>                                  (offset to p_i's tangent plane)
    w_ij = exp(−|p_j − p_i|² / 2σ_s²) · exp(−((1 − |<n_i, n_j>|) / (1 − cos σ_n))²)
    p_i ← p_i + (Σ_j w_ij h_ij / Σ_j w_ij) · n_i
The normal kernel stops neighbours across a sharp edge from pulling the point, so edges survive;
Laplacian smoothing moves each point to its neighbours' mean and rounds them off.
``fit="symmetric"`` takes h_ij = ½<n_i + n_j, p_j − p_i> (n_j signed to agree with n_i): the mean
of p_j's height over p_i's tangent plane and p_i's depth under p_j's. The two carry opposite curvature
terms (on a sphere they cancel exactly: the chord is orthogonal to n_i + n_j), so repeated passes no
longer shrink curved parts, at the cost of the mean's one pass over neighbours.
``fit="plane"`` / ``"quadric"`` replaces the weighted mean of h_ij by the height at p_i of a weighted
least-squares fit h ≈ a + b·u + c·v (+ d·u² + e·uv + f·v²) over the neighbours' tangent coordinates
(u, v) (a local height field, as in jet fitting / MLS projection): p_i moves by a. The linear terms
absorb a tilted n_i and one-sided neighbourhoods (scan borders, holes), the quadratic ones curvature,
which the mean pulls flat by about κr²/4 every pass.
``oriented``: the normals' signs are meaningful (an orient stage ran), so the normal kernel compares
<n_i, n_j> itself, not its magnitude: the far side of a thin wall (n_j ≈ −n_i) no longer pulls p_i
through the wall, which otherwise collapses walls thinner than the neighbourhood.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from cmgpipe.core.errors import ConfigError
from cmgpipe.core.registry import DENOISERS
from cmgpipe.geometry.neighbours import knn, pca_normals_from_neighbors
from cmgpipe.geometry.points import normalize, spatial_order

PAIRS = 2_097_152  # (point, neighbour) pairs per block of a pass: blocks of PAIRS // k points
FITS = {"mean": 1, "symmetric": 1, "plane": 3, "quadric": 6}  # height model → its number of coefficients
RIDGE = 1e-2  # pull of the non-constant coefficients towards 0 (a thin neighbourhood falls back to the mean)


def auto_sigma_spatial(points: np.ndarray, idx: np.ndarray) -> float:
    """Default spatial sigma: the median distance to the k-th neighbour, halved (density-adaptive)."""
    far = np.linalg.norm(points[idx[:, -1]] - points, axis=1)
    return float(np.median(far)) / 2.0


def adaptive_sigma(points: np.ndarray, k: int, samples: int = 20_000) -> float:
    """The bilateral filter's adaptive spatial sigma (half the median k-th neighbour distance) from a
    random sample of query points against the whole cloud, for one sigma shared by every tile."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    n = len(points)
    if n <= 2_000_000:
        p = np.asarray(points, np.float64)
        tree, q = cKDTree(p), p[rng.choice(n, size=min(samples, n), replace=False)]
    else:  # a big cloud: a random fifth of it stands in for the whole, distances rescaled
        keep = np.sort(rng.choice(n, size=n // 5, replace=False))
        p = np.asarray(points[keep], np.float64)
        tree, q = cKDTree(p), p[rng.choice(len(p), size=samples, replace=False)]
    d, _ = tree.query(q, k=k)
    scale = 1.0 if n <= 2_000_000 else 1 / np.sqrt(5)  # surface density: spacing ∝ 1/√density
    return float(np.median(d[:, -1])) * scale / 2.0


def bilateral_filter(
    points: np.ndarray,
    normals: np.ndarray,
    iterations: int = 3,
    k: int = 128,
    sigma_spatial: Optional[float] = None,
    sigma_normal_deg: float = 25.0,
    reestimate_normals: bool = False,
    normal_k: int = 32,
    keep_normals: bool = False,
    max_shift: Optional[float] = None,
    fit: str = "symmetric",
    oriented: bool = False,
) -> tuple:
    """Bilateral point filtering. points, normals (N, 3) → (points (N, 3), normals (N, 3)).

    ``sigma_spatial`` is absolute (None: density-adaptive); normals may be unoriented.
    ``reestimate_normals``: PCA normals of the moved points (``normal_k`` neighbours, signs kept) guide
    the next pass and are returned, unless ``keep_normals``: then the input normals are returned (the
    re-estimated ones only guide the filter). ``max_shift``: no point ends farther from where it started
    than this many times its spread, the weighted RMS offset of its neighbours from its tangent plane in
    the first pass (what noise can explain; on a clean curved surface that is about one pass of the
    curvature's pull, so repeated passes stop flattening it). ``fit``: the height model (module
    docstring; a key of ``FITS``). ``oriented``: opposite normals do not count as similar (module
    docstring). Time and memory grow linearly with N: the
    points are visited in Morton order (neighbourhood gathers stay in cache) and each pass runs over
    blocks of ``PAIRS // k`` points (temporaries of about ``PAIRS`` pairs, not N × k).
    """
    order = spatial_order(points)
    p = np.asarray(points, np.float32)[order]
    n = normalize(np.asarray(normals, np.float32)[order])
    start = p
    spread = None if max_shift is None else np.empty(len(p), np.float32)  # measured in the first pass
    k = min(int(k), len(p))
    rows = max(1, PAIRS // k)
    for it in range(int(iterations)):
        idx = knn(p, p, k)
        s = sigma_spatial if sigma_spatial else auto_sigma_spatial(p, idx)
        moved = np.empty_like(p)
        for b in range(0, len(p), rows):
            blk = slice(b, b + rows)
            if spread is not None and it == 0:
                moved[blk], spread[blk] = bilateral_step_rows(
                    p, n, idx[blk], blk, s, sigma_normal_deg, True, fit, oriented
                )
            else:
                moved[blk] = bilateral_step_rows(
                    p, n, idx[blk], blk, s, sigma_normal_deg, fit=fit, oriented=oriented
                )
        p = moved if spread is None else _capped(start, moved, max_shift * spread)
        del idx
        if reestimate_normals:
            nb = knn(p, p, min(normal_k, len(p)))
            for b in range(0, len(p), rows):
                blk = slice(b, b + rows)
                new = pca_normals_from_neighbors(p[nb[blk]])
                n[blk] = np.where((np.sum(new * n[blk], axis=1) < 0)[:, None], -new, new)
    out_n = normalize(np.asarray(normals, np.float32)) if keep_normals else _unsorted(n, order)
    return _unsorted(p, order), out_n


def _unsorted(a: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Rows of ``a`` (in the ``order`` permutation) back in their original order."""
    out = np.empty_like(a)
    out[order] = a
    return out


def _capped(start: np.ndarray, moved: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """(N, 3) ``moved`` points pulled back towards ``start`` so that none is farther than its (N,) limit."""
    d = moved - start
    norm = np.linalg.norm(d, axis=1)
    f = np.minimum(1.0, limit / np.maximum(norm, 1e-30)).astype(np.float32)
    return (start + d * f[:, None]).astype(np.float32)


def bilateral_step_rows(
    points: np.ndarray,
    normals: np.ndarray,
    idx: np.ndarray,
    rows: slice,
    sigma_s: float,
    sigma_n_deg: float,
    spread: bool = False,
    fit: str = "symmetric",
    oriented: bool = False,
):
    """One bilateral iteration (module docstring) for the points ``rows`` only. points, normals (N, 3);
    idx (R, k) the rows' neighbours → their new (R, 3) points, and with ``spread`` also (R,) the weighted
    RMS of the neighbours' offsets from each row's tangent plane."""
    d = points[idx] - points[rows, None, :]
    nr = normals[rows]
    h = np.einsum("nkd,nd->nk", d, nr)
    ws = np.exp(-np.einsum("nkd,nkd->nk", d, d) / (2.0 * sigma_s**2))
    nb = normals[idx]
    dots = np.einsum("nkd,nd->nk", nb, nr)
    agree = dots if oriented else np.abs(dots)
    wn = np.exp(-(((1.0 - agree) / (1.0 - np.cos(np.radians(sigma_n_deg)))) ** 2))
    w = ws * wn
    wsum = np.maximum(w.sum(1), 1e-12)
    if fit == "symmetric":  # ½<n_i + n_j, d>, n_j signed like n_i: the two planes' curvature terms cancel
        hj = np.sign(dots) * np.einsum("nkd,nkd->nk", d, nb)
        delta = (w * 0.5 * (h + hj)).sum(1) / wsum
    elif fit == "mean":
        delta = (w * h).sum(1) / wsum
    else:
        delta = fitted_height(d, nr, h, w, sigma_s, FITS[fit])
    new = (points[rows] + delta[:, None] * nr).astype(np.float32)
    return (new, np.sqrt((w * h * h).sum(1) / wsum).astype(np.float32)) if spread else new


def fitted_height(
    d: np.ndarray, n: np.ndarray, h: np.ndarray, w: np.ndarray, scale: float, terms: int
) -> np.ndarray:
    """Height at the origin of a weighted least-squares height field. d (R, k, 3) neighbour offsets,
    n (R, 3) unit normals, h (R, k) heights <n, d>, w (R, k) weights; ``terms`` 3 (plane) or 6
    (quadric) in tangent coordinates divided by ``scale`` → (R,) fitted heights. A ridge of ``RIDGE`` ×
    Σw on the non-constant coefficients keeps degenerate neighbourhoods (collinear, few weighted
    neighbours) solvable; it leaves them the weighted mean."""
    helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]]).astype(np.float32)
    t1 = normalize(np.cross(n, helper))
    t2 = np.cross(n, t1)
    u = np.einsum("nkd,nd->nk", d, t1) / scale
    v = np.einsum("nkd,nd->nk", d, t2) / scale
    cols = [np.ones_like(u), u, v, u * u, u * v, v * v][:terms]
    x = np.stack(cols, axis=2).astype(np.float64)  # (R, k, terms)
    xw = x * w[:, :, None]
    a = np.einsum("nki,nkj->nij", xw, x)
    a[:, np.arange(1, terms), np.arange(1, terms)] += RIDGE * w.sum(1)[:, None]
    rhs = np.einsum("nki,nk->ni", xw, h)
    return np.linalg.solve(a, rhs[:, :, None])[:, 0, 0].astype(np.float32)


def laplacian_smooth(points: np.ndarray, iterations: int = 3, k: int = 16, lam: float = 0.5) -> np.ndarray:
    """Move each of (N, 3) points a fraction ``lam`` towards the mean of its k neighbours (Morton order,
    blocks of ``PAIRS // k`` points, as ``bilateral_filter``)."""
    order = spatial_order(points)
    p = np.asarray(points, np.float32)[order]
    k = min(int(k), len(p))
    rows = max(1, PAIRS // k)
    for _ in range(int(iterations)):
        idx = knn(p, p, k)
        moved = np.empty_like(p)
        for b in range(0, len(p), rows):
            blk = slice(b, b + rows)
            moved[blk] = (1 - lam) * p[blk] + lam * p[idx[blk]].mean(axis=1)
        p = moved
    return _unsorted(p, order)


@DENOISERS.register("bilateral")
@dataclass(frozen=True)
class BilateralDenoiser:
    """Bilateral point filtering guided by the normals (edges survive).

    Args:
        iterations: filter passes. k: neighbours per point (k and fit: benchmarks/select_denoise.py,
            docs/results.md; the denoise stage sets its own for CMG-Net's normals).
        sigma_spatial: spatial kernel width as a fraction of the bbox diagonal; None = density-adaptive.
        sigma_normal_deg: normal kernel width in degrees.
        reestimate_normals: re-estimate PCA normals between iterations (signs kept) and return them. Off by
            default: the estimator's normals guide every pass and go on to Poisson, which gave the
            better surfaces from PCA and CMG-Net normals on the validation shapes
            (benchmarks/select_denoise.py).
        keep_normals: return the input normals (the estimator's) with the moved points instead of the
            re-estimated PCA normals.
        max_shift: cap on each point's total move, in units of its neighbours' RMS offset from its
            tangent plane (``bilateral_filter``); None: no cap.
        fit: the height each point moves to: ``mean`` (the neighbours' weighted mean offset from its
            tangent plane), ``symmetric`` (the mean of the offsets from its plane and theirs), ``plane``
            or ``quadric`` (a weighted local height-field fit); module docstring.
        oriented: the normals are oriented, so opposite normals (the two sides of a thin wall) do not
            count as similar; the denoise stage sets it after an orient stage.
    """

    iterations: int = 3
    k: int = 128
    sigma_spatial: Optional[float] = None
    sigma_normal_deg: float = 25.0
    reestimate_normals: bool = False
    keep_normals: bool = False
    max_shift: Optional[float] = None
    fit: str = "symmetric"
    oriented: bool = False
    needs_normals = True

    def __post_init__(self):
        if self.iterations < 0 or self.k < 2:
            raise ConfigError("denoise bilateral: iterations >= 0 and k >= 2 required")
        if self.sigma_spatial is not None and not self.sigma_spatial > 0:
            raise ConfigError("denoise bilateral: sigma_spatial must be positive (or null: adaptive)")
        if self.max_shift is not None and not self.max_shift > 0:
            raise ConfigError("denoise bilateral: max_shift must be positive (or null: no cap)")
        if not 0 < self.sigma_normal_deg < 180:
            raise ConfigError("denoise bilateral: sigma_normal_deg must be in (0, 180)")
        if self.fit not in FITS:
            raise ConfigError(f"denoise bilateral: fit must be one of {', '.join(FITS)}, not {self.fit!r}")

    def denoise(self, points, normals, unit: float):
        sigma = self.sigma_spatial * unit if self.sigma_spatial else None
        return bilateral_filter(
            points,
            normals,
            self.iterations,
            self.k,
            sigma,
            self.sigma_normal_deg,
            self.reestimate_normals,
            keep_normals=self.keep_normals,
            max_shift=self.max_shift,
            fit=self.fit,
            oriented=self.oriented,
        )


@DENOISERS.register("laplacian")
@dataclass(frozen=True)
class LaplacianDenoiser:
    """Laplacian smoothing: each point moves ``lam`` of the way to its ``k`` neighbours' mean (baseline)."""

    iterations: int = 3
    k: int = 32
    lam: float = 0.5
    needs_normals = False

    def __post_init__(self):
        if self.iterations < 0 or self.k < 2:
            raise ConfigError("denoise laplacian: iterations >= 0 and k >= 2 required")
        if not 0 < self.lam <= 1:
            raise ConfigError("denoise laplacian: lam must be in (0, 1]")

    def denoise(self, points, normals, unit: float):
        return laplacian_smooth(points, self.iterations, self.k, self.lam), normals
