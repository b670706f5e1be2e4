"""The held-out split every accuracy benchmark scores: test and validation shapes, built-in ones
always, the ../shared meshes where that folder exists. Clouds are drawn with ``evaluate``'s seeds,
so a script that loads them itself sees exactly the clouds of ``eval_normals.py``."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import numpy as np

from cmgpipe.app.evaluate import TEST_SEED, VAL_SEED  # noqa: F401  (re-exported for the scripts)

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "meshes"
CAD_SEED = 99  # validation CAD parts; the shipped weights were trained on procedural:cad:8:1


def test_specs() -> List[str]:
    return ["builtin:sphere,cylinder,genus2"] + (
        [str(SHARED / "rocker-arm.obj"), str(SHARED / "libigl_fandisk.off")] if SHARED.exists() else []
    )


def val_specs() -> List[str]:
    return ["builtin:star"] + ([str(SHARED / "spot.obj")] if SHARED.exists() else [])


def cad_specs(parts: int) -> List[str]:
    """The ``parts`` procedural CAD parts the ``select_*`` scripts validate on (none: [])."""
    return [f"procedural:cad:{parts}:{CAD_SEED}"] if parts else []


def thin_plate(thickness: float = 0.03):
    """A closed 1 × 1 × ``thickness`` box mesh (``plate``): two faces closer together than a denoising
    neighbourhood, the thin wall no built-in or validation shape has."""
    import open3d as o3d

    from cmgpipe.core.data import Mesh

    box = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, thickness)
    return Mesh.from_open3d(box, shape=f"plate{thickness:g}")


def cached_normals(
    name: str, params: dict, points: np.ndarray, cache: Optional[Path], key: str
) -> np.ndarray:
    """(N, 3) normals of ``points`` from the registered estimator ``name`` with ``params``, kept as a
    ``.npy`` under ``cache`` (None: not kept) named by ``key``, the estimator, the parameters that change
    its output and, for CMG-Net, its weights' sha256 and a hash of their ``inference`` settings, so neither a
    re-shipped entry nor newly chosen inference settings are read from an older file."""
    from cmgpipe.core.registry import ESTIMATORS

    est = ESTIMATORS.build(name, params)
    f = None
    if cache is not None:
        tag = name
        if name == "cmgnet":
            import hashlib
            import json

            from cmgpipe.models.cmgnet.weights import MODELS, shipped_weights

            path = Path(est.weights or shipped_weights(est.preset))
            settings = dict(est.load()[1].get("inference", {}))
            if est.normal_filter is False:  # the filter's settings do not change unfiltered normals
                settings.pop("normal_filter", None)
            inference = json.dumps(settings, sort_keys=True)
            tag += "_" + MODELS.digest(path)[:16] + "_" + hashlib.sha256(inference.encode()).hexdigest()[:8]
        tag += "".join(f"_{k}{v}" for k, v in sorted(params.items()) if k not in ("device", "weights"))
        f = Path(cache) / f"{key.replace(' ', '_').replace('=', '')}_{tag}.npy"
        if f.exists():
            return np.load(f)
    n = est.estimate(points)
    if f is not None:
        f.parent.mkdir(parents=True, exist_ok=True)
        np.save(f, n)
    return n
