"""Library code leaves process-wide state alone; loaded CMG-Net models are cached; the CLI's shared
options reach every command."""

import json
import os
import subprocess
import sys

import numpy as np

from tests.conftest import run_cli


def test_imports_leave_matplotlib_torch_and_allocator_alone():
    code = (
        "import matplotlib, torch\nbefore = matplotlib.get_backend(), torch.get_rng_state().clone()\n"
        "import cmgpipe.app.plots, cmgpipe.app.compare, cmgpipe.models.cmgnet.inference\n"
        "from cmgpipe.models.cmgnet import runtime\n"
        "assert matplotlib.get_backend() == before[0], matplotlib.get_backend()\n"
        "assert torch.equal(torch.get_rng_state(), before[1])\n"
        "assert getattr(runtime.tune_allocator, '_done', None) is None\nprint('ok')\n"
    )
    env = {**os.environ, "MPLBACKEND": "svg"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr


def test_plots_render_without_pyplot(tmp_path):
    from cmgpipe.app.plots import pgp_curves

    rows = [{"status": "ok", "noise": 0.0, "estimator": "a", "pgp_curve": list(np.linspace(0, 1, 31))}]
    assert pgp_curves(rows, tmp_path) == ["pgp_noise_0.png"]
    assert (tmp_path / "pgp_noise_0.png").read_bytes()[:4] == b"\x89PNG"
    assert "matplotlib.pyplot" not in sys.modules


def test_trainer_leaves_torch_rng_and_disk_alone(tmp_path):
    import torch

    from cmgpipe.models.cmgnet.data import load_sources
    from cmgpipe.models.cmgnet.train import TrainConfig, Trainer
    from tests.test_cmgnet import TINY

    clouds = load_sources(["builtin:sphere"], points=1500, noise_levels=(0.0,))
    torch.manual_seed(123)
    before = torch.get_rng_state().clone()
    cfg = TrainConfig(epochs=1, iters_per_epoch=1, batch_size=4, model_config=TINY.to_dict(), seed=5)
    a = Trainer(cfg, clouds, [], tmp_path / "run")
    assert torch.equal(torch.get_rng_state(), before) and not (tmp_path / "run").exists()
    b = Trainer(cfg, clouds, [], tmp_path / "run2")
    assert all(
        torch.equal(x, y) for x, y in zip(a.model.state_dict().values(), b.model.state_dict().values())
    )
    a.fit(progress=False)
    assert torch.equal(torch.get_rng_state(), before) and (tmp_path / "run" / "checkpoint.pt").exists()


def test_cmgnet_model_loaded_once_per_file_and_device(monkeypatch):
    from cmgpipe.models.cmgnet import weights
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator

    calls = []
    real = weights.sha256
    monkeypatch.setattr(weights, "sha256", lambda p: (calls.append(p), real(p))[1])
    cache = weights.ModelCache()
    monkeypatch.setattr(weights, "MODELS", cache)
    est = CMGNetEstimator(device="cpu")
    first, second = est.load(), CMGNetEstimator(device="cpu", views=1).load()
    assert first[0] is second[0] and len(calls) == 1
    pts = np.random.default_rng(0).normal(size=(300, 3)).astype(np.float32)
    est.estimate(pts, np.arange(3))
    assert len(calls) == 1


def test_shared_options_before_or_after_the_command(tmp_path):
    a = run_cli(
        [
            "--seed",
            "3",
            "reconstruct",
            "--shape",
            "sphere",
            "--points",
            "3000",
            "--depth",
            "5",
            "--quiet",
            "-o",
            str(tmp_path / "a"),
        ]
    )
    b = run_cli(
        [
            "reconstruct",
            "--shape",
            "sphere",
            "--points",
            "3000",
            "--depth",
            "5",
            "--seed",
            "3",
            "--quiet",
            "-o",
            str(tmp_path / "b"),
        ]
    )
    assert a.exit_code == 0 and b.exit_code == 0 and a.stdout == "" == b.stdout
    ra, rb = (json.loads((tmp_path / x / "report.json").read_text()) for x in "ab")
    assert ra["seed"] == rb["seed"] == 3 and ra["metrics"] == rb["metrics"]


def test_device_reaches_run(tmp_path):
    y = tmp_path / "p.yaml"
    y.write_text(
        "steps:\n  - {type: shape, params: {shape: box, points: 500}}\n"
        "  - {type: normals, params: {method: pca}}\n"
    )
    r = run_cli(["run", str(y), "--device", "cpu", "-o", str(tmp_path / "o")])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "o" / "report.json").read_text())["device"] == "cpu"
