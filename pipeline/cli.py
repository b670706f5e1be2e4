"""The ``cmgpipe`` command line: one click group, thin commands over the same stages.

Heavy modules are imported inside commands so that ``cmgpipe --help`` is instant. Errors a user
can fix print one line (``error: ...``) and exit with status 2.
"""
from __future__ import annotations

import functools
import json
import logging
import sys
from pathlib import Path

import click

from pipeline.errors import CmgpipeError

log = logging.getLogger("cmgpipe")
EXIT_USAGE = 2
TABLE_KEYS = ("cd", "smd", "hausdorff", "fscore", "normal_rmse_deg", "normal_cnd_deg", "pgp_auc",
              "orientation_error_rate")


def _setup_logging(level: str, quiet: bool) -> None:
    lvl = logging.WARNING if quiet else getattr(logging, level.upper(), logging.INFO)
    logging.basicConfig(level=lvl, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr, force=True)


def common_options(f):
    """--seed, --device, -v/--log-level, --quiet on every command."""
    @click.option("--seed", type=int, default=0, show_default=True, help="Seed for every random choice.")
    @click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True,
                  help="Torch device for learned estimators.")
    @click.option("-v", "--log-level", "log_level", default="warning", show_default=True,
                  type=click.Choice(["debug", "info", "warning", "error"], case_sensitive=False))
    @click.option("--quiet", is_flag=True, help="Only errors; no table, no progress bars.")
    @functools.wraps(f)
    def wrapper(*args, seed, device, log_level, quiet, **kw):
        _setup_logging(log_level, quiet)
        ctx = click.get_current_context()
        ctx.obj = {"seed": seed, "device": device, "quiet": quiet}
        return f(*args, **kw)
    return wrapper


CMGNET_KEYS = ("weights", "preset", "precision", "seeds", "views", "refine_deg")


def cmgnet_options(f):
    """CMG-Net's options (used only with ``cmgnet``), passed on as one dict ``cmgnet`` of those given."""
    @click.option("--weights", type=click.Path(dir_okay=False), help="CMG-Net weights file (default: shipped).")
    @click.option("--preset", help="CMG-Net preset of the shipped weights (paper | fast).")
    @click.option("--precision", type=click.Choice(["fp32", "bf16"]), help="CMG-Net arithmetic on CPU.")
    @click.option("--seeds", type=float, help="CMG-Net budget mode: run the network on this fraction of points.")
    @click.option("--views", type=click.IntRange(min=1),
                  help="CMG-Net test-time views per point (default: the weights' own; 1 is fastest).")
    @click.option("--refine-deg", type=click.FloatRange(min=0),
                  help="CMG-Net adaptive views: all views only where the first two disagree by at least this "
                       "(default: the weights' own; 0: every view everywhere).")
    @functools.wraps(f)
    def wrapper(*args, **kw):
        given = {key: kw.pop(key) for key in CMGNET_KEYS}
        return f(*args, cmgnet={key: v for key, v in given.items() if v is not None}, **kw)
    return wrapper


def _opts(ctx_obj):
    return ctx_obj or {"seed": 0, "device": "auto", "quiet": False}


def _metrics_table(metrics: dict) -> str:
    rows = [(k, metrics[k]) for k in TABLE_KEYS if k in metrics and metrics[k] is not None]
    if not rows:
        return "(no ground truth: no metrics)"
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v:.6g}" for k, v in rows)


def _parse_kv(items) -> dict:
    import yaml

    out = {}
    for it in items:
        k, eq, v = it.partition("=")
        if not eq:
            raise CmgpipeError(f"option {it!r} must look like key=value")
        out[k.strip()] = yaml.safe_load(v)
    return out


def _estimator_params(method: str, k, opts: tuple, device, cmgnet: dict) -> dict:
    """--opt KEY=VALUE pairs, plus --k, plus (for ``cmgnet``) the device and ``cmgnet_options``."""
    params = _parse_kv(opts)
    if k is not None:
        params["k"] = k
    if method == "cmgnet":
        params.setdefault("device", device)
        params.update(cmgnet)
    return params


def _write_outputs(out_dir: Path, state, report) -> None:
    from pipeline.io import write_cloud, write_mesh, write_text

    out_dir.mkdir(parents=True, exist_ok=True)
    if state.mesh is not None:
        write_mesh(out_dir / "mesh.ply", state.mesh)
    if state.cloud is not None:
        write_cloud(out_dir / "points.ply", state.cloud)
    write_text(out_dir / "report.json", report.to_json())


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="cmgpipe")
def cli():
    """cmgpipe: point-cloud normals (PCA, jet, CMG-Net), normal-guided denoising, Poisson
    reconstruction and scoring (CD, SMD, Hausdorff, F-score, normal RMSE/CND) against ground truth.

    Lengths given as options (noise, radii, F-score tau) are fractions of the clean shape's
    bounding-box diagonal, as in PCPNet.
    """


@cli.command()
@click.argument("input", required=False, type=click.Path(dir_okay=False))
@click.option("--shape", help="Built-in shape instead of INPUT (see `cmgpipe shapes`).")
@click.option("--points", type=int, default=100_000, show_default=True, help="Points sampled from a shape or mesh.")
@click.option("--noise", type=float, default=0.0, show_default=True, help="Gaussian sigma, fraction of the diagonal.")
@click.option("--density", type=click.Choice(["stripes", "gradient"]), help="PCPNet-style density variation.")
@click.option("--outliers", type=float, default=0.0, help="Uniform outliers, fraction of the point count.")
@click.option("--gt", type=click.Path(dir_okay=False), help="Ground-truth mesh for scoring a scan.")
@click.option("--normals", "method", default="pca", show_default=True, help="pca | jet | cmgnet | gt")
@click.option("--k", type=int, help="Neighbourhood size for pca / jet.")
@click.option("--opt", "opts", multiple=True, metavar="KEY=VALUE", help="Extra estimator parameter.")
@cmgnet_options
@click.option("--orient", type=click.Choice(["auto", "mst", "viewpoint", "oracle", "none"]), default="auto",
              show_default=True, help="auto: viewpoint if the scan has a sensor origin (PCD VIEWPOINT), else mst.")
@click.option("--denoise/--no-denoise", default=True, show_default=True, help="Bilateral normal-guided denoising.")
@click.option("--reconstructor", type=click.Choice(["open3d", "meshlab"]), default="open3d", show_default=True)
@click.option("--depth", type=int, default=8, show_default=True, help="Poisson octree depth (1..12).")
@click.option("--trim", "trim_quantile", type=float, default=0.0, show_default=True,
              help="Remove Poisson vertices below this density quantile (open3d).")
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Output folder.")
@common_options
def reconstruct(input, shape, points, noise, density, outliers, gt, method, k, opts, cmgnet, orient, denoise,
                reconstructor, depth, trim_quantile, out_dir):
    """Load → normals → orient → denoise → Poisson → score; writes OUT/mesh.ply, points.ply, report.json."""
    from pipeline.recipes import reconstruct_pipeline

    o = _opts(click.get_current_context().obj)
    if (input is None) == (shape is None):
        raise CmgpipeError("give exactly one of INPUT or --shape NAME")
    pipe = reconstruct_pipeline(input_path=input, shape=shape, points=points, noise=noise, gt=gt, normals=method,
                                normal_params=_estimator_params(method, k, opts, o["device"], cmgnet),
                                orient=orient, denoise=denoise, reconstructor=reconstructor, depth=depth,
                                trim_quantile=trim_quantile, seed=o["seed"], density=density, outliers=outliers)
    state, report = pipe.run(progress=not o["quiet"] and sys.stderr.isatty())
    _write_outputs(Path(out_dir), state, report)
    if not o["quiet"]:
        click.echo(_metrics_table(report.metrics))
        click.echo(f"wrote {out_dir}/mesh.ply, points.ply, report.json ({report.total_seconds:.1f} s)")


@cli.command()
@click.argument("input", type=click.Path(dir_okay=False))
@click.option("-o", "--out", "out_path", required=True, type=click.Path(dir_okay=False),
              help="Output: .ply/.pcd (points with normals) or .normals (one row per query point).")
@click.option("--method", default="pca", show_default=True, help="pca | jet | cmgnet | gt")
@click.option("--k", type=int, help="Neighbourhood size for pca / jet.")
@click.option("--indices", type=click.Path(dir_okay=False), help="PCPNet .pidx: estimate only these points.")
@click.option("--opt", "opts", multiple=True, metavar="KEY=VALUE", help="Extra estimator parameter.")
@cmgnet_options
@click.option("--orient", type=click.Choice(["auto", "mst", "viewpoint", "none"]), default="none", show_default=True)
@common_options
def normals(input, out_path, method, k, indices, opts, cmgnet, orient):
    """Estimate normals of a point cloud INPUT and write them to OUT."""
    from pipeline.composition import Pipeline
    from pipeline.io import read_indices, write_cloud, write_normals
    from pipeline.stage import stage_from_config

    o = _opts(click.get_current_context().obj)
    out = Path(out_path)
    if out.suffix.lower() not in (".ply", ".pcd", ".xyz", ".normals"):
        raise CmgpipeError(f"{out}: output must be .ply, .pcd, .xyz or .normals")
    state, _ = Pipeline([("load", stage_from_config("read", {"path": input}))], seed=o["seed"]).run()
    cloud = state.cloud
    if indices:
        cloud = cloud.replace(indices=read_indices(indices, len(cloud)))
        state = state.replace(cloud=cloud)
    params = _estimator_params(method, k, opts, o["device"], cmgnet)
    steps = [("normals", stage_from_config("normals", {"method": method, "params": params,
                                                       "queries_only": cloud.indices is not None}))]
    if orient != "none":
        steps.append(("orient", stage_from_config("orient", {"method": orient})))
    state, report = Pipeline(steps, seed=o["seed"]).run(state)
    c = state.cloud
    if out.suffix.lower() == ".normals":
        write_normals(out, c.normals[c.query_indices])
    else:
        write_cloud(out, c if c.indices is None else c.subset(c.indices))
    if not o["quiet"]:
        click.echo(f"wrote {len(c.query_indices)} normals to {out} ({report.total_seconds:.2f} s)")


@cli.command()
@click.argument("input", type=click.Path(dir_okay=False))
@click.option("--gt", required=True, type=click.Path(dir_okay=False), help="Ground-truth mesh.")
@click.option("--samples", type=int, default=100_000, show_default=True, help="Samples per surface.")
@click.option("--tau", type=float, default=0.01, show_default=True, help="F-score threshold, fraction of diagonal.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@common_options
def score(input, gt, samples, tau, as_json):
    """Score a reconstructed mesh or a cloud INPUT against the GT mesh (CD, SMD, Hausdorff, F-score)."""
    from pipeline.io import is_mesh_file, read_cloud, read_mesh
    from stages.score import surface_metrics

    o = _opts(click.get_current_context().obj)
    gt_mesh = read_mesh(gt)
    target = read_mesh(input) if is_mesh_file(input) else read_cloud(input).points
    if samples < 1:
        raise CmgpipeError("--samples must be positive")
    m = surface_metrics(target, gt_mesh, samples, tau, o["seed"])
    click.echo(json.dumps(m) if as_json else _metrics_table(m))


@cli.command()
def shapes():
    """List the built-in shapes."""
    from stages.shapes import SHAPES

    w = max(map(len, SHAPES))
    for name, (_, desc) in SHAPES.items():
        click.echo(f"{name:<{w}}  {desc}")


def _load_pipeline(path):
    from pipeline.composition import Pipeline

    p = Path(path)
    if not p.exists():
        raise CmgpipeError(f"{p}: no such file")
    return Pipeline.from_yaml(p.read_text())


@cli.command()
@click.argument("pipeline_file", type=click.Path(dir_okay=False))
@click.option("-o", "--out", "out_dir", type=click.Path(file_okay=False), help="Write outputs and report here.")
@common_options
def run(pipeline_file, out_dir):
    """Run a pipeline described in YAML (steps: [{name, type, params}], seed)."""
    o = _opts(click.get_current_context().obj)
    pipe = _load_pipeline(pipeline_file)
    if click.get_current_context().get_parameter_source("seed").name != "DEFAULT":
        pipe.seed = o["seed"]
    state, report = pipe.run(progress=not o["quiet"] and sys.stderr.isatty())
    if out_dir:
        _write_outputs(Path(out_dir), state, report)
    if not o["quiet"]:
        click.echo(_metrics_table(report.metrics))


@cli.command()
@click.argument("pipeline_file", type=click.Path(dir_okay=False))
def validate(pipeline_file):
    """Check a pipeline YAML without running it."""
    pipe = _load_pipeline(pipeline_file)
    for name, stage in pipe.steps:
        click.echo(f"{name}: {stage.type_name} {stage.get_params()}")
    click.echo(f"ok: {len(pipe)} steps")


def split_estimators(text: str) -> list:
    """"pca:k=16,radius=0.1,jet,cmgnet" → ["pca:k=16,radius=0.1", "jet", "cmgnet"] (a ``key=value``
    token without ``:`` continues the previous estimator's parameters)."""
    out = []
    for tok in filter(None, (t.strip() for t in text.split(","))):
        if "=" in tok and ":" not in tok and out:
            out[-1] += "," + tok
        else:
            out.append(tok)
    return out


def _floats(text: str, what: str) -> list:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise CmgpipeError(f"{what}: expected comma-separated numbers, got {text!r}") from None


@cli.command()
@click.option("--shapes", required=True, help="Comma-separated built-in names, mesh files/folders, PCPNet list files.")
@click.option("--noise", default="0,0.00125,0.006,0.012", show_default=True, help="Noise levels (fractions of diagonal).")
@click.option("--estimators", default="pca:k=16,pca:k=64,jet", show_default=True,
              help="Comma-separated estimator specs, e.g. pca:k=16,jet,cmgnet:preset=fast,gt.")
@click.option("--density", default="none", show_default=True, help="Density variants: none,stripes,gradient.")
@click.option("--outliers", default="0", show_default=True, help="Outlier fractions, comma-separated.")
@click.option("--orient", type=click.Choice(["oracle", "mst", "viewpoint"]), default="oracle", show_default=True)
@click.option("--denoise", type=click.Choice(["off", "on", "both"]), default="off", show_default=True)
@click.option("--reconstructor", type=click.Choice(["open3d", "meshlab"]), default="open3d", show_default=True)
@click.option("--depth", type=int, default=8, show_default=True)
@click.option("--points", type=int, default=20_000, show_default=True)
@click.option("--downstream/--no-downstream", default=True, show_default=True, help="Reconstruct and score surfaces.")
@click.option("--jobs", type=int, default=1, show_default=True, help="Cells in parallel processes.")
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(file_okay=False))
@common_options
def compare(shapes, noise, estimators, density, outliers, orient, denoise, reconstructor, depth, points, downstream,
            jobs, out_dir):
    """Compare normal estimators on normal accuracy and downstream reconstruction (resumable)."""
    from pipeline.compare import build_grid, expand_shapes, run_grid, write_tables
    from pipeline.plots import make_plots, write_html

    o = _opts(click.get_current_context().obj)
    dens = [None if d.strip() in ("none", "") else d.strip() for d in density.split(",")]
    cells = build_grid(expand_shapes([s for s in shapes.split(",") if s.strip()]), _floats(noise, "--noise"),
                       split_estimators(estimators), dens, _floats(outliers, "--outliers"), orient,
                       {"off": [False], "on": [True], "both": [False, True]}[denoise], reconstructor, depth, points,
                       o["seed"], downstream)
    rows = run_grid(cells, out_dir, jobs=jobs, progress=not o["quiet"] and sys.stderr.isatty())
    write_tables(rows, out_dir)
    write_html(rows, make_plots(rows, out_dir), out_dir)
    bad = [r for r in rows if r["status"] != "ok"]
    if not o["quiet"]:
        click.echo((Path(out_dir) / "summary.md").read_text())
        click.echo(f"wrote {out_dir}/results.csv, results.json, summary.md, report.html")
    if bad:
        for r in bad:
            click.echo(f"failed: {r['shape_name']} noise {r['noise']:g} {r['estimator']}: {r['error']}", err=True)
        click.echo(f"error: {len(bad)} of {len(rows)} cells failed", err=True)
        sys.exit(1)


def _register_optional_commands():
    from pipeline import cli_extra

    cli_extra.register(cli)


def main(argv=None):
    """Console entry point: turns user errors into one line and exit status 2."""
    _register_optional_commands()
    try:
        cli.main(args=argv, standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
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
