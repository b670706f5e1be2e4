"""Errors that the CLI turns into one clear line and exit status 2."""


class CmgpipeError(Exception):
    """Base class for errors a user can fix (bad input, bad parameters)."""


class InputError(CmgpipeError):
    """An input file or array is missing, unreadable, empty or degenerate."""


class ConfigError(CmgpipeError):
    """A pipeline description or parameter is invalid."""
