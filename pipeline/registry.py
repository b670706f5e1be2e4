"""Name → factory registries for stages and normal estimators.

Registering a name twice is an error (no silent overwrite); looking up an unknown name
raises ``ConfigError`` listing the valid names.
"""
from __future__ import annotations

import importlib
from typing import Callable, Dict

from pipeline.errors import ConfigError


class Registry:
    """A named collection of factories (``kind`` says what they build, for messages)."""

    def __init__(self, kind: str, providers: tuple = ()):
        self.kind = kind
        self._items: Dict[str, Callable] = {}
        self._providers = providers  # modules imported on first lookup, which register themselves
        self._loaded = False

    def register(self, name: str):
        def deco(obj):
            if name in self._items and self._items[name] is not obj:
                raise ValueError(f"{self.kind} {name!r} is already registered")
            self._items[name] = obj
            return obj
        return deco

    def _load(self):
        if not self._loaded:
            self._loaded = True
            for mod in self._providers:
                importlib.import_module(mod)

    def get(self, name: str) -> Callable:
        self._load()
        try:
            return self._items[name]
        except KeyError:
            raise ConfigError(f"unknown {self.kind} {name!r}; valid names: {', '.join(sorted(self._items))}") from None

    def names(self) -> list:
        self._load()
        return sorted(self._items)

    def __contains__(self, name: str) -> bool:
        self._load()
        return name in self._items


STAGES = Registry("stage", ("stages.load", "stages.corrupt", "stages.normals", "stages.orient",
                            "stages.denoise", "stages.reconstruct", "stages.score"))
ESTIMATORS = Registry("normal estimator", ("models.pca", "models.jet", "models.gt", "models.cmgnet.estimator"))
