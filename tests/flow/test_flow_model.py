"""fusereg.flow.model: the velocity MLP and its ArchConfig."""

import dataclasses

import pytest
import torch

from fusereg.errors import ConfigError
from fusereg.flow.model import ArchConfig, FourierFeatures, VelocityMLP


@pytest.mark.parametrize("key, value", [("width", 0), ("depth", 0), ("n_freqs", -1), ("time_freqs", -1)])
def test_arch_validation_names_the_key(key, value):
    with pytest.raises(ConfigError, match=rf"arch\.{key} must be >= \d, got {value}"):
        ArchConfig(**{key: value})


def test_arch_allows_no_fourier_features():
    net = VelocityMLP(3, ArchConfig(width=8, depth=1, n_freqs=0, time_freqs=0))
    assert net(torch.zeros(4, 3), 0.5).shape == (4, 3)


def test_fourier_features():
    ff = FourierFeatures(3)
    x = torch.tensor([[0.5, -1.0]])
    out = ff(x)
    assert out.shape == (1, ff.out_dim(2)) == (1, 2 * 7)
    torch.testing.assert_close(out[0, :2], x[0])
    f = (torch.pi / 2) * torch.tensor([1.0, 2.0, 4.0])
    torch.testing.assert_close(out[0, 2:8], torch.sin(torch.stack([x[0, 0] * f, x[0, 1] * f]).flatten()))


def test_velocity_shapes_and_time_broadcast():
    torch.manual_seed(0)
    net = VelocityMLP(5, ArchConfig(width=16, depth=2))
    x = torch.randn(10, 5)
    assert net(x, 0.3).shape == (10, 5)
    torch.testing.assert_close(net(x, 0.3), net(x, torch.full((10,), 0.3)))
    torch.testing.assert_close(net(x, torch.tensor(0.3)), net(x, 0.3))
    assert not torch.allclose(net(x, 0.0), net(x, 1.0))  # it depends on t
    assert net.dim == 5 and dataclasses.asdict(net.arch)["width"] == 16


def test_layer_count_follows_the_depth():
    net = VelocityMLP(2, ArchConfig(width=8, depth=3))
    linears = [m for m in net.net if isinstance(m, torch.nn.Linear)]
    assert len(linears) == 4 and all(m.out_features == 8 for m in linears[:-1]) and linears[-1].out_features == 2
