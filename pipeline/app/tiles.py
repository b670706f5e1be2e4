"""Normals of clouds larger than memory (``cmgpipe normals --tile-points``): coordinates streamed from a
LAS/LAZ into a float32 memmap (the offset subtracted in float64), normals computed tile by tile on an
executor into a second memmap, the result streamed out — a LAS/LAZ copy of the input with ``normal_x/y/z``
added, or a PLY with double coordinates. Other inputs are read whole, then tiled the same way."""

from __future__ import annotations

import logging
import shutil
import tempfile
from pathlib import Path
from typing import Optional

import numpy as np

from cmgpipe.core.data import world
from cmgpipe.core.errors import CmgpipeError
from cmgpipe.core.io import read_cloud, write_cloud, write_normals, write_ply_points
from cmgpipe.core.lidar import is_las, iter_las_xyz, las_summary, las_to_local, write_las_like
from cmgpipe.stages.tiled import tiled_normals

log = logging.getLogger(__name__)
OUTPUT_SUFFIXES = (".las", ".laz", ".ply", ".normals")


def normals_in_tiles(
    source: str,
    output: str,
    method: str,
    params: Optional[dict] = None,
    tile_points: int = 1_000_000,
    executor=None,
    device: Optional[str] = None,
    progress: bool = False,
) -> dict:
    """Write ``output`` (.las/.laz/.ply/.normals) with the normals of ``source`` computed in tiles →
    stats (points, tiles, reruns, halo)."""
    src, out = Path(source), Path(output)
    if out.suffix.lower() not in OUTPUT_SUFFIXES:
        raise CmgpipeError(f"{out}: a tiled run writes {', '.join(OUTPUT_SUFFIXES)}")
    if out.suffix.lower() in (".las", ".laz") and not is_las(src):
        cloud, stats = read_cloud(src), {}
        normals = tiled_normals(
            cloud.points, method, params, tile_points, executor, device, progress=progress, stats=stats
        )
        write_cloud(out, cloud.replace(normals=normals))
        return {"points": len(cloud), **stats}
    work = Path(
        tempfile.mkdtemp(prefix=f".{out.name}.work-", dir=out.parent if out.parent.exists() else None)
    )
    try:
        if is_las(src):
            count, offset = las_summary(src)
            if count == 0:
                raise CmgpipeError(f"{src}: the point cloud is empty")
            points = np.lib.format.open_memmap(work / "xyz.npy", "w+", np.float32, (count, 3))
            las_to_local(src, points, offset)
        else:
            cloud = read_cloud(src)
            points, offset = cloud.points, cloud.offset
        normals = np.lib.format.open_memmap(work / "normals.npy", "w+", np.float32, (len(points), 3))
        stats = {}
        tiled_normals(points, method, params, tile_points, executor, device, normals, progress, stats)
        suffix = out.suffix.lower()
        if suffix in (".las", ".laz"):
            write_las_like(src, out, normals)
        elif suffix == ".ply":
            write_ply_points(out, _world_chunks(src, points, offset), normals)
        else:
            write_normals(out, normals)
        return {"points": len(points), **stats}
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _world_chunks(src: Path, points: np.ndarray, offset, chunk: int = 1_000_000):
    """Float64 world coordinates in chunks: a LAS's own, else the local points plus the offset."""
    if is_las(src):
        yield from iter_las_xyz(src, chunk)
        return
    for s in range(0, len(points), chunk):
        yield world(points[s : s + chunk], offset)
