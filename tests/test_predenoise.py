"""CMG-Net's pre-denoising pass (models/cmgnet/predenoise.py) against analytic surfaces."""

import numpy as np
import pytest

from cmgpipe.core.errors import ConfigError
from cmgpipe.core.registry import ESTIMATORS
from cmgpipe.models.cmgnet.predenoise import decide, pre_denoise


def noisy_plane(n=6000, sigma=0.02, seed=0):
    """(n, 3) points of the unit square z = 0 with Gaussian height noise ``sigma``."""
    rng = np.random.default_rng(seed)
    p = np.column_stack([rng.random(n), rng.random(n), rng.normal(0, sigma, n)])
    return p.astype(np.float32)


@pytest.mark.parametrize("fit", ["symmetric", "plane"])
def test_a_noisy_plane_is_pulled_onto_it_along_its_normal(fit):
    p = noisy_plane()
    s = decide(p, {"fit": fit})
    q = pre_denoise(p, **s)
    inner = np.all((p[:, :2] > 0.2) & (p[:, :2] < 0.8), axis=1)  # away from the square's border
    before, after = np.sqrt(np.mean(p[inner, 2] ** 2)), np.sqrt(np.mean(q[inner, 2] ** 2))
    assert after < 0.35 * before
    assert np.abs(q[:, :2] - p[:, :2]).max() < 0.1 * np.abs(p[:, 2]).max()  # moved along z, not across


def test_a_clean_plane_stays_where_it_is():
    p = noisy_plane(sigma=0.0)
    assert np.abs(pre_denoise(p, **decide(p, {})) - p).max() < 1e-6


def test_a_crease_keeps_its_two_faces_apart():
    """Two noisy half-planes meeting at a right angle: points near the edge are not dragged across it."""
    rng = np.random.default_rng(1)
    u = rng.random((8000, 2))
    a = np.column_stack([u[:4000, 0], u[:4000, 1], np.zeros(4000)])  # z = 0, x in [0, 1]
    b = np.column_stack([np.zeros(4000), u[4000:, 1], u[4000:, 0]])  # x = 0, z in [0, 1]
    clean = np.vstack([a, b])
    p = (clean + rng.normal(0, 0.01, clean.shape)).astype(np.float32)
    q = pre_denoise(p, **decide(p, {"fit": "plane"}))

    def dist(x):  # to the nearer of the two planes
        return np.minimum(np.abs(x[:, 0]), np.abs(x[:, 2]))

    far = clean[:, [0, 2]].max(1) > 0.15
    assert np.sqrt(np.mean(dist(q[far]) ** 2)) < 0.6 * np.sqrt(np.mean(dist(p[far]) ** 2))
    near = clean[:, [0, 2]].max(1) < 0.15  # within the edge's neighbourhood: no worse than the noise
    assert np.sqrt(np.mean(dist(q[near]) ** 2)) < 1.2 * np.sqrt(np.mean(dist(p[near]) ** 2))


def test_the_gate_moves_only_clouds_noisy_enough(monkeypatch):
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator

    rng = np.random.default_rng(2)
    sphere = rng.normal(size=(4000, 3))
    sphere = (sphere / np.linalg.norm(sphere, axis=1, keepdims=True)).astype(np.float32)
    noisy = (sphere + rng.normal(0, 0.05, sphere.shape)).astype(np.float32)
    est = ESTIMATORS.build("cmgnet", {"device": "cpu", "support_scale": 1.0})  # patches as trained
    entry = {"inference": {"pre_denoise": {"gate": 0.05, "pca_k": 64, "k": 32}}}
    monkeypatch.setattr(CMGNetEstimator, "load", lambda self: (None, entry))  # an entry naming a gate
    for cloud, expected in ((sphere, False), (noisy, True)):
        stats = {}
        got = est.pre_denoise_settings(cloud, stats)
        assert stats["pre_denoise"] is expected and bool(got) is expected
        assert (stats["pre_denoise_noise_ratio"] >= 0.05) is expected
    assert got["pca_k"] == 64 and got["k"] == 32 and got["sigma"] > 0
    sparse = ESTIMATORS.build("cmgnet", {"device": "cpu", "seeds": 0.1})  # the network on seeds only
    stats = {}
    assert sparse.pre_denoise_settings(noisy, stats) == {} and stats["pre_denoise"] is False
    widened = ESTIMATORS.build("cmgnet", {"device": "cpu", "support_scale": 3.0})  # patches from a third
    assert widened.pre_denoise_settings(noisy) == {}
    forced = ESTIMATORS.build("cmgnet", {"device": "cpu", "seeds": 0.1, "pre_denoise": True})
    assert forced.pre_denoise_settings(noisy)["pca_k"] == 64


def test_normals_come_back_for_the_input_points_in_their_order():
    """On a noisy sphere the normals at the moved points still belong to the input points (radial)."""
    rng = np.random.default_rng(3)
    s = rng.normal(size=(3000, 3))
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    p = (s + rng.normal(0, 0.02, s.shape)).astype(np.float32)
    q = np.arange(0, 3000, 30)
    est = ESTIMATORS.build(
        "cmgnet", {"device": "cpu", "views": 1, "normal_filter": False, "pre_denoise": True}
    )
    stats = {}
    n = est.estimate(p, q, stats=stats)
    assert stats["pre_denoise"] is True
    assert np.degrees(np.arccos(np.clip(np.abs(np.sum(n * s[q], axis=1)), 0, 1))).mean() < 10


@pytest.mark.parametrize("bad", [{"fit": "cubic"}, {"k": 1}, {"angle_deg": 190}, {"bogus": 3}, {"sigma": 0}])
def test_bad_pre_denoise_settings_are_refused(bad):
    with pytest.raises(ConfigError, match="pre_denoise"):
        ESTIMATORS.build("cmgnet", {"pre_denoise": bad})


def test_moved_points_get_the_filter_the_entry_names_for_them(monkeypatch):
    """After the pass the filter is the entry's ``pre_denoise.normal_filter`` (not the gated tiers, which
    read the lowered noise); an explicit ``normal_filter`` still wins, and unmoved clouds keep the tiers."""
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator

    p = noisy_plane(n=3000, sigma=0.0)
    entry = {
        "inference": {
            "normal_filter": {"k": 16, "angle_deg": 30, "iterations": 1, "skip_below": 0.0},
            "pre_denoise": {"gate": 0.45, "normal_filter": {"k": 48, "angle_deg": 45, "iterations": 1}},
        }
    }
    monkeypatch.setattr(CMGNetEstimator, "load", lambda self: (None, entry))
    est = ESTIMATORS.build("cmgnet", {"device": "cpu"})
    stats = {}
    assert est.filter_settings(p, stats, moved=True) == {"k": 48, "angle_deg": 45, "iterations": 1}
    assert stats["normal_filter_k"] == 48
    assert est.filter_settings(p, moved=False)["k"] == 16
    off = ESTIMATORS.build("cmgnet", {"device": "cpu", "normal_filter": False})
    assert off.filter_settings(p, moved=True) == {}
    own = ESTIMATORS.build("cmgnet", {"device": "cpu", "normal_filter": {"k": 8}})
    assert own.filter_settings(p, moved=True)["k"] == 8
    del entry["inference"]["pre_denoise"]["normal_filter"]  # an entry naming none: the gated filter
    assert est.filter_settings(p, moved=True)["k"] == 16


def test_a_moved_cloud_is_filtered_with_the_pass_filter_end_to_end():
    """The shipped entry on a noisy sphere: the pass runs, then its own filter; the normals stay radial."""
    from cmgpipe.models.cmgnet.predenoise import entry_filter

    est = ESTIMATORS.build("cmgnet", {"device": "cpu", "views": 1, "pre_denoise": True})
    want = entry_filter(est.load()[1])
    if not want:
        pytest.skip("the shipped entry names no filter after its pass")
    rng = np.random.default_rng(4)
    s = rng.normal(size=(3000, 3))
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    p = (s + rng.normal(0, 0.02, s.shape)).astype(np.float32)
    q = np.arange(0, 3000, 60)
    stats = {}
    n = est.estimate(p, q, stats=stats)
    assert stats["pre_denoise"] is True and stats["normal_filter_k"] == want["k"]
    assert np.degrees(np.arccos(np.clip(np.abs(np.sum(n * s[q], axis=1)), 0, 1))).mean() < 10
