"""Pipelines of named stages, their YAML form, and the run report."""
from __future__ import annotations

import json
import logging
import platform
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from pipeline.data import State
from pipeline.errors import ConfigError
from pipeline.stage import Stage, stage_from_config

log = logging.getLogger(__name__)

METRIC_DEFINITIONS = {
    "cd": "Chamfer distance (paper Eq. 1): mean squared nearest distance recon→GT plus GT→recon, "
          "distances divided by the GT bbox diagonal",
    "smd": "surface mean distance: 0.5 * (mean dist recon→GT surface + mean dist GT→recon surface) / GT diagonal",
    "hausdorff": "max of both one-sided maximum distances / GT diagonal",
    "fscore": "harmonic mean of precision (recon samples within tau of GT) and recall (GT samples within tau "
              "of recon), tau a fraction of the GT diagonal",
    "normal_rmse_deg": "RMS unoriented angle (degrees) to the annotated normals of the query points",
    "normal_cnd_deg": "RMS unoriented angle (degrees) to the normal of the closest clean-surface point (CND)",
    "pgp{a}": "fraction of query points with unoriented angle error (CND) below a degrees",
    "pgp_auc": "area under the PGP curve over 0..30 degrees, normalised to [0, 1]",
    "orientation_error_rate": "fraction of oriented normals pointing against the ground-truth normal",
}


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


@dataclass
class Report:
    """The record of one run: stages applied, metrics, seed and package versions."""

    stages: List[StageRecord] = field(default_factory=list)
    metrics: Dict[str, float] = field(default_factory=dict)
    seed: int = 0
    versions: Dict[str, str] = field(default_factory=package_versions)
    definitions: Dict[str, str] = field(default_factory=lambda: dict(METRIC_DEFINITIONS))

    def to_dict(self) -> dict:
        return _jsonable(asdict(self))

    def to_json(self, **kw) -> str:
        return json.dumps(self.to_dict(), indent=2, **kw)

    @property
    def total_seconds(self) -> float:
        return float(sum(s.seconds for s in self.stages))


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


Step = Tuple[str, Stage]


class Pipeline:
    """An ordered list of named stages (scikit-learn style).

    ``pipe["normals"]`` gets a stage by name, ``pipe[1:3]`` a sub-pipeline, ``run()`` applies all.
    """

    def __init__(self, steps: Sequence[Union[Step, Stage]], seed: int = 0):
        named: List[Step] = []
        for s in steps:
            name, stage = s if isinstance(s, tuple) else (s.type_name, s)
            if not isinstance(stage, Stage):
                raise ConfigError(f"step {name!r} is not a Stage: {stage!r}")
            named.append((name, stage))
        names = [n for n, _ in named]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ConfigError(f"duplicate step names: {', '.join(dupes)}")
        self.steps = named
        self.seed = int(seed)

    def __len__(self):
        return len(self.steps)

    def __getitem__(self, key):
        if isinstance(key, slice):
            return Pipeline(self.steps[key], seed=self.seed)
        if isinstance(key, int):
            return self.steps[key][1]
        for n, s in self.steps:
            if n == key:
                return s
        raise KeyError(f"no step {key!r}; steps: {', '.join(n for n, _ in self.steps)}")

    @property
    def named_steps(self) -> Dict[str, Stage]:
        return dict(self.steps)

    def run(self, state: Optional[State] = None, progress: bool = False) -> Tuple[State, Report]:
        """Apply every stage in order → (final state, report). ``progress``: a bar over stages."""
        from tqdm.auto import tqdm

        state = state if state is not None else State(seed=self.seed)
        if state.seed != self.seed:
            state = state.replace(seed=self.seed)
        report = Report(seed=self.seed)
        bar = tqdm(self.steps, unit="stage", disable=not progress, leave=False)
        for name, stage in bar:
            bar.set_description(name)
            t0 = time.perf_counter()
            state = stage.apply(state)
            dt = time.perf_counter() - t0
            summary = stage.summary(state)
            log.info("%-12s %-12s %6.2fs  %s", name, stage.type_name, dt, summary)
            report.stages.append(StageRecord(name, stage.type_name, stage.get_params(), dt, summary))
        report.metrics = dict(state.metrics)
        return state, report

    # --- pipelines as data (PDAL) ---
    def to_config(self) -> dict:
        return {"seed": self.seed,
                "steps": [{"name": n, "type": s.type_name, "params": _jsonable(s.get_params())}
                          for n, s in self.steps]}

    @classmethod
    def from_config(cls, config: dict) -> "Pipeline":
        if not isinstance(config, dict) or not isinstance(config.get("steps"), list):
            raise ConfigError("a pipeline is a mapping with a 'steps' list")
        steps = []
        for i, item in enumerate(config["steps"]):
            if not isinstance(item, dict) or "type" not in item:
                raise ConfigError(f"step {i} must be a mapping with a 'type'")
            stage = stage_from_config(item["type"], item.get("params"))
            steps.append((item.get("name", item["type"]), stage))
        seed = config.get("seed", 0)
        if not isinstance(seed, int):
            raise ConfigError("seed must be an integer")
        return cls(steps, seed=seed)

    def to_yaml(self) -> str:
        import yaml

        return yaml.safe_dump(self.to_config(), sort_keys=False)

    @classmethod
    def from_yaml(cls, text: str) -> "Pipeline":
        import yaml

        try:
            cfg = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise ConfigError(f"invalid YAML: {str(e).splitlines()[0]}") from None
        return cls.from_config(cfg)

    def __repr__(self):
        inner = ", ".join(f"{n}={s!r}" for n, s in self.steps)
        return f"Pipeline([{inner}], seed={self.seed})"
