"""Reading and writing clouds and meshes; every write is atomic (temporary file, then rename).

Point clouds: PLY, PCD (organized clouds: NaN points dropped and counted), XYZ/PTS/TXT
(``x y z [nx ny nz]``), PCPNet shapes (``NAME.xyz`` with sibling ``.normals``/``.pidx``),
LAS/LAZ (laspy, scaled coordinates). Meshes: PLY, OBJ, OFF, STL.
"""
from __future__ import annotations

import contextlib
import logging
import os
import tempfile
import warnings
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from pipeline.data import Mesh, PointCloud
from pipeline.errors import InputError

log = logging.getLogger(__name__)

CLOUD_SUFFIXES = (".ply", ".pcd", ".xyz", ".pts", ".txt", ".las", ".laz")
MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl")


@contextlib.contextmanager
def atomic_path(path: os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix); rename it onto ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text(path: os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def _check_file(path: Path, suffixes: tuple, what: str) -> str:
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.is_dir():
        raise InputError(f"{path}: is a directory, expected a {what} file")
    suf = path.suffix.lower()
    if suf not in suffixes:
        raise InputError(f"{path}: unknown {what} format {suf or '(none)'}; supported: {', '.join(suffixes)}")
    if not os.access(path, os.R_OK):
        raise InputError(f"{path}: not readable")
    return suf


def _finite_or_fail(points: np.ndarray, path: Path) -> None:
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise InputError(f"{path}: {int(bad.sum())} points have NaN/Inf coordinates")


def _load_table(path: Path) -> np.ndarray:
    try:
        with open(path, "r") as fh:
            first = fh.readline().split()
        skip = 1 if len(first) == 1 else 0  # PTS files may start with a point count
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": reported below
            data = np.loadtxt(path, dtype=np.float64, skiprows=skip, ndmin=2, comments="#")
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: not a numeric x y z table ({str(e).splitlines()[0]})") from None
    if data.size == 0:
        return np.zeros((0, 3))
    if data.shape[1] < 3:
        raise InputError(f"{path}: expected at least 3 columns (x y z), found {data.shape[1]}")
    return data


def read_cloud(path: os.PathLike) -> PointCloud:
    """Read a point cloud file into a PointCloud (see module docstring for formats)."""
    path = Path(path)
    suf = _check_file(path, CLOUD_SUFFIXES, "point cloud")
    normals = colors = indices = gt = None
    meta = {"source": str(path)}
    if suf in (".xyz", ".pts", ".txt"):
        data = _load_table(path)
        pts = data[:, :3]
        _finite_or_fail(pts, path)
        if data.shape[1] >= 6:
            normals = data[:, 3:6]
        sib_n, sib_i = path.with_suffix(".normals"), path.with_suffix(".pidx")
        if sib_n.exists():  # PCPNet: annotated normals beside the points
            gt = _load_table(sib_n)[:, :3]
            if len(gt) != len(pts):
                raise InputError(f"{sib_n}: {len(gt)} normals for {len(pts)} points")
            meta["annotated_normals"] = str(sib_n)
        if sib_i.exists():
            indices = read_indices(sib_i, len(pts))
    elif suf in (".las", ".laz"):
        pts, colors = _read_las(path)
    else:
        import open3d as o3d

        pc = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
        pts = np.asarray(pc.points)
        if len(pts) == 0 and suf == ".ply":
            raise InputError(f"{path}: no vertices could be read (not a PLY point cloud?)")
        normals = np.asarray(pc.normals) if pc.has_normals() else None
        colors = np.asarray(pc.colors) if pc.has_colors() else None
        if suf == ".pcd":
            origin = _pcd_viewpoint(path)
            good = np.isfinite(pts).all(axis=1)
            if not good.all():
                log.warning("%s: dropped %d invalid (NaN/Inf) points of %d", path, int((~good).sum()), len(pts))
                meta["dropped_invalid"] = int((~good).sum())
                pts = pts[good]
                normals = normals[good] if normals is not None else None
                colors = colors[good] if colors is not None else None
        _finite_or_fail(pts, path)
    if len(pts) == 0:
        raise InputError(f"{path}: the point cloud is empty")
    if normals is not None:
        ln = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = normals / np.maximum(ln, 1e-12)
        if not np.isfinite(normals).all():
            normals = None
    return PointCloud(pts, normals=normals, colors=colors, gt_normals=gt, indices=indices, meta=meta,
                      origin=origin if suf == ".pcd" else None)


def _pcd_viewpoint(path: Path) -> Optional[np.ndarray]:
    """Sensor position from a PCD header's ``VIEWPOINT tx ty tz qw qx qy qz`` line, or None."""
    with open(path, "rb") as fh:
        for _ in range(20):
            line = fh.readline()
            if line.startswith(b"VIEWPOINT"):
                vals = line.split()[1:4]
                try:
                    return np.array([float(v) for v in vals], np.float32) if len(vals) == 3 else None
                except ValueError:
                    return None
            if line.startswith(b"DATA") or not line:
                break
    return None


def _read_las(path: Path):
    try:
        import laspy
    except ImportError:  # pragma: no cover
        raise InputError("reading LAS/LAZ needs the 'laspy' package") from None
    try:
        las = laspy.read(str(path))
    except Exception as e:  # laspy raises many types; report one line
        raise InputError(f"{path}: cannot read LAS/LAZ ({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    pts = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)  # scaled coordinates
    colors = None
    if {"red", "green", "blue"} <= set(las.point_format.dimension_names):
        rgb = np.stack([las.red, las.green, las.blue], axis=1).astype(np.float64)
        colors = rgb / max(rgb.max(), 1.0)
    return pts, colors


def read_indices(path: os.PathLike, n_points: Optional[int] = None) -> np.ndarray:
    """Read a PCPNet ``.pidx`` file: one integer index per line → (Q,) int64."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    try:
        idx = np.loadtxt(path, dtype=np.int64, ndmin=1)
    except ValueError:
        raise InputError(f"{path}: expected one integer index per line") from None
    if n_points is not None and idx.size and (idx.min() < 0 or idx.max() >= n_points):
        raise InputError(f"{path}: indices out of range for {n_points} points")
    return idx


def read_mesh(path: os.PathLike) -> Mesh:
    """Read a triangle mesh (PLY, OBJ, OFF, STL); a file without faces is an error."""
    import open3d as o3d

    path = Path(path)
    _check_file(path, MESH_SUFFIXES, "mesh")
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        m = o3d.io.read_triangle_mesh(str(path))
    if len(m.vertices) == 0:
        raise InputError(f"{path}: no vertices could be read")
    if len(m.triangles) == 0:
        raise InputError(f"{path}: the mesh has no faces (a point cloud cannot be ground truth)")
    v = np.asarray(m.vertices)
    _finite_or_fail(v, path)
    return Mesh(v, np.asarray(m.triangles), meta={"source": str(path)})


def is_mesh_file(path: os.PathLike) -> bool:
    """True when ``path`` holds triangles (PLY with faces, OBJ, OFF, STL)."""
    path = Path(path)
    suf = path.suffix.lower()
    if suf in (".obj", ".off", ".stl"):
        return True
    if suf == ".ply" and path.exists():
        with open(path, "rb") as fh:
            head = fh.read(4096)
        for line in head.split(b"\n"):
            if line.startswith(b"element face"):
                return int(line.split()[-1]) > 0
            if line.startswith(b"end_header"):
                break
    return False


def write_cloud(path: os.PathLike, cloud: PointCloud) -> None:
    """Write a cloud: ``.ply``/``.pcd`` with normals and colours, or ``.xyz`` text."""
    import open3d as o3d

    path = Path(path)
    suf = path.suffix.lower()
    with atomic_path(path) as tmp:
        if suf in (".xyz", ".txt", ".pts"):
            cols = [cloud.points] + ([cloud.normals] if cloud.normals is not None else [])
            np.savetxt(tmp, np.concatenate(cols, axis=1), fmt="%.6f")
        elif suf in (".ply", ".pcd"):
            if not o3d.io.write_point_cloud(str(tmp), cloud.to_open3d(), write_ascii=False):
                raise InputError(f"{path}: could not write point cloud")
        else:
            raise InputError(f"{path}: cannot write point clouds as {suf}; use .ply, .pcd or .xyz")


def write_normals(path: os.PathLike, normals: np.ndarray) -> None:
    """Write PCPNet-style ``.normals``: one ``nx ny nz`` row per query point."""
    with atomic_path(path) as tmp:
        np.savetxt(tmp, np.asarray(normals, np.float64), fmt="%.6f")


def write_mesh(path: os.PathLike, mesh: Mesh) -> None:
    import open3d as o3d

    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"{path}: cannot write meshes as {path.suffix}; use one of {', '.join(MESH_SUFFIXES)}")
    with atomic_path(path) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh.to_open3d(), write_ascii=False):
            raise InputError(f"{path}: could not write mesh")


def read_list(path: os.PathLike) -> list:
    """Read a PCPNet list file (one shape name per line) → list of names."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such list file")
    return [ln.strip() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
