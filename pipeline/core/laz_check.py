"""Structural checks of a LAZ file's compression record and chunks before lazrs decodes it.

lazrs allocates each chunk's buffers from sizes stored in the file and aborts the whole process (no
exception) when an allocation fails, so a corrupt size must be caught here:
- the laszip VLR's chunk size: variable (2**32 - 1) or not beyond max(point count, 2**20);
- the chunk table: its offset, version and chunk count fit the file and the point count, its decoded
  entries fit the point data (a corrupt count or offset made lazrs ask for tens of gigabytes);
- for layered chunks (LAS 1.4 point formats 6–10, item version 3): in each chunk the stored point count
  fits the chunk and the layer sizes add up to no more than its bytes (a layer size with a flipped high
  byte asks for gigabytes).
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import List, Optional, Tuple

from cmgpipe.core.errors import InputError

VARIABLE_CHUNKS = 0xFFFFFFFF
CHUNKED_COMPRESSORS = (2, 3)  # pointwise chunked, layered chunked: a chunk table after the point data
_LAYERED_TYPES = {10: 9, 11: 1, 12: 2, 13: 1}  # item type → layers per chunk; type 14 (bytes): one per byte


def laszip_record(vlr_bytes: bytes, vlrs: int) -> Optional[bytes]:
    """The laszip VLR's payload among ``vlrs`` VLRs in ``vlr_bytes`` (the bytes between the public header
    and the point data), or None."""
    pos = 0
    for _ in range(vlrs):
        if pos + 54 > len(vlr_bytes):
            return None
        user, record, length = vlr_bytes[pos + 2 : pos + 18], *struct.unpack_from("<HH", vlr_bytes, pos + 18)
        if user.rstrip(b"\0") == b"laszip encoded" and record == 22204:
            return vlr_bytes[pos + 54 : pos + 54 + length]
        pos += 54 + length
    return None


def check_laz(path: Path, fh, record: bytes, data_offset: int, count: int, size: int) -> None:
    """Raise a one-line InputError when the laszip ``record`` or the chunks after ``data_offset`` of the
    open binary file ``fh`` (``size`` bytes, ``count`` points) hold sizes lazrs could not allocate."""
    if len(record) < 34:
        raise InputError(f"{path}: corrupt LAZ compression record ({len(record)} bytes)")
    chunk = struct.unpack_from("<I", record, 12)[0]
    if chunk != VARIABLE_CHUNKS and chunk > max(count, 2**20):
        raise InputError(f"{path}: corrupt LAZ compression record (chunk size {chunk})")
    layout = _layered_layout(path, record)
    (compressor,) = struct.unpack_from("<H", record, 0)
    chunked = compressor in CHUNKED_COMPRESSORS and count > 0
    chunks = _chunks(path, fh, record, data_offset, count, size) if chunked else []
    if layout is None:
        return
    raw_bytes, layers = layout
    for k, (offset, points, nbytes) in enumerate(chunks):
        if nbytes == 0:
            continue
        fh.seek(offset + raw_bytes)
        head = fh.read(4 + 4 * layers)
        if len(head) < 4 + 4 * layers:
            raise InputError(f"{path}: LAZ chunk {k} is cut short")
        stored, *sizes = struct.unpack(f"<{1 + layers}I", head)
        if stored > max(points, 1) or raw_bytes + len(head) + sum(sizes) > nbytes:
            raise InputError(f"{path}: corrupt LAZ chunk {k} (its sizes exceed its {nbytes} bytes)")


def _layered_layout(path: Path, record: bytes) -> Optional[Tuple[int, int]]:
    """(bytes of the raw first point, layer-size fields per chunk) when every item is layered, else None."""
    (items,) = struct.unpack_from("<H", record, 32)
    if len(record) < 34 + 6 * items:
        raise InputError(f"{path}: corrupt LAZ compression record (its items run past it)")
    raw = layers = 0
    for i in range(items):
        kind, size, version = struct.unpack_from("<HHH", record, 34 + 6 * i)
        if version < 3 or (kind not in _LAYERED_TYPES and kind != 14):
            return None
        raw += size
        layers += size if kind == 14 else _LAYERED_TYPES[kind]
    return raw, layers


def _chunks(path: Path, fh, record: bytes, data_offset: int, count: int, size: int) -> List[tuple]:
    """(file offset, points, bytes) of each chunk, from the chunk table (decoded by lazrs once its header
    is known to fit the file)."""
    import lazrs

    fh.seek(data_offset)
    head = fh.read(8)
    if len(head) < 8:
        raise InputError(f"{path}: LAZ point data is cut short")
    (table_at,) = struct.unpack("<q", head)
    if table_at == -1:  # no table written: a single stream, nothing to hold against it
        return []
    if not data_offset + 8 <= table_at <= size - 8:
        raise InputError(f"{path}: corrupt LAZ chunk table offset ({table_at})")
    fh.seek(table_at)
    version, n = struct.unpack("<II", fh.read(8))
    if version != 0 or n > count or n > size - data_offset:
        raise InputError(f"{path}: corrupt LAZ chunk table ({n} chunks for {count} points)")
    fh.seek(data_offset)
    try:
        table = lazrs.read_chunk_table(fh, lazrs.LazVlr(record))
    except (KeyboardInterrupt, SystemExit):
        raise
    # lazrs raises its own errors, and a Rust panic as a BaseException: one line for all
    except BaseException as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise InputError(f"{path}: corrupt LAZ chunk table ({msg})") from None
    out, at = [], data_offset + 8
    for points, nbytes in table or []:
        if nbytes < 0 or at + nbytes > table_at:
            raise InputError(f"{path}: corrupt LAZ chunk table (a chunk runs past the point data)")
        out.append((at, points, nbytes))
        at += nbytes
    return out
