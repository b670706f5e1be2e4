import csv
import json

import numpy as np
import pytest
import torch

from cmgpipe.models.cmgnet.data import PatchSampler, load_sources
from cmgpipe.models.cmgnet.train import TrainConfig, Trainer, lr_factor
from cmgpipe.models.cmgnet.weights import load_weights
from tests.test_cmgnet import TINY


def clouds():
    return load_sources(["builtin:box"], points=3000, noise_levels=(0.0, 0.01)), load_sources(
        ["builtin:sphere"], points=3000, noise_levels=(0.01,)
    )


def config(**kw):
    base = dict(
        epochs=2,
        iters_per_epoch=3,
        batch_size=8,
        val_queries=20,
        seed=1,
        device="cpu",
        model_config=TINY.to_dict(),
    )
    return TrainConfig(**{**base, **kw})


def test_lr_schedule_matches_spec_shape():
    f = [lr_factor(e, 900) for e in range(900)]
    assert abs(f[0] - 0.01) < 1e-9 and abs(f[100] - 1.0) < 1e-9
    assert abs(f[449] * 5e-4 - 2.51e-4) < 2e-6 and min(f) == 0.002 and f[-1] == 0.002


def test_cnd_targets_differ_from_annotated_on_noisy_clouds():
    train, _ = clouds()
    noisy = [c for c in train if c.noise > 0][0]
    clean = [c for c in train if c.noise == 0][0]
    assert (clean.cnd == clean.annotated).all()
    assert (noisy.cnd != noisy.annotated).any(axis=1).mean() > 0.01  # points pushed across box edges


def test_sampler_targets_in_pca_frame():
    train, _ = clouds()
    s = PatchSampler(train, 8, 2, 0)
    p, t, u = s.patches(s.epoch_draw(0)[:8], TINY.patch_ranks())
    assert p.shape == (8, TINY.patch_size, 3) and torch.allclose(t.norm(dim=-1), torch.ones(8), atol=1e-5)
    assert (s.epoch_draw(3) == s.epoch_draw(3)).all() and not (s.epoch_draw(3) == s.epoch_draw(4)).all()


def test_training_reduces_loss_logs_and_exports(tmp_path):
    train, val = clouds()
    tr = Trainer(config(), train, val, tmp_path / "run")
    tr.fit(progress=False)
    rows = list(csv.DictReader(open(tmp_path / "run" / "log.csv")))
    assert any(r["val_cnd"] for r in rows)
    info = tr.export(tmp_path / "w.pt")
    best = min(tr.history, key=lambda h: h["val_cnd"])  # the exported state and what it had seen
    assert info["training"]["selected_epoch"] == best["epoch"]
    assert info["training"]["samples_seen"] == best["samples_seen"] == (best["epoch"] + 1) * 3 * 8
    assert tr.export(tmp_path / "l.pt", use_best=False)["training"]["samples_seen"] == 2 * 3 * 8
    assert info["training"]["val_clouds"]
    model, meta = load_weights(tmp_path / "w.pt")
    assert meta["num_params"] == sum(p.numel() for p in model.parameters())


@pytest.mark.parametrize("jitter", [False, True])
def test_resume_after_kill_is_exact(tmp_path, jitter):
    train, val = clouds()
    kw = dict(phase_jitter=True, model_config={**TINY.to_dict(), "patch_support": 160}) if jitter else {}
    straight = Trainer(config(**kw), train, val, tmp_path / "a")
    straight.fit(progress=False)
    first = Trainer(config(**kw), train, val, tmp_path / "b")
    first.cfg.epochs = 1  # "killed" after the first epoch (its checkpoint is the last thing written)
    first.fit(progress=False)
    resumed = Trainer(config(**kw), train, val, tmp_path / "b")
    assert resumed.resume() and resumed.epoch == 1
    resumed.fit(progress=False)
    for (k, a), b in zip(straight.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(a, b), k
    assert json.dumps(straight.history) == json.dumps(resumed.history)


def test_a_run_in_chunks_of_one_step_is_the_straight_run(tmp_path):
    """stop_after 0 stops each call after one step (mid-epoch included); resuming until the end gives
    the straight run's weights and history exactly."""
    train, val = clouds()
    straight = Trainer(config(), train, val, tmp_path / "a")
    straight.fit(progress=False)
    calls, result = 0, {"stopped": True}
    while "stopped" in result:
        chunk = Trainer(config(), train, val, tmp_path / "b")
        chunk.resume()
        result = chunk.fit(progress=False, stop_after=0)
        calls += 1
    assert calls == 2 * 3 + 1  # one step per call, then the call that finds the run done
    for (k, a), b in zip(straight.model.state_dict().items(), chunk.model.state_dict().values()):
        assert torch.equal(a, b), k
    assert json.dumps(straight.history) == json.dumps(chunk.history)


def test_train_command_stops_after_its_minutes_and_exports_at_the_end(tmp_path):
    from tests.conftest import run_cli

    r = _tiny_train(tmp_path / "r", "--stop-after", "1e-9", "--export", str(tmp_path / "w.pt"))
    assert r.exit_code == 0, r.output
    assert "stopped after" in r.stdout and "--resume" in r.stdout and not (tmp_path / "w.pt").exists()
    again = ["train", "--quiet", "--resume", str(tmp_path / "r"), "--export", str(tmp_path / "w.pt")]
    r = run_cli(again)
    assert r.exit_code == 0 and (tmp_path / "w.pt").exists(), r.output
    assert r.stdout == ""  # --quiet: the export is written, nothing printed


def test_train_command_resume_and_use_exported_weights(tmp_path):
    from tests.conftest import run_cli, sphere_points

    run = tmp_path / "run"
    args = [
        "train",
        "--data",
        "builtin:box",
        "--val",
        "builtin:sphere",
        "--preset",
        "fast",
        "--epochs",
        "1",
        "--iters-per-epoch",
        "2",
        "--batch-size",
        "4",
        "--points",
        "2000",
        "--noise",
        "0,0.01",
        "--val-noise",
        "0.02",
        "--val-queries",
        "10",
        "--patch-support",
        "300",
        "--quiet",
        "-o",
        str(run),
        "--export",
        str(tmp_path / "w.pt"),
    ]
    r = run_cli(args)
    assert r.exit_code == 0, r.output
    assert (run / "checkpoint.pt").exists() and (tmp_path / "w.json").exists()
    meta = json.loads((tmp_path / "w.json").read_text())
    cmd = meta["training"]["command"]
    assert cmd.startswith("cmgpipe train --data builtin:box --val builtin:sphere") and "--quiet" in cmd
    assert "--patch-support 300" in cmd and meta["config"]["patch_support"] == 300
    assert "--phase-jitter" not in cmd and "--half" not in cmd  # only what was given
    assert meta["training"]["train_clouds"] == ["box@0", "box@0.01"]
    assert meta["training"]["val_clouds"] == ["sphere@0.02"]  # --val-noise, not --noise
    r = run_cli(["train", "--data", "builtin:box", "--patch-support", "-1", "-o", str(tmp_path / "bad")])
    assert r.exit_code == 2 and "--patch-support -1" in r.stderr
    r = run_cli(["train", "--data", "builtin:box", "--val-noise", "0,-0.1", "-o", str(tmp_path / "bad")])
    assert r.exit_code == 2 and "--val-noise" in r.stderr and not (tmp_path / "bad").exists()
    (run / "log.csv").write_text("")  # as a kill right after creating it leaves it
    r = run_cli(["train", "--resume", str(run), "--export", str(tmp_path / "last.pt"), "--select", "last"])
    assert (run / "log.csv").read_text().startswith("epoch,step,")
    assert r.exit_code == 0 and "val_cnd" in r.stdout  # already finished: resumes at the end, exports again
    assert json.loads((tmp_path / "last.json").read_text())["training"]["selected"] == "last"
    r = run_cli(args)
    assert r.exit_code == 2 and "already holds a run" in r.stderr
    from cmgpipe.core.data import PointCloud
    from cmgpipe.core.io import write_cloud

    write_cloud(tmp_path / "s.ply", PointCloud(sphere_points(1000)))
    r = run_cli(
        [
            "normals",
            str(tmp_path / "s.ply"),
            "-o",
            str(tmp_path / "n.normals"),
            "--method",
            "cmgnet",
            "--weights",
            str(tmp_path / "w.pt"),
            "--seeds",
            "0.2",
            "--refine-spread",
            "10",
            "--refine-max",
            "0.1",
            "--time-budget",
            "600",
        ]
    )
    assert r.exit_code == 0, r.output


def test_procedural_cad_parts_are_closed_outward_and_seeded():
    import numpy as np
    import open3d as o3d

    from cmgpipe.geometry.procedural import random_cad_parts
    from cmgpipe.geometry.sampling import sample_mesh

    parts = random_cad_parts(4, seed=5)
    again = random_cad_parts(4, seed=5)
    assert all(np.array_equal(a.vertices, b.vertices) for a, b in zip(parts, again))
    for m in parts:
        o3m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(m.vertices), o3d.utility.Vector3iVector(m.faces)
        )
        assert o3m.is_watertight() and not o3m.is_self_intersecting() and o3m.get_volume() > 0
        p, n, _ = sample_mesh(m, 2000, np.random.default_rng(0))
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3m))
        outside = scene.compute_signed_distance(o3d.core.Tensor((p + 1e-3 * n).astype(np.float32))).numpy()
        assert (outside > 0).mean() > 0.99  # face normals point out


def test_procedural_source_spec():
    import pytest

    from cmgpipe.core.errors import InputError

    cl = load_sources(["procedural:cad:2:7"], points=2000, noise_levels=(0.0, 0.01))
    assert [c.name for c in cl] == ["cad7_0@0", "cad7_0@0.01", "cad7_1@0", "cad7_1@0.01"]
    with pytest.raises(InputError):
        load_sources(["procedural:cad:x"], points=2000)


def test_init_starts_from_an_entry_and_resume_keeps_its_record(tmp_path):
    train, val = clouds()
    base = Trainer(
        config(epochs=1, model_config={**TINY.to_dict(), "patch_support": 160}), train, val, tmp_path / "base"
    )
    base.fit(progress=False)
    base.export(tmp_path / "base.pt", meta={"inference": {"views": 3}})
    ft = Trainer(config(init=str(tmp_path / "base.pt")), train, val, tmp_path / "ft")
    for a, b in zip(base.model.state_dict().values(), ft.model.state_dict().values()):
        assert torch.equal(a, b)  # starts exactly where the entry ended
    ft.cfg.epochs = 1
    ft.fit(progress=False)
    (tmp_path / "base.pt").unlink()  # a resumed run no longer needs the init entry
    again = Trainer(config(init=str(tmp_path / "base.pt")), train, val, tmp_path / "ft")
    assert again.resume()
    info = again.export(tmp_path / "ft_w.pt")
    assert info["training"]["init"]["sha256"] == ft.init_meta["sha256"] and info["training"]["init"]["path"]
    # the export keeps what was chosen for the init entry at inference: its patch support and settings
    assert info["config"]["patch_support"] == 160 and info["inference"] == {"views": 3}
    assert info["inherited_from_init"]["keys"] == ["inference"] and "inherit" not in info["training"]["init"]
    assert load_weights(tmp_path / "ft_w.pt")[0].cfg.patch_support == 160
    # and it validates at that support, as the exported entry will run
    from cmgpipe.geometry.metrics import rms, unoriented_angles_deg
    from cmgpipe.models.cmgnet.inference import predict_cloud

    assert again._val_model().cfg.patch_support == 160 and again.model.cfg.patch_support != 160
    c, q = again._val_sets[0]
    n = predict_cloud(load_weights(tmp_path / "ft_w.pt")[0], c.points, q, progress=False)
    assert abs(again.validate()["val_cnd"] - rms(unoriented_angles_deg(n, c.cnd[q]))) < 1e-4


def _tiny_train(out, *extra):
    """``cmgpipe train`` for one 2-iteration epoch on a box, validated on a sphere, into ``out``."""
    from tests.conftest import run_cli

    args = ["train", "--data", "builtin:box", "--val", "builtin:sphere", "--epochs", "1", *extra]
    args += ["--iters-per-epoch", "2", "--batch-size", "4", "--points", "2000", "--noise", "0"]
    return run_cli(args + ["--val-noise", "0", "--val-queries", "5", "-o", str(out)])


def test_train_command_reports_its_epochs(tmp_path):
    r = _tiny_train(tmp_path / "r")
    assert r.exit_code == 0, r.output
    assert "epoch 0: {'val_cnd@0'" in r.stderr


@pytest.mark.parametrize("native", [True, False])
def test_bf16_training_warns_only_where_the_cpu_emulates_bf16(tmp_path, monkeypatch, native):
    from cmgpipe.models.cmgnet import layers

    monkeypatch.setattr(layers, "onednn_bf16", lambda: native)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    r = _tiny_train(tmp_path / "r", "--precision", "bf16")
    assert r.exit_code == 0, r.output
    assert ("no native bf16" in r.stderr) is not native


def test_fine_tune_keeps_the_init_entry_unless_an_epoch_validates_better(tmp_path):
    train, val = clouds()
    base = Trainer(config(epochs=1), train, val, tmp_path / "base")
    base.fit(progress=False)
    base.export(tmp_path / "base.pt")
    before = base.validate()["val_cnd"]
    ruin = Trainer(config(init=str(tmp_path / "base.pt"), lr=5000.0), train, val, tmp_path / "ruin")
    ruin.fit(progress=False)
    assert ruin.history[0]["epoch"] == -1 and abs(ruin.history[0]["val_cnd"] - before) < 1e-6
    assert all(not h["val_cnd"] < before for h in ruin.history[1:])  # lr 5000 (50 in warm-up) destroys them
    info = ruin.export(tmp_path / "ruin.pt")
    assert info["training"]["selected"].startswith("init")
    assert info["training"]["samples_seen_total"] == 1 * 3 * 8  # the init entry's state: its patches only
    model, _ = load_weights(tmp_path / "ruin.pt")
    for a, b in zip(base.model.state_dict().values(), model.state_dict().values()):
        assert torch.equal(a.cpu(), b)


def test_validation_reports_scans_apart():
    train, _ = clouds()
    val = load_sources(["builtin:sphere", "scan:builtin:sphere"], points=3000, noise_levels=(0.01,))
    res = Trainer(config(), train, val, "unused").validate()
    assert set(res) == {"val_cnd@0.01", "val_cnd_scan@0.01", "val_cnd"}
    assert abs(res["val_cnd"] - (res["val_cnd@0.01"] + res["val_cnd_scan@0.01"]) / 2) < 1e-9


def test_several_densities_give_every_mesh_at_each_count_and_validate_apart():
    multi = load_sources(["builtin:sphere", "scan:builtin:sphere"], points=[3000, 1000], noise_levels=(0.01,))
    by = {(c.name, c.density): len(c.points) for c in multi}
    assert set(by) == {
        ("sphere:3000@0.01", 3000),
        ("sphere:1000@0.01", 1000),
        ("scan:sphere:3000@0.01", 3000),
        ("scan:sphere:1000@0.01", 1000),
    }
    assert by[("sphere:3000@0.01", 3000)] == 3000 and by[("sphere:1000@0.01", 1000)] == 1000
    assert by[("scan:sphere:3000@0.01", 3000)] > 2 * by[("scan:sphere:1000@0.01", 1000)]
    # one count keeps the names, seeds and clouds of a single-density run
    one = load_sources(["builtin:sphere"], points=[3000], noise_levels=(0.01,))
    assert one[0].name == "sphere@0.01" and one[0].density == 0
    assert np.array_equal(one[0].points, load_sources(["builtin:sphere"], 3000, (0.01,))[0].points)
    train, _ = clouds()
    res = Trainer(config(), train, multi, "unused").validate()
    assert set(res) == {
        "val_cnd_3000@0.01",
        "val_cnd_1000@0.01",
        "val_cnd_scan_3000@0.01",
        "val_cnd_scan_1000@0.01",
        "val_cnd",
    }
    with pytest.raises(Exception, match="at least 1"):
        load_sources(["builtin:sphere"], points=[3000, 0])


def test_phase_jitter_draws_seeded_phases_of_the_same_support(tmp_path):
    train, val = clouds()
    tr = Trainer(
        config(phase_jitter=True, model_config={**TINY.to_dict(), "patch_support": 160}),
        train,
        val,
        tmp_path / "j",
    )
    draws = []
    for step in range(4):
        tr.step_in_epoch = step
        draws.append(tr._batch_ranks())
    assert all(len(r) == TINY.patch_size and r.max() == 159 and (np.diff(r) >= 0).all() for r in draws)
    assert len({tuple(r) for r in draws}) > 1  # phases vary over steps
    tr.step_in_epoch = 2
    assert np.array_equal(tr._batch_ranks(), draws[2])  # and are reproducible (exact resume)
    plain = Trainer(config(model_config={**TINY.to_dict(), "patch_support": 160}), train, val, tmp_path / "p")
    assert np.array_equal(plain._batch_ranks(), plain.model.cfg.patch_ranks())


def test_two_runs_of_the_same_seeded_command_give_identical_weights(tmp_path):
    import torch

    from tests.conftest import run_cli

    base = ["train", "--quiet", "--data", "builtin:box", "--preset", "fast", "--epochs", "1"]
    base += ["--iters-per-epoch", "3", "--batch-size", "4", "--points", "2000", "--noise", "0,0.01"]
    for name in ("a", "b"):
        r = run_cli([*base, "-o", str(tmp_path / name), "--export", str(tmp_path / f"{name}.pt")])
        assert r.exit_code == 0, r.output
    a, b = (torch.load(tmp_path / f"{n}.pt", weights_only=True) for n in "ab")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_geodesic_training_gathers_the_patches_inference_gathers():
    from cmgpipe.models.cmgnet.data import TrainingCloud
    from cmgpipe.models.cmgnet.patches import PatchIndex, gather_patch_points
    from tests.test_geodesic import two_sheets

    p = two_sheets()  # 2 × 3000 points
    n = np.tile([0.0, 0.0, 1.0], (len(p), 1)).astype(np.float32)
    cfg = config(geodesic=10, model_config={**TINY.to_dict(), "patch_support": 200})
    tr = Trainer(cfg, [TrainingCloud("sheets", p, n, n, 0.002)], [], "unused")
    q = np.arange(0, 6000, 37)
    ranks = tr.model.cfg.patch_ranks()
    inference = PatchIndex(p)
    inference.geodesic = 10
    want = gather_patch_points(inference, q, ranks)
    assert np.array_equal(gather_patch_points(tr.train_clouds[0].index, q, ranks), want)
    euclid = gather_patch_points(PatchIndex(p), q, ranks)
    own = lambda raw: np.mean(np.abs(raw[..., 2] - p[q, 2][:, None]) < 0.025)  # noqa: E731
    assert own(want) > 0.8 > own(euclid)  # on the query's own sheet, unlike the Euclidean patch
    assert (
        Trainer(config(), [TrainingCloud("s", p, n, n, 0.002)], [], "unused").train_clouds[0].index.geodesic
        == 0
    )


def test_precise_bn_replaces_running_statistics_by_their_average_over_batches():
    from cmgpipe.models.cmgnet.layers import Dense
    from cmgpipe.models.cmgnet.train import precise_bn

    torch.manual_seed(0)
    layer = Dense(3, 4).eval()
    layer.bn.running_mean.fill_(7.0)  # stale statistics
    batches = [torch.randn(16, 3) * (i + 1) + i for i in range(5)]
    assert precise_bn(layer, iter(batches)) == 5
    with torch.no_grad():
        pre = [layer.linear(x) for x in batches]
    assert torch.allclose(layer.bn.running_mean, torch.stack([p.mean(0) for p in pre]).mean(0), atol=1e-5)
    assert torch.allclose(layer.bn.running_var, torch.stack([p.var(0) for p in pre]).mean(0), atol=1e-4)
    assert not layer.training and layer.bn.momentum == 0.1  # mode and momentum restored


def test_export_with_precise_bn_records_it_and_keeps_the_weights(tmp_path):
    train, val = clouds()
    t = Trainer(config(epochs=1), train, val, tmp_path / "run")
    t.fit(progress=False)
    before = {k: v.detach().clone() for k, v in t.model.state_dict().items()}
    info = t.export(tmp_path / "w.pt", use_best=False, bn_batches=2)
    rec = info["training"]["precise_bn"]
    assert rec["batches"] == 2 and rec["patches"] == 16 and rec["val_after"] > 0
    model, _ = load_weights(tmp_path / "w.pt")
    stats = ("running_mean", "running_var", "num_batches_tracked")
    for name, b in model.state_dict().items():
        assert torch.equal(t.model.state_dict()[name].cpu(), b)  # the entry holds the recomputed state
        if not name.endswith(stats):
            assert torch.equal(before[name].cpu(), b)  # learned parameters untouched
    assert not torch.equal(
        before["encoder.qstn.point_mlp.0.bn.running_mean"].cpu(),
        model.state_dict()["encoder.qstn.point_mlp.0.bn.running_mean"],
    )


def test_bf16_training_runs_the_forward_in_bf16_and_keeps_fp32_weights(tmp_path):
    train, val = clouds()
    runs = {}
    for precision in ("fp32", "bf16"):
        tr = Trainer(config(epochs=1, precision=precision), train, val, tmp_path / precision)
        with tr._autocast():
            y = torch.nn.functional.linear(torch.ones(2, 4), torch.ones(3, 4))
        assert y.dtype == (torch.bfloat16 if precision == "bf16" else torch.float32)
        tr.fit(progress=False)
        runs[precision] = tr.model.state_dict()
        assert all(
            v.dtype != torch.bfloat16 and torch.isfinite(v.float()).all() for v in runs[precision].values()
        )
    diff = [(runs["fp32"][k].float() - runs["bf16"][k].float()).abs().max() for k in runs["fp32"]]
    assert max(diff) > 0  # the bf16 forward changed the steps


def test_an_unknown_training_precision_is_a_config_error(tmp_path):
    from cmgpipe.core.errors import ConfigError

    train, val = clouds()
    with pytest.raises(ConfigError, match="precision"):
        Trainer(config(precision="fp16"), train, val, tmp_path / "r")


def test_weight_average_export_is_the_mean_of_the_averaged_epochs_with_fresh_bn(tmp_path):
    train, val = clouds()
    t = Trainer(config(epochs=3, average_from=1), train, val, tmp_path / "run")
    snaps = []
    for stop in (1, 2, 3):  # one epoch at a time, each epoch's end state kept
        t.cfg.epochs = stop
        t.fit(progress=False)
        snaps.append({k: v.detach().clone() for k, v in t.model.named_parameters()})
    info = t.export(tmp_path / "avg.pt", average=True, bn_batches=2)
    rec = info["training"]
    assert rec["average"] == {"from_epoch": 1, "epochs_averaged": 2}
    assert rec["selected"] == "average of epochs 1-2" and rec["precise_bn"]["batches"] == 2
    assert rec["samples_seen"] == 3 * 3 * 8
    model, _ = load_weights(tmp_path / "avg.pt")
    params = dict(model.named_parameters())
    for name, first in snaps[0].items():
        want = (snaps[1][name] + snaps[2][name]) / 2  # epochs 1 and 2, not epoch 0
        assert torch.allclose(params[name], want.cpu(), atol=1e-6), name
    assert any(not torch.allclose(snaps[2][n], snaps[1][n]) for n in snaps[0])  # the epochs differ


def test_a_resumed_run_keeps_its_weight_average(tmp_path):
    train, val = clouds()
    straight = Trainer(config(epochs=3, average_from=0), train, val, tmp_path / "a")
    straight.fit(progress=False)
    first = Trainer(config(epochs=3, average_from=0), train, val, tmp_path / "b")
    first.cfg.epochs = 2  # "killed" after the second epoch
    first.fit(progress=False)
    resumed = Trainer(config(epochs=3, average_from=0), train, val, tmp_path / "b")
    assert resumed.resume() and int(resumed.average.n_averaged) == 2
    resumed.fit(progress=False)
    for a, b in zip(straight.average.module.parameters(), resumed.average.module.parameters()):
        assert torch.equal(a, b)


def test_exporting_an_average_the_run_did_not_keep_is_a_config_error(tmp_path):
    from cmgpipe.core.errors import ConfigError

    train, val = clouds()
    t = Trainer(config(epochs=1), train, val, tmp_path / "run")
    t.fit(progress=False)
    with pytest.raises(ConfigError, match="average-from"):
        t.export(tmp_path / "w.pt", average=True)
    assert not (tmp_path / "w.pt").exists()


def test_train_command_exports_a_weight_average_and_refuses_one_it_cannot_keep(tmp_path):
    from tests.conftest import run_cli

    args = ["train", "--data", "builtin:box", "--val", "builtin:sphere", "--epochs", "2"]
    args += ["--iters-per-epoch", "2", "--batch-size", "4", "--points", "2000", "--noise", "0", "--quiet"]
    args += ["--val-noise", "0", "--val-queries", "5", "--select", "average"]
    r = run_cli(args + ["-o", str(tmp_path / "no"), "--export", str(tmp_path / "no.pt")])
    assert r.exit_code == 2 and "--average-from" in r.output and r.output.count("\n") == 1, r.output
    assert not (tmp_path / "no").exists() and not (tmp_path / "no.pt").exists()
    r = run_cli(args + ["--average-from", "1", "-o", str(tmp_path / "r"), "--export", str(tmp_path / "w.pt")])
    assert r.exit_code == 0, r.output
    meta = json.loads((tmp_path / "w.json").read_text())["training"]
    assert meta["average"] == {"from_epoch": 1, "epochs_averaged": 1}
    assert meta["recipe"]["average_from"] == 1 and "--average-from 1" in meta["command"]


def test_init_average_starts_from_the_mean_of_the_entries_with_fresh_bn(tmp_path):
    train, val = clouds()
    entries = []
    for seed in (1, 2):  # two different states of one architecture
        t = Trainer(config(epochs=1, seed=seed), train, val, tmp_path / f"e{seed}")
        t.fit(progress=False)
        t.export(tmp_path / f"e{seed}.pt", use_best=False)
        entries.append(load_weights(tmp_path / f"e{seed}.pt")[0].state_dict())
    soup = Trainer(
        config(epochs=0, init=str(tmp_path / "e1.pt"), init_average=[str(tmp_path / "e2.pt")]),
        train,
        val,
        tmp_path / "soup",
    )
    params = dict(soup.model.named_parameters())
    for name, p in params.items():
        assert torch.allclose(p, (entries[0][name] + entries[1][name]) / 2, atol=1e-6), name
    assert any(not torch.equal(entries[0][n], entries[1][n]) for n in params)  # the entries differ
    rec = soup.init_meta
    assert [a["path"] for a in rec["averaged_with"]] == [str(tmp_path / "e2.pt")]
    assert rec["averaged_bn"]["batches"] > 0 and rec["averaged_bn"]["val_after"] > 0
    # BatchNorm statistics are the averaged weights' own, not the mean of the entries' statistics
    name = "encoder.qstn.point_mlp.0.bn.running_mean"
    mean_stats = (entries[0][name] + entries[1][name]) / 2
    assert not torch.allclose(soup.model.state_dict()[name], mean_stats, atol=1e-4)
    soup.fit(progress=False)
    info = soup.export(tmp_path / "soup.pt")
    assert info["training"]["init"]["averaged_with"][0]["sha256"] == rec["averaged_with"][0]["sha256"]
    assert info["training"]["samples_seen_total"] == 3 * 8  # both entries saw 24 patches; the soup adds none
    for name, p in load_weights(tmp_path / "soup.pt")[0].named_parameters():
        assert torch.allclose(p, params[name].detach().cpu(), atol=1e-6)


def test_init_average_refuses_another_architecture_and_needs_init(tmp_path):
    from cmgpipe.core.errors import ConfigError
    from tests.conftest import run_cli

    train, val = clouds()
    small = Trainer(config(epochs=1), train, val, tmp_path / "a")
    small.fit(progress=False)
    small.export(tmp_path / "a.pt")
    other = Trainer(config(epochs=1, model_config={**TINY.to_dict(), "code": 12}), train, val, tmp_path / "b")
    other.fit(progress=False)
    other.export(tmp_path / "b.pt")
    with pytest.raises(ConfigError, match="differs"):
        Trainer(
            config(init=str(tmp_path / "a.pt"), init_average=[str(tmp_path / "b.pt")]),
            train,
            val,
            tmp_path / "c",
        )
    r = run_cli(
        [
            "train",
            "--data",
            "builtin:box",
            "--init-average",
            str(tmp_path / "a.pt"),
            "-o",
            str(tmp_path / "d"),
        ]
    )
    assert r.exit_code == 2 and "--init" in r.output and r.output.count("\n") == 1, r.output
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("name", ["checkpoint.pt", "best.pt", "train_config.pt"])
def test_an_export_over_the_run_folders_own_files_is_refused_before_training(tmp_path, name):
    from tests.conftest import run_cli

    run = tmp_path / "r"
    args = ["train", "--data", "builtin:box", "--epochs", "1", "--iters-per-epoch", "1", "--batch-size", "4"]
    args += ["--points", "2000", "--noise", "0", "--quiet", "-o", str(run), "--export", str(run / name)]
    r = run_cli(args)
    stem = name.split(".")[0]
    assert r.exit_code == 2 and f"run's own {stem}." in r.output and r.output.count("\n") == 1, r.output
    assert not run.exists()
    r = run_cli(args[:-2] + ["--export", str(run / "w.pt")])  # an entry of its own name inside it is fine
    assert r.exit_code == 0 and (run / "w.pt").exists() and (run / "checkpoint.pt").exists(), r.output


def test_runs_of_any_seed_validate_on_one_draw_of_the_validation_clouds(tmp_path):
    from tests.conftest import run_cli

    train, val = clouds()

    def queries(**kw):
        return [Trainer(config(seed=s, **kw), train, val, tmp_path / f"t{s}")._val_sets[0][1] for s in (1, 2)]

    own, fixed = queries(), queries(val_seed=5)
    assert not np.array_equal(*own) and np.array_equal(*fixed)
    entry = "models/cmgnet/weights/cmgnet_fast.pt"
    args = ["train", "--data", "builtin:box", "--val", "builtin:sphere", "--epochs", "0", "--init", entry]
    args += ["--points", "2000", "--noise", "0", "--val-noise", "0.01", "--val-queries", "30"]
    scores = []
    for s in ("1", "2"):
        r = run_cli(["--seed", s] + args + ["-o", str(tmp_path / s)])
        assert r.exit_code == 0, r.output
        scores.append(json.loads(r.stdout.splitlines()[-1])["val_cnd"])
        assert json.loads((tmp_path / s / "train_config.json").read_text())["train"]["val_seed"] == 2023
    assert scores[0] == scores[1] and scores[0] > 0


def test_validating_on_a_training_shape_is_warned_about(tmp_path):
    from cmgpipe.models.cmgnet.data import shapes_in_both

    box = load_sources(["builtin:box"], points=[2000, 1000], noise_levels=(0.0,))
    scans = load_sources(["scan:builtin:box,sphere"], points=2000, noise_levels=(0.01,))
    assert shapes_in_both(box, scans) == ["box"] and shapes_in_both(box, clouds()[1]) == []
    assert "--val shapes also in --data" not in _tiny_train(tmp_path / "apart").stderr
    r = _tiny_train(tmp_path / "same", "--val", "builtin:box")
    assert r.exit_code == 0 and "--val shapes also in --data (box)" in r.stderr, r.output


def test_a_run_folders_own_state_is_not_taken_for_a_weights_entry(tmp_path):
    from cmgpipe.core.errors import InputError

    r = _tiny_train(tmp_path / "r")
    assert r.exit_code == 0, r.output
    for name in ("best.pt", "checkpoint.pt"):
        with pytest.raises(InputError, match=r"training run's own state.*--resume .* --export"):
            load_weights(tmp_path / "r" / name)


def test_a_noise_level_is_the_same_cloud_where_the_levels_before_it_are():
    full = {c.noise: c.points for c in load_sources(["builtin:sphere"], 2000, (0.0, 0.005, 0.01, 0.02))}
    head = {c.noise: c.points for c in load_sources(["builtin:sphere"], 2000, (0.005, 0.01))}
    assert np.array_equal(full[0.005], head[0.005]) and np.array_equal(full[0.01], head[0.01])
    alone = load_sources(["builtin:sphere"], 2000, (0.01,))[0].points
    assert not np.array_equal(alone, full[0.01])  # drawn first, not after σ = 0.005
    # the noise is σ × the diagonal: the unit sphere's radial scatter (diagonal 2√3, σ 0.01) about 0.035
    r = np.linalg.norm(alone, axis=1) - 1.0
    assert 0.02 < r.std() < 0.05
