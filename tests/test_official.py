"""The authors' own checkpoints: read safely, mapped onto our modules, and computing the authors' function
(``../shared/fixtures/cmgnet-official``: their outputs for 16 armadillo patches and their submodule outputs
for two)."""

import argparse
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from cmgpipe.core.errors import InputError
from cmgpipe.models.cmgnet import official
from cmgpipe.models.cmgnet.weights import load_weights
from tests.conftest import run_cli

FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "cmgnet-official"
ARMADILLO = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pcpnet" / "armadillo100k.xyz"
CKPT = FIXTURES / "official_checkpoint_format.pt"


@pytest.fixture(scope="module")
def ref():
    if not CKPT.exists():
        pytest.skip("../shared/fixtures/cmgnet-official is not present")
    return torch.load(FIXTURES / "official_outputs.pt", weights_only=True)


@pytest.fixture(scope="module")
def model(ref):
    return load_weights(CKPT)


def _run(m, patches, native=True, factorized=True):
    m.set_native(native).set_factorized(factorized)
    try:
        with torch.inference_mode():
            return m(patches)
    finally:
        m.set_native(True).set_factorized(True)


@pytest.mark.parametrize("native,factorized", [(True, True), (False, True), (False, False)])
def test_converted_model_reproduces_the_authors_outputs(model, ref, native, factorized):
    m, meta = model
    assert meta["preset"] == "official" and meta["num_params"] == 2_695_880 and meta["source"]["epoch"] == 899
    n, w, r = _run(m, ref["patches"], native, factorized)
    assert (n - ref["normal"]).abs().max() < 1e-4
    assert (w - ref["weights"].squeeze(1)).abs().max() < 1e-4
    assert (r - ref["trans"]).abs().max() < 1e-4


def test_submodule_outputs_match_at_the_same_points(model, ref):
    m, _ = model
    seen = {}
    hooks = [
        mod.register_forward_hook(lambda mod, i, o, name=name: seen.__setitem__(name, o))
        for name, mod in (
            ("encoder", m.encoder),
            ("qstn", m.encoder.qstn),
            ("pos", m.pff.pos),
            ("pff_out", m.pff.out),
            ("conv1", m.wnp.conv1),
            ("weight", m.wnp.weight),
            ("conv2", m.wnp.conv2),
            ("normal", m.wnp.normal),
        )
    ]
    try:
        _run(m, ref["patches"][:2], native=False, factorized=False)  # the literal form exposes every tensor
    finally:
        for h in hooks:
            h.remove()
    it = ref["intermediate"]
    code, rot, rotated = it["pointEncoder"]
    ours = {
        "code": (seen["encoder"][0].transpose(1, 2), code),
        "rotation": (seen["encoder"][1], rot),
        "rotated points": (seen["encoder"][2], rotated),
        "QSTN": (seen["qstn"], it["pointEncoder.stn"]),
        "position MLP": (seen["pos"], it["mlp_pos"]),
        "PFF before the max": (seen["pff_out"].reshape(-1, 16, 128).transpose(1, 2), it["featDecoder"]),
        "conv_1": (seen["conv1"].transpose(1, 2), it["conv_1"]),
        "conv_w": (seen["weight"].transpose(1, 2), it["conv_w"]),
        "conv_2": (seen["conv2"].transpose(1, 2), it["conv_2"]),
        "mlp_n": (seen["normal"], it["mlp_n"]),
    }
    for name, (a, b) in ours.items():
        assert a.shape == b.shape, name
        assert (a - b).abs().max() < 1e-4 * max(1.0, b.abs().max().item()), name


def _converted(mutate=None):
    with torch.serialization.safe_globals([argparse.Namespace]):
        ck = torch.load(CKPT, weights_only=True)
    m = official.CMGNet(official.official_config(vars(ck["args"])))
    sd = official.convert_state_dict(ck["state_dict"], m.state_dict())
    if mutate:
        mutate(sd)
    m.load_state_dict(sd)
    return m.eval()


@pytest.mark.parametrize("mutation", ["perturb", "swap_branches"])
def test_a_wrong_mapping_is_caught(ref, mutation, monkeypatch):
    if mutation == "perturb":
        m = _converted(lambda sd: sd["encoder.stages.1.local.linear.weight"].add_(1e-2))
    else:  # the k=16 and k=32 LFE branches' weights exchanged
        rules = [
            (
                p,
                (
                    lambda m, f=f: (
                        f(m)
                        .replace("lfe_small", "@")
                        .replace("lfe_large", "lfe_small")
                        .replace("@", "lfe_large")
                    )
                ),
            )
            if "encodeNet" in p
            else (p, f)
            for p, f in official.OFFICIAL_TO_OURS
        ]
        monkeypatch.setattr(official, "OFFICIAL_TO_OURS", rules)
        m = _converted()
    with torch.inference_mode():
        n, _, _ = m(ref["patches"])
    assert (n - ref["normal"]).abs().max() > 1e-3


def test_estimator_gives_the_authors_world_normals_on_armadillo(ref):
    if not ARMADILLO.exists():
        pytest.skip("the PCPNet armadillo cloud is not present")
    from cmgpipe.core.io import read_cloud
    from cmgpipe.models.cmgnet.estimator import CMGNetEstimator
    from cmgpipe.models.cmgnet.patches import PatchIndex, make_patches

    pts = read_cloud(ARMADILLO).points
    q = ref["query_index"].numpy()
    patches, u = make_patches(PatchIndex(pts), q, 700, frame="official")
    assert (patches - ref["patches"]).abs().max() < 1e-4  # their preprocessing, their frame
    world = (ref["normal"].unsqueeze(1) @ ref["trans"].transpose(1, 2) @ u.transpose(1, 2)).squeeze(1).numpy()
    n = CMGNetEstimator(weights=str(CKPT), device="cpu").estimate(pts, q)
    n, world = n.astype(np.float64), world.astype(np.float64)
    # the angle from sine and cosine: arccos of a float32 cosine cannot resolve angles below ~0.02°
    sin, cos = np.linalg.norm(np.cross(n, world), axis=1), np.abs((n * world).sum(1))
    assert np.degrees(np.arctan2(sin, cos)).max() < 0.01


def test_convert_weights_writes_an_entry_that_loads_with_weights_only(ref, tmp_path):
    r = run_cli(["convert-weights", str(CKPT), "-o", str(tmp_path / "off.pt")])
    assert r.exit_code == 0, r.output
    meta = json.loads((tmp_path / "off.json").read_text())
    assert meta["preset"] == "official" and meta["source"]["args"]["patch_size"] == 700
    assert meta["source"]["epoch"] == 899 and len(meta["source"]["sha256"]) == 64
    sd = torch.load(tmp_path / "off.pt", weights_only=True)  # plain: no Namespace any more
    assert len(sd) == 470
    m, meta2 = load_weights(tmp_path / "off.pt")
    with torch.inference_mode():
        n, _, _ = m(ref["patches"])
    assert (n - ref["normal"]).abs().max() < 1e-4 and meta2["config"]["frame"] == "official"


class _Evil:
    def __reduce__(self):
        return (os.system, (f"touch {_Evil.marker}",))


def _bad_checkpoints(tmp_path):
    with torch.serialization.safe_globals([argparse.Namespace]):
        ck = torch.load(CKPT, weights_only=True)
    out = {}
    shape = dict(ck, state_dict=dict(ck["state_dict"]))
    shape["state_dict"]["mlp_n.weight"] = torch.zeros(4, 128)
    torch.save(shape, out.setdefault("shape", tmp_path / "shape.pt"))
    missing = dict(ck, state_dict={k: v for k, v in ck["state_dict"].items() if k != "conv_w.bias"})
    torch.save(missing, out.setdefault("missing", tmp_path / "missing.pt"))
    _Evil.marker = tmp_path / "pwned"
    torch.save({"args": _Evil(), "state_dict": {}}, out.setdefault("evil", tmp_path / "evil.pt"))
    data = CKPT.read_bytes()
    (tmp_path / "truncated.pt").write_bytes(data[: len(data) // 2])
    out["truncated"] = tmp_path / "truncated.pt"
    return out


@pytest.mark.parametrize(
    "kind,needle",
    [
        ("shape", "has shape"),
        ("missing", "lacks 1 parameter"),
        ("evil", "pickled code"),
        ("truncated", "truncated or corrupt"),
    ],
)
def test_bad_checkpoints_are_one_line_errors_and_write_nothing(ref, tmp_path, kind, needle):
    path = _bad_checkpoints(tmp_path)[kind]
    with pytest.raises(InputError, match=needle):
        load_weights(path)
    r = run_cli(["convert-weights", str(path), "-o", str(tmp_path / "out" / "w.pt")])
    assert r.exit_code == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists() and not (tmp_path / "pwned").exists()
