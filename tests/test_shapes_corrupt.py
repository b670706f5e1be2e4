import numpy as np
import pytest

from cmgpipe.core.data import State
from cmgpipe.core.errors import ConfigError
from cmgpipe.geometry.sampling import sample_mesh
from cmgpipe.geometry.shapes import SHAPES, make_shape
from cmgpipe.stages.corrupt import Corrupt, density_mask, gaussian_noise, uniform_outliers
from cmgpipe.stages.load import LoadShape


@pytest.mark.parametrize("name", list(SHAPES))
def test_builtin_shapes_are_valid_meshes(name):
    m = make_shape(name)
    om = m.to_open3d()
    assert len(m.faces) > 0 and m.face_areas.min() >= 0
    assert om.is_edge_manifold()
    if name != "sheet":
        assert om.is_watertight()
        v = m.vertices.astype(np.float64)
        f = m.faces
        volume = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6
        assert volume > 0  # outward-facing normals


def test_genus2_has_genus_two():
    assert make_shape("genus2").to_open3d().euler_poincare_characteristic() == -2


def test_sphere_samples_lie_on_surface_with_radial_normals(rng):
    p, n, _ = sample_mesh(make_shape("sphere"), 5000, rng)
    assert np.abs(np.linalg.norm(p, axis=1) - 1).max() < 2e-3
    assert (
        np.degrees(np.arccos(np.clip((n * p / np.linalg.norm(p, axis=1, keepdims=True)).sum(1), -1, 1))).max()
        < 2
    )


def test_sampling_is_seeded():
    m = make_shape("torus")
    a = sample_mesh(m, 100, np.random.default_rng(3))[0]
    b = sample_mesh(m, 100, np.random.default_rng(3))[0]
    assert np.array_equal(a, b)


def test_unknown_shape_lists_names():
    with pytest.raises(ConfigError, match="valid names: sphere"):
        make_shape("teapot")


def test_noise_sigma_is_fraction_of_diagonal():
    s = LoadShape("box", 20000).apply(State(seed=1))
    noisy = Corrupt(noise=0.01).apply(s)
    d = noisy.cloud.points - s.cloud.points
    assert abs(d.std() / s.unit - 0.01) < 5e-4


def test_density_and_outliers(rng):
    p = rng.uniform(0, 1, (20000, 3)).astype(np.float32)
    keep = density_mask(p, "gradient", rng, keep=0.2)
    left, right = keep[p[:, 0] < 0.1].mean(), keep[p[:, 0] > 0.9].mean()
    assert left > 0.9 and right < 0.35
    stripes = density_mask(p, "stripes", rng, keep=0.25)
    assert 0.55 < stripes.mean() < 0.7
    o = uniform_outliers(p, 0.05, rng)
    assert len(o) == 1000
    assert np.array_equal(gaussian_noise(p, 0.0, rng), p)
