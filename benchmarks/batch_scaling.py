"""``cmgpipe batch`` in this process vs on a local Dask cluster, in one run.

8 scans (the built-in shapes, each sampled to ``--points`` points with Gaussian noise 0.006 of the
diagonal, written as PLY with their exact meshes as ground truth) → pca normals, propagate orientation,
bilateral denoising, Open3D Poisson depth 8, scoring. Prints the wall time of each executor, the speed-up,
and the engine's overhead: per scan (wall × workers − Σ task seconds) / scans, and per empty task.

    python benchmarks/batch_scaling.py [--points 200000] [--workers 2] [--keep DIR]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def _noop(i):
    return i


def make_scans(folder: Path, points: int) -> None:
    from cmgpipe.core.data import PointCloud
    from cmgpipe.core.io import write_cloud, write_mesh
    from cmgpipe.geometry.sampling import sample_mesh
    from cmgpipe.geometry.shapes import SHAPES, make_shape

    (folder / "scans").mkdir(parents=True, exist_ok=True)
    (folder / "gt").mkdir(exist_ok=True)
    for i, name in enumerate(SHAPES):
        if (folder / "scans" / f"{name}.ply").exists():
            continue
        m = make_shape(name)
        p, _, _ = sample_mesh(m, points, np.random.default_rng(i))
        p = p + np.random.default_rng(100 + i).normal(0, 0.006 * m.bbox_diagonal(), p.shape)
        write_cloud(folder / "scans" / f"{name}.ply", PointCloud(p))
        write_mesh(folder / "gt" / f"{name}.ply", m)


def main() -> None:
    from cmgpipe.app.batch import expand_inputs, make_jobs, run_batch
    from cmgpipe.core.executors import DaskExecutor, InProcess

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=200_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--keep", help="folder for scans and outputs (default: a temporary one)")
    args = ap.parse_args()
    work = Path(args.keep or tempfile.mkdtemp(prefix="cmgpipe-batch-"))
    make_scans(work, args.points)
    work_cfg = {
        "reconstruct": {
            "points": args.points,
            "estimator": "pca",
            "estimator_params": {},
            "orient": "auto",
            "denoise": True,
            "reconstructor": "open3d",
            "reconstructor_params": {"depth": 8},
        }
    }
    jobs = make_jobs(
        expand_inputs([str(work / "scans")]), work_cfg, 0, gt_pattern=str(work / "gt" / "{stem}.ply")
    )
    results = {}
    for label, factory in (("in-process", InProcess), (f"dask x{args.workers}", None)):
        out = work / f"out_{label.replace(' ', '_')}"
        t0 = time.perf_counter()
        ex = factory() if factory else DaskExecutor(workers=args.workers)
        start = time.perf_counter() - t0
        with ex:
            t1 = time.perf_counter()
            rows = run_batch(jobs, out, executor=ex, progress=False)
            wall = time.perf_counter() - t1
            noop = None
            if factory is None:
                t2 = time.perf_counter()
                list(ex.map_unordered(_noop, {i: (i,) for i in range(200)}))
                noop = (time.perf_counter() - t2) / 200
        bad = [r for r in rows if r["status"] != "ok"]
        if bad:
            raise SystemExit(f"{label}: {len(bad)} scans failed: {bad[0]['error']}")
        task = sum(r["total_seconds"] for r in rows)
        results[label] = dict(wall=wall, start=start, task=task, noop=noop, workers=ex.workers, rows=rows)
        print(f"{label}: {wall:.1f} s for {len(rows)} scans (start-up {start:.1f} s)", flush=True)
    base, dask = results["in-process"], results[f"dask x{args.workers}"]
    same = all(a["cd"] == b["cd"] for a, b in zip(base["rows"], dask["rows"]))
    print("\n| executor | wall (s) | Σ task (s) | start-up (s) | overhead per scan (s) |")
    print("|---|---|---|---|---|")
    for label, r in results.items():
        over = (r["wall"] * r["workers"] - r["task"]) / len(r["rows"])
        print(f"| {label} | {r['wall']:.1f} | {r['task']:.1f} | {r['start']:.1f} | {over:.2f} |")
    print(f"\nspeed-up in-process → dask x{args.workers}: {base['wall'] / dask['wall']:.2f}")
    print(f"empty-task round trip on the cluster: {dask['noop'] * 1000:.1f} ms; identical rows: {same}")
    peak = max(r["peak_rss_mb"] for r in dask["rows"])
    print(f"largest per-scan peak RSS on a worker: {peak:.0f} MB")


if __name__ == "__main__":
    main()
