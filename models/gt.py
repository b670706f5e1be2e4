"""The ``gt`` estimator: ground-truth surface normals (an upper bound for comparisons).

It cannot work from points alone: the normals stage passes the reference normals (closest
GT-surface point, or nearest clean annotated point) via ``reference``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from cmgpipe.core.errors import InputError
from cmgpipe.core.registry import ESTIMATORS
from cmgpipe.geometry.points import normalize


@ESTIMATORS.register("gt")
@dataclass(frozen=True)
class GroundTruthEstimator:
    """Ground-truth normals (closest GT-surface point, or nearest clean annotated point): an upper bound."""

    name = "gt"
    needs_reference = True

    def estimate(
        self, points: np.ndarray, query: Optional[np.ndarray] = None, reference: Optional[np.ndarray] = None
    ) -> np.ndarray:
        """(N, 3) points and (N, 3) reference normals → (Q, 3) float32 unit normals."""
        if reference is None:
            raise InputError(
                "the 'gt' estimator needs ground truth (a built-in shape, --gt MESH, or PCPNet normals)"
            )
        ref = reference if query is None else reference[query]
        return normalize(np.asarray(ref, np.float32)).astype(np.float32)
