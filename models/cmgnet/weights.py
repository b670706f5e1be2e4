"""Weights entries: a ``state_dict`` file plus JSON metadata (torchvision-style).

``NAME.pt`` holds the state_dict (loaded with ``weights_only=True``); ``NAME.json`` holds the
preset, the full config, patch size, training data and recipe, metrics, num_params and the
sha256 of the ``.pt`` file. A mismatch between metadata and the built model is a clear error.
"""

from __future__ import annotations

import json
import pickle
from collections import OrderedDict
from pathlib import Path
from typing import Dict, Optional, Tuple

import torch

from cmgpipe.core.errors import InputError
from cmgpipe.core.io import atomic_path, file_sha256, write_text
from cmgpipe.models.cmgnet import official
from cmgpipe.models.cmgnet.config import CMGNetConfig
from cmgpipe.models.cmgnet.network import CMGNet, count_parameters

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
RUN_CONFIG = "train_config.json"  # the file that marks a training run folder (``cmgpipe train -o``)


sha256 = file_sha256  # the weights' digest (a module name, so tests can count the calls)


def shipped_weights(preset: str) -> Optional[Path]:
    """Path of the weights shipped in the package for ``preset``, or None."""
    p = WEIGHTS_DIR / f"cmgnet_{preset}.pt"
    return p if p.exists() else None


def default_views(meta: dict) -> int:
    """Test-time views an entry's metadata asks for (``inference.views``; 1 when it names none)."""
    return int(meta.get("inference", {}).get("views", 1))


def default_refine_deg(meta: dict) -> Optional[float]:
    """Adaptive-views threshold an entry's metadata asks for (``inference.refine_deg``; None: all
    views on every point)."""
    v = meta.get("inference", {}).get("refine_deg")
    return None if v is None else float(v)


def default_sparse(meta: dict) -> dict:
    """Sparse inference an entry's metadata asks for (``inference.sparse``: ``min_points``, ``stride``,
    ``refine_deg``, ``refine_rel``, ``refine_max``, chosen on validation shapes); {} when it names none
    (the network on every point)."""
    return dict(meta.get("inference", {}).get("sparse", {}))


def default_support_plane(meta: dict) -> Optional[float]:
    """Noise ratio from which sparse inference's points to refine take their patch support's PCA normal
    instead of the network's (``inference.support_plane.min_noise_ratio``, chosen on validation shapes;
    ``sparse.predict_sparse``'s ``plane``); None when the entry names none (the network refines them)."""
    v = meta.get("inference", {}).get("support_plane", {}).get("min_noise_ratio")
    return None if v is None else float(v)


def default_seed_pick(meta: dict) -> Optional[Tuple[int, float]]:
    """(k, gain) by which sparse inference's points to refine take a seed's normal instead of the network's
    pass (``inference.seed_pick``, chosen on validation shapes; ``sparse.pick_seed_normals``); None when
    the entry names none (the network refines them)."""
    v = meta.get("inference", {}).get("seed_pick")
    return None if not v else (int(v["k"]), float(v["gain"]))


def default_support(meta: dict) -> dict:
    """Density-aware patch support an entry's metadata asks for (``inference.support``:
    ``noise_ratio_ref``, ``max_scale``, ``min_scale``, chosen on validation shapes); {} when it names none
    (patches always from every point)."""
    return dict(meta.get("inference", {}).get("support", {}))


def default_geodesic(meta: dict) -> int:
    """Degree of the neighbour graph geodesic patches follow (``inference.geodesic``, chosen on
    validation shapes); 0 when the entry names none (Euclidean patches)."""
    return int(meta.get("inference", {}).get("geodesic", {}).get("degree", 0))


FILTER_KEYS = ("k", "angle_deg", "iterations", "skip_below")


def default_normal_filter(meta: dict) -> dict:
    """Bilateral normal filter after the network an entry's metadata asks for (``inference.normal_filter``:
    ``k``, ``angle_deg``, ``iterations``, ``skip_below``, chosen on validation shapes, and optionally
    ``tiers``: stronger settings for noisier clouds, each with its own ``skip_below``, in ascending order of
    it); {} when it names none (no filter)."""
    d = dict(meta.get("inference", {}).get("normal_filter", {}))
    out = {key: d[key] for key in FILTER_KEYS if key in d}
    tiers = [{key: t[key] for key in FILTER_KEYS if key in t} for t in d.get("tiers", [])]
    if tiers:
        out["tiers"] = sorted(tiers, key=lambda t: t.get("skip_below", 0.0))
    return out


def reached_normal_filter(d: dict, ratio: float) -> dict:
    """The settings (``k``, ``angle_deg``, ``iterations``) that a cloud of noise ``ratio`` gets from the
    filter ``d`` (``default_normal_filter``'s form): the strongest of its ``tiers`` whose ``skip_below``
    the ratio reaches, else ``d`` itself where the ratio reaches its ``skip_below``; {}: none."""
    out = d if ratio >= d.get("skip_below", 0.0) else {}
    for tier in d.get("tiers", []):  # ascending gates: the last reached is the strongest
        if ratio >= tier.get("skip_below", 0.0):
            out = tier
    return {key: v for key, v in out.items() if key not in ("skip_below", "tiers")}


def save_weights(path, model: CMGNet, preset: str, meta: Optional[dict] = None, half: bool = False) -> dict:
    """Write ``path`` (.pt state_dict; fp16 floats when ``half``) and its ``.json`` metadata; returns
    the metadata."""
    path = Path(path).with_suffix(".pt")
    sd = {
        k: (v.half() if half and v.is_floating_point() else v).detach().cpu().clone()
        for k, v in model.state_dict().items()
    }
    with atomic_path(path) as tmp:
        torch.save(sd, tmp)
    info = {
        "preset": preset,
        "config": model.cfg.to_dict(),
        "patch_size": model.cfg.patch_size,
        "num_params": count_parameters(model),
        "storage": "float16" if half else "float32",
        **(meta or {}),
        "sha256": sha256(path),
    }
    write_text(path.with_suffix(".json"), json.dumps(info, indent=2))
    return info


def load_weights(path, device: str = "cpu", digest: Optional[str] = None) -> Tuple[CMGNet, dict]:
    """Build the model described by ``path``'s metadata and load its state_dict (eval mode, float32).

    ``path`` is a weights entry (``.pt`` with its ``.json``), or a checkpoint of the authors' ``train.py``
    (recognised by its structure; see ``official.py``). ``digest``: the file's sha256 when the caller
    has it already."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: weights file not found")
    meta_path = path.with_suffix(".json")
    if not meta_path.exists():
        obj = official.read_checkpoint(path)
        if not official.is_official(obj):
            if (path.parent / RUN_CONFIG).exists():  # a state kept inside a training run folder
                raise InputError(
                    f"{path}: a training run's own state, not a weights entry; export one with "
                    f"cmgpipe train --resume {path.parent} --select best|last --export ENTRY.pt"
                )
            raise InputError(
                f"{path}: missing metadata file {meta_path.name}, and not a checkpoint of the "
                f"authors' train.py either"
            )
        model, meta = official.load_official(obj, path, digest or sha256(path))
        return model.to(device).eval(), meta
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"{meta_path}: invalid JSON ({e.msg})") from None
    if meta.get("sha256") and meta["sha256"] != (digest or sha256(path)):
        raise InputError(f"{path}: sha256 does not match its metadata (corrupt or replaced file)")
    cfg = CMGNetConfig.from_dict(meta.get("config", {}))
    model = CMGNet(cfg)
    if meta.get("num_params") not in (None, count_parameters(model)):
        raise InputError(
            f"{path}: metadata says {meta['num_params']} parameters, the config builds "
            f"{count_parameters(model)}"
        )
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in sd.items()})
    except (RuntimeError, KeyError, EOFError, ValueError, pickle.UnpicklingError, AttributeError) as e:
        raise InputError(
            f"{path}: state_dict does not match the {meta.get('preset', '?')} model "
            f"({str(e).splitlines()[0]})"
        ) from None
    return model.to(device).eval(), meta


class ModelCache:
    """Loaded models keyed by (resolved path, sha256, device), least recently used dropped past
    ``maxsize``. A file's sha256 is remembered by (path, size, mtime), so a repeated load neither
    re-reads nor re-hashes it; a changed file is hashed and loaded again. Cached models are shared:
    treat them as read-only."""

    def __init__(self, maxsize: int = 4):
        self.maxsize = maxsize
        self._digests: Dict[tuple, str] = {}
        self._models: "OrderedDict[tuple, Tuple[CMGNet, dict]]" = OrderedDict()

    def digest(self, path: Path) -> str:
        st = path.stat()
        key = (str(path), st.st_size, st.st_mtime_ns)
        if key not in self._digests:
            self._digests[key] = sha256(path)
        return self._digests[key]

    def load(self, path, device: str = "cpu") -> Tuple[CMGNet, dict]:
        path = Path(path).resolve()
        if not path.exists():
            raise InputError(f"{path}: weights file not found")
        key = (str(path), self.digest(path), str(device))
        if key in self._models:
            self._models.move_to_end(key)
            return self._models[key]
        entry = load_weights(path, device, digest=key[1])
        self._models[key] = entry
        while len(self._models) > self.maxsize:
            self._models.popitem(last=False)
        return entry


MODELS = ModelCache()
