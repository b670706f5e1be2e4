"""The Stage protocol.

A stage is a small frozen dataclass: its fields are its parameters (set only in the
constructor) and ``apply(state) -> state`` does the work, usually by calling a pure array
function. ``summary(state)`` gives a one-line description of the result for the report.
"""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Dict

from pipeline.data import State


class Stage:
    """Base class for stages; subclasses are ``@dataclass(frozen=True)`` and registered."""

    type_name: ClassVar[str] = "stage"

    def apply(self, state: State) -> State:  # pragma: no cover - interface
        raise NotImplementedError

    def summary(self, state: State) -> str:
        c = state.cloud
        return f"{len(c)} points" if c is not None else ""

    def get_params(self) -> Dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def validate(self) -> None:
        """Check parameters without running; raise ConfigError when invalid."""


def stage_from_config(type_name: str, params: dict | None = None) -> Stage:
    """Build a registered stage from its type name and parameters."""
    from pipeline.errors import ConfigError
    from pipeline.registry import STAGES

    cls = STAGES.get(type_name)
    params = dict(params or {})
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(params) - names)
    if unknown:
        raise ConfigError(f"stage {type_name!r} has no parameter(s) {', '.join(unknown)}; "
                          f"valid: {', '.join(sorted(names))}")
    try:
        stage = cls(**params)
    except TypeError as e:
        raise ConfigError(f"stage {type_name!r}: {e}") from None
    stage.validate()
    return stage
