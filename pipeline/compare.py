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
from typing import List, Optional

import numpy as np

from pipeline.errors import CmgpipeError

log = logging.getLogger(__name__)
PGP_CURVE = list(range(0, 31))
NORMAL_KEYS = ("normal_rmse_deg", "normal_cnd_deg", "pgp5", "pgp10", "pgp15", "pgp20", "pgp25", "pgp30", "pgp_auc")
SURFACE_KEYS = ("cd", "smd", "hausdorff", "fscore", "orientation_error_rate")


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


def expand_shapes(specs: List[str]) -> List[str]:
    """Built-in names, mesh/cloud files, folders of meshes, PCPNet list files → list of shape specs."""
    from pipeline.io import MESH_SUFFIXES, read_list
    from stages.shapes import SHAPES

    out = []
    for spec in specs:
        p = Path(spec)
        if spec in SHAPES:
            out.append(spec)
        elif p.is_dir():
            found = sorted(str(f) for f in p.iterdir() if f.suffix.lower() in MESH_SUFFIXES)
            if not found:
                raise CmgpipeError(f"{p}: no meshes in this folder")
            out += found
        elif p.suffix == ".txt" and p.exists():
            folder = p.parent.parent if p.parent.name == "lists" else p.parent
            out += [str(folder / f"{n}.xyz") for n in read_list(p)]
        elif p.exists():
            out.append(str(p))
        else:
            raise CmgpipeError(f"unknown shape {spec!r}: not a built-in ({', '.join(SHAPES)}) nor an existing path")
    return out


def build_grid(shapes, noises, estimators, densities=(None,), outliers=(0.0,), orient="oracle", denoise=(False,),
               reconstructor="open3d", depth=8, points=20_000, seed=0, downstream=True) -> List[Cell]:
    from stages.normals import build_estimator, parse_estimator_spec

    for e in estimators:  # fail early on a bad estimator spec
        build_estimator(*parse_estimator_spec(e))
    return [Cell(s, float(n), d, float(o), e, orient, bool(dn), reconstructor, int(depth), int(points), int(seed),
                 downstream)
            for s, n, d, o, e, dn in itertools.product(shapes, noises, densities, outliers, estimators, denoise)]


def _load_steps(cell: Cell):
    from pipeline.io import is_mesh_file
    from pipeline.stage import stage_from_config as S
    from stages.shapes import SHAPES

    if cell.shape in SHAPES:
        steps = [("load", S("shape", {"shape": cell.shape, "points": cell.points}))]
    else:
        steps = [("load", S("read", {"path": cell.shape, "points": cell.points}))]
        if not is_mesh_file(cell.shape) and "_noise_white_" in Path(cell.shape).stem:
            return steps  # a PCPNet noisy shape: already corrupted
    if cell.noise or cell.density or cell.outliers:
        steps.append(("corrupt", S("corrupt", {"noise": cell.noise, "density": cell.density,
                                               "outliers": cell.outliers})))
    return steps


def run_cell(cell: Cell, out_dir: str) -> dict:
    """Run one cell; returns its result row (status ok or error). Writes mesh and arrays for plots."""
    from pipeline.composition import Pipeline
    from pipeline.stage import stage_from_config as S
    from stages.normals import parse_estimator_spec
    from stages.reference import closest_on_mesh, reference_normals
    from stages.score import pgp_curve, unoriented_angles_deg

    out = Path(out_dir)
    row = {"key": cell.key, **dataclasses.asdict(cell), "shape_name": cell.shape_name, "status": "ok", "error": ""}
    t0 = time.perf_counter()
    try:
        name, params = parse_estimator_spec(cell.estimator)
        steps = _load_steps(cell) + [("normals", S("normals", {"method": name, "params": params})),
                                     ("orient", S("orient", {"method": cell.orient})),
                                     ("score_normals", S("score_normals"))]
        state, rep = Pipeline(steps, seed=cell.seed).run()
        c = state.cloud
        ref = reference_normals(state, c.points)
        arrays = {"points": c.points}
        if ref is not None:
            valid = np.isfinite(ref).all(axis=1)
            err = np.full(len(c.points), np.nan)
            err[valid] = unoriented_angles_deg(c.normals[valid], ref[valid])
            row["pgp_curve"] = [float(v) for v in pgp_curve(err[valid], PGP_CURVE)]
            arrays["angle_err"] = err
        stages = list(rep.stages)
        if cell.downstream:
            down = ([("denoise", S("denoise"))] if cell.denoise else []) + [
                ("reconstruct", S("reconstruct", {"reconstructor": cell.reconstructor, "depth": cell.depth})),
                ("score", S("score", {"samples": max(20_000, cell.points)}))]
            state, rep2 = Pipeline(down, seed=cell.seed).run(state)
            stages += rep2.stages
            from pipeline.io import write_mesh

            write_mesh(out / "meshes" / f"{cell.key}.ply", state.mesh)
            if state.gt_mesh is not None:
                arrays["mesh_vertices"] = state.mesh.vertices
                arrays["mesh_dist"] = closest_on_mesh(state.gt_mesh, state.mesh.vertices)[0] / state.unit
        row.update({k: float(v) for k, v in state.metrics.items() if isinstance(v, (int, float))})
        row["seconds"] = {s.name: s.seconds for s in stages}
        row["normals_seconds"] = row["seconds"].get("normals")
        rng = np.random.default_rng(0)
        keep = rng.choice(len(c.points), size=min(20_000, len(c.points)), replace=False)
        np.savez_compressed(out / "cells" / f"{cell.key}.npz",
                            **{k: (v[keep] if k in ("points", "angle_err") else v) for k, v in arrays.items()})
    except Exception as e:  # a failing cell is recorded, not fatal
        row["status"] = "error"
        row["error"] = f"{type(e).__name__}: {e}".splitlines()[0]
        log.debug("cell %s failed:\n%s", cell.key, traceback.format_exc())
    row["total_seconds"] = time.perf_counter() - t0
    from pipeline.composition import package_versions
    from pipeline.io import write_text

    row["versions"] = package_versions()
    write_text(out / "cells" / f"{cell.key}.json", json.dumps(row, indent=1))
    return row


def finished(out: Path, cell: Cell) -> Optional[dict]:
    f = out / "cells" / f"{cell.key}.json"
    if f.exists():
        try:
            row = json.loads(f.read_text())
        except json.JSONDecodeError:
            return None
        return row if row.get("status") == "ok" else None
    return None


def run_grid(cells: List[Cell], out_dir, jobs: int = 1, progress: bool = True) -> List[dict]:
    """Run every cell not finished yet (in ``jobs`` processes) → all rows in grid order."""
    from tqdm.auto import tqdm

    out = Path(out_dir)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    (out / "meshes").mkdir(parents=True, exist_ok=True)
    rows = {c.key: finished(out, c) for c in cells}
    todo = [c for c in cells if rows[c.key] is None]
    log.info("%d cells, %d already finished", len(cells), len(cells) - len(todo))
    bar = tqdm(total=len(cells), initial=len(cells) - len(todo), unit="cell", disable=not progress)
    if jobs <= 1:
        for c in todo:
            rows[c.key] = run_cell(c, str(out))
            bar.update(1)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as ex:
            futs = {ex.submit(run_cell, c, str(out)): c for c in todo}
            for f in as_completed(futs):
                rows[futs[f].key] = f.result()
                bar.update(1)
    bar.close()
    return [rows[c.key] for c in cells]


CSV_COLUMNS = ["key", "shape", "shape_name", "noise", "density", "outliers", "estimator", "orient", "denoise",
               "reconstructor", "depth", "points", "seed", "status", "error", *NORMAL_KEYS, *SURFACE_KEYS,
               "normals_seconds", "total_seconds"]


def write_tables(rows: List[dict], out_dir) -> None:
    """results.csv, results.json and summary.md (paper-style tables)."""
    from pipeline.io import atomic_path, write_text

    out = Path(out_dir)
    with atomic_path(out / "results.csv") as tmp:
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=CSV_COLUMNS, extrasaction="ignore")
            w.writeheader()
            for r in rows:
                w.writerow({k: r.get(k, "") for k in CSV_COLUMNS})
    write_text(out / "results.json", json.dumps(rows, indent=1))
    write_text(out / "summary.md", summary_markdown(rows))


def _mean(vals):
    vals = [v for v in vals if v is not None and np.isfinite(v)]
    return float(np.mean(vals)) if vals else float("nan")


def paper_table(rows: List[dict], metric: str, fmt: str = "{:.2f}") -> str:
    """Rows: estimators; columns: noise levels; cell = mean of ``metric`` over shapes (ok cells)."""
    ok = [r for r in rows if r["status"] == "ok"]
    ests = list(dict.fromkeys(r["estimator"] for r in rows))
    noises = sorted({r["noise"] for r in rows})
    head = f"| {metric} | " + " | ".join(f"σ={n:g}" for n in noises) + " | mean |"
    lines = [head, "|" + "---|" * (len(noises) + 2)]
    for e in ests:
        vals = [_mean([r.get(metric) for r in ok if r["estimator"] == e and r["noise"] == n]) for n in noises]
        lines.append(f"| {e} | " + " | ".join(fmt.format(v) for v in vals) + f" | {fmt.format(_mean(vals))} |")
    return "\n".join(lines)


def summary_markdown(rows: List[dict]) -> str:
    ok = [r for r in rows if r["status"] == "ok"]
    bad = [r for r in rows if r["status"] != "ok"]
    shapes = sorted({r["shape_name"] for r in rows})
    orient = sorted({r["orient"] for r in rows})
    parts = [f"# Normal estimator comparison\n\n{len(ok)} cells ok, {len(bad)} failed. Shapes: {', '.join(shapes)}. "
             f"Orientation: {', '.join(orient)} (oracle = sign from ground truth, so downstream numbers compare the "
             "estimators' directions, not their orientation). Values are means over shapes.\n"]
    for metric, fmt in (("normal_cnd_deg", "{:.2f}"), ("normal_rmse_deg", "{:.2f}"), ("pgp_auc", "{:.3f}"),
                        ("smd", "{:.5f}"), ("cd", "{:.2e}"), ("fscore", "{:.3f}"), ("normals_seconds", "{:.2f}")):
        if any(metric in r for r in ok):
            parts.append(f"## {metric}\n\n" + paper_table(rows, metric, fmt) + "\n")
    if bad:
        parts.append("## Failed cells\n\n" + "\n".join(f"- {r['shape_name']} σ={r['noise']:g} {r['estimator']}: {r['error']}"
                                                      for r in bad) + "\n")
    return "\n".join(parts)
