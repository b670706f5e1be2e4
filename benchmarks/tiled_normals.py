"""Normals of a cloud larger than comfortable: a generated LAS (a 2 km terrain with houses at UTM
coordinates, 1 mm quantisation, intensity and classification) through ``cmgpipe normals --tile-points``,
each run in its own process so that its peak RSS is its own.

Prints, in one run:
  - the big LAS (``--points``, default 20M): seconds, points/s and peak RSS of the tiled PCA run;
  - a ``--small`` cloud (default 2M) from the same terrain: PCA in memory (read, estimate, write) vs tiled
    (the ratio is the tiling overhead: halo reads and the halo check);
  - CMG-Net ``--views 1`` tiled (about 8 tiles) on ``--cmgnet-points`` (default 2M; slow on a CPU):
    points/s.

    python benchmarks/tiled_normals.py [--points 20000000] [--small 2000000] [--cmgnet-points 2000000]
        [--tile-points 1000000] [--workers 1] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ORIGIN = np.array([512_000.0, 4_100_000.0, 200.0])


def terrain(n: int, seed: int) -> np.ndarray:
    """(n, 3) float64 points of a 2 km × 2 km terrain with box houses, 5 cm noise, at UTM coordinates."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 2000, (n, 2))
    z = 8 * np.sin(xy[:, 0] / 170) * np.cos(xy[:, 1] / 230) + 2 * np.sin(xy[:, 0] / 23 + xy[:, 1] / 31)
    cell = np.floor(xy / 50)
    house = (np.abs(xy - (cell + 0.5) * 50) < 12).all(axis=1) & ((cell[:, 0] + cell[:, 1]) % 3 == 0)
    z = z + np.where(house, 6.0, 0.0) + rng.normal(0, 0.05, n)
    return np.c_[xy, z] + ORIGIN


def write_las(path: Path, n: int, chunk: int = 1_000_000) -> None:
    import laspy

    h = laspy.LasHeader(point_format=1, version="1.4")
    h.scales, h.offsets = [0.001] * 3, ORIGIN
    with laspy.open(str(path), mode="w", header=h) as w:
        for i, s in enumerate(range(0, n, chunk)):
            p = terrain(min(chunk, n - s), seed=i)
            rec = laspy.ScaleAwarePointRecord.zeros(len(p), header=h)
            rec.x, rec.y, rec.z = p[:, 0], p[:, 1], p[:, 2]
            rec.intensity = (p[:, 2] * 100).astype(np.uint16)
            rec.classification = np.full(len(p), 2, np.uint8)
            w.write_points(rec)


def child(args) -> None:
    """Run one normals job here (a child process) and print its figures as JSON."""
    from cmgpipe.app.tiles import normals_in_tiles
    from cmgpipe.core.executors import make_executor
    from cmgpipe.core.io import read_cloud, write_cloud
    from cmgpipe.stages.normals import build_estimator

    params = json.loads(args.params)
    t0 = time.perf_counter()
    if args.untiled:  # the same work in memory: read, estimate, write the LAS copy with normals
        c = read_cloud(args.input)
        write_cloud(args.output, c.replace(normals=build_estimator(args.method, params).estimate(c.points)))
        n, tiles = len(c), 1
    else:
        with make_executor(args.workers) as ex:
            stats = normals_in_tiles(args.input, args.output, args.method, params, args.tile_points, ex)
        n, tiles = stats["points"], stats["tiles"]
    dt = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(
        json.dumps({"points": n, "tiles": tiles, "seconds": dt, "points_per_s": n / dt, "peak_rss_gb": peak})
    )


def run_child(input, output, method, params, tile_points, workers, untiled=False) -> dict:
    cmd = [sys.executable, __file__, "--child", "--input", str(input), "--output", str(output)]
    cmd += ["--method", method, "--params", json.dumps(params), "--tile-points", str(tile_points)]
    cmd += ["--workers", str(workers)] + (["--untiled"] if untiled else [])
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=20_000_000)
    ap.add_argument("--small", type=int, default=2_000_000)
    ap.add_argument("--cmgnet-points", type=int, default=2_000_000, help="0 skips the CMG-Net run")
    ap.add_argument("--tile-points", type=int, default=1_000_000)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--keep", help="folder for the generated files (default: a temporary one)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--untiled", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--input", help=argparse.SUPPRESS)
    ap.add_argument("--output", help=argparse.SUPPRESS)
    ap.add_argument("--method", default="pca", help=argparse.SUPPRESS)
    ap.add_argument("--params", default="{}", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args)
    work = Path(args.keep or tempfile.mkdtemp(prefix="cmgpipe-tiled-"))
    work.mkdir(parents=True, exist_ok=True)
    pca = {"k": 16}
    rows = []
    big = work / f"terrain_{args.points}.las"
    t0 = time.perf_counter()
    if not big.exists():
        write_las(big, args.points)
    print(f"generated {big} ({args.points:,} points) in {time.perf_counter() - t0:.0f} s", flush=True)
    r = run_child(big, work / "big_normals.las", "pca", pca, args.tile_points, args.workers)
    rows.append(("pca k=16, tiled", r))
    print(json.dumps(r), flush=True)
    small = work / f"terrain_{args.small}.las"
    if not small.exists():
        write_las(small, args.small)
    for untiled in (True, False):
        r = run_child(small, work / "small_normals.las", "pca", pca, args.tile_points, args.workers, untiled)
        rows.append((f"pca k=16, {'untiled' if untiled else 'tiled'}", r))
        print(json.dumps(r), flush=True)
    if args.cmgnet_points:
        cm = work / f"terrain_{args.cmgnet_points}.las"
        if not cm.exists():
            write_las(cm, args.cmgnet_points)
        params = {"views": 1, "device": "cpu"}
        tile = min(args.tile_points, max(1000, args.cmgnet_points // 8))  # about 8 tiles
        r = run_child(cm, work / "cmgnet_normals.las", "cmgnet", params, tile, args.workers)
        rows.append(("cmgnet views=1, tiled", r))
        print(json.dumps(r), flush=True)
    print("\n| run | points | tiles | seconds | points/s | peak RSS (GB) |\n|---|---|---|---|---|---|")
    for name, r in rows:
        print(
            f"| {name} | {r['points']:,} | {r['tiles']} | {r['seconds']:.1f} | {r['points_per_s']:,.0f} "
            f"| {r['peak_rss_gb']:.2f} |"
        )
    ratio = rows[2][1]["points_per_s"] / rows[1][1]["points_per_s"]
    print(f"\ntiled / untiled points/s on {args.small:,} points: {ratio:.2f}")


if __name__ == "__main__":
    main()
