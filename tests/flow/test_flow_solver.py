"""fusereg.flow.solver: exact answers and convergence orders on analytic velocity fields."""

import math

import pytest
import torch

from fusereg.errors import ConfigError
from fusereg.flow.solver import STEPPERS, integrate

ORDERS = {"euler": 1, "midpoint": 2, "heun": 2, "rk4": 4}


def decay(x, t):
    return -x


@pytest.fixture
def x0():
    return torch.tensor([[1.0, -2.0, 0.5], [3.0, 0.25, -1.0]], dtype=torch.float64)


def test_every_registered_method_has_a_known_order():
    assert set(STEPPERS) == set(ORDERS)


@pytest.mark.parametrize("method", sorted(ORDERS))
def test_convergence_order_on_exponential_decay(x0, method):
    exact = x0 * math.exp(-1.0)
    errors = [float((integrate(decay, x0, 0.0, 1.0, n, method) - exact).abs().max()) for n in (8, 16, 32)]
    for coarse, fine in zip(errors, errors[1:]):
        ratio = coarse / fine
        assert 0.8 * 2 ** ORDERS[method] < ratio < 1.25 * 2 ** ORDERS[method], (method, errors)


# One step on dx/dt = -x multiplies x by the method's stability polynomial R(-h).
STABILITY = {
    "euler": lambda h: 1 - h,
    "midpoint": lambda h: 1 - h + h**2 / 2,
    "heun": lambda h: 1 - h + h**2 / 2,
    "rk4": lambda h: 1 - h + h**2 / 2 - h**3 / 6 + h**4 / 24,
}


@pytest.mark.parametrize("method", sorted(ORDERS))
@pytest.mark.parametrize("steps", [1, 5, 16])
def test_exact_discrete_solution_on_exponential_decay(x0, method, steps):
    got = integrate(decay, x0, 0.0, 1.0, steps, method)
    torch.testing.assert_close(got, x0 * STABILITY[method](1.0 / steps) ** steps, rtol=1e-12, atol=0)


@pytest.mark.parametrize("method", ["midpoint", "heun", "rk4"])
def test_time_dependent_field_is_exact_for_second_order_methods(x0, method):
    # dx/dt = t: x(1) = x(0) + 1/2; the quadrature of a linear function is exact from order 2.
    got = integrate(lambda x, t: torch.ones_like(x) * t, x0, 0.0, 1.0, 3, method)
    torch.testing.assert_close(got, x0 + 0.5, rtol=0, atol=1e-12)


def test_euler_on_a_time_dependent_field_is_a_left_riemann_sum(x0):
    n = 4
    got = integrate(lambda x, t: torch.ones_like(x) * t, x0, 0.0, 1.0, n, "euler")
    torch.testing.assert_close(got, x0 + 0.5 * (1 - 1 / n), rtol=0, atol=1e-12)


def test_time_grid_ascending_and_descending(x0):
    seen = []

    def record(x, t):
        assert t.ndim == 0 and t.dtype == x.dtype
        seen.append(float(t))
        return torch.zeros_like(x)

    integrate(record, x0, 0.0, 1.0, 4, "euler")
    assert seen == pytest.approx([0.0, 0.25, 0.5, 0.75])
    seen.clear()
    integrate(record, x0, 1.0, 0.0, 4, "euler")
    assert seen == pytest.approx([1.0, 0.75, 0.5, 0.25])


@pytest.mark.parametrize("method", sorted(ORDERS))
def test_velocity_evaluations_per_step(x0, method):
    calls = []

    def count(x, t):
        calls.append(1)
        return -x

    integrate(count, x0, 0.0, 1.0, 5, method)
    assert len(calls) == 5 * STEPPERS[method][1]


def test_reverse_grid_integrates_backwards(x0):
    x1 = x0 * math.exp(-1.0)
    torch.testing.assert_close(integrate(decay, x1, 1.0, 0.0, 32, "rk4"), x0, rtol=1e-7, atol=0)


@pytest.mark.parametrize("method, tol", [("midpoint", 1e-3), ("heun", 1e-3), ("rk4", 1e-7)])
def test_forward_then_reverse_returns_the_start(x0, method, tol):
    a = torch.tensor([[-0.3, -1.0, 0.0], [1.0, -0.3, 0.2], [0.0, -0.2, 0.1]], dtype=torch.float64)

    def linear(x, t):
        return x @ a.T

    x1 = integrate(linear, x0, 0.0, 1.0, 16, method)
    assert (x1 - x0).abs().max() > 0.5  # it did move
    back = integrate(linear, x1, 1.0, 0.0, 16, method)
    torch.testing.assert_close(back, x0, rtol=0, atol=tol * float(x0.abs().max()))


def test_dtype_and_shape_are_kept():
    x = torch.randn(7, 2, dtype=torch.float32)
    out = integrate(decay, x, 0.0, 1.0, 2)
    assert out.dtype == torch.float32 and out.shape == (7, 2)


def test_default_method_is_midpoint(x0):
    torch.testing.assert_close(integrate(decay, x0, 0.0, 1.0, 3), integrate(decay, x0, 0.0, 1.0, 3, "midpoint"))


def test_bad_arguments(x0):
    with pytest.raises(ConfigError, match="'leapfrog'.*euler.*rk4"):
        integrate(decay, x0, 0.0, 1.0, 4, "leapfrog")
    with pytest.raises(ConfigError, match="steps must be >= 1, got 0"):
        integrate(decay, x0, 0.0, 1.0, 0)
