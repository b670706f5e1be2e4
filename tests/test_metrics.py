import numpy as np
import pytest

from cmgpipe.core.data import Mesh
from cmgpipe.geometry.closest import closest_on_mesh
from cmgpipe.geometry.metrics import normal_metrics, surface_metrics, unoriented_angles_deg
from cmgpipe.geometry.sampling import sample_mesh
from cmgpipe.geometry.shapes import make_shape


def test_chamfer_of_mesh_against_itself_is_zero():
    m = make_shape("torus")
    s = surface_metrics(m, m, samples=20000)
    assert s["cd"] < 1e-10 and s["smd"] < 1e-5 and s["fscore"] == 1.0


def test_distances_to_box_are_exact():
    m = make_shape("box")  # x in [-1, 1]
    p = np.array([[2.0, 0, 0], [0, 0, 0.75], [0.5, 0.1, 0.0]], np.float32)  # box is 2 x 1.4 x 1
    d, n, _ = closest_on_mesh(m, p)
    assert np.allclose(d, [1.0, 0.25, 0.5], atol=1e-5)  # inside: nearest face x=1 or z=0.5
    assert np.allclose(np.abs(n[0]), [1, 0, 0], atol=1e-5)


def test_offset_sphere_metrics_are_analytic():
    gt = make_shape("sphere")
    big = Mesh(gt.vertices * 1.1, gt.faces)  # every point 0.1 away
    s = surface_metrics(big, gt, samples=20000)
    diag = gt.bbox_diagonal()
    assert s["smd"] == pytest.approx(0.1 / diag, rel=0.03)
    assert s["cd"] == pytest.approx(2 * (0.1 / diag) ** 2, rel=0.06)
    assert s["hausdorff"] == pytest.approx(0.1 / diag, rel=0.05)
    assert surface_metrics(big, gt, samples=5000, tau=0.01)["fscore"] == 0.0
    assert surface_metrics(big, gt, samples=5000, tau=0.05)["fscore"] == 1.0


def test_hausdorff_agrees_with_pymeshlab():
    import pymeshlab

    gt = make_shape("sphere")
    rng = np.random.default_rng(0)
    bumpy = Mesh(gt.vertices * (1 + 0.02 * rng.random((len(gt.vertices), 1))), gt.faces)
    ours = surface_metrics(bumpy, gt, samples=200_000)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(bumpy.vertices.astype(np.float64), bumpy.faces.astype(np.int32)))
    ms.add_mesh(pymeshlab.Mesh(gt.vertices.astype(np.float64), gt.faces.astype(np.int32)))
    h = []
    for a, b in ((0, 1), (1, 0)):
        r = ms.get_hausdorff_distance(
            sampledmesh=a, targetmesh=b, samplevert=True, sampleface=True, samplenum=200_000
        )
        h.append(r["max"])
    theirs = max(h) / gt.bbox_diagonal()
    assert ours["hausdorff"] == pytest.approx(theirs, rel=0.02)


def test_normal_metrics_definitions():
    ref = np.tile([0.0, 0.0, 1.0], (4, 1))
    ang = np.radians([0.0, 3.0, 12.0, 40.0])
    n = np.c_[np.sin(ang), np.zeros(4), -np.cos(ang)]  # flipped: sign must not matter
    m = normal_metrics(n, annotated=ref, cnd_reference=ref)
    assert m["normal_rmse_deg"] == pytest.approx(np.sqrt(np.mean(np.degrees(ang) ** 2)), rel=1e-6)
    assert m["pgp5"] == 0.5 and m["pgp15"] == 0.75 and m["pgp30"] == 0.75
    assert 0 < m["pgp_auc"] < 1
    assert unoriented_angles_deg(np.array([[1.0, 0, 0]]), np.array([[-1.0, 0, 0]]))[0] == 0


def test_normals_from_sampling_match_reference_on_mesh(rng):
    m = make_shape("fandisk")
    p, n, _ = sample_mesh(m, 3000, rng)
    _, ref, _ = closest_on_mesh(m, p)
    assert np.percentile(unoriented_angles_deg(n, ref), 99) < 1e-3
