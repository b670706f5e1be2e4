"""The ``cmgpipe`` command line: one click group, thin commands that build runs from ``recipes``.

Errors a user can fix print one line (``error: ...``) and exit with status 2.
"""

from __future__ import annotations

import functools
import json
import logging
import sys
import time
from pathlib import Path

import click

from cmgpipe.app import recipes
from cmgpipe.app.compare import Grid, run_grid, run_info, summary_json, write_tables
from cmgpipe.app.options import (
    RegistryChoice,
    SharedGroup,
    SpecType,
    command_line,
    group_callback,
    spec_text,
)
from cmgpipe.app.plots import make_plots, write_html
from cmgpipe.app.train import train
from cmgpipe.core.composition import Pipeline
from cmgpipe.core.errors import CmgpipeError
from cmgpipe.core.executors import SCHEDULER_ENV, describe, make_executor
from cmgpipe.core.io import atomic_folder, write_cloud, write_mesh, write_normals, write_text
from cmgpipe.core.metric_table import METRICS, format_table
from cmgpipe.core.registry import (
    DENOISERS,
    ESTIMATORS,
    ORIENTERS,
    OUTLIER_FILTERS,
    RECONSTRUCTORS,
    STAGES,
)
from cmgpipe.core.specs import key_values
from cmgpipe.geometry.shapes import SHAPES

log = logging.getLogger("cmgpipe")
EXIT_USAGE = 2
CMGNET_KEYS = (
    "weights",
    "preset",
    "precision",
    "seeds",
    "refine_spread",
    "refine_max",
    "support_scale",
    "time_budget",
    "geodesic",
    "views",
    "refine_deg",
)


def estimator_options(f):
    """The estimator spec with --k/--opt, and CMG-Net's options (used only with ``cmgnet``), passed on as
    ``estimator`` (name) and ``estimator_params`` (dict)."""

    @click.option(
        "--normals",
        "--method",
        "spec",
        type=SpecType(ESTIMATORS),
        default="pca",
        show_default=True,
        help="Normal estimator and its parameters, e.g. pca:k=64, jet, cmgnet:views=1, gt.",
    )
    @click.option("--k", type=click.IntRange(min=1), help="Neighbourhood size for pca / jet.")
    @click.option("--opt", "opts", multiple=True, metavar="KEY=VALUE", help="Extra estimator parameter.")
    @click.option(
        "--weights", type=click.Path(dir_okay=False), help="CMG-Net weights file (default: shipped)."
    )
    @click.option("--preset", help="CMG-Net preset of the shipped weights (fast | paper).")
    @click.option("--precision", type=click.Choice(["fp32", "bf16"]), help="CMG-Net arithmetic on CPU.")
    @click.option(
        "--seeds",
        type=click.FloatRange(min=0, max=1, min_open=True),
        help="CMG-Net sparse inference: the network on this fraction of the points (evenly spread "
        "seeds), the rest from their nearest seeds (default: the weights' own; 1: every point).",
    )
    @click.option(
        "--refine-spread",
        type=click.FloatRange(min=0),
        help="CMG-Net sparse inference: a point whose nearest seeds disagree by at least this many "
        "degrees gets its own network pass (default: the weights' own).",
    )
    @click.option(
        "--refine-max",
        type=click.FloatRange(min=0, max=1),
        help="CMG-Net sparse inference: at most this fraction of the points get their own pass, the "
        "largest disagreements first (a bound on the time; default: the weights' own, none).",
    )
    @click.option(
        "--support-scale",
        type=click.FloatRange(min=0, min_open=True),
        help="CMG-Net patch area F times the trained one: F > 1 from 1/F of the points, F < 1 over fewer "
        "neighbours (default: the weights' own rule; the shipped weights widen patches on clouds noisier "
        "for their density than the training clouds; 1: as trained).",
    )
    @click.option(
        "--time-budget",
        type=click.FloatRange(min=0, min_open=True),
        metavar="SECONDS",
        help="CMG-Net: normals within about this many seconds (shared among tiles in tiled runs): sparse "
        "inference with a lattice of seeds that fits; where seeds disagree, a point takes the seed "
        "normal whose plane clearly fits it best, on noisy clouds the others the plane of the network's "
        "patch support, and they are refined, most disagreeing first, until the time is spent.",
    )
    @click.option(
        "--geodesic",
        type=click.IntRange(min=0),
        metavar="DEGREE",
        help="CMG-Net patches kept on their own sheet along a neighbour graph of this degree (thin walls, "
        "close surfaces; default: the weights' own; 0: Euclidean patches, as trained).",
    )
    @click.option(
        "--views",
        type=click.IntRange(min=1),
        help="CMG-Net test-time views per point (default: the weights' own; 1 is fastest).",
    )
    @click.option(
        "--refine-deg",
        type=click.FloatRange(min=0),
        help="CMG-Net adaptive views: all views only where the first two disagree by at least this "
        "(default: the weights' own; 0: every view everywhere).",
    )
    @functools.wraps(f)
    def wrapper(*args, spec, k, opts, **kw):
        name, params = spec
        params = {**params, **key_values(opts, "--opt")}
        if k is not None:
            params["k"] = k
        cmgnet = {key: kw.pop(key) for key in CMGNET_KEYS}
        if name == "cmgnet":
            params.update({key: v for key, v in cmgnet.items() if v is not None})
        elif any(v is not None for v in cmgnet.values()):
            raise CmgpipeError(
                f"--{next(k for k, v in cmgnet.items() if v is not None).replace('_', '-')} "
                f"applies to --normals cmgnet only"
            )
        return f(*args, estimator=name, estimator_params=params, **kw)

    return wrapper


def executor_options(f):
    """--workers and --scheduler, passed on as ``executor``: a factory of the executor (in-process, a local
    Dask cluster, or an existing one; ``cmgpipe.core.executors.make_executor``)."""

    @click.option(
        "--workers",
        "--jobs",
        "workers",
        type=click.IntRange(min=1),
        default=1,
        show_default=True,
        help="Worker processes of a local Dask cluster (1: run in this process).",
    )
    @click.option(
        "--scheduler",
        metavar="ADDRESS",
        help=f"An existing Dask cluster, e.g. tcp://HOST:8786 (default: ${SCHEDULER_ENV} when set).",
    )
    @functools.wraps(f)
    def wrapper(*args, workers, scheduler, **kw):
        return f(*args, executor=functools.partial(make_executor, workers, scheduler), **kw)

    return wrapper


def _opts():
    return click.get_current_context().obj


def _announce(ex, o) -> None:
    """Where the tasks run (logged), and the Dask dashboard's address (printed unless --quiet)."""
    log.info(describe(ex))
    if ex.dashboard_link and not o.quiet:
        click.echo(f"Dask dashboard: {ex.dashboard_link}", err=True)


def surface_options(f):
    """--outlier-filter, --orient, --denoise, --reconstructor, --depth, --trim, --max-points and
    --tile-points (reconstruct and batch)."""
    for option in reversed(SURFACE_OPTIONS):
        f = option(f)
    return f


out_folder_option = click.option(
    "-o", "--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Output folder."
)

SURFACE_OPTIONS = [
    click.option(
        "--outlier-filter",
        "outlier_filter",
        type=SpecType(OUTLIER_FILTERS),
        default="robust",
        show_default=True,
        help="Points removed before the normals: robust (isolated for their neighbourhood, or off their "
        "neighbours' plane), statistical, radius, none (see `cmgpipe methods`).",
    ),
    click.option(
        "--orient",
        type=SpecType(ORIENTERS),
        default="auto",
        show_default=True,
        help="auto: propagate, with the scan's sensor positions when it has them; a spec such as "
        "propagate:coarse=1 sets its parameters (see `cmgpipe methods`).",
    ),
    click.option(
        "--denoise/--no-denoise", default=True, show_default=True, help="Bilateral normal-guided denoising."
    ),
    click.option(
        "--denoise-skip-below",
        type=click.FloatRange(min=0),
        help="Leave a cloud whose noise ratio is below this as it is (default 0.01, the denoise stage's "
        "SKIP_BELOW; 0: denoise every cloud).",
    ),
    click.option("--reconstructor", type=RegistryChoice(RECONSTRUCTORS), default="open3d", show_default=True),
    click.option("--depth", type=click.IntRange(1, 12), help="Poisson octree depth (default 8)."),
    click.option(
        "--trim",
        "trim_quantile",
        type=click.FloatRange(0, 1, max_open=True),
        help="Remove Poisson vertices below this density quantile (open3d).",
    ),
    click.option(
        "--max-points",
        type=click.IntRange(min=1000),
        default=2_000_000,
        show_default=True,
        help="Poisson's point budget: a larger cloud is voxel-downsampled to about this many first.",
    ),
    click.option(
        "--tile-points",
        type=click.IntRange(min=1000),
        help="Normals and denoising in tiles of about this many points (bounded memory per tile).",
    ),
]


OUTPUTS = ("mesh.ply", "points.ply", "report.json")


def _write_outputs(out_dir: Path, state, report) -> None:
    """mesh.ply, points.ply and report.json as one set (``atomic_folder``): a killed run leaves the
    previous set whole."""
    with atomic_folder(out_dir, OUTPUTS) as tmp:
        if state.mesh is not None:
            write_mesh(tmp / "mesh.ply", state.mesh)
        if state.cloud is not None:
            write_cloud(tmp / "points.ply", state.cloud)
        write_text(tmp / "report.json", report.to_json())


@click.group(
    cls=SharedGroup, context_settings={"help_option_names": ["-h", "--help"]}, invoke_without_command=False
)
@click.version_option(package_name="cmgpipe")
def cli(**shared):
    """cmgpipe: point-cloud normals (PCA, jet, CMG-Net), normal-guided denoising, Poisson
    reconstruction and scoring (CD, SMD, Hausdorff, F-score, normal RMSE/CND) against ground truth.

    Lengths given as options (noise, radii, F-score tau) are fractions of the clean shape's
    bounding-box diagonal, as in PCPNet. The shared options (--seed, --device, -v, --quiet) go
    before or after the command's name.
    """
    group_callback(**shared)


@cli.command()
@click.argument("input", required=False, type=click.Path(dir_okay=False))
@click.option("--shape", help="Built-in shape instead of INPUT (see `cmgpipe shapes`).")
@click.option(
    "--points",
    type=click.IntRange(min=1),
    default=100_000,
    show_default=True,
    help="Points sampled from a shape or mesh.",
)
@click.option(
    "--noise",
    type=click.FloatRange(min=0),
    default=0.0,
    show_default=True,
    help="Gaussian sigma, fraction of the diagonal (with --scan: the range noise).",
)
@click.option("--density", type=click.Choice(["stripes", "gradient"]), help="PCPNet-style density variation.")
@click.option(
    "--outliers",
    type=click.FloatRange(min=0),
    default=0.0,
    help="Uniform outliers, fraction of the point count.",
)
@click.option(
    "--scan",
    type=click.IntRange(min=1),
    help="Simulate a laser scan of the shape or mesh from this many scanners instead of sampling it.",
)
@click.option("--gt", type=click.Path(dir_okay=False), help="Ground-truth mesh for scoring a scan.")
@estimator_options
@surface_options
@click.option("--json", "as_json", is_flag=True, help="Print the metrics as one JSON object.")
@out_folder_option
def reconstruct(
    input,
    shape,
    points,
    noise,
    density,
    outliers,
    scan,
    gt,
    estimator,
    estimator_params,
    outlier_filter,
    orient,
    denoise,
    denoise_skip_below,
    reconstructor,
    depth,
    trim_quantile,
    max_points,
    tile_points,
    as_json,
    out_dir,
):
    """Load → outliers → normals → orient → denoise → Poisson → score; writes OUT/mesh.ply, points.ply,
    report.json."""
    o = _opts()
    if (input is None) == (shape is None):
        raise CmgpipeError("give exactly one of INPUT or --shape NAME")
    if shape is not None and shape not in SHAPES:
        raise CmgpipeError(f"unknown shape {shape!r}; valid names: {', '.join(SHAPES)}")
    rparams = {k: v for k, v in (("depth", depth), ("trim_quantile", trim_quantile)) if v is not None}
    pipe = recipes.reconstruct_pipeline(
        input or shape,
        points=points,
        gt=gt,
        noise=noise,
        density=density,
        outliers=outliers,
        estimator=estimator,
        estimator_params=estimator_params,
        outlier_filter=outlier_filter[0],
        outlier_params=outlier_filter[1],
        orient=orient[0],
        orient_params=orient[1],
        denoise=denoise,
        denoise_skip_below=denoise_skip_below,
        reconstructor=reconstructor,
        reconstructor_params=rparams,
        scan=scan or 0,
        seed=o.seed_or(0),
        max_points=max_points,
        tile_points=tile_points,
    )
    state, report = pipe.run(progress=o.progress, device=o.device)
    _write_outputs(Path(out_dir), state, report)
    if as_json:
        click.echo(json.dumps(report.to_dict()["metrics"]))
    elif not o.quiet:
        click.echo(format_table(report.metrics))
        click.echo(f"wrote {out_dir}/mesh.ply, points.ply, report.json ({report.total_seconds:.1f} s)")


@cli.command()
@click.argument("input", type=click.Path(dir_okay=False))
@click.option(
    "-o",
    "--out",
    "out_path",
    required=True,
    type=click.Path(dir_okay=False),
    help="Output: .ply/.pcd/.xyz/.las/.laz (points with normals; LAS keeps the input's dimensions) or "
    ".normals (one row per query point).",
)
@estimator_options
@click.option("--indices", type=click.Path(dir_okay=False), help="PCPNet .pidx: estimate only these points.")
@click.option("--orient", type=RegistryChoice(ORIENTERS), default="none", show_default=True)
@click.option(
    "--tile-points",
    type=click.IntRange(min=1000),
    help="Run in tiles of about this many points (clouds larger than memory: LAS/LAZ streamed, "
    "output .las/.laz/.ply/.normals); results equal the untiled run's.",
)
@executor_options
@click.option("--json", "as_json", is_flag=True, help="Print what was written as one JSON object.")
def normals(input, out_path, estimator, estimator_params, indices, orient, tile_points, executor, as_json):
    """Estimate normals of a point cloud INPUT and write them to OUT."""
    o = _opts()
    out = Path(out_path)
    if out.suffix.lower() not in (".ply", ".pcd", ".xyz", ".las", ".laz", ".normals"):
        raise CmgpipeError(f"{out}: output must be .ply, .pcd, .xyz, .las, .laz or .normals")
    if tile_points:
        if indices or orient != "none":
            raise CmgpipeError(
                "--tile-points computes unoriented normals of every point (no --indices/--orient)"
            )
        _tiled_normals(input, out, estimator, estimator_params, tile_points, executor, o, as_json)
        return
    pipe = recipes.normals_pipeline(
        input, estimator, estimator_params, orient, indices=indices, seed=o.seed_or(0)
    )
    state, report = pipe.run(progress=o.progress, device=o.device)
    c = state.cloud
    if out.suffix.lower() == ".normals":
        write_normals(out, c.normals[c.query_indices])
    else:
        write_cloud(out, c if c.indices is None else c.subset(c.indices))
    if as_json:
        info = {"output": str(out), "points": len(c), "normals": len(c.query_indices)}
        click.echo(json.dumps({**info, "seconds": round(report.total_seconds, 4)}))
    elif not o.quiet:
        click.echo(f"wrote {len(c.query_indices)} normals to {out} ({report.total_seconds:.2f} s)")


def _tiled_normals(input, out, estimator, estimator_params, tile_points, executor, o, as_json=False):
    from cmgpipe.app.tiles import normals_in_tiles  # the tiled path's imports stay off the others

    if not Path(input).exists():
        raise CmgpipeError(f"{input}: no such file")
    t0 = time.perf_counter()
    with executor() as ex:
        _announce(ex, o)
        stats = normals_in_tiles(
            input, out, estimator, estimator_params, tile_points, ex, o.device, progress=o.progress
        )
    seconds = time.perf_counter() - t0
    if as_json:
        click.echo(json.dumps({"output": str(out), **stats, "seconds": round(seconds, 4)}))
    elif not o.quiet:
        click.echo(f"wrote {stats['points']} normals to {out} in {stats['tiles']} tiles ({seconds:.1f} s)")


@cli.command()
@click.argument("input", type=click.Path(dir_okay=False))
@click.option("--gt", required=True, type=click.Path(dir_okay=False), help="Ground-truth mesh.")
@click.option(
    "--samples", type=click.IntRange(min=1), default=100_000, show_default=True, help="Samples per surface."
)
@click.option(
    "--tau",
    type=click.FloatRange(min=0, min_open=True),
    default=0.01,
    show_default=True,
    help="F-score threshold, fraction of diagonal.",
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def score(input, gt, samples, tau, as_json):
    """Score a reconstructed mesh or a cloud INPUT against the GT mesh (CD, SMD, Hausdorff, F-score)."""
    o = _opts()
    state, _ = recipes.score_pipeline(input, gt, samples, tau, seed=o.seed_or(0)).run()
    click.echo(json.dumps(state.metrics) if as_json else format_table(state.metrics))


@cli.command()
def shapes():
    """List the built-in shapes."""
    w = max(map(len, SHAPES))
    for name, (_, desc) in SHAPES.items():
        click.echo(f"{name:<{w}}  {desc}")


@cli.command()
def methods():
    """List every registered method of every family (built-in and plug-in)."""
    for title, reg in (
        ("normal estimators (--normals)", ESTIMATORS),
        ("orienters (--orient)", ORIENTERS),
        ("outlier filters (--outlier-filter)", OUTLIER_FILTERS),
        ("denoisers", DENOISERS),
        ("reconstructors (--reconstructor)", RECONSTRUCTORS),
        ("stages (pipeline YAML 'type')", STAGES),
    ):
        click.echo(f"{title}:")
        click.echo("\n".join("  " + line for line in reg.describe().splitlines()))


def _pipeline_text(path) -> str:
    p = Path(path)
    if not p.exists():
        raise CmgpipeError(f"{p}: no such file")
    try:
        return p.read_text()
    except UnicodeDecodeError:
        raise CmgpipeError(f"{p}: not a text (YAML) file") from None


def _load_pipeline(path):
    return Pipeline.from_yaml(_pipeline_text(path))


def _pipeline_config(path) -> dict:
    """A pipeline YAML as data (for ``batch``: its read step gets each scan)."""
    from cmgpipe.core.composition import parse_yaml

    return parse_yaml(_pipeline_text(path))


@cli.command()
@click.argument("pipeline_file", type=click.Path(dir_okay=False))
@click.option(
    "-o", "--out", "out_dir", type=click.Path(file_okay=False), help="Write outputs and report here."
)
def run(pipeline_file, out_dir):
    """Run a pipeline described in YAML (steps: [{name, type, params}], seed)."""
    o = _opts()
    pipe = _load_pipeline(pipeline_file)
    if o.seed is not None:
        pipe.seed = o.seed
    state, report = pipe.run(progress=o.progress, device=o.device)
    if out_dir:
        _write_outputs(Path(out_dir), state, report)
    if not o.quiet:
        click.echo(format_table(report.metrics))


@cli.command()
@click.argument("pipeline_file", type=click.Path(dir_okay=False))
def validate(pipeline_file):
    """Check a pipeline YAML without running it."""
    pipe = _load_pipeline(pipeline_file)
    for name, stage in pipe.steps:
        click.echo(f"{name}: {stage.type_name} {stage.get_params()}")
    click.echo(f"ok: {len(pipe)} steps")


@cli.command()
@click.option(
    "--shapes", required=True, help="Comma-separated built-in names, mesh files/folders, PCPNet list files."
)
@click.option(
    "--noise",
    default="0,0.00125,0.006,0.012",
    show_default=True,
    help="Noise levels (fractions of diagonal).",
)
@click.option(
    "--estimators",
    default="pca:k=16,pca:k=64,jet",
    show_default=True,
    help="Comma-separated estimator specs, e.g. pca:k=16,jet,cmgnet:preset=fast,gt.",
)
@click.option("--density", default="none", show_default=True, help="Density variants: none,stripes,gradient.")
@click.option("--outliers", default="0", show_default=True, help="Outlier fractions, comma-separated.")
@click.option(
    "--orient",
    default="oracle",
    show_default=True,
    help="Orientation methods, comma-separated (a grid axis), e.g. oracle,mst,propagate.",
)
@click.option("--scan", type=click.IntRange(min=1), help="Simulated laser scans from this many scanners.")
@click.option(
    "--outlier-filter",
    type=SpecType(OUTLIER_FILTERS),
    default="robust",
    show_default=True,
    help="Outlier filter of every cell, before the normals (none: every point kept).",
)
@click.option("--denoise", type=click.Choice(["off", "on", "both"]), default="off", show_default=True)
@click.option("--reconstructor", type=RegistryChoice(RECONSTRUCTORS), default="open3d", show_default=True)
@click.option("--depth", type=click.IntRange(1, 12), default=8, show_default=True)
@click.option("--points", type=click.IntRange(min=1), default=20_000, show_default=True)
@click.option(
    "--downstream/--no-downstream", default=True, show_default=True, help="Reconstruct and score surfaces."
)
@executor_options
@click.option("--json", "as_json", is_flag=True, help="Print the summary (means per estimator) as JSON.")
@out_folder_option
def compare(
    shapes,
    noise,
    estimators,
    density,
    outliers,
    orient,
    scan,
    outlier_filter,
    denoise,
    reconstructor,
    depth,
    points,
    downstream,
    executor,
    as_json,
    out_dir,
):
    """Compare normal estimators on normal accuracy and downstream reconstruction (resumable)."""
    o = _opts()
    grid = Grid.from_options(
        shapes=shapes,
        noise=noise,
        estimators=estimators,
        density=density,
        outliers=outliers,
        orient=orient,
        denoise=denoise,
        reconstructor=reconstructor,
        depth=depth,
        points=points,
        seed=o.seed_or(0),
        downstream=downstream,
        scan=scan or 0,
        outlier_filter=spec_text(outlier_filter),
    )
    with executor() as ex:
        _announce(ex, o)
        rows = run_grid(grid.cells(), out_dir, executor=ex, progress=o.progress)
    info = run_info(grid, command_line(click.get_current_context()))
    write_tables(rows, out_dir, info)
    write_html(rows, make_plots(rows, out_dir), out_dir, info)
    bad = [r for r in rows if r["status"] != "ok"]
    if as_json:
        click.echo(json.dumps(summary_json(rows, out_dir)))
    elif not o.quiet:
        click.echo((Path(out_dir) / "summary.md").read_text())
        click.echo(f"wrote {out_dir}/results.csv, results.json, summary.md, report.html")
    if bad:
        for r in bad:
            click.echo(
                f"failed: {r['shape_name']} noise {r['noise']:g} {r['estimator']}: {r['error']}", err=True
            )
        click.echo(f"error: {len(bad)} of {len(rows)} cells failed", err=True)
        sys.exit(1)


@cli.command()
@click.argument("inputs", nargs=-1, required=True)
@click.option("--gt", type=click.Path(dir_okay=False), help="Ground-truth mesh for every scan.")
@click.option(
    "--gt-pattern",
    metavar="PATTERN",
    help="Each scan's ground truth: a path with {stem}, {name} or {parent}, e.g. 'gt/{stem}.ply'.",
)
@click.option(
    "--pipeline",
    "pipeline_file",
    type=click.Path(dir_okay=False),
    help="Run this pipeline YAML on each scan (its read step gets the scan) instead of the options below.",
)
@click.option(
    "--points",
    type=click.IntRange(min=1),
    default=100_000,
    show_default=True,
    help="Points sampled from mesh inputs.",
)
@estimator_options
@surface_options
@executor_options
@click.option("--json", "as_json", is_flag=True, help="Print the rows (status, error, metrics) as JSON.")
@out_folder_option
def batch(
    inputs,
    gt,
    gt_pattern,
    pipeline_file,
    points,
    estimator,
    estimator_params,
    outlier_filter,
    orient,
    denoise,
    denoise_skip_below,
    reconstructor,
    depth,
    trim_quantile,
    max_points,
    tile_points,
    executor,
    as_json,
    out_dir,
):
    """Reconstruct many scans: INPUTS are files, folders (recursive), globs or .lst files (a path per
    line). Writes OUT/scans/<name>/, results.csv, results.json, summary.md, report.html. Rerunning the same
    command skips the scans already done; a failing scan is recorded and the rest go on (exit status 1)."""
    from cmgpipe.app.batch import check_work, expand_inputs, make_jobs, run_batch, write_results

    o = _opts()
    if gt and gt_pattern:
        raise CmgpipeError("give --gt or --gt-pattern, not both")
    if pipeline_file:
        work = {"pipeline": _pipeline_config(pipeline_file)}
    else:
        rparams = {k: v for k, v in (("depth", depth), ("trim_quantile", trim_quantile)) if v is not None}
        work = {
            "reconstruct": {
                "points": points,
                "estimator": estimator,
                "estimator_params": estimator_params,
                "outlier_filter": outlier_filter[0],
                "outlier_params": outlier_filter[1],
                "orient": orient[0],
                "orient_params": orient[1],
                "denoise": denoise,
                "denoise_skip_below": denoise_skip_below,
                "reconstructor": reconstructor,
                "reconstructor_params": rparams,
                "max_points": max_points,
                "tile_points": tile_points,
            }
        }
    check_work(work)
    jobs = make_jobs(expand_inputs(inputs), work, o.seed_or(0), gt, gt_pattern)
    with executor() as ex:
        _announce(ex, o)
        rows = run_batch(jobs, out_dir, executor=ex, progress=o.progress)
    write_results(rows, out_dir)
    bad = [r for r in rows if r["status"] != "ok"]
    if as_json:
        keep = ("name", "input", "status", "error", "points", "total_seconds", "peak_rss_mb")
        metric_keys = [k for k in METRICS if any(k in r for r in rows)]
        brief = [{k: r[k] for k in (*keep, *metric_keys) if k in r} for r in rows]
        click.echo(json.dumps({"scans": len(rows), "failed": len(bad), "rows": brief}))
    elif not o.quiet:
        click.echo((Path(out_dir) / "summary.md").read_text())
        click.echo(f"wrote {out_dir}/scans/, results.csv, results.json, summary.md, report.html")
    if bad:
        for r in bad:
            click.echo(f"failed: {r['name']}: {r['error']}", err=True)
        click.echo(f"error: {len(bad)} of {len(rows)} scans failed", err=True)
        sys.exit(1)


@cli.command("convert-weights")
@click.argument("source", type=click.Path(dir_okay=False))
@click.option(
    "-o",
    "--out",
    "out_path",
    required=True,
    type=click.Path(dir_okay=False),
    help="Weights entry to write: OUT.pt (state_dict) and OUT.json (metadata).",
)
def convert_weights(source, out_path):
    """Convert a checkpoint of the authors' CMG-Net train.py (or a cmgpipe entry) into a cmgpipe weights
    entry, so that later loads are plain weights_only state_dicts."""
    from cmgpipe.models.cmgnet.weights import load_weights, save_weights  # torch: imported when used

    out = Path(out_path)
    if out.suffix.lower() != ".pt":
        raise CmgpipeError(
            f"{out}: the weights entry must be a .pt file (its metadata goes beside it as .json)"
        )
    model, meta = load_weights(source)
    keep = {
        k: v
        for k, v in meta.items()
        if k not in ("preset", "config", "patch_size", "num_params", "storage", "sha256")
    }
    info = save_weights(out, model, meta.get("preset", "official"), keep)
    if not _opts().quiet:
        click.echo(
            f"wrote {out} and {out.with_suffix('.json').name}: {info['preset']} preset, "
            f"{info['num_params']:,} parameters, sha256 {info['sha256'][:12]}"
        )


cli.add_command(train)


def main(argv=None):
    """Console entry point: turns user errors into one line and exit status 2."""
    try:
        cli.main(args=argv, standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
    except click.UsageError as e:  # one line, as for every other user error
        click.echo(f"error: {e.format_message()}", err=True)
        sys.exit(EXIT_USAGE)
    except click.ClickException as e:
        e.show()
        sys.exit(e.exit_code)
    except CmgpipeError as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(EXIT_USAGE)
    except (OSError, MemoryError) as e:
        click.echo(f"error: {type(e).__name__}: {e}", err=True)
        sys.exit(EXIT_USAGE)
    sys.exit(0)


if __name__ == "__main__":  # pragma: no cover
    main()
