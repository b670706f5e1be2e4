import dataclasses

import numpy as np
import pytest

from cmgpipe.core.composition import Pipeline
from cmgpipe.core.errors import ConfigError
from cmgpipe.core.registry import ESTIMATORS, STAGES, Registry
from cmgpipe.core.specs import parse_spec as parse_estimator_spec
from cmgpipe.core.stage import stage_from_config
from cmgpipe.stages.load import LoadShape
from cmgpipe.stages.normals import EstimateNormals


def test_registry_rejects_duplicates_and_lists_names():
    r = Registry("thing")
    r.register("a")(int)
    with pytest.raises(ValueError):
        r.register("a")(float)
    with pytest.raises(ConfigError, match="valid names: a"):
        r.get("b")
    assert {"pca", "jet", "gt"} <= set(ESTIMATORS.names())


@pytest.mark.parametrize("name", STAGES.names())
def test_every_stage_is_a_frozen_dataclass_with_roundtrip_params(name):
    cls = STAGES.get(name)
    assert dataclasses.is_dataclass(cls)
    params = {"read": {"path": "x.ply"}, "read_result": {"path": "x.ply", "gt": "y.ply"}}.get(name, {})
    stage = stage_from_config(name, params)
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(stage, next(iter(stage.get_params()), "x"), 1)
    again = stage_from_config(name, stage.get_params())
    assert again == stage


def test_pipeline_named_steps_slicing_and_report():
    pipe = Pipeline(
        [
            ("load", LoadShape("sphere", 3000)),
            ("normals", EstimateNormals("pca", {"k": 12})),
            ("score_normals", stage_from_config("score_normals")),
        ],
        seed=3,
    )
    assert pipe["normals"].method == "pca" and len(pipe[:2]) == 2
    state, report = pipe.run()
    assert [s.name for s in report.stages] == ["load", "normals", "score_normals"]
    assert report.seed == 3 and "numpy" in report.versions
    assert report.metrics["normal_cnd_deg"] < 3
    d = report.to_dict()
    assert d["stages"][1]["params"] == {
        "method": "pca",
        "params": {"k": 12},
        "queries_only": False,
        "tile_points": None,
    }
    assert all(s["seconds"] >= 0 for s in d["stages"])


def test_pipeline_yaml_roundtrip_and_errors():
    pipe = Pipeline([("load", LoadShape("box", 500)), ("n", EstimateNormals("jet"))], seed=7)
    back = Pipeline.from_yaml(pipe.to_yaml())
    assert back.to_config() == pipe.to_config()
    with pytest.raises(ConfigError, match="valid names"):
        Pipeline.from_yaml("steps:\n  - {type: nosuch}\n")
    with pytest.raises(ConfigError, match="no parameter"):
        Pipeline.from_yaml("steps:\n  - {type: shape, params: {colour: red}}\n")
    with pytest.raises(ConfigError, match="duplicate"):
        Pipeline([("a", LoadShape()), ("a", LoadShape())])
    with pytest.raises(ConfigError, match="YAML"):
        Pipeline.from_yaml("steps: [")


def test_same_seed_same_result_different_seed_differs():
    run = lambda s: (
        Pipeline(
            [
                stage_from_config("shape", {"shape": "torus", "points": 200}),  # noqa: E731
                stage_from_config("corrupt", {"noise": 0.01}),
            ],
            seed=s,
        )
        .run()[0]
        .cloud.points
    )
    assert np.array_equal(run(1), run(1)) and not np.array_equal(run(1), run(2))


def test_estimator_spec_parsing():
    assert parse_estimator_spec("pca:k=64,radius=0.5") == ("pca", {"k": 64, "radius": 0.5})
    assert parse_estimator_spec("jet") == ("jet", {})
    with pytest.raises(ConfigError):
        parse_estimator_spec("pca:k")


def test_gt_estimator_reproduces_reference():
    state, report = Pipeline(
        [LoadShape("fandisk", 2000), EstimateNormals("gt"), stage_from_config("score_normals")]
    ).run()
    assert report.metrics["normal_cnd_deg"] < 1e-3
