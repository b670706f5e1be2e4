"""LiDAR formats: LAS/LAZ written with every dimension of the source kept and normals as extra dimensions
(``normal_x/y/z``), read and written in chunks for clouds larger than memory; E57 read with each scan's
pose (its position becomes the points' sensor ``origin``).

Coordinates stay float64 on disk: a LAS keeps its integer records (X, Y, Z copied, never rescaled) and
new files get a scale fine enough for the cloud's extent.
"""

from __future__ import annotations

import copy
import logging
import os
import struct
from pathlib import Path
from typing import Iterator, Optional, Tuple

import numpy as np

from cmgpipe.core.data import PointCloud, local_offset
from cmgpipe.core.errors import InputError
from cmgpipe.core.io import atomic_path
from cmgpipe.core.laz_check import check_laz, laszip_record

log = logging.getLogger(__name__)
NORMAL_DIMS = ("normal_x", "normal_y", "normal_z")
LAS_SUFFIXES = (".las", ".laz")


def _laspy():
    try:
        import laspy
    except ImportError:  # pragma: no cover
        raise InputError("LAS/LAZ needs the 'laspy' package (and 'lazrs' for LAZ)") from None
    return laspy


LAZ_MAX_RATIO = 256  # no real LAZ file packs point records this tightly; a corrupt count asks for far more


def check_las_header(path: Path) -> None:
    """Hold a LAS/LAZ public header's sizes and counts against the file's length before laspy reads it
    (a corrupt count or VLR number would make it allocate gigabytes, or lazrs abort the process)."""
    with open(path, "rb") as fh:
        _check_las_header(path, fh, path.stat().st_size)


def _check_las_header(path: Path, fh, size: int) -> None:
    head = fh.read(375)
    if len(head) < 227 or head[:4] != b"LASF":
        raise InputError(f"{path}: not a LAS/LAZ file (no LASF header)")
    minor = head[25]
    header_size, data_offset, vlrs = struct.unpack_from("<HII", head, 94)
    record_length, legacy_count = struct.unpack_from("<HI", head, 105)
    count = legacy_count
    if minor >= 4 and len(head) >= 255:
        count = max(count, struct.unpack_from("<Q", head, 247)[0])
    if not 227 <= header_size <= data_offset <= size or vlrs * 54 > data_offset - header_size:
        raise InputError(f"{path}: LAS header sizes do not fit the file ({vlrs} VLRs, data at {data_offset})")
    packed = bool(head[104] & 0xC0) or path.suffix.lower() == ".laz"
    room = (size - data_offset) * (LAZ_MAX_RATIO if packed else 1)
    if count * record_length > room:
        raise InputError(f"{path}: the LAS header promises {count} points, more than the file can hold")
    if packed:
        fh.seek(header_size)
        record = laszip_record(fh.read(data_offset - header_size), vlrs)
        if record is not None:
            check_laz(path, fh, record, data_offset, count, size)


def _open_las(path: Path):
    laspy = _laspy()
    check_las_header(path)
    try:
        return laspy.open(str(path))
    except Exception as e:  # laspy raises many types; report one line
        raise InputError(f"{path}: cannot read LAS/LAZ ({_first_line(e)})") from None


def _first_line(e: Exception) -> str:
    return str(e).splitlines()[0] if str(e) else type(e).__name__


def is_las(path: os.PathLike) -> bool:
    return Path(path).suffix.lower() in LAS_SUFFIXES


def las_summary(path: os.PathLike) -> Tuple[int, Optional[np.ndarray]]:
    """(point count, offset) from a LAS/LAZ header alone: the offset is ``local_offset`` of the header's
    bounds (None for data near zero)."""
    with _open_las(Path(path)) as r:
        h = r.header
        return int(h.point_count), local_offset(np.stack([h.mins, h.maxs]))


def iter_las_xyz(path: os.PathLike, chunk: int = 1_000_000) -> Iterator[np.ndarray]:
    """(n, 3) float64 scaled coordinates of successive chunks of a LAS/LAZ."""
    path = Path(path)
    with _open_las(path) as r:
        try:
            for pts in r.chunk_iterator(chunk):
                yield np.stack([np.asarray(pts.x), np.asarray(pts.y), np.asarray(pts.z)], axis=1)
        except Exception as e:
            raise InputError(f"{path}: cannot read LAS/LAZ points ({_first_line(e)})") from None


def las_to_local(path: os.PathLike, out: np.ndarray, offset: Optional[np.ndarray], chunk: int = 1_000_000):
    """Fill (N, 3) float32 ``out`` (an array or a memmap) with a LAS's coordinates minus ``offset``
    (subtracted in float64), chunk by chunk; NaN/Inf coordinates are an error."""
    s = 0
    for xyz in iter_las_xyz(path, chunk):
        if not np.isfinite(xyz).all():
            raise InputError(f"{path}: points with NaN/Inf coordinates")
        out[s : s + len(xyz)] = xyz - offset if offset is not None else xyz
        s += len(xyz)
    if s != len(out):
        raise InputError(f"{path}: the header promises {len(out)} points, the file holds {s}")


def _with_normal_dims(header):
    laspy = _laspy()
    h = copy.deepcopy(header)
    have = set(h.point_format.dimension_names)
    missing = [d for d in NORMAL_DIMS if d not in have]
    if missing:
        h.add_extra_dims([laspy.ExtraBytesParams(name=d, type=np.float32) for d in missing])
    return h


def write_las_like(src: os.PathLike, dst: os.PathLike, normals: np.ndarray, chunk: int = 1_000_000) -> None:
    """Write ``dst`` (LAS or LAZ, by suffix) as a copy of LAS/LAZ ``src`` — every point record and header
    field (CRS, VLRs) kept — plus float32 extra dimensions ``normal_x/y/z`` from (N, 3) ``normals`` (an
    array or a memmap), chunk by chunk; atomic."""
    with atomic_path(dst) as tmp:
        _copy_with_normals(Path(src), tmp, normals, chunk)


def _copy_with_normals(src: Path, dst: Path, normals: np.ndarray, chunk: int = 1_000_000) -> None:
    laspy = _laspy()
    with _open_las(src) as r:
        if len(normals) != r.header.point_count:
            raise InputError(f"{src}: {r.header.point_count} points but {len(normals)} normals")
        h = _with_normal_dims(r.header)
        with laspy.open(str(dst), mode="w", header=h, do_compress=dst.suffix.lower() == ".laz") as w:
            s = 0
            for pts in r.chunk_iterator(chunk):
                rec = laspy.ScaleAwarePointRecord.zeros(len(pts), header=h)
                for name in pts.array.dtype.names:
                    rec.array[name] = pts.array[name]
                nrm = np.asarray(normals[s : s + len(pts)], np.float32)
                for i, d in enumerate(NORMAL_DIMS):
                    rec[d] = nrm[:, i]
                w.write_points(rec)
                s += len(pts)


def holds_points_of(source: Path, cloud: PointCloud) -> bool:
    """True when ``cloud`` still has the points of LAS ``source``, in order (to its scale)."""
    with _open_las(source) as r:
        if r.header.point_count != len(cloud):
            return False
        tol = float(np.max(r.header.scales)) + 1e-6 * max(cloud.bbox_diagonal(), 1e-9)
    s, world = 0, cloud.world_points()
    for xyz in iter_las_xyz(source):
        if np.abs(xyz - world[s : s + len(xyz)]).max() > tol:
            return False
        s += len(xyz)
    return True


def new_las_header(lo: np.ndarray, hi: np.ndarray, colors: bool):
    """A LAS 1.4 header for coordinates in [lo, hi] (float64): offsets at ``lo`` rounded down, scale the
    largest power of ten that resolves a millionth of the extent (1 mm on a 1 km tile)."""
    laspy = _laspy()
    h = laspy.LasHeader(point_format=7 if colors else 6, version="1.4")
    extent = max(float(np.max(hi - lo)), 1e-9)
    scale = 10.0 ** np.floor(np.log10(extent * 1e-6))
    h.scales = np.full(3, scale)
    h.offsets = np.floor(lo)
    return _with_normal_dims(h)


def write_las_cloud(path: Path, cloud: PointCloud) -> None:
    """A cloud as LAS/LAZ: when it still has the points of the LAS it was read from (``meta["source"]``),
    a copy of that file (every dimension kept) with the normals added; else a new file with xyz, RGB (when
    the cloud has colours) and normals."""
    laspy = _laspy()
    normals = cloud.normals if cloud.normals is not None else np.zeros_like(cloud.points)
    source = cloud.meta.get("source")
    if source and is_las(source) and Path(source).exists() and holds_points_of(Path(source), cloud):
        _copy_with_normals(Path(source), path, normals)  # ``path``: write_cloud's temporary file
        return
    xyz = cloud.world_points()
    h = new_las_header(xyz.min(0), xyz.max(0), cloud.colors is not None)
    las = laspy.LasData(h)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if cloud.colors is not None:
        rgb = np.clip(np.round(cloud.colors * 65535), 0, 65535).astype(np.uint16)
        las.red, las.green, las.blue = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    for i, d in enumerate(NORMAL_DIMS):
        las[d] = normals[:, i].astype(np.float32)
    las.write(str(path), do_compress=path.suffix.lower() == ".laz")


def read_las(path: Path) -> dict:
    """LAS/LAZ in memory: scaled float64 coordinates, RGB when present (scaled by the file's own range),
    normals when the file has ``normal_x/y/z``."""
    laspy = _laspy()
    check_las_header(path)
    try:
        las = laspy.read(str(path))
    except Exception as e:  # laspy raises many types; report one line
        raise InputError(f"{path}: cannot read LAS/LAZ ({_first_line(e)})") from None
    pts = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
    dims = set(las.point_format.dimension_names)
    out = {"points": pts, "colors": None}
    if {"red", "green", "blue"} <= dims:
        rgb = np.stack([las.red, las.green, las.blue], axis=1).astype(np.float64)
        out["colors"] = rgb / (65535.0 if rgb.max() > 255 else 255.0) if rgb.max() > 0 else None
    if set(NORMAL_DIMS) <= dims:
        out["normals"] = np.stack([np.asarray(las[d], np.float64) for d in NORMAL_DIMS], axis=1)
    return out


def read_e57(path: Path) -> dict:
    """Every scan of an E57 file in world coordinates (the file's poses applied), merged; each point's
    ``origin`` is its scan's position (the scanner pose), RGB when the file has colours."""
    try:
        import pye57
    except ImportError:  # pragma: no cover
        raise InputError("reading E57 needs the 'pye57' package") from None
    try:
        e57 = pye57.E57(str(path))
    except Exception as e:  # libE57 raises its own types
        raise InputError(f"{path}: cannot read E57 ({_first_line(e)})") from None
    pts, origins, colors, names = [], [], [], []
    try:
        for i in range(e57.scan_count):
            head = e57.get_header(i)
            fields = set(head.point_fields)
            has_rgb = {"colorRed", "colorGreen", "colorBlue"} <= fields
            data = e57.read_scan(i, colors=has_rgb, ignore_missing_fields=True)
            xyz = np.stack([data["cartesianX"], data["cartesianY"], data["cartesianZ"]], axis=1)
            xyz = np.asarray(xyz, np.float64)
            good = np.isfinite(xyz).all(axis=1)
            pts.append(xyz[good])
            origins.append(np.broadcast_to(np.asarray(head.translation, np.float64), (int(good.sum()), 3)))
            if has_rgb:
                rgb = np.stack([data["colorRed"], data["colorGreen"], data["colorBlue"]], axis=1)
                colors.append(rgb[good] / max(float(np.max(rgb)), 1.0))
            names.append(head.name if hasattr(head, "name") else f"scan {i}")
    except Exception as e:
        raise InputError(f"{path}: cannot read E57 scans ({_first_line(e)})") from None
    if not pts:
        raise InputError(f"{path}: the E57 file holds no scans")
    out = {"points": np.concatenate(pts), "origin": np.concatenate(origins), "meta": {"scans": names}}
    if len(colors) == len(pts):
        out["colors"] = np.concatenate(colors)
    return out
