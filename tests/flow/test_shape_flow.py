"""fusereg.flow.shape_flow: trained flows invert, sample their data, save and reload exactly."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from fusereg import __version__
from fusereg.errors import CheckpointError, ConfigError
from fusereg.flow import ODEConfig, ShapeFlow, TrainConfig
from fusereg.flow.shape_flow import FORMAT
from fusereg.flow.solver import STEPPERS

FINE = ODEConfig(method="rk4", forward_steps=32, inverse_steps=32)


def _two_moons_ish(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.normal([-1.0, 0.0], 0.3, (n // 2, 2)), rng.normal([1.0, 0.5], 0.2, (n - n // 2, 2))])


@pytest.fixture(scope="module")
def data2d():
    return _two_moons_ish(4000)


@pytest.fixture(scope="module")
def data5d():
    rng = np.random.default_rng(1)
    return rng.normal(size=(4000, 5)) @ rng.normal(size=(5, 5)) + 3.0


@pytest.fixture(scope="module")
def flow2d(data2d, tiny_arch, tiny_train):
    return ShapeFlow.train(data2d, tiny_arch, tiny_train, meta={"shape": "toy2d"}, show_progress=False)


@pytest.fixture(scope="module")
def flow5d(data5d, tiny_arch, tiny_train):
    return ShapeFlow.train(data5d, tiny_arch, tiny_train, show_progress=False)


@pytest.fixture(scope="module")
def saved(flow2d, tmp_path_factory):
    path = tmp_path_factory.mktemp("flows") / "toy2d.safetensors"
    assert flow2d.save(path) == path
    return path


# --- the map -----------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["flow2d", "flow5d"])
def test_inverse_undoes_forward(request, which):
    flow = request.getfixturevalue(which)
    z = np.random.default_rng(5).normal(size=(2000, flow.dim))
    x = flow.forward(z, FINE)
    assert x.shape == z.shape and x.dtype == np.float64
    assert np.abs(x - z).max() > 0.5  # the map is not the identity
    np.testing.assert_allclose(flow.inverse(x, FINE), z, atol=1e-4)
    # a few steps, as the matchers use, stay close
    rk4 = ODEConfig(method="rk4", forward_steps=4, inverse_steps=4)
    assert np.abs(flow.inverse(flow.forward(z, rk4), rk4) - z).mean() < 5e-3
    default = ODEConfig()
    assert np.abs(flow.inverse(flow.forward(z, default), default) - z).mean() < 0.03


@pytest.mark.parametrize("which, data", [("flow2d", "data2d"), ("flow5d", "data5d")])
def test_forward_undoes_inverse_on_the_data(request, which, data):
    flow, x = request.getfixturevalue(which), request.getfixturevalue(data)[:1000]
    np.testing.assert_allclose(flow.forward(flow.inverse(x, FINE), FINE), x, atol=1e-4 * x.std())


def test_samples_follow_the_data(flow2d, data2d):
    s = flow2d.sample(4000, seed=0)
    np.testing.assert_allclose(s.mean(axis=0), data2d.mean(axis=0), atol=0.05)
    np.testing.assert_allclose(s.std(axis=0), data2d.std(axis=0), rtol=0.1)
    assert abs((s[:, 0] < 0).mean() - 0.5) < 0.05  # both modes, equally weighted


def test_inverse_maps_the_data_near_the_gaussian(flow5d, data5d):
    z = flow5d.inverse(data5d, FINE)
    np.testing.assert_allclose(z.mean(axis=0), 0.0, atol=0.1)
    np.testing.assert_allclose(z.std(axis=0), 1.0, atol=0.15)


def test_sampling_is_seeded(flow2d):
    np.testing.assert_array_equal(flow2d.sample(10, seed=3), flow2d.sample(10, seed=3))
    assert not np.array_equal(flow2d.sample(10, seed=3), flow2d.sample(10, seed=4))


def test_training_metadata(flow2d, data2d, tiny_train):
    assert flow2d.dim == 2
    assert flow2d.meta["shape"] == "toy2d"
    assert flow2d.meta["train"] == dataclasses.asdict(tiny_train)
    assert flow2d.meta["version"] == __version__
    assert set(flow2d.meta["stats"]) >= {"final_loss", "train_s"}
    # isotropic standardization by default: per-dimension mean, one shared std
    np.testing.assert_allclose(flow2d.mean.numpy(), data2d.mean(axis=0), rtol=1e-6)
    assert torch.all(flow2d.std == flow2d.std[0]) and float(flow2d.std[0]) == pytest.approx(data2d.std(), rel=1e-5)


def test_train_flow_is_deterministic(data2d, tiny_arch):
    cfg = TrainConfig(steps=30, batch_size=128, pool_size=1000, device="cpu", seed=11)
    a = ShapeFlow.train(data2d, tiny_arch, cfg, show_progress=False)
    b = ShapeFlow.train(data2d, tiny_arch, cfg, show_progress=False)
    z = np.random.default_rng(0).normal(size=(50, 2))
    np.testing.assert_array_equal(a.forward(z), b.forward(z))


# --- ODEConfig ---------------------------------------------------------------------------------


def test_ode_config_validation():
    with pytest.raises(ConfigError) as exc:
        ODEConfig(method="verlet")
    assert "ode.method" in str(exc.value) and "'verlet'" in str(exc.value)
    for name in STEPPERS:
        assert name in str(exc.value)
    with pytest.raises(ConfigError, match="ode.forward_steps"):
        ODEConfig(forward_steps=0)
    with pytest.raises(ConfigError, match="ode.inverse_steps"):
        ODEConfig(inverse_steps=0)
    for name in STEPPERS:
        assert ODEConfig(method=name).method == name


def test_ode_steps_change_the_result(flow2d):
    z = np.random.default_rng(0).normal(size=(100, 2))
    coarse = flow2d.forward(z, ODEConfig(method="euler", forward_steps=1))
    assert np.abs(coarse - flow2d.forward(z, FINE)).max() > 1e-3


# --- persistence -------------------------------------------------------------------------------


def test_reload_is_bit_identical(flow2d, saved):
    back = ShapeFlow.load(saved)
    z = np.random.default_rng(9).normal(size=(500, 2))
    np.testing.assert_array_equal(back.forward(z), flow2d.forward(z))
    np.testing.assert_array_equal(back.inverse(z, FINE), flow2d.inverse(z, FINE))
    a, b = flow2d.model.state_dict(), back.model.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert torch.equal(back.mean, flow2d.mean) and torch.equal(back.std, flow2d.std)
    assert back.model.arch == flow2d.model.arch and back.dim == flow2d.dim
    assert json.loads(json.dumps(back.meta)) == json.loads(json.dumps(flow2d.meta))
    assert not back.model.training


def test_saved_file_is_plain_safetensors_with_a_header(flow2d, saved):
    tensors = load_file(str(saved))
    assert {"mean", "std"} <= set(tensors) and any(k.startswith("model.") for k in tensors)
    from safetensors import safe_open

    with safe_open(str(saved), framework="pt") as fh:
        header = json.loads(fh.metadata()["fusereg"])
    assert header["format"] == FORMAT and header["dim"] == 2 and header["arch"]["width"] == flow2d.model.arch.width


def test_save_overwrites_atomically(flow2d, tmp_path):
    path = tmp_path / "sub" / "f.safetensors"
    flow2d.save(path)
    first = path.read_bytes()
    flow2d.save(path)
    assert path.read_bytes() == first
    assert [p.name for p in path.parent.iterdir()] == ["f.safetensors"]


def test_missing_file(tmp_path):
    path = tmp_path / "absent.safetensors"
    with pytest.raises(FileNotFoundError) as exc:
        ShapeFlow.load(path)
    assert str(path) in str(exc.value)


def test_truncated_file(saved, tmp_path):
    path = tmp_path / "truncated.safetensors"
    data = saved.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError) as exc:
        ShapeFlow.load(path)
    assert str(path) in str(exc.value)


def test_truncated_header(saved, tmp_path):
    path = tmp_path / "stub.safetensors"
    path.write_bytes(saved.read_bytes()[:20])
    with pytest.raises(CheckpointError, match="stub.safetensors"):
        ShapeFlow.load(path)


@pytest.mark.parametrize("size", [5, 4096])
def test_random_bytes(tmp_path, size):
    path = tmp_path / "noise.safetensors"
    path.write_bytes(np.random.default_rng(size).bytes(size))
    with pytest.raises(CheckpointError) as exc:
        ShapeFlow.load(path)
    assert str(path) in str(exc.value)


def test_safetensors_without_fusereg_metadata(tmp_path):
    path = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(3)}, str(path))
    with pytest.raises(CheckpointError, match="without fusereg metadata") as exc:
        ShapeFlow.load(path)
    assert str(path) in str(exc.value)
    other = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(3)}, str(other), metadata={"format": "pt"})
    with pytest.raises(CheckpointError, match="other.safetensors"):
        ShapeFlow.load(other)


def _rewrite(saved, path, header=None, drop=()):
    from safetensors import safe_open

    with safe_open(str(saved), framework="pt") as fh:
        meta = json.loads(fh.metadata()["fusereg"])
        tensors = {k: fh.get_tensor(k) for k in fh.keys() if k not in drop}
    raw = header(meta) if callable(header) else json.dumps(meta)
    save_file(tensors, str(path), metadata={"fusereg": raw})
    return path


def test_wrong_format_tag(saved, tmp_path):
    path = _rewrite(saved, tmp_path / "v9.safetensors", lambda m: json.dumps({**m, "format": "fusereg.shape_flow/9"}))
    with pytest.raises(CheckpointError, match=r"v9\.safetensors.*'fusereg\.shape_flow/9'"):
        ShapeFlow.load(path)


def test_metadata_not_json(saved, tmp_path):
    path = _rewrite(saved, tmp_path / "garbled.safetensors", lambda m: "{not json")
    with pytest.raises(CheckpointError, match="garbled.safetensors.*not valid JSON"):
        ShapeFlow.load(path)


@pytest.mark.parametrize(
    "name, header, drop",
    [
        ("dim", lambda m: json.dumps({**m, "dim": 3}), ()),
        ("width", lambda m: json.dumps({**m, "arch": {**m["arch"], "width": 64}}), ()),
        ("arch_key", lambda m: json.dumps({**m, "arch": {**m["arch"], "heads": 2}}), ()),
        ("no_mean", None, ("mean",)),
        ("no_weights", None, ("model.net.0.weight",)),
    ],
    ids=["dim", "width", "arch_key", "no_mean", "no_weights"],
)
def test_weights_that_do_not_match_the_header(saved, tmp_path, name, header, drop):
    path = _rewrite(saved, tmp_path / f"{name}.safetensors", header, drop)
    with pytest.raises(CheckpointError, match=f"{name}.safetensors.*do not match"):
        ShapeFlow.load(path)


@pytest.mark.parametrize(
    "name, header",
    [
        ("zero_width", lambda m: json.dumps({**m, "arch": {**m["arch"], "width": 0}})),
        ("dim_text", lambda m: json.dumps({**m, "dim": "abc"})),
        ("header_list", lambda m: "[1, 2]"),
    ],
    ids=["zero_width", "dim_text", "header_list"],
)
def test_corrupt_header_values(saved, tmp_path, name, header):
    path = _rewrite(saved, tmp_path / f"{name}.safetensors", header)
    with pytest.raises(CheckpointError, match=f"{name}.safetensors"):
        ShapeFlow.load(path)


def test_fine_tuning_starts_from_the_given_flow(flow2d, data2d, tiny_arch):
    # One step at a negligible rate: the fine-tuned flow is the flow it started from.
    tuned = ShapeFlow.train(data2d + 0.5, tiny_arch, TrainConfig(steps=1, batch_size=64, lr=1e-12, ema=0.0, device="cpu"), init=flow2d)
    torch.testing.assert_close(tuned.mean, flow2d.mean)  # the start's coordinates are kept
    z = np.random.default_rng(1).normal(size=(100, 2))
    np.testing.assert_allclose(tuned.forward(z), flow2d.forward(z), atol=1e-4)


def test_fine_tuning_moves_towards_the_new_data(flow2d, data2d, tiny_arch, tiny_train):
    shifted = data2d + np.array([0.7, 0.0])
    tuned = ShapeFlow.train(shifted, tiny_arch, dataclasses.replace(tiny_train, steps=200, lr=1e-3), init=flow2d)
    before, after = flow2d.sample(4000, seed=3), tuned.sample(4000, seed=3)
    assert np.linalg.norm(after.mean(0) - shifted.mean(0)) < 0.5 * np.linalg.norm(before.mean(0) - shifted.mean(0))


def test_fine_tuning_needs_a_matching_flow(flow5d, data2d, tiny_arch, tiny_train):
    with pytest.raises(ConfigError, match="init flow has dimension 5"):
        ShapeFlow.train(data2d, tiny_arch, tiny_train, init=flow5d)
