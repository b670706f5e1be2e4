"""cmgpipe core: data containers, the Stage protocol, pipelines, registry, I/O and the CLI.

Heavy libraries (open3d, torch, pymeshlab) are imported lazily inside functions so that
``cmgpipe --help`` stays instant.
"""
from pipeline.errors import CmgpipeError, InputError

__version__ = "0.1.0"
__all__ = ["CmgpipeError", "InputError", "__version__"]
