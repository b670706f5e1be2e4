"""The denoise stage's noise gate: a clean cloud is left as it is, a noisy one is denoised."""

import numpy as np
import pytest

from cmgpipe.core.data import PointCloud, State
from cmgpipe.core.errors import ConfigError
from cmgpipe.core.stage import stage_from_config
from cmgpipe.geometry.neighbours import cloud_noise_ratio
from cmgpipe.stages.denoise import SKIP_BELOW
from tests.conftest import plane_points, sphere_points


@pytest.mark.parametrize("sigma", [0.001, 0.002])  # ratios about 0.01 and 0.04, near the gate
def test_cloud_noise_ratio_of_a_noisy_plane_is_2_sigma2_over_r2(sigma):
    """k-neighbourhoods of n points on a 2 × 2 square have r² = 4k / (π n); a subsample of a quarter
    of the cloud, scaled back, measures the same."""
    n, k = 200_000, 32
    p = plane_points(n, seed=1, noise=sigma)
    expected = 2 * sigma**2 / (4 * k / (np.pi * n))
    assert cloud_noise_ratio(p, k) == pytest.approx(expected, rel=0.25)
    assert cloud_noise_ratio(p, k, max_points=n // 4) == pytest.approx(cloud_noise_ratio(p, k), rel=0.2)
    assert cloud_noise_ratio(plane_points(n, seed=1), k) < 1e-9


def _denoise(points, **params):
    cloud = PointCloud(points, normals=points / np.linalg.norm(points, axis=1, keepdims=True))
    stage = stage_from_config("denoise", params)
    out = stage.apply(State(cloud=cloud, scale=2 * np.sqrt(3)))
    return out, stage.summary(out)


def test_a_clean_sphere_is_left_as_it_is_and_a_noisy_one_is_denoised():
    clean = sphere_points(20_000)
    out, summary = _denoise(clean)
    assert out.metrics["noise_ratio"] < SKIP_BELOW and "skipped" in summary
    assert np.array_equal(out.cloud.points, clean)

    # what the gate saves it from: the mean height pulls points off a curved surface
    forced, _ = _denoise(clean, skip_below=0, params={"fit": "mean"})
    assert np.abs(forced.cloud.points - clean).max() > 1e-4

    rng = np.random.default_rng(2)
    noisy = (clean * (1 + rng.normal(0, 0.03, (len(clean), 1)))).astype(np.float32)
    out, summary = _denoise(noisy)
    assert out.metrics["noise_ratio"] > SKIP_BELOW and "skipped" not in summary

    def off_sphere(p):
        return np.abs(np.linalg.norm(p, axis=1) - 1).mean()

    assert off_sphere(out.cloud.points) < 0.6 * off_sphere(noisy)


def test_a_negative_gate_is_a_config_error():
    with pytest.raises(ConfigError, match="skip_below"):
        stage_from_config("denoise", {"skip_below": -1}).validate()


def test_reconstruct_leaves_a_clean_shape_undenoised_unless_told(tmp_path):
    import json

    from tests.conftest import run_cli

    base = ["--quiet", "reconstruct", "--shape", "sphere", "--points", "20000", "--depth", "6", "--json"]
    reports = {}
    for name, extra in (("gated", []), ("always", ["--denoise-skip-below", "0"])):
        assert run_cli([*base, *extra, "-o", str(tmp_path / name)]).exit_code == 0
        reports[name] = json.loads((tmp_path / name / "report.json").read_text())
    summaries = {
        k: [s for s in r["stages"] if s["type"] == "denoise"][0]["summary"] for k, r in reports.items()
    }
    assert "skipped" in summaries["gated"] and "skipped" not in summaries["always"]
    assert reports["gated"]["metrics"]["smd"] < reports["always"]["metrics"]["smd"]


def test_cmgnet_normals_get_their_own_filter_settings_under_the_users():
    from cmgpipe.stages.denoise import FOR_NORMALS, Denoise

    rng = np.random.default_rng(3)
    p = sphere_points(5000)
    noisy = (p * (1 + rng.normal(0, 0.03, (len(p), 1)))).astype(np.float32)
    cloud = PointCloud(noisy, normals=p, meta={"normals": "cmgnet"})
    state = State(cloud=cloud, scale=2 * np.sqrt(3))
    assert Denoise().effective_params(state) == FOR_NORMALS["cmgnet"]
    assert Denoise(params={"k": 8}).effective_params(state) == {**FOR_NORMALS["cmgnet"], "k": 8}
    pca = state.replace(cloud=cloud.replace(meta={"normals": "pca"}))
    assert Denoise().effective_params(pca) == FOR_NORMALS.get("pca", {})
    assert Denoise(method="laplacian").effective_params(state) == {}
    ran = Denoise(skip_below=0).apply(state)
    assert not np.array_equal(ran.cloud.points, Denoise(skip_below=0).apply(pca).cloud.points)
    # the run's summary names the settings that ran, defaults included
    assert "fit=symmetric, k=64, iterations=2" in Denoise(skip_below=0).summary(ran)
    assert "fit=symmetric, k=128, iterations=3" in Denoise(skip_below=0).summary(pca)


def test_a_cloud_smaller_than_k_is_denoised_with_every_point_as_neighbour():
    rng = np.random.default_rng(4)
    p = sphere_points(60)
    noisy = (p * (1 + rng.normal(0, 0.05, (len(p), 1)))).astype(np.float32)
    out, summary = _denoise(noisy, skip_below=0, params={"k": 500})
    assert out.cloud.points.shape == noisy.shape and np.isfinite(out.cloud.points).all()
    assert "k=60" in summary
