"""fusereg.flow.train: TrainConfig validation, determinism, couplings, samplers, standardizers."""

import dataclasses

import numpy as np
import pytest
import torch

from fusereg.errors import ConfigError
from fusereg.flow.model import VelocityMLP
from fusereg.flow.train import (
    COUPLINGS,
    STANDARDIZERS,
    TIME_SAMPLERS,
    TrainConfig,
    ot_pairs,
    resolve_device,
    train_velocity,
)


@pytest.fixture(scope="module")
def toy_data():
    rng = np.random.default_rng(0)
    return np.concatenate([rng.normal([-1.0, 0.0], 0.3, (500, 2)), rng.normal([1.0, 0.5], 0.2, (500, 2))])


def _weights(model):
    return {k: v.clone() for k, v in model.state_dict().items()}


# --- config ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "key, value, allowed",
    [
        ("standardize", "zscore", "per_dim, isotropic, center, none"),
        ("schedule", "linear", "onecycle, cosine, constant"),
        ("time_sampling", "beta", "uniform, cos2, logit_normal"),
        ("coupling", "sinkhorn", "independent, ot"),
        ("device", "tpu", "auto, cpu, cuda"),
    ],
)
def test_choice_keys_list_the_allowed_values(key, value, allowed):
    with pytest.raises(ConfigError) as exc:
        TrainConfig(**{key: value})
    assert str(exc.value) == f"train.{key} = {value!r}; allowed: {allowed}"


@pytest.mark.parametrize("key", ["steps", "batch_size", "ot_chunk", "ot_pairs", "pool_size"])
def test_counts_must_be_positive(key):
    with pytest.raises(ConfigError, match=rf"train\.{key} must be >= 1, got 0"):
        TrainConfig(**{key: 0})


@pytest.mark.parametrize("key, value", [("ema", 1.0), ("ema", -0.1), ("warmup", 1.0), ("warmup", -0.5), ("lr", 0.0), ("lr", -1e-3)])
def test_ranges(key, value):
    with pytest.raises(ConfigError, match=rf"train\.{key}"):
        TrainConfig(**{key: value})


def test_defaults_are_valid_and_frozen():
    cfg = TrainConfig()
    assert cfg.coupling in COUPLINGS and cfg.time_sampling in TIME_SAMPLERS and cfg.standardize in STANDARDIZERS
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.steps = 1


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA is not available"):
            resolve_device("cuda")


# --- training ----------------------------------------------------------------------------------


def test_same_seed_same_data_same_weights(toy_data, tiny_arch):
    cfg = TrainConfig(steps=40, batch_size=128, device="cpu", seed=3)
    a, stats_a = train_velocity(toy_data, tiny_arch, cfg, show_progress=False)
    b, stats_b = train_velocity(toy_data, tiny_arch, cfg, show_progress=False)
    wa, wb = _weights(a), _weights(b)
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    assert stats_a["final_loss"] == stats_b["final_loss"]


def test_another_seed_gives_other_weights(toy_data, tiny_arch):
    cfg = TrainConfig(steps=20, batch_size=128, device="cpu", seed=0)
    a, _ = train_velocity(toy_data, tiny_arch, cfg, show_progress=False)
    b, _ = train_velocity(toy_data, tiny_arch, dataclasses.replace(cfg, seed=1), show_progress=False)
    assert not torch.equal(a.net[0].weight, b.net[0].weight)


def test_returns_the_ema_net_on_the_cpu_in_eval_mode(toy_data, tiny_arch):
    model, stats = train_velocity(toy_data, tiny_arch, TrainConfig(steps=5, batch_size=64, device="cpu"), show_progress=False)
    assert isinstance(model, VelocityMLP) and not model.training and model.dim == 2
    assert all(p.device.type == "cpu" and not p.requires_grad for p in model.parameters())
    assert set(stats) == {"final_loss", "train_s", "device"}
    assert stats["device"] == "cpu" and stats["train_s"] > 0 and np.isfinite(stats["final_loss"])


def test_training_lowers_the_loss(toy_data, tiny_arch, tiny_train):
    _, short = train_velocity(toy_data, tiny_arch, dataclasses.replace(tiny_train, steps=1), show_progress=False)
    _, long = train_velocity(toy_data, tiny_arch, tiny_train, show_progress=False)
    # E||x1 - x0||^2 is about 2 per dimension at the start; a trained net explains most of it.
    assert long["final_loss"] < 0.7 * short["final_loss"]


@pytest.mark.parametrize("schedule", ["onecycle", "cosine", "constant"])
@pytest.mark.parametrize("time_sampling", sorted(TIME_SAMPLERS))
def test_every_schedule_and_time_sampler_trains(toy_data, tiny_arch, schedule, time_sampling):
    cfg = TrainConfig(steps=3, batch_size=32, schedule=schedule, time_sampling=time_sampling, device="cpu")
    _, stats = train_velocity(toy_data, tiny_arch, cfg, show_progress=False)
    assert np.isfinite(stats["final_loss"])


def test_ot_coupling_trains(toy_data, tiny_arch):
    cfg = TrainConfig(steps=5, batch_size=64, coupling="ot", ot_pairs=300, ot_chunk=64, device="cpu")
    a, _ = train_velocity(toy_data, tiny_arch, cfg, show_progress=False)
    b, _ = train_velocity(toy_data, tiny_arch, cfg, show_progress=False)
    assert torch.equal(a.net[0].weight, b.net[0].weight)


@pytest.mark.parametrize(
    "bad",
    [np.zeros((1, 2)), np.zeros(10), np.array([[0.0, 1.0], [np.nan, 0.0]]), np.array([[0.0, np.inf], [1.0, 0.0]])],
)
def test_bad_training_data(bad, tiny_arch):
    with pytest.raises(ConfigError, match="finite"):
        train_velocity(bad, tiny_arch, TrainConfig(steps=1, device="cpu"), show_progress=False)


# --- strategies --------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(TIME_SAMPLERS))
def test_time_samplers_stay_in_the_unit_interval(name):
    t = TIME_SAMPLERS[name](torch.rand(10_000, generator=torch.Generator().manual_seed(0)))
    assert t.shape == (10_000,) and float(t.min()) >= 0.0 and float(t.max()) <= 1.0


def test_time_sampler_shapes():
    u = torch.rand(100_000, generator=torch.Generator().manual_seed(0))
    ends = lambda t: float(((t < 0.1) | (t > 0.9)).float().mean())
    assert ends(TIME_SAMPLERS["uniform"](u)) == pytest.approx(0.2, abs=0.01)
    assert ends(TIME_SAMPLERS["cos2"](u)) > 0.35  # arcsine-like: heavy ends
    logit = TIME_SAMPLERS["logit_normal"](u)
    assert ends(logit) < 0.1 and float(logit.mean()) == pytest.approx(0.5, abs=0.01)


def test_ot_pairs_is_a_permutation_within_each_chunk():
    rng = np.random.default_rng(0)
    x0, x1 = rng.normal(size=(250, 3)), rng.normal(size=(250, 3)) + 2.0
    order = ot_pairs(x0, x1, chunk=100)
    for s, e in ((0, 100), (100, 200), (200, 250)):
        assert sorted(order[s:e]) == list(range(s, e))
    cost = lambda perm: float(((x0 - x1[perm]) ** 2).sum())
    assert cost(order) < cost(np.arange(250))
    for _ in range(20):  # no chunk-preserving shuffle beats the optimal assignment
        perm = np.concatenate([s + rng.permutation(e - s) for s, e in ((0, 100), (100, 200), (200, 250))])
        assert cost(order) <= cost(perm)


def test_standardizers():
    x = np.random.default_rng(0).normal([1.0, -2.0, 3.0], [0.5, 2.0, 1.0], size=(5000, 3))
    mean, std = STANDARDIZERS["per_dim"](x)
    np.testing.assert_allclose(((x - mean) / std).std(axis=0), 1.0, rtol=1e-6)
    mean, std = STANDARDIZERS["isotropic"](x)
    np.testing.assert_allclose(mean, x.mean(axis=0))
    assert np.all(std == std[0]) and std[0] == pytest.approx(x.std(), rel=1e-6)
    mean, std = STANDARDIZERS["center"](x)
    np.testing.assert_array_equal(std, 1.0)
    mean, std = STANDARDIZERS["none"](x)
    np.testing.assert_array_equal(mean, 0.0)
    np.testing.assert_array_equal(std, 1.0)
