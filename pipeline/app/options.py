"""The CLI's shared options, declared once, and parameter types that read the registries.

``SharedGroup`` puts ``--seed``, ``--device``, ``-v/--log-level`` and ``--quiet`` on the group and on
every command it holds (``cmgpipe --seed 1 reconstruct …`` and ``cmgpipe reconstruct … --seed 1`` both
work; the command's own value wins). The command body finds them merged in ``ctx.obj`` (a ``RunOptions``).
"""

from __future__ import annotations

import functools
import logging
import sys
import warnings
from dataclasses import dataclass, replace
from typing import Optional

import click

from cmgpipe.core.errors import CmgpipeError
from cmgpipe.core.registry import Registry
from cmgpipe.core.specs import parse_spec
from cmgpipe.models.cmgnet.runtime import tune_allocator


@dataclass(frozen=True)
class RunOptions:
    """The shared options of one invocation. ``seed`` None: the command's own default."""

    seed: Optional[int] = None
    device: str = "auto"
    log_level: Optional[str] = None  # None: not given (warning; ``train`` reports its epochs at info)
    quiet: bool = False

    def seed_or(self, default: int) -> int:
        return default if self.seed is None else self.seed

    @property
    def progress(self) -> bool:
        """Progress bars: on a terminal, unless ``--quiet``."""
        return not self.quiet and sys.stderr.isatty()


SHARED = ("seed", "device", "log_level", "quiet")


def shared_options():
    """Fresh click options (one set per command); None means "not given here"."""
    return [
        click.Option(
            ["--seed"],
            type=click.IntRange(min=0),
            default=None,
            help="Seed for every random choice (default 0; train: 2022).",
        ),
        click.Option(
            ["--device"],
            type=click.Choice(["auto", "cpu", "cuda"]),
            default=None,
            help="Torch device for learned estimators (default auto: CUDA when present).",
        ),
        click.Option(
            ["-v", "--log-level", "log_level"],
            default=None,
            type=click.Choice(["debug", "info", "warning", "error"], case_sensitive=False),
            help="Logging level (default warning).",
        ),
        click.Option(
            ["-q", "--quiet"],
            is_flag=True,
            default=None,
            help="Only errors: no table, no progress, no warnings.",
        ),
    ]


def _merge(base: RunOptions, given: dict) -> RunOptions:
    return replace(base, **{k: v for k, v in given.items() if v is not None})


def apply_runtime(opts: RunOptions) -> None:
    """Process-wide settings that belong to the application, not the library: logging, warnings and
    glibc's allocator thresholds for CMG-Net's activations (``CMGPIPE_NO_MALLOC_TUNING=1`` opts out)."""
    level = (
        logging.ERROR
        if opts.quiet
        else getattr(logging, (opts.log_level or "warning").upper(), logging.WARNING)
    )
    logging.basicConfig(
        level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr, force=True
    )
    if opts.quiet:
        warnings.simplefilter("ignore")
    tune_allocator()


class SharedGroup(click.Group):
    """A click group whose commands all take the shared options."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.params.extend(shared_options())

    def add_command(self, cmd: click.Command, name: Optional[str] = None) -> None:
        cmd.params.extend(shared_options())
        cmd.callback = _with_shared(cmd.callback)
        super().add_command(cmd, name)


def _with_shared(callback):
    @functools.wraps(callback)
    def inner(*args, **kw):
        ctx = click.get_current_context()
        base = ctx.find_object(RunOptions) or RunOptions()
        opts = _merge(base, {k: kw.pop(k) for k in SHARED})
        ctx.obj = opts
        apply_runtime(opts)
        return callback(*args, **kw)

    return inner


def group_callback(**given) -> None:
    """The group's own copies of the shared options."""
    click.get_current_context().obj = _merge(RunOptions(), given)


class RegistryChoice(click.Choice):
    """A choice among a registry's names, read when first needed (so plug-ins appear)."""

    def __init__(self, registry: Registry):
        self.registry = registry
        self.case_sensitive = True

    @property
    def choices(self):
        return tuple(self.registry.names())

    @choices.setter
    def choices(self, value):  # click.Choice assigns it; the registry is the source
        pass


class SpecType(click.ParamType):
    """``NAME[:KEY=VALUE,...]`` with NAME from a registry → (name, params)."""

    name = "spec"

    def __init__(self, registry: Registry):
        self.registry = registry

    def get_metavar(self, param, ctx=None) -> str:
        return f"[{'|'.join(self.registry.names())}][:KEY=VALUE,...]"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        try:
            name, params = parse_spec(value)
            self.registry.get(name)
        except CmgpipeError as e:
            self.fail(str(e), param, ctx)
        return name, params


def command_line(ctx: click.Context) -> list:
    """The invocation as a command line: the command's path and every parameter given on the command line
    or by the environment (defaults left out), e.g. ``["cmgpipe", "compare", "--shapes", "torus"]``."""
    from click.core import ParameterSource

    names, c = [], ctx
    while c.parent is not None:  # the subcommands' names; the program is cmgpipe however it was started
        names.append(c.info_name)
        c = c.parent
    words = ["cmgpipe", *reversed(names)]
    for param in ctx.command.params:
        source = ctx.get_parameter_source(param.name)
        if source not in (ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT):
            continue
        value = ctx.params.get(param.name)
        if isinstance(param, click.Argument):
            words += [str(v) for v in (value if isinstance(value, (list, tuple)) else [value])]
        name = max(param.opts, key=len)  # --quiet rather than -q
        if getattr(param, "is_flag", False) and not param.secondary_opts:
            words += [name] if value else []
        elif getattr(param, "is_flag", False):
            words += [name if value else max(param.secondary_opts, key=len)]
        elif isinstance(value, (list, tuple)) and getattr(param, "multiple", False):
            for v in value:
                words += [name, str(v)]
        else:
            words += [name, spec_text(value)]
    return words


def spec_text(value) -> str:
    """A parsed value back as text: an estimator spec (name, params) becomes ``name:k=v,…``."""
    if isinstance(value, tuple) and len(value) == 2 and isinstance(value[1], dict):
        name, params = value
        return name + (":" + ",".join(f"{k}={v}" for k, v in params.items()) if params else "")
    return str(value)
