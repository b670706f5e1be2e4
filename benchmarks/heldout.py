"""The held-out split every accuracy benchmark scores: test and validation shapes, built-in ones
always, the ../shared meshes where that folder exists. Clouds are drawn with ``evaluate``'s seeds,
so a script that loads them itself sees exactly the clouds of ``eval_normals.py``."""

from __future__ import annotations

from pathlib import Path
from typing import List

from cmgpipe.app.evaluate import TEST_SEED, VAL_SEED  # noqa: F401  (re-exported for the scripts)

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "meshes"


def test_specs() -> List[str]:
    return ["builtin:sphere,cylinder,genus2"] + (
        [str(SHARED / "rocker-arm.obj"), str(SHARED / "libigl_fandisk.off")] if SHARED.exists() else []
    )


def val_specs() -> List[str]:
    return ["builtin:star"] + ([str(SHARED / "spot.obj")] if SHARED.exists() else [])
