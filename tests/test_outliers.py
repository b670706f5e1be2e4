"""Outlier filters (models/outliers.py) and the outliers stage, against clouds whose outliers are known."""

import json

import numpy as np
import pytest

from cmgpipe.core.errors import ConfigError
from cmgpipe.core.registry import OUTLIER_FILTERS
from cmgpipe.models.outliers import robust_outliers
from tests.conftest import run_cli


def sphere(n, rng, noise=0.0):
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return p + rng.normal(0, noise, p.shape)


def far_from_sphere(m, rng, gap=0.1):
    """m points uniform in the box [-1.2, 1.2]^3, none within ``gap`` of the unit sphere."""
    out = np.empty((0, 3))
    while len(out) < m:
        q = rng.uniform(-1.2, 1.2, size=(4 * m, 3))
        out = np.vstack([out, q[np.abs(np.linalg.norm(q, axis=1) - 1) > gap]])
    return out[:m]


def test_far_outliers_around_a_noisy_sphere_are_found_and_its_points_kept():
    rng = np.random.default_rng(0)
    surface = sphere(40_000, rng, noise=0.004)
    stray = far_from_sphere(400, rng)
    out = robust_outliers(np.vstack([surface, stray]))
    assert out[len(surface) :].mean() > 0.97
    assert out[: len(surface)].sum() <= 4  # the noise's own tail, at most 1 in 10,000


def test_outliers_dense_enough_to_neighbour_each_other_are_found():
    """10 % of the count uniform in the box: each outlier's nearest neighbours are other outliers."""
    rng = np.random.default_rng(1)
    surface = sphere(30_000, rng, noise=0.004)
    stray = far_from_sphere(3000, rng)
    out = robust_outliers(np.vstack([surface, stray]))
    assert out[len(surface) :].mean() > 0.9
    assert out[: len(surface)].mean() < 0.001


def test_density_falling_twentyfold_along_a_scan_is_not_an_outlier():
    """A plane whose density falls as the inverse square of the range (1 to 20x the spacing, as one scanner
    sees a floor): every point is a sample of the surface."""
    rng = np.random.default_rng(2)
    x = rng.uniform(0, 1, 200_000)
    keep = rng.random(200_000) < 1.0 / (1.0 + 19.0 * x) ** 2
    p = np.column_stack([x, rng.uniform(0, 1, 200_000), np.zeros(200_000)])[keep]
    assert len(p) > 5000 and keep[x > 0.9].sum() < keep[x < 0.1].sum() / 50
    assert not robust_outliers(p).any()
    far_end = p[:, 0] > 0.8
    assert OUTLIER_FILTERS.build("statistical").outliers(p)[far_end].mean() > 0.1  # a global test takes it


def test_repeated_positions_share_their_point_s_verdict():
    rng = np.random.default_rng(3)
    pts = np.vstack([sphere(5000, rng, 0.003), far_from_sphere(50, rng)])
    once = robust_outliers(pts)
    many = robust_outliers(np.repeat(pts, 10, axis=0))
    assert once[5000:].all() and not once[:5000].any()
    np.testing.assert_array_equal(many, np.repeat(once, 10))


def test_every_filter_keeps_a_clean_sampled_sphere_and_none_keeps_everything():
    rng = np.random.default_rng(4)
    p = sphere(20_000, rng)
    assert not OUTLIER_FILTERS.build("robust").outliers(p).any()
    assert not OUTLIER_FILTERS.build("none").outliers(np.vstack([p, [[9.0, 9, 9]]])).any()
    flags = OUTLIER_FILTERS.build("radius").outliers(np.vstack([p, [[3.0, 0, 0]]]))
    assert flags[-1] and flags[:-1].mean() < 0.01


@pytest.mark.parametrize(
    "method,params",
    [
        ("robust", {"rounds": 0}),
        ("robust", {"density_ratio": 1.0}),
        ("statistical", {"k": 0}),
        ("radius", {"radius": 0}),
    ],
)
def test_bad_filter_parameters_are_config_errors(method, params):
    with pytest.raises(ConfigError):
        OUTLIER_FILTERS.build(method, params)


def test_reconstruct_removes_stray_points_before_the_surface(tmp_path):
    args = ["reconstruct", "--shape", "sphere", "--points", "20000", "--noise", "0.004", "--outliers", "0.05"]
    args += ["--depth", "6", "--json", "-o"]
    kept = run_cli([*args, str(tmp_path / "kept"), "--outlier-filter", "none"])
    filtered = run_cli([*args, str(tmp_path / "filtered")])
    assert kept.exit_code == 0 and filtered.exit_code == 0, kept.output + filtered.output
    kept, filtered = (json.loads(r.stdout.strip().splitlines()[-1]) for r in (kept, filtered))
    assert "outliers_removed" not in kept and filtered["outliers_removed"] > 500  # none: no stage
    assert filtered["hausdorff"] < kept["hausdorff"] / 2 and filtered["smd"] < kept["smd"]
    stages = json.loads((tmp_path / "filtered" / "report.json").read_text())["stages"]
    assert [s["name"] for s in stages][2] == "outliers"


def test_a_filter_that_would_remove_most_of_the_cloud_is_refused(tmp_path):
    out = tmp_path / "o"
    r = run_cli(
        ["reconstruct", "--shape", "sphere", "--points", "3000", "--outlier-filter", "radius:radius=0.01"]
        + ["-o", str(out)]
    )
    err = r.stderr.strip().splitlines()
    assert r.exit_code == 2 and len(err) == 1 and "does not look like a sampled surface" in err[0]
    assert not out.exists() or not any(out.iterdir())


def test_the_notebook_function_flags_what_the_filter_flags():
    import open3d as o3d

    import cmgpipe

    rng = np.random.default_rng(5)
    pts = np.vstack([sphere(5000, rng, 0.003), far_from_sphere(50, rng)]).astype(np.float32)
    mask = cmgpipe.find_outliers(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64))))
    np.testing.assert_array_equal(mask, robust_outliers(pts))
    assert mask[5000:].all() and cmgpipe.find_outliers(pts, "none").sum() == 0
