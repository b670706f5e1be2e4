"""One contract run over every registered provider and stage: shapes, dtype, unit length, determinism
under a seed, and a clear error on bad input. A new provider is covered by being registered."""

import dataclasses

import numpy as np
import pytest

from cmgpipe.core.errors import CmgpipeError, ConfigError, InputError
from cmgpipe.core.registry import DENOISERS, ESTIMATORS, ORIENTERS, RECONSTRUCTORS, STAGES, parameter_names
from cmgpipe.geometry.sampling import sample_mesh
from cmgpipe.geometry.shapes import make_shape

# small settings for providers whose defaults are sized for real scans
FAST = {"cmgnet": {"views": 1, "device": "cpu"}}


@pytest.fixture(scope="module")
def torus():
    pts, nrm, _ = sample_mesh(make_shape("torus"), 1500, np.random.default_rng(0))
    return pts, nrm


def _estimate(name, points, query=None, reference=None):
    est = ESTIMATORS.build(name, FAST.get(name, {}))
    if getattr(est, "needs_reference", False):
        return est.estimate(points, query, reference=reference)
    return est.estimate(points, query)


@pytest.mark.parametrize("name", ESTIMATORS.names())
def test_estimator_contract(name, torus):
    pts, nrm = torus
    q = np.arange(0, len(pts), 7)
    n = _estimate(name, pts, q, reference=nrm)
    assert n.shape == (len(q), 3) and n.dtype == np.float32
    assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-4)
    cos = np.abs((n * nrm[q]).sum(1))
    assert np.median(cos) > 0.95  # a clean torus: every estimator is close to the truth
    assert np.array_equal(n, _estimate(name, pts, q, reference=nrm))  # deterministic
    bad = pts.copy()
    bad[3] = np.nan
    with pytest.raises(InputError):
        _estimate(name, bad, reference=nrm) if name != "gt" else _estimate(name, pts, reference=None)


@pytest.mark.parametrize("name", ORIENTERS.names())
def test_orienter_contract(name, torus):
    pts, nrm = torus
    signs = np.where(np.random.default_rng(1).random(len(pts)) < 0.5, -1, 1).astype(np.float32)
    flipped = nrm * signs[:, None]
    orienter = ORIENTERS.build(name)
    kw = {"reference": nrm} if getattr(orienter, "needs_reference", False) else {}
    out = orienter.orient(pts, flipped, viewpoint=None if name != "viewpoint" else np.zeros(3), **kw)
    assert out.shape == pts.shape and out.dtype == np.float32
    assert np.allclose(np.abs((out * flipped).sum(1)), 1, atol=1e-5)  # only signs change
    assert np.array_equal(
        out, orienter.orient(pts, flipped, viewpoint=None if name != "viewpoint" else np.zeros(3), **kw)
    )
    if name in ("mst", "auto", "oracle"):  # these must fix random flips on a clean closed surface
        agree = np.mean((out * nrm).sum(1) > 0)
        assert max(agree, 1 - agree) > 0.99


@pytest.mark.parametrize("name", DENOISERS.names())
def test_denoiser_contract(name, torus):
    pts, nrm = torus
    noisy = (pts + np.random.default_rng(2).normal(0, 0.01, pts.shape)).astype(np.float32)
    den = DENOISERS.build(name)
    p, n = den.denoise(noisy, nrm, unit=float(np.linalg.norm(np.ptp(pts, 0))))
    assert p.shape == pts.shape and p.dtype == np.float32 and np.isfinite(p).all()
    assert n is None or n.shape == pts.shape
    assert np.array_equal(p, den.denoise(noisy, nrm, unit=float(np.linalg.norm(np.ptp(pts, 0))))[0])


@pytest.mark.parametrize("name", RECONSTRUCTORS.names())
def test_reconstructor_contract(name):
    pts, nrm, _ = sample_mesh(make_shape("sphere"), 8000, np.random.default_rng(3))
    params = {"depth": 5} if "depth" in parameter_names(RECONSTRUCTORS.get(name)) else {}
    mesh = RECONSTRUCTORS.build(name, params).reconstruct(pts, nrm)
    assert len(mesh.faces) > 100 and mesh.vertices.dtype == np.float32
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert np.median(np.abs(r - 1)) < 0.02


@pytest.mark.parametrize(
    "family", [ESTIMATORS, ORIENTERS, DENOISERS, RECONSTRUCTORS, STAGES], ids=lambda r: r.kind
)
def test_every_provider_is_a_frozen_dataclass_with_a_docstring(family):
    for name in family.names():
        cls = family.get(name)
        assert dataclasses.is_dataclass(cls) and cls.__dataclass_params__.frozen, name
        assert (cls.__doc__ or "").strip() and not cls.__doc__.startswith(cls.__name__ + "("), name


@pytest.mark.parametrize(
    "family,name,params,needle",
    [
        (ESTIMATORS, "pca", {"k": "abc"}, "k must be a whole number"),
        (ESTIMATORS, "pca", {"radius": float("nan")}, "finite number"),
        (ESTIMATORS, "pca", {"kk": 3}, "no parameter"),
        (ESTIMATORS, "jet", {"k": 2}, "needs k"),
        (ORIENTERS, "viewpoint", {"viewpoint": [1, 2]}, "three finite"),
        (DENOISERS, "bilateral", {"iterations": True}, "whole number"),
        (RECONSTRUCTORS, "open3d", {"depth": 0}, "out of range"),
        (RECONSTRUCTORS, "meshlab", {"trim_quantile": 0.1}, "no parameter"),
        (ESTIMATORS, "nosuch", {}, "valid names: cmgnet, gt, jet, pca"),
    ],
)
def test_bad_parameters_are_config_errors(family, name, params, needle):
    with pytest.raises(ConfigError, match=needle):
        family.build(name, params)


def test_stage_set_params_is_checked_and_keeps_the_original():
    from cmgpipe.core.stage import stage_from_config

    s = stage_from_config("normals", {"method": "pca", "params": {"k": 12}})
    t = s.set_params(params={"k": 20})
    assert s.params == {"k": 12} and t.params == {"k": 20}
    with pytest.raises(CmgpipeError):
        s.set_params(method="nosuch")


@pytest.mark.parametrize("name", ["pca", "jet"])
def test_estimators_take_open3d_clouds_as_well_as_arrays(name, torus):
    import open3d as o3d

    from cmgpipe.core.data import PointCloud

    pts, _ = torus
    o3d_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    est = ESTIMATORS.build(name)
    assert np.allclose(est.estimate(o3d_cloud), est.estimate(pts), atol=1e-6)
    back = PointCloud.from_open3d(PointCloud(pts, normals=est.estimate(pts)).to_open3d())
    assert np.allclose(back.points, pts) and back.normals is not None


def test_one_call_api_for_notebooks():
    import cmgpipe
    from tests.conftest import sphere_points

    p = sphere_points(3000)
    n = cmgpipe.estimate_normals(p, method="pca", k=16)
    assert n.shape == p.shape and np.median(np.abs((n * p).sum(1))) > 0.99
    out = cmgpipe.estimate_normals(p, method="jet", orient="auto")
    assert ((out * p).sum(1) > 0).mean() == 1.0  # outward: the top point faces +z
    state, report = cmgpipe.reconstruct("sphere", points=5000, depth=5)
    assert report.metrics["smd"] < 0.01 and state.mesh is not None
