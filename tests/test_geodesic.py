"""Geodesic patches (models/cmgnet/geodesic.py): patches stay on their own sheet where two surfaces
pass closer than the patch radius, and equal the Euclidean patches on a single sheet."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from cmgpipe.core.errors import ConfigError
from cmgpipe.models.cmgnet import native
from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
from cmgpipe.models.cmgnet.geodesic import LIMIT, SLACK, _sheet_knn_scipy, neighbour_graph, sheet_knn
from cmgpipe.models.cmgnet.patches import PatchIndex


def two_sheets(n: int = 3000, gap: float = 0.05, sigma: float = 0.002, seed: int = 0) -> np.ndarray:
    """Two parallel unit squares ``gap`` apart (first n points z ≈ 0, the next n z ≈ gap)."""
    rng = np.random.default_rng(seed)
    p = np.r_[
        np.c_[rng.uniform(0, 1, (n, 2)), np.zeros(n)],
        np.c_[rng.uniform(0, 1, (n, 2)), np.full(n, gap)],
    ]
    return (p + rng.normal(0, sigma, p.shape)).astype(np.float32)


def test_patches_stay_on_their_sheet():
    p = two_sheets()
    q = np.arange(0, 6000, 29)
    euclid = PatchIndex(p).neighbors(q, 200)
    index = PatchIndex(p)
    index.geodesic = 10
    geo = index.neighbors(q, 200)
    other = lambda nb: np.mean((nb >= 3000) != (q[:, None] >= 3000))  # noqa: E731
    assert other(euclid) > 0.3  # the patch radius (~0.14) spans both sheets
    assert other(geo) < 0.2
    assert (geo[:, 0] == q).all()  # the query first, each point once
    assert all(len(set(row)) == 200 for row in geo)
    # nearest first, as the network was trained on
    d = np.linalg.norm(p[geo] - p[q][:, None], axis=-1)
    assert (np.diff(d[:, 1:], axis=1) >= 0).all()


def test_patches_on_one_noisy_sheet_are_the_euclidean_ones():
    rng = np.random.default_rng(1)
    p = np.c_[rng.uniform(0, 1, (5000, 2)), rng.normal(0, 0.01, 5000)].astype(np.float32)
    q = np.arange(0, 5000, 17)
    euclid = PatchIndex(p).neighbors(q, 300)
    index = PatchIndex(p)
    index.geodesic = 10
    geo = index.neighbors(q, 300)
    overlap = np.mean([len(np.intersect1d(a, b)) / 300 for a, b in zip(geo, euclid)])
    assert overlap > 0.999


def test_a_part_smaller_than_a_patch_keeps_its_euclidean_patch():
    rng = np.random.default_rng(2)
    island = rng.normal(5, 0.01, (30, 3))
    p = np.r_[two_sheets(1000), island].astype(np.float32)
    index = PatchIndex(p)
    index.geodesic = 10
    q = np.array([2000, 2010])  # island points: their part has 30 points, the patch 100
    assert (index.neighbors(q, 100) == PatchIndex(p).neighbors(q, 100)).all()


def test_native_and_scipy_give_the_same_patches():
    if native.native_library() is None:
        pytest.skip("no C compiler: the native kernels are not built here")
    p = two_sheets(2000, gap=0.04)
    g = neighbour_graph(p, cKDTree(p), 10)
    q = np.arange(0, 4000, 23)
    r = cKDTree(p).query(p[q], 150)[0][:, -1].astype(np.float32)
    a, ca = sheet_knn(g, q, r, 150)
    b, cb = _sheet_knn_scipy(g, q, LIMIT * r, SLACK * g.edge, 150)
    assert (ca == cb).all() and (ca == 150).all()
    assert (a == b).all()


def test_geodesic_patches_help_cmgnet_between_close_sheets():
    """A plane z = 0 and, 0.04 above its edge x = 0, a sheet tilted 30° away from it: near x = 0 a
    Euclidean patch mixes both; a geodesic one sees only its own sheet."""
    rng = np.random.default_rng(3)
    n = 6000
    a = rng.uniform(0, 1, (n, 2))
    b = rng.uniform(0, 1, (n, 2))
    t = np.tan(np.radians(30))
    p = np.r_[np.c_[a, np.zeros(n)], np.c_[b[:, 0], b[:, 1], 0.04 + t * b[:, 0]]].astype(np.float32)
    q = np.flatnonzero((p[:n, 0] < 0.1) & (np.abs(p[:n, 1] - 0.5) < 0.4))[:150]
    errs = {}
    for degree in (0, 10):
        nrm = CMGNetEstimator(device="cpu", views=1, geodesic=degree).estimate(p, q)
        errs[degree] = np.degrees(np.arccos(np.clip(np.abs(nrm[:, 2]), 0, 1))).mean()
    assert errs[10] < 0.5 * errs[0], errs


@pytest.mark.parametrize("bad", [-1, 1.5, True, "10"])
def test_bad_geodesic_degree_is_a_config_error(bad):
    with pytest.raises(ConfigError, match="geodesic"):
        CMGNetEstimator(geodesic=bad)
