"""Orientation on scans: simulated multi-view scans, per-point scanner positions, propagation per part with
warnings for uncertain parts, the ground-truth-free uncertainty measure, and orientation as a compare axis."""

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from cmgpipe.core.data import Mesh, PointCloud
from cmgpipe.core.errors import ConfigError, InputError
from cmgpipe.core.registry import ORIENTERS
from cmgpipe.geometry.closest import closest_on_mesh
from cmgpipe.geometry.metrics import orientation_error_rate, orientation_flip_rate, orientation_uncertainty
from cmgpipe.geometry.neighbours import knn
from cmgpipe.geometry.sampling import sample_mesh
from cmgpipe.geometry.scanner import simulate_scan
from cmgpipe.geometry.shapes import make_shape
from cmgpipe.models.orient import (
    coarse_factor,
    orient_mst,
    orient_propagate,
    orient_viewpoint,
    reflection_agreement,
    upward_flips,
)
from cmgpipe.models.pca import PCAEstimator
from tests.conftest import run_cli, sphere_points

STANFORD = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "scans" / "stanford_bunny_range"


def test_simulated_scan_lies_on_the_mesh_and_faces_its_scanners():
    mesh = make_shape("fandisk")
    s = simulate_scan(mesh, points=20000, views=5, range_noise=0.0, misalignment=0.0, seed=3)
    assert 15000 < len(s["points"]) < 26000 and set(np.unique(s["view"])) == set(range(5))
    d = closest_on_mesh(mesh, s["points"])[0] / mesh.bbox_diagonal()
    assert np.quantile(d, 0.99) < 1e-4  # float32 rays
    facing = ((s["origins"] - s["points"]) * s["normals"]).sum(1)
    assert (facing > 0).mean() > 0.999  # a scanner sees the outside of the part
    noisy = simulate_scan(mesh, points=20000, views=5, range_noise=0.004, misalignment=0.001, seed=3)
    dn = closest_on_mesh(mesh, noisy["points"])[0] / mesh.bbox_diagonal()
    assert 0.001 < np.median(dn) < 0.004  # noise of the asked size along the ray (its normal part)


def test_mixed_pixels_trail_behind_silhouettes_and_the_default_filter_removes_the_far_ones():
    from cmgpipe.models.outliers import robust_outliers

    mesh = make_shape("cylinder")
    clean = simulate_scan(mesh, points=20000, views=5, range_noise=0.0, misalignment=0.0, seed=3)
    s = simulate_scan(
        mesh, points=20000, views=5, range_noise=0.0, misalignment=0.0, seed=3, mixed_pixels=0.5
    )
    mixed = ~np.isfinite(s["normals"]).all(axis=1)
    assert len(s["points"]) == len(clean["points"]) and 0.02 < mixed.mean() < 0.2
    np.testing.assert_array_equal(s["points"][~mixed], clean["points"][~mixed])  # the rest is the same scan
    ray = s["points"] - s["origins"]
    behind = (
        np.linalg.norm(ray, axis=1)[mixed] - np.linalg.norm(clean["points"] - clean["origins"], axis=1)[mixed]
    )
    assert (behind >= 0).all()  # along the ray, never in front of the surface it grazed
    d = closest_on_mesh(mesh, s["points"])[0] / mesh.bbox_diagonal()
    flagged = robust_outliers(s["points"])
    assert (mixed & (d > 0.05)).sum() > 100 and flagged[mixed & (d > 0.05)].mean() > 0.95
    assert flagged[mixed & (d > 0.02)].mean() > 0.8  # nearer ones hug the surface they grazed
    assert flagged[~mixed].mean() < 0.001


def test_per_point_origins_follow_subsets_and_are_checked():
    p = sphere_points(100)
    c = PointCloud(p, origin=p * 3)
    sub = c.subset(np.arange(0, 100, 2))
    assert sub.origin.shape == (50, 3) and np.allclose(sub.origin, p[::2] * 3)
    assert PointCloud(p, origin=[0, 0, 1]).origin.shape == (3,)
    with pytest.raises(InputError, match="origin has 7 rows"):
        PointCloud(p, origin=np.zeros((7, 3)))


def test_uncertainty_is_zero_when_consistent_and_counts_flips():
    p = sphere_points(4000)
    assert orientation_uncertainty(p, p) == 0.0
    flipped = p.copy()
    idx = np.random.default_rng(0).choice(len(p), 40, replace=False)
    flipped[idx] *= -1
    assert orientation_uncertainty(p, flipped) == pytest.approx(0.01, abs=0.002)


def test_propagation_orients_every_part_and_names_an_uncertain_one(caplog):
    rng = np.random.default_rng(1)
    a, b = sphere_points(3000, seed=1), sphere_points(3000, seed=2) + np.float32(10)
    blob = (rng.normal(size=(400, 3)) * 0.3 + np.array([0, 20, 0])).astype(np.float32)  # no surface at all
    pts = np.vstack([a, b, blob])
    truth = np.vstack([a, b - 10, rng.normal(size=(400, 3))]).astype(np.float32)
    truth /= np.linalg.norm(truth, axis=1, keepdims=True)
    signs = np.where(rng.random(len(pts)) < 0.5, -1, 1).astype(np.float32)[:, None]
    with caplog.at_level(logging.WARNING, logger="cmgpipe.models.orient"):
        out = orient_propagate(pts, truth * signs)
    assert orientation_error_rate(out[:6000], truth[:6000]) == 0.0  # both spheres outward (top faces +z)
    assert len([r for r in caplog.records if "part" in r.message and "uncertain" in r.message]) >= 1
    assert all("around [" in r.message for r in caplog.records)


def test_propagation_over_the_tree_turns_an_inward_sphere_outward():
    p = sphere_points(3000)
    out = orient_mst(p, -p)  # all inward; the top point must face +z, and everything follows it
    assert orientation_error_rate(out, p) == 0.0


def test_reflection_rule_agrees_where_the_dot_product_is_wrong():
    """Outward normals, correctly signed: an acute crease (faces 120° apart), a thin sheet's two sides and an
    arc all give positive agreement, where Hoppe's <n_i, n_j> is negative for the first two."""
    from cmgpipe.models.orient import reflection_agreement

    a = np.radians(30)  # each face's normal 60° from the crease's bisector (+y)
    centres = np.array(
        [
            [-np.sin(a), -np.cos(a), 0],
            [np.sin(a), -np.cos(a), 0],
            [0, 0, 0.01],
            [0, 0, -0.01],
            [1, 0, 0],
            [0, 1, 0],
        ],
        np.float32,
    )
    normals = np.array(
        [[-np.cos(a), np.sin(a), 0], [np.cos(a), np.sin(a), 0], [0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0]],
        np.float32,
    )  # a wedge whose apex is the origin; a sheet of thickness 0.02; two points of the unit circle
    r, c = np.array([0, 2, 4]), np.array([1, 3, 5])
    assert (np.sum(normals[r] * normals[c], axis=1)[:2] < 0).all()
    agree = reflection_agreement(centres, normals, r, c)
    assert np.allclose(agree, 1.0, atol=1e-5)
    assert np.allclose(
        reflection_agreement(centres, normals * [[1], [-1], [1], [-1], [1], [-1]], r, c), -1.0, atol=1e-5
    )


@pytest.mark.parametrize("method", [orient_mst, orient_propagate])
@pytest.mark.parametrize("noise", [0.0, 0.004])
def test_exact_normals_cross_sharp_creases(method, noise):
    """CAD parts whose faces meet at creases where the normals are over 90° apart: across them Hoppe's dot
    product has the wrong sign (a quarter to half of these parts came out flipped); the patch votes
    orient every face."""
    from cmgpipe.geometry.procedural import random_cad_parts
    from cmgpipe.geometry.sampling import sample_mesh

    rng = np.random.default_rng(3)
    for mesh in random_cad_parts(4, 123)[2:]:
        p, g, _ = sample_mesh(mesh, 8000, rng)
        assert (np.einsum("nd,nkd->nk", g, g[knn(p, p, 16)]) < -0.2).any()  # creases over 100°
        p = (p + rng.normal(0, noise * mesh.bbox_diagonal(), p.shape)).astype(np.float32)
        scrambled = g * np.where(rng.random(len(g)) < 0.5, -1, 1).astype(np.float32)[:, None]
        err = orientation_error_rate(method(p, scrambled), g)
        assert min(err, 1 - err) < 0.005  # consistent (mst: the global sign is the top point's)


@pytest.mark.parametrize("method", [orient_mst, orient_propagate])
def test_noisy_multi_view_scan_orientation(method):
    mesh = make_shape("fandisk")
    s = simulate_scan(mesh, points=30000, views=6, range_noise=0.004, misalignment=0.001, seed=4)
    n = PCAEstimator(k=32).estimate(s["points"])
    args = (s["origins"],) if method is orient_propagate else ()
    assert orientation_error_rate(method(s["points"], n, *args), s["normals"]) < 0.005
    # the scanners alone are wrong at grazing views; propagation is not
    assert orientation_error_rate(orient_viewpoint(s["points"], n, s["origins"]), s["normals"]) > 0.005


def test_stanford_range_scans_read_with_their_scanners(shared_data):
    from cmgpipe.core.io import read_cloud, read_mesh

    c = read_cloud(STANFORD / "bun.conf")
    assert len(c) > 300_000 and c.origin.shape == (len(c), 3) and len(c.meta["scans"]) == 10
    gt = read_mesh(shared_data / "meshes" / "bun_zipper.ply")
    d, ref, _ = closest_on_mesh(gt, c.points)
    assert np.median(d) < 2e-4  # registered: every scan lands on the reconstruction
    sub = c.subset(np.arange(0, len(c), 4))
    n = PCAEstimator(k=24).estimate(sub.points)
    assert orientation_error_rate(orient_propagate(sub.points, n, sub.origin), ref[::4]) < 0.001


def test_reconstruct_a_simulated_scan_from_the_cli(tmp_path):
    r = run_cli(
        [
            "reconstruct",
            "--shape",
            "box",
            "--scan",
            "5",
            "--points",
            "20000",
            "--noise",
            "0.003",
            "--depth",
            "6",
            "--json",
            "-o",
            str(tmp_path / "o"),
        ]
    )
    assert r.exit_code == 0, r.output
    m = json.loads(r.stdout)
    assert m["orientation_error_rate"] < 0.01 and m["orientation_uncertainty"] < 0.05 and m["smd"] < 0.005
    assert 0 <= m["orientation_flip_rate"] <= m["orientation_error_rate"]
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    orient = next(s for s in report["stages"] if s["name"] == "orient")
    assert report["stages"][0]["type"] == "scan" and "propagate" in orient["summary"]


def test_compare_takes_orientation_as_an_axis(tmp_path):
    r = run_cli(
        [
            "compare",
            "--shapes",
            "torus",
            "--noise",
            "0.003",
            "--estimators",
            "pca:k=16",
            "--orient",
            "oracle,propagate",
            "--scan",
            "4",
            "--points",
            "6000",
            "--depth",
            "5",
            "-o",
            str(tmp_path / "c"),
        ]
    )
    assert r.exit_code == 0, r.output
    rows = json.loads((tmp_path / "c" / "results.json").read_text())
    assert sorted(row["orient"] for row in rows) == ["oracle", "propagate"]
    assert "pca:k=16 | propagate" in (tmp_path / "c" / "summary.md").read_text()
    oracle = next(row for row in rows if row["orient"] == "oracle")
    assert oracle["orientation_error_rate"] == 0.0 and oracle["scan"] == 4


@pytest.mark.parametrize("count", [1, 2, 3])
def test_orienting_a_handful_of_points(count):
    p = sphere_points(count)
    for method in (orient_mst, orient_propagate):
        out = method(p, -p)
        assert out.shape == (count, 3) and np.isfinite(out).all()
        assert np.allclose(np.abs(np.sum(out * p, axis=1)), 1.0, atol=1e-5)  # signs changed, directions kept


def test_flip_rate_counts_wrong_signs_not_normals_off_by_more_than_60_degrees():
    p = sphere_points(4000, seed=5)  # outward normals are the positions
    n = p.copy()
    n[:400] *= -1  # flipped: 10 %
    tangent = np.cross(p[400:800], [0.0, 0.0, 1.0])  # 80° off the true line, on its wrong side: 10 %
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    n[400:800] = -(np.cos(np.radians(80)) * p[400:800] + np.sin(np.radians(80)) * tangent)
    assert orientation_error_rate(n, p) == pytest.approx(0.2)
    assert orientation_flip_rate(n, p) == pytest.approx(0.1)
    assert orientation_flip_rate(n, p, min_cos=0.1) == pytest.approx(0.2)
    ref = p.copy()
    ref[:400] = np.nan  # rows without a reference are left out
    assert orientation_flip_rate(n, ref) == 0.0


def wedge_prism(angle_deg: float, length: float = 2.0) -> Mesh:
    """A triangular prism whose cross-section has angles ``angle_deg`` and two of (180 − angle) / 2: every
    long edge acute. Outward faces."""
    a = np.radians(angle_deg)
    tri = np.array([[0.0, 0.0], [1.0, 0.0], [np.cos(a), np.sin(a)]])
    v = np.r_[np.c_[tri, np.zeros(3)], np.c_[tri, np.full(3, length)]]
    f = [[0, 2, 1], [3, 4, 5]]
    for i in range(3):
        j = (i + 1) % 3
        f += [[i, j, j + 3], [i, j + 3, i + 3]]
    return Mesh(v.astype(np.float32), np.array(f))


@pytest.mark.parametrize("angle", [50, 70])
def test_faces_meeting_at_acute_edges_keep_their_signs(angle):
    # exact normals, random signs: at an acute edge the crease points' normals line up from one face's
    # normal to the other's negative in steps under 32°; patches that let them in flip whole faces
    # (about a third of the points wrong on these prisms before crease points were kept out)
    rng = np.random.default_rng(angle)
    p, n, _ = sample_mesh(wedge_prism(angle), 8000, rng)
    scrambled = n * np.where(rng.random(len(p)) < 0.5, -1, 1)[:, None]
    assert orientation_error_rate(orient_propagate(p, scrambled.astype(np.float32)), n) < 0.01


def test_a_sparse_chain_of_crease_normals_does_not_flip_a_face_of_accurate_ones():
    # exact normals on a 70° prism, plus points along one acute edge whose normals lie a third and two
    # thirds of the way from one face's normal to the other's negative (a learned estimator's crease
    # points): steps of 23°, each under 32°; trees that take such steps flip a face (27 % wrong, checked)
    rng = np.random.default_rng(0)
    p, n, _ = sample_mesh(wedge_prism(70), 8000, rng)
    a = np.radians(70.0)
    face, other = np.array([0.0, -1.0, 0.0]), np.array([np.sin(a), -np.cos(a), 0.0])  # 70° apart as lines
    t = np.where(np.arange(200) % 2 == 0, 1 / 3, 2 / 3)[:, None]
    chain = np.sin((1 - t) * a) * face + np.sin(t * a) * other
    points = np.r_[p, np.c_[np.zeros((200, 2)), rng.uniform(0, 2, 200)]].astype(np.float32)
    normals = np.r_[n, chain / np.linalg.norm(chain, axis=1, keepdims=True)]
    scrambled = normals * np.where(rng.random(len(points)) < 0.5, -1, 1)[:, None]
    out = orient_propagate(points, scrambled.astype(np.float32))
    assert orientation_error_rate(out[: len(p)], n) < 0.02


def test_a_dense_noisy_cloud_is_oriented_at_a_coarser_scale():
    # 60,000 points with noise of 1 % of the diagonal: a point's 16 nearest neighbours lie across the noisy
    # shell, and propagation between them leaves 53 % of the signs wrong (checked: coarse=1); signs decided
    # on 1 in f points, each with its neighbours' mean normal line, and handed to the rest
    mesh = make_shape("star")
    p, _, _ = sample_mesh(mesh, 60000, np.random.default_rng(3))
    noisy = (p + np.random.default_rng(4).normal(0, 0.01 * mesh.bbox_diagonal(), p.shape)).astype(np.float32)
    normals = PCAEstimator().estimate(noisy)
    assert coarse_factor(noisy) > 1
    out = orient_propagate(noisy, normals)
    assert orientation_error_rate(out, closest_on_mesh(mesh, noisy)[1]) < 0.08
    assert np.allclose(np.abs(out), np.abs(normals))  # signs only


def test_a_clean_cloud_is_oriented_on_every_point():
    p, _, _ = sample_mesh(make_shape("fandisk"), 30000, np.random.default_rng(1))
    assert coarse_factor(p) == 1


def test_a_coarse_factor_below_one_is_a_config_error():
    with pytest.raises(ConfigError, match="coarse"):
        ORIENTERS.build("propagate", {"coarse": 0})


def test_the_top_of_a_part_faces_up_whatever_its_highest_normal():
    p = sphere_points(4000, seed=2)
    labels = np.zeros(len(p), np.int64)
    assert not upward_flips(p, p, labels)[0] and upward_flips(p, -p, labels)[0]
    wrong_top = p.copy()
    top = np.argmax(p[:, 2])
    wrong_top[top] *= -1  # one bad normal at the very top does not decide the part
    assert not upward_flips(p, wrong_top, labels)[0]
    two = np.r_[p, p + [3.0, 0, 0]]  # each part on its own
    assert list(upward_flips(two, np.r_[p, -p], np.r_[labels, labels + 1])) == [False, True]


def test_a_cloud_whose_noise_breaks_most_smooth_edges_keeps_its_patches():
    # noise large against the spacing: few neighbours join smoothly anywhere, so a crease point is one with
    # fewer than the cloud's usual count; a fixed half of k left most points out (57 % wrong here)
    mesh = make_shape("sphere")
    p, g, _ = sample_mesh(mesh, 30000, np.random.default_rng(0))
    p = (p + np.random.default_rng(1).normal(0, 0.01 * mesh.bbox_diagonal(), p.shape)).astype(np.float32)
    n = PCAEstimator(k=16).estimate(p)
    assert orientation_error_rate(orient_propagate(p, n), g) < 0.1


def test_points_hugging_an_acute_edge_agree_when_their_signs_do():
    # two faces of a 50° wedge meet along the z axis; the points lie near the edge, 0.2 apart along it and
    # 0.01 across: the edge between them runs along the crease, where Hoppe's dot product (cos 130°) is
    # negative for outward normals; the part of it across the crease says which way the surface folds
    half = np.radians(25.0)
    n1 = np.array([np.sin(half), np.cos(half), 0.0])  # outward normals of the faces y = ±x tan(25°), x > 0
    n2 = np.array([np.sin(half), -np.cos(half), 0.0])
    a = 0.01 * np.array([np.cos(half), np.sin(half), 0.0])  # on face 1, 0.01 from the edge
    b = 0.01 * np.array([np.cos(half), -np.sin(half), 0.0]) + [0.0, 0.0, 0.2]  # on face 2
    centres = np.array([a, b], np.float32)
    normals = np.array([n1, n2], np.float32)
    r, c = np.array([0]), np.array([1])
    assert np.dot(n1, n2) < -0.6
    assert reflection_agreement(centres, normals, r, c)[0] > 0
    assert reflection_agreement(centres, normals * [[1], [-1]], r, c)[0] < 0


def test_a_dense_noisy_part_with_sharp_edges_keeps_its_signs():
    # noise large against the spacing leaves half the points out of the patches (few smooth neighbours);
    # as leaves of the patches they cannot chain into wrongly signed clusters: exact normals of the
    # fandisk-like part at noisy positions, 0.3 % wrong (0.7 % as patches of their own)
    mesh = make_shape("fandisk")
    rng = np.random.default_rng(0)
    p, g, _ = sample_mesh(mesh, 100_000, rng)
    p = (p + rng.normal(0, 0.006 * mesh.bbox_diagonal(), p.shape)).astype(np.float32)
    scrambled = (g * np.where(rng.random(len(p)) < 0.5, -1, 1)[:, None]).astype(np.float32)
    assert orientation_error_rate(orient_propagate(p, scrambled), g) < 0.005


def test_a_sparse_cap_keeps_its_rim_against_a_dense_wall():
    # a closed cylinder scanned from the side: 20,000 wall points, 400 on each cap, normals 6° noisy. A cap's
    # rim points have mostly wall neighbours, whose normals are nearly perpendicular (cos about ±0.1); those
    # must not outvote the cap's own in the final sign vote (16–20 rim points flipped when they did)
    rng = np.random.default_rng(0)
    t, z = rng.uniform(0, 2 * np.pi, 20000), rng.uniform(-1, 1, 20000)
    r, a = np.sqrt(rng.uniform(0, 1, 800)), rng.uniform(0, 2 * np.pi, 800)
    top = np.r_[np.ones(400), -np.ones(400)]
    p = np.r_[np.c_[np.cos(t), np.sin(t), z], np.c_[r * np.cos(a), r * np.sin(a), top]].astype(np.float32)
    g = np.r_[np.c_[np.cos(t), np.sin(t), 0 * t], np.c_[0 * r, 0 * r, top]].astype(np.float32)
    n = g + rng.normal(0, 0.1, g.shape)
    n = n / np.linalg.norm(n, axis=1, keepdims=True) * np.where(rng.random(len(p)) < 0.5, -1, 1)[:, None]
    out = orient_propagate(p, n.astype(np.float32))
    cap = np.abs(g[:, 2]) > 0.5
    assert np.sum((np.sum(out * g, axis=1) < 0) & cap) <= 4
    assert orientation_error_rate(out, g) < 0.001
