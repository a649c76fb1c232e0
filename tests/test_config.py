"""fusereg.config (typed dataclasses from plain data) and FuseConfig's sections."""

import dataclasses
import json
from pathlib import Path

import pytest

from fusereg.config import apply_overrides, build_dataclass, coerce_value, load_config_file
from fusereg.embedding import EmbeddingSpec
from fusereg.errors import ConfigError
from fusereg.flow import ArchConfig, ODEConfig, TrainConfig
from fusereg.fuse import FuseConfig

SAMPLE_CONFIGS = sorted((Path(__file__).resolve().parents[1] / "sample_configs").glob("*.y*ml"))


# --- build_dataclass ---------------------------------------------------------------------------


def test_build_from_a_mapping():
    cfg = build_dataclass(TrainConfig, {"steps": 10, "lr": 1, "coupling": "ot"}, "train")
    assert cfg == TrainConfig(steps=10, lr=1.0, coupling="ot")
    assert isinstance(cfg.lr, float)  # ints are accepted for floats, as floats
    assert build_dataclass(TrainConfig, None, "train") == TrainConfig()
    assert build_dataclass(TrainConfig, {}, "train") == TrainConfig()


def test_unknown_key_lists_the_allowed_ones():
    with pytest.raises(ConfigError) as exc:
        build_dataclass(ArchConfig, {"width": 8, "hidden": 3}, "arch")
    assert str(exc.value) == "arch: unknown key(s) ['hidden']; allowed: ['depth', 'n_freqs', 'time_freqs', 'width']"


@pytest.mark.parametrize(
    "cls, where, data, expected",
    [
        (TrainConfig, "train", {"steps": "100"}, "train.steps: expected int, got str '100'"),
        (TrainConfig, "train", {"steps": 1.5}, "train.steps: expected int, got float 1.5"),
        (TrainConfig, "train", {"steps": True}, "train.steps: expected int, got bool True"),
        (TrainConfig, "train", {"device": 0}, "train.device: expected str, got int 0"),
        (EmbeddingSpec, "embedding", {"landmarks": "head_top"}, "embedding.landmarks: expected a list, got str 'head_top'"),
        (EmbeddingSpec, "embedding", {"landmarks": ["a", 2]}, "embedding.landmarks[1]: expected str, got int 2"),
    ],
)
def test_wrong_types_name_the_key(cls, where, data, expected):
    with pytest.raises(ConfigError) as exc:
        build_dataclass(cls, data, where)
    assert str(exc.value) == expected


def test_string_for_a_float_is_a_config_error():
    with pytest.raises(ConfigError, match="train.lr"):
        build_dataclass(TrainConfig, {"lr": "fast"}, "train")


def test_bool_for_a_float_is_a_config_error():
    with pytest.raises(ConfigError, match="train.lr"):
        build_dataclass(TrainConfig, {"lr": True}, "train")


def test_validation_errors_keep_their_key():
    with pytest.raises(ConfigError, match=r"^train: train\.steps must be >= 1, got 0$"):
        build_dataclass(TrainConfig, {"steps": 0}, "train")
    with pytest.raises(ConfigError, match=r"^ode: ode\.method = 'verlet'"):
        build_dataclass(ODEConfig, {"method": "verlet"}, "ode")


def test_non_mapping_section():
    with pytest.raises(ConfigError, match="train: expected a mapping, got list"):
        build_dataclass(TrainConfig, [1, 2], "train")


def test_tuples_come_from_lists():
    spec = build_dataclass(EmbeddingSpec, {"landmarks": ["a", "b", "c"], "orientation_landmarks": ["a", "b", "c"]}, "embedding")
    assert spec.landmarks == ("a", "b", "c") and spec.orientation_landmarks == ("a", "b", "c")


# --- apply_overrides ---------------------------------------------------------------------------


def test_overrides_parse_values_as_yaml():
    base = {"train": {"steps": 10}}
    out = apply_overrides(base, ["train.steps=50", "train.lr=0.01", "embedding.landmarks=[a, b]", "x.y.z=true", "ode.method=rk4"])
    assert out == {
        "train": {"steps": 50, "lr": 0.01},
        "embedding": {"landmarks": ["a", "b"]},
        "x": {"y": {"z": True}},
        "ode": {"method": "rk4"},
    }
    assert base == {"train": {"steps": 10}}  # the input is not modified


def test_override_value_may_contain_equals_signs():
    assert apply_overrides({}, ["a.b=c=d"]) == {"a": {"b": "c=d"}}


@pytest.mark.parametrize("item", ["train.steps", "=5", "", "train..steps=5", "train.=5"])
def test_malformed_overrides(item):
    with pytest.raises(ConfigError, match="expected key.path=value"):
        apply_overrides({}, [item])


def test_override_through_a_value_is_refused():
    with pytest.raises(ConfigError, match="'train' is not a section"):
        apply_overrides({"train": 5}, ["train.steps=3"])


def test_override_that_is_not_yaml_names_the_item():
    with pytest.raises(ConfigError, match=r"^--set 'train.steps=\[1': cannot parse the value"):
        apply_overrides({}, ["train.steps=[1"])


def test_typed_mapping_overrides_equal_string_ones():
    # A mapping is set leaf by leaf, in order with the strings: sections merge, later items win.
    strings = apply_overrides({"train": {"lr": 0.1}}, ["train.steps=5", "ode.method=rk4", "train.steps=6"])
    mixed = apply_overrides({"train": {"lr": 0.1}}, [{"train": {"steps": 5}, "ode": {"method": "rk4"}}, "train.steps=6"])
    assert strings == mixed == {"train": {"lr": 0.1, "steps": 6}, "ode": {"method": "rk4"}}


def test_overrides_with_nodes_route_a_node_to_its_section():
    nodes = ("map", "flow")
    out = apply_overrides({}, ["map.method=knn", "train.steps=3", {"flow": {"train": {"lr": 0.5}}}], nodes=nodes)
    assert out == {"nodes": {"map": {"method": "knn"}, "flow": {"train": {"lr": 0.5}}}, "train": {"steps": 3}}
    with pytest.raises(ConfigError, match=r"^--set 'map=knn': 'map' is a node; name its parameter"):
        apply_overrides({}, ["map=knn"], nodes=nodes)
    with pytest.raises(ConfigError, match=r"^--set 'map': expected NODE.PARAM=VALUE or PARAM=VALUE"):
        apply_overrides({}, ["map"], nodes=nodes)


def test_override_with_an_exponent_is_a_float():
    config = FuseConfig.from_dict(apply_overrides({}, ["train.lr=1e-3"]))
    assert config.train.lr == 1e-3


# --- files -------------------------------------------------------------------------------------


def test_load_json_and_yaml(tmp_path):
    data = {"train": {"steps": 7}, "ode": {"method": "euler"}}
    (tmp_path / "c.json").write_text(json.dumps(data))
    (tmp_path / "c.yaml").write_text("train:\n  steps: 7\node:\n  method: euler\n")
    assert load_config_file(tmp_path / "c.json") == data
    assert load_config_file(tmp_path / "c.yaml") == data
    (tmp_path / "empty.yaml").write_text("# nothing\n")
    assert load_config_file(tmp_path / "empty.yaml") == {}


def test_config_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        load_config_file(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: [unclosed\n")
    with pytest.raises(ConfigError, match="bad.yaml: cannot parse"):
        load_config_file(bad)
    bad_json = tmp_path / "bad.json"
    bad_json.write_text("{'single': 'quotes'}")
    with pytest.raises(ConfigError, match="bad.json: cannot parse"):
        load_config_file(bad_json)
    listing = tmp_path / "list.yaml"
    listing.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="list.yaml: expected a mapping"):
        load_config_file(listing)


def test_yaml_is_loaded_safely(tmp_path):
    evil = tmp_path / "evil.yaml"
    evil.write_text("train: !!python/object/apply:os.getcwd []\n")
    with pytest.raises(ConfigError, match="cannot parse"):
        load_config_file(evil)


def test_a_yaml_key_given_twice_is_refused_naming_file_key_and_line(tmp_path):
    # YAML keeps the last of two equal keys without a word, as json does (io.read_json refuses it).
    path = tmp_path / "dup.yaml"
    path.write_text("train:\n  steps: 10\n  lr: 0.1\n  steps: 20\n")
    with pytest.raises(ConfigError) as exc:
        load_config_file(path)
    assert str(exc.value) == f"{path}: line 4: key 'steps' given twice in one mapping (only the last would count); remove one"
    path.write_text("train: {steps: 1}\ntrain: {lr: 0.1}\n")
    with pytest.raises(ConfigError, match=r"line 2: key 'train' given twice"):
        load_config_file(path)


def test_a_json_config_key_given_twice_is_refused(tmp_path):
    path = tmp_path / "dup.json"
    path.write_text('{"train": {"steps": 10, "steps": 20}}')
    with pytest.raises(ConfigError, match=r"dup.json: key 'steps' given twice in one mapping"):
        load_config_file(path)


def test_yaml_aliases_are_refused_in_config_files(tmp_path):
    # Anchors and aliases expand without limit (a billion-laughs file is a few lines); settings
    # files have no need of them.
    path = tmp_path / "bomb.yaml"
    lines = ["a: &a [x, x, x, x, x, x, x, x, x, x]"] + [f"{c}: &{c} [{', '.join(['*' + p] * 10)}]" for p, c in zip("abcdefgh", "bcdefghi")]
    path.write_text("\n".join(lines) + "\ntrain: {steps: *i}\n")
    with pytest.raises(ConfigError) as exc:
        load_config_file(path)
    assert str(exc.value) == f"{path}: line 2: YAML aliases (*a) are not allowed in settings files; write the value out"


def test_a_python_tag_is_refused_in_one_line_naming_the_file(tmp_path):
    evil = tmp_path / "evil.yaml"
    evil.write_text("train: !!python/object/apply:os.getcwd []\n")
    with pytest.raises(ConfigError) as exc:
        load_config_file(evil)
    message = str(exc.value)
    assert "\n" not in message and message.startswith(f"{evil}: cannot parse (line 1: ")
    assert "tag:yaml.org,2002:python/object/apply:os.getcwd" in message and "plain data only" in message


def test_long_values_are_cut_in_messages():
    with pytest.raises(ConfigError) as exc:
        coerce_value(["x" * 50] * 1000, int, "train.steps")
    message = str(exc.value)
    assert message.startswith("train.steps: expected int, got list ['xxxx") and message.endswith("…")
    assert len(message) < 140


@pytest.mark.parametrize("value", [99999999999999999999, 2**32, -(2**32)])
def test_an_int_out_of_range_is_refused_naming_the_key(value):
    with pytest.raises(ConfigError) as exc:
        build_dataclass(TrainConfig, {"steps": value}, "train")
    assert str(exc.value) == f"train.steps: {value} is out of range; integers in settings lie within ±4294967295"
    assert build_dataclass(TrainConfig, {"steps": 2**32 - 1}, "train").steps == 2**32 - 1


# --- FuseConfig --------------------------------------------------------------------------------


def test_fuse_config_round_trip():
    config = FuseConfig(
        embedding=EmbeddingSpec(normalization="max", orientation_weight=0.0),
        arch=ArchConfig(width=16),
        train=TrainConfig(steps=5, coupling="ot"),
        ode=ODEConfig(method="heun", forward_steps=2),
    )
    assert FuseConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    assert FuseConfig.from_dict({}) == FuseConfig()


def test_fuse_config_sections_merge_with_defaults():
    config = FuseConfig.from_dict({"embedding": {"orientation_weight": 0.0}, "train": {"steps": 9}})
    assert config.embedding == EmbeddingSpec(orientation_weight=0.0)
    assert config.train == dataclasses.replace(TrainConfig(), steps=9)
    assert config.arch == ArchConfig() and config.ode == ODEConfig()


def test_fuse_config_errors_name_the_section():
    with pytest.raises(ConfigError, match=r"arch: unknown key\(s\) \['layers'\]"):
        FuseConfig.from_dict({"arch": {"layers": 3}})
    with pytest.raises(ConfigError, match="embedding: normalization 'area' unknown"):
        FuseConfig.from_dict({"embedding": {"normalization": "area"}})


def test_fuse_config_unknown_section():
    with pytest.raises(ConfigError, match="trian"):
        FuseConfig.from_dict({"trian": {"steps": 50}})


def test_fuse_config_empty_sections_mean_defaults():
    # an empty YAML section ("arch:" with nothing under it) loads as None
    assert FuseConfig.from_dict({"arch": None, "train": None, "ode": None}) == FuseConfig()


@pytest.mark.parametrize("value, ok", [(None, True), ([1], False)])
def test_fuse_config_embedding_section_like_the_others(value, ok):
    if ok:
        assert FuseConfig.from_dict({"embedding": value}) == FuseConfig()
    else:
        with pytest.raises(ConfigError, match="embedding"):
            FuseConfig.from_dict({"embedding": value})


@pytest.mark.skipif(not SAMPLE_CONFIGS, reason="no sample_configs/*.yaml")
@pytest.mark.parametrize("path", SAMPLE_CONFIGS, ids=lambda p: p.name)
def test_sample_configs_build(path):
    data = load_config_file(path)
    config = FuseConfig.from_dict(data)
    for section, values in data.items():
        assert section in ("embedding", "arch", "train", "ode"), section
        for key, value in values.items():
            got = getattr(getattr(config, section), key)
            assert got == (tuple(value) if isinstance(value, list) else value), (section, key)


def test_literal_values_are_checked_against_the_allowed_ones():
    from typing import Literal

    typ = Literal["fuse", "knn", 1]
    assert coerce_value("knn", typ, "m") == "knn"
    assert coerce_value(1, typ, "m") == 1
    with pytest.raises(ConfigError, match=r"m: 'bogus' is not allowed; allowed: 'fuse', 'knn', 1"):
        coerce_value("bogus", typ, "m")
    with pytest.raises(ConfigError, match="not allowed"):
        coerce_value(True, typ, "m")  # True == 1, but it is not the number 1
