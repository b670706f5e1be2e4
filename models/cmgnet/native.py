"""The optional native CPU kernels (``native_kernels.c``): patch kNN, fused gather-add-max, fused
affine-ReLU, fused LFE edge block, max over points, feature radii, scaled offsets, geodesic patches
(Dijkstra on a neighbour graph). Compiled on
first use, loaded with ctypes.

The C file is built once per machine with the system C compiler (``$CC``, else ``cc``) into
``$CMGPIPE_CACHE`` (default ``~/.cache/cmgpipe``, else a per-user temp folder), named by a hash of
source, flags and compiler, written to a temporary name and renamed, so concurrent first runs never
load a half-written library. When no compiler is found, compilation fails, or ``CMGPIPE_NATIVE=0``
is set, ``native_library()`` returns None and callers use the PyTorch paths (same results up to
float rounding and ties in kNN).

Threads: the kernels parallelise with OpenMP. Loaded after ``import torch``, its ``libgomp.so.1``
resolves to the copy PyTorch already loaded, so the rows run on PyTorch's own worker threads. (With
Python threads instead, PyTorch's OpenMP workers, still spinning after the previous op, would
compete with them for the cores.)
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("native_kernels.c")
# In order of preference. 512-bit autovectorisation made gather-add-max, max over points and
# affine-ReLU 20-45 % faster on AVX-512; without -fopenmp the kernels run on one thread; without
# -march=native they get the baseline ISA (4 lanes).
FLAG_SETS = (
    ["-O3", "-march=native", "-mprefer-vector-width=512", "-fopenmp"],
    ["-O3", "-march=native", "-fopenmp"],
    ["-O3", "-fopenmp"],
    ["-O3", "-march=native"],
    ["-O3"],
)


def cache_dirs() -> list:
    """Where the built library may live: ``$CMGPIPE_CACHE``, else ``~/.cache/cmgpipe``, then a per-user
    temp folder."""
    if os.environ.get("CMGPIPE_CACHE"):
        return [Path(os.environ["CMGPIPE_CACHE"])]
    user = os.getuid() if hasattr(os, "getuid") else os.environ.get("USERNAME", "user")
    return [Path.home() / ".cache" / "cmgpipe", Path(tempfile.gettempdir()) / f"cmgpipe-{user}"]


def _compile(cc: str, flags: list, target: Path) -> bool:
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        res = subprocess.run(
            [cc, *flags, "-shared", "-fPIC", "-o", tmp, str(SOURCE)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        if res.returncode != 0:
            log.debug("native kernels: %s %s failed: %s", cc, " ".join(flags), res.stderr.strip()[:300])
            return False
        os.replace(tmp, target)
        return True
    except (OSError, subprocess.SubprocessError) as e:
        log.debug("native kernels: cannot run %s: %s", cc, e)
        return False
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


# each kernel's arguments, one letter an argument: p pointer, q int64, i int, f float
SIGNATURES = {
    "cmg_knn": "pqqqqqiip",
    "cmg_gather_add_max": "piqpppqqip",
    "cmg_affine_relu": "pippqqqpii",
    "cmg_edge_block": "ppppqqqqip",
    "cmg_max_mid": "piqqqpi",
    "cmg_max_dist": "piqpqqqqip",
    "cmg_scaled_offsets": "ppqqqqqfip",
    "cmg_sheet_knn": "ppppqpppqffqqipp",
}
SIZE_LIMITS = ("cmg_edge_block_max_g", "cmg_edge_block_max_layers", "cmg_knn_max_k", "cmg_knn_max_n")
CTYPES = {"p": ctypes.c_void_p, "q": ctypes.c_int64, "i": ctypes.c_int, "f": ctypes.c_float}


def _load(path: Path):
    import torch  # noqa: F401  (PyTorch's libgomp first, so the kernel binds to it; see above)

    lib = ctypes.CDLL(str(path))
    for name, args in SIGNATURES.items():
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = [CTYPES[a] for a in args], None
    for name in SIZE_LIMITS:
        getattr(lib, name).restype = ctypes.c_int
    return lib


@functools.lru_cache(maxsize=None)
def native_library():
    """The loaded kernels (ctypes CDLL: ``cmg_knn``, ``cmg_gather_add_max``, ``cmg_affine_relu``,
    ``cmg_edge_block``, ``cmg_max_mid``, ``cmg_max_dist``, ``cmg_scaled_offsets``, ``cmg_sheet_knn`` and
    their size limits), or None: then every caller runs its PyTorch path."""
    if os.environ.get("CMGPIPE_NATIVE", "1") == "0":
        return None
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None or not SOURCE.exists():
        log.debug("native kernels: no C compiler or source; using PyTorch")
        return None
    src = SOURCE.read_bytes()
    for folder in cache_dirs():
        for flags in FLAG_SETS:
            key = hashlib.sha256(src + " ".join([cc, *flags, platform.machine()]).encode()).hexdigest()[:16]
            target = folder / f"kernels-{key}.so"
            try:
                if target.exists() or _compile(cc, flags, target):
                    lib = _load(target)
                    log.info("native kernels in use (%s, %s)", target.name, " ".join(flags))
                    return lib
            except (OSError, AttributeError) as e:  # AttributeError: a library without an expected symbol
                log.debug("native kernels: cannot build or load %s: %s", target, e)
    log.info("native kernels unavailable (see debug log); using PyTorch")
    return None
