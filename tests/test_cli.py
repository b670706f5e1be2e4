import json
import subprocess
import sys
import time

import numpy as np
import pytest

from cmgpipe.core.data import PointCloud
from cmgpipe.core.io import write_cloud, write_mesh
from cmgpipe.geometry.sampling import sample_mesh
from cmgpipe.geometry.shapes import make_shape
from tests.conftest import run_cli


def invoke(args):
    """(exit code, stdout, stderr) of ``cmgpipe ARGS``."""
    res = run_cli(args)
    return res.exit_code, res.stdout, res.stderr


@pytest.fixture
def sphere_cloud(tmp_path):
    m = make_shape("sphere")
    p, n, _ = sample_mesh(m, 4000, np.random.default_rng(0))
    write_cloud(tmp_path / "s.ply", PointCloud(p))
    write_mesh(tmp_path / "gt.ply", m)
    return tmp_path


def test_help_is_fast():
    t = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-c", "import sys; from cmgpipe.app.cli import main; main(['--help'])"],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0 and "reconstruct" in out.stdout
    assert time.perf_counter() - t < 5  # generous: the import itself is ~0.1 s


def test_shapes_lists_all():
    code, out, _ = invoke(["shapes"])
    assert code == 0 and {"sphere", "torus", "box", "cylinder", "fandisk", "star", "sheet", "genus2"} <= {
        ln.split()[0] for ln in out.splitlines()
    }


def test_reconstruct_shape_writes_outputs(tmp_path):
    out = tmp_path / "o"
    code, stdout, _ = invoke(
        [
            "reconstruct",
            "--shape",
            "sphere",
            "--points",
            "8000",
            "--noise",
            "0.002",
            "--depth",
            "6",
            "-o",
            str(out),
        ]
    )
    assert code == 0, stdout
    rep = json.loads((out / "report.json").read_text())
    assert [s["name"] for s in rep["stages"]][:4] == ["load", "corrupt", "outliers", "normals"]
    assert rep["metrics"]["outliers_removed"] == 0  # a noisy sphere has no stray points
    assert {"name", "type", "params", "seconds"} <= set(rep["stages"][0])
    for k in ("cd", "smd", "hausdorff", "fscore", "normal_rmse_deg", "normal_cnd_deg"):
        assert k in rep["metrics"]
    assert rep["metrics"]["fscore"] > 0.95 and "smd" in stdout
    assert (out / "mesh.ply").stat().st_size > 0 and (out / "points.ply").stat().st_size > 0


def test_reconstruct_scan_file_with_gt(sphere_cloud):
    out = sphere_cloud / "o"
    code, stdout, _ = invoke(
        [
            "reconstruct",
            str(sphere_cloud / "s.ply"),
            "--gt",
            str(sphere_cloud / "gt.ply"),
            "--normals",
            "jet",
            "--depth",
            "6",
            "--reconstructor",
            "meshlab",
            "-o",
            str(out),
        ]
    )
    assert code == 0
    assert json.loads((out / "report.json").read_text())["metrics"]["smd"] < 0.005


def test_normals_command_ply_and_pcpnet(sphere_cloud, tmp_path):
    code, _, _ = invoke(["normals", str(sphere_cloud / "s.ply"), "-o", str(tmp_path / "n.ply"), "--k", "12"])
    assert code == 0
    from cmgpipe.core.io import read_cloud

    c = read_cloud(tmp_path / "n.ply")
    assert np.percentile(np.degrees(np.arccos(np.abs((c.normals * c.points).sum(1)).clip(0, 1))), 95) < 3
    np.savetxt(tmp_path / "q.pidx", [0, 10, 20], fmt="%d")
    code, _, _ = invoke(
        [
            "normals",
            str(sphere_cloud / "s.ply"),
            "-o",
            str(tmp_path / "n.normals"),
            "--method",
            "jet",
            "--indices",
            str(tmp_path / "q.pidx"),
        ]
    )
    assert code == 0 and np.loadtxt(tmp_path / "n.normals").shape == (3, 3)


def test_score_command_json(sphere_cloud):
    code, out, _ = invoke(
        [
            "score",
            str(sphere_cloud / "gt.ply"),
            "--gt",
            str(sphere_cloud / "gt.ply"),
            "--samples",
            "5000",
            "--json",
        ]
    )
    assert code == 0 and json.loads(out)["cd"] < 1e-9


def test_run_and_validate_yaml(tmp_path):
    y = tmp_path / "p.yaml"
    y.write_text(
        "seed: 1\nsteps:\n  - {name: load, type: shape, params: {shape: box, points: 3000}}\n"
        "  - {name: normals, type: normals, params: {method: pca, params: {k: 16}}}\n"
        "  - {name: orient, type: orient, params: {method: oracle}}\n"
        "  - {name: poisson, type: reconstruct, params: {params: {depth: 5}}}\n"
        "  - {name: score, type: score}\n"
    )
    code, out, _ = invoke(["validate", str(y)])
    assert code == 0 and "ok: 5 steps" in out
    code, out, _ = invoke(["run", str(y), "-o", str(tmp_path / "r")])
    assert code == 0 and "smd" in out and (tmp_path / "r" / "mesh.ply").exists()


@pytest.mark.parametrize(
    "args,needle",
    [
        (["reconstruct", "nope.ply", "-o", "X"], "no such file"),
        (["reconstruct", "-o", "X"], "exactly one"),
        (["reconstruct", "--shape", "blob", "-o", "X"], "valid names"),
        (["reconstruct", "--shape", "box", "--depth", "30", "-o", "X"], "range"),
        (["reconstruct", "--shape", "box", "--normals", "magic", "-o", "X"], "valid names"),
        (["normals", "BAD.xyz", "-o", "X.ply"], "numeric"),
        (["normals", "EMPTY.xyz", "-o", "X.ply"], "empty"),
        (["normals", "NAN.xyz", "-o", "X.ply"], "NaN"),
        (["normals", "FEW.xyz", "-o", "X.ply"], "fewer"),
        (["normals", "LINE.xyz", "-o", "X.ply"], "collinear"),
        (["normals", "SAME.xyz", "-o", "X.ply"], "equal"),
        (["normals", "FLINE.xyz", "-o", "X.ply"], "collinear"),
        (["run", "EMPTY.yaml"], "no steps"),
        (["run", "DEEP.yaml"], "too deeply"),
        (["run", "BIN.yaml"], "not a text"),
        (["train", "--resume", "BADRUN"], "not a readable training configuration"),
        (["train", "--data", "builtin:box", "--batch-size", "0", "-o", "T"], "range"),
        (["train", "--data", "builtin:box", "--lr", "nan", "-o", "T"], "finite"),
        (["reconstruct", "--shape", "box", "--noise", "nan", "-o", "X"], "finite"),
        (["normals", "FEW.xyz", "-o", "X.doc"], "output must be"),
        (["score", "FEW.xyz", "--gt", "FEW.xyz"], "unknown mesh format"),
        (["score", "FEW.xyz", "--gt", "PC.ply"], "no faces"),
        (["run", "BADSTEP.yaml"], "valid names"),
        (["validate", "missing.yaml"], "no such file"),
        (
            ["reconstruct", "--shape", "box", "--normals", "cmgnet", "--weights", "missing.pt", "-o", "X"],
            "missing.pt",
        ),
    ],
)
def test_bad_input_one_line_exit_2_no_output(tmp_path, monkeypatch, args, needle):
    monkeypatch.chdir(tmp_path)
    r = np.random.default_rng(0)
    (tmp_path / "BAD.xyz").write_text("x y z\n")
    (tmp_path / "EMPTY.xyz").write_text("")
    (tmp_path / "NAN.xyz").write_text("0 0 0\n1 nan 0\n0 1 1\n")
    np.savetxt(tmp_path / "FEW.xyz", r.random((5, 3)))
    np.savetxt(tmp_path / "LINE.xyz", np.outer(np.arange(100), [1, 2, 3]))
    np.savetxt(tmp_path / "SAME.xyz", np.ones((100, 3)))
    (tmp_path / "EMPTY.yaml").write_text("steps: []\n")
    (tmp_path / "DEEP.yaml").write_text("steps: " + "[" * 5000 + "]" * 5000 + "\n")
    (tmp_path / "BIN.yaml").write_bytes(bytes(range(256)) * 4)
    (tmp_path / "BADRUN").mkdir()
    (tmp_path / "BADRUN" / "train_config.json").write_text("{not json")
    np.savetxt(
        tmp_path / "FLINE.xyz", np.outer(r.random(500), [1, 2, 3])
    )  # a float line: not exactly collinear
    write_cloud(tmp_path / "PC.ply", PointCloud(r.random((50, 3))))
    (tmp_path / "BADSTEP.yaml").write_text("steps:\n  - {type: teleport}\n")
    before = set(p.name for p in tmp_path.rglob("*"))
    code, out, err = invoke(args)
    assert code == 2
    assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert set(p.name for p in tmp_path.rglob("*")) == before  # nothing written, not even a folder


def test_reconstruct_takes_an_orienter_spec_and_records_its_coarse_factor(tmp_path):
    base = ["reconstruct", "--shape", "sphere", "--points", "30000", "--noise", "0.01", "--depth", "6", "-o"]
    details = []
    for orient in ("auto", "propagate:coarse=1"):
        out = tmp_path / orient.replace(":", "_")
        r = run_cli([*base, str(out), "--orient", orient])
        assert r.exit_code == 0, r.output
        stages = json.loads((out / "report.json").read_text())["stages"]
        details.append(next(s["details"] for s in stages if s["name"] == "orient"))
    assert details[0]["coarse_factor"] >= 2 and details[1]["coarse_factor"] == 1
    bad = run_cli([*base, str(tmp_path / "bad"), "--orient", "propagate:coarse=0"])
    assert bad.exit_code == 2 and "coarse" in bad.stderr
