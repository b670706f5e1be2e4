"""The Stage protocol.

A stage is a small frozen dataclass: its fields are its parameters (set only in the
constructor) and ``apply(state) -> state`` does the work, usually by calling a provider of one of
the families (estimators, orienters, denoisers, reconstructors) or a pure array function.
``summary(state)`` gives a one-line description of the result for the report, ``details(state)`` the
figures behind it (a flat dict, e.g. what an estimator measured and decided).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Dict

from cmgpipe.core.data import State
from cmgpipe.core.errors import ConfigError
from cmgpipe.core.registry import STAGES


class Stage:
    """Base class for stages; subclasses are ``@dataclass(frozen=True)`` and registered in ``STAGES``."""

    type_name: ClassVar[str] = "stage"

    def apply(self, state: State) -> State:  # pragma: no cover - interface
        raise NotImplementedError

    def summary(self, state: State) -> str:
        c = state.cloud
        return f"{len(c)} points" if c is not None else ""

    def details(self, state: State) -> Dict[str, Any]:
        """Figures of this stage's result for the run's record (empty unless a stage has some)."""
        return {}

    def get_params(self) -> Dict[str, Any]:
        """The constructor parameters (scikit-learn's ``get_params``)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def set_params(self, **params) -> "Stage":
        """A copy with some parameters changed (stages are frozen), checked like a new stage."""
        return stage_from_config(self.type_name, {**self.get_params(), **params})

    def validate(self) -> None:
        """Check parameters without running; raise ConfigError when invalid."""


def stage_from_config(type_name: str, params: dict | None = None) -> Stage:
    """Build a registered stage from its type name and parameters (checked, then validated)."""
    if not isinstance(params, (dict, type(None))):
        raise ConfigError(f"stage {type_name!r}: params must be a mapping, got {type(params).__name__}")
    stage = STAGES.build(type_name, params)
    stage.validate()
    return stage


def describe(method: str, params: dict) -> str:
    """``"bilateral k=16, iterations=2"`` for summaries."""
    return method + (" " + ", ".join(f"{k}={v}" for k, v in params.items()) if params else "")
