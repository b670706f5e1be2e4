"""``cmgpipe batch``: the same work on many scans, on any executor, resumable.

Each scan's outputs go to ``OUT/scans/<name>/`` (mesh.ply, points.ply, report.json, written as one set)
and its result row to ``OUT/rows/<name>.json``, both by the task itself, so a killed batch (client or
worker) loses no finished scan. A scan whose row holds the same key — sha256 of the input file and of the
work's configuration — is skipped on a rerun. A failing scan's row records its one-line error.
"""

from __future__ import annotations

import csv
import glob
import hashlib
import json
import logging
import os
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from cmgpipe.app import recipes
from cmgpipe.core.composition import Pipeline
from cmgpipe.core.errors import CmgpipeError, ConfigError
from cmgpipe.core.executors import run_pending
from cmgpipe.core.io import (
    CLOUD_READERS,
    MESH_READERS,
    atomic_folder,
    atomic_path,
    file_sha256,
    suffixes,
    write_cloud,
    write_mesh,
    write_text,
)
from cmgpipe.core.metric_table import METRICS
from cmgpipe.core.report import package_versions
from cmgpipe.core.resources import PeakRSS

log = logging.getLogger(__name__)
OUTPUTS = ("mesh.ply", "points.ply", "report.json")
LIST_SUFFIXES = (".lst", ".list")
ROW_METRICS = (
    "cd",
    "smd",
    "hausdorff",
    "fscore",
    "normal_cnd_deg",
    "normal_rmse_deg",
    "orientation_error_rate",
    "orientation_flip_rate",
    "orientation_uncertainty",  # this and the next need no ground truth
    "outliers_removed",
)


def scan_suffixes() -> tuple:
    return tuple(sorted(set(suffixes(CLOUD_READERS)) | set(suffixes(MESH_READERS))))


def expand_inputs(specs: Sequence[str]) -> List[Path]:
    """Files, folders (searched recursively by known suffix), globs and list files (``.lst``/``.list``:
    one path per line, relative to the list) → sorted unique scan paths."""
    known = scan_suffixes()
    found: List[Path] = []
    for spec in specs:
        p = Path(spec)
        if p.is_dir():
            hits = sorted(f for f in p.rglob("*") if f.is_file() and f.suffix.lower() in known)
            if not hits:
                raise CmgpipeError(f"{p}: no scans ({', '.join(known)}) in this folder")
            found += hits
        elif p.is_file() and p.suffix.lower() in LIST_SUFFIXES:
            for n, line in enumerate(p.read_text().splitlines(), 1):
                line = line.strip()
                if line and not line.startswith("#"):
                    f = (p.parent / line) if not Path(line).is_absolute() else Path(line)
                    if not f.is_file():
                        raise CmgpipeError(f"{p}:{n}: {line}: no such file")
                    found.append(f)
        elif p.is_file():
            found.append(p)
        elif glob.has_magic(spec):
            hits = sorted(Path(f) for f in glob.glob(spec, recursive=True) if Path(f).is_file())
            if not hits:
                raise CmgpipeError(f"{spec}: the pattern matches no file")
            found += hits
        else:
            raise CmgpipeError(f"{spec}: no such file or folder")
    unique = list(dict.fromkeys(f.resolve() for f in found))
    if not unique:
        raise CmgpipeError("no scans given")
    return unique


def scan_names(paths: Sequence[Path]) -> List[str]:
    """Output folder names: the file's stem, with as many parent folders as it takes to be unique."""
    names = [p.stem for p in paths]
    depth = 1
    while len(set(names)) < len(names) and depth < 32:
        dup = {n for n in names if names.count(n) > 1}
        names = [
            "__".join(p.with_suffix("").parts[-depth - 1 :]) if n in dup else n for n, p in zip(names, paths)
        ]
        depth += 1
    return names


def gt_for(scan: Path, gt: Optional[str], pattern: Optional[str]) -> Optional[str]:
    """The scan's ground-truth mesh: ``gt`` for all, or ``pattern`` with ``{stem}``, ``{name}`` (file
    name) and ``{parent}`` (its folder) filled in; a pattern naming a missing file is an error."""
    if pattern:
        try:
            f = Path(pattern.format(stem=scan.stem, name=scan.name, parent=str(scan.parent)))
        except (KeyError, IndexError, ValueError) as e:
            raise CmgpipeError(
                f"--gt-pattern {pattern!r}: use {{stem}}, {{name}} or {{parent}} ({e})"
            ) from None
        return str(f)
    return gt


def cached_sha256(path: Path, cache: Dict[str, str]) -> str:
    """``file_sha256``, remembered in ``cache`` by (path, size, mtime): a GT mesh shared by many scans is
    hashed once."""
    st = path.stat()
    tag = f"{path}:{st.st_size}:{st.st_mtime_ns}"
    if tag not in cache:
        cache[tag] = file_sha256(path)
    return cache[tag]


@dataclass(frozen=True)
class ScanJob:
    """One scan's work. ``work`` is JSON data: ``{"reconstruct": {...}}`` (keyword arguments of
    ``recipes.reconstruct_pipeline``) or ``{"pipeline": {...}}`` (a pipeline config whose read step gets
    the scan)."""

    path: str
    name: str
    gt: Optional[str]
    work: dict
    seed: int
    key: str

    def pipeline(self) -> Pipeline:
        if "pipeline" in self.work:
            return scan_pipeline(self.work["pipeline"], self.path, self.gt)
        return recipes.reconstruct_pipeline(self.path, gt=self.gt, seed=self.seed, **self.work["reconstruct"])


def scan_pipeline(config: dict, path: str, gt: Optional[str]) -> Pipeline:
    """A pipeline config (``Pipeline.from_config``'s form) run on one scan: its first step, when it is a
    ``read``, reads the scan (and the GT; its path may be left out); else a ``read`` step is put first."""
    if not isinstance(config, dict) or not isinstance(config.get("steps"), list) or not config["steps"]:
        raise ConfigError("a pipeline is a mapping with a non-empty 'steps' list")
    read = {"path": path, **({"gt": gt} if gt else {})}
    steps = [dict(s) if isinstance(s, dict) else s for s in config["steps"]]
    first = steps[0]
    if isinstance(first, dict) and first.get("type") == "read":
        first["params"] = {**(first.get("params") or {}), **read}
    else:
        steps.insert(0, {"name": "load", "type": "read", "params": read})
    return Pipeline.from_config({**config, "steps": steps})


def make_jobs(
    paths: Sequence[Path], work: dict, seed: int, gt: Optional[str] = None, gt_pattern: Optional[str] = None
) -> List[ScanJob]:
    """A job per scan; the key is sha256(input bytes) + sha256(work, GT bytes, seed)."""
    cache: Dict[str, str] = {}
    jobs = []
    for path, name in zip(paths, scan_names(paths)):
        g = gt_for(path, gt, gt_pattern)
        gt_hash = cached_sha256(Path(g), cache) if g and Path(g).is_file() else str(g)
        blob = json.dumps({"work": work, "seed": seed, "gt": gt_hash}, sort_keys=True)
        key = cached_sha256(path, cache)[:16] + hashlib.sha256(blob.encode()).hexdigest()[:16]
        jobs.append(ScanJob(str(path), name, g, work, seed, key))
    return jobs


def run_scan(job: ScanJob, out_dir: str) -> dict:
    """Run one scan (on a worker): writes its outputs and its row; returns the row."""
    out = Path(out_dir)
    row = {
        "name": job.name,
        "input": job.path,
        "gt": job.gt or "",
        "key": job.key,
        "status": "ok",
        "error": "",
    }
    t0 = time.perf_counter()
    with PeakRSS() as mem:
        try:
            if job.gt and not Path(job.gt).is_file():
                raise CmgpipeError(f"ground truth {job.gt}: no such file")
            state, report = job.pipeline().run()
            with atomic_folder(out / "scans" / job.name, OUTPUTS) as tmp:
                if state.mesh is not None:
                    write_mesh(tmp / "mesh.ply", state.mesh)
                if state.cloud is not None:
                    write_cloud(tmp / "points.ply", state.cloud)
                write_text(tmp / "report.json", report.to_json())
            row["points"] = len(state.cloud) if state.cloud is not None else 0
            row.update({k: float(v) for k, v in state.metrics.items() if isinstance(v, (int, float))})
            row["seconds"] = {s.name: round(s.seconds, 4) for s in report.stages}
        except Exception as e:  # a failing scan is recorded, the batch goes on
            row["status"] = "error"
            row["error"] = str(e).splitlines()[0] if isinstance(e, CmgpipeError) else _line(e)
            log.debug("scan %s failed:\n%s", job.name, traceback.format_exc())
    row["total_seconds"] = round(time.perf_counter() - t0, 4)
    row["peak_rss_mb"] = round(mem.peak_mb, 1)
    row["worker_pid"] = os.getpid()
    row["versions"] = package_versions()
    write_text(out / "rows" / f"{job.name}.json", json.dumps(row, indent=1))
    return row


def finished(out: Path, job: ScanJob) -> Optional[dict]:
    """The row of a finished scan with the same key, else None."""
    f = out / "rows" / f"{job.name}.json"
    try:
        row = json.loads(f.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    ok = row.get("status") == "ok" and row.get("key") == job.key
    return row if ok and (out / "scans" / job.name / "report.json").exists() else None


def run_batch(jobs: List[ScanJob], out_dir, executor=None, progress: bool = True) -> List[dict]:
    """Run every scan not finished yet → rows in input order."""
    out = Path(out_dir)
    (out / "rows").mkdir(parents=True, exist_ok=True)
    rows = {j.name: finished(out, j) for j in jobs}
    todo = {j.name: (j, str(out)) for j in jobs if rows[j.name] is None}
    log.info("%d scans, %d already finished", len(jobs), len(jobs) - len(todo))
    for name, ok, row in run_pending(run_scan, todo, len(jobs), "scan", executor, progress):
        if not ok:  # the worker was lost (run_scan records its own errors)
            job = todo[name][0]
            row = {"name": name, "input": job.path, "key": job.key, "status": "error", "error": _line(row)}
        rows[name] = row
    return [rows[j.name] for j in jobs]


def _line(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}".splitlines()[0]


CSV_COLUMNS = ["name", "input", "status", "error", "points", *ROW_METRICS, "total_seconds", "peak_rss_mb"]


def stage_names(rows: List[dict]) -> List[str]:
    return list(dict.fromkeys(k for r in rows for k in r.get("seconds", {})))


def write_results(rows: List[dict], out_dir) -> None:
    """results.csv (a row per scan, seconds per stage as ``seconds_<stage>``), results.json, summary.md
    and report.html."""
    from cmgpipe.app.plots import write_batch_html

    out = Path(out_dir)
    stages = stage_names(rows)
    cols = CSV_COLUMNS + [f"seconds_{s}" for s in stages]
    with atomic_path(out / "results.csv") as tmp:
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
            w.writeheader()
            for r in rows:
                flat = {**r, **{f"seconds_{s}": r.get("seconds", {}).get(s, "") for s in stages}}
                w.writerow({k: flat.get(k, "") for k in cols})
    write_text(out / "results.json", json.dumps(rows, indent=1))
    write_text(out / "summary.md", summary_markdown(rows))
    write_batch_html(rows, summary_markdown(rows), out)


def summary_markdown(rows: List[dict]) -> str:
    """A table of every scan, then the mean of each metric over the scans that finished."""
    ok = [r for r in rows if r["status"] == "ok"]
    metrics = [m for m in ROW_METRICS if any(r.get(m) is not None for r in ok)]
    head = ["scan", "status", "points", *metrics, "seconds", "peak MB"]
    lines = [
        f"# Batch: {len(ok)} of {len(rows)} scans ok\n",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]

    def fmt(m, v):
        return METRICS[m].format(v) if v is not None else "–"

    for r in rows:
        cells = [r["name"], r["status"], str(r.get("points", "")), *(fmt(m, r.get(m)) for m in metrics)]
        cells += [f"{r.get('total_seconds', 0):.1f}", f"{r.get('peak_rss_mb', 0):.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    if ok and metrics:
        means = []
        for m in metrics:
            vals = [r[m] for r in ok if r.get(m) is not None]
            means.append(fmt(m, sum(vals) / len(vals)) if vals else "–")
        lines.append("| **mean** | | | " + " | ".join(means) + " | | |")
    bad = [r for r in rows if r["status"] != "ok"]
    if bad:
        lines += ["", "## Failed scans", ""] + [f"- {r['name']}: {r['error']}" for r in bad]
    return "\n".join(lines) + "\n"


def check_work(work: dict) -> None:
    """Fail before any task runs when the work cannot be built (bad options or pipeline)."""
    if "pipeline" in work:
        scan_pipeline(work["pipeline"], "check.ply", None)
    else:
        recipes.reconstruct_pipeline("check.ply", **work["reconstruct"])
