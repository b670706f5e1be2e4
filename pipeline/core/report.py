"""The record of one run (PDAL-style): every stage with its parameters, seconds and summary, the
metrics with their definitions, the seed and the package versions."""

from __future__ import annotations

import json
import platform
from dataclasses import asdict, dataclass, field
from typing import Any, Dict, List

import numpy as np

from cmgpipe.core.metric_table import definitions


def package_versions() -> Dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for pkg in ("cmgpipe", "numpy", "scipy", "open3d", "torch", "pymeshlab", "click"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "missing"
    return out


@dataclass
class StageRecord:
    name: str
    type: str
    params: Dict[str, Any]
    seconds: float
    summary: str
    details: Dict[str, Any] = field(default_factory=dict)


@dataclass
class Report:
    """The record of one run: stages applied, metrics, seed and package versions."""

    stages: List[StageRecord] = field(default_factory=list)
    metrics: Dict[str, float] = field(default_factory=dict)
    seed: int = 0
    device: str = "auto"
    versions: Dict[str, str] = field(default_factory=package_versions)
    definitions: Dict[str, str] = field(default_factory=definitions)

    def to_dict(self) -> dict:
        return jsonable(asdict(self))

    def to_json(self, **kw) -> str:
        return json.dumps(self.to_dict(), indent=2, **kw)

    @property
    def total_seconds(self) -> float:
        return float(sum(s.seconds for s in self.stages))


def jsonable(x):
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x
