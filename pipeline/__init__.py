"""cmgpipe: point-cloud normals (PCA, jet, CMG-Net), normal-guided denoising, Poisson reconstruction
and scoring against ground truth.

Layers, each importing only those below it: ``cmgpipe.app`` (CLI, compare, plots, training and
evaluation front ends) → ``cmgpipe.stages`` → ``cmgpipe.models`` (providers: estimators, orienters,
denoisers, reconstructors, CMG-Net) → ``cmgpipe.geometry`` (pure array functions) → ``cmgpipe.core``
(containers, I/O, stages, pipelines, registries, reports).

``cmgpipe.estimate_normals``, ``cmgpipe.find_outliers`` and ``cmgpipe.reconstruct`` (``cmgpipe.app.api``) are
imported when first used.
"""

from cmgpipe.core.errors import CmgpipeError, ConfigError, InputError

__version__ = "0.1.0"
__all__ = [
    "CmgpipeError",
    "ConfigError",
    "InputError",
    "__version__",
    "estimate_normals",
    "find_outliers",
    "reconstruct",
]


def __getattr__(name):
    if name in ("estimate_normals", "find_outliers", "reconstruct"):
        from cmgpipe.app import api

        return getattr(api, name)
    raise AttributeError(f"module 'cmgpipe' has no attribute {name!r}")
