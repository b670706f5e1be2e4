import dataclasses
import json

import numpy as np
import pytest
import torch

from cmgpipe.core.errors import ConfigError, InputError
from cmgpipe.geometry.metrics import unoriented_angles_deg
from cmgpipe.models.cmgnet.config import PAPER, CMGNetConfig, get_preset
from cmgpipe.models.cmgnet.inference import predict_cloud
from cmgpipe.models.cmgnet.loss import cmgnet_loss, sine_loss, true_weights
from cmgpipe.models.cmgnet.network import CMGNet, count_parameters, quaternion_to_matrix
from cmgpipe.models.cmgnet.patches import PatchIndex, make_patches, normalize_patches
from cmgpipe.models.cmgnet.weights import load_weights, save_weights
from tests.conftest import run_cli, sphere_points

TINY = CMGNetConfig(
    patch_size=64,
    knn_small=4,
    knn_large=8,
    hier_k=(8, 8, 4, 4),
    decoder_k=4,
    qstn=(8, 16, 32, 16, 8),
    lfe_transition=6,
    lfe_growth=3,
    phi3=(16, 24),
    hier_global=(32, 8),
    code=8,
    pos_dim=8,
    decoder_hidden=12,
)


def tiny(seed=0):
    torch.manual_seed(seed)
    return CMGNet(TINY).eval()


def unit_patches(b, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, n, 3, generator=g)
    x[:, 0] = 0
    return x / x.norm(dim=-1).amax(1)[:, None, None]


def test_paper_parameter_count_matches_authors():
    assert count_parameters(CMGNet(PAPER)) == 2_695_880


def test_paper_flops_within_5_percent_of_spec():
    from torch.utils.flop_counter import FlopCounterMode

    m = CMGNet(PAPER).eval().set_factorized(False)
    with torch.inference_mode(), FlopCounterMode(display=False) as fc:
        m(unit_patches(1, 700))
    assert abs(fc.get_total_flops() / 5.43e9 - 1) < 0.05


def test_fast_preset_has_at_most_a_twentieth_of_the_flops():
    from torch.utils.flop_counter import FlopCounterMode

    flops = {}
    for name in ("paper", "fast"):
        cfg = get_preset(name)
        m = CMGNet(cfg).eval().set_factorized(False)
        with torch.inference_mode(), FlopCounterMode(display=False) as fc:
            m(unit_patches(1, cfg.patch_size))
        flops[name] = fc.get_total_flops()
    assert flops["fast"] * 20 <= flops["paper"]
    fast = CMGNet(get_preset("fast"))
    assert {n for n, _ in fast.named_children()} == {n for n, _ in CMGNet(PAPER).named_children()}


def test_output_shapes_and_unit_length():
    n, w, r = tiny()(unit_patches(5, 64))
    assert n.shape == (5, 3) and w.shape == (5, TINY.point_counts[3]) and r.shape == (5, 3, 3)
    assert torch.allclose(n.norm(dim=-1), torch.ones(5), atol=1e-5)
    assert ((w > 0.01) & (w < 1.01)).all()
    assert torch.allclose(r @ r.transpose(1, 2), torch.eye(3).expand(5, 3, 3), atol=1e-5)


def randomise_batchnorm(m, seed=0):
    """Non-trivial BN statistics and affine parameters, so that folding them is really exercised."""
    g = torch.Generator().manual_seed(seed)
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm1d):
            c = mod.num_features
            mod.running_mean.copy_(torch.randn(c, generator=g) * 0.3)
            mod.running_var.copy_(torch.rand(c, generator=g) + 0.5)
            mod.weight.data.copy_(torch.rand(c, generator=g) + 0.5)
            mod.bias.data.copy_(torch.randn(c, generator=g) * 0.2)
    return m


def test_factorised_and_direct_forms_agree():
    m = randomise_batchnorm(tiny())
    x = unit_patches(6, 64)
    for train in (False, True):
        m.train(train)
        a = m.set_factorized(False)(x)[0]
        b = m.set_factorized(True)(x)[0]
        assert (a - b).abs().max() < 1e-4


def test_cached_bn_folding_follows_changed_statistics_and_loaded_weights():
    m = tiny().eval()
    x = unit_patches(4, 64)
    with torch.inference_mode():
        before = m(x)[0]
        assert (m(x)[0] - before).abs().max() == 0  # the cached fold is the same fold
    randomise_batchnorm(m, seed=1)  # in place: versions change
    with torch.inference_mode():
        after = m(x)[0]
    assert (after - before).abs().max() > 1e-3
    fresh = randomise_batchnorm(tiny(), seed=1).eval()
    with torch.inference_mode():
        assert (fresh(x)[0] - after).abs().max() < 1e-6
    m.load_state_dict(tiny().state_dict())  # back to the untouched statistics
    with torch.inference_mode():
        assert (m(x)[0] - before).abs().max() < 1e-6


def test_eval_edge_slices_do_not_change_the_output():
    # slices of 5 or 37 edges cut through centres' neighbourhoods' owners and across patches
    m = randomise_batchnorm(tiny()).eval()
    x = unit_patches(5, 64)
    with torch.inference_mode():
        whole = m.set_edge_chunk(10**9)(x)
        direct = m.set_factorized(False)(x)[0]
        m.set_factorized(True)
        for edges in (5, 37):
            part = m.set_edge_chunk(edges)(x)
            for a, b in zip(whole, part):
                assert (a - b).abs().max() < 1e-5
    assert (whole[0] - direct).abs().max() < 1e-4


def test_factorised_training_step_matches_direct_gradients():
    x = unit_patches(6, 64)
    grads = []
    for factorized in (False, True):
        m = randomise_batchnorm(tiny()).train().set_factorized(factorized)
        n, w, r = m(x)
        (n.sum() + w.sum()).backward()
        grads.append(torch.cat([p.grad.flatten() for p in m.parameters() if p.grad is not None]))
    assert grads[0].shape == grads[1].shape
    assert (grads[0] - grads[1]).abs().max() < 1e-3 * max(1.0, grads[0].abs().max().item())


def test_batch_size_invariance_in_eval():
    m = tiny()
    x = unit_patches(12, 64)
    with torch.inference_mode():
        full = m.predict_pca_frame(x)
        parts = torch.cat([m.predict_pca_frame(x[i : i + 5]) for i in range(0, 12, 5)])
    assert (full - parts).abs().max() < 1e-5


def test_determinism_under_seed():
    x = unit_patches(3, 64)
    assert torch.equal(tiny(3)(x)[0], tiny(3)(x)[0])
    assert not torch.equal(tiny(3)(x)[0], tiny(4)(x)[0])


def test_rotating_the_cloud_rotates_the_prediction():
    pts = sphere_points(3000) * np.array([1.0, 0.6, 0.3], np.float32)  # no symmetric degeneracy
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_euler("xyz", [30, -50, 70], degrees=True).as_matrix().astype(np.float32)
    q = np.arange(0, 3000, 97)
    m = tiny()
    a = predict_cloud(m, pts, q, progress=False)
    b = predict_cloud(m, pts @ rot.T, q, progress=False)
    assert unoriented_angles_deg(b, a @ rot.T).max() < 0.5


def test_no_nan_on_duplicate_points():
    pts = np.repeat(sphere_points(40), 4, axis=0)  # every point four times
    n = predict_cloud(tiny(), pts, np.arange(0, 160, 7), progress=False)
    assert np.isfinite(n).all()
    p, u = normalize_patches(torch.zeros(2, 64, 3))
    assert torch.isfinite(p).all() and torch.isfinite(tiny()(p)[0]).all()


def test_patches_are_nearest_first_unit_ball_pca_frame():
    pts = sphere_points(2000)
    p, u = make_patches(PatchIndex(pts), np.array([0, 5]), 64)
    assert torch.allclose(p[:, 0], torch.zeros(2, 3), atol=1e-6)
    norms = p.norm(dim=-1)
    assert torch.allclose(norms.amax(1), torch.ones(2), atol=1e-5) and (norms.diff(dim=1) >= -1e-5).all()
    # z of the PCA frame is the sphere normal at the query
    z = (torch.tensor([0.0, 0, 1]) @ u.transpose(1, 2)).numpy()
    assert unoriented_angles_deg(z, pts[[0, 5]]).max() < 5


def test_quaternion_to_matrix_is_rotation():
    r = quaternion_to_matrix(torch.tensor([[2.0, 0, 0, 0], [0.3, -1.0, 0.2, 0.5]]))
    assert torch.allclose(r[0], torch.eye(3))
    assert torch.allclose(r @ r.transpose(1, 2), torch.eye(3).expand(2, 3, 3), atol=1e-6)
    assert torch.allclose(torch.det(r), torch.ones(2), atol=1e-6)


def test_loss_terms_against_hand_computed_case():
    target = torch.tensor([[0.0, 0.0, 1.0]])
    ang = np.radians(30)
    normal = torch.tensor([[np.sin(ang), 0.0, np.cos(ang)]], dtype=torch.float32)
    rot = torch.eye(3).unsqueeze(0)
    patch = torch.zeros(1, 10, 3)
    patch[0, :, 2] = torch.linspace(0, 0.3, 10)  # heights above the tangent plane
    w_true = true_weights(patch, target, 4)
    d = torch.linspace(0, 0.3, 10)[:4] ** 2
    sigma = max(0.05**2, 0.3 * d.mean().item() + 1e-5)
    assert torch.allclose(w_true[0], torch.exp(-d / sigma), atol=1e-6)
    terms = cmgnet_loss(normal, w_true.clone(), rot, -target, patch)  # sign of target must not matter
    assert terms["normal"].item() == pytest.approx(0.1 * np.sin(ang), rel=1e-5)
    assert terms["weight"].item() == pytest.approx(0.0, abs=1e-10)
    assert terms["ortho"].item() == pytest.approx(0.0, abs=1e-10)
    assert terms["zdir"].item() == pytest.approx(0.0, abs=1e-6)  # R = I: z already along the target
    rz = torch.tensor([[[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]])  # 90° about x: z axis → y
    assert cmgnet_loss(normal, w_true, rz, target, patch)["zdir"].item() == pytest.approx(0.5, rel=1e-5)
    assert sine_loss(target, target).item() == 0


def test_weights_roundtrip_and_mismatch(tmp_path):
    m = tiny(1)
    meta = save_weights(tmp_path / "w.pt", m, "tiny", {"training": {"data": "unit test"}})
    assert meta["num_params"] == count_parameters(m) and len(meta["sha256"]) == 64
    back, meta2 = load_weights(tmp_path / "w.pt")
    x = unit_patches(2, 64)
    assert torch.allclose(back(x)[0], m(x)[0], atol=1e-6)
    assert meta2["training"]["data"] == "unit test"
    info = json.loads((tmp_path / "w.json").read_text())
    info["config"]["code"] = 16
    (tmp_path / "w.json").write_text(json.dumps(info))
    with pytest.raises(InputError, match="parameters"):
        load_weights(tmp_path / "w.pt")
    del info["num_params"]
    (tmp_path / "w.json").write_text(json.dumps(info))
    with pytest.raises(InputError, match="does not match"):
        load_weights(tmp_path / "w.pt")
    (tmp_path / "w.pt").write_bytes(b"garbage")
    with pytest.raises(InputError, match="sha256"):
        load_weights(tmp_path / "w.pt")
    with pytest.raises(ConfigError):
        get_preset("huge")


def test_cli_normals_with_user_checkpoint(tmp_path):
    from cmgpipe.core.data import PointCloud
    from cmgpipe.core.io import read_cloud, write_cloud

    save_weights(tmp_path / "user.pt", tiny(2), "tiny")
    write_cloud(tmp_path / "s.ply", PointCloud(sphere_points(500)))
    r = run_cli(
        [
            "normals",
            str(tmp_path / "s.ply"),
            "-o",
            str(tmp_path / "n.ply"),
            "--method",
            "cmgnet",
            "--weights",
            str(tmp_path / "user.pt"),
            "--device",
            "cpu",
        ]
    )
    assert r.exit_code == 0, r.output
    c = read_cloud(tmp_path / "n.ply")
    assert c.normals.shape == (500, 3) and np.isfinite(c.normals).all()
    r = run_cli(
        [
            "normals",
            str(tmp_path / "s.ply"),
            "-o",
            str(tmp_path / "m.ply"),
            "--method",
            "cmgnet",
            "--weights",
            str(tmp_path / "nope.pt"),
        ]
    )
    assert r.exit_code == 2 and "not found" in r.stderr
    r = run_cli(
        [
            "normals",
            str(tmp_path / "s.ply"),
            "-o",
            str(tmp_path / "v.ply"),
            "--method",
            "cmgnet",
            "--weights",
            str(tmp_path / "user.pt"),
            "--views",
            "2",
        ]
    )
    assert r.exit_code == 2 and "strided patch" in r.stderr and not (tmp_path / "v.ply").exists()
    r = run_cli(
        [
            "normals",
            str(tmp_path / "s.ply"),
            "-o",
            str(tmp_path / "r.ply"),
            "--method",
            "cmgnet",
            "--weights",
            str(tmp_path / "user.pt"),
            "--refine-deg",
            "-1",
        ]
    )
    assert r.exit_code == 2 and "refine-deg" in r.stderr and not (tmp_path / "r.ply").exists()


def test_cli_refine_deg_reaches_the_estimator(tmp_path):
    from cmgpipe.core.data import PointCloud
    from cmgpipe.core.io import read_cloud, write_cloud

    torch.manual_seed(5)
    m = CMGNet(STRIDED).eval()
    save_weights(tmp_path / "s.pt", m, "tiny", {"inference": {"views": 4, "refine_deg": 90.0}})
    pts = sphere_points(1200)
    write_cloud(tmp_path / "s.ply", PointCloud(pts))
    out = {}
    for name, extra in (("default", []), ("every", ["--refine-deg", "0"])):
        r = run_cli(
            [
                "normals",
                str(tmp_path / "s.ply"),
                "-o",
                str(tmp_path / f"{name}.ply"),
                "--method",
                "cmgnet",
                "--weights",
                str(tmp_path / "s.pt"),
                "--device",
                "cpu",
            ]
            + extra
        )
        assert r.exit_code == 0, r.output
        out[name] = read_cloud(tmp_path / f"{name}.ply").normals
    # metadata's 90°: two views everywhere; --refine-deg 0: all four
    assert unoriented_angles_deg(out["default"], predict_cloud(m, pts, progress=False, views=2)).max() < 1e-3
    assert unoriented_angles_deg(out["every"], predict_cloud(m, pts, progress=False, views=4)).max() < 1e-3
    assert unoriented_angles_deg(out["default"], out["every"]).max() > 0.1


def _box_surface(n, seed=0):
    """(n, 3) points on the surface of the cube [-1, 1]³ and their exact (face) normals."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1, 1, (n, 3))
    axis, side = rng.integers(0, 3, n), rng.choice([-1.0, 1.0], n)
    p[np.arange(n), axis] = side
    normals = np.zeros((n, 3), np.float32)
    normals[np.arange(n), axis] = side
    return p.astype(np.float32), normals


def test_lattice_seeds_cover_the_cloud_evenly():
    from cmgpipe.geometry.neighbours import kth_distance
    from cmgpipe.models.cmgnet.sparse import lattice_seeds

    pts = sphere_points(20_000)
    seeds = lattice_seeds(pts, 32)
    assert len(seeds) == int(np.ceil(20_000 / 32)) and len(np.unique(seeds)) == len(seeds)
    far = kth_distance(pts[seeds], pts, 1)  # every point's distance to its nearest seed
    rnd = np.random.default_rng(0).choice(20_000, len(seeds), replace=False)
    rnd_far = kth_distance(pts[rnd], pts, 1)  # a random choice of the same size leaves larger holes
    assert np.percentile(far, 99) < 0.9 * np.percentile(rnd_far, 99) and far.max() < rnd_far.max()


def test_sparse_fill_on_a_sphere_stays_within_its_seeds_cap_and_keeps_seed_normals():
    from cmgpipe.geometry.neighbours import kth_distance
    from cmgpipe.models.cmgnet.sparse import FILL_K, fill_from_seeds, lattice_seeds

    pts = sphere_points(20_000)
    seeds = lattice_seeds(pts, 16)
    n, spread = fill_from_seeds(pts, seeds, pts[seeds], np.arange(len(pts)))
    a = unoriented_angles_deg(n, pts)
    # a positive mean of unit normals of a spherical cap lies in that cap: the error is at most the arc
    # to the farthest seed averaged, and the spread at most twice that
    cap = np.degrees(2 * np.arcsin(np.minimum(kth_distance(pts[seeds], pts, FILL_K) / 2, 1)))
    assert (a <= cap + 1e-3).all() and (spread <= 2 * cap + 1e-3).all()
    assert np.median(a) < 0.25 * np.median(cap)  # the weighted mean is far better than the bound
    assert a[seeds].max() < 1e-3 and spread[seeds].max() == 0


def test_sparse_inference_refines_where_seeds_disagree_so_edges_stay_sharp():
    from cmgpipe.models.cmgnet.sparse import predict_sparse

    pts, exact = _box_surface(30_000)
    calls = []

    def oracle(idx):  # a perfect "network": the exact face normals
        calls.append(len(idx))
        return exact[idx]

    stats = {}
    n = predict_sparse(oracle, pts, np.arange(len(pts)), 32, 12.0, 0.0, 1.0, stats)
    a = unoriented_angles_deg(n, exact)
    # filled points near an edge would mix two faces: they were refined. Left: points whose nearest
    # seeds all lie across an edge (they agree), documented; at most 1 in 5,000 here
    assert (a > 0.5).mean() < 2e-4
    assert 0 < stats["refined"] < 0.5 * len(pts) and stats["seeds"] == calls[0] == int(np.ceil(30_000 / 32))
    assert stats["network_fraction"] == pytest.approx((stats["seeds"] + stats["refined"]) / len(pts))
    # without refinement (a threshold above any spread) the edges are blurred
    n_fill = predict_sparse(oracle, pts, np.arange(len(pts)), 32, 180.0, 0.0)
    assert unoriented_angles_deg(n_fill, exact).max() > 20
    # a refinement budget: at most that fraction, the largest spreads first
    capped = {}
    predict_sparse(oracle, pts, np.arange(len(pts)), 32, 12.0, 0.0, 0.05, capped)
    assert 0.045 * len(pts) <= capped["refined"] <= 0.05 * len(pts) and capped["threshold_deg"] > 12.0


def test_picking_a_seed_normal_sharpens_a_clean_crease_and_leaves_a_sphere_averaged():
    from cmgpipe.models.cmgnet.sparse import fill_from_seeds, lattice_seeds, pick_seed_normals

    def rms_deg(n, ref):
        return float(np.sqrt((unoriented_angles_deg(n, ref) ** 2).mean()))

    pts, exact = _box_surface(30_000)
    seeds = lattice_seeds(pts, 32)
    fill, spread = fill_from_seeds(pts, seeds, exact[seeds], np.arange(len(pts)))
    hard = np.flatnonzero(spread >= 12.0)  # points whose seeds lie on two or three faces
    n, took = pick_seed_normals(pts, seeds, exact[seeds], hard, fill[hard])
    a = unoriented_angles_deg(n, exact[hard])
    assert (unoriented_angles_deg(fill[hard], exact[hard]) > 1).mean() > 0.9  # the average mixes faces
    assert took.mean() > 0.95 and (a > 1).mean() < 0.03  # its own face's seed: the exact normal
    assert np.allclose(n[~took], fill[hard][~took]) and np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-5)
    # noise hides part of the difference: fewer points pick, and those that do still gain
    noisy = pts + np.random.default_rng(1).normal(0, 0.01, pts.shape).astype(np.float32)
    n_noisy, took_noisy = pick_seed_normals(noisy, seeds, exact[seeds], hard, fill[hard])
    picked = hard[took_noisy]
    assert 0 < took_noisy.mean() < 0.5 * took.mean()
    assert rms_deg(n_noisy[took_noisy], exact[picked]) < 0.5 * rms_deg(fill[picked], exact[picked])
    # a sphere: every seed's plane fits about as well as the average, which stays
    sp = sphere_points(20_000)
    s2 = lattice_seeds(sp, 32)
    f2, _ = fill_from_seeds(sp, s2, sp[s2], np.arange(len(sp)))
    n2, took2 = pick_seed_normals(sp, s2, sp[s2], np.arange(len(sp)), f2)
    assert took2.mean() < 0.01 and rms_deg(n2, sp) < rms_deg(f2, sp) + 0.02


def _fake_clock_oracle(monkeypatch, exact):
    """(clock, asked, oracle): ``sparse``'s ``time.perf_counter`` reads ``clock[0]``, and ``oracle(idx)``
    returns the ``exact`` normals at ``idx`` at 1 ms of that time per point, recording ``idx`` in
    ``asked``."""
    from cmgpipe.models.cmgnet import sparse

    clock, asked = [0.0], []
    monkeypatch.setattr(sparse.time, "perf_counter", lambda: clock[0])

    def oracle(idx):
        clock[0] += 1e-3 * len(idx)
        asked.append(np.asarray(idx))
        return exact[idx]

    return clock, asked, oracle


def test_sparse_inference_under_a_deadline_refines_the_largest_spreads_first(monkeypatch):
    from cmgpipe.geometry.points import spatial_order
    from cmgpipe.models.cmgnet import sparse

    pts, exact = _box_surface(30_000)
    clock, asked, oracle = _fake_clock_oracle(monkeypatch, exact)

    def picked_fill(seeds, threshold):  # the fill, with the seed normals ``pick_seed_normals`` takes
        fill, spread = sparse.fill_from_seeds(pts, seeds, exact[seeds], q)
        hard = np.flatnonzero(spread >= threshold)
        picked, took = sparse.pick_seed_normals(pts, seeds, exact[seeds], hard, fill[hard])
        fill[hard] = picked
        return fill, spread, hard, took

    q = np.arange(len(pts))
    free = sparse.predict_sparse(oracle, pts, q, 32, 12.0, 0.0)
    seeds = sparse.lattice_seeds(pts, 32)
    fill, spread, hard, took = picked_fill(seeds, 12.0)
    assert len(hard) > 1500 and (~took).sum() > 50  # more than the budget below affords
    clock[0], st = 0.0, {}
    n = sparse.predict_sparse(oracle, pts, q, 32, 12.0, 0.0, stats=st, deadline=len(seeds) * 1e-3 + 1.0)
    assert clock[0] <= len(seeds) * 1e-3 + 1.0 + 1e-9 and 960 <= st["refined"] <= 1000
    assert st["refine_skipped"] == len(hard) - st["refined"]
    # the points no seed normal fits first, then the rest, each by largest spread
    by_spread = np.argsort(-spread[hard], kind="stable")
    order = hard[np.concatenate([by_spread[~took[by_spread]], by_spread[took[by_spread]]])]
    top, skipped = order[: st["refined"]], order[st["refined"] :]
    rest = np.setdiff1d(q, np.concatenate([top, seeds]))
    assert np.allclose(n[top], exact[top]) and np.allclose(n[rest], fill[rest])
    assert st["seed_picked"] == np.isin(hard[took], skipped).sum() > 0
    a_skipped = unoriented_angles_deg(n[skipped], exact[skipped])
    assert (a_skipped > 1).mean() < 0.05  # edges the time did not reach took their face's seed normal
    lattice = spatial_order(pts)[::32]  # 938 points; the first 512 run (and are timed) first

    def thinned(n):  # the timed 512 and n of the other 426, evenly along the curve
        rest = lattice[512:][np.unique(np.linspace(0, 425, n).round().astype(int))]
        assert len(rest) == n
        return np.sort(np.concatenate([lattice[:512], rest]))

    clock[0] = 0.0
    late = sparse.predict_sparse(oracle, pts, q, 32, 12.0, 0.0, stats=st, deadline=0.5)  # the probe overran
    assert st["refined"] == 0 and st["seeds"] == 512 + sparse.MIN_SEEDS
    assert st["stride"] == pytest.approx(len(pts) / st["seeds"])
    assert np.allclose(late, picked_fill(thinned(sparse.MIN_SEEDS), st["threshold_deg"])[0], atol=1e-6)
    clock[0] = 0.0
    ample = sparse.predict_sparse(oracle, pts, q, 32, 12.0, 0.0, stats=st, deadline=1e9)
    assert np.allclose(ample, free) and st["stride"] == 32  # a deadline never reached changes nothing
    # seeds that would overrun: timing the first 512 says the other 426 need 0.426 s, more than the
    # 0.388 s left; 95 % of it affords 368 of them, spread along the curve
    clock[0], asked[:] = 0.0, []
    thin = sparse.predict_sparse(oracle, pts, q, 32, 12.0, 0.0, stats=st, deadline=0.9)
    kept = thinned(368)
    assert st["seeds"] == len(kept) and np.array_equal(np.sort(np.concatenate(asked[:3])), kept)
    assert np.allclose(thin[kept], exact[kept])
    assert clock[0] <= 0.9 + 1e-9 and st["network_fraction"] * len(pts) - st["seeds"] == st["refined"] > 0


def test_a_run_summary_says_what_a_time_budget_left_unrefined(monkeypatch):
    from cmgpipe.models.cmgnet import sparse
    from cmgpipe.stages.normals import _facts

    pts, exact = _box_surface(30_000)
    clock, _, oracle = _fake_clock_oracle(monkeypatch, exact)

    st = {}
    sparse.predict_sparse(oracle, pts, np.arange(len(pts)), 32, 12.0, 0.0, stats=st, deadline=2.0)
    said = _facts(st)
    assert f"time budget: {st['refine_skipped']} points to refine not reached" in said
    assert f"{st['seed_picked']} of them took a seed's normal" in said and 0 < st["seed_picked"]
    assert "time budget" not in _facts({**st, "refine_skipped": 0})


def test_support_pca_normals_fit_a_noisy_plane_in_space_and_read_only_the_kept_points():
    from cmgpipe.geometry.neighbours import pca_normals_from_neighbors
    from cmgpipe.models.cmgnet.patches import support_pca_normals

    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-1, 1, (20_000, 2)), rng.normal(0, 0.01, 20_000)].astype(np.float32)
    q = np.flatnonzero(np.abs(pts[:, :2]).max(1) < 0.8)[:500]
    index = PatchIndex(pts)
    n = support_pca_normals(index, q, 400, chunk=128)
    assert n.dtype == np.float32 and unoriented_angles_deg(n, np.tile([0, 0, 1.0], (len(q), 1))).max() < 3
    few = support_pca_normals(index, q, 8)  # 8 noisy points do not make a plane
    assert unoriented_angles_deg(few, np.tile([0, 0, 1.0], (len(q), 1))).mean() > 10
    index.geodesic = 10  # patches along the graph; the support's plane stays in space
    assert np.array_equal(support_pca_normals(index, q[:50], 400), n[:50])
    keep = rng.random(len(pts)) < 0.25
    kept = PatchIndex(pts, keep=keep)
    got = support_pca_normals(kept, q[:20], 50)
    for row, i in zip(got, q[:20]):
        others = np.flatnonzero(keep & (np.arange(len(pts)) != i))
        near = others[np.argsort(np.linalg.norm(pts[others] - pts[i], axis=1))[:49]]
        want = pca_normals_from_neighbors(pts[np.r_[i, near]][None])[0]
        assert unoriented_angles_deg(row[None], want[None])[0] < 1e-3


def test_with_a_support_plane_the_points_no_seed_fits_take_it_and_the_network_refines_none(monkeypatch):
    from cmgpipe.models.cmgnet import sparse
    from cmgpipe.stages.normals import _facts

    pts, exact = _box_surface(30_000)
    clock, asked, oracle = _fake_clock_oracle(monkeypatch, exact)
    marker = np.array([[0.6, 0.8, 0.0]], np.float32)
    planed = []

    def plane(idx):  # a marked normal at 1 ms per 100 points
        clock[0] += 1e-5 * len(idx)
        planed.append(np.asarray(idx))
        return np.repeat(marker, len(idx), axis=0)

    q = np.arange(len(pts))
    seeds = sparse.lattice_seeds(pts, 32)
    fill, spread = sparse.fill_from_seeds(pts, seeds, exact[seeds], q)
    hard = np.flatnonzero(spread >= 12.0)
    picked, took = sparse.pick_seed_normals(pts, seeds, exact[seeds], hard, fill[hard])
    by_spread = np.argsort(-spread[hard], kind="stable")
    unpicked = hard[by_spread[~took[by_spread]]]  # the plane's order: largest spread first
    assert len(unpicked) > 50
    for deadline in (None, 1e9):
        clock[0], asked[:], planed[:], st = 0.0, [], [], {}
        n = sparse.predict_sparse(oracle, pts, q, 32, 12.0, 0.0, stats=st, deadline=deadline, plane=plane)
        assert np.array_equal(np.sort(np.concatenate(asked)), seeds)  # the network on the seeds alone
        assert np.array_equal(np.sort(np.concatenate(planed)), np.sort(unpicked))  # each once
        assert np.allclose(n[unpicked], marker) and np.allclose(n[hard[took]], picked[took])
        rest = np.setdiff1d(q, hard)
        assert np.allclose(n[rest], fill[rest])
        assert st["refined"] == 0 and st["support_plane"] == len(unpicked) and st["refine_skipped"] == 0
        assert st["seed_picked"] == took.sum() and st["network_fraction"] == len(seeds) / len(pts)
    assert f"{len(unpicked)} points to refine took their patch support's plane" in _facts(st)
    assert "time budget" not in _facts(st)
    # noise: fewer points take a seed's normal; a deadline that leaves the plane time for about half of
    # the others gives it the largest spreads
    noisy = pts + np.random.default_rng(1).normal(0, 0.01, pts.shape).astype(np.float32)
    seeds = sparse.lattice_seeds(noisy, 32)
    sn = exact[seeds].astype(np.float32)  # as a deadline's seeds come back
    fill, spread = sparse.fill_from_seeds(noisy, seeds, sn, q)
    hard = np.flatnonzero(spread >= 12.0)
    took = sparse.pick_seed_normals(noisy, seeds, sn, hard, fill[hard])[1]
    by_spread = np.argsort(-spread[hard], kind="stable")
    unpicked = hard[by_spread[~took[by_spread]]]
    assert len(unpicked) > 2 * sparse.FIRST_CHUNK
    clock[0], planed[:] = 0.0, []
    half = len(seeds) * 1e-3 + 1e-5 * len(unpicked) / 2
    n = sparse.predict_sparse(oracle, noisy, q, 32, 12.0, 0.0, stats=st, deadline=half, plane=plane)
    got = st["support_plane"]
    assert 0.4 * len(unpicked) < got < 0.55 * len(unpicked) and st["refine_skipped"] == len(unpicked) - got
    assert np.allclose(n[unpicked[:got]], marker) and np.allclose(n[unpicked[got:]], fill[unpicked[got:]])
    assert f"time budget: {len(unpicked) - got} points to refine not reached" in _facts(st)
    clock[0], planed[:] = 0.0, []
    sparse.predict_sparse(oracle, pts, q, 32, 12.0, 0.0, stats=st, deadline=0.5, plane=plane)
    assert planed == [] and st["support_plane"] == 0  # no time left after the seeds


def test_points_to_refine_that_a_seed_fits_cleanly_keep_its_normal_and_skip_the_network(monkeypatch):
    from cmgpipe.models.cmgnet import sparse
    from cmgpipe.stages.normals import _facts

    pts, exact = _box_surface(30_000)
    clock, asked, oracle = _fake_clock_oracle(monkeypatch, exact)

    q = np.arange(len(pts))
    seeds = sparse.lattice_seeds(pts, 32)
    fill, spread = sparse.fill_from_seeds(pts, seeds, exact[seeds], q)
    hard = np.flatnonzero(spread >= 12.0)
    rule = (16, 1000.0)
    picked, took = sparse.pick_seed_normals(pts, seeds, exact[seeds], hard, fill[hard], *rule)
    assert 0.5 < took.mean() < 1  # a clean crease: most points to refine lie on one face's side
    assert (unoriented_angles_deg(picked[took], exact[hard[took]]) < 0.5).mean() > 0.99
    for deadline in (None, 1e9):
        clock[0], asked[:], st = 0.0, [], {}
        n = sparse.predict_sparse(oracle, pts, q, 32, 12.0, 0.0, stats=st, deadline=deadline, pick=rule)
        ran = np.sort(np.concatenate(asked))
        assert np.array_equal(ran, np.sort(np.concatenate([seeds, hard[~took]])))  # the rest only
        assert np.allclose(n[hard[took]], picked[took]) and np.allclose(n[hard[~took]], exact[hard[~took]])
        assert st["seed_kept"] == took.sum() and st["refined"] == (~took).sum()
        assert st["network_fraction"] == (len(seeds) + (~took).sum()) / len(pts)
    assert f"{took.sum()} points to refine took a seed's normal" in _facts(st)
    # noise: the clean rule keeps almost none, and the network refines the rest as without it
    noisy = pts + np.random.default_rng(1).normal(0, 0.01, pts.shape).astype(np.float32)
    clock[0], asked[:], st = 0.0, [], {}
    sparse.predict_sparse(oracle, noisy, q, 32, 12.0, 0.0, stats=st, pick=rule)
    assert st["seed_kept"] < 0.01 * st["refined"]


def test_the_seed_pick_rule_comes_from_the_weights_and_can_be_switched(tmp_path):
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.models.cmgnet.sparse import PICK_GAIN, PICK_K

    m = CMGNet(get_preset("fast")).eval()
    save_weights(tmp_path / "with.pt", m, "fast", {"inference": {"seed_pick": {"k": 16, "gain": 1000.0}}})
    save_weights(tmp_path / "without.pt", m, "fast", {"inference": {}})
    on = CMGNetEstimator(weights=str(tmp_path / "with.pt"), device="cpu")
    off = CMGNetEstimator(weights=str(tmp_path / "without.pt"), device="cpu")
    assert on.pick_rule() == (16, 1000.0) and off.pick_rule() is None
    assert dataclasses.replace(on, seed_pick=False).pick_rule() is None
    assert dataclasses.replace(off, seed_pick=True).pick_rule() == (PICK_K, PICK_GAIN)
    with pytest.raises(ConfigError, match="seed_pick"):
        CMGNetEstimator(seed_pick="yes")


def test_the_support_plane_runs_on_clouds_as_noisy_as_the_weights_gate(tmp_path):
    from cmgpipe.geometry.neighbours import cloud_noise_ratio
    from cmgpipe.models.cmgnet.estimator import FILTER_NOISE_K, CMGNetEstimator
    from cmgpipe.models.cmgnet.patches import support_pca_normals

    m = CMGNet(get_preset("fast")).eval()
    sp = sphere_points(5000)
    noisy = sp + np.random.default_rng(2).normal(0, 0.02, sp.shape).astype(np.float32)
    ratio = cloud_noise_ratio(noisy, FILTER_NOISE_K)
    assert ratio > 10 * cloud_noise_ratio(sp, FILTER_NOISE_K)
    sparse = {"min_points": 2000, "stride": 20, "refine_deg": 8.0, "refine_rel": 0.0}
    for name, gate in (("none", None), ("low", ratio / 2), ("high", ratio * 2)):
        meta = {"inference": {"views": 1, "sparse": sparse}}
        if gate is not None:
            meta["inference"]["support_plane"] = {"method": "support_pca", "min_noise_ratio": gate}
        save_weights(tmp_path / f"{name}.pt", m, "fast", meta)
    est = {
        k: CMGNetEstimator(weights=str(tmp_path / f"{k}.pt"), device="cpu") for k in ("none", "low", "high")
    }
    index = est["low"].patch_index(noisy)
    st = {}
    fb = est["low"]._support_plane(noisy, index, st)
    assert st["plane_noise_ratio"] == pytest.approx(ratio)
    rows = np.arange(0, 5000, 97)
    plane = fb(rows)  # the plane of the network's whole support: on a sphere, about the radius
    assert np.array_equal(plane, support_pca_normals(index, rows, m.cfg.neighbours_needed))
    assert unoriented_angles_deg(plane, sp[rows]).mean() < 5
    assert est["high"]._support_plane(noisy, index, {}) is None
    assert est["none"]._support_plane(noisy, index, {}) is None
    assert not est["low"].plane_on(sp) and est["low"].plane_on(noisy)  # the clean sphere is below the gate
    forced = dataclasses.replace(est["high"], support_plane=True)
    assert forced.plane_on(sp) and not dataclasses.replace(est["low"], support_plane=False).plane_on(noisy)
    with pytest.raises(ConfigError, match="support_plane"):
        CMGNetEstimator(support_plane="yes")
    low, high = {}, {}
    est["low"].estimate(noisy, stats=low)  # sparse (5,000 points, 1 seed in 20), no budget
    est["high"].estimate(noisy, stats=high)
    assert low["refined"] == 0 and low["support_plane"] > 0 and low["network_fraction"] == 250 / 5000
    assert high["refined"] == low["support_plane"] + low["seed_picked"] and high["support_plane"] == 0


def test_sparse_cmgnet_estimator_follows_the_weights_metadata_and_dense_on_request(tmp_path):
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator

    m = CMGNet(get_preset("fast")).eval()
    sparse = {"min_points": 2000, "stride": 20, "refine_deg": 8.0, "refine_rel": 2.0, "refine_max": 0.2}
    meta = {"inference": {"views": 1, "sparse": sparse}}
    save_weights(tmp_path / "w.pt", m, "fast", meta)
    pts = sphere_points(3000)
    q = np.arange(0, 3000, 7)
    st = {}
    est = CMGNetEstimator(weights=str(tmp_path / "w.pt"), device="cpu")
    assert est.sparse_settings(meta, 3000) == (20, 8.0, 2.0, 0.2)
    assert est.sparse_settings(meta, 1999)[0] == 1  # small clouds: the network on every point
    sparse = est.estimate(pts, q, stats=st)
    assert st["seeds"] == 150 and st["threshold_deg"] >= 8.0 and st["refined"] <= 0.2 * len(q)
    dense_est = CMGNetEstimator(weights=str(tmp_path / "w.pt"), device="cpu", seeds=1.0)
    dense = dense_est.estimate(pts, q, stats=st)
    assert st["network_fraction"] == 1.0
    assert unoriented_angles_deg(dense, predict_cloud(m, pts, q, progress=False)).max() < 1e-3
    assert sparse.shape == dense.shape and np.allclose(np.linalg.norm(sparse, axis=1), 1, atol=1e-5)
    capped = CMGNetEstimator(weights=str(tmp_path / "w.pt"), device="cpu", refine_max=0.01, refine_spread=3.0)
    assert capped.sparse_settings(meta, 3000) == (20, 3.0, 2.0, 0.01)
    budget = CMGNetEstimator(weights=str(tmp_path / "w.pt"), device="cpu", time_budget=60.0)
    assert budget.sparse_settings(meta, 1999)[0] == 20  # a time budget: sparse at any size
    with pytest.raises(ConfigError, match="time_budget"):
        CMGNetEstimator(time_budget=0)
    with pytest.raises(ConfigError):
        CMGNetEstimator(refine_spread=-1.0)
    with pytest.raises(ConfigError):
        CMGNetEstimator(refine_max=1.5)


def test_shipped_fast_weights_load_and_predict_sensible_normals():
    from cmgpipe.core.data import State
    from cmgpipe.geometry.closest import reference_normals
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.models.cmgnet.weights import shipped_weights
    from cmgpipe.stages.corrupt import Corrupt
    from cmgpipe.stages.load import LoadShape

    path = shipped_weights("fast")
    assert path is not None
    model, meta = load_weights(path)
    assert meta["preset"] == "fast" and meta["num_params"] == count_parameters(model)
    assert meta["training"]["command"].startswith("cmgpipe train") and "evaluation" in meta
    s = Corrupt(noise=0.006).apply(LoadShape("torus", 30000).apply(State(seed=5)))
    q = np.arange(0, 30000, 100)
    n = CMGNetEstimator(device="cpu").estimate(s.cloud.points, q)
    err = unoriented_angles_deg(n, reference_normals(s)[q])
    assert np.sqrt(np.mean(err**2)) < 15


def test_cloud_smaller_than_a_patch_warns_and_still_gives_unit_normals(caplog):
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator

    pts = sphere_points(150)
    with caplog.at_level("WARNING"):
        n = CMGNetEstimator(device="cpu").estimate(pts)
    assert "fewer than the" in caplog.text and n.shape == (150, 3)
    assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-4)


def test_bf16_autocast_runs_and_stays_close_to_fp32():
    from cmgpipe.models.cmgnet.inference import predict_patches

    m = randomise_batchnorm(tiny())
    x = unit_patches(8, 64)
    n32 = predict_patches(m, x, batch_size=4)
    n16 = predict_patches(m, x, batch_size=4, precision="bf16")
    assert n16.dtype == torch.float32 and torch.isfinite(n16).all()
    assert torch.allclose(n16.norm(dim=-1), torch.ones(8), atol=1e-3)
    cos = (n16 * n32).sum(-1).abs().clamp(max=1)
    assert torch.rad2deg(torch.acos(cos)).mean() < 5.0  # bf16 rounding, not a different function


def test_bf16_keeps_local_feature_extraction_in_float32_on_cpu():
    """The LFE branches run in float32 under CPU bf16 autocast (faster there); the hierarchy does not."""
    from cmgpipe.models.cmgnet.inference import predict_patches

    m = tiny()
    seen = {}
    for name in ("lfe_small", "lfe_large", "phi3"):
        getattr(m.encoder, name).register_forward_hook(
            lambda mod, i, o, name=name: seen.__setitem__(name, o.dtype)
        )
    predict_patches(m, unit_patches(2, 64), batch_size=2, precision="bf16")
    assert seen == {"lfe_small": torch.float32, "lfe_large": torch.float32, "phi3": torch.bfloat16}


def test_fused_linear_matches_linear_relu_and_only_runs_without_autograd():
    import torch.nn.functional as F

    from cmgpipe.models.cmgnet.layers import fused_linear, fused_linear_applies, onednn_bf16

    if not torch.backends.mkldnn.is_available():
        pytest.skip("this PyTorch build has no oneDNN")
    torch.manual_seed(0)
    x, w, b = torch.randn(4096, 16), torch.randn(32, 16), torch.randn(32)
    ref = F.relu(F.linear(x, w, b))
    with torch.inference_mode():
        assert fused_linear_applies(x) and not fused_linear_applies(x[:100])  # float32: large inputs only
        assert torch.allclose(fused_linear(x, w, b, relu=True), ref, atol=1e-4)
        assert torch.allclose(fused_linear(x, w, b, relu=False), F.linear(x, w, b), atol=1e-4)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            # bf16: fused wherever oneDNN has bf16 on this CPU (not on AVX2-only CPUs: F.linear's path)
            assert fused_linear_applies(x[:100]) == fused_linear_applies(x) == onednn_bf16()
            y = fused_linear(x, w, b, relu=True) if onednn_bf16() else F.relu(F.linear(x, w, b))
        assert y.dtype == torch.bfloat16 and torch.allclose(y.float(), ref, atol=0.1, rtol=0.02)
    assert not fused_linear_applies(x)  # autograd on: the plain path, which has a backward


STRIDED = dataclasses.replace(TINY, patch_support=160)


def _single_view(model, pts, q, phase):
    p, u = make_patches(PatchIndex(pts), q, model.cfg.patch_ranks(phase))
    from cmgpipe.models.cmgnet.inference import predict_patches

    return (predict_patches(model, p).unsqueeze(1) @ u.transpose(1, 2)).squeeze(1).numpy()


def test_view_ranks_subsample_the_same_support_nearest_first():
    assert not TINY.has_views and STRIDED.has_views
    base = np.concatenate([np.arange(16), np.round(np.linspace(16, 159, 48))])
    assert np.array_equal(STRIDED.patch_ranks(), base)  # phase 0: the trained patch
    sets = STRIDED.view_ranks(3)
    for r in sets:
        assert len(r) == 64 and np.array_equal(r[:16], np.arange(16))
        assert (np.diff(r) >= 0).all() and r.max() == 159
    assert not np.array_equal(sets[0][16:], sets[1][16:]) and not np.array_equal(sets[1][16:], sets[2][16:])


def test_two_views_give_the_bisector_of_the_two_single_views():
    torch.manual_seed(0)
    m = CMGNet(STRIDED).eval()
    pts = sphere_points(3000) * np.array([1.0, 0.6, 0.3], np.float32)
    q = np.arange(0, 3000, 61)
    a, b = _single_view(m, pts, q, 0.0), _single_view(m, pts, q, 0.5)
    assert np.allclose(
        predict_cloud(m, pts, q, progress=False), a / np.linalg.norm(a, axis=1, keepdims=True), atol=1e-5
    )
    v = predict_cloud(m, pts, q, progress=False, views=2)
    assert np.allclose(np.linalg.norm(v, axis=1), 1, atol=1e-5)
    ab, av, bv = unoriented_angles_deg(a, b), unoriented_angles_deg(a, v), unoriented_angles_deg(b, v)
    assert ab.max() > 1  # the views differ, so the test can fail
    assert np.allclose(av, ab / 2, atol=0.05) and np.allclose(bv, ab / 2, atol=0.05)


def test_views_keep_rotation_equivariance_and_refuse_dense_patches():
    from scipy.spatial.transform import Rotation

    torch.manual_seed(1)
    m = CMGNet(STRIDED).eval()
    pts = sphere_points(3000) * np.array([1.0, 0.6, 0.3], np.float32)
    rot = Rotation.from_euler("xyz", [10, 40, -60], degrees=True).as_matrix().astype(np.float32)
    q = np.arange(0, 3000, 97)
    a = predict_cloud(m, pts, q, progress=False, views=3)
    b = predict_cloud(m, pts @ rot.T, q, progress=False, views=3)
    assert unoriented_angles_deg(b, a @ rot.T).max() < 0.5
    with pytest.raises(ConfigError, match="strided patch"):
        predict_cloud(tiny(), pts, q, progress=False, views=2)


def test_estimator_views_default_to_the_weights_metadata(tmp_path):
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator

    torch.manual_seed(2)
    m = CMGNet(STRIDED).eval()
    save_weights(tmp_path / "v.pt", m, "tiny", {"inference": {"views": 3}})
    pts = sphere_points(2000)
    q = np.arange(0, 2000, 50)
    n = CMGNetEstimator(weights=str(tmp_path / "v.pt"), device="cpu").estimate(pts, q)
    assert np.allclose(n, predict_cloud(m, pts, q, progress=False, views=3), atol=1e-5)
    n1 = CMGNetEstimator(weights=str(tmp_path / "v.pt"), device="cpu", views=1).estimate(pts, q)
    assert np.allclose(n1, predict_cloud(m, pts, q, progress=False), atol=1e-5)
    with pytest.raises(ConfigError, match="views"):
        CMGNetEstimator(views=0)


def test_adaptive_views_run_the_extra_views_only_where_the_first_two_disagree():
    from cmgpipe.models.cmgnet.inference import combine_views, disagreement_deg, predict_views

    torch.manual_seed(3)
    m = CMGNet(STRIDED).eval()
    pts = sphere_points(3000) * np.array([1.0, 0.6, 0.3], np.float32)
    q = np.arange(0, 3000, 23)
    preds = predict_views(m, pts, q, 4)  # view_order: phases 0, 0.5, 0.25, 0.75
    gap = disagreement_deg(preds[0], preds[1]).numpy()
    tau = float(np.median(gap))
    assert gap.max() > 1 and 0.3 < (gap >= tau).mean() < 0.7  # a real mix of refined and kept points
    st, pairs = {}, np.empty((len(q), 2, 3), np.float32)
    adaptive = predict_cloud(m, pts, q, progress=False, views=4, refine_deg=tau, stats=st, view_pairs=pairs)
    assert st["passes"] == pytest.approx(2 + 2 * (gap >= tau).mean())
    assert np.allclose(pairs, preds[:2].transpose(0, 1).numpy(), atol=1e-5)  # the first two views, as run
    acc, rows = combine_views(preds, tau)
    assert np.array_equal(rows.numpy(), gap >= tau)
    assert np.allclose(adaptive, torch.nn.functional.normalize(acc, dim=-1).numpy(), atol=1e-5)
    two, every = (predict_cloud(m, pts, q, progress=False, views=v) for v in (2, 4))
    kept, refined = gap < tau, gap >= tau
    assert np.allclose(adaptive[kept], two[kept], atol=1e-5)  # kept points: the two-view average
    assert np.allclose(adaptive[refined], every[refined], atol=1e-5)  # refined points: every view
    assert unoriented_angles_deg(adaptive[refined], two[refined]).max() > 0.1  # so those checks can fail
    assert np.allclose(predict_cloud(m, pts, q, progress=False, views=4, refine_deg=180.0), two, atol=1e-5)
    with pytest.raises(ConfigError, match="refine_deg"):
        predict_cloud(m, pts, q, progress=False, views=4, refine_deg=-1.0)


def test_sparse_inference_runs_the_metadata_views_on_seeds_and_on_refined_points(tmp_path):
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.models.cmgnet.sparse import lattice_seeds

    torch.manual_seed(5)
    m = CMGNet(STRIDED).eval()
    sparse = {"min_points": 2000, "stride": 20, "refine_deg": 4.0, "refine_rel": 0.0, "seed_views": 1}
    save_weights(tmp_path / "s.pt", m, "tiny", {"inference": {"views": 3, "sparse": sparse}})
    pts = sphere_points(3000) * np.array([1.0, 0.6, 0.3], np.float32)
    seeds = lattice_seeds(pts, 20)
    est = CMGNetEstimator(weights=str(tmp_path / "s.pt"), device="cpu")
    assert est.sparse_views(est.load()[1], 3) == (1, 3)
    st = {}
    n = est.estimate(pts, stats=st)
    one, three = (predict_cloud(m, pts, progress=False, views=v) for v in (1, 3))
    assert unoriented_angles_deg(one[seeds], three[seeds]).max() > 0.1  # the views differ: checks can fail
    assert np.allclose(n[seeds], one[seeds], atol=1e-5)  # seeds: one view
    refined = np.setdiff1d(np.flatnonzero(unoriented_angles_deg(n, three) < 1e-3), seeds)
    assert 0 < len(refined) and len(refined) == st["refined"]  # refined points: the default three views
    forced = CMGNetEstimator(weights=str(tmp_path / "s.pt"), device="cpu", views=3).estimate(pts, seeds)
    assert np.allclose(forced, three[seeds], atol=1e-5)  # views given: everywhere


def test_estimator_refine_deg_defaults_to_the_weights_metadata(tmp_path):
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator

    torch.manual_seed(4)
    m = CMGNet(STRIDED).eval()
    save_weights(tmp_path / "r.pt", m, "tiny", {"inference": {"views": 4, "refine_deg": 2.5}})
    pts = sphere_points(2000)
    q = np.arange(0, 2000, 40)
    est = CMGNetEstimator(weights=str(tmp_path / "r.pt"), device="cpu")
    assert np.allclose(
        est.estimate(pts, q), predict_cloud(m, pts, q, progress=False, views=4, refine_deg=2.5), atol=1e-5
    )
    every = CMGNetEstimator(weights=str(tmp_path / "r.pt"), device="cpu", refine_deg=0.0).estimate(pts, q)
    assert np.allclose(every, predict_cloud(m, pts, q, progress=False, views=4), atol=1e-5)
    with pytest.raises(ConfigError, match="refine_deg"):
        CMGNetEstimator(refine_deg=-2)


def test_progress_meter_logs_rate_and_eta_without_a_terminal(caplog):
    import logging

    from cmgpipe.core.progress import Meter

    caplog.set_level(logging.INFO, logger="cmgpipe.progress")
    m = Meter(1000, "cmgnet", "patch", bar=False, interval=0.0)
    for _ in range(4):
        m.update(250)
    m.close()
    lines = [r.getMessage() for r in caplog.records if r.name == "cmgpipe.progress"]
    assert lines[0].startswith("cmgnet: 250/1,000 patches (25%)") and "left" in lines[0]
    assert lines[-1].startswith("cmgnet: done, 1,000/1,000 patches (100%)")


def test_pool_max_matches_amax_values_and_gradients():
    from cmgpipe.models.cmgnet.layers import pool_max

    x = torch.randn(4, 7, 5, requires_grad=True)
    g = torch.randn(4, 5)
    a = torch.autograd.grad(x.amax(dim=1), x, g)[0]
    y = pool_max(x, 1)
    assert torch.equal(y, x.amax(dim=1))
    assert torch.allclose(torch.autograd.grad(y, x, g)[0], a)
    tied = torch.zeros(3, 4, requires_grad=True)  # every entry the maximum: one takes the whole gradient
    grad = torch.autograd.grad(pool_max(tied, 1).sum(), tied)[0]
    assert torch.equal(grad.sum(1), torch.ones(3)) and (grad.count_nonzero(1) == 1).all()
    with torch.no_grad():
        assert torch.equal(pool_max(x, 1, keepdim=True), x.amax(dim=1, keepdim=True))


def test_training_gradients_with_pool_max_equal_those_with_amax(monkeypatch):
    import cmgpipe.models.cmgnet.network as network

    x = unit_patches(6, 64, seed=3)
    grads = []
    for amax in (False, True):
        if amax:
            monkeypatch.setattr(network, "pool_max", lambda t, dim, keepdim=False: t.amax(dim, keepdim))
        m = randomise_batchnorm(tiny()).train()
        n, w, r = m(x)
        (n.sum() + w.sum()).backward()
        grads.append(torch.cat([p.grad.flatten() for p in m.parameters() if p.grad is not None]))
    assert grads[0].shape == grads[1].shape and grads[0].abs().max() > 0
    assert (grads[0] - grads[1]).abs().max() < 1e-4 * max(1.0, grads[0].abs().max().item())


def test_estimator_normal_filter_follows_the_metadata_and_its_noise_gate(tmp_path):
    from cmgpipe.geometry.neighbours import cloud_noise_ratio
    from cmgpipe.geometry.normal_filter import bilateral_normal_filter
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator

    torch.manual_seed(5)
    m = CMGNet(STRIDED).eval()
    rule = {"k": 8, "angle_deg": 30, "iterations": 1}
    save_weights(tmp_path / "f.pt", m, "tiny", {"inference": {"normal_filter": {**rule, "skip_below": 0.01}}})
    save_weights(tmp_path / "plain.pt", m, "tiny")
    clean = sphere_points(2000)
    noisy = (clean * (1 + 0.03 * np.random.default_rng(6).normal(size=(2000, 1)))).astype(np.float32)
    assert cloud_noise_ratio(clean, 32) < 0.01 <= cloud_noise_ratio(noisy, 32)
    est = CMGNetEstimator(weights=str(tmp_path / "f.pt"), device="cpu")
    plain = CMGNetEstimator(weights=str(tmp_path / "plain.pt"), device="cpu")
    stats = {}
    assert np.allclose(est.estimate(clean, stats=stats), plain.estimate(clean), atol=1e-6)  # below the gate
    assert stats["normal_filter"] is False
    raw = plain.estimate(noisy)
    out = est.estimate(noisy, stats=stats)
    assert stats["normal_filter"] is True
    assert np.allclose(out, bilateral_normal_filter(noisy, raw, **rule), atol=1e-5)
    q = np.arange(0, 2000, 50)
    assert np.allclose(est.estimate(noisy, q), out[q], atol=1e-5)  # query rows: the same normals
    off = CMGNetEstimator(weights=str(tmp_path / "f.pt"), device="cpu", normal_filter=False)
    assert np.allclose(off.estimate(noisy), raw, atol=1e-6)
    forced = CMGNetEstimator(weights=str(tmp_path / "f.pt"), device="cpu", normal_filter=True)  # no gate
    assert np.allclose(
        forced.estimate(clean), bilateral_normal_filter(clean, plain.estimate(clean), **rule), atol=1e-5
    )
    bare = CMGNetEstimator(
        weights=str(tmp_path / "plain.pt"), device="cpu", normal_filter=True
    )  # names no rule
    assert np.allclose(bare.estimate(noisy), bilateral_normal_filter(noisy, raw, 16, 30.0, 1), atol=1e-5)
    with pytest.raises(ConfigError, match="normal_filter"):
        CMGNetEstimator(normal_filter="yes")


def test_a_stronger_filter_tier_runs_where_the_noise_reaches_its_gate_tiled_or_not(tmp_path):
    from cmgpipe.geometry.neighbours import cloud_noise_ratio
    from cmgpipe.geometry.normal_filter import bilateral_normal_filter
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.stages.tiled import tiled_normals

    torch.manual_seed(5)
    m = CMGNet(STRIDED).eval()
    base, strong = {"k": 8, "angle_deg": 30, "iterations": 1}, {"k": 24, "angle_deg": 45, "iterations": 2}
    rng = np.random.default_rng(6)
    clean = sphere_points(2000)
    mild, heavy = ((clean * (1 + s * rng.normal(size=(2000, 1)))).astype(np.float32) for s in (0.03, 0.1))
    r_mild, r_heavy = cloud_noise_ratio(mild, 32), cloud_noise_ratio(heavy, 32)
    assert 0.01 <= r_mild < r_heavy
    gate = (r_mild + r_heavy) / 2
    rule = {**base, "skip_below": 0.01, "tiers": [{**strong, "skip_below": gate}]}
    save_weights(tmp_path / "t.pt", m, "tiny", {"inference": {"normal_filter": rule}})
    params = {"weights": str(tmp_path / "t.pt"), "device": "cpu"}
    est, plain = CMGNetEstimator(**params), CMGNetEstimator(**params, normal_filter=False)
    for cloud, settings in ((mild, base), (heavy, strong)):
        stats = {}
        out = est.estimate(cloud, stats=stats)
        assert (stats["normal_filter_k"], stats["normal_filter_passes"]) == (
            settings["k"],
            settings["iterations"],
        )
        assert np.allclose(out, bilateral_normal_filter(cloud, plain.estimate(cloud), **settings), atol=1e-5)
        q = np.arange(0, 2000, 97)
        assert np.allclose(est.estimate(cloud, q), out[q], atol=1e-5)
    tiled = tiled_normals(heavy, "cmgnet", params, tile_points=700)
    s = np.sign((tiled * out).sum(1, keepdims=True))
    assert float(np.abs(tiled * s - out).max()) <= 1e-5  # the tier decided on the whole cloud
    with pytest.raises(ConfigError, match="normal_filter"):
        CMGNetEstimator(normal_filter={"k": 8, "radius": 1.0})


def test_the_strongest_filter_tier_a_noise_ratio_reaches_applies():
    from cmgpipe.models.cmgnet.weights import reached_normal_filter

    base, mid, top = ({"k": k, "angle_deg": 30, "iterations": 1} for k in (16, 32, 128))
    rule = {**base, "skip_below": 0.02, "tiers": [{**mid, "skip_below": 0.2}, {**top, "skip_below": 0.5}]}
    for ratio, settings in ((0.01, {}), (0.02, base), (0.3, mid), (0.5, top), (0.9, top)):
        assert reached_normal_filter(rule, ratio) == settings
    assert reached_normal_filter(base, 0.0) == base  # no gate: every cloud


def test_run_record_gives_the_estimators_decisions(tmp_path):
    from cmgpipe.core.composition import Pipeline
    from cmgpipe.core.data import PointCloud, State
    from cmgpipe.stages.normals import EstimateNormals

    torch.manual_seed(5)
    rule = {"k": 8, "angle_deg": 30, "iterations": 1}
    save_weights(
        tmp_path / "f.pt",
        CMGNet(STRIDED).eval(),
        "tiny",
        {"inference": {"normal_filter": {**rule, "skip_below": 0.01}}},
    )
    clean = sphere_points(2000)
    noisy = (clean * (1 + 0.03 * np.random.default_rng(6).normal(size=(2000, 1)))).astype(np.float32)
    params = {"weights": str(tmp_path / "f.pt"), "device": "cpu"}
    for cloud, filtered in ((clean, False), (noisy, True)):
        pipe = Pipeline([("n", EstimateNormals("cmgnet", params))])
        _, report = pipe.run(State(cloud=PointCloud(cloud)))
        rec = report.stages[0]
        assert rec.details["normal_filter"] is filtered
        assert (
            rec.details["filter_noise_ratio"] >= 0.01
            if filtered
            else rec.details["filter_noise_ratio"] < 0.01
        )
        assert rec.details["network_fraction"] == 1.0
        assert f"normal filter {'on (k 8 ×1, ' if filtered else 'off ('}noise ratio" in rec.summary
        assert json.loads(report.to_json())["stages"][0]["details"]["normal_filter"] is filtered
    _, report = Pipeline([("n", EstimateNormals("pca"))]).run(State(cloud=PointCloud(noisy)))
    assert report.stages[0].details == {} and "(" not in report.stages[0].summary


@pytest.mark.parametrize("whole_cloud", [True, False])
def test_a_time_budget_leaves_the_normal_filter_its_timed_passes(monkeypatch, whole_cloud):
    from cmgpipe.geometry import normal_filter
    from cmgpipe.models.cmgnet import estimator as est_mod
    from cmgpipe.models.cmgnet.estimator import FILTER_MARGIN, CMGNetEstimator

    pts = sphere_points(3000)
    q = None if whole_cloud else np.arange(0, 3000, 50)
    seen = {}
    monkeypatch.setattr(est_mod.time, "perf_counter", lambda: 100.0)  # a clock standing still
    monkeypatch.setattr(normal_filter, "pass_seconds_per_row", lambda p, nb, a=30.0: 1e-3)

    def network(self, points, query, stats, index, start, noise=None):
        seen["start"], seen["asked"] = start, query
        rows = np.arange(len(points)) if query is None else query
        return points[rows] / np.linalg.norm(points[rows], axis=1, keepdims=True)

    monkeypatch.setattr(CMGNetEstimator, "_network_normals", network)
    settings = {"k": 8, "angle_deg": 30.0, "iterations": 2}
    budget = CMGNetEstimator(device="cpu", normal_filter=settings, time_budget=60.0)
    n = budget.estimate(pts, q)
    rows = 2 * len(pts)  # two passes over every point
    if not whole_cloud:
        rings = normal_filter.query_rings(pts, q, 8, 2)[0]
        rows = len(rings[0]) + len(rings[1])  # the passes' rows: the query, then its ring
        assert np.array_equal(np.sort(seen["asked"]), rings[2])
    assert seen["start"] == pytest.approx(100.0 - FILTER_MARGIN * rows * 1e-3)
    exact = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    filtered = normal_filter.bilateral_normal_filter(pts, exact, **settings)  # the filter still runs
    assert unoriented_angles_deg(n, filtered if whole_cloud else filtered[q]).max() < 1e-3
    CMGNetEstimator(device="cpu", normal_filter=settings).estimate(pts, q)
    assert seen["start"] == 100.0  # no budget: nothing reserved
