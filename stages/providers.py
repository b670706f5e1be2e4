"""Building providers for stages: an estimator with the run's device."""

from __future__ import annotations

from cmgpipe.core.registry import ESTIMATORS, parameter_names


def build_estimator(method: str, params: dict | None = None, device: str | None = None):
    """Instantiate a registered estimator (bad parameters become a ConfigError); an estimator with a
    ``device`` parameter that ``params`` does not set gets ``device``."""
    params = dict(params or {})
    if device is not None and "device" not in params and "device" in parameter_names(ESTIMATORS.get(method)):
        params["device"] = device
    return ESTIMATORS.build(method, params)
