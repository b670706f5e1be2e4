"""Reading and writing clouds and meshes; every write is atomic (temporary file, then rename).

Point clouds: PLY, PCD (organized clouds: NaN points dropped and counted), XYZ/PTS/TXT
(``x y z [nx ny nz]``), PCPNet shapes (``NAME.xyz`` with sibling ``.normals``/``.pidx``),
LAS/LAZ and E57 (``cmgpipe.core.lidar``, float64 coordinates). Meshes: PLY, OBJ, OFF, STL.

Readers and writers are registries keyed by suffix (``CLOUD_READERS["ply"]``…); a plug-in adds a
format through the entry-point groups ``cmgpipe.cloud_readers``, ``cmgpipe.mesh_readers``,
``cmgpipe.cloud_writers`` and ``cmgpipe.mesh_writers`` (name: the suffix without its dot). A cloud
reader returns a dict of arrays (``points`` and optionally ``normals``, ``colors``, ``gt_normals``,
``indices``, ``origin``, ``meta``); ``read_cloud`` checks it and builds the PointCloud.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Iterable, Iterator, Optional

import numpy as np

from cmgpipe.core.data import Mesh, PointCloud, local_offset, world
from cmgpipe.core.errors import InputError
from cmgpipe.core.registry import Registry

log = logging.getLogger(__name__)

CLOUD_READERS = Registry("point cloud reader", "cmgpipe.cloud_readers")
MESH_READERS = Registry("mesh reader", "cmgpipe.mesh_readers")
CLOUD_WRITERS = Registry("point cloud writer", "cmgpipe.cloud_writers")
MESH_WRITERS = Registry("mesh writer", "cmgpipe.mesh_writers")


def suffixes(registry: Registry) -> tuple:
    """(".ply", ...) the registry knows."""
    return tuple(f".{n}" for n in registry.names())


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


@contextlib.contextmanager
def atomic_folder(folder: os.PathLike, names: tuple) -> Iterator[Path]:
    """Yield a temporary folder beside ``folder`` to write a set of files (``names``) into; on success the
    set replaces ``folder``'s as a whole. When ``folder`` holds nothing but files of the set it is
    swapped by renames (a reader sees the old set or the new one, never a mixture); otherwise the files
    move in one by one. Temporary folders a killed run left behind are removed first."""
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    for stale in folder.parent.glob(f".{folder.name}.tmp-*"):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.tmp-", dir=folder.parent))
    try:
        yield tmp
        own = not folder.exists() or {p.name for p in folder.iterdir()} <= set(names)
        if own:
            old = tmp.with_name(tmp.name.replace(".tmp-", ".old-"))
            if folder.exists():
                os.replace(folder, old)
            os.replace(tmp, folder)
            shutil.rmtree(old, ignore_errors=True)
        else:
            for p in sorted(tmp.iterdir(), key=lambda p: p.name == names[-1]):  # the last name last
                os.replace(p, folder / p.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def file_sha256(path: os.PathLike) -> str:
    """Hex sha256 of a file's bytes, read in 4 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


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


COORDINATE_LIMIT = 1e18  # float32 squared distances overflow past ~1.8e19


def _finite_or_fail(points: np.ndarray, path: Path) -> None:
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise InputError(f"{path}: {int(bad.sum())} points have NaN/Inf coordinates")


def _in_range_or_fail(local: np.ndarray, path: Path) -> None:
    """Local (offset-free) coordinates must fit float32 arithmetic."""
    big = float(np.abs(local).max()) if len(local) else 0.0
    if big > COORDINATE_LIMIT:
        raise InputError(
            f"{path}: coordinates span up to {big:.3g} around their centre, beyond the ±{COORDINATE_LIMIT:g} "
            "float32 geometry can hold (corrupt data, or units far too small)"
        )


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


def read_cloud(path: os.PathLike, offset: Optional[np.ndarray] = None) -> PointCloud:
    """Read a point cloud file into a PointCloud (see module docstring for formats). Coordinates far
    from zero (georeferenced) lose their rounded centre in float64 first: it becomes the ``offset``
    (or the given (3,) ``offset`` is subtracted, to share another file's frame)."""
    path = Path(path)
    suf = _check_file(path, suffixes(CLOUD_READERS), "point cloud")
    raw = CLOUD_READERS.get(suf[1:])(path)
    pts = np.asarray(raw["points"], np.float64).reshape(-1, 3)
    _finite_or_fail(pts, path)
    if len(pts) == 0:
        raise InputError(f"{path}: the point cloud is empty")
    offset = local_offset(pts) if offset is None else np.asarray(offset, np.float64)
    origin = raw.get("origin")
    if offset is not None:
        pts = pts - offset
        origin = None if origin is None else np.asarray(origin, np.float64) - offset
    _in_range_or_fail(pts, path)
    normals = raw.get("normals")
    if normals is not None:
        ln = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = normals / np.maximum(ln, 1e-12)
        if not np.isfinite(normals).all():
            normals = None
    return PointCloud(
        pts,
        normals=normals,
        colors=raw.get("colors"),
        gt_normals=raw.get("gt_normals"),
        indices=raw.get("indices"),
        origin=origin,
        meta={"source": str(path), **raw.get("meta", {})},
        offset=offset,
    )


@CLOUD_READERS.register("xyz")
@CLOUD_READERS.register("pts")
@CLOUD_READERS.register("txt")
def read_table_cloud(path: Path) -> dict:
    """``x y z [nx ny nz]`` rows; PCPNet's ``.normals``/``.pidx`` beside the file are read too."""
    data = _load_table(path)
    out = {"points": data[:, :3], "meta": {}}
    if data.shape[1] >= 6:
        out["normals"] = data[:, 3:6]
    sib_n, sib_i = path.with_suffix(".normals"), path.with_suffix(".pidx")
    if sib_n.exists():  # PCPNet: annotated normals beside the points
        gt = _load_table(sib_n)[:, :3]
        if len(gt) != len(data):
            raise InputError(f"{sib_n}: {len(gt)} normals for {len(data)} points")
        out["gt_normals"] = gt
        out["meta"]["annotated_normals"] = str(sib_n)
    if sib_i.exists():
        out["indices"] = read_indices(sib_i, len(data))
    return out


PLY_SIZES = {
    "char": 1,
    "uchar": 1,
    "int8": 1,
    "uint8": 1,
    "short": 2,
    "ushort": 2,
    "int16": 2,
    "uint16": 2,
    "int": 4,
    "uint": 4,
    "int32": 4,
    "uint32": 4,
    "float": 4,
    "float32": 4,
    "double": 8,
    "float64": 8,
}


def check_ply(path: Path) -> None:
    """Check that a PLY file holds the vertices its header promises (readers fill a short file with zeros).

    Binary: the file must be at least as long as the header plus the vertex rows (when they come first and
    have fixed-size properties). ASCII: the vertex rows must be there and numeric."""
    with open(path, "rb") as fh:
        head = fh.read(65536)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise InputError(f"{path}: not a PLY file (no 'ply' magic or no end_header)")
    nl = head.find(b"\n", end)
    if nl < 0:
        raise InputError(f"{path}: the PLY header is cut off (no data after end_header)")
    header_len = nl + 1
    lines = head[:header_len].decode("latin-1").splitlines()
    fmt = next((ln.split()[1] for ln in lines if ln.startswith("format") and len(ln.split()) > 1), "")
    elements, current = [], None
    for ln in lines:
        words = ln.split()
        if words[:1] == ["element"] and len(words) == 3:
            count = words[2]
            current = [words[1], int(count) if count.isascii() and count.isdigit() else -1, 0]
            elements.append(current)
        elif words[:1] == ["property"] and current is not None:
            size = PLY_SIZES.get(words[1]) if len(words) > 1 and words[1] != "list" else None
            current[2] = current[2] + size if size is not None and current[2] is not None else None
    if not elements or elements[0][0] != "vertex" or elements[0][1] < 0:
        return  # nothing to hold against the data
    _, count, row = elements[0]
    if fmt.startswith("binary") and row:
        have = (path.stat().st_size - header_len) // row
        if have < count:
            raise InputError(f"{path}: the header promises {count} vertices, the file holds data for {have}")
    elif fmt == "ascii" and count:
        try:
            rows = np.loadtxt(path, skiprows=len(lines), max_rows=count, ndmin=2, usecols=(0, 1, 2))
        except ValueError as e:
            raise InputError(f"{path}: vertex data is not numeric ({str(e).splitlines()[0]})") from None
        if len(rows) < count:
            raise InputError(f"{path}: the header promises {count} vertices, the file holds {len(rows)}")


@CLOUD_READERS.register("ply")
@CLOUD_READERS.register("pcd")
def read_open3d_cloud(path: Path) -> dict:
    """PLY/PCD through Open3D; a PCD's invalid (NaN/Inf) points are dropped and counted, its
    ``VIEWPOINT`` becomes the sensor origin."""
    import open3d as o3d

    suf = path.suffix.lower()
    if suf == ".ply":
        check_ply(path)
    else:
        check_pcd(path)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pc = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
    pts = np.asarray(pc.points)
    if len(pts) == 0 and suf == ".ply":
        raise InputError(f"{path}: no vertices could be read (not a PLY point cloud?)")
    out = {
        "points": pts,
        "meta": {},
        "normals": np.asarray(pc.normals) if pc.has_normals() else None,
        "colors": np.asarray(pc.colors) if pc.has_colors() else None,
    }
    if suf == ".pcd":
        out["origin"] = _pcd_viewpoint(path)
        good = np.isfinite(pts).all(axis=1)
        if not good.all():
            log.warning("%s: dropped %d invalid (NaN/Inf) points of %d", path, int((~good).sum()), len(pts))
            out["meta"]["dropped_invalid"] = int((~good).sum())
            for key in ("points", "normals", "colors"):
                out[key] = out[key][good] if out[key] is not None else None
    return out


PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")


def check_pcd(path: Path) -> None:
    """Check a PCD header for consistency and the data for the length it promises, before Open3D reads it
    (its reader runs past the end of a short binary file)."""
    with open(path, "rb") as fh:
        head = fh.read(65536)
    fields: dict = {}
    offset = 0
    for raw in head.split(b"\n"):
        offset += len(raw) + 1
        line = raw.decode("latin-1").strip()
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        if key not in PCD_KEYS:
            raise InputError(f"{path}: not a PCD header line: {line[:40]!r}")
        fields[key] = vals
        if key == "DATA":
            break
    else:
        raise InputError(f"{path}: not a PCD file (no DATA line in its header)")
    try:
        names, sizes, counts = (
            fields["FIELDS"],
            [int(v) for v in fields["SIZE"]],
            [int(v) for v in fields["COUNT"]],
        )
        types = fields["TYPE"]
        n = (
            int(fields["POINTS"][0])
            if "POINTS" in fields
            else int(fields["WIDTH"][0]) * int(fields["HEIGHT"][0])
        )
        data = fields["DATA"][0].lower()
    except (KeyError, IndexError, ValueError):
        raise InputError(
            f"{path}: PCD header lacks FIELDS/SIZE/TYPE/COUNT/POINTS/DATA or has a bad number"
        ) from None
    if not (len(names) == len(sizes) == len(types) == len(counts)) or n < 0:
        raise InputError(f"{path}: PCD header fields, sizes, types and counts do not match")
    for group in (("x", "y", "z"), ("normal_x", "normal_y", "normal_z")):  # Open3D reads past a partial one
        present = [g in names for g in group]
        if (group[0] == "x" or any(present)) and not all(present):
            raise InputError(f"{path}: PCD FIELDS need all of {' '.join(group)} (has {' '.join(names)[:60]})")
    if len(set(names)) != len(names):
        raise InputError(f"{path}: PCD FIELDS repeat a name ({' '.join(names)[:60]})")
    if (
        any(s not in (1, 2, 4, 8) for s in sizes)
        or any(t not in ("F", "I", "U") for t in types)
        or min(counts) < 1
    ):
        raise InputError(f"{path}: PCD header has an invalid SIZE, TYPE or COUNT")
    row = sum(s * c for s, c in zip(sizes, counts))
    rest = path.stat().st_size - offset
    if data == "binary":
        if rest < n * row:
            raise InputError(
                f"{path}: the header promises {n} points, the file holds data for {max(rest, 0) // row}"
            )
    elif data == "binary_compressed":
        with open(path, "rb") as fh:
            fh.seek(offset)
            sizes8 = fh.read(8)
        if len(sizes8) < 8:
            raise InputError(f"{path}: compressed PCD data missing")
        packed, unpacked = np.frombuffer(sizes8, "<u4")
        if packed > rest - 8 or unpacked != n * row:
            raise InputError(f"{path}: compressed PCD data does not match its header ({n} points)")
    elif data == "ascii":
        with open(path, "rb") as fh:
            fh.seek(offset)
            have = sum(1 for line in fh if line.strip())
        if have < n:
            raise InputError(f"{path}: the header promises {n} points, the file holds {have} rows")
    else:
        raise InputError(f"{path}: unknown PCD DATA type {data!r} (ascii, binary, binary_compressed)")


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


def _quaternion_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@CLOUD_READERS.register("conf")
def read_range_scans(path: Path) -> dict:
    """A registered set of range scans in the Stanford repository's form: a ``.conf`` whose lines
    ``bmesh FILE tx ty tz qi qj qk qr`` place each scan (world = R(q)ᵀ·p + t). The scans are merged; each
    point's ``origin`` lies far along its scan's viewing axis (local +z), where the scanner looked from."""
    import open3d as o3d

    pts, origins, names = [], [], []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        words = line.split()
        if not words or words[0] != "bmesh":
            continue
        try:
            name, vals = words[1], [float(v) for v in words[2:9]]
        except (IndexError, ValueError):
            raise InputError(f"{path}:{n}: expected 'bmesh FILE tx ty tz qi qj qk qr'") from None
        if len(vals) != 7:
            raise InputError(f"{path}:{n}: expected 'bmesh FILE tx ty tz qi qj qk qr'")
        scan = path.parent / name
        if not scan.exists():
            raise InputError(f"{scan}: range scan listed in {path.name} not found")
        local = np.asarray(o3d.io.read_point_cloud(str(scan)).points, np.float64)
        if len(local) == 0:
            raise InputError(f"{scan}: no points could be read")
        rot = _quaternion_matrix(*vals[3:]).T
        world = local @ rot.T + np.array(vals[:3])
        reach = 10.0 * float(np.linalg.norm(np.ptp(local, axis=0)))
        pts.append(world)
        origins.append(world + reach * rot[:, 2])
        names.append(name)
    if not pts:
        raise InputError(f"{path}: no 'bmesh' lines: not a registered range-scan set")
    return {"points": np.concatenate(pts), "origin": np.concatenate(origins), "meta": {"scans": names}}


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


def read_mesh(path: os.PathLike, offset: Optional[np.ndarray] = None) -> Mesh:
    """Read a triangle mesh (PLY, OBJ, OFF, STL); a file without faces is an error. ``offset`` (3,) is
    subtracted from the vertices in float64 (a GT mesh joins its scan's local frame); None: the mesh's own
    offset when it is georeferenced (``local_offset``)."""
    path = Path(path)
    suf = _check_file(path, suffixes(MESH_READERS), "mesh")
    v, f = MESH_READERS.get(suf[1:])(path)
    if len(v) == 0:
        raise InputError(f"{path}: no vertices could be read")
    if len(f) == 0:
        raise InputError(f"{path}: the mesh has no faces (a point cloud cannot be ground truth)")
    v = np.asarray(v, np.float64)
    _finite_or_fail(v, path)
    offset = local_offset(v) if offset is None else np.asarray(offset, np.float64)
    v = v if offset is None else v - offset
    _in_range_or_fail(v, path)
    return Mesh(v, f, meta={"source": str(path)}, offset=offset)


@MESH_READERS.register("ply")
@MESH_READERS.register("obj")
@MESH_READERS.register("off")
@MESH_READERS.register("stl")
def read_open3d_mesh(path: Path) -> tuple:
    """(vertices (V, 3), faces (F, 3)) through Open3D."""
    import open3d as o3d

    if path.suffix.lower() == ".ply":
        check_ply(path)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        m = o3d.io.read_triangle_mesh(str(path))
    return np.asarray(m.vertices), np.asarray(m.triangles)


def is_mesh_file(path: os.PathLike) -> bool:
    """True when ``path`` holds triangles (a PLY with faces, or any other mesh-only format)."""
    path = Path(path)
    suf = path.suffix.lower()
    if suf == ".ply":
        if not path.exists():
            return False
        with open(path, "rb") as fh:
            head = fh.read(4096)
        for line in head.split(b"\n"):
            if line.startswith(b"element face"):
                return int(line.split()[-1]) > 0
            if line.startswith(b"end_header"):
                break
        return False
    return suf in suffixes(MESH_READERS) and suf not in suffixes(CLOUD_READERS)


def _write_by_suffix(path: os.PathLike, registry: Registry, obj, what: str) -> None:
    path = Path(path)
    suf = path.suffix.lower()
    if suf not in suffixes(registry):
        raise InputError(
            f"{path}: cannot write {what} as {suf or '(none)'}; use one of {', '.join(suffixes(registry))}"
        )
    with atomic_path(path) as tmp:
        registry.get(suf[1:])(tmp, obj)


def write_cloud(path: os.PathLike, cloud: PointCloud) -> None:
    """Write a cloud by suffix: ``.ply``/``.pcd`` with normals and colours, or ``.xyz``/``.txt``/``.pts``
    text."""
    _write_by_suffix(path, CLOUD_WRITERS, cloud, "point clouds")


@CLOUD_WRITERS.register("xyz")
@CLOUD_WRITERS.register("txt")
@CLOUD_WRITERS.register("pts")
def write_table_cloud(path: Path, cloud: PointCloud) -> None:
    cols = [cloud.world_points()] + ([cloud.normals] if cloud.normals is not None else [])
    np.savetxt(path, np.concatenate(cols, axis=1), fmt="%.6f")


def _ply_header(elements: list) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", "comment written by cmgpipe"]
    for name, count, props in elements:
        lines.append(f"element {name} {count}")
        lines += [f"property {p}" for p in props]
    return ("\n".join(lines + ["end_header"]) + "\n").encode("ascii")


def _vertex_record(points: np.ndarray, offset, normals=None, colors=None):
    """(structured rows, PLY property lines): float x y z (double when there is an offset), float
    normals, uchar colours."""
    coord = ("<f8", "double") if offset is not None else ("<f4", "float")
    fields, props = [("p", coord[0], 3)], [f"{coord[1]} {a}" for a in "xyz"]
    if normals is not None:
        fields.append(("n", "<f4", 3))
        props += [f"float n{a}" for a in "xyz"]
    if colors is not None:
        fields.append(("c", "u1", 3))
        props += [f"uchar {c}" for c in ("red", "green", "blue")]
    rec = np.empty(len(points), np.dtype(fields))
    rec["p"] = world(points, offset) if offset is not None else points
    if normals is not None:
        rec["n"] = normals
    if colors is not None:
        rec["c"] = np.clip(np.round(np.asarray(colors, np.float64) * 255), 0, 255)
    return rec, props


@CLOUD_WRITERS.register("ply")
def write_ply_cloud(path: Path, cloud: PointCloud) -> None:
    """Binary PLY: float32 coordinates (double for a georeferenced cloud, world coordinates), float32
    normals, uchar colours."""
    rec, props = _vertex_record(cloud.points, cloud.offset, cloud.normals, cloud.colors)
    with open(path, "wb") as fh:
        fh.write(_ply_header([("vertex", len(rec), props)]))
        fh.write(rec.tobytes())


@CLOUD_WRITERS.register("pcd")
def write_open3d_cloud(path: Path, cloud: PointCloud) -> None:
    import open3d as o3d

    if not o3d.io.write_point_cloud(str(path), cloud.to_open3d(), write_ascii=False):
        raise InputError(f"{path}: could not write point cloud")


def write_normals(path: os.PathLike, normals: np.ndarray) -> None:
    """Write PCPNet-style ``.normals``: one ``nx ny nz`` row per query point."""
    with atomic_path(path) as tmp:
        np.savetxt(tmp, np.asarray(normals, np.float64), fmt="%.6f")


def write_mesh(path: os.PathLike, mesh: Mesh) -> None:
    """Write a mesh by suffix (PLY, OBJ, OFF, STL)."""
    _write_by_suffix(path, MESH_WRITERS, mesh, "meshes")


@MESH_WRITERS.register("ply")
def write_ply_mesh(path: Path, mesh: Mesh) -> None:
    """Binary PLY: float32 vertices (double with an offset), uchar vertex colours when the mesh has them,
    int32 triangles."""
    rec, props = _vertex_record(mesh.vertices, mesh.offset, None, mesh.vertex_colors)
    faces = np.empty(len(mesh.faces), np.dtype([("n", "u1"), ("v", "<i4", 3)]))
    faces["n"], faces["v"] = 3, mesh.faces
    with open(path, "wb") as fh:
        fh.write(
            _ply_header(
                [("vertex", len(rec), props), ("face", len(faces), ["list uchar int vertex_indices"])]
            )
        )
        fh.write(rec.tobytes())
        fh.write(faces.tobytes())


@MESH_WRITERS.register("obj")
@MESH_WRITERS.register("off")
@MESH_WRITERS.register("stl")
def write_open3d_mesh(path: Path, mesh: Mesh) -> None:
    import open3d as o3d

    if not o3d.io.write_triangle_mesh(str(path), mesh.to_open3d(), write_ascii=False):
        raise InputError(f"{path}: could not write mesh")


def write_ply_points(path: os.PathLike, xyz_chunks: Iterable[np.ndarray], normals: np.ndarray) -> None:
    """Stream a binary PLY: double x y z from successive (n, 3) float64 ``xyz_chunks`` (world coordinates,
    e.g. read straight from a LAS) and float normals from the matching rows of (N, 3) ``normals`` (an array
    or a memmap); for clouds larger than memory. Atomic."""
    n = len(normals)
    props = ["double x", "double y", "double z", "float nx", "float ny", "float nz"]
    header = _ply_header([("vertex", n, props)])
    row = np.dtype([("p", "<f8", 3), ("n", "<f4", 3)])
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(header)
            s = 0
            for xyz in xyz_chunks:
                rec = np.empty(len(xyz), row)
                rec["p"], rec["n"] = xyz, normals[s : s + len(xyz)]
                fh.write(rec.tobytes())
                s += len(xyz)
        if s != n:
            raise InputError(f"{path}: {s} points for {n} normals")
