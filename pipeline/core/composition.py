"""Pipelines of named stages (scikit-learn style) and their data form (PDAL style: YAML or a dict)."""

from __future__ import annotations

import logging
import time
from typing import Dict, List, Optional, Sequence, Tuple, Union

from cmgpipe.core.data import State
from cmgpipe.core.errors import ConfigError
from cmgpipe.core.report import Report, StageRecord, jsonable
from cmgpipe.core.stage import Stage, stage_from_config

log = logging.getLogger(__name__)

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

    def run(
        self, state: Optional[State] = None, progress: bool = False, device: Optional[str] = None
    ) -> Tuple[State, Report]:
        """Apply every stage in order → (final state, report). ``progress``: a bar over stages;
        ``device``: the torch device for learned providers not given one (default: the state's)."""
        from tqdm.auto import tqdm

        state = state if state is not None else State(seed=self.seed)
        if state.seed != self.seed:
            state = state.replace(seed=self.seed)
        if device is not None and state.device != device:
            state = state.replace(device=device)
        report = Report(seed=self.seed, device=state.device)
        bar = tqdm(self.steps, unit="stage", disable=not progress, leave=False)
        for name, stage in bar:
            bar.set_description(name)
            t0 = time.perf_counter()
            state = stage.apply(state)
            dt = time.perf_counter() - t0
            summary = stage.summary(state)
            log.info("%-12s %-12s %6.2fs  %s", name, stage.type_name, dt, summary)
            details = jsonable(stage.details(state))
            report.stages.append(StageRecord(name, stage.type_name, stage.get_params(), dt, summary, details))
        report.metrics = dict(state.metrics)
        return state, report

    # --- pipelines as data (PDAL) ---
    def to_config(self) -> dict:
        return {
            "seed": self.seed,
            "steps": [
                {"name": n, "type": s.type_name, "params": jsonable(s.get_params())} for n, s in self.steps
            ],
        }

    @classmethod
    def from_config(cls, config: dict) -> "Pipeline":
        if not isinstance(config, dict) or not isinstance(config.get("steps"), list):
            raise ConfigError("a pipeline is a mapping with a 'steps' list")
        if not config["steps"]:
            raise ConfigError("the pipeline has no steps")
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
        return cls.from_config(parse_yaml(text))

    def __repr__(self):
        inner = ", ".join(f"{n}={s!r}" for n, s in self.steps)
        return f"Pipeline([{inner}], seed={self.seed})"


def parse_yaml(text: str):
    """YAML text → data; malformed YAML is a one-line ConfigError."""
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"invalid YAML: {str(e).splitlines()[0]}") from None
    except RecursionError:
        raise ConfigError("invalid YAML: nested too deeply") from None
