"""PCPNet-style density variants: the sampling density along the chosen axis, and their table columns."""

import numpy as np
import pytest

from cmgpipe.app.evaluate import evaluate, markdown_table
from cmgpipe.core.data import Mesh
from cmgpipe.core.errors import ConfigError
from cmgpipe.geometry.sampling import sample_mesh_varying_density
from cmgpipe.models.pca import PCAEstimator


def unit_square() -> Mesh:
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    return Mesh(v, np.array([[0, 1, 2], [0, 2, 3]], np.int64))


def test_stripes_alternate_full_and_low_density_along_the_axis():
    pts, nrm, _ = sample_mesh_varying_density(
        unit_square(), 40_000, "stripes", np.random.default_rng(0), low=0.1, axis=[1, 0, 0]
    )
    assert pts.shape == (40_000, 3) and np.allclose(np.abs(nrm[:, 2]), 1)  # the plane's exact normal
    counts = np.histogram(pts[:, 0], bins=8, range=(0, 1))[0]
    ratio = counts[1::2].sum() / counts[0::2].sum()
    assert 0.08 < ratio < 0.12
    assert np.ptp(np.histogram(pts[:, 1], bins=8, range=(0, 1))[0]) < 0.1 * len(pts) / 8  # uniform across


def test_gradient_falls_linearly_from_full_to_low_density():
    pts, _, _ = sample_mesh_varying_density(
        unit_square(), 40_000, "gradient", np.random.default_rng(1), low=0.1, axis=[0, 1, 0]
    )
    counts = np.histogram(pts[:, 1], bins=10, range=(0, 1))[0].astype(float)
    expected = 1 - 0.9 * (np.arange(10) + 0.5) / 10  # the keep probability at each bin's centre
    assert np.allclose(counts / counts.sum(), expected / expected.sum(), atol=0.01)


def test_bad_density_variant_is_a_config_error():
    with pytest.raises(ConfigError, match="stripes, gradient"):
        sample_mesh_varying_density(unit_square(), 100, "checkerboard", np.random.default_rng(0))


def test_evaluate_scores_density_variants_as_their_own_columns():
    res = evaluate(
        ["builtin:sphere"],
        ["builtin:sphere"],
        {"pca k=8": PCAEstimator(k=8)},
        points=3000,
        queries=200,
        noise_levels=(0.0,),
        pca_ks=(8, 32),
        density=("stripes", "gradient"),
    )
    assert list(res["table"]["pca k=8"]) == ["0", "stripes", "gradient"]
    assert set(res["pca_best_k"]) == {"0", "stripes", "gradient"}
    for col in ("stripes", "gradient"):  # noise-free: RMSE and CND are the same figure
        row = res["table"]["pca (val. k)"][col]
        assert row["rmse"] == row["cnd"] < 5
    md = markdown_table(res)
    assert "stripes CND" in md and "σ=stripes" not in md
