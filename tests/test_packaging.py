"""One import name: the wheel installs only ``cmgpipe``; user folders named like ours break nothing;
``cmgpipe --help`` imports neither torch nor open3d."""

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _run(args, cwd, env=None, timeout=600):
    return subprocess.run(
        args, cwd=cwd, capture_output=True, text=True, timeout=timeout, env={**os.environ, **(env or {})}
    )


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("wheel")
    shutil.rmtree(
        ROOT / "build", ignore_errors=True
    )  # setuptools' in-tree build folder may hold stale modules
    r = _run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(out),
            str(ROOT),
        ],
        cwd=out,
    )
    if r.returncode != 0:
        pytest.skip(f"cannot build a wheel here: {r.stderr.strip().splitlines()[-1:]}")
    return next(out.glob("cmgpipe-*.whl"))


@pytest.fixture
def user_folder(tmp_path):
    """A user's project with its own ``models/``, ``stages/`` and ``pipeline.py``."""
    for pkg in ("models", "stages"):
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("raise ImportError('the user package was imported')\n")
    (tmp_path / "pipeline.py").write_text("raise ImportError('the user module was imported')\n")
    return tmp_path


def test_wheel_holds_only_the_cmgpipe_package(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names}
    assert {t for t in top if not t.endswith(".dist-info")} == {"cmgpipe"}
    assert len([t for t in top if t.endswith(".dist-info")]) == 1
    for inner in (
        "cmgpipe/stages/load.py",
        "cmgpipe/models/cmgnet/network.py",
        "cmgpipe/core/registry.py",
        "cmgpipe/models/cmgnet/weights/cmgnet_fast.pt",
        "cmgpipe/models/cmgnet/native_kernels.c",
    ):
        assert inner in names
    meta = [n for n in names if n.endswith("entry_points.txt")]
    text = zipfile.ZipFile(wheel).read(meta[0]).decode()
    assert (
        "[cmgpipe.estimators]" in text and "cmgnet = cmgpipe.models.cmgnet.estimator:CMGNetEstimator" in text
    )


def test_non_editable_install_works_from_a_user_folder(wheel, user_folder, tmp_path_factory):
    site = tmp_path_factory.mktemp("site")
    r = _run(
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
            str(wheel),
        ],
        cwd=user_folder,
    )
    assert r.returncode == 0, r.stderr
    code = (
        "import cmgpipe, numpy as np; from cmgpipe.models.pca import PCAEstimator; "
        "from cmgpipe.app.cli import main; assert cmgpipe.__file__.startswith(%r), cmgpipe.__file__; "
        "p = np.random.default_rng(0).normal(size=(500, 3)); p /= np.linalg.norm(p, axis=1, keepdims=True); "
        "n = PCAEstimator(k=12).estimate(p); assert abs(abs((n * p).sum(1)).mean() - 1) < 0.01; "
        "main(['methods'])"
    ) % str(site)
    r = _run([sys.executable, "-c", code], cwd=user_folder, env={"PYTHONPATH": f"{site}{os.pathsep}."})
    assert r.returncode == 0, r.stderr
    assert "cmgnet" in r.stdout and "meshlab" in r.stdout


def test_dev_install_and_cli_work_from_a_user_folder(user_folder):
    code = (
        "import cmgpipe; from cmgpipe.app.recipes import reconstruct_pipeline; "
        "s, r = reconstruct_pipeline('sphere', points=3000, depth=5).run(); print(r.metrics['smd'])"
    )
    r = _run([sys.executable, "-c", code], cwd=user_folder)
    assert r.returncode == 0, r.stderr
    assert float(r.stdout) < 0.01
    r = _run([str(BIN / "cmgpipe"), "shapes"], cwd=user_folder)
    assert r.returncode == 0 and "fandisk" in r.stdout, r.stderr


def test_help_imports_neither_torch_nor_open3d():
    code = (
        "import sys\nfrom cmgpipe.app.cli import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "for cmd in ('reconstruct', 'compare', 'train'):\n    try:\n        main([cmd, '--help'])\n"
        "    except SystemExit:\n        pass\n"
        "heavy = sorted(m for m in ('torch', 'open3d', 'pymeshlab', 'matplotlib') if m in sys.modules)\n"
        "print('HEAVY', heavy)\n"
    )
    r = _run([sys.executable, "-c", code], cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert "HEAVY []" in r.stdout and "cmgnet|gt|jet|pca" in r.stdout
