"""Scale: tiles equal the untiled run, executors (in-process, local Dask cluster, a scheduler started with
the ``dask`` commands) give the same rows, batches resume after a kill, LAS/LAZ/E57 keep their data."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli

from cmgpipe.core.data import PointCloud
from cmgpipe.core.errors import CmgpipeError
from cmgpipe.core.executors import DaskExecutor, InProcess, _local_cluster, make_executor
from cmgpipe.core.io import read_cloud, write_cloud, write_mesh
from cmgpipe.geometry.sampling import sample_mesh
from cmgpipe.geometry.shapes import make_shape
from cmgpipe.geometry.tiling import TileIndex, halo_shortfall, plan_grid
from cmgpipe.stages.normals import build_estimator
from cmgpipe.stages.tiled import bounding_box, tiled_normals

BIN = Path(sys.executable).parent


def noisy_shape(name="fandisk", n=40_000, sigma=0.003, seed=0):
    m = make_shape(name)
    p, _, _ = sample_mesh(m, n, np.random.default_rng(seed))
    return (p + np.random.default_rng(seed + 1).normal(0, sigma * m.bbox_diagonal(), p.shape)).astype(
        np.float32
    )


def with_border_points(p, tile_points):
    """``p`` plus points lying exactly on the inner faces of the grid ``plan_grid`` makes for it."""
    b = bounding_box(p)
    grid = plan_grid(b[0], b[1], len(p), tile_points)
    extra = p[:: max(1, len(p) // 400)].astype(np.float64).copy()
    for i, q in enumerate(extra):
        axis = i % 3
        if grid.dims[axis] > 1:
            q[axis] = grid.lo[axis] + grid.cell[axis] * (1 + i % (grid.dims[axis] - 1))
    return np.vstack([p, extra.astype(np.float32)]), grid


def unoriented_gap(a, b):
    """Largest component difference between two normal sets once signs agree."""
    s = np.sign((a * b).sum(1, keepdims=True))
    return float(np.abs(a * s - b).max())


@pytest.fixture(scope="module")
def cluster():
    ex = DaskExecutor(workers=2)
    yield ex
    ex.close()


@pytest.mark.parametrize("method,params", [("pca", {"k": 24}), ("jet", {"k": 20, "degree": 2})])
def test_tiled_normals_equal_the_untiled_run(method, params):
    p, grid = with_border_points(noisy_shape(), 5000)
    ids = grid.cell_ids(p)
    assert grid.count >= 8 and len(np.unique(ids)) >= 8
    stats = {}
    tiled = tiled_normals(p, method, params, tile_points=5000, stats=stats)
    whole = build_estimator(method, params).estimate(p)
    assert stats["tiles"] >= 8
    assert unoriented_gap(tiled, whole) <= 1e-6


def test_a_narrow_halo_is_detected_and_widened():
    p = noisy_shape("sphere", 20_000)
    b = bounding_box(p)
    index = TileIndex(p, plan_grid(b[0], b[1], len(p), 2500))
    tile = int(index.tiles()[0])
    cand, owned, box = index.tile_with_halo(tile, 1e-6)
    short, reach = halo_shortfall(p[cand], owned, box, b, 32)
    assert short > 0 and reach > 0
    cand, owned, box = index.tile_with_halo(tile, 1e-6 + 1.01 * short)
    assert halo_shortfall(p[cand], owned, box, b, 32)[0] == 0


def test_tiles_grow_their_halo_until_exact_on_uneven_density():
    rng = np.random.default_rng(3)
    dense = rng.normal(0, 0.02, (6000, 3))
    sparse = rng.uniform(-1, 1, (3000, 3))
    p = np.vstack([dense, sparse]).astype(np.float32)
    stats = {}
    tiled = tiled_normals(p, "pca", {"k": 16}, tile_points=1000, stats=stats)
    assert stats["tiles"] >= 8
    assert unoriented_gap(tiled, build_estimator("pca", {"k": 16}).estimate(p)) <= 1e-6


def test_tiled_runs_share_a_time_budget_among_their_tiles_by_points(monkeypatch):
    from cmgpipe.stages import tiled

    seen = []

    class Clocked:  # records the budget each tile's estimator gets
        def __init__(self, params):
            self.params = params

        def support(self):
            return 8

        def estimate(self, points, owned):
            seen.append((self.params.get("time_budget"), len(owned)))
            return np.tile(np.float32([0, 0, 1]), (len(owned), 1))

    monkeypatch.setattr(tiled, "build_estimator", lambda method, params, device: Clocked(dict(params)))
    pts = np.random.default_rng(0).random((20_000, 3)).astype(np.float32) * [1, 1, 0]
    n = tiled_normals(pts, "cmgnet", {"time_budget": 40.0}, tile_points=5000)
    assert len(seen) >= 4 and n.shape == (20_000, 3)
    assert np.allclose([b / m for b, m in seen], 40.0 / 20_000)  # seconds in proportion to owned points
    seen.clear()
    two = InProcess()
    two.workers = 2  # as a 2-worker cluster runs two tiles at a time, each may take twice as long
    tiled_normals(pts, "cmgnet", {"time_budget": 40.0}, tile_points=5000, executor=two)
    assert np.allclose([b / m for b, m in seen], 2 * 40.0 / 20_000)


@pytest.mark.parametrize(
    "support_scale,geodesic,normal_filter,pre_denoise",
    [(None, 0, False, False), (3.0, 0, False, False), (None, 10, False, False), (None, 0, True, False)]
    + [(None, 0, False, True), (None, 0, None, True)],  # None after the pass: the filter chosen for it
)
def test_tiled_cmgnet_gives_the_untiled_normals(support_scale, geodesic, normal_filter, pre_denoise):
    p = noisy_shape("torus", 5000)
    params = {"views": 1, "device": "cpu", "geodesic": geodesic, "normal_filter": normal_filter}
    params["pre_denoise"] = pre_denoise  # True: the whole cloud is denoised in tiles before the network's
    if support_scale:  # patches from a third of the points: the halo must hold their kept neighbours
        params["support_scale"] = support_scale
    stats = {}
    tiled = tiled_normals(p, "cmgnet", params, tile_points=600, stats=stats)
    assert stats["tiles"] >= 8 and stats["normal_filter"] is (normal_filter is not False)
    assert stats["pre_denoise"] is pre_denoise
    if normal_filter is None:  # the shipped entry's filter after its pass
        from cmgpipe.models.cmgnet.predenoise import entry_filter

        after = entry_filter(build_estimator("cmgnet", params).load()[1])
        assert after and stats["normal_filter_k"] == after["k"]
    assert unoriented_gap(tiled, build_estimator("cmgnet", params).estimate(p)) <= 1e-5


def test_tiles_share_the_whole_clouds_support_plane_choice(monkeypatch):
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.stages import tiled as tiled_mod

    p = noisy_shape("torus", 5000)
    seen = []
    real = tiled_mod.estimate_tile

    def spy(method, params, *a, **k):
        seen.append(params.get("support_plane"))
        return real(method, params, *a, **k)

    monkeypatch.setattr(tiled_mod, "estimate_tile", spy)
    for choice in (True, False):
        monkeypatch.setattr(
            CMGNetEstimator, "plane_on", lambda self, pts, stats=None, noise=None, c=choice: c
        )
        seen.clear()
        tiled_normals(p, "cmgnet", {"views": 1, "device": "cpu"}, tile_points=1500, stats={})
        assert len(seen) >= 3 and set(seen) == {choice}  # decided once, on the whole cloud


def test_tiles_hold_a_normal_filters_reads(monkeypatch):
    """An estimator that filters its normals over neighbour rings (as CMG-Net's normal filter does) reads
    its neighbours' neighbourhoods too: the halo must hold them, and the filter is decided once."""
    from cmgpipe.geometry.normal_filter import bilateral_normal_filter, filtered_at
    from cmgpipe.stages import tiled

    pca = build_estimator("pca", {"k": 8})
    rule = {"k": 16, "angle_deg": 30.0, "iterations": 2}  # reads reach 2 rings of 16 beyond the 8 of PCA
    decided = []

    class Filtered:  # PCA k = 8, then two passes of the bilateral filter over 16 neighbours
        def __init__(self, params):
            self.on = params.get("normal_filter")

        def support(self):
            return 8

        @staticmethod
        def noise_gauge(points):
            return lambda: 0.0

        def filter_settings(self, points, stats=None, noise=None, moved=False):
            decided.append(self.on)
            return dict(rule) if self.on is not False else {}

        def estimate(self, points, owned):
            return filtered_at(points, owned, lambda idx: pca.estimate(points, idx), **rule)

    monkeypatch.setattr(tiled, "build_estimator", lambda method, params, device: Filtered(dict(params)))
    p = noisy_shape("fandisk", 9000)
    stats = {}
    out = tiled_normals(p, "cmgnet", {}, tile_points=1000, stats=stats)
    assert stats["tiles"] >= 8 and stats["normal_filter"] is True
    assert decided[0] is None and all(d == rule for d in decided[1:])  # measured on the cloud, then per tile
    assert unoriented_gap(out, bilateral_normal_filter(p, pca.estimate(p), **rule)) <= 1e-5
    monkeypatch.setattr(tiled, "filter_reads", lambda est, points, owned, box, bounds: (owned, 0.0))
    short = tiled_normals(p, "cmgnet", {}, tile_points=1000)  # a halo for the owned points' reads alone
    assert unoriented_gap(short, bilateral_normal_filter(p, pca.estimate(p), **rule)) > 1e-3


def test_methods_without_a_bounded_neighbourhood_refuse_tiles():
    from cmgpipe.core.errors import ConfigError

    with pytest.raises(ConfigError, match="radius"):
        tiled_normals(noisy_shape("sphere", 3000), "pca", {"radius": 0.05}, tile_points=1000)


def test_tiles_on_a_local_dask_cluster_equal_in_process(cluster):
    p = noisy_shape("sphere", 30_000)
    here = tiled_normals(p, "pca", {"k": 16}, tile_points=4000, executor=InProcess())
    there = tiled_normals(p, "pca", {"k": 16}, tile_points=4000, executor=cluster)
    assert cluster.workers == 2
    assert np.array_equal(here, there)


# ---- executors -----------------------------------------------------------------------------------


def _square(x):
    if x == 3:
        raise ValueError("three")
    return x * x, os.getpid()


def test_executors_return_results_and_failures(cluster):
    for ex in (InProcess(), cluster):
        got = {k: (ok, v) for k, ok, v in ex.map_unordered(_square, {i: (i,) for i in range(6)})}
        assert {k: v[0] for k, (ok, v) in got.items() if ok} == {0: 0, 1: 1, 2: 4, 4: 16, 5: 25}
        assert not got[3][0] and "three" in str(got[3][1])
    pids = {v[1] for k, (ok, v) in got.items() if ok}
    assert os.getpid() not in pids  # the cluster's tasks ran in worker processes


def _loaded_model(_):
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator

    time.sleep(0.2)  # let both workers take tasks
    return os.getpid(), id(CMGNetEstimator(device="cpu").load()[0])


def test_workers_load_cmgnet_weights_once_per_process(cluster):
    got = [v for _, ok, v in cluster.map_unordered(_loaded_model, {i: (i,) for i in range(8)}) if ok]
    assert len(got) == 8
    per_worker = {}
    for pid, model in got:
        per_worker.setdefault(pid, set()).add(model)
    assert all(len(models) == 1 for models in per_worker.values())


def test_make_executor_reads_the_scheduler_environment(monkeypatch):
    from cmgpipe.core.errors import ConfigError

    monkeypatch.setenv("DASK_SCHEDULER_ADDRESS", "tcp://127.0.0.1:1")
    with pytest.raises(ConfigError, match="cannot reach the Dask scheduler"):
        make_executor()
    monkeypatch.delenv("DASK_SCHEDULER_ADDRESS")
    assert isinstance(make_executor(1), InProcess)


# ---- batch ---------------------------------------------------------------------------------------


def make_scans(folder: Path, names=("sphere", "torus", "box"), n=6000):
    (folder / "scans" / "sub").mkdir(parents=True)
    (folder / "gt").mkdir()
    for i, name in enumerate(names):
        m = make_shape(name)
        p, _, _ = sample_mesh(m, n, np.random.default_rng(i))
        p = p + np.random.default_rng(9).normal(0, 0.003 * m.bbox_diagonal(), p.shape)
        where = folder / "scans" / ("sub" if i == len(names) - 1 else "")
        write_cloud(where / f"{name}.ply", PointCloud(p))
        write_mesh(folder / "gt" / f"{name}.ply", m)
    return folder / "scans", str(folder / "gt" / "{stem}.ply")


BATCH_OPTS = ["--depth", "6", "--no-denoise", "--normals", "pca:k=16"]


def test_batch_writes_every_scan_and_one_table(tmp_path):
    scans, pattern = make_scans(tmp_path)
    r = run_cli(
        ["--quiet", "batch", str(scans), "--gt-pattern", pattern, *BATCH_OPTS, "-o", str(tmp_path / "o")]
    )
    assert r.exit_code == 0, r.stderr
    rows = json.loads((tmp_path / "o" / "results.json").read_text())
    assert [row["name"] for row in rows] == ["sphere", "box", "torus"]  # sorted paths: sub/box before torus
    for row in rows:
        assert row["status"] == "ok" and row["fscore"] > 0.9 and row["peak_rss_mb"] > 10
        assert set(row["seconds"]) >= {"load", "normals", "reconstruct", "score"}
        assert (tmp_path / "o" / "scans" / row["name"] / "mesh.ply").exists()
    csv_head = (tmp_path / "o" / "results.csv").read_text().splitlines()[0]
    assert "seconds_normals" in csv_head and "peak_rss_mb" in csv_head
    assert all(row["outliers_removed"] == 0 for row in rows)  # noisy samples, no stray points
    summary = (tmp_path / "o" / "summary.md").read_text()
    assert "outliers_removed" in summary and "orientation_uncertainty" in summary
    assert "scans/box/mesh.ply" in (tmp_path / "o" / "report.html").read_text()


def test_batch_on_a_local_cluster_gives_the_same_rows(tmp_path):
    scans, pattern = make_scans(tmp_path, ("sphere", "torus"))
    args = ["--quiet", "batch", str(scans), "--gt-pattern", pattern, *BATCH_OPTS]
    assert run_cli([*args, "-o", str(tmp_path / "a")]).exit_code == 0
    assert run_cli([*args, "--workers", "2", "-o", str(tmp_path / "b")]).exit_code == 0
    a, b = (json.loads((tmp_path / d / "results.json").read_text()) for d in "ab")
    assert [r["cd"] for r in a] == [r["cd"] for r in b]
    assert {r["worker_pid"] for r in b}.isdisjoint({os.getpid()})


def test_a_failing_scan_is_recorded_and_the_batch_goes_on(tmp_path):
    scans, pattern = make_scans(tmp_path, ("sphere", "torus"))
    (scans / "broken.xyz").write_text("1 2\n3 4\n")
    r = run_cli(
        ["--quiet", "batch", str(scans), "--gt-pattern", pattern, *BATCH_OPTS, "-o", str(tmp_path / "o")]
    )
    assert r.exit_code == 1 and "1 of 3 scans failed" in r.stderr
    rows = {row["name"]: row for row in json.loads((tmp_path / "o" / "results.json").read_text())}
    assert rows["broken"]["status"] == "error" and "\n" not in rows["broken"]["error"]
    assert rows["sphere"]["status"] == rows["torus"]["status"] == "ok"


def test_batch_resumes_after_the_client_is_killed(tmp_path):
    scans, pattern = make_scans(tmp_path, ("sphere", "torus", "box", "star"), n=12_000)
    cmd = [str(BIN / "cmgpipe"), "--quiet", "batch", str(scans), "--gt-pattern", pattern, *BATCH_OPTS]
    cmd += ["-o", str(tmp_path / "o")]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rows_dir = tmp_path / "o" / "rows"
    deadline = time.time() + 120
    while time.time() < deadline and not (rows_dir.exists() and any(rows_dir.glob("*.json"))):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = {f.name: f.stat().st_mtime_ns for f in rows_dir.glob("*.json")}
    assert 1 <= len(done) < 4
    assert subprocess.run(cmd, capture_output=True).returncode == 0
    rows = json.loads((tmp_path / "o" / "results.json").read_text())
    assert [r["status"] for r in rows] == ["ok"] * 4
    for name, mtime in done.items():  # finished scans were not run again
        assert (rows_dir / name).stat().st_mtime_ns == mtime


def _spawned_children(pid: int):
    """Worker processes a local Dask cluster spawned from process ``pid``."""
    out = subprocess.run(["pgrep", "-P", str(pid), "-f", "spawn_main"], capture_output=True, text=True)
    return [int(x) for x in out.stdout.split()]


def test_batch_survives_a_killed_worker(tmp_path):
    if subprocess.run(["which", "pgrep"], capture_output=True).returncode != 0:
        pytest.skip("pgrep is not installed")
    scans, pattern = make_scans(tmp_path, ("sphere", "torus", "box", "star"), n=40_000)
    cmd = [str(BIN / "cmgpipe"), "--quiet", "batch", str(scans), "--gt-pattern", pattern, *BATCH_OPTS]
    proc = subprocess.Popen(
        [*cmd, "--workers", "2", "-o", str(tmp_path / "o")], stderr=subprocess.PIPE, text=True
    )
    deadline, workers = time.time() + 120, []
    while time.time() < deadline and len(workers) < 2:
        time.sleep(0.2)
        workers = _spawned_children(proc.pid)
    assert len(workers) == 2
    time.sleep(1.5)  # the workers are busy with scans
    rows_dir = tmp_path / "o" / "rows"
    before = len(list(rows_dir.glob("*.json"))) if rows_dir.exists() else 0
    assert proc.poll() is None and before < 4
    os.kill(workers[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    rows = json.loads((tmp_path / "o" / "results.json").read_text())
    assert [r["status"] for r in rows] == ["ok"] * 4


def test_batch_reruns_a_scan_whose_input_changed(tmp_path):
    scans, pattern = make_scans(tmp_path, ("sphere",))
    args = ["--quiet", "batch", str(scans), "--gt-pattern", pattern, *BATCH_OPTS, "-o", str(tmp_path / "o")]
    assert run_cli(args).exit_code == 0
    row = tmp_path / "o" / "rows" / "sphere.json"
    first = json.loads(row.read_text())["key"]
    assert run_cli(args).exit_code == 0 and json.loads(row.read_text())["key"] == first
    write_cloud(scans / "sub" / "sphere.ply", PointCloud(noisy_shape("sphere", 5000, seed=5)))
    assert run_cli(args).exit_code == 0 and json.loads(row.read_text())["key"] != first


def test_batch_runs_a_pipeline_file_on_each_scan(tmp_path):
    scans, pattern = make_scans(tmp_path, ("sphere", "torus"))
    yaml = tmp_path / "p.yaml"
    yaml.write_text(
        "steps:\n"
        "  - {type: read}\n"
        "  - {type: normals, params: {method: jet, params: {k: 20}}}\n"
        "  - {type: orient, params: {method: propagate}}\n"
        "  - {type: reconstruct, params: {method: open3d, params: {depth: 6}}}\n"
        "  - {type: score}\n"
    )
    r = run_cli(
        [
            "-q",
            "batch",
            str(scans),
            "--gt-pattern",
            pattern,
            "--pipeline",
            str(yaml),
            "-o",
            str(tmp_path / "o"),
        ]
    )
    assert r.exit_code == 0, r.stderr
    report = json.loads((tmp_path / "o" / "scans" / "torus" / "report.json").read_text())
    assert [s["type"] for s in report["stages"]][:2] == ["read", "normals"]
    assert report["stages"][1]["params"]["method"] == "jet" and report["metrics"]["fscore"] > 0.9


def test_batch_inputs_folders_globs_and_lists(tmp_path):
    from cmgpipe.app.batch import expand_inputs, scan_names

    scans, _ = make_scans(tmp_path, ("sphere", "torus", "box"), n=500)
    (tmp_path / "two.lst").write_text("scans/sphere.ply\n# a comment\nscans/sub/box.ply\n")
    assert [p.name for p in expand_inputs([str(scans)])] == ["sphere.ply", "box.ply", "torus.ply"]
    assert [p.name for p in expand_inputs([str(scans / "*.ply")])] == ["sphere.ply", "torus.ply"]
    assert [p.name for p in expand_inputs([str(tmp_path / "two.lst")])] == ["sphere.ply", "box.ply"]
    assert scan_names([Path("a/x.ply"), Path("b/x.ply"), Path("b/y.ply")]) == ["a__x", "b__x", "y"]
    r = run_cli(["batch", str(tmp_path / "nothing*.ply"), "-o", str(tmp_path / "o")])
    assert r.exit_code == 2 and "matches no file" in r.stderr


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_batch_on_a_scheduler_started_with_the_dask_commands(tmp_path):
    if not (BIN / "dask").exists():
        pytest.skip("the dask command is not installed beside this Python")
    scans, pattern = make_scans(tmp_path, ("sphere", "torus"))
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sched = subprocess.Popen(
        [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
        **quiet,
    )
    worker = None
    try:
        worker = subprocess.Popen(
            [str(BIN / "dask"), "worker", address, "--nthreads", "1", "--no-dashboard"], **quiet
        )
        args = ["--quiet", "batch", str(scans), "--gt-pattern", pattern, *BATCH_OPTS]
        assert run_cli([*args, "-o", str(tmp_path / "here")]).exit_code == 0
        r = subprocess.run(
            [str(BIN / "cmgpipe"), *args, "--scheduler", address, "-o", str(tmp_path / "there")],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert r.returncode == 0, r.stderr
        here, there = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("here", "there"))
        assert [(r["name"], r["cd"]) for r in here] == [(r["name"], r["cd"]) for r in there]
    finally:
        for p in (worker, sched):
            if p is not None:
                p.terminate()
                p.wait(timeout=30)


# ---- LiDAR formats and georeferenced coordinates ------------------------------------------------------


def utm_las(path, n=20_000, seed=0, extra=True):
    """A wavy ground patch 100 m across at UTM-like coordinates (y ≈ 4.1e6), 1 mm quantisation."""
    laspy = pytest.importorskip("laspy")
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 100, (n, 2))
    z = 3 * np.sin(xy[:, 0] / 15) + 2 * np.cos(xy[:, 1] / 11)
    local = np.c_[xy, z]
    world = local + [512_345.0, 4_101_234.0, 210.0]
    h = laspy.LasHeader(point_format=3, version="1.4")
    h.scales, h.offsets = [0.001] * 3, [512_000.0, 4_101_000.0, 0.0]
    las = laspy.LasData(h)
    las.x, las.y, las.z = world.T
    if extra:
        las.intensity = rng.integers(0, 65535, n).astype(np.uint16)
        las.classification = np.full(n, 2, np.uint8)
        las.return_number = np.ones(n, np.uint8)
        las.red = rng.integers(0, 65535, n).astype(np.uint16)
    las.write(str(path))
    return laspy.read(str(path))


def test_utm_las_keeps_micrometres_and_pca_matches_local_coordinates(tmp_path):
    las = utm_las(tmp_path / "utm.las")
    world = np.c_[las.x, las.y, las.z]
    c = read_cloud(tmp_path / "utm.las")
    assert np.abs(c.world_points() - world).max() < 1e-5  # float32 at ±50 m of the offset: ~2 µm
    assert np.abs(c.points).max() < 200  # the float32 part is local
    est = build_estimator("pca", {"k": 16})
    local = (world - world.mean(0)).astype(np.float32)
    a, b = est.estimate(c.points), est.estimate(local)
    angle = np.degrees(np.arccos(np.clip(np.abs((a * b).sum(1)), 0, 1)))
    assert np.median(angle) < 0.01 and np.percentile(angle, 99) < 0.05
    write_cloud(tmp_path / "back.xyz", c)
    back = np.loadtxt(tmp_path / "back.xyz")[:, :3]
    assert np.abs(back - world).max() < 1e-5


def test_las_normals_keep_every_dimension_tiled_or_not(tmp_path):
    laspy = pytest.importorskip("laspy")
    src = utm_las(tmp_path / "in.las")
    for out, extra in (("plain.las", []), ("tiled.laz", ["--tile-points", "2500", "--workers", "1"])):
        r = run_cli(
            [
                "-q",
                "normals",
                str(tmp_path / "in.las"),
                "--normals",
                "pca:k=16",
                *extra,
                "-o",
                str(tmp_path / out),
            ]
        )
        assert r.exit_code == 0, r.stderr
    plain, tiled = laspy.read(str(tmp_path / "plain.las")), laspy.read(str(tmp_path / "tiled.laz"))
    for got in (plain, tiled):
        for dim in ("X", "Y", "Z", "intensity", "classification", "return_number", "red"):
            assert np.array_equal(np.asarray(got[dim]), np.asarray(src[dim])), dim
        n = np.c_[got.normal_x, got.normal_y, got.normal_z]
        assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-5)
        assert np.median(np.abs(n[:, 2])) > 0.9  # a gently waving ground
    a = np.c_[plain.normal_x, plain.normal_y, plain.normal_z]
    b = np.c_[tiled.normal_x, tiled.normal_y, tiled.normal_z]
    assert unoriented_gap(a, b) <= 1e-6


def test_tiled_normals_to_ply_keep_double_coordinates(tmp_path):
    import open3d as o3d

    las = utm_las(tmp_path / "in.las", extra=False)
    r = run_cli(
        [
            "--quiet",
            "normals",
            str(tmp_path / "in.las"),
            "--tile-points",
            "4000",
            "-o",
            str(tmp_path / "o.ply"),
        ]
    )
    assert r.exit_code == 0, r.stderr
    pc = o3d.io.read_point_cloud(str(tmp_path / "o.ply"))
    assert np.abs(np.asarray(pc.points) - np.c_[las.x, las.y, las.z]).max() < 1e-6
    assert pc.has_normals()


def test_e57_scans_bring_their_scanner_positions(tmp_path):
    pye57 = pytest.importorskip("pye57")
    sphere = noisy_shape("sphere", 4000, sigma=0).astype(np.float64)
    poses = [np.array([3.0, 0.0, 0.0]), np.array([-3.0, 0.5, 0.0])]
    e57 = pye57.E57(str(tmp_path / "two.e57"), mode="w")
    for i, t in enumerate(poses):
        part = sphere[i::2] - t  # scanner frame: the scanner at its origin
        e57.write_scan_raw(
            {"cartesianX": part[:, 0], "cartesianY": part[:, 1], "cartesianZ": part[:, 2]},
            name=f"scan{i}",
            translation=t,
            rotation=np.array([1.0, 0, 0, 0]),
        )
    e57.close()
    c = read_cloud(tmp_path / "two.e57")
    assert len(c) == len(sphere) and c.origin.shape == (len(sphere), 3)
    assert np.abs(np.sort(c.points, axis=0) - np.sort(sphere, axis=0)).max() < 1e-5
    assert {tuple(np.round(o, 3)) for o in c.origin} == {tuple(t) for t in poses}
    r = run_cli(
        [
            "--quiet",
            "normals",
            str(tmp_path / "two.e57"),
            "--orient",
            "viewpoint",
            "-o",
            str(tmp_path / "o.ply"),
        ]
    )
    assert r.exit_code == 0, r.stderr
    out = read_cloud(tmp_path / "o.ply")
    toward = c.origin - out.points  # same order as the input
    assert ((out.normals * toward).sum(1) > 0).mean() > 0.99


@pytest.mark.parametrize(
    "method,params",
    [
        ("bilateral", {"sigma_spatial": 0.004, "iterations": 2}),
        (
            "bilateral",
            {"sigma_spatial": 0.004, "iterations": 3, "reestimate_normals": True, "max_shift": 1.0},
        ),
        ("laplacian", {"iterations": 2, "k": 12}),
    ],
)
def test_tiled_denoising_equals_the_untiled_run(method, params):
    from cmgpipe.core.registry import DENOISERS
    from cmgpipe.stages.tiled import tiled_denoise

    m = make_shape("fandisk")
    p = noisy_shape("fandisk", 24_000, sigma=0.004)
    n = build_estimator("pca", {"k": 16}).estimate(p)
    whole_p, whole_n = DENOISERS.build(method, params).denoise(p, n, m.bbox_diagonal())
    stats = {}
    tiled_p, tiled_n = tiled_denoise(p, n, method, params, m.bbox_diagonal(), tile_points=3000, stats=stats)
    assert stats["tiles"] >= 8
    assert np.abs(tiled_p - whole_p).max() <= 1e-6 and np.abs(tiled_p - p).max() > 1e-4  # it did move
    assert unoriented_gap(tiled_n, whole_n) <= 1e-6


def test_reconstruct_in_tiles_keeps_the_normal_metrics(tmp_path):
    base = [
        "--quiet",
        "reconstruct",
        "--shape",
        "torus",
        "--points",
        "30000",
        "--noise",
        "0.004",
        "--depth",
        "6",
    ]
    for name, extra in (("whole", []), ("tiled", ["--tile-points", "4000"])):
        assert run_cli([*base, *extra, "--json", "-o", str(tmp_path / name)]).exit_code == 0
    whole, tiled = (json.loads((tmp_path / d / "report.json").read_text()) for d in ("whole", "tiled"))
    assert whole["metrics"]["normal_cnd_deg"] == tiled["metrics"]["normal_cnd_deg"]
    assert abs(whole["metrics"]["smd"] - tiled["metrics"]["smd"]) < 0.1 * whole["metrics"]["smd"]
    assert [
        s["params"].get("tile_points") for s in tiled["stages"] if s["type"] in ("normals", "denoise")
    ] == [
        4000,
        4000,
    ]


def test_poisson_point_budget_voxel_downsamples():
    from cmgpipe.geometry.sampling import voxel_budget

    m = make_shape("sphere")
    p, n, _ = sample_mesh(m, 200_000, np.random.default_rng(0))
    q, qn = voxel_budget(p, n, 20_000)
    assert 15_000 <= len(q) <= 20_000
    assert np.allclose(np.linalg.norm(qn, axis=1), 1, atol=1e-5)
    r = np.linalg.norm(q.astype(np.float64), axis=1)
    assert np.abs(r - r.mean()).max() < 0.01 * m.bbox_diagonal()  # voxel means stay on the sphere
    assert ((qn * q).sum(1) > 0).all()  # outward normals stay outward
    same, _ = voxel_budget(p[:1000], n[:1000], 20_000)
    assert len(same) == 1000


def test_json_output_of_normals_compare_and_batch(tmp_path):
    scans, pattern = make_scans(tmp_path, ("sphere",), n=3000)
    scan = scans / "sub" / "sphere.ply"
    r = run_cli(["normals", str(scan), "--json", "-o", str(tmp_path / "n.ply")])
    got = json.loads(r.stdout)
    assert r.exit_code == 0 and got["points"] == got["normals"] == 3000 and got["output"].endswith("n.ply")
    args = [
        "compare",
        "--shapes",
        "torus",
        "--noise",
        "0.006",
        "--estimators",
        "pca:k=12,jet",
        "--points",
        "2000",
    ]
    r = run_cli([*args, "--no-downstream", "--json", "-o", str(tmp_path / "c")])
    got = json.loads(r.stdout)
    assert got["ok"] == 2 and set(got["means"]) == {"pca:k=12", "jet"}
    assert 0 < got["means"]["jet"]["normal_cnd_deg"] < 30
    r = run_cli(
        ["batch", str(scan), "--gt-pattern", pattern, *BATCH_OPTS, "--json", "-o", str(tmp_path / "b")]
    )
    got = json.loads(r.stdout)
    assert got["scans"] == 1 and got["failed"] == 0 and got["rows"][0]["fscore"] > 0.9


def test_a_local_cluster_whose_worker_dies_at_start_is_started_again():
    starts = []

    class Flaky:  # distributed's LocalCluster raises RuntimeError when a worker dies while it starts
        def __init__(self, n_workers, **kw):
            starts.append(n_workers)
            if len(starts) == 1:
                raise RuntimeError("Nanny failed to start.")

    assert isinstance(_local_cluster(Flaky, 2), Flaky) and starts == [2, 2]

    class Dead:
        def __init__(self, **kw):
            raise RuntimeError("Nanny failed to start.")

    with pytest.raises(CmgpipeError, match="could not start 3 local worker"):
        _local_cluster(Dead, 3)
