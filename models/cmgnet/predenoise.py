"""Denoising the noisiest clouds before the network (``inference.pre_denoise`` in a weights entry).

At PCPNet's higher noise levels a patch of a 100k-point cloud is about half as thick as it is wide, and
the network reads that thickness as shape. One bilateral pass (``models/denoise.py``) guided by PCA
normals of ``pca_k`` neighbours moves each point along that normal to the weighted mean height of its
``k`` neighbours whose normals lie within ``angle_deg`` of its own: the normal-direction noise shrinks
while neighbours across a crease hardly pull. The network then estimates the normals at the moved
points, and point i keeps normal i. Only clouds whose noise ratio (``cloud_noise_ratio``, 32 neighbours)
reaches the entry's ``gate`` are moved; the spatial sigma is half the median distance to the k-th
neighbour (``denoise.adaptive_sigma``), fixed once per cloud so that tiles move points as the whole
cloud would.
"""

from __future__ import annotations

import numpy as np

from cmgpipe.core.errors import ConfigError

KEYS = ("pca_k", "k", "angle_deg", "fit")  # a setting; a decided one adds "sigma" (absolute)
DEFAULTS = {"pca_k": 256, "k": 128, "angle_deg": 25.0, "fit": "symmetric"}  # True with no entry setting


def entry_setting(meta: dict) -> dict:
    """The pre-denoising an entry's metadata asks for (``inference.pre_denoise``: ``KEYS`` and ``gate``);
    {} when it names none."""
    d = dict(meta.get("inference", {}).get("pre_denoise", {}))
    return {key: d[key] for key in (*KEYS, "gate") if key in d}


def entry_filter(meta: dict) -> dict:
    """The normal filter an entry names for the points its pass moved
    (``inference.pre_denoise.normal_filter``: ``k``, ``angle_deg``, ``iterations``, chosen on moved
    validation clouds; the pass lowers a cloud's noise ratio, so the filter's own gates would give it a
    weaker tier); {} when it names none."""
    d = meta.get("inference", {}).get("pre_denoise", {}).get("normal_filter", {})
    return {key: d[key] for key in ("k", "angle_deg", "iterations") if key in d}


def check_setting(d: dict) -> dict:
    """``d`` (keys of ``KEYS`` and ``sigma``) completed from ``DEFAULTS`` and checked → a setting."""
    from cmgpipe.models.denoise import FITS

    unknown = set(d) - {*KEYS, "sigma"}
    if unknown:
        raise ConfigError(f"cmgnet: pre_denoise takes {', '.join((*KEYS, 'sigma'))}, not {sorted(unknown)}")
    out = {**DEFAULTS, **d}
    if int(out["pca_k"]) < 3 or int(out["k"]) < 2:
        raise ConfigError("cmgnet: pre_denoise needs pca_k >= 3 and k >= 2")
    if not 0 < float(out["angle_deg"]) < 180 or out["fit"] not in FITS:
        raise ConfigError(
            f"cmgnet: pre_denoise angle_deg must lie in (0, 180) and fit be one of {', '.join(FITS)}"
        )
    if "sigma" in out and not float(out["sigma"]) > 0:
        raise ConfigError("cmgnet: pre_denoise sigma must be positive")
    return out


def decide(points: np.ndarray, setting: dict) -> dict:
    """A ``check_setting`` result with the cloud's spatial ``sigma`` fixed (one value for all its tiles);
    ``setting`` may hold ``gate``, which the decision has already used."""
    from cmgpipe.models.denoise import adaptive_sigma

    s = check_setting({key: v for key, v in setting.items() if key != "gate"})
    if "sigma" not in s:
        s["sigma"] = adaptive_sigma(points, min(int(s["k"]), len(points)))
    return s


def bilateral_params(setting: dict) -> dict:
    """The ``bilateral`` denoiser's parameters (``models/denoise.py``, unit 1) for a decided setting."""
    return {
        "iterations": 1,
        "k": int(setting["k"]),
        "sigma_spatial": float(setting["sigma"]),
        "sigma_normal_deg": float(setting["angle_deg"]),
        "fit": setting["fit"],
    }


def pre_denoise(
    points: np.ndarray, pca_k: int, k: int, angle_deg: float, fit: str, sigma: float
) -> np.ndarray:
    """(N, 3) points → (N, 3) float32 points after one PCA-guided bilateral pass (module docstring), for a
    ``decide`` result's settings (``sigma``: the spatial kernel's width, absolute)."""
    from cmgpipe.core.registry import DENOISERS
    from cmgpipe.models.pca import PCAEstimator

    pts = np.asarray(points, np.float32)
    if len(pts) < 3:
        return pts.copy()
    setting = {"k": min(int(k), len(pts)), "angle_deg": angle_deg, "fit": fit, "sigma": sigma}
    normals = PCAEstimator(k=max(min(int(pca_k), len(pts)), 3)).estimate(pts)
    moved, _ = DENOISERS.build("bilateral", bilateral_params(setting)).denoise(pts, normals, 1.0)
    return np.asarray(moved, np.float32)
