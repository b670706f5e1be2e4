import numpy as np
import pytest

from cmgpipe.geometry.metrics import unoriented_angles_deg
from cmgpipe.geometry.neighbours import knn
from cmgpipe.geometry.normal_filter import (
    bilateral_normal_filter,
    filtered_at,
    pass_seconds_per_row,
    query_rings,
)


def noisy_plane_normals(n=4000, spread_deg=10.0, seed=0):
    rng = np.random.default_rng(seed)
    pts = np.c_[rng.random((n, 2)), np.zeros(n)].astype(np.float32)
    tilt = rng.normal(scale=np.radians(spread_deg), size=(n, 2))
    nrm = np.c_[tilt, np.ones(n)]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    signs = np.where(rng.random(n) < 0.5, -1.0, 1.0)[:, None]  # unoriented input
    return pts, (nrm * signs).astype(np.float32)


def test_filter_pulls_scattered_plane_normals_towards_the_plane_normal():
    pts, nrm = noisy_plane_normals()
    z = np.tile([0, 0, 1.0], (len(pts), 1))
    before = unoriented_angles_deg(nrm, z).mean()
    after = unoriented_angles_deg(bilateral_normal_filter(pts, nrm, k=16, angle_deg=30), z).mean()
    assert after < 0.5 * before
    twice = bilateral_normal_filter(pts, nrm, k=16, angle_deg=30, iterations=2)
    assert unoriented_angles_deg(twice, z).mean() < after
    assert np.allclose(np.linalg.norm(twice, axis=1), 1, atol=1e-5)


def test_filter_keeps_a_right_angle_crease_sharp():
    rng = np.random.default_rng(1)
    u = rng.random((3000, 2))
    floor = np.c_[u[:1500, 0], u[:1500, 1] * 0.5, np.zeros(1500)]  # y in [0, 0.5], normal z
    wall = np.c_[u[1500:, 0], np.full(1500, 0.5), u[1500:, 1] * 0.5]  # y = 0.5, normal y
    pts = np.r_[floor, wall].astype(np.float32)
    nrm = np.r_[np.tile([0, 0, 1.0], (1500, 1)), np.tile([0, 1.0, 0], (1500, 1))].astype(np.float32)
    out = bilateral_normal_filter(pts, nrm, k=16, angle_deg=30, iterations=2)
    assert unoriented_angles_deg(out, nrm).max() < 0.5  # 90° neighbours weigh exp(−9)


def test_filter_ignores_the_input_signs():
    pts, nrm = noisy_plane_normals(seed=2)
    flip = np.where(np.random.default_rng(3).random(len(pts)) < 0.5, -1.0, 1.0)[:, None].astype(np.float32)
    a = bilateral_normal_filter(pts, nrm, k=8)
    b = bilateral_normal_filter(pts, nrm * flip, k=8)
    assert unoriented_angles_deg(a, b).max() < 1e-2


@pytest.mark.parametrize("iterations", [1, 2])
def test_query_rows_equal_the_whole_cloud_filter_and_ask_only_for_their_rings(iterations):
    pts, nrm = noisy_plane_normals(n=3000, seed=4)
    query = np.random.default_rng(5).choice(len(pts), 50, replace=False)
    asked = []

    def estimate(idx):
        asked.append(len(idx))
        return nrm[idx]

    at = filtered_at(pts, query, estimate, k=8, angle_deg=30, iterations=iterations)
    whole = bilateral_normal_filter(pts, nrm, k=8, angle_deg=30, iterations=iterations)[query]
    assert unoriented_angles_deg(at, whole).max() < 1e-3
    assert len(asked) == 1 and asked[0] <= 50 * 8**iterations and asked[0] < len(pts)
    rings = query_rings(pts, query, 8, iterations)  # tables built ahead (a time budget's order)
    ahead = filtered_at(pts, query, estimate, k=8, angle_deg=30, iterations=iterations, rings=rings)
    assert np.array_equal(ahead, at) and asked[1] == asked[0]
    nb = knn(pts, pts, 8).astype(np.int32)
    given = bilateral_normal_filter(pts, nrm, k=8, angle_deg=30, iterations=iterations, neighbours=nb)
    assert np.array_equal(given[query], whole)
    assert 0 < pass_seconds_per_row(pts, nb) < 1e-3


def test_mismatched_normals_are_refused():
    with pytest.raises(ValueError, match="normals"):
        bilateral_normal_filter(np.zeros((5, 3)), np.zeros((4, 3)))
