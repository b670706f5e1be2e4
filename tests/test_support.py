"""Density-aware patch support (models/cmgnet/support.py) against analytic ground truth."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from cmgpipe.core.errors import ConfigError
from cmgpipe.models.cmgnet.patches import PatchIndex
from cmgpipe.models.cmgnet.support import (
    choose_scale,
    keep_mask,
    median_noise_ratio,
    narrow_scale,
    narrowed_support,
    noise_ratio,
)


def noisy_plane(n: int, sigma: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-1, 1, (n, 2)), rng.normal(0, sigma, n)].astype(np.float32)


def test_noise_ratio_is_zero_on_a_plane_and_unbounded_in_a_ball():
    plane = noisy_plane(5000, 0.0)
    nb = PatchIndex(plane).neighbors(np.arange(0, 5000, 50), 100)
    assert np.abs(noise_ratio(plane, nb)).max() < 1e-12
    ball = np.random.default_rng(1).normal(size=(5000, 3))
    nb = np.random.default_rng(2).choice(5000, size=(10, 4000))
    assert (noise_ratio(ball, nb) > 3).all()  # λ1 ≈ λ2 ≈ λ3: far above any surface's


@pytest.mark.parametrize("sigma", [0.002, 0.01])
def test_noise_ratio_of_a_noisy_plane_is_2_sigma2_over_r2(sigma):
    """On a plane with noise σ, a k-patch of n points in area 4 has radius r = sqrt(4k / (π n)):
    the ratio is 2σ²/r², and keeping a quarter of the points (4× the area) divides it by 4."""
    n, k = 100_000, 400
    pts = noisy_plane(n, sigma)
    ratio = median_noise_ratio(PatchIndex(pts), k)
    r2 = 4 * k / (np.pi * n)
    assert ratio == pytest.approx(2 * sigma**2 / r2, rel=0.15)
    kept = median_noise_ratio(PatchIndex(pts, keep=keep_mask(pts, 4.0)), k)
    assert kept == pytest.approx(ratio / 4, rel=0.2)


def test_keep_mask_keeps_a_fraction_by_point_not_by_position_in_the_cloud():
    pts = noisy_plane(200_000, 0.01)
    keep = keep_mask(pts, 5.0)
    assert keep.mean() == pytest.approx(0.2, abs=0.005)
    sub = np.random.default_rng(3).permutation(len(pts))[:50_000]  # another tile, another order
    assert np.array_equal(keep_mask(pts[sub], 5.0), keep[sub])
    assert keep_mask(pts, 1.0).all()


def test_kept_patch_index_gives_the_query_then_its_nearest_kept_points():
    pts = noisy_plane(20_000, 0.01, seed=4)
    keep = keep_mask(pts, 3.0)
    index = PatchIndex(pts, keep=keep)
    q = np.arange(0, 20_000, 97)
    nb = index.neighbors(q, 50)
    assert nb.shape == (len(q), 50) and (nb[:, 0] == q).all()
    assert keep[nb[:, 1:]].all() and (nb[:, 1:] != q[:, None]).all()
    kept = np.flatnonzero(keep)
    _, ref = cKDTree(pts[kept]).query(pts[q], k=51)
    for row, r, query in zip(nb, kept[ref], q):
        expect = [i for i in r if i != query][:49]
        assert np.array_equal(np.sort(row[1:]), np.sort(expect))


def test_choose_scale_follows_the_reference_within_its_bounds():
    assert choose_scale(0.001, 0.002, 16) == 1.0
    assert choose_scale(0.0029, 0.002, 16) == 1.0  # within the dead band
    assert choose_scale(0.01, 0.002, 16) == pytest.approx(5.0)
    assert choose_scale(1.0, 0.002, 16) == 16.0


def test_estimator_widens_patches_only_on_a_dense_noisy_cloud(tmp_path):
    from cmgpipe.models.cmgnet.config import get_preset
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.models.cmgnet.network import CMGNet
    from cmgpipe.models.cmgnet.weights import save_weights

    support = {"noise_ratio_ref": 0.002, "max_scale": 8, "min_scale": 1.5}
    save_weights(
        tmp_path / "w.pt", CMGNet(get_preset("fast")).eval(), "fast", {"inference": {"support": support}}
    )
    est = CMGNetEstimator(weights=str(tmp_path / "w.pt"), device="cpu", views=1)
    noisy, clean = noisy_plane(50_000, 0.01), noisy_plane(50_000, 0.0)
    st = {}
    assert est.patch_index(noisy, st).kept is not None
    k = est.load()[0].cfg.neighbours_needed
    expect = choose_scale(median_noise_ratio(PatchIndex(noisy), k), 0.002, 8)
    assert st["support_scale"] == pytest.approx(expect) and st["support_scale"] > 1.5
    assert est.patch_index(clean, st).kept is None and st["support_scale"] == 1.0
    fixed = CMGNetEstimator(weights=str(tmp_path / "w.pt"), device="cpu", support_scale=1.0)
    assert fixed.patch_index(noisy, st).kept is None
    st = {}
    n = est.estimate(noisy, np.arange(0, 50_000, 500), stats=st)
    assert st["support_scale"] > 1.5 and np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-5)


def test_narrow_scale_only_for_noisy_patches_below_the_target():
    assert narrow_scale(0.001, 0.01, 0.1, 0.03, 0.56) == 1.0  # clean at a fine scale: as trained
    assert narrow_scale(0.2, 0.1, 0.1, 0.03, 0.56) == 1.0  # patches as noisy as the target
    assert narrow_scale(0.2, 0.08, 0.1, 0.03, 0.56) == pytest.approx(0.8)
    assert narrow_scale(0.2, 0.01, 0.1, 0.03, 0.56) == 0.56  # at most down to the dense patch
    assert narrow_scale(0.4, 0.05, 0.1, 0.03, 0.56, fine_max=0.3) == 1.0  # dense and noisy: the wide patch
    assert narrowed_support(0.8, 400, 224) == 320 and narrowed_support(0.3, 400, 224) == 224


def test_estimator_narrows_patches_on_a_sparse_noisy_cloud(tmp_path):
    from cmgpipe.models.cmgnet.config import get_preset
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.models.cmgnet.inference import predict_cloud
    from cmgpipe.models.cmgnet.network import CMGNet, with_patch_support
    from cmgpipe.models.cmgnet.weights import save_weights

    support = {"noise_ratio_ref": 10.0, "narrow_target": 0.0025, "narrow_clean": 0.01, "fine_k": 32}
    save_weights(
        tmp_path / "w.pt", CMGNet(get_preset("fast")).eval(), "fast", {"inference": {"support": support}}
    )
    est = CMGNetEstimator(weights=str(tmp_path / "w.pt"), device="cpu", views=3)
    model = est.load()[0]
    cfg = model.cfg
    noisy, clean = noisy_plane(6_000, 0.01), noisy_plane(6_000, 0.0)
    st = {}
    index = est.patch_index(noisy, st)
    ratio = median_noise_ratio(PatchIndex(noisy), cfg.neighbours_needed)
    dense = cfg.patch_size / cfg.neighbours_needed
    assert st["fine_noise_ratio"] >= 0.01 and ratio < 0.0025
    assert st["support_scale"] == pytest.approx(ratio / 0.0025) and dense < st["support_scale"] < 1
    assert index.support == narrowed_support(st["support_scale"], cfg.neighbours_needed, cfg.patch_size)
    assert est.patch_index(clean, {}).support is None  # no noise at a fine scale: as trained
    q = np.arange(0, 6_000, 300)
    narrowed = with_patch_support(model, index.support)
    assert cfg.patch_size < index.support < cfg.neighbours_needed  # strided: three views still differ
    expect = predict_cloud(narrowed, noisy, q, 64, progress=False, views=3)
    assert np.allclose(est.estimate(noisy, q), expect, atol=1e-5)  # the same weights over fewer ranks
    dense_est = CMGNetEstimator(weights=str(tmp_path / "w.pt"), device="cpu", views=4, support_scale=0.01)
    expect = predict_cloud(with_patch_support(model, cfg.patch_size), noisy, q, 64, progress=False, views=1)
    assert np.allclose(dense_est.estimate(noisy, q), expect, atol=1e-5)  # the dense patch: one view
    with pytest.raises(ConfigError):
        CMGNetEstimator(support_scale=0.0)
