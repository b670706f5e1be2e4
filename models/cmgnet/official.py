"""Checkpoints written by the authors' ``train.py`` (YingruiWoo/CMG-Net_Pytorch): read safely, mapped
onto this package's modules, run as the ``official`` configuration.

Their file is ``{'args': argparse.Namespace, 'state_dict': …, 'others': {'epoch': …}}``. It is read
with ``torch.load(weights_only=True)`` allowing exactly one class besides tensors, ``argparse.Namespace``;
a file that would run any other pickled code is refused. Their parameter names map one to one onto
ours (``OFFICIAL_TO_OURS``); 1×1 convolution kernels become linear weights. Every key must be present
with its shape; nothing extra is accepted.
"""

from __future__ import annotations

import argparse
import dataclasses
import pickle
import re
import zipfile
from pathlib import Path
from typing import Dict, Tuple

import torch

from cmgpipe.core.errors import InputError
from cmgpipe.models.cmgnet.config import OFFICIAL, CMGNetConfig
from cmgpipe.models.cmgnet.network import CMGNet, count_parameters

_STAGE_PARTS = {
    "conv_in": "global_conv",
    "conv_out": "fuse",
    "GraphConv.conv1": "phi_in",
    "GraphConv.conv2": "phi_res",
    "GraphConv.graph_conv": "local",
}
_DENSE_MLP = {"layer_first": 0, "layers_mid.0": 1, "layer_last": 2}
_BRANCH = {"1": "small", "2": "large"}
_LAYER = {"conv": "linear", "fc": "linear", "bn": "bn"}

# (their name pattern, ours); applied in order, first match wins
OFFICIAL_TO_OURS = [
    (
        r"pointEncoder\.stn\.conv([123])\.(weight|bias)",
        lambda m: f"encoder.qstn.point_mlp.{int(m[1]) - 1}.linear.{m[2]}",
    ),
    (r"pointEncoder\.stn\.bn([123])\.(.+)", lambda m: f"encoder.qstn.point_mlp.{int(m[1]) - 1}.bn.{m[2]}"),
    (
        r"pointEncoder\.stn\.fc([12])\.(weight|bias)",
        lambda m: f"encoder.qstn.fc.{int(m[1]) - 1}.linear.{m[2]}",
    ),
    (r"pointEncoder\.stn\.bn([45])\.(.+)", lambda m: f"encoder.qstn.fc.{int(m[1]) - 4}.bn.{m[2]}"),
    (r"pointEncoder\.stn\.fc3\.(weight|bias)", lambda m: f"encoder.qstn.out.{m[1]}"),
    (
        r"pointEncoder\.encodeNet([12])\.trans\.(\d)\.(linear|bn)\.(.+)",
        lambda m: f"encoder.lfe_{'small' if m[1] == '1' else 'large'}.blocks.{m[2]}.transition.{m[3]}.{m[4]}",
    ),
    (
        r"pointEncoder\.encodeNet([12])\.convs\.(\d)\.(layer_first|layers_mid\.0|layer_last)\.(linear|bn)\.(.+)",
        lambda m: f"encoder.lfe_{_BRANCH[m[1]]}.blocks.{m[2]}.mlp.{_DENSE_MLP[m[3]]}.{m[4]}.{m[5]}",
    ),
    (r"pointEncoder\.att_layer\.excitation\.0\.weight", lambda m: "encoder.aff.squeeze.weight"),
    (r"pointEncoder\.att_layer\.excitation\.2\.weight", lambda m: "encoder.aff.excite.weight"),
    (
        r"pointEncoder\.conv_([12])\.(conv|bn)\.(.+)",
        lambda m: f"encoder.phi3.{int(m[1]) - 1}.{'linear' if m[2] == 'conv' else 'bn'}.{m[3]}",
    ),
    (
        r"pointEncoder\.shift_([1-4])\.(conv_in|conv_out|GraphConv\.conv1|GraphConv\.conv2|GraphConv\.graph_conv)"
        r"\.(conv|bn)\.(.+)",
        lambda m: f"encoder.stages.{int(m[1]) - 1}.{_STAGE_PARTS[m[2]]}.{_LAYER[m[3]]}.{m[4]}",
    ),
    (
        r"pointEncoder\.shift_([1-4])\.fc\.(fc|bn)\.(.+)",
        lambda m: f"encoder.stages.{int(m[1]) - 1}.global_fc.{'linear' if m[2] == 'fc' else 'bn'}.{m[3]}",
    ),
    (
        r"pointEncoder\.conv_3\.(conv|bn)\.(.+)",
        lambda m: f"encoder.head_res.{'linear' if m[1] == 'conv' else 'bn'}.{m[2]}",
    ),
    (
        r"pointEncoder\.conv_4\.(conv|bn)\.(.+)",
        lambda m: f"encoder.head_code.{'linear' if m[1] == 'conv' else 'bn'}.{m[2]}",
    ),
    (r"featDecoder\.conv_p\.(.+)", lambda m: f"pff.inp.{m[1]}"),
    (r"featDecoder\.blocks\.(\d)\.mlp_([12])\.0\.(.+)", lambda m: f"pff.blocks.{m[1]}.bn{m[2]}.{m[3]}"),
    (r"featDecoder\.blocks\.(\d)\.mlp_([12])\.2\.(.+)", lambda m: f"pff.blocks.{m[1]}.fc{m[2]}.{m[3]}"),
    (r"featDecoder\.blocks\.(\d)\.fc_c\.(.+)", lambda m: f"pff.blocks.{m[1]}.cond.{m[2]}"),
    (r"featDecoder\.mlp_out\.0\.(.+)", lambda m: f"pff.out_bn.{m[1]}"),
    (r"featDecoder\.mlp_out\.2\.(.+)", lambda m: f"pff.out.{m[1]}"),
    (r"mlp_pos\.([02])\.(.+)", lambda m: f"pff.pos.{m[1]}.{m[2]}"),
    (
        r"conv_([12])\.(conv|bn)\.(.+)",
        lambda m: f"wnp.conv{m[1]}.{'linear' if m[2] == 'conv' else 'bn'}.{m[3]}",
    ),
    (r"conv_w\.(.+)", lambda m: f"wnp.weight.{m[1]}"),
    (r"mlp_n\.(.+)", lambda m: f"wnp.normal.{m[1]}"),
]


def our_name(theirs: str) -> str:
    """Our parameter name for one of theirs; InputError for a name their network does not have."""
    for pattern, name in OFFICIAL_TO_OURS:
        m = re.fullmatch(pattern, theirs)
        if m:
            return name(m)
    raise InputError(f"unexpected parameter {theirs!r} (not in the authors' CMG-Net)")


def read_checkpoint(path) -> dict:
    """The dict in ``path`` (``torch.load`` with ``weights_only=True``, ``argparse.Namespace`` allowed).

    One-line InputErrors for a missing, truncated or corrupt file and for a pickle that would run code."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: weights file not found")
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else "unpickling failed"
        reason = (
            "it would run pickled code, which is refused"
            if "weights_only" in str(e) or "global" in str(e).lower()
            else first
        )
        raise InputError(f"{path}: cannot load this checkpoint safely: {reason}") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, ValueError, OSError, AttributeError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(f"{path}: not a readable PyTorch checkpoint (truncated or corrupt? {msg})") from None
    return obj


def is_official(obj) -> bool:
    """Whether a loaded checkpoint has the structure the authors' ``train.py`` writes."""
    return isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict) and "args" in obj


def official_config(args: dict) -> CMGNetConfig:
    """The ``official`` configuration with the run's own sizes (patch size, neighbour counts)."""
    try:
        cfg = dataclasses.replace(
            OFFICIAL,
            patch_size=int(args.get("patch_size", OFFICIAL.patch_size)),
            knn_small=int(args.get("knn_l1", OFFICIAL.knn_small)),
            knn_large=int(args.get("knn_l2", OFFICIAL.knn_large)),
            hier_k=(int(args.get("knn_h1", 32)),) * 2 + (int(args.get("knn_h2", 16)),) * 2,
            decoder_k=int(args.get("knn_d", OFFICIAL.decoder_k)),
        )
    except (TypeError, ValueError) as e:
        raise InputError(f"the checkpoint's args do not describe a CMG-Net ({e})") from None
    if cfg.patch_size < OFFICIAL.qstn_pool:
        raise InputError(
            f"patch_size {cfg.patch_size}: the authors' QSTN needs at least {OFFICIAL.qstn_pool} points"
        )
    return cfg.validate()


def convert_state_dict(
    theirs: Dict[str, torch.Tensor], ours: Dict[str, torch.Tensor]
) -> Dict[str, torch.Tensor]:
    """Their state_dict → ours, checked against ``ours`` (the target model's state_dict): every key
    mapped, present once, with the right number of elements (kernels (O, I, 1[, 1]) become (O, I))."""
    out = {}
    for name, tensor in theirs.items():
        if not isinstance(tensor, torch.Tensor):
            raise InputError(f"parameter {name!r} is not a tensor")
        mine = our_name(name)
        if mine not in ours:
            raise InputError(f"parameter {name!r} maps to {mine!r}, which this configuration does not have")
        want = ours[mine].shape
        if tensor.numel() != ours[mine].numel() or (tensor.dim() > 0 and tensor.shape[:1] != want[:1]):
            raise InputError(f"parameter {name!r} has shape {tuple(tensor.shape)}, expected {tuple(want)}")
        out[mine] = tensor.reshape(want).to(ours[mine].dtype)
    missing = sorted(set(ours) - set(out))
    if missing:
        raise InputError(
            f"the checkpoint lacks {len(missing)} parameter(s) of the authors' network, e.g. {missing[0]!r}"
        )
    return out


def load_official(obj: dict, path, digest: str) -> Tuple[CMGNet, dict]:
    """(model in eval mode, metadata) from a loaded authors' checkpoint ``obj`` (read from ``path``,
    sha256 ``digest``). The metadata records the source file's sha256, its ``args``, its epoch and
    the preset, as ``convert-weights`` writes them."""
    if not is_official(obj):
        raise InputError(
            f"{path}: neither a cmgpipe weights entry (no .json beside it) nor a checkpoint of the "
            f"authors' train.py (a dict with 'args' and 'state_dict')"
        )
    args = vars(obj["args"]) if isinstance(obj["args"], argparse.Namespace) else dict(obj["args"] or {})
    cfg = official_config(args)
    model = CMGNet(cfg)
    model.load_state_dict(convert_state_dict(obj["state_dict"], model.state_dict()))
    args = {k: v for k, v in args.items() if isinstance(v, (str, int, float, bool, type(None)))}
    epoch = (obj.get("others") or {}).get("epoch") if isinstance(obj.get("others"), dict) else None
    meta = {
        "preset": "official",
        "config": cfg.to_dict(),
        "patch_size": cfg.patch_size,
        "num_params": count_parameters(model),
        "source": {
            "format": "CMG-Net_Pytorch train.py checkpoint",
            "file": Path(path).name,
            "sha256": digest,
            "args": args,
            "epoch": epoch,
        },
    }
    return model.eval(), meta
