"""fusereg.flow.config: the torch-free settings agree with the registries that run them."""

import dataclasses

import pytest

import fusereg.flow
from fusereg.errors import ConfigError
from fusereg.flow import config, model, shape_flow, solver, train


def test_name_tuples_equal_the_registry_keys_in_order():
    # Order matters too: error messages list the allowed values in this order.
    assert tuple(solver.STEPPERS) == config.ODE_METHODS
    assert tuple(train.TIME_SAMPLERS) == config.TIME_SAMPLINGS
    assert tuple(train.STANDARDIZERS) == config.STANDARDIZATIONS
    assert train.COUPLINGS is config.COUPLINGS
    assert train.SCHEDULES is config.SCHEDULES


def test_old_import_paths_give_the_same_classes():
    assert model.ArchConfig is config.ArchConfig
    assert train.TrainConfig is config.TrainConfig
    assert shape_flow.ODEConfig is config.ODEConfig
    for name in ("ArchConfig", "TrainConfig", "ODEConfig"):
        assert getattr(fusereg.flow, name) is getattr(config, name)


def test_package_resolves_every_public_name():
    for name in fusereg.flow.__all__:
        assert getattr(fusereg.flow, name) is not None
    assert fusereg.flow.STEPPERS is solver.STEPPERS and fusereg.flow.train_velocity is train.train_velocity
    assert fusereg.flow.train is train  # submodules stay reachable as attributes
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        fusereg.flow.nope  # noqa: B018


@pytest.mark.parametrize("method", config.ODE_METHODS)
def test_every_ode_method_is_accepted(method):
    assert config.ODEConfig(method=method).method == method


def test_unknown_ode_method_lists_the_allowed_ones():
    with pytest.raises(ConfigError) as exc:
        config.ODEConfig(method="verlet")
    assert str(exc.value) == "ode.method = 'verlet'; allowed: euler, midpoint, heun, rk4"


@pytest.mark.parametrize(
    "key, names",
    [
        ("time_sampling", config.TIME_SAMPLINGS),
        ("standardize", config.STANDARDIZATIONS),
        ("coupling", config.COUPLINGS),
        ("schedule", config.SCHEDULES),
        ("device", config.DEVICES),
    ],
)
def test_every_listed_train_choice_is_accepted(key, names):
    for name in names:
        assert getattr(config.TrainConfig(**{key: name}), key) == name


def test_configs_stay_frozen():
    for cls in (config.ArchConfig, config.TrainConfig, config.ODEConfig):
        with pytest.raises(dataclasses.FrozenInstanceError):
            cls().seed = 1
