"""A trained per-shape flow: anchor N(0, I) <-> the shape's embedding distribution.

Saved as one safetensors file (weights and standardization) whose header metadata holds JSON:
architecture, embedding spec, training config, seed, statistics and the package version. Loading
never unpickles anything.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fusereg.errors import CheckpointError, ConfigError
from fusereg.flow.config import ArchConfig, ODEConfig, TrainConfig

if TYPE_CHECKING:  # torch and the modules built on it are imported where they are used
    import torch

    from fusereg.flow.model import VelocityMLP

__all__ = ["ShapeFlow", "ODEConfig", "FORMAT"]

FORMAT = "fusereg.shape_flow/1"


class ShapeFlow:
    """Velocity net plus the per-dimension standardization of the shape's embedding.

    The net works on standardized coordinates y = (x - mean) / std; ``forward`` returns and
    ``inverse`` takes embedding coordinates x.
    """

    def __init__(self, model: VelocityMLP, mean: np.ndarray, std: np.ndarray, meta: dict | None = None):
        import torch

        self.model = model.eval()
        self.mean = torch.as_tensor(np.asarray(mean), dtype=torch.float32)
        self.std = torch.as_tensor(np.asarray(std), dtype=torch.float32)
        self.meta = dict(meta or {})

    @property
    def dim(self) -> int:
        return self.model.dim

    def _run(self, y: torch.Tensor, t0: float, t1: float, steps: int, method: str) -> torch.Tensor:
        import torch

        from fusereg.flow.solver import integrate

        with torch.inference_mode():
            return integrate(self.model, y, t0, t1, steps, method)

    def forward(self, z, ode: ODEConfig = ODEConfig()) -> np.ndarray:
        """Anchor samples z (n, dim) -> embedding points (n, dim)."""
        import torch

        y = self._run(torch.as_tensor(np.asarray(z), dtype=torch.float32), 0.0, 1.0, ode.forward_steps, ode.method)
        return (y * self.std + self.mean).numpy().astype(np.float64)

    def inverse(self, x, ode: ODEConfig = ODEConfig()) -> np.ndarray:
        """Embedding points x (n, dim) -> anchor coordinates (n, dim)."""
        import torch

        y = (torch.as_tensor(np.asarray(x), dtype=torch.float32) - self.mean) / self.std
        return self._run(y, 1.0, 0.0, ode.inverse_steps, ode.method).numpy().astype(np.float64)

    def sample(self, n: int, seed: int = 0, ode: ODEConfig = ODEConfig()) -> np.ndarray:
        """n draws from the learned embedding distribution."""
        import torch

        g = torch.Generator().manual_seed(seed)
        return self.forward(torch.randn(n, self.dim, generator=g), ode)

    # --- persistence ---------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        from safetensors.torch import save_file

        from fusereg.io import atomic_path

        tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()}
        tensors["mean"], tensors["std"] = self.mean.contiguous(), self.std.contiguous()
        header = {"format": FORMAT, "dim": self.dim, "arch": dataclasses.asdict(self.model.arch), **self.meta}
        with atomic_path(path) as tmp:
            save_file(tensors, tmp, metadata={"fusereg": json.dumps(header, sort_keys=True)})
        return Path(path)

    @classmethod
    def load(cls, path: str | Path) -> ShapeFlow:
        from safetensors import SafetensorError, safe_open

        from fusereg.flow.model import VelocityMLP

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such flow file")
        try:
            with safe_open(str(path), framework="pt") as fh:
                raw = (fh.metadata() or {}).get("fusereg")
                tensors = {k: fh.get_tensor(k) for k in fh.keys()}
        except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"{path}: not a readable safetensors file (truncated or corrupt?): {exc}") from None
        if raw is None:
            raise CheckpointError(f"{path}: safetensors file without fusereg metadata; not a fusereg flow")
        try:
            header = json.loads(raw)
        except json.JSONDecodeError:
            raise CheckpointError(f"{path}: fusereg metadata is not valid JSON") from None
        if not isinstance(header, dict) or header.get("format") != FORMAT:
            found = header.get("format") if isinstance(header, dict) else type(header).__name__
            raise CheckpointError(f"{path}: format {found!r}, expected {FORMAT!r}")
        try:
            model = VelocityMLP(int(header["dim"]), ArchConfig(**header["arch"]))
            state = {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
            model.load_state_dict(state, strict=True)
            mean, std = tensors["mean"].numpy(), tensors["std"].numpy()
        except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as exc:
            # ConfigError is a ValueError: a corrupt architecture lands here too.
            raise CheckpointError(f"{path}: corrupt header or weights that do not match it: {exc}") from None
        meta = {k: v for k, v in header.items() if k not in ("format", "dim", "arch")}
        return cls(model, mean, std, meta)

    @classmethod
    def train(
        cls,
        data: np.ndarray,
        arch: ArchConfig = ArchConfig(),
        cfg: TrainConfig = TrainConfig(),
        meta: dict | None = None,
        show_progress: bool = True,
        desc: str = "flow",
        init: ShapeFlow | None = None,
    ) -> ShapeFlow:
        """Standardize ``data`` (n, dim) (``cfg.standardize``) and train a flow onto it.

        ``init``: fine-tune this flow instead of starting afresh; its standardization is kept, so
        the network sees the new data in the coordinates it was trained in.
        """
        from fusereg import __version__
        from fusereg.flow.train import STANDARDIZERS, train_velocity

        data = np.asarray(data, dtype=np.float64)
        if init is not None:
            if data.ndim != 2 or init.dim != data.shape[1]:
                raise ConfigError(f"init flow has dimension {init.dim}; the data has shape {data.shape}")
            mean, std = init.mean.numpy().astype(np.float64), init.std.numpy().astype(np.float64)
            arch = init.model.arch
        else:
            mean, std = STANDARDIZERS[cfg.standardize](data)
        model, stats = train_velocity((data - mean) / std, arch, cfg, show_progress, desc, init.model if init is not None else None)
        info = {"train": dataclasses.asdict(cfg), "stats": stats, "version": __version__, **(meta or {})}
        return cls(model, mean, std, info)
