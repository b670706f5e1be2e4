"""``cmgpipe compare``: normal estimators side by side on normal accuracy and downstream quality.

A grid of cells (shape × corruption × estimator × downstream setting). Every estimator sees the
same seeded noisy sample of a shape. Each finished cell is stored under ``OUT/cells/<key>.json``
(key = hash of its configuration and inputs), so a rerun skips it; a failing cell records its
error and the run goes on. Outputs: results.csv / results.json, summary.md, plots, report.html.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import itertools
import json
import logging
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np

from cmgpipe.app import recipes
from cmgpipe.core import pcpnet
from cmgpipe.core.composition import Pipeline
from cmgpipe.core.errors import CmgpipeError, ConfigError
from cmgpipe.core.executors import run_pending
from cmgpipe.core.io import MESH_READERS, atomic_path, suffixes, write_mesh, write_text
from cmgpipe.core.metric_table import METRICS, by_family
from cmgpipe.core.registry import ESTIMATORS, ORIENTERS, OUTLIER_FILTERS, RECONSTRUCTORS, parameter_names
from cmgpipe.core.report import package_versions
from cmgpipe.core.specs import number_list, parse_spec, split_specs
from cmgpipe.geometry.closest import closest_on_mesh
from cmgpipe.geometry.metrics import pgp_curve
from cmgpipe.geometry.shapes import SHAPES

log = logging.getLogger(__name__)
PGP_CURVE = list(range(0, 31))
NORMAL_KEYS = tuple(by_family("normals"))
SURFACE_KEYS = (
    "cd",
    "smd",
    "hausdorff",
    "fscore",
    "fscore_t005",
    "fscore_t002",
    "orientation_error_rate",
    "orientation_flip_rate",
)
TABLE_METRICS = (
    "normal_cnd_deg",
    "normal_rmse_deg",
    "pgp_auc",
    "orientation_error_rate",
    "orientation_flip_rate",
    "orientation_uncertainty",
    "smd",
    "cd",
    "hausdorff",
    "fscore",
    "fscore_t005",
    "fscore_t002",
    "normals_seconds",
)
SHAPE_METRICS = ("normal_cnd_deg", "smd", "fscore_t002")  # per-shape tables and heatmaps


def depth_params(reconstructor: str, depth: int) -> dict:
    """``{"depth": depth}`` for the reconstructors that take a depth, else nothing."""
    return {"depth": depth} if "depth" in parameter_names(RECONSTRUCTORS.get(reconstructor)) else {}


@dataclass(frozen=True)
class Cell:
    """One configuration of the grid (all fields are JSON scalars)."""

    shape: str
    noise: float
    density: Optional[str]
    outliers: float
    estimator: str
    orient: str
    denoise: bool
    reconstructor: str
    depth: int
    points: int
    seed: int
    downstream: bool = True
    scan: int = 0
    outlier_filter: str = "robust"

    def input_identity(self) -> str:
        p = Path(self.shape)
        if p.exists():
            st = p.stat()
            return f"{p.resolve()}:{st.st_size}:{int(st.st_mtime)}"
        return f"builtin:{self.shape}"

    @property
    def key(self) -> str:
        blob = json.dumps({**dataclasses.asdict(self), "input": self.input_identity()}, sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:16]

    @property
    def shape_name(self) -> str:
        return Path(self.shape).stem if Path(self.shape).suffix else self.shape

    def pipeline(self) -> Pipeline:
        """The cell's run, from the same recipes as ``cmgpipe reconstruct``."""
        name, params = parse_spec(self.estimator)
        steps = recipes.load_steps(
            self.shape,
            self.points,
            noise=self.noise,
            density=self.density,
            outliers=self.outliers,
            scan=self.scan,
        )
        steps += recipes.outlier_steps(*parse_spec(self.outlier_filter))
        steps += recipes.normal_steps(name, params, self.orient)
        if self.downstream:
            steps += recipes.surface_steps(
                self.denoise,
                None,
                self.reconstructor,
                depth_params(self.reconstructor, self.depth),
                samples=max(20_000, self.points),
            )
        return Pipeline(steps, seed=self.seed)


def expand_shapes(specs: List[str]) -> List[str]:
    """Built-in names, mesh/cloud files, folders of meshes, PCPNet list files → list of shape specs."""
    mesh_suffixes = suffixes(MESH_READERS)
    out = []
    for spec in specs:
        p = Path(spec)
        if spec in SHAPES:
            out.append(spec)
        elif p.is_dir():
            found = sorted(str(f) for f in p.iterdir() if f.suffix.lower() in mesh_suffixes)
            if not found:
                raise CmgpipeError(f"{p}: no meshes in this folder")
            out += found
        elif p.suffix == ".txt" and p.exists():
            out += [str(f) for f in pcpnet.list_shapes(p)]
        elif p.exists():
            out.append(str(p))
        else:
            raise CmgpipeError(
                f"unknown shape {spec!r}: not a built-in ({', '.join(SHAPES)}) nor an existing path"
            )
    return out


@dataclass(frozen=True)
class Grid:
    """The axes of a comparison; ``cells()`` is their product, in order."""

    shapes: Tuple[str, ...]
    noises: Tuple[float, ...]
    estimators: Tuple[str, ...]
    densities: Tuple[Optional[str], ...] = (None,)
    outliers: Tuple[float, ...] = (0.0,)
    orients: Tuple[str, ...] = ("oracle",)
    denoise: Tuple[bool, ...] = (False,)
    reconstructor: str = "open3d"
    depth: int = 8
    points: int = 20_000
    seed: int = 0
    downstream: bool = True
    scan: int = 0
    outlier_filter: str = "robust"

    def __post_init__(self):
        for axis in ("shapes", "noises", "estimators", "densities", "outliers", "orients", "denoise"):
            if not getattr(self, axis):
                raise ConfigError(f"compare: no {axis} given")
        for e in self.estimators:  # fail early on a bad estimator spec
            ESTIMATORS.build(*parse_spec(e))
        for o in self.orients:
            ORIENTERS.build(o)
        OUTLIER_FILTERS.build(*parse_spec(self.outlier_filter))
        RECONSTRUCTORS.build(self.reconstructor, depth_params(self.reconstructor, self.depth))
        bad = [d for d in self.densities if d not in (None, "stripes", "gradient")]
        if bad:
            raise ConfigError(f"compare: unknown density {bad[0]!r}; valid: none, stripes, gradient")

    @classmethod
    def from_options(
        cls,
        shapes: str,
        noise: str,
        estimators: str,
        density: str = "none",
        outliers: str = "0",
        orient: str = "oracle",
        denoise: str = "off",
        **kw,
    ) -> "Grid":
        """The grid from the CLI's comma-separated option strings."""
        return cls(
            shapes=tuple(expand_shapes([s.strip() for s in shapes.split(",") if s.strip()])),
            noises=tuple(number_list(noise, "--noise", minimum=0)),
            estimators=tuple(split_specs(estimators)),
            densities=tuple(None if d.strip() in ("none", "") else d.strip() for d in density.split(",")),
            outliers=tuple(number_list(outliers, "--outliers", minimum=0)),
            orients=tuple(o.strip() for o in orient.split(",") if o.strip()),
            denoise=tuple({"off": [False], "on": [True], "both": [False, True]}[denoise]),
            **kw,
        )

    def cells(self) -> List[Cell]:
        return [
            Cell(
                s,
                float(n),
                d,
                float(o),
                e,
                orient,
                bool(dn),
                self.reconstructor,
                int(self.depth),
                int(self.points),
                int(self.seed),
                self.downstream,
                int(self.scan),
                self.outlier_filter,
            )
            for s, n, d, o, e, orient, dn in itertools.product(
                self.shapes,
                self.noises,
                self.densities,
                self.outliers,
                self.estimators,
                self.orients,
                self.denoise,
            )
        ]


def run_cell(cell: Cell, out_dir: str) -> dict:
    """Run one cell; returns its result row (status ok or error). Writes mesh and arrays for plots."""
    out = Path(out_dir)
    row = {
        "key": cell.key,
        **dataclasses.asdict(cell),
        "shape_name": cell.shape_name,
        "status": "ok",
        "error": "",
    }
    t0 = time.perf_counter()
    try:
        warm_up(cell.estimator)
        state, rep = cell.pipeline().run()
        c = state.cloud
        arrays = {"points": c.points}
        if "angle_error_deg" in state.extras:
            err, q = state.extras["angle_error_deg"], state.extras["angle_error_index"]
            row["pgp_curve"] = [float(v) for v in pgp_curve(err[np.isfinite(err)], PGP_CURVE)]
            arrays = {"points": c.points[q], "angle_err": err}
        if cell.downstream:
            write_mesh(out / "meshes" / f"{cell.key}.ply", state.mesh)
            if state.gt_mesh is not None:
                arrays["mesh_vertices"] = state.mesh.vertices
                arrays["mesh_dist"] = closest_on_mesh(state.gt_mesh, state.mesh.vertices)[0] / state.unit
        row.update({k: float(v) for k, v in state.metrics.items() if isinstance(v, (int, float))})
        row["seconds"] = {s.name: s.seconds for s in rep.stages}
        row["normals_seconds"] = row["seconds"].get("normals")
        rng = np.random.default_rng(0)
        n = len(arrays["points"])
        keep = rng.choice(n, size=min(20_000, n), replace=False)
        np.savez_compressed(
            out / "cells" / f"{cell.key}.npz",
            **{k: (v[keep] if k in ("points", "angle_err") else v) for k, v in arrays.items()},
        )
    except Exception as e:  # a failing cell is recorded, not fatal
        row["status"] = "error"
        row["error"] = f"{type(e).__name__}: {e}".splitlines()[0]
        log.debug("cell %s failed:\n%s", cell.key, traceback.format_exc())
    row["total_seconds"] = time.perf_counter() - t0
    row["versions"] = package_versions()
    write_text(out / "cells" / f"{cell.key}.json", json.dumps(row, indent=1))
    return row


def warm_up(spec: str) -> None:
    """Run the estimator once on 512 points of a sphere, untimed, so that ``normals_seconds`` leaves out
    first-call costs (imports, weight loading, native kernel builds)."""
    from cmgpipe.stages.normals import build_estimator

    name, params = parse_spec(spec)
    est = build_estimator(name, params, "cpu" if "device" not in params else None)
    if getattr(est, "needs_reference", False):
        return
    p = np.random.default_rng(0).normal(size=(512, 3))
    est.estimate((p / np.linalg.norm(p, axis=1, keepdims=True)).astype(np.float32))


def finished(out: Path, cell: Cell) -> Optional[dict]:
    f = out / "cells" / f"{cell.key}.json"
    if f.exists():
        try:
            row = json.loads(f.read_text())
        except json.JSONDecodeError:
            return None
        return row if row.get("status") == "ok" else None
    return None


def run_grid(cells: List[Cell], out_dir, executor=None, progress: bool = True) -> List[dict]:
    """Run every cell not finished yet (on ``executor``, default this process) → all rows in grid order."""
    out = Path(out_dir)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    (out / "meshes").mkdir(parents=True, exist_ok=True)
    rows = {c.key: finished(out, c) for c in cells}
    todo = {c.key: (c, str(out)) for c in cells if rows[c.key] is None}
    log.info("%d cells, %d already finished", len(cells), len(cells) - len(todo))
    for key, ok, row in run_pending(run_cell, todo, len(cells), "cell", executor, progress):
        rows[key] = row if ok else _lost_row(todo[key][0], row)
    return [rows[c.key] for c in cells]


def _lost_row(cell: Cell, error: BaseException) -> dict:
    """The row of a cell whose worker was lost (run_cell records its own errors)."""
    return {
        "key": cell.key,
        **dataclasses.asdict(cell),
        "shape_name": cell.shape_name,
        "status": "error",
        "error": f"{type(error).__name__}: {error}".splitlines()[0],
    }


CSV_COLUMNS = [
    "key",
    "shape",
    "shape_name",
    "noise",
    "density",
    "outliers",
    "estimator",
    "orient",
    "denoise",
    "reconstructor",
    "depth",
    "points",
    "seed",
    "status",
    "error",
    *NORMAL_KEYS,
    *SURFACE_KEYS,
    "normals_seconds",
    "total_seconds",
]


def write_tables(rows: List[dict], out_dir, info: Optional[dict] = None) -> None:
    """results.csv, results.json, summary.md (the run's header, then paper-style tables) and run.json
    (``info``: what was run)."""
    out = Path(out_dir)
    with atomic_path(out / "results.csv") as tmp:
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=CSV_COLUMNS, extrasaction="ignore")
            w.writeheader()
            for r in rows:
                w.writerow({k: r.get(k, "") for k in CSV_COLUMNS})
    write_text(out / "results.json", json.dumps(rows, indent=1))
    write_text(out / "run.json", json.dumps(info or {}, indent=1))
    write_text(out / "summary.md", summary_markdown(rows, info))


def run_info(grid: "Grid", command: Optional[List[str]] = None) -> dict:
    """What a comparison ran: the command, the date, the grid's axes and settings, the versions."""
    import datetime
    import shlex

    return {
        "command": shlex.join(command) if command else "",
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "shapes": [Path(s).name for s in grid.shapes],
        "points": grid.points,
        "noises": list(grid.noises),
        "densities": [d or "none" for d in grid.densities],
        "outliers": list(grid.outliers),
        "scan_views": grid.scan,
        "estimators": list(grid.estimators),
        "orientation": list(grid.orients),
        "denoise": ["on" if d else "off" for d in grid.denoise],
        "reconstructor": grid.reconstructor if grid.downstream else "none",
        "depth": grid.depth,
        "seed": grid.seed,
        "versions": package_versions(),
    }


def header_lines(info: Optional[dict]) -> List[str]:
    """``- key: value`` lines of the run's header (empty without info)."""
    if not info:
        return []
    keys = [
        ("command", "command"),
        ("date", "date"),
        ("shapes", "shapes"),
        ("points", "points per cloud"),
        ("noises", "noise σ (fraction of diagonal)"),
        ("densities", "density"),
        ("outliers", "outliers (fraction)"),
        ("scan_views", "simulated scanners (0: area samples)"),
        ("estimators", "estimators"),
        ("orientation", "orientation"),
        ("denoise", "denoising"),
        ("reconstructor", "reconstructor"),
        ("depth", "Poisson depth"),
        ("seed", "seed"),
    ]
    out = []
    for key, label in keys:
        if key in info:
            v = info[key]
            out.append(f"- {label}: {', '.join(map(str, v)) if isinstance(v, list) else v}")
    if info.get("versions"):
        out.append("- versions: " + ", ".join(f"{k} {v}" for k, v in info["versions"].items()))
    return out


def _mean(vals):
    vals = [v for v in vals if v is not None and np.isfinite(v)]
    return float(np.mean(vals)) if vals else float("nan")


def series_label(rows: List[dict]):
    """row → its series name: the estimator, with the orientation when the rows hold several."""
    several = len({r.get("orient") for r in rows}) > 1
    return lambda r: f"{r['estimator']} | {r.get('orient')}" if several else r["estimator"]


def _best(values: List[float], better: str) -> Optional[int]:
    finite = [(v, i) for i, v in enumerate(values) if v == v]
    if len(finite) < 2 or better not in ("lower", "higher"):
        return None
    return (min if better == "lower" else max)(finite)[1]


def marked_table(
    title: str, columns: List[str], series: List[str], grid: List[List[float]], metric: str
) -> str:
    """A markdown table (``series`` × ``columns`` of values, plus their mean) with the best value of each
    column in bold."""
    m = METRICS[metric]
    body = [row + [_mean(row)] for row in grid]
    cols = columns + ["mean"]
    best = [_best([row[j] for row in body], m.better) for j in range(len(cols))]
    lines = [f"| {title} | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 1)]
    for i, (name, row) in enumerate(zip(series, body)):
        cells = [f"**{m.format(v)}**" if best[j] == i else m.format(v) for j, v in enumerate(row)]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def paper_table(rows: List[dict], metric: str) -> str:
    """Rows: estimators (× orientations); columns: noise levels; cell = mean of ``metric`` over shapes;
    the best of each column in bold."""
    label = series_label(rows)
    ok = [r for r in rows if r["status"] == "ok"]
    ests = list(dict.fromkeys(label(r) for r in rows))
    noises = sorted({r["noise"] for r in rows})
    grid = [
        [_mean([r.get(metric) for r in ok if label(r) == e and r["noise"] == n]) for n in noises]
        for e in ests
    ]
    return marked_table(metric, [f"σ={n:g}" for n in noises], ests, grid, metric)


def shape_table(rows: List[dict], metric: str) -> str:
    """Rows: estimators; columns: shapes; cell = mean of ``metric`` over the noise levels; best in bold."""
    label = series_label(rows)
    ok = [r for r in rows if r["status"] == "ok"]
    ests = list(dict.fromkeys(label(r) for r in rows))
    shapes = list(dict.fromkeys(r["shape_name"] for r in rows))
    grid = [
        [_mean([r.get(metric) for r in ok if label(r) == e and r["shape_name"] == s]) for s in shapes]
        for e in ests
    ]
    return marked_table(metric, shapes, ests, grid, metric)


def metric_heading(metric: str) -> str:
    """``label (key)``, its definition, unit and better direction, as a paragraph."""
    m = METRICS[metric]
    unit = f"{m.unit}; " if m.unit else ""
    return f"{m.definition} ({unit}{m.better} is better)."


def summary_markdown(rows: List[dict], info: Optional[dict] = None) -> str:
    ok = [r for r in rows if r["status"] == "ok"]
    bad = [r for r in rows if r["status"] != "ok"]
    shapes = sorted({r["shape_name"] for r in rows})
    orient = sorted({r["orient"] for r in rows})
    parts = ["# Normal estimator comparison\n", *header_lines(info), ""]
    parts.append(
        f"{len(ok)} cells ok, {len(bad)} failed. Shapes: {', '.join(shapes)}. "
        f"Orientation: {', '.join(orient)} (oracle = sign from ground truth, so downstream numbers "
        "compare the estimators' directions, not their orientation). Angles are unoriented, in degrees; "
        "lengths are fractions of the GT bounding-box diagonal. Tables by noise level are means over "
        "shapes, tables by shape means over noise levels; the best value of each column is in bold. "
        "normals_seconds leaves out a warm-up run of each estimator.\n"
    )
    for metric in TABLE_METRICS:
        if any(metric in r for r in ok):
            parts.append(
                f"## {metric}: {METRICS[metric].label}\n\n{metric_heading(metric)}\n\n"
                + paper_table(rows, metric)
                + "\n"
            )
    if len(shapes) > 1:
        for metric in SHAPE_METRICS:
            if any(metric in r for r in ok):
                parts.append(f"## {metric} by shape\n\n" + shape_table(rows, metric) + "\n")
    if bad:
        parts.append(
            "## Failed cells\n\n"
            + "\n".join(f"- {r['shape_name']} σ={r['noise']:g} {r['estimator']}: {r['error']}" for r in bad)
            + "\n"
        )
    return "\n".join(parts)


def summary_json(rows: List[dict], out_dir) -> dict:
    """The comparison in one object: cell counts, the mean of every table metric per series, the files."""
    label = series_label(rows)
    ok = [r for r in rows if r["status"] == "ok"]
    means = {
        e: {
            m: _mean([r.get(m) for r in ok if label(r) == e])
            for m in TABLE_METRICS
            if any(m in r for r in ok)
        }
        for e in dict.fromkeys(label(r) for r in rows)
    }
    means = {e: {m: (None if v != v else v) for m, v in ms.items()} for e, ms in means.items()}
    files = ("results.csv", "results.json", "summary.md", "report.html", "run.json")
    return {
        "cells": len(rows),
        "ok": len(ok),
        "failed": len(rows) - len(ok),
        "means": means,
        "outputs": [str(Path(out_dir) / f) for f in files],
    }
