"""The normals stage: any registered estimator, on all points or only the query points."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from pipeline.data import State
from pipeline.errors import ConfigError
from pipeline.registry import ESTIMATORS, STAGES
from pipeline.stage import Stage
from stages.reference import reference_normals


def parse_estimator_spec(spec: str) -> tuple:
    """``"pca:k=64,radius=0.1"`` → ("pca", {"k": 64, "radius": 0.1}); values parsed as YAML scalars."""
    import yaml

    name, _, rest = spec.partition(":")
    params = {}
    for item in filter(None, rest.split(",") if rest else []):
        key, eq, val = item.partition("=")
        if not eq:
            raise ConfigError(f"estimator parameter {item!r} must look like key=value")
        params[key.strip()] = yaml.safe_load(val.strip())
    return name.strip(), params


def build_estimator(method: str, params: dict | None = None):
    """Instantiate a registered estimator; bad parameters become a ConfigError."""
    cls = ESTIMATORS.get(method)
    params = dict(params or {})
    names = {f.name for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else set(params)
    unknown = sorted(set(params) - names)
    if unknown:
        raise ConfigError(f"estimator {method!r} has no parameter(s) {', '.join(unknown)}; "
                          f"valid: {', '.join(sorted(names)) or 'none'}")
    try:
        return cls(**params)
    except TypeError as e:
        raise ConfigError(f"estimator {method!r}: {e}") from None


@dataclass(frozen=True)
class EstimateNormals(Stage):
    """Estimate unoriented normals with ``method`` (pca, jet, cmgnet, gt) and its ``params``.

    ``queries_only``: estimate only at the cloud's query indices (PCPNet sparse evaluation);
    the other points keep no normal (zeros) and the cloud is not fit for reconstruction.
    """

    method: str = "pca"
    params: dict = field(default_factory=dict)
    queries_only: bool = False
    type_name = "normals"

    def validate(self):
        build_estimator(self.method, self.params)

    def apply(self, state: State) -> State:
        cloud = state.require_cloud()
        est = build_estimator(self.method, self.params)
        query = cloud.indices if self.queries_only else None
        if getattr(est, "needs_reference", False):
            normals = est.estimate(cloud.points, query, reference=reference_normals(state))
        else:
            normals = est.estimate(cloud.points, query)
        if query is not None:
            full = np.zeros_like(cloud.points)
            full[query] = normals
            normals = full
        return state.replace(cloud=cloud.replace(normals=normals,
                                                 meta={**cloud.meta, "normals": self.method}))

    def summary(self, state):
        return f"{self.method} normals for {len(state.cloud)} points"


STAGES.register("normals")(EstimateNormals)
