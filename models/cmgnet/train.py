"""CMG-Net training: the spec's loss, Adam and warm-up + cosine schedule, validation CND each epoch,
CSV log, checkpoints every few minutes, exact resume, export to a weights entry."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import logging
import math
import pickle
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import List, Optional

import numpy as np
import torch

from cmgpipe.core.errors import ConfigError
from cmgpipe.core.io import atomic_path
from cmgpipe.geometry.metrics import rms, unoriented_angles_deg
from cmgpipe.models.cmgnet.config import CMGNetConfig, get_preset
from cmgpipe.models.cmgnet.data import PatchSampler, TrainingCloud
from cmgpipe.models.cmgnet.inference import predict_cloud, resolve_device
from cmgpipe.models.cmgnet.loss import cmgnet_loss
from cmgpipe.models.cmgnet.network import CMGNet, with_patch_support
from cmgpipe.models.cmgnet.weights import RUN_CONFIG, load_weights, save_weights, sha256

log = logging.getLogger(__name__)
CHECKPOINT, BEST, LOG = "checkpoint.pt", "best.pt", "log.csv"  # a run folder's files
RUN_FILES = (RUN_CONFIG, CHECKPOINT, BEST, LOG)
INHERITED = ("inference", "inference_patch_support")  # init-entry metadata a fine-tune's export keeps
BN_DRAW = 1_000_000  # the patch draw precise BatchNorm reads: beyond every epoch's draw
AVERAGE_BN_BATCHES = 200  # BatchNorm batches a weight average's export reads unless told otherwise


def lr_factor(epoch: int, epochs: int) -> float:
    """The official schedule scaled to ``epochs`` (900 in the paper): linear warm-up over the
    first 1/9 (1 % → 100 %), cosine over the next 7/9, floor 0.2 % (spec §8). ``epoch`` from 0."""
    warm = max(1, round(epochs * 100 / 900))
    cos_len = max(1, round(epochs * 700 / 900))
    if epoch < warm:
        return 0.01 + 0.99 * epoch / warm
    f = 0.5 * (1 + math.cos(math.pi * (epoch - warm) / cos_len)) if epoch - warm <= cos_len else 0.0
    return max(f, 0.002)


@dataclass
class TrainConfig:
    preset: str = "fast"
    epochs: int = 20
    iters_per_epoch: int = 200
    batch_size: int = 64
    lr: float = 5e-4
    target: str = "cnd"
    seed: int = 2022
    device: str = "auto"
    checkpoint_minutes: float = 5.0
    val_queries: int = 400
    threads: int = 0  # recorded with the recipe; the ``train`` command applies it
    data: List[str] = field(default_factory=list)
    val_data: List[str] = field(default_factory=list)
    model_config: Optional[dict] = None  # overrides the preset's sizes (e.g. tiny models in tests)
    init: Optional[str] = None  # weights entry to start from (fine-tuning); recorded with its sha256
    phase_jitter: bool = False  # each batch's strided patch ranks at a random phase (the test-time views)
    geodesic: int = 0  # patches on the query's own sheet along this neighbour graph (inference's --geodesic)
    precision: str = "fp32"  # bf16: the forward under CPU/CUDA bf16 autocast (weights, loss and Adam in fp32)
    average_from: int = -1  # ≥ 0: keep the equal average of the weights after each epoch from this one (SWA)
    val_seed: Optional[int] = None  # validation queries (and `cmgpipe train`'s clouds); None: the seed
    init_average: List[str] = field(default_factory=list)  # entries averaged with ``init`` (a weight soup)


def precise_bn(model: torch.nn.Module, batches) -> int:
    """Replace every BatchNorm's running statistics by their plain average over ``batches`` (an iterable
    of model inputs, e.g. (B, N, 3) patches), computed with the model's current weights in training
    mode without gradients: the population statistics eval mode assumes, instead of the momentum
    average of the last training steps. Returns how many batches were read; the model's mode and
    each layer's momentum are restored."""
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    momenta, mode, n = [m.momentum for m in bns], model.training, 0
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average: every batch counts the same
    model.train()
    try:
        with torch.no_grad():
            for x in batches:
                model(x)
                n += 1
    finally:
        for m, mom in zip(bns, momenta):
            m.momentum = mom
        model.train(mode)
    return n


class Trainer:
    """Owns the model, optimiser, sampler and run folder; ``fit()`` runs or resumes to the end.

    Torch's global random state is left alone: the model is initialised from ``cfg.seed`` and the
    training loop draws from the Trainer's own torch random state (saved in checkpoints), each inside
    ``torch.random.fork_rng``. Nothing is written before ``fit()`` or ``save()``."""

    def __init__(self, cfg: TrainConfig, train: List[TrainingCloud], val: List[TrainingCloud], run_dir: Path):
        if cfg.precision not in ("fp32", "bf16"):
            raise ConfigError(f"train: precision must be fp32 or bf16, got {cfg.precision!r}")
        self.cfg, self.train_clouds, self.val_clouds, self.run_dir = cfg, train, val, Path(run_dir)
        for c in train + val:
            c.geodesic = cfg.geodesic
        self.device = resolve_device(cfg.device)
        mcfg = CMGNetConfig.from_dict(cfg.model_config) if cfg.model_config else get_preset(cfg.preset)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            self.model = CMGNet(mcfg).to(self.device)
            self.torch_rng = torch.get_rng_state()
        self.ckpt = self.run_dir / CHECKPOINT
        # a resumed run takes its weights and its record of the init entry from the checkpoint
        self.init_meta = self._load_init(cfg.init) if cfg.init and not self.ckpt.exists() else None
        if cfg.init_average and not cfg.init:
            raise ConfigError("train: averaging entries into the start (--init-average) needs --init")
        self.ranks = self.model.cfg.patch_ranks()
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        self.sampler = PatchSampler(train, cfg.batch_size, cfg.iters_per_epoch, cfg.seed)
        self.epoch, self.step_in_epoch, self.samples_seen = 0, 0, 0
        self.best_val, self.history = float("inf"), []
        self.average = self._make_average()
        self._val_sets = self._make_val_sets()
        if self.init_meta and cfg.init_average:
            self._average_init(cfg.init_average)

    def _load_init(self, path: str) -> dict:
        """Start from a weights entry (same architecture; ``patch_support`` may differ, it changes no
        weight). Returns what the export records: path, sha256, and the entry's own training summary."""
        model, meta = self._load_same_architecture(path)
        self.model.load_state_dict(model.state_dict())
        digest = sha256(Path(path))
        log.info("initialised from %s (sha256 %s)", path, digest[:12])
        t = meta.get("training", {})
        return {
            "path": str(path),
            "sha256": digest,
            "samples_seen": t.get("samples_seen"),
            "samples_seen_total": t.get("samples_seen_total", t.get("samples_seen")),
            "command": t.get("command"),
            "recipe": t.get("recipe"),
            "init": t.get("init"),
            # what the export carries over: inference settings chosen for these weights' architecture
            "inherit": {
                "patch_support": model.cfg.patch_support,
                **{k: meta[k] for k in INHERITED if k in meta},
            },
        }

    def _load_same_architecture(self, path: str):
        """``load_weights(path)``; a one-line error unless its config is this run's (patch_support aside)."""
        model, meta = load_weights(path)
        if dataclasses.replace(model.cfg, patch_support=self.model.cfg.patch_support) != self.model.cfg:
            raise ConfigError(f"{path}: its {meta.get('preset', '?')} config differs from this run's model")
        return model, meta

    def _average_init(self, paths: List[str]):
        """Replace the init weights by the equal average of the init entry's and ``paths``' parameters and
        BatchNorm statistics (a uniform weight soup of fine-tunes of one lineage), then recompute the
        BatchNorm statistics for the averaged weights. Recorded in ``init.averaged_with``, ``averaged_bn``."""
        states, records = [self.model.state_dict()], []
        for path in paths:
            model, meta = self._load_same_architecture(path)
            states.append(model.state_dict())
            t = meta.get("training", {})
            total = t.get("samples_seen_total", t.get("samples_seen"))
            records.append({"path": str(path), "sha256": sha256(Path(path)), "samples_seen_total": total})
        mean = {
            k: torch.stack([s[k].detach().float().cpu() for s in states]).mean(0).to(v.dtype)
            if v.is_floating_point()
            else v
            for k, v in states[0].items()
        }
        self.model.load_state_dict(mean)
        totals = [self.init_meta.get("samples_seen_total") or 0] + [
            r["samples_seen_total"] or 0 for r in records
        ]
        self.init_meta["averaged_with"] = records
        self.init_meta["samples_seen_total"] = max(totals)  # one lineage: the longest holds the others
        log.info("initialised from the average of %s and %d more entries", self.cfg.init, len(paths))
        self.init_meta["averaged_bn"] = self.recompute_bn(AVERAGE_BN_BATCHES)

    def _make_average(self):
        """The weight average (``torch.optim.swa_utils.AveragedModel``, parameters only: BatchNorm statistics
        are recomputed for it at export) when ``average_from`` ≥ 0, else None."""
        if self.cfg.average_from < 0:
            return None
        from torch.optim.swa_utils import AveragedModel

        return AveragedModel(self.model, use_buffers=False)

    # --- state ---
    def state_dict(self) -> dict:
        return {
            **({"average": self.average.state_dict()} if self.average is not None else {}),
            "model": self.model.state_dict(),
            "opt": self.opt.state_dict(),
            "epoch": self.epoch,
            "step_in_epoch": self.step_in_epoch,
            "samples_seen": self.samples_seen,
            "best_val": self.best_val,
            "history": json.dumps(self.history),
            "train_config": json.dumps(asdict(self.cfg)),
            "torch_rng": self.torch_rng,
            "init_meta": json.dumps(self.init_meta),
        }

    def _checkpoint(self):
        """Save the run with the loop's torch random state (inside ``fit``'s forked RNG)."""
        self.torch_rng = torch.get_rng_state()
        self.save()

    def save(self):
        with atomic_path(self.ckpt) as tmp:
            torch.save(self.state_dict(), tmp)
        log.info("checkpoint: epoch %d step %d", self.epoch, self.step_in_epoch)

    def resume(self) -> bool:
        if not self.ckpt.exists():
            return False
        try:
            s = torch.load(self.ckpt, map_location=self.device, weights_only=True)
        except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as e:
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ConfigError(f"{self.ckpt}: cannot resume from this checkpoint ({msg[:120]})") from None
        self.model.load_state_dict(s["model"])
        self.opt.load_state_dict(s["opt"])
        if self.average is not None and "average" in s:
            self.average.load_state_dict(s["average"])
        self.epoch, self.step_in_epoch = int(s["epoch"]), int(s["step_in_epoch"])
        self.samples_seen, self.best_val = int(s["samples_seen"]), float(s["best_val"])
        self.history = json.loads(s["history"])
        self.init_meta = json.loads(s.get("init_meta", "null"))
        self.torch_rng = s["torch_rng"]
        log.info("resumed at epoch %d step %d", self.epoch, self.step_in_epoch)
        return True

    # --- validation ---
    def _make_val_sets(self):
        out, seed = [], self.cfg.seed if self.cfg.val_seed is None else self.cfg.val_seed
        for i, c in enumerate(self.val_clouds):
            rng = np.random.default_rng([seed, 7, i])
            q = rng.choice(len(c.points), size=min(self.cfg.val_queries, len(c.points)), replace=False)
            out.append((c, q))
        return out

    def validate(self) -> dict:
        """RMS unoriented angle to the CND targets (degrees): ``val_cnd@S`` per noise level of sampled
        clouds, ``val_cnd_scan@S`` of simulated scans (``scan:`` sources), with ``_COUNT`` before ``@``
        per sampling density when the validation clouds come at several; ``val_cnd`` the mean of those."""
        if not self._val_sets:
            return {}
        model = self._val_model()
        per = {}
        for c, q in self._val_sets:
            n = predict_cloud(model, c.points, q, batch_size=128, progress=False, index=c.index)
            kind = ("_scan" if c.name.startswith("scan:") else "") + (f"_{c.density}" if c.density else "")
            per.setdefault((kind, c.noise), []).append(rms(unoriented_angles_deg(n, c.cnd[q])))
        self.model.train()
        res = {f"val_cnd{kind}@{s:g}": float(np.mean(v)) for (kind, s), v in sorted(per.items())}
        res["val_cnd"] = float(np.mean(list(res.values())))
        return res

    def _val_model(self) -> CMGNet:
        """The model as validation runs it: a fine-tune validates at the init entry's inference
        ``patch_support`` (what the exported entry will run at), other runs at the training support."""
        support = ((self.init_meta or {}).get("inherit") or {}).get("patch_support")
        return self.model if support is None else with_patch_support(self.model, support)

    def _validate_init(self):
        """Before a fine-tune's first step: the init entry's validation, as epoch -1 and as the best so far,
        so that the export keeps the init weights unless an epoch validates better."""
        val = self.validate()
        if not val:
            return
        self.history.append({"epoch": -1, "samples_seen": 0, **val})
        self.best_val = val["val_cnd"]
        torch.save(self.model.state_dict(), self.run_dir / BEST)
        log.info("init entry: %s", val)

    def _batch_ranks(self) -> np.ndarray:
        """This step's patch ranks: the trained patch, or with ``phase_jitter`` a phase drawn from
        (seed, epoch, step), so a resumed run draws the same phases."""
        if not self.cfg.phase_jitter:
            return self.ranks
        rng = np.random.default_rng([self.cfg.seed, 11, self.epoch, self.step_in_epoch])
        return self.model.cfg.patch_ranks(float(rng.random()))

    # --- loop ---
    def fit(self, progress: bool = True, stop_after: Optional[float] = None) -> dict:
        """Train to ``cfg.epochs`` from where the run stands (checkpointing as it goes) → last validation.
        ``stop_after``: seconds; the first step that ends later checkpoints and stops the call (a chunk of
        a run on a lent machine; ``resume`` then ``fit`` continues bit for bit) → ``{"stopped": {"epoch":
        E, "step": S}}``."""
        with torch.random.fork_rng(devices=[]):
            torch.set_rng_state(self.torch_rng)
            return self._fit(progress, stop_after)

    def _autocast(self):
        """bf16 autocast for the forward when ``precision`` is bf16 (the network keeps distances, kNN and
        its narrow edge layers in fp32, as in bf16 inference), else nothing."""
        if self.cfg.precision == "bf16":
            return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _fit(self, progress: bool, stop_after: Optional[float] = None) -> dict:
        from tqdm.auto import tqdm

        cfg = self.cfg
        started = time.perf_counter()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        csv_path = self.run_dir / LOG
        fields = ["epoch", "step", "lr", "loss", "normal", "weight", "ortho", "zdir", "samples_per_s"]
        new_csv = not csv_path.exists() or csv_path.stat().st_size == 0  # a kill can leave it empty
        fh = open(csv_path, "a", newline="")
        writer = csv.DictWriter(fh, fieldnames=fields + ["val_cnd"], extrasaction="ignore")
        if new_csv:
            writer.writeheader()
            fh.flush()
        last_ckpt = time.time()
        total_steps = cfg.epochs * cfg.iters_per_epoch
        bar = tqdm(
            total=total_steps,
            initial=self.epoch * cfg.iters_per_epoch + self.step_in_epoch,
            disable=not progress,
            unit="it",
            desc="train",
        )
        if self.init_meta and not self.history and self.epoch == 0 and self.step_in_epoch == 0:
            self._validate_init()
        self.model.train()
        while self.epoch < cfg.epochs:
            for g in self.opt.param_groups:
                g["lr"] = cfg.lr * lr_factor(self.epoch, cfg.epochs)
            draw = self.sampler.epoch_draw(self.epoch)
            n_steps = len(draw) // cfg.batch_size
            while self.step_in_epoch < n_steps:
                t0 = time.perf_counter()
                sl = draw[self.step_in_epoch * cfg.batch_size : (self.step_in_epoch + 1) * cfg.batch_size]
                p, t, _ = self.sampler.patches(sl, self._batch_ranks(), cfg.target)
                p, t = p.to(self.device), t.to(self.device)
                with self._autocast():
                    n, w, r = self.model(p)
                terms = cmgnet_loss(n.float(), w.float(), r.float(), t, p)
                self.opt.zero_grad(set_to_none=True)
                terms["total"].backward()
                self.opt.step()
                self.step_in_epoch += 1
                self.samples_seen += len(sl)
                sps = len(sl) / (time.perf_counter() - t0)
                row = {
                    "epoch": self.epoch,
                    "step": self.step_in_epoch,
                    "lr": self.opt.param_groups[0]["lr"],
                    "loss": float(terms["total"].detach()),
                    "samples_per_s": sps,
                    **{k: float(v.detach()) for k, v in terms.items() if k != "total"},
                }
                if self.step_in_epoch % 10 == 0:
                    writer.writerow(row)
                    fh.flush()
                bar.set_postfix(loss=f"{row['loss']:.4f}", sps=f"{sps:.1f}")
                bar.update(1)
                if time.time() - last_ckpt > cfg.checkpoint_minutes * 60:
                    self._checkpoint()
                    last_ckpt = time.time()
                if stop_after is not None and time.perf_counter() - started > stop_after:
                    self._checkpoint()
                    bar.close()
                    fh.close()
                    return {"stopped": {"epoch": self.epoch, "step": self.step_in_epoch}}
            if self.average is not None and self.epoch >= cfg.average_from:
                self.average.update_parameters(self.model)
            val = self.validate()
            self.history.append({"epoch": self.epoch, "samples_seen": self.samples_seen, **val})
            writer.writerow({"epoch": self.epoch, "step": self.step_in_epoch, "val_cnd": val.get("val_cnd")})
            fh.flush()
            log.info("epoch %d: %s", self.epoch, val)
            if val and val["val_cnd"] < self.best_val:
                self.best_val = val["val_cnd"]
                torch.save(self.model.state_dict(), self.run_dir / BEST)
            self.epoch += 1
            self.step_in_epoch = 0
            self._checkpoint()
            last_ckpt = time.time()
        bar.close()
        fh.close()
        return self.history[-1] if self.history else {}

    def export(
        self,
        path: Path,
        meta: Optional[dict] = None,
        use_best: bool = True,
        half: bool = False,
        command: Optional[str] = None,
        bn_batches: int = 0,
        average: bool = False,
    ) -> dict:
        """Write a weights entry (best validation state by default) with its training record
        (``command``: the command line that started the run, when known). ``bn_batches``: first
        recompute the exported state's BatchNorm statistics over that many training batches
        (``precise_bn``), recorded with the validation before and after in ``training.precise_bn``.
        ``average``: the weight average instead (``average_from``), its BatchNorm statistics recomputed
        over ``bn_batches`` (``AVERAGE_BN_BATCHES`` when 0), recorded in ``training.average``."""
        averaged = self._load_average() if average else None
        use_best = use_best and averaged is None
        best = self.run_dir / BEST
        if use_best and best.exists():
            self.model.load_state_dict(torch.load(best, map_location=self.device, weights_only=True))
        if averaged is not None:
            bn_batches = bn_batches or AVERAGE_BN_BATCHES
        precise = self.recompute_bn(bn_batches) if bn_batches else None
        init = dict(self.init_meta or {})
        inherit = init.pop("inherit", None) or {}
        model = with_patch_support(
            self.model.cpu(), inherit.get("patch_support", self.model.cfg.patch_support)
        )
        kept = {k: v for k, v in inherit.items() if k != "patch_support"}
        if inherit:
            kept["inherited_from_init"] = {"patch_support": inherit["patch_support"], "keys": sorted(kept)}
        chosen = self._best_entry() if use_best and best.exists() else None
        seen = int(chosen["samples_seen"]) if chosen else self.samples_seen  # what the exported state saw
        info = {
            "training": {
                "recipe": asdict(self.cfg),
                "samples_seen": seen,
                "samples_seen_total": seen + int((self.init_meta or {}).get("samples_seen_total") or 0),
                "epochs_done": self.epoch,
                "selected_epoch": chosen["epoch"] if chosen else self.epoch - 1,
                "train_clouds": [c.name for c in self.train_clouds],
                "val_clouds": [c.name for c in self.val_clouds],
                "history": self.history,
                **({"init": init} if init else {}),
                **({"command": command} if command else {}),
                "selected": self._selected(use_best and best.exists(), averaged),
                **({"average": averaged} if averaged else {}),
                **({"precise_bn": precise} if precise else {}),
            },
            **kept,
            **(meta or {}),
        }
        return save_weights(path, model, self.cfg.preset, info, half=half)

    def recompute_bn(self, batches: int) -> dict:
        """``precise_bn`` on the model over ``batches`` training batches (one draw of patches that no
        epoch of this run draws) → {"batches", "patches", "val_before", "val_after"} (validation CND)."""
        cfg = self.cfg
        before = self.validate().get("val_cnd")
        draw = self.sampler.epoch_draw(BN_DRAW)
        n = max(1, min(int(batches), len(draw) // cfg.batch_size))

        def patches():
            for i in range(n):
                p, _, _ = self.sampler.patches(
                    draw[i * cfg.batch_size : (i + 1) * cfg.batch_size], self.ranks, cfg.target
                )
                yield p.to(self.device)

        read = precise_bn(self.model, patches())  # draws no torch random numbers
        after = self.validate().get("val_cnd")
        log.info("precise BatchNorm over %d batches: validation CND %s -> %s", read, before, after)
        return {"batches": read, "patches": read * cfg.batch_size, "val_before": before, "val_after": after}

    def _best_entry(self) -> Optional[dict]:
        """The history entry whose state ``best.pt`` holds: the first with the lowest validation CND
        (epoch -1: the init entry), or None without validation."""
        scored = [h for h in self.history if "val_cnd" in h]
        return min(scored, key=lambda h: h["val_cnd"]) if scored else None

    def _load_average(self) -> dict:
        """Put the weight average's parameters into the model (its BatchNorm statistics are the caller's
        to recompute) → {"from_epoch", "epochs_averaged"}; a one-line error when the run kept none."""
        n = int(self.average.n_averaged) if self.average is not None else 0
        if n == 0:
            raise ConfigError(
                "train: no weight average to export (give --average-from EPOCH, and train past that epoch)"
            )
        with torch.no_grad():
            for mine, avg in zip(self.model.parameters(), self.average.module.parameters()):
                mine.copy_(avg)
        return {"from_epoch": self.cfg.average_from, "epochs_averaged": n}

    def _selected(self, best: bool, averaged: Optional[dict] = None) -> str:
        if averaged:
            last = averaged["from_epoch"] + averaged["epochs_averaged"] - 1
            return f"average of epochs {averaged['from_epoch']}-{last}"
        if not best:
            return "last"
        chosen = self._best_entry()
        if chosen and chosen["epoch"] == -1:
            return "init (no epoch validated better)"
        return "best validation CND"
