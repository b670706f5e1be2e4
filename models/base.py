"""The protocols of the provider families. Each provider is a frozen dataclass whose fields are its
parameters, registered under a name in its family's registry (``cmgpipe.core.registry``)."""

from __future__ import annotations

from typing import Optional, Protocol, Tuple

import numpy as np

from cmgpipe.core.data import Mesh


class NormalEstimator(Protocol):
    """points (N, 3) float32 → unit normals (Q, 3) float32 at ``query`` (all points when None).

    Normals are unoriented: the sign is arbitrary. A provider with ``needs_reference = True`` is
    also given ``reference`` (N, 3) ground-truth normals.
    """

    def estimate(self, points: np.ndarray, query: Optional[np.ndarray] = None) -> np.ndarray: ...


class Orienter(Protocol):
    """points, normals (N, 3) → normals (N, 3) with consistent signs.

    ``viewpoint`` (3,) is the scan's sensor position when known; a provider with
    ``needs_reference = True`` is also given ``reference`` (N, 3) ground-truth normals.
    """

    def orient(
        self, points: np.ndarray, normals: np.ndarray, viewpoint: Optional[np.ndarray] = None, **kw
    ) -> np.ndarray: ...


class Denoiser(Protocol):
    """points (N, 3), normals (N, 3) or None, ``unit`` (the length of a bbox diagonal) →
    (points (N, 3), normals (N, 3) or None)."""

    needs_normals: bool

    def denoise(
        self, points: np.ndarray, normals: Optional[np.ndarray], unit: float
    ) -> Tuple[np.ndarray, Optional[np.ndarray]]: ...


class Reconstructor(Protocol):
    """Oriented points, normals (N, 3) → a triangle Mesh."""

    def reconstruct(self, points: np.ndarray, normals: np.ndarray) -> Mesh: ...
