"""PCPNet's file conventions in one place.

A shape ``NAME`` is ``NAME.xyz`` (points) with ``NAME.normals`` (annotated normals) and optionally
``NAME.pidx`` (query indices) beside it; a noisy variant is ``NAME_noise_white_S.xyz`` with S one of
``1.00e-02``, ``5.00e-02``, ``1.00e-01`` (σ = 0.12 %, 0.6 %, 1.2 % of the bbox diagonal); a list file
``lists/SET.txt`` names one shape per line, relative to the folder above ``lists/``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import List, Optional, Tuple

from cmgpipe.core.errors import InputError

NOISY = re.compile(r"^(?P<clean>.+)_noise_white_(?P<s>[0-9.eE+-]+)$")
NOISE_BY_SUFFIX = {"1.00e-02": 0.00125, "5.00e-02": 0.006, "1.00e-01": 0.012}


def split_noisy(name: str) -> Optional[Tuple[str, float]]:
    """``"x_noise_white_1.00e-02"`` → ``("x", 0.00125)``; None for a clean name. Unknown suffixes S
    map to σ = 0.12·S (the convention behind the three standard levels)."""
    m = NOISY.match(name)
    if not m:
        return None
    s = m.group("s")
    return m.group("clean"), NOISE_BY_SUFFIX.get(s, 0.12 * float(s))


def clean_path(path: Path) -> Optional[Path]:
    """The clean sibling ``NAME.xyz`` of a noisy ``NAME_noise_white_S.xyz`` (None for a clean name)."""
    split = split_noisy(Path(path).stem)
    return None if split is None else Path(path).with_name(split[0] + Path(path).suffix)


def list_folder(list_file: Path) -> Path:
    """The shape folder of a list file (the parent of ``lists/``, else the list's own folder)."""
    p = Path(list_file)
    return p.parent.parent if p.parent.name == "lists" else p.parent


def read_list(path: Path) -> List[str]:
    """Shape names of a list file (blank lines and ``#`` comments skipped)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such list file")
    return [ln.strip() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]


def list_shapes(list_file: Path) -> List[Path]:
    """The ``.xyz`` paths a list file names."""
    folder = list_folder(list_file)
    return [folder / f"{n}.xyz" for n in read_list(list_file)]
