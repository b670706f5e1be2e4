"""Seconds and peak RSS of whole commands on large clouds, each in its own process (so the peak is its
own): ``cmgpipe normals`` on ``--normals-points`` (default 5M) and ``cmgpipe reconstruct`` on
``--reconstruct-points`` (default 2M; PCA, propagate, bilateral denoising, Poisson depth 8, scoring),
both on the fandisk part sampled with noise 0.006 of the diagonal; plus the denoising stage alone on
100k and on the large cloud, to show its time per point stays flat.

    python benchmarks/scale_memory.py [--normals-points 5000000] [--reconstruct-points 2000000]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def make_cloud(path: Path, n: int) -> None:
    from cmgpipe.core.data import PointCloud
    from cmgpipe.core.io import write_cloud, write_mesh
    from cmgpipe.geometry.sampling import sample_mesh
    from cmgpipe.geometry.shapes import make_shape

    m = make_shape("fandisk")
    p, _, _ = sample_mesh(m, n, np.random.default_rng(0))
    p = p + np.random.default_rng(1).normal(0, 0.006 * m.bbox_diagonal(), p.shape)
    write_cloud(path, PointCloud(p))
    write_mesh(path.with_name("fandisk_gt.ply"), m)


def timed(cmd) -> dict:
    """Run ``cmd`` in a child → its seconds and its own peak RSS (``wait4`` reports that child alone)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise SystemExit(f"{' '.join(cmd)}: exit status {proc.returncode}")
    return {"seconds": time.perf_counter() - t0, "peak_rss_gb": usage.ru_maxrss / 2**20}


def denoise_child(path: str) -> None:
    from cmgpipe.core.io import read_cloud
    from cmgpipe.core.registry import DENOISERS
    from cmgpipe.stages.normals import build_estimator

    c = read_cloud(path)
    n = build_estimator("pca", {}).estimate(c.points)
    t0 = time.perf_counter()
    DENOISERS.build("bilateral", {}).denoise(c.points, n, c.bbox_diagonal())
    dt = time.perf_counter() - t0
    print(json.dumps({"points": len(c), "seconds": dt, "us_per_point": dt / len(c) * 1e6}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--normals-points", type=int, default=5_000_000)
    ap.add_argument("--reconstruct-points", type=int, default=2_000_000)
    ap.add_argument("--denoise-child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.denoise_child:
        return denoise_child(args.denoise_child)
    work = Path(tempfile.mkdtemp(prefix="cmgpipe-mem-"))
    cli = str(Path(sys.executable).with_name("cmgpipe"))
    big, rec, small = work / "normals.ply", work / "reconstruct.ply", work / "small.ply"
    make_cloud(big, args.normals_points)
    make_cloud(rec, args.reconstruct_points)
    make_cloud(small, 100_000)
    rows = []
    r = timed([cli, "-q", "normals", str(big), "-o", str(work / "n.ply")])
    rows.append((f"normals pca, {args.normals_points:,} points", r))
    print(rows[-1], flush=True)
    gt = str(work / "fandisk_gt.ply")
    r = timed([cli, "-q", "reconstruct", str(rec), "--gt", gt, "-o", str(work / "rec")])
    rows.append((f"reconstruct, {args.reconstruct_points:,} points", r))
    print(rows[-1], flush=True)
    print("\n| command | seconds | peak RSS (GB) |\n|---|---|---|")
    for name, r in rows:
        print(f"| {name} | {r['seconds']:.1f} | {r['peak_rss_gb']:.2f} |")
    print("\n| bilateral denoising | points | seconds | µs per point |\n|---|---|---|---|")
    for f in (small, rec):
        out = subprocess.run(
            [sys.executable, __file__, "--denoise-child", str(f)], capture_output=True, text=True, check=True
        )
        d = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"| bilateral (3 passes) | {d['points']:,} | {d['seconds']:.1f} | {d['us_per_point']:.1f} |")


if __name__ == "__main__":
    main()
