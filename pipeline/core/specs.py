"""Parsers for the short specs users type: ``pca:k=16``, ``key=value`` pairs, number lists."""

from __future__ import annotations

import math
from typing import List, Sequence, Tuple

from cmgpipe.core.errors import ConfigError


def scalar(text: str):
    """A YAML scalar (``16`` → int, ``0.1`` → float, ``true``, ``null``, else the string)."""
    import yaml

    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    if isinstance(value, (dict, list)):
        raise ConfigError(f"value {text!r} must be a single number, word or true/false")
    return value


def key_values(items: Sequence[str], what: str = "option") -> dict:
    """``["k=16", "radius=0.1"]`` → ``{"k": 16, "radius": 0.1}``."""
    out = {}
    for item in items:
        key, eq, val = item.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"{what} {item!r} must look like key=value")
        out[key.strip()] = scalar(val.strip())
    return out


def parse_spec(spec: str) -> Tuple[str, dict]:
    """``"pca:k=64,radius=0.1"`` → ``("pca", {"k": 64, "radius": 0.1})``."""
    name, _, rest = spec.partition(":")
    name = name.strip()
    if not name:
        raise ConfigError(f"spec {spec!r} names no method")
    return name, key_values([t for t in rest.split(",") if t.strip()], f"parameter of {name!r}")


def split_specs(text: str) -> List[str]:
    """``"pca:k=16,radius=0.1,jet,cmgnet"`` → ``["pca:k=16,radius=0.1", "jet", "cmgnet"]`` (a ``key=value``
    token without ``:`` continues the previous spec's parameters)."""
    out: List[str] = []
    for tok in filter(None, (t.strip() for t in text.split(","))):
        if "=" in tok and ":" not in tok and out:
            out[-1] += "," + tok
        else:
            out.append(tok)
    return out


def number_list(text: str, what: str, minimum: float = -math.inf) -> List[float]:
    """``"0,0.006"`` → ``[0.0, 0.006]``; finite numbers ≥ ``minimum``, at least one."""
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"{what}: expected comma-separated numbers, got {text!r}") from None
    if not values:
        raise ConfigError(f"{what}: expected at least one number, got {text!r}")
    bad = [v for v in values if not math.isfinite(v) or v < minimum]
    if bad:
        raise ConfigError(f"{what}: {bad[0]:g} is not a finite number >= {minimum:g}")
    return values
