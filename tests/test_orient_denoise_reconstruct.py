import numpy as np
import pytest

from cmgpipe.core.data import State
from cmgpipe.geometry.closest import closest_on_mesh
from cmgpipe.geometry.metrics import orientation_error_rate, surface_metrics
from cmgpipe.geometry.sampling import sample_mesh
from cmgpipe.geometry.shapes import make_shape
from cmgpipe.models.denoise import bilateral_filter, laplacian_smooth
from cmgpipe.models.orient import orient_mst, orient_oracle, orient_viewpoint
from cmgpipe.models.pca import PCAEstimator
from cmgpipe.models.reconstruct import poisson_meshlab, poisson_open3d
from cmgpipe.stages.corrupt import Corrupt
from cmgpipe.stages.load import LoadShape
from cmgpipe.stages.reconstruct import Reconstruct
from tests.conftest import plane_points, sphere_points


def test_mst_orients_sphere_outward():
    p = sphere_points(5000)
    n = PCAEstimator(k=16).estimate(p)
    flipped = n * np.where(np.random.default_rng(1).random(len(n)) < 0.5, -1, 1)[:, None]
    o = orient_mst(p, flipped.astype(np.float32), k=12)
    assert orientation_error_rate(o, p) < 0.001


def test_viewpoint_and_oracle():
    p = sphere_points(1000)
    n = -p
    assert orientation_error_rate(orient_viewpoint(p, n, np.array([0, 0, 0.0])), -p) == 0
    assert orientation_error_rate(orient_oracle(n, p), p) == 0


def _edge_and_total_error(name, denoise):
    s = Corrupt(noise=0.006).apply(LoadShape(name, 30000).apply(State(seed=0)))
    pts = s.cloud.points
    n = PCAEstimator(k=32).estimate(pts)
    out = denoise(pts, n)
    d_before = closest_on_mesh(s.gt_mesh, pts)[0]
    d_after = closest_on_mesh(s.gt_mesh, out)[0]
    clean = s.clean.points
    # points near a sharp edge: their clean neighbourhood spans faces with different normals
    from cmgpipe.geometry.neighbours import knn

    idx = knn(clean, clean, 24)
    gt = s.clean.gt_normals
    edge = (np.abs(np.einsum("nkd,nd->nk", gt[idx], gt)) < 0.9).any(1)
    return d_before.mean(), d_after.mean(), d_after[edge].mean() / s.unit


@pytest.mark.parametrize("name", ["box", "fandisk"])
def test_bilateral_denoises_and_keeps_edges_better_than_laplacian(name):
    before, bil, bil_edge = _edge_and_total_error(name, lambda p, n: bilateral_filter(p, n, iterations=3)[0])
    _, lap, lap_edge = _edge_and_total_error(name, lambda p, n: laplacian_smooth(p, iterations=3))
    assert bil < 0.7 * before
    assert bil_edge < lap_edge


def test_bilateral_keep_normals_returns_the_input_normals():
    p = plane_points(4000, noise=0.01)
    n = PCAEstimator(k=16).estimate(p) * 3.0  # not unit: returned normalised
    moved, reestimated = bilateral_filter(p, n, iterations=2, reestimate_normals=True)
    kept_p, kept_n = bilateral_filter(p, n, iterations=2, reestimate_normals=True, keep_normals=True)
    assert np.array_equal(kept_p, moved)
    assert np.allclose(kept_n, n / 3.0, atol=1e-6) and not np.allclose(reestimated, n / 3.0, atol=1e-3)


def _radius_shrink(passes, max_shift=None):
    p = sphere_points(6000)
    out, _ = bilateral_filter(p, p.copy(), iterations=passes, k=32, max_shift=max_shift, fit="mean")
    return float(1.0 - np.linalg.norm(out, axis=1).mean())


def test_max_shift_stops_repeated_passes_flattening_a_clean_sphere():
    one, five, capped = _radius_shrink(1), _radius_shrink(5), _radius_shrink(5, max_shift=1.0)
    assert five > 3 * one > 0  # uncapped, each pass pulls a clean convex surface further in
    assert capped < 2 * one and capped < 0.6 * five


def test_max_shift_keeps_the_denoising_of_a_noisy_plane():
    p = plane_points(6000, noise=0.01)
    n = np.tile(np.float32([0, 0, 1]), (len(p), 1))
    free, _ = bilateral_filter(p, n, iterations=3)
    capped, _ = bilateral_filter(p, n, iterations=3, max_shift=1.0)
    before, after_free, after_capped = (float(np.sqrt(np.mean(q[:, 2] ** 2))) for q in (p, free, capped))
    assert after_capped < 0.5 * before and after_capped < 1.25 * after_free


def _sphere_radius_error(fit, n_points, noise):
    """(mean, RMS) of radius − 1 after 3 passes on a unit sphere with radial noise, exact normals."""
    rng = np.random.default_rng(3)
    n = sphere_points(n_points)
    p = (n * (1.0 + noise * rng.normal(size=(len(n), 1)))).astype(np.float32)
    out, _ = bilateral_filter(p, n, iterations=3, k=32, fit=fit)
    r = np.linalg.norm(out, axis=1) - 1.0
    return float(r.mean()), float(np.sqrt(np.mean(r**2)))


@pytest.mark.parametrize("fit", ["quadric", "symmetric"])
def test_curvature_aware_fits_keep_a_clean_sphere_that_the_mean_flattens(fit):
    mean_bias, _ = _sphere_radius_error("mean", 6000, 0.0)
    bias, rms = _sphere_radius_error(fit, 6000, 0.0)
    assert mean_bias < -1e-3  # the weighted mean pulls a convex surface in, pass after pass
    assert abs(bias) < 0.05 * abs(mean_bias) and rms < 0.1 * abs(mean_bias)


@pytest.mark.parametrize("fit, ratio", [("quadric", 0.6), ("symmetric", 0.3)])
def test_curvature_aware_fits_denoise_a_sparse_sphere_better_than_the_mean(fit, ratio):
    before = 0.02
    _, mean_rms = _sphere_radius_error("mean", 3000, before)
    _, rms = _sphere_radius_error(fit, 3000, before)
    assert rms < 0.5 * before and rms < ratio * mean_rms


def test_plane_fit_absorbs_tilted_normals_at_a_border():
    rng = np.random.default_rng(4)
    p = np.c_[rng.uniform(0, 1, (20000, 2)), 0.005 * rng.normal(size=20000)].astype(np.float32)
    tilted = np.tile(np.float32([np.sin(0.2), 0.0, np.cos(0.2)]), (len(p), 1))  # 11.5° off the true normal
    border = p[:, 0] < 0.02  # one-sided neighbourhoods: the mean's height picks up the tilt
    rms = {}
    for fit in ("mean", "plane"):
        out, _ = bilateral_filter(p, tilted, iterations=3, k=32, fit=fit)
        rms[fit] = float(np.sqrt(np.mean(out[border, 2] ** 2)))
    assert rms["plane"] < 0.8 * rms["mean"]


def _slab(n, thickness, noise, seed=0):
    """Points on both faces of a 1 × 1 plate ``thickness`` thick (z = 0 facing down, z = t up), noise
    along z; their exact oriented normals."""
    rng = np.random.default_rng(seed)
    up = rng.random(n) < 0.5
    z = np.where(up, thickness, 0.0) + noise * rng.normal(size=n)
    p = np.c_[rng.uniform(0, 1, (n, 2)), z].astype(np.float32)
    return p, np.c_[np.zeros((n, 2)), np.where(up, 1.0, -1.0)].astype(np.float32), up


def test_oriented_normals_keep_a_plate_thinner_than_the_neighbourhood_from_collapsing():
    t, noise = 0.02, 0.003
    p, n, up = _slab(20000, t, noise)  # 128 neighbours reach 0.045: across the plate
    out = {oriented: bilateral_filter(p, n, oriented=oriented)[0] for oriented in (False, True)}
    gap = {o: float(np.median(z[up, 2]) - np.median(z[~up, 2])) for o, z in out.items()}
    rms = float(np.sqrt(np.mean((out[True][:, 2] - np.where(up, t, 0.0)) ** 2)))
    assert gap[False] < 0.5 * t  # unsigned: the far face pulls each point through the plate
    assert abs(gap[True] - t) < 0.05 * t and rms < 0.3 * noise  # signed: both faces kept, denoised


def test_the_orient_stage_makes_the_denoise_stage_compare_signed_normals():
    from cmgpipe.core.data import PointCloud
    from cmgpipe.stages.denoise import Denoise
    from cmgpipe.stages.normals import EstimateNormals
    from cmgpipe.stages.orient import Orient

    p, n, _ = _slab(3000, 0.05, 0.001)
    state = State(cloud=PointCloud(p, normals=n), scale=1.5)
    assert "oriented" not in Denoise().effective_params(state)
    oriented = Orient("mst").apply(state)
    assert Denoise().effective_params(oriented)["oriented"] is True
    assert Denoise(params={"oriented": False}).effective_params(oriented)["oriented"] is False
    assert "oriented" not in Denoise().effective_params(Orient("none").apply(state))
    assert "oriented" not in Denoise().effective_params(EstimateNormals("pca").apply(oriented))  # new normals


def test_unknown_fit_is_a_config_error():
    from cmgpipe.core.errors import ConfigError
    from cmgpipe.models.denoise import BilateralDenoiser

    with pytest.raises(ConfigError, match="fit"):
        BilateralDenoiser(fit="cubic")


@pytest.mark.parametrize("fn", [poisson_open3d, poisson_meshlab])
def test_poisson_reconstructs_sphere(fn):
    m = make_shape("sphere")
    p, n, _ = sample_mesh(m, 20000, np.random.default_rng(0))
    rec = fn(p, n, depth=6)
    s = surface_metrics(rec, m, samples=20000)
    assert s["smd"] < 0.003 and s["fscore"] > 0.99


def test_depth_out_of_range():
    from cmgpipe.core.errors import ConfigError

    with pytest.raises(ConfigError, match="out of range"):
        Reconstruct(params={"depth": 0}).validate()


def test_auto_orientation_uses_sensor_origin():
    from cmgpipe.core.data import PointCloud
    from cmgpipe.stages.orient import Orient

    p = sphere_points(2000) + np.float32(5.0)
    n = PCAEstimator(k=16).estimate(p)
    st = State(cloud=PointCloud(p, normals=n, origin=np.array([5.0, 5, 5])))
    out = Orient("auto").apply(st)
    # the sensor sits at the centre: every normal must face it (inwards)
    assert orientation_error_rate(out.cloud.normals, -(p - 5.0)) == 0
    assert Orient("auto").summary(out).startswith("propagate with sensor positions")
    assert Orient("auto").summary(out.replace(cloud=out.cloud.replace(origin=None))).startswith("propagate,")
    unseen = Orient("auto").apply(st.replace(cloud=st.cloud.replace(origin=None)))  # no sensor: top faces +z
    assert orientation_error_rate(unseen.cloud.normals, p - 5.0) == 0
