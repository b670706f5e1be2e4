"""Name → provider registries, one per family, and the one place where parameters are checked.

Providers register themselves (``@ESTIMATORS.register("pca")`` on their class) when their module is
imported. Modules are found through Python entry points: each family has a group (``cmgpipe.estimators``,
``cmgpipe.orienters``, …), the built-in providers are declared there in ``setup.cfg``, and a third-party
package adds its own in the same way. Registering a name twice is an error; an unknown name raises
``ConfigError`` listing the valid names.

Providers are frozen dataclasses whose fields are their parameters; :func:`Registry.build` checks the
names and simple types of the parameters, then the provider's own ``__post_init__`` checks values.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import typing
from importlib import metadata
from typing import Any, Callable, Dict, Optional

from cmgpipe.core.errors import ConfigError

log = logging.getLogger(__name__)


class Registry:
    """A named collection of providers.

    Args:
        kind: what the providers build, for messages ("normal estimator").
        group: the entry-point group searched for provider modules, or None.
    """

    def __init__(self, kind: str, group: Optional[str] = None):
        self.kind = kind
        self.group = group
        self._items: Dict[str, Callable] = {}
        self._loaded = False

    def register(self, name: str):
        """Class decorator: ``@REGISTRY.register("name")``."""

        def deco(obj):
            if name in self._items and self._items[name] is not obj:
                raise ValueError(f"{self.kind} {name!r} is already registered by {self._items[name]!r}")
            self._items[name] = obj
            return obj

        return deco

    def _load(self) -> None:
        if self._loaded or self.group is None:
            return
        self._loaded = True
        for ep in metadata.entry_points(group=self.group):
            try:
                obj = ep.load()
            except Exception as e:  # a broken plug-in must not take the whole CLI down
                log.warning("%s plug-in %r (%s) failed to load: %s", self.kind, ep.name, ep.value, e)
                continue
            if callable(obj) and ep.name not in self._items:  # a module registers itself
                self.register(ep.name)(obj)

    def get(self, name: str) -> Callable:
        self._load()
        try:
            return self._items[name]
        except KeyError:
            valid = ", ".join(self.names()) or "none"
            raise ConfigError(f"unknown {self.kind} {name!r}; valid names: {valid}") from None

    def names(self) -> list:
        self._load()
        return sorted(self._items)

    def __contains__(self, name: str) -> bool:
        self._load()
        return name in self._items

    def build(self, name: str, params: Optional[dict] = None):
        """Instantiate provider ``name`` with ``params``; every bad parameter becomes a ConfigError."""
        cls = self.get(name)
        return build_checked(cls, dict(params or {}), f"{self.kind} {name!r}")

    def describe(self) -> str:
        """One line per provider: ``name  first docstring line``."""
        self._load()
        width = max((len(n) for n in self._items), default=0)
        return "\n".join(f"{n:<{width}}  {first_line(self._items[n])}" for n in self.names())


def first_line(obj: Any) -> str:
    doc = (getattr(obj, "__doc__", None) or "").strip()
    return doc.splitlines()[0] if doc else ""


def parameter_names(cls) -> list:
    """The constructor parameters of a dataclass provider (fields with ``init=True``)."""
    return [f.name for f in dataclasses.fields(cls) if f.init] if dataclasses.is_dataclass(cls) else []


def _type_ok(value: Any, hint: Any) -> bool:
    """Whether ``value`` fits the simple annotation ``hint`` (unknown kinds of hint accept anything)."""
    origin = typing.get_origin(hint)
    if origin is typing.Union:
        return any(_type_ok(value, h) for h in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if hint is str:
        return isinstance(value, str)
    if origin in (list, tuple, typing.Sequence) or hint in (list, tuple):
        return isinstance(value, (list, tuple))
    if origin is dict or hint is dict:
        return isinstance(value, dict)
    return True


def _hint_name(hint: Any) -> str:
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) is typing.Union and len(args) == 1:
        return f"{_hint_name(args[0])} or null"
    return {int: "a whole number", float: "a finite number", bool: "true or false", str: "a string"}.get(
        hint, getattr(hint, "__name__", str(hint))
    )


def build_checked(cls, params: dict, what: str):
    """``cls(**params)`` after checking parameter names and simple types against its dataclass fields."""
    if dataclasses.is_dataclass(cls):
        names = parameter_names(cls)
        unknown = sorted(set(params) - set(names))
        if unknown:
            raise ConfigError(
                f"{what} has no parameter(s) {', '.join(unknown)}; valid: {', '.join(names) or 'none'}"
            )
        try:
            hints = typing.get_type_hints(cls)
        except Exception:  # annotations that do not resolve: leave the checks to the provider
            hints = {}
        for key, value in params.items():
            hint = hints.get(key)
            if hint is not None and not _type_ok(value, hint):
                raise ConfigError(f"{what}: {key} must be {_hint_name(hint)}, got {value!r}")
    try:
        return cls(**params)
    except TypeError as e:
        raise ConfigError(f"{what}: {e}") from None


STAGES = Registry("stage", "cmgpipe.stages")
ESTIMATORS = Registry("normal estimator", "cmgpipe.estimators")
ORIENTERS = Registry("orientation method", "cmgpipe.orienters")
DENOISERS = Registry("denoiser", "cmgpipe.denoisers")
OUTLIER_FILTERS = Registry("outlier filter", "cmgpipe.outlier_filters")
RECONSTRUCTORS = Registry("reconstructor", "cmgpipe.reconstructors")
