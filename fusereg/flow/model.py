"""The velocity network: an MLP on Fourier features of (x, t) with SiLU activations."""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from fusereg.errors import ConfigError

__all__ = ["ArchConfig", "VelocityMLP"]


@dataclasses.dataclass(frozen=True)
class ArchConfig:
    """Shape of the velocity MLP.

    Attributes:
        width: hidden units per layer.
        depth: number of hidden layers.
        n_freqs: Fourier frequencies per input coordinate (octaves 1, 2, 4, ... times pi/2).
        time_freqs: Fourier frequencies of t (t lies in [0, 1], so a few suffice).
    """

    width: int = 128
    depth: int = 4
    n_freqs: int = 6
    time_freqs: int = 4

    def __post_init__(self):
        for key in ("width", "depth"):
            if getattr(self, key) < 1:
                raise ConfigError(f"arch.{key} must be >= 1, got {getattr(self, key)}")
        for key in ("n_freqs", "time_freqs"):
            if getattr(self, key) < 0:
                raise ConfigError(f"arch.{key} must be >= 0, got {getattr(self, key)}")


class FourierFeatures(nn.Module):
    """x -> [x, sin(f x), cos(f x)] per coordinate, f = (pi/2) 2^k for k < n (no learned weights)."""

    def __init__(self, n_freqs: int):
        super().__init__()
        self.register_buffer("freqs", (torch.pi / 2) * 2.0 ** torch.arange(n_freqs, dtype=torch.float32))

    def out_dim(self, dim: int) -> int:
        return dim * (1 + 2 * len(self.freqs))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        xf = (x[..., None] * self.freqs).flatten(-2)
        return torch.cat([x, torch.sin(xf), torch.cos(xf)], dim=-1)


class VelocityMLP(nn.Module):
    """v(x, t): (B, dim) x (B,) or scalar t -> (B, dim)."""

    def __init__(self, dim: int, arch: ArchConfig = ArchConfig()):
        super().__init__()
        self.dim, self.arch = dim, arch
        self.x_features = FourierFeatures(arch.n_freqs)
        self.t_features = FourierFeatures(arch.time_freqs)
        layers: list[nn.Module] = []
        d_in = self.x_features.out_dim(dim) + self.t_features.out_dim(1)
        for _ in range(arch.depth):
            layers += [nn.Linear(d_in, arch.width), nn.SiLU()]
            d_in = arch.width
        layers.append(nn.Linear(d_in, dim))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor, t: torch.Tensor | float) -> torch.Tensor:
        t = torch.as_tensor(t, dtype=x.dtype, device=x.device)
        if t.ndim == 0:
            t = t.expand(x.shape[0])
        feats = torch.cat([self.x_features(x), self.t_features(t.reshape(-1, 1))], dim=-1)
        return self.net(feats)
