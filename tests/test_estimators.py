import numpy as np
import pytest

from cmgpipe.core.errors import ConfigError, InputError
from cmgpipe.geometry.metrics import unoriented_angles_deg
from cmgpipe.geometry.points import check_points
from cmgpipe.models.jet import JetEstimator, jet_normals
from cmgpipe.models.pca import PCAEstimator
from tests.conftest import plane_points, sphere_points


@pytest.mark.parametrize("est", [PCAEstimator(k=16), JetEstimator(k=24)])
def test_sphere_normals_are_positions(est):
    p = sphere_points(20000)
    n = est.estimate(p)
    assert n.shape == p.shape and n.dtype == np.float32
    assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-5)
    assert np.percentile(unoriented_angles_deg(n, p), 99) < 3.0


@pytest.mark.parametrize("est", [PCAEstimator(k=16), PCAEstimator(k=64, radius=0.03), JetEstimator(k=24)])
def test_plane_normals_are_constant(est):
    n = est.estimate(plane_points(3000))
    assert unoriented_angles_deg(n, np.tile([0, 0, 1], (len(n), 1))).max() < 1e-2


def test_jet_beats_pca_on_curved_surface_with_same_k():
    p = sphere_points(3000)
    e_pca = unoriented_angles_deg(PCAEstimator(k=40).estimate(p), p).mean()
    e_jet = unoriented_angles_deg(JetEstimator(k=40).estimate(p), p).mean()
    assert e_jet < 0.5 * e_pca


def test_jet_exact_on_quadric_patch():
    r = np.random.default_rng(0)
    uv = r.uniform(-0.1, 0.1, (1, 30, 2))
    uv[:, 0] = 0
    w = 0.3 * uv[..., 0] ** 2 - 0.2 * uv[..., 0] * uv[..., 1] + 0.5 * uv[..., 1] ** 2 + 0.1 * uv[..., 0]
    n = jet_normals(np.concatenate([uv, w[..., None]], -1), degree=2)
    expected = np.array([-0.1, 0.0, 1.0]) / np.linalg.norm([-0.1, 0, 1])
    # near-exact (the fit runs in the tilted PCA frame, where the quadric is only nearly polynomial)
    assert unoriented_angles_deg(n, expected[None])[0] < 0.05
    from cmgpipe.geometry.neighbours import pca_normals_from_neighbors

    pca = pca_normals_from_neighbors(np.concatenate([uv, w[..., None]], -1))
    assert unoriented_angles_deg(pca, expected[None])[0] > 0.5


def test_query_subset_matches_full():
    p = sphere_points(2000)
    q = np.array([3, 17, 999])
    for est in (PCAEstimator(k=16), JetEstimator(k=16)):
        full = est.estimate(p)
        part = est.estimate(p, q)
        assert unoriented_angles_deg(part, full[q]).max() < 1e-3


def test_bad_point_sets():
    with pytest.raises(InputError, match="fewer"):
        PCAEstimator(k=16).estimate(sphere_points(10))
    with pytest.raises(InputError, match="collinear"):
        check_points(np.c_[np.arange(50), np.arange(50), np.arange(50)])
    with pytest.raises(InputError, match="equal"):
        check_points(np.ones((50, 3)))
    with pytest.raises(InputError, match="NaN"):
        check_points(np.full((50, 3), np.nan))
    with pytest.raises(ConfigError):
        JetEstimator(k=4, degree=2)
