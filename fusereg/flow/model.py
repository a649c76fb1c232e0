"""The velocity network: an MLP on Fourier features of (x, t) with SiLU activations."""

from __future__ import annotations

import torch
from torch import nn

from fusereg.flow.config import ArchConfig

__all__ = ["ArchConfig", "VelocityMLP"]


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
