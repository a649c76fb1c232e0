"""fusereg.pipeline.registry: a stage's inputs, parameters and outputs read from its signature."""

from pathlib import Path

import numpy as np
import pytest

from fusereg import stages as builtin
from fusereg.correspondence.maps import Correspondence
from fusereg.correspondence.refine import RefineSpec
from fusereg.embedding import GeodesicEmbedding
from fusereg.errors import ConfigError
from fusereg.flow import ODEConfig, TrainConfig
from fusereg.flow.shape_flow import ShapeFlow
from fusereg.landmarks.format import Landmarks
from fusereg.pipeline import StageSpec, get_stage, register_stage, registry, stage_names
from fusereg.shapes import PointCloud, TriangleMesh


@pytest.fixture(autouse=True)
def toy_stages(monkeypatch):
    """Stages a test registers vanish after it (the registry is process-wide)."""
    stage_names()  # the built-ins first, so the copy holds them
    monkeypatch.setattr(registry, "_STAGES", dict(registry._STAGES))


# --- toy stages ----------------------------------------------------------------------------------


def toy_match(
    shape: TriangleMesh | PointCloud,
    gfe: GeodesicEmbedding,
    flow: ShapeFlow | None = None,
    *,
    k: int = 3,
    scale: float = 1.0,
    label: str = "x",
    ode: ODEConfig = ODEConfig(),
) -> Correspondence:
    """Toy: a map from a shape and its embedding.

    More lines that the doc property leaves out.
    """
    raise NotImplementedError


def toy_split(path: Path, *, train: TrainConfig = TrainConfig(steps=5)) -> tuple[Landmarks, np.ndarray]:
    """Toy: two outputs."""
    raise NotImplementedError


def toy_metrics(corr: Correspondence) -> dict:
    return {}


def test_inputs_params_and_a_single_output():
    spec = register_stage("test_toy_match", toy_match, "correspondence")
    assert isinstance(spec, StageSpec) and spec.name == "test_toy_match" and spec.function is toy_match
    assert [p.name for p in spec.inputs] == ["shape", "gfe", "flow"]
    assert [p.kind for p in spec.inputs] == ["shape", "gfe", "flow"]
    assert [p.optional for p in spec.inputs] == [False, False, True]
    assert spec.inputs[0].classes == (TriangleMesh, PointCloud)
    assert spec.inputs[0].type_name == "TriangleMesh | PointCloud"
    assert spec.inputs[2].classes == (ShapeFlow,) and spec.inputs[2].type_name == "ShapeFlow | None"
    assert [(p.name, p.type, p.default) for p in spec.params] == [
        ("k", int, 3),
        ("scale", float, 1.0),
        ("label", str, "x"),
        ("ode", ODEConfig, ODEConfig()),
    ]
    assert spec.param("ode").type_name == "ODEConfig" and spec.param("k").type_name == "int"
    assert [(p.name, p.kind, p.optional) for p in spec.outputs] == [("correspondence", "correspondence", False)]
    assert spec.version == 1
    assert spec.doc == "Toy: a map from a shape and its embedding."
    assert spec.input("gfe") is spec.inputs[1] and spec.input("nope") is None
    assert spec.output("correspondence") is spec.outputs[0] and spec.output("out") is None
    assert spec.param("scale") is spec.params[1] and spec.param("shape") is None  # inputs are no params


def test_tuple_outputs_and_registration():
    spec = register_stage("test_toy_split", toy_split, ("landmarks", "weights"), version=3)
    assert [(p.name, p.kind, p.classes) for p in spec.outputs] == [("landmarks", "landmarks", (Landmarks,)), ("weights", "array", (np.ndarray,))]
    assert [(p.name, p.kind) for p in spec.inputs] == [("path", "file")]
    assert spec.params[0].default == TrainConfig(steps=5) and spec.version == 3
    assert get_stage("test_toy_split") is spec
    assert "test_toy_split" in stage_names() and stage_names() == sorted(stage_names())
    # Registering a name again replaces the stage.
    again = register_stage("test_toy_split", toy_split, ("a", "b"), version=4)
    assert get_stage("test_toy_split") is again and [o.name for o in again.outputs] == ["a", "b"]


def test_default_output_name_and_dict_metrics():
    spec = register_stage("test_toy_metrics", toy_metrics)
    assert [(p.name, p.kind) for p in spec.outputs] == [("out", "metrics")]
    assert spec.params == () and spec.doc == ""


def test_the_toy_stages_leave_the_registry():
    assert not [n for n in stage_names() if n.startswith("test_")]


# --- errors: each names the stage and the argument --------------------------------------------------


def _no_default(shape: TriangleMesh, *, k: int) -> TriangleMesh:
    return shape


def _unannotated(shape, *, k: int = 1) -> TriangleMesh:
    return shape


def _unannotated_param(shape: TriangleMesh, *, k=1) -> TriangleMesh:
    return shape


def _optional_not_none(shape: TriangleMesh, flow: ShapeFlow | None = 0) -> TriangleMesh:
    return shape


def _optional_without_default(shape: TriangleMesh, flow: ShapeFlow | None) -> TriangleMesh:
    return shape


def _int_input(n: int) -> TriangleMesh:
    raise NotImplementedError


def _mixed_input(x: TriangleMesh | Landmarks) -> TriangleMesh:
    raise NotImplementedError


def _str_output(shape: TriangleMesh) -> str:
    return "x"


def _no_return(shape: TriangleMesh):
    return shape


def _pair(shape: TriangleMesh) -> tuple[TriangleMesh, Landmarks]:
    raise NotImplementedError


def _varargs(*shapes: TriangleMesh) -> TriangleMesh:
    raise NotImplementedError


def _varkw(shape: TriangleMesh, **options: int) -> TriangleMesh:
    raise NotImplementedError


@pytest.mark.parametrize(
    "function, outputs, expected",
    [
        (_no_default, "shape", "stage 'test_bad': parameter 'k' needs a default"),
        (_unannotated, "shape", "stage 'test_bad': argument 'shape' has no type annotation"),
        (_unannotated_param, "shape", "stage 'test_bad': argument 'k' has no type annotation"),
        (_optional_not_none, "shape", "stage 'test_bad': optional input 'flow' must default to None"),
        (_optional_without_default, "shape", "stage 'test_bad': optional input 'flow' must default to None"),
        (_int_input, "shape", "stage 'test_bad': input 'n' has type <class 'int'>, which no value kind covers"),
        (_mixed_input, "shape", "stage 'test_bad': input 'x' has type"),
        (_str_output, "text", "stage 'test_bad': output 'text' has type <class 'str'>, which no value kind covers"),
        (_no_return, "shape", "stage 'test_bad': output 'shape' has type None, which no value kind covers"),
        (_pair, "shape", "stage 'test_bad': returns 2 value(s) but names 1 output(s) ('shape',)"),
        (_str_output, ("a", "b"), "stage 'test_bad': returns 1 value(s) but names 2 output(s) ('a', 'b')"),
        (_varargs, "shape", "stage 'test_bad': *args/**kwargs are not allowed in a stage"),
        (_varkw, "shape", "stage 'test_bad': *args/**kwargs are not allowed in a stage"),
    ],
)
def test_bad_signatures(function, outputs, expected):
    with pytest.raises(ConfigError) as exc:
        register_stage("test_bad", function, outputs)
    assert str(exc.value).startswith(expected)
    assert "test_bad" not in stage_names()  # nothing half-registered


def test_unknown_stage_lists_the_registered_ones():
    with pytest.raises(ConfigError) as exc:
        get_stage("no_such_stage")
    msg = str(exc.value)
    assert msg.startswith("unknown stage 'no_such_stage'; registered: ")
    assert msg.endswith(", ".join(stage_names()))
    for name in builtin.STAGES:
        assert name in msg


# --- the built-in stages -------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(builtin.STAGES))
def test_builtin_stage_loads(name):
    function, outputs, version = builtin.STAGES[name]
    spec = get_stage(name)
    assert spec.function is function and spec.version == version
    assert tuple(o.name for o in spec.outputs) == outputs
    assert spec.doc  # `fusereg stages` shows it
    for p in spec.params:
        if isinstance(p.type, type):
            assert isinstance(p.default, p.type), (name, p.name)


def test_builtin_ports():
    assert set(builtin.STAGES) <= set(stage_names())
    m = get_stage("match")
    assert [(p.name, p.kind, p.optional) for p in m.inputs] == [
        ("source_gfe", "gfe", False),
        ("target_gfe", "gfe", False),
        ("source_flow", "flow", True),
        ("target_flow", "flow", True),
        ("source", "shape", True),
        ("target", "shape", True),
    ]
    assert [(p.name, p.default) for p in m.params] == [("method", "fuse"), ("ode", ODEConfig()), ("refine", RefineSpec(method="none")), ("cache", True)]
    assert [(p.name, p.kind) for p in get_stage("load_shape").inputs] == [("path", "file")]
    assert [(p.name, p.kind, p.optional) for p in get_stage("evaluate").inputs] == [
        ("correspondence", "correspondence", False),
        ("source", "shape", False),
        ("target", "shape", False),
        ("truth_file", "file", True),
    ]
    assert [(p.name, p.kind) for p in get_stage("evaluate").outputs] == [("metrics", "metrics")]
    assert [(p.name, p.kind) for p in get_stage("train_flow").outputs] == [("flow", "flow")]
    assert [p.kind for p in get_stage("render_error_map").outputs] == ["picture"]
