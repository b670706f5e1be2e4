"""``cmgpipe train``: train CMG-Net and export a weights entry.

Torch and the training modules are imported when the command runs, so that ``cmgpipe --help`` stays fast.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import shlex
from pathlib import Path

import click

from cmgpipe.app.options import command_line
from cmgpipe.core.errors import CmgpipeError
from cmgpipe.core.io import write_text
from cmgpipe.core.specs import number_list

DEFAULT_SEED = 2022
VAL_SEED = DEFAULT_SEED + 1  # the validation clouds of every new run, whatever its --seed


class _FinitePositive(click.ParamType):
    name = "number"

    def convert(self, value, param, ctx):
        try:
            v = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number", param, ctx)
        if not math.isfinite(v) or v <= 0:
            self.fail(f"{value!r} must be a finite number > 0", param, ctx)
        return v


FINITE_POSITIVE = _FinitePositive()


@click.command()
@click.option(
    "--data",
    "data",
    multiple=True,
    help="Training source: builtin:NAME[,NAME], procedural:cad:COUNT[:SEED], a mesh file or folder, "
    "a PCPNet list .txt or .xyz.",
)
@click.option(
    "--val", "val", multiple=True, help="Validation source (held-out shapes), same forms as --data."
)
@click.option("--preset", type=click.Choice(["paper", "fast"]), default="fast", show_default=True)
@click.option(
    "--epochs",
    type=click.IntRange(min=0),
    default=20,
    show_default=True,
    help="0 with --init: no training step (validate the init entry; e.g. for --precise-bn).",
)
@click.option("--iters-per-epoch", type=click.IntRange(min=1), default=200, show_default=True)
@click.option(
    "--batch-size", type=click.IntRange(min=2), default=64, show_default=True, help="At least 2 (BatchNorm)."
)
@click.option("--lr", type=FINITE_POSITIVE, default=5e-4, show_default=True)
@click.option(
    "--target",
    type=click.Choice(["cnd", "annotated"]),
    default="cnd",
    show_default=True,
    help="cnd: normal of the nearest clean surface point (paper); annotated: the ablation.",
)
@click.option(
    "--points",
    default="100000",
    show_default=True,
    help="Points sampled per mesh; several counts (100000,25000): every mesh at each density.",
)
@click.option(
    "--val-points",
    default=None,
    help="Points per validation mesh, one or several counts (default: --points).",
)
@click.option("--noise", default="0,0.00125,0.006,0.012", show_default=True, help="Noise levels for meshes.")
@click.option(
    "--val-noise",
    default="0,0.00125,0.006,0.012",
    show_default=True,
    help="Noise levels of the validation clouds (PCPNet protocol by default, whatever --noise is).",
)
@click.option("--val-queries", type=click.IntRange(min=1), default=400, show_default=True)
@click.option("--checkpoint-minutes", type=FINITE_POSITIVE, default=5.0, show_default=True)
@click.option(
    "--stop-after",
    "stop_minutes",
    type=FINITE_POSITIVE,
    default=None,
    help="Minutes: checkpoint and stop after the first step past them (a chunk; --resume continues "
    "bit for bit). --export waits for the run's end.",
)
@click.option("--threads", type=click.IntRange(min=0), default=0, help="torch threads (0: torch's default).")
@click.option("-o", "--out", "run_dir", type=click.Path(file_okay=False), help="Run folder (new run).")
@click.option(
    "--resume", "resume_dir", type=click.Path(file_okay=False), help="Resume the run in this folder."
)
@click.option(
    "--export", "export_path", type=click.Path(dir_okay=False), help="Weights file to write at the end."
)
@click.option(
    "--init",
    "init",
    type=click.Path(dir_okay=False),
    help="Start from this weights entry (fine-tuning; same preset).",
)
@click.option(
    "--init-average",
    "init_average",
    multiple=True,
    type=click.Path(dir_okay=False),
    help="Start from the equal average of --init and this entry (repeatable; same architecture): a weight "
    "soup, its BatchNorm statistics recomputed. With --epochs 0, exports the soup.",
)
@click.option(
    "--patch-support",
    type=int,
    default=None,
    help="Neighbour ranks a patch spans (overrides the preset's; 0: dense N nearest).",
)
@click.option(
    "--phase-jitter",
    is_flag=True,
    help="Draw each batch's strided patch at a random phase (what test-time views average over).",
)
@click.option(
    "--select",
    "select",
    type=click.Choice(["best", "last", "average"]),
    default="best",
    show_default=True,
    help="Which state --export writes: best validation CND, the last step, or the weight average "
    "(--average-from; its BatchNorm statistics recomputed).",
)
@click.option(
    "--average-from",
    type=click.IntRange(min=-1),
    default=-1,
    show_default=True,
    help="Average the weights after each epoch from this one on (stochastic weight averaging; -1: off).",
)
@click.option(
    "--geodesic",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="Gather patches on the query's own sheet along this degree's neighbour graph (0: Euclidean).",
)
@click.option(
    "--precision",
    type=click.Choice(["fp32", "bf16"]),
    default="fp32",
    show_default=True,
    help="bf16: the forward under bf16 autocast (weights, loss and Adam stay fp32; faster on bf16 CPUs).",
)
@click.option("--half", is_flag=True, help="Store exported weights as float16.")
@click.option(
    "--precise-bn",
    "bn_batches",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="Before --export: recompute BatchNorm statistics over this many training batches.",
)
def train(
    data,
    val,
    preset,
    epochs,
    iters_per_epoch,
    batch_size,
    lr,
    target,
    points,
    val_points,
    noise,
    val_noise,
    val_queries,
    checkpoint_minutes,
    stop_minutes,
    threads,
    run_dir,
    resume_dir,
    export_path,
    init,
    init_average,
    patch_support,
    phase_jitter,
    select,
    average_from,
    geodesic,
    precision,
    half,
    bn_batches,
):
    """Train CMG-Net with the CND target (full loss, Adam, warm-up + cosine), checkpointing and resuming."""
    import torch

    from cmgpipe.models.cmgnet.config import get_preset
    from cmgpipe.models.cmgnet.data import load_sources, shapes_in_both
    from cmgpipe.models.cmgnet.inference import resolve_device
    from cmgpipe.models.cmgnet.layers import onednn_bf16
    from cmgpipe.models.cmgnet.train import RUN_CONFIG, TrainConfig, Trainer

    o = click.get_current_context().obj
    if o.log_level is None and not o.quiet:  # training reports its epochs at INFO unless told otherwise
        logging.basicConfig(
            level=logging.INFO, force=True, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
        )
    seed, device = o.seed_or(DEFAULT_SEED), o.device
    if bool(run_dir) == bool(resume_dir):
        raise CmgpipeError("give exactly one of -o RUN_DIR (new run) or --resume RUN_DIR")
    folder = Path(resume_dir or run_dir)
    cfg_file = folder / RUN_CONFIG
    if export_path:
        _check_export(Path(export_path), folder)
    if resume_dir:
        if not cfg_file.exists():
            raise CmgpipeError(f"{folder}: not a training run (no {RUN_CONFIG})")
        try:
            saved = json.loads(cfg_file.read_text())
            cfg = TrainConfig(**saved["train"])
            command = saved.get("command")
            noise_levels, points = tuple(saved["noise"]), saved["points"]
            val_counts = saved.get("val_points", points)
        except (ValueError, KeyError, TypeError) as e:
            raise CmgpipeError(
                f"{cfg_file}: not a readable training configuration ({type(e).__name__})"
            ) from None
        val_levels = tuple(saved.get("val_noise", saved["noise"]))
    else:
        if cfg_file.exists():
            raise CmgpipeError(f"{folder}: already holds a run; use --resume {folder}")
        if not data:
            raise CmgpipeError("give at least one --data source")
        if epochs == 0 and not init:
            raise CmgpipeError("--epochs 0 trains nothing: give --init ENTRY to validate or re-export")
        if init_average and not init:
            raise CmgpipeError("--init-average averages entries with the --init entry: give --init ENTRY")
        noise_levels, val_levels = _levels("--noise", noise), _levels("--val-noise", val_noise)
        points = _counts("--points", points)
        val_counts = _counts("--val-points", val_points) if val_points else points
        model_config = None
        if patch_support is not None:
            if patch_support < 0:
                raise CmgpipeError(f"--patch-support {patch_support}: must be >= 0")
            model_config = dataclasses.replace(get_preset(preset), patch_support=patch_support).to_dict()
        cfg = TrainConfig(
            preset=preset,
            epochs=epochs,
            iters_per_epoch=iters_per_epoch,
            batch_size=batch_size,
            lr=lr,
            target=target,
            seed=seed,
            device=device,
            checkpoint_minutes=checkpoint_minutes,
            val_queries=val_queries,
            threads=threads,
            data=list(data),
            val_data=list(val),
            init=init,
            init_average=list(init_average),
            model_config=model_config,
            phase_jitter=phase_jitter,
            geodesic=geodesic,
            precision=precision,
            average_from=average_from,
            val_seed=VAL_SEED,
        )
        command = _command_line(click.get_current_context())
        saved = {
            "train": dataclasses.asdict(cfg),
            "noise": noise_levels,
            "val_noise": val_levels,
            "points": points,
            "val_points": val_counts,
            "command": command,
        }
    if export_path and select == "average" and not 0 <= cfg.average_from < cfg.epochs:
        raise CmgpipeError(
            f"--select average: the run averages no epoch (--average-from {cfg.average_from}, "
            f"--epochs {cfg.epochs}); give --average-from E with 0 <= E < epochs"
        )
    cache = folder / "data_cache"
    # the validation clouds' noise draw (None: a run begun before the fixed draw followed its seed)
    val_seed = cfg.seed + 1 if cfg.val_seed is None else cfg.val_seed
    train_clouds = load_sources(cfg.data, points, noise_levels, cache, cfg.seed)
    val_clouds = load_sources(cfg.val_data, val_counts, val_levels, cache, val_seed) if cfg.val_data else []
    shared = shapes_in_both(train_clouds, val_clouds)
    if shared:
        logging.getLogger(__name__).warning(
            "--val shapes also in --data (%s): their validation CND measures the fit to training shapes, "
            "not what the weights do on shapes they never saw",
            ", ".join(shared),
        )
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.precision == "bf16" and resolve_device(cfg.device).type == "cpu" and not onednn_bf16():
        logging.getLogger(__name__).warning(
            "--precision bf16: this CPU has no native bf16 (AVX-512 BF16 or AMX), so PyTorch emulates it "
            "and training runs several times slower than with --precision fp32"
        )
    trainer = Trainer(cfg, train_clouds, val_clouds, folder)
    if not resume_dir:
        folder.mkdir(parents=True, exist_ok=True)
        write_text(cfg_file, json.dumps(saved, indent=2))
    trainer.resume()
    result = trainer.fit(progress=not o.quiet, stop_after=None if stop_minutes is None else stop_minutes * 60)
    if not o.quiet:
        click.echo(json.dumps(result))
    if "stopped" in result:
        at = result["stopped"]
        click.echo(
            f"stopped after {stop_minutes:g} min at epoch {at['epoch']}, step {at['step']} of "
            f"{cfg.epochs} epochs; continue with: cmgpipe train --resume {folder}"
            + (f" --export {export_path}" if export_path else "")
        )
        return
    if export_path:
        info = trainer.export(
            Path(export_path),
            half=half,
            command=command,
            use_best=select == "best",
            bn_batches=bn_batches,
            average=select == "average",
        )
        if not o.quiet:
            click.echo(
                f"exported {export_path} ({info['num_params']} parameters, sha256 {info['sha256'][:12]})"
            )


def _levels(option: str, text: str) -> tuple:
    """``"0,0.006"`` → ``(0.0, 0.006)``; a one-line error for anything else (negative levels included)."""
    return tuple(number_list(text, option, minimum=0))


def _counts(option: str, text: str):
    """``"100000"`` → 100000, ``"100000,25000"`` → [100000, 25000]; whole numbers ≥ 1, else an error."""
    values = number_list(text, option, minimum=1)
    if any(v != int(v) for v in values):
        raise CmgpipeError(f"{option}: point counts are whole numbers, got {text!r}")
    return int(values[0]) if len(values) == 1 else [int(v) for v in values]


def _command_line(ctx: click.Context) -> str:
    """The ``cmgpipe train …`` line of this run: the options given, none added (``options.command_line``)."""
    return shlex.join(command_line(ctx))


def _check_export(path: Path, folder: Path):
    """One-line error before any training when ``--export`` (the ``.pt`` or the ``.json`` beside it)
    would write over a file the run folder keeps (checkpoint, best state, log, configuration)."""
    from cmgpipe.models.cmgnet.train import RUN_FILES

    own = {(folder / name).resolve() for name in RUN_FILES}
    hit = [p for p in (path, path.with_suffix(".json")) if p.resolve() in own]
    if hit:
        raise CmgpipeError(
            f"--export {path}: would write over the run's own {hit[0].name}; export outside the run folder "
            "or under another name"
        )
