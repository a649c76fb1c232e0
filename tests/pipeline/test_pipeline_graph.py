"""fusereg.pipeline.graph: graph files, references, settings layers and validation before any work."""

import copy
import dataclasses
from pathlib import Path

import pytest
import yaml

from fusereg.correspondence.refine import RefineSpec
from fusereg.embedding import EmbeddingSpec
from fusereg.errors import ConfigError
from fusereg.flow import ArchConfig, ODEConfig, TrainConfig
from fusereg.pipeline import (
    Graph,
    Ref,
    load_graph,
    parse_graph,
    register_stage,
    registry,
    stage_names,
)
from fusereg.shapes import PointCloud, TriangleMesh

REPO_ROOT = Path(__file__).resolve().parents[2]
MATCH_MESHES = REPO_ROOT / "pipelines" / "match_meshes.yaml"
SAMPLE_CONFIGS = sorted((REPO_ROOT / "sample_configs").glob("*.y*ml"))
SOURCE = "test.yaml"

# A small graph: one shape, its landmarks, its GFE and its flow.
MINI = {
    "name": "mini",
    "inputs": {"mesh": {"description": "a mesh"}, "landmarks": {}},
    "nodes": {
        "shape": {"stage": "load_shape", "inputs": {"path": "inputs.mesh"}},
        "marks": {"stage": "load_landmarks", "inputs": {"path": "inputs.landmarks", "shape": "shape"}},
        "gfe": {"stage": "geodesic_embedding", "inputs": {"shape": "shape", "landmarks": "marks.landmarks"}},
        "flow": {"stage": "train_flow", "inputs": {"shape": "shape", "gfe": "gfe"}},
    },
}


def mini() -> dict:
    return copy.deepcopy(MINI)


def config_error(data, **kwargs) -> str:
    """The message of the ConfigError that parse_graph raises on ``data``."""
    with pytest.raises(ConfigError) as exc:
        parse_graph(data, source=SOURCE, **kwargs)
    return str(exc.value)


def match_graph(config=None, overrides=()) -> Graph:
    return load_graph(MATCH_MESHES, config, list(overrides))


@pytest.fixture
def toy_stages(monkeypatch):
    """Stages a test registers vanish after it (the registry is process-wide)."""
    stage_names()  # the built-ins first, so the copy holds them
    monkeypatch.setattr(registry, "_STAGES", dict(registry._STAGES))


def relay(shape: TriangleMesh | PointCloud) -> TriangleMesh | PointCloud:
    """A shape in, the same shape out: lets a test wire cycles."""
    return shape


# --- a valid graph -------------------------------------------------------------------------------


def test_mini_graph_parses():
    g = parse_graph(mini(), source=SOURCE)
    assert g.name == "mini" and g.source == SOURCE
    assert list(g.inputs) == ["mesh", "landmarks"]
    assert g.inputs["mesh"].description == "a mesh" and not g.inputs["mesh"].optional
    assert [n.stage.name for n in g.nodes.values()] == ["load_shape", "load_landmarks", "geodesic_embedding", "train_flow"]
    # A bare node name stands for its only output.
    assert g.nodes["flow"].inputs == {"shape": Ref("shape", "shape"), "gfe": Ref("gfe", "gfe")}
    assert g.nodes["marks"].inputs["path"] == Ref(None, "landmarks")
    assert str(Ref(None, "mesh")) == "inputs.mesh" and str(Ref("gfe", "gfe")) == "gfe.gfe"
    # No settings: every parameter is the stage's default.
    assert g.nodes["flow"].params == {"arch": ArchConfig(), "train": TrainConfig(), "cache": True}
    assert g.nodes["shape"].params == {"kind": "auto"}


def test_graph_name_defaults_to_the_file_stem():
    data = mini()
    del data["name"]
    assert parse_graph(data, source="some/where/my_graph.yaml").name == "my_graph"


def test_nodes_come_out_in_dependency_order():
    data = mini()
    data["nodes"] = dict(reversed(list(data["nodes"].items())))  # consumers first in the file
    g = parse_graph(data, source=SOURCE)
    order = list(g.nodes)
    assert sorted(order) == sorted(MINI["nodes"])
    for name, node in g.nodes.items():
        for ref in node.inputs.values():
            if ref.node is not None:
                assert order.index(ref.node) < order.index(name), (ref.node, name)
    assert order == ["shape", "marks", "gfe", "flow"]


# --- structure errors: each names the file and the key ---------------------------------------------


def test_unknown_stage_lists_the_registered_ones():
    data = mini()
    data["nodes"]["gfe"]["stage"] = "geodesic_embeding"
    msg = config_error(data)
    assert msg.startswith(f"{SOURCE}: nodes.gfe.stage: unknown stage 'geodesic_embeding'")
    assert "registered:" in msg and "geodesic_embedding" in msg and "train_flow" in msg


def test_unknown_top_level_key():
    data = mini()
    data["node"] = {}
    msg = config_error(data)
    assert msg == f"{SOURCE}: unknown key(s) ['node']; allowed: ['name', 'description', 'inputs', 'nodes']"


def test_unknown_node_key():
    data = mini()
    data["nodes"]["flow"]["param"] = {"train": {"steps": 3}}
    msg = config_error(data)
    assert msg == f"{SOURCE}: nodes.flow: unknown key(s) ['param']; allowed: ['stage', 'inputs', 'params', 'description']"


def test_unknown_graph_input_key():
    data = mini()
    data["inputs"]["mesh"]["optinal"] = True
    msg = config_error(data)
    assert msg.startswith(f"{SOURCE}: inputs.mesh: unknown key(s) ['optinal']")


def test_missing_stage():
    data = mini()
    del data["nodes"]["marks"]["stage"]
    assert config_error(data) == f"{SOURCE}: nodes.marks: missing 'stage'"


def test_a_graph_needs_nodes():
    assert "no nodes" in config_error({"inputs": {"mesh": {}}, "nodes": {}})


def test_a_node_named_inputs_is_refused():
    data = mini()
    data["nodes"]["inputs"] = data["nodes"].pop("shape")
    msg = config_error(data)
    assert msg.startswith(f"{SOURCE}: nodes.inputs:") and "reserved" in msg


@pytest.mark.parametrize("bad", ["../evil", "a/b", "a.b", ".tmp-x", "", "1st", "with space", 7])
def test_node_names_are_identifier_like(bad):
    # A node's name is its folder under nodes/: a path in it would escape or break the run.
    data = mini()
    data["nodes"]["gfe"]["inputs"]["shape"] = "shape"
    data["nodes"][bad] = {"stage": "load_shape", "inputs": {"path": "inputs.mesh"}}
    msg = config_error(data)
    assert msg.startswith(f"{SOURCE}: nodes: node name {bad!r}") and "letters, digits" in msg


def test_node_names_may_have_digits_underscores_and_dashes():
    data = mini()
    data["nodes"]["_shape-2"] = {"stage": "load_shape", "inputs": {"path": "inputs.mesh"}}
    assert "_shape-2" in parse_graph(data, source=SOURCE).nodes


def test_graph_input_names_are_identifier_like():
    data = mini()
    data["inputs"]["a=b"] = {}
    assert config_error(data).startswith(f"{SOURCE}: inputs: input name 'a=b'")


def test_unknown_input_port():
    data = mini()
    data["nodes"]["gfe"]["inputs"]["mesh"] = "shape"
    msg = config_error(data)
    assert msg == f"{SOURCE}: nodes.gfe.inputs.mesh: stage 'geodesic_embedding' has no input 'mesh'; inputs: ['shape', 'landmarks']"


def test_required_input_not_connected():
    data = mini()
    del data["nodes"]["marks"]["inputs"]["shape"]
    msg = config_error(data)
    assert msg == f"{SOURCE}: nodes.marks.inputs: required input(s) ['shape'] of stage 'load_landmarks' are not connected"


@pytest.mark.parametrize(
    "port, ref, expected",
    [
        ("landmarks", "markers", "nodes.gfe.inputs.landmarks: 'markers' is not a node; nodes: ['shape', 'marks', 'gfe', 'flow']"),
        ("landmarks", "marks.points", "nodes.gfe.inputs.landmarks: 'marks' has no output 'points'; outputs: ['landmarks']"),
        ("shape", "inputs.cloud", "nodes.gfe.inputs.shape: inputs.cloud is not a declared graph input; inputs: ['landmarks', 'mesh']"),
        ("shape", "inputs.mesh", "nodes.gfe.inputs.shape: graph inputs are files, but geodesic_embedding.shape takes TriangleMesh | PointCloud"),
        ("shape", "", "nodes.gfe.inputs.shape: expected a reference"),
        ("shape", "inputs.", "nodes.gfe.inputs.shape: 'inputs.' needs an input name"),
    ],
)
def test_bad_references(port, ref, expected):
    data = mini()
    data["nodes"]["gfe"]["inputs"][port] = ref
    assert config_error(data).startswith(f"{SOURCE}: {expected}")


def test_type_mismatch_names_both_types():
    data = mini()
    data["nodes"]["flow"]["inputs"]["shape"] = "gfe"  # a GeodesicEmbedding into a shape input
    msg = config_error(data)
    assert msg == f"{SOURCE}: nodes.flow.inputs.shape: gfe.gfe gives GeodesicEmbedding, but train_flow.shape takes TriangleMesh | PointCloud | TetMesh"


def test_optional_graph_input_cannot_feed_a_required_port():
    data = mini()
    data["inputs"]["mesh"]["optional"] = True
    msg = config_error(data)
    assert msg == f"{SOURCE}: nodes.shape.inputs.path: optional graph input inputs.mesh feeds a required input"


def test_optional_graph_input_feeds_an_optional_port():
    g = match_graph()
    assert g.inputs["truth"].optional
    assert g.nodes["metrics"].inputs["truth_file"] == Ref(None, "truth")


def test_cycle_lists_its_nodes(toy_stages):
    register_stage("test_graph_relay", relay, "shape")
    data = {
        "inputs": {"mesh": {}},
        "nodes": {
            "start": {"stage": "load_shape", "inputs": {"path": "inputs.mesh"}},
            "a": {"stage": "test_graph_relay", "inputs": {"shape": "b"}},
            "b": {"stage": "test_graph_relay", "inputs": {"shape": "a.shape"}},
            "fine": {"stage": "test_graph_relay", "inputs": {"shape": "start"}},
        },
    }
    msg = config_error(data)
    assert msg == f"{SOURCE}: the graph has a cycle among nodes ['a', 'b']"
    data["nodes"] = {"loop": {"stage": "test_graph_relay", "inputs": {"shape": "loop"}}}
    assert config_error(data) == f"{SOURCE}: the graph has a cycle among nodes ['loop']"


def test_bare_reference_to_a_node_with_several_outputs(toy_stages):
    def split(shape: TriangleMesh | PointCloud) -> tuple[TriangleMesh | PointCloud, TriangleMesh | PointCloud]:
        return shape, shape

    register_stage("test_graph_split", split, ("first", "second"))
    data = mini()
    data["nodes"]["two"] = {"stage": "test_graph_split", "inputs": {"shape": "shape"}}
    data["nodes"]["gfe"]["inputs"]["shape"] = "two"
    msg = config_error(data)
    assert msg == f"{SOURCE}: nodes.gfe.inputs.shape: 'two' has outputs ['first', 'second']; name one"
    data["nodes"]["gfe"]["inputs"]["shape"] = "two.second"
    assert parse_graph(data, source=SOURCE).nodes["gfe"].inputs["shape"] == Ref("two", "second")


def test_load_graph_names_the_file(tmp_path):
    data = mini()
    data["nodes"]["gfe"]["stage"] = "no_such_stage"
    path = tmp_path / "broken.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as exc:
        load_graph(path)
    assert str(exc.value).startswith(f"{path}: nodes.gfe.stage: unknown stage 'no_such_stage'")
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        load_graph(tmp_path / "nope.yaml")


# --- parameters: unknown names and wrong types ------------------------------------------------------


def test_unknown_parameter_lists_the_allowed_ones():
    data = mini()
    data["nodes"]["flow"]["params"] = {"trian": {"steps": 3}}
    msg = config_error(data)
    assert msg == f"{SOURCE}: flow.trian: stage 'train_flow' has no parameter 'trian'; allowed: ['arch', 'train', 'cache']"


def test_unknown_field_of_a_config_parameter():
    data = mini()
    data["nodes"]["flow"]["params"] = {"train": {"stepz": 3}}
    msg = config_error(data)
    assert msg.startswith(f"{SOURCE}: flow.train: unknown key(s) ['stepz']; allowed: [")
    assert "'steps'" in msg


def test_wrong_type_in_graph_params():
    data = mini()
    data["nodes"]["flow"]["params"] = {"train": {"steps": "many"}}
    assert config_error(data) == f"{SOURCE}: flow.train.steps: expected int, got str 'many'"
    data["nodes"]["flow"]["params"] = {"train": 5}
    assert config_error(data) == f"{SOURCE}: flow.train: expected a mapping, got int"
    data["nodes"]["flow"]["params"] = {}
    data["nodes"]["shape"]["params"] = {"kind": 3}
    assert config_error(data) == f"{SOURCE}: shape.kind: 3 is not allowed; allowed: 'auto', 'mesh', 'cloud'"


def test_wrong_type_in_a_config_mapping_names_its_origin():
    msg = config_error(mini(), config={"train": {"steps": "many"}}, config_origin="settings.yaml")
    assert msg == "settings.yaml: flow.train.steps: expected int, got str 'many'"
    msg = config_error(mini(), config={"nodes": {"flow": {"train": {"steps": "many"}}}}, config_origin="settings.yaml")
    assert msg == "settings.yaml: flow.train.steps: expected int, got str 'many'"


def test_wrong_type_in_a_config_file_names_the_file(tmp_path):
    path = tmp_path / "settings.yaml"
    path.write_text("train:\n  steps: many\n")
    with pytest.raises(ConfigError) as exc:
        match_graph(config=path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}: ") and "train.steps: expected int, got str 'many'" in msg


def test_wrong_type_via_set_names_set():
    with pytest.raises(ConfigError) as exc:
        match_graph(overrides=["train.steps=many"])
    assert str(exc.value) == "--set: source_flow.train.steps: expected int, got str 'many'"
    with pytest.raises(ConfigError) as exc:
        match_graph(overrides=["map.method=3"])
    assert str(exc.value) == "--set: map.method: 3 is not allowed; allowed: 'fuse', 'fuse_anchor', 'knn', 'ot'"


def test_invalid_value_of_a_config_dataclass():
    with pytest.raises(ConfigError) as exc:
        match_graph(overrides=["ode.method=leapfrog"])
    msg = str(exc.value)
    assert msg.startswith("--set: map.ode:") and "leapfrog" in msg and "rk4" in msg


# --- settings layers ---------------------------------------------------------------------------------


def test_broadcast_applies_to_every_node_with_the_parameter():
    g = match_graph(config={"train": {"steps": 5}})
    for name in ("source_flow", "target_flow"):
        train = g.nodes[name].params["train"]
        assert isinstance(train, TrainConfig)
        assert train == dataclasses.replace(TrainConfig(), steps=5)  # the other fields keep defaults
        assert g.nodes[name].params["arch"] == ArchConfig()


def test_per_node_settings_beat_broadcast_ones():
    config = {"train": {"steps": 5, "batch_size": 64}, "nodes": {"target_flow": {"train": {"steps": 7}}}}
    g = match_graph(config=config)
    assert g.nodes["source_flow"].params["train"] == dataclasses.replace(TrainConfig(), steps=5, batch_size=64)
    # Per-node fields merge onto the broadcast ones: batch_size 64 stays.
    assert g.nodes["target_flow"].params["train"] == dataclasses.replace(TrainConfig(), steps=7, batch_size=64)


def test_per_node_settings_win_whatever_the_key_order():
    config = {"nodes": {"target_flow": {"train": {"steps": 7}}}, "train": {"steps": 5}}
    g = match_graph(config=config)
    assert g.nodes["source_flow"].params["train"].steps == 5
    assert g.nodes["target_flow"].params["train"].steps == 7


def test_set_beats_the_config_file():
    config = {"train": {"steps": 5, "lr": 0.01}, "nodes": {"target_flow": {"train": {"steps": 7}}}}
    g = match_graph(config=config, overrides=["train.steps=3", "source_flow.train.batch_size=8"])
    assert g.nodes["source_flow"].params["train"] == dataclasses.replace(TrainConfig(), steps=3, lr=0.01, batch_size=8)
    assert g.nodes["target_flow"].params["train"] == dataclasses.replace(TrainConfig(), steps=3, lr=0.01)
    # Within --set, too, the node's value wins over the broadcast one in either order.
    for overrides in (["train.steps=3", "target_flow.train.steps=9"], ["target_flow.train.steps=9", "train.steps=3"]):
        g = match_graph(overrides=overrides)
        assert g.nodes["source_flow"].params["train"].steps == 3
        assert g.nodes["target_flow"].params["train"].steps == 9


def test_config_beats_the_graph_params():
    data = mini()
    data["nodes"]["flow"]["params"] = {"train": {"steps": 11, "lr": 0.5}, "arch": {"width": 8}}
    g = parse_graph(data, source=SOURCE, config={"train": {"steps": 5}})
    assert g.nodes["flow"].params["train"] == dataclasses.replace(TrainConfig(), steps=5, lr=0.5)
    assert g.nodes["flow"].params["arch"] == ArchConfig(width=8)
    assert match_graph().nodes["map"].params["method"] == "fuse"  # set in the graph file
    assert match_graph(config={"method": "knn"}).nodes["map"].params["method"] == "knn"


def test_set_values():
    g = match_graph(overrides=["map.method=knn", "train.steps=3", "ode.method=midpoint", "embedding.t_coef=2"])
    assert g.nodes["map"].params["method"] == "knn"
    assert g.nodes["map"].params["ode"] == ODEConfig(method="midpoint")
    assert g.nodes["source_flow"].params["train"] == g.nodes["target_flow"].params["train"] == TrainConfig(steps=3)
    spec = g.nodes["source_gfe"].params["embedding"]
    assert spec == EmbeddingSpec(t_coef=2.0) and isinstance(spec.t_coef, float)
    # The long form through 'nodes' works too.
    assert match_graph(overrides=["nodes.map.method=ot"]).nodes["map"].params["method"] == "ot"


def test_typed_set_mappings_equal_set_strings():
    # What fusereg register passes for its arguments: mappings in the --set layer, in order.
    strings = match_graph(overrides=["train.steps=3", "map.method=knn", "target_flow.train.steps=9", "embedding.t_coef=2"])
    typed = match_graph(overrides=[{"train": {"steps": 3}, "map": {"method": "knn"}}, "target_flow.train.steps=9", {"embedding": {"t_coef": 2}}])
    assert {n: node.params for n, node in typed.nodes.items()} == {n: node.params for n, node in strings.nodes.items()}
    with pytest.raises(ConfigError, match=r"^--set: map.method: 'bogus' is not allowed"):
        match_graph(overrides=[{"map": {"method": "bogus"}}])


@pytest.mark.parametrize(
    "item, expected",
    [
        ("train.steps", "--set 'train.steps': expected NODE.PARAM=VALUE or PARAM=VALUE"),
        ("=3", "--set '=3': expected NODE.PARAM=VALUE or PARAM=VALUE"),
        ("map=knn", "--set 'map=knn': 'map' is a node; name its parameter (NODE.PARAM=VALUE)"),
        ("map.methd=knn", "--set: map.methd: stage 'match' has no parameter 'methd'; allowed: ['method', 'ode', 'refine', 'cache']"),
        ("train.steps=[1", "--set 'train.steps=[1': cannot parse the value"),
    ],
)
def test_bad_set_items(item, expected):
    with pytest.raises(ConfigError) as exc:
        match_graph(overrides=[item])
    assert str(exc.value).startswith(expected)


def test_config_key_that_no_stage_takes():
    with pytest.raises(ConfigError) as exc:
        match_graph(config={"training": {"steps": 5}})
    msg = str(exc.value)
    assert msg.startswith("config: 'training' is neither 'nodes' nor a parameter of this graph's stages; parameters: [")
    assert "'train'" in msg and "'method'" in msg
    with pytest.raises(ConfigError, match=r"^--set: 'bogus' is neither 'nodes'"):
        match_graph(overrides=["bogus=1"])


def test_config_for_an_unknown_node_or_a_parameter_the_node_lacks():
    with pytest.raises(ConfigError, match=r"^config: nodes\.target_flw: no such node; nodes: \['source_shape'"):
        match_graph(config={"nodes": {"target_flw": {"train": {"steps": 1}}}})
    with pytest.raises(ConfigError) as exc:
        match_graph(config={"nodes": {"map": {"train": {"steps": 1}}}})
    assert str(exc.value) == "config: map.train: stage 'match' has no parameter 'train'; allowed: ['method', 'ode', 'refine', 'cache']"


def test_an_empty_section_sets_nothing():
    # ``train:`` with every key commented out reads as None.
    g = match_graph(config={"train": None, "nodes": {"map": None}})
    assert g.nodes["source_flow"].params["train"] == TrainConfig()


def test_config_fields_are_checked_together_across_layers():
    # Five landmarks would be one too few for the orientation channel, which the config turns off.
    landmarks = "embedding.landmarks=[head_top, right_hand, right_foot, left_foot]"
    g = match_graph(config={"embedding": {"orientation_weight": 0.0}}, overrides=[landmarks])
    spec = g.nodes["target_gfe"].params["embedding"]
    assert spec == EmbeddingSpec(landmarks=("head_top", "right_hand", "right_foot", "left_foot"), orientation_weight=0.0)
    with pytest.raises(ConfigError, match=r"^--set: source_gfe\.embedding: orientation_landmarks"):
        match_graph(overrides=[landmarks])


# --- the shipped graph and sample configs ------------------------------------------------------------


def test_match_meshes_graph():
    g = match_graph()
    assert g.name == "match_meshes" and g.source == str(MATCH_MESHES) and g.description
    assert list(g.inputs) == ["source", "target", "landmarks", "truth"]
    assert [i.optional for i in g.inputs.values()] == [False, False, False, True]
    stages = {n: node.stage.name for n, node in g.nodes.items()}
    assert stages == {
        "source_shape": "load_shape",
        "target_shape": "load_shape",
        "source_landmarks": "load_landmarks",
        "target_landmarks": "load_landmarks",
        "source_gfe": "geodesic_embedding",
        "target_gfe": "geodesic_embedding",
        "source_flow": "train_flow",
        "target_flow": "train_flow",
        "map": "match",
        "verdict": "check_map",
        "metrics": "evaluate",
        "picture": "render_correspondence",
        "error_map": "render_error_map",
    }
    assert g.nodes["map"].inputs == {
        "source_gfe": Ref("source_gfe", "gfe"),
        "target_gfe": Ref("target_gfe", "gfe"),
        "source_flow": Ref("source_flow", "flow"),
        "target_flow": Ref("target_flow", "flow"),
        "source": Ref("source_shape", "shape"),
        "target": Ref("target_shape", "shape"),
    }
    assert g.nodes["source_shape"].inputs == {"path": Ref(None, "source")}
    assert g.nodes["error_map"].inputs["truth_file"] == Ref(None, "truth")
    assert g.nodes["error_map"].inputs["landmarks"] == Ref("source_landmarks", "landmarks")
    assert g.nodes["map"].params == {"method": "fuse", "ode": ODEConfig(), "refine": RefineSpec(method="shells"), "cache": True}


def test_depends_on_follows_the_wiring():
    g = match_graph()
    assert g.depends_on("map", "source") and g.depends_on("map", "target") and g.depends_on("map", "landmarks")
    assert not g.depends_on("map", "truth")
    assert g.depends_on("metrics", "truth") and g.depends_on("error_map", "truth")
    assert not g.depends_on("picture", "truth")
    assert g.depends_on("source_gfe", "source") and not g.depends_on("source_gfe", "target")
    assert not g.depends_on("source_shape", "landmarks")


def test_subgraph():
    g = match_graph()
    source_side = [n for n in g.nodes if not g.depends_on(n, "target")]
    assert source_side == ["source_shape", "source_landmarks", "source_gfe", "source_flow"]
    sub = g.subgraph(source_side)
    assert list(sub.nodes) == source_side  # dependency order kept
    assert sub.nodes["source_flow"] is g.nodes["source_flow"]
    assert sub.source == g.source
    assert sub.inputs == {k: g.inputs[k] for k in ('source', 'landmarks')}  # only the inputs its nodes read
    assert list(g.nodes) == list(match_graph().nodes)  # the original is untouched
    with pytest.raises(ConfigError) as exc:
        g.subgraph(["source_shape", "source_gfe"])  # drops source_landmarks, which source_gfe reads
    assert str(exc.value) == f"{MATCH_MESHES}: subgraph leaves 'source_gfe' without its inputs ['source_landmarks.landmarks']"


@pytest.mark.parametrize("config", SAMPLE_CONFIGS, ids=lambda p: p.name)
def test_sample_configs_load_against_match_meshes(config):
    g = match_graph(config=config)
    assert list(g.nodes) == list(match_graph().nodes)
    data = yaml.safe_load(config.read_text())
    for node in g.nodes.values():
        for param, value in node.params.items():
            if isinstance(data.get(param), dict):
                for field, expected in data[param].items():
                    got = getattr(value, field)
                    assert got == (tuple(expected) if isinstance(expected, list) else expected), (node.name, param, field)


def test_sample_configs_exist():
    assert {p.name for p in SAMPLE_CONFIGS} >= {"preview.yaml", "pure_gfe.yaml", "quality.yaml"}


# --- rewiring: another producer of the same kind of value ------------------------------------


def test_upstream_lists_what_a_node_reads_in_dependency_order():
    g = parse_graph(mini(), source=SOURCE)
    assert g.upstream(["gfe"]) == ["shape", "marks", "gfe"]
    assert g.upstream(["shape"]) == ["shape"]
    with pytest.raises(ConfigError, match="no node 'nope'"):
        g.upstream(["nope"])


def test_rewired_feeds_every_reader_from_the_other_producer():
    data = mini()
    data["nodes"]["other"] = {"stage": "load_landmarks", "inputs": {"path": "inputs.landmarks", "shape": "shape"}}
    g = parse_graph(data, source=SOURCE).rewired({"marks.landmarks": "other.landmarks"})
    assert g.nodes["gfe"].inputs["landmarks"] == Ref("other", "landmarks")
    assert "marks" not in g.upstream(["flow"]) and "other" in g.upstream(["flow"])
    assert list(g.nodes).index("other") < list(g.nodes).index("gfe")  # still in dependency order


def test_rewiring_to_a_value_of_another_kind_is_refused():
    with pytest.raises(ConfigError, match="rewiring gives gfe.landmarks"):
        parse_graph(mini(), source=SOURCE).rewired({"marks.landmarks": "shape.shape"})
    with pytest.raises(ConfigError, match="not a node output"):
        parse_graph(mini(), source=SOURCE).rewired({"marks.landmarks": "ghost.landmarks"})


def test_the_registration_graph_rewires_to_a_landmark_free_start():
    from fusereg.jobs.register import GRAPH, START_WIRING

    g = load_graph(GRAPH).rewired(START_WIRING)
    needed = g.upstream(["summary", "fit_picture", "correspondence_picture"])
    assert "body_start" in needed and not {"scan_landmarks", "scan_flow", "template_flow", "correspondence"} & set(needed)


def test_rewiring_feeds_a_free_optional_input():
    data = mini()
    data["nodes"]["init"] = {"stage": "train_flow", "inputs": {"shape": "shape", "gfe": "gfe"}}
    g = parse_graph(data, source=SOURCE).rewired({"flow:init": "init.flow"})
    assert g.nodes["flow"].inputs["init"] == Ref("init", "flow") and "init" in g.upstream(["flow"])
    with pytest.raises(ConfigError, match="is not a node's input"):
        parse_graph(data, source=SOURCE).rewired({"flow:nope": "init.flow"})
