"""End-to-end reconstruct on built-in shapes, and real third-party data when ../shared is present."""

import numpy as np
import pytest

from cmgpipe.app.recipes import reconstruct_pipeline


@pytest.mark.parametrize(
    "shape,noise,smd_max,cnd_max", [("torus", 0.006, 0.004, 30.0), ("fandisk", 0.0, 0.001, 15.0)]
)
def test_reconstruct_builtin_shapes_metric_bounds(shape, noise, smd_max, cnd_max):
    state, rep = reconstruct_pipeline(shape, points=30000, noise=noise, depth=7).run()
    m = rep.metrics
    assert m["smd"] < smd_max and m["fscore"] > 0.97 and m["cd"] < 1e-4
    assert m["normal_cnd_deg"] < cnd_max and m["orientation_error_rate"] < 0.05
    assert [s.name for s in rep.stages][-2:] == ["reconstruct", "score"]


def test_denoising_improves_noisy_reconstruction():
    _, with_dn = reconstruct_pipeline("box", points=30000, noise=0.006, depth=7, denoise=True).run()
    _, without = reconstruct_pipeline("box", points=30000, noise=0.006, depth=7, denoise=False).run()
    assert with_dn.metrics["smd"] < without.metrics["smd"]


def test_real_pcd_scan_with_nans(shared_data):
    from cmgpipe.core.io import read_cloud

    c = read_cloud(shared_data / "scans/pcl/table_scene_mug_stereo_textured.pcd")
    assert 150_000 < len(c) < 307_200 and c.meta["dropped_invalid"] > 0 and np.isfinite(c.points).all()


def test_pcpnet_shape_with_query_indices(shared_data):
    from cmgpipe.core.composition import Pipeline
    from cmgpipe.core.stage import stage_from_config as S

    pipe = Pipeline(
        [
            ("load", S("read", {"path": str(shared_data / "pcpnet/armadillo100k.xyz")})),
            ("normals", S("normals", {"method": "pca", "params": {"k": 32}, "queries_only": True})),
            ("score", S("score_normals")),
        ]
    )
    state, rep = pipe.run()
    assert len(state.cloud.query_indices) == 5000
    assert rep.metrics["normal_rmse_deg"] < 20  # clean PCPNet shape, PCA k=32


def test_registered_bunny_range_scans_score_against_reference(shared_data):
    from scipy.spatial.transform import Rotation

    from cmgpipe.core.io import read_cloud, read_mesh
    from cmgpipe.geometry.metrics import distances_to

    folder = shared_data / "scans/stanford_bunny_range"
    pts = []
    for line in (folder / "bun.conf").read_text().splitlines():
        parts = line.split()
        if parts and parts[0] == "bmesh" and parts[1] in ("bun000.ply", "bun090.ply"):
            t, q = np.array(parts[2:5], float), np.array(parts[5:9], float)
            raw = read_cloud(folder / parts[1]).points.astype(np.float64)
            pts.append(Rotation.from_quat(q).inv().apply(raw) + t)
    gt = read_mesh(shared_data / "meshes/bun_zipper.ply")
    d = distances_to(gt, np.vstack(pts).astype(np.float32)) / gt.bbox_diagonal()
    # registered real scans lie on the reference (median about 0.5 mm of a 155 mm bunny)
    assert np.median(d) < 0.003 and np.mean(d) < 0.01
