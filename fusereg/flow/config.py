"""Settings of a flow: network shape, training, integration. Plain data; imports no torch.

The names a setting may take are listed here as tuples (used by validation); the strategies they
name live with the code that runs them (``fusereg.flow.solver.STEPPERS``,
``fusereg.flow.train.TIME_SAMPLERS`` and ``STANDARDIZERS``), whose keys must equal these tuples.
"""

from __future__ import annotations

import dataclasses

from fusereg.errors import ConfigError

__all__ = [
    "COUPLINGS",
    "DEVICES",
    "ODE_METHODS",
    "SCHEDULES",
    "STANDARDIZATIONS",
    "TIME_SAMPLINGS",
    "ArchConfig",
    "ODEConfig",
    "TrainConfig",
]

#: ODEConfig.method: keys of ``fusereg.flow.solver.STEPPERS``, in its order.
ODE_METHODS = ("euler", "midpoint", "heun", "rk4")
#: TrainConfig.time_sampling: keys of ``fusereg.flow.train.TIME_SAMPLERS``, in its order.
TIME_SAMPLINGS = ("uniform", "cos2", "logit_normal")
#: TrainConfig.coupling.
COUPLINGS = ("independent", "ot")
#: TrainConfig.standardize: keys of ``fusereg.flow.train.STANDARDIZERS``, in its order.
STANDARDIZATIONS = ("per_dim", "isotropic", "center", "none")
#: TrainConfig.schedule.
SCHEDULES = ("onecycle", "cosine", "constant")
#: TrainConfig.device.
DEVICES = ("auto", "cpu", "cuda")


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


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Flow-matching training settings.

    Attributes:
        steps: optimizer steps.
        batch_size: (x0, x1) pairs per step.
        lr: peak learning rate (AdamW).
        weight_decay: AdamW weight decay.
        schedule: learning-rate schedule, one of "onecycle", "cosine", "constant".
        warmup: fraction of steps spent rising to ``lr`` (onecycle).
        ema: decay of the exponential moving average of the weights (0 disables).
        time_sampling: distribution of t, one of ``TIME_SAMPLERS``.
        coupling: how x0 meets x1, one of ``COUPLINGS``.
        ot_chunk: assignment size for the "ot" coupling.
        ot_pairs: (x0, x1) pairs coupled once before training by the "ot" coupling; batches are
            drawn from them.
        pool_size: surface samples drawn once per shape, from which batches are taken.
        standardize: affine map of the embedding before training, one of ``STANDARDIZERS``.
        seed: seeds the initialization, the sample pool, the batches and the noise.
        device: "auto" (CUDA when present), "cpu" or "cuda".
    """

    # Chosen by `fusereg bench match --methods fuse` on the 10 FAUST shapes (45 pairs, 2-core CPU,
    # 2026-12-24): 3000 steps of 2048 at 3e-3 gave 0.0234 in 39 s per flow; 2000 of 1024 at 3e-3
    # 0.0246 in 14 s, at 6e-3 0.0238, at 1e-2 0.0232 in 15 s. A flow's time is its samples.
    steps: int = 2000
    batch_size: int = 1024
    lr: float = 1e-2
    weight_decay: float = 1e-4
    schedule: str = "onecycle"
    warmup: float = 0.1
    ema: float = 0.999
    time_sampling: str = "uniform"
    coupling: str = "independent"
    ot_chunk: int = 256
    ot_pairs: int = 65536
    pool_size: int = 200_000
    standardize: str = "isotropic"
    seed: int = 0
    device: str = "auto"

    def __post_init__(self):
        choices = {"standardize": STANDARDIZATIONS, "schedule": SCHEDULES, "time_sampling": TIME_SAMPLINGS, "coupling": COUPLINGS, "device": DEVICES}
        for key, allowed in choices.items():
            if getattr(self, key) not in allowed:
                raise ConfigError(f"train.{key} = {getattr(self, key)!r}; allowed: {', '.join(allowed)}")
        for key in ("steps", "batch_size", "ot_chunk", "ot_pairs", "pool_size"):
            if getattr(self, key) < 1:
                raise ConfigError(f"train.{key} must be >= 1, got {getattr(self, key)}")
        if not 0 <= self.ema < 1:
            raise ConfigError(f"train.ema must lie in [0, 1), got {self.ema}")
        if not 0 <= self.warmup < 1:
            raise ConfigError(f"train.warmup must lie in [0, 1), got {self.warmup}")
        if not self.lr > 0:
            raise ConfigError(f"train.lr must be > 0, got {self.lr}")


@dataclasses.dataclass(frozen=True)
class ODEConfig:
    """Integration of a flow: method (see ``fusereg.flow.solver.STEPPERS``) and steps per direction."""

    method: str = "rk4"
    forward_steps: int = 4
    inverse_steps: int = 4

    def __post_init__(self):
        if self.method not in ODE_METHODS:
            raise ConfigError(f"ode.method = {self.method!r}; allowed: {', '.join(ODE_METHODS)}")
        if self.forward_steps < 1 or self.inverse_steps < 1:
            raise ConfigError("ode.forward_steps and ode.inverse_steps must be >= 1")
