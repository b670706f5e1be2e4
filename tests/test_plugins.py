"""A third-party package adds an estimator and a reconstructor through entry points: installed as a real
wheel into its own folder, it shows in ``--help``, ``cmgpipe methods``, ``compare`` and ``reconstruct``."""

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

PLUGIN = '''"""A tiny cmgpipe plug-in."""
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RadialEstimator:
    """Normals along the direction from the cloud's centroid (exact for a sphere)."""

    def estimate(self, points, query=None):
        p = np.asarray(points, np.float64)
        n = p - p.mean(0)
        n = n / np.linalg.norm(n, axis=1, keepdims=True)
        return (n if query is None else n[query]).astype(np.float32)


@dataclass(frozen=True)
class BallPivot:
    """Open3D ball pivoting with radii ``factors`` times the mean neighbour spacing."""

    factors: tuple = (1.5, 3.0)

    def reconstruct(self, points, normals):
        import open3d as o3d

        from cmgpipe.core.data import Mesh

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
        pc.normals = o3d.utility.Vector3dVector(normals.astype(np.float64))
        spacing = float(np.mean(pc.compute_nearest_neighbor_distance()))
        radii = o3d.utility.DoubleVector([f * spacing for f in self.factors])
        return Mesh.from_open3d(o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(pc, radii))
'''

ENTRY_POINTS = """[cmgpipe.estimators]
radial = cmgpipe_demo_plugin:RadialEstimator

[cmgpipe.reconstructors]
ballpivot = cmgpipe_demo_plugin:BallPivot
"""


def _wheel(folder: Path) -> Path:
    """A real wheel of the plug-in (a wheel is a zip with a dist-info)."""
    name = "cmgpipe_demo_plugin-0.1-py3-none-any.whl"
    dist = "cmgpipe_demo_plugin-0.1.dist-info"
    files = {
        "cmgpipe_demo_plugin.py": PLUGIN,
        f"{dist}/METADATA": "Metadata-Version: 2.1\nName: cmgpipe-demo-plugin\nVersion: 0.1\n",
        f"{dist}/WHEEL": "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\nTag: py3-none-any\n",
        f"{dist}/entry_points.txt": ENTRY_POINTS,
    }
    files[f"{dist}/RECORD"] = "".join(f"{n},,\n" for n in files) + f"{dist}/RECORD,,\n"
    path = folder / name
    with zipfile.ZipFile(path, "w") as z:
        for n, text in files.items():
            z.writestr(n, text)
    return path


@pytest.fixture(scope="module")
def plugin_env(tmp_path_factory):
    root = tmp_path_factory.mktemp("plugin")
    site = root / "site"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--no-index",
            "--target",
            str(site),
            str(_wheel(root)),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    return {**os.environ, "PYTHONPATH": str(site)}, root


def _cmgpipe(args, env, cwd):
    code = "import sys; from cmgpipe.app.cli import main; main(sys.argv[1:])"
    return subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, cwd=cwd, timeout=600
    )


def test_plugin_appears_in_help_and_methods(plugin_env):
    env, root = plugin_env
    r = _cmgpipe(["reconstruct", "--help"], env, root)
    assert r.returncode == 0 and "radial" in r.stdout and "ballpivot" in r.stdout, r.stdout + r.stderr
    r = _cmgpipe(["methods"], env, root)
    assert "radial" in r.stdout and "Normals along the direction" in r.stdout and "ballpivot" in r.stdout


def test_plugin_estimator_in_compare_and_reconstructor_in_reconstruct(plugin_env):
    env, root = plugin_env
    out = root / "cmp"
    r = _cmgpipe(
        [
            "compare",
            "--shapes",
            "sphere",
            "--noise",
            "0",
            "--estimators",
            "radial,pca:k=12",
            "--points",
            "3000",
            "--no-downstream",
            "-o",
            str(out),
        ],
        env,
        root,
    )
    assert r.returncode == 0, r.stderr
    rows = {row["estimator"]: row for row in json.loads((out / "results.json").read_text())}
    assert rows["radial"]["normal_cnd_deg"] < 1.0  # exact on a sphere, up to the mesh's 20k facets
    assert rows["radial"]["normal_cnd_deg"] < rows["pca:k=12"]["normal_cnd_deg"]
    r = _cmgpipe(
        [
            "reconstruct",
            "--shape",
            "sphere",
            "--points",
            "20000",
            "--normals",
            "radial",
            "--no-denoise",
            "--reconstructor",
            "ballpivot",
            "--orient",
            "oracle",
            "--json",
            "-o",
            str(root / "bp"),
        ],
        env,
        root,
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["smd"] < 0.005


def test_unknown_plugin_name_lists_the_plugin(plugin_env):
    env, root = plugin_env
    r = _cmgpipe(
        ["reconstruct", "--shape", "sphere", "--reconstructor", "nope", "-o", str(root / "x")], env, root
    )
    assert r.returncode == 2 and "ballpivot" in r.stderr and len(r.stderr.strip().splitlines()) == 1
