"""Property-based fuzzing of every cloud and mesh reader (hypothesis, a bounded number of examples):
whatever the bytes, a read returns finite points that the file really holds, or raises InputError with
a one-line message — never another exception, never made-up points."""

import os
import struct

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from cmgpipe.core.data import PointCloud  # noqa: E402
from cmgpipe.core.errors import InputError  # noqa: E402
from cmgpipe.core.io import read_cloud, read_mesh, write_cloud, write_mesh  # noqa: E402
from cmgpipe.geometry.shapes import make_shape  # noqa: E402

EXAMPLES = int(os.environ.get("CMGPIPE_FUZZ_EXAMPLES", "40"))  # CI: bounded; raise it to hunt
HUNTING = "CMGPIPE_FUZZ_EXAMPLES" in os.environ  # fresh random examples; otherwise the same ones every run
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=not HUNTING,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
CLOUD_SUFFIXES = [".ply", ".xyz", ".pcd", ".las", ".laz"]


def _points(n=64, seed=0):
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return (p / np.linalg.norm(p, axis=1, keepdims=True)).astype(np.float32)


def _valid_file(tmp_path, suffix, n=64):
    path = tmp_path / f"base{suffix}"
    p = _points(n)
    write_cloud(path, PointCloud(p, normals=p))
    return path


def _check_read(path, reader=read_cloud):
    try:
        got = reader(path)
    except InputError as e:
        assert str(e) and "\n" not in str(e).strip()
        return None
    pts = got.points if hasattr(got, "points") else got.vertices
    assert len(pts) > 0 and np.isfinite(pts).all()
    return got


@FUZZ
@given(
    suffix=st.sampled_from(CLOUD_SUFFIXES),
    cut=st.floats(0.0, 1.0),
    flips=st.lists(st.integers(0, 10**6), max_size=6),
)
def test_truncated_or_flipped_clouds_fail_cleanly(tmp_path, suffix, cut, flips):
    data = bytearray(_valid_file(tmp_path, suffix).read_bytes())
    data = data[: int(len(data) * cut)]
    for f in flips:
        if data:
            data[f % len(data)] ^= 0xFF
    bad = tmp_path / f"fuzz{suffix}"
    bad.write_bytes(bytes(data))
    got = _check_read(bad)
    if got is not None and suffix in (".ply", ".pcd"):
        assert len(got) <= 64  # never more points than were written


@FUZZ
@given(claimed=st.integers(1, 200), ascii_format=st.booleans())
def test_ply_header_counts_are_held_against_the_data(tmp_path, claimed, ascii_format):
    p = _points(64)
    if ascii_format:
        body = "".join(f"{x} {y} {z}\n" for x, y, z in p).encode()
        fmt = b"ascii"
    else:
        body = p.astype("<f4").tobytes()
        fmt = b"binary_little_endian"
    header = b"ply\nformat " + fmt + b" 1.0\nelement vertex %d\n" % claimed
    header += b"property float x\nproperty float y\nproperty float z\nend_header\n"
    path = tmp_path / "claims.ply"
    path.write_bytes(header + body)
    got = _check_read(path)
    if claimed > 64:
        assert got is None  # a header that promises more than the file holds is an error
    else:
        assert got is not None and len(got) == claimed
        assert np.allclose(got.points, p[:claimed], atol=1e-6)


TOKENS = st.sampled_from(["1", "-2.5", "3e2", "nan", "inf", "abc", "", "1,2", "0x1", "1e400"])


@FUZZ
@given(rows=st.lists(st.lists(TOKENS, min_size=0, max_size=7), min_size=0, max_size=12))
def test_text_tables_are_numeric_xyz_or_an_error(tmp_path, rows):
    path = tmp_path / "t.xyz"
    path.write_text("\n".join(" ".join(r) for r in rows) + "\n")
    got = _check_read(path)
    if got is not None:
        assert got.points.shape[1] == 3


@FUZZ
@given(suffix=st.sampled_from([".ply", ".off", ".obj", ".stl"]), cut=st.floats(0.0, 1.0))
def test_truncated_meshes_fail_cleanly(tmp_path, suffix, cut):
    path = tmp_path / f"m{suffix}"
    write_mesh(path, make_shape("box"))
    data = path.read_bytes()
    bad = tmp_path / f"fuzz{suffix}"
    bad.write_bytes(data[: int(len(data) * cut)])
    got = _check_read(bad, read_mesh)
    if got is not None:
        assert len(got.faces) > 0 and got.faces.max() < len(got.vertices)


def _layer_size_byte(data, chunk_at):
    """The high byte of the first layer size of the layered LAZ chunk starting at ``chunk_at`` (0: the
    first chunk): after the chunk's raw first point (one record) and its point count."""
    data_offset, record_length = struct.unpack_from("<I", data, 96)[0], struct.unpack_from("<H", data, 105)[0]
    return (chunk_at or data_offset + 8) + record_length + 4 + 3


def _table_at(data):
    """Where a LAZ file's chunk table starts (the 8 bytes at the start of its point data say)."""
    return struct.unpack_from("<q", data, struct.unpack_from("<I", data, 96)[0])[0]


def _flipped(tmp_path, suffix, at):
    data = bytearray(_valid_file(tmp_path, suffix).read_bytes())
    at = at(data) if callable(at) else at
    data[at] ^= 0xFF
    bad = tmp_path / f"bad{suffix}"
    bad.write_bytes(bytes(data))
    return bad


@pytest.mark.parametrize(
    "suffix,at,message",
    [
        (".pcd", lambda d: d.index(b"normal_x"), "need all of normal_x"),  # Open3D segfaulted on it
        (".las", 103, "VLRs"),  # the VLR count's high byte: laspy read millions of VLRs
        (".las", 110, "promises"),  # the point count's high byte
        (".laz", lambda d: d.index(b"laszip encoded") - 2 + 54 + 15, "chunk size"),  # lazrs aborted on it
        (".laz", lambda d: _layer_size_byte(d, 0), "corrupt LAZ chunk 0"),  # so it did on a layer size,
        (".laz", lambda d: struct.unpack_from("<I", d, 96)[0], "chunk table"),  # the table's offset,
        (".laz", lambda d: _table_at(d) + 7, "chunk table"),  # and its chunk count
    ],
)
def test_corrupt_headers_that_crashed_readers_are_one_line_errors(tmp_path, suffix, at, message):
    with pytest.raises(InputError, match=message):
        read_cloud(_flipped(tmp_path, suffix, at))


def test_every_chunk_of_a_layered_laz_is_checked(tmp_path):
    lazrs = pytest.importorskip("lazrs")
    path = tmp_path / "big.laz"
    p = _points(120_000, seed=3)
    write_cloud(path, PointCloud(p, normals=p))
    assert np.allclose(read_cloud(path).points, p, atol=1e-3)  # three chunks of 50,000 points pass
    data = bytearray(path.read_bytes())
    record_at = data.index(b"laszip encoded") - 2 + 54
    vlr = lazrs.LazVlr(bytes(data[record_at : record_at + struct.unpack_from("<H", data, record_at - 34)[0]]))
    with open(path, "rb") as fh:
        fh.seek(struct.unpack_from("<I", data, 96)[0])
        table = lazrs.read_chunk_table(fh, vlr)
    assert len(table) == 3
    second = struct.unpack_from("<I", data, 96)[0] + 8 + table[0][1]
    data[_layer_size_byte(data, second)] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(InputError, match="corrupt LAZ chunk 1"):
        read_cloud(path)
