"""Conditional flow matching with the linear path x_t = (1 - t) x0 + t x1, x0 ~ N(0, I).

The loss regresses the velocity net onto x1 - x0 at (x_t, t). Couplings of x0 with x1 and the
distribution of t are strategies chosen by name; an EMA of the weights is what gets kept.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import torch

from fusereg.errors import ConfigError
from fusereg.flow.config import COUPLINGS, SCHEDULES, ArchConfig, TrainConfig
from fusereg.flow.model import VelocityMLP
from fusereg.progress import progress
from fusereg.tolerances import STD_FLOOR

__all__ = ["TrainConfig", "train_velocity", "STANDARDIZERS", "TIME_SAMPLERS", "COUPLINGS", "SCHEDULES", "resolve_device"]

log = logging.getLogger(__name__)


def _t_uniform(u):
    return u


def _t_cos2(u):
    # Arcsine-like: dense near both ends, where the composed maps start and finish.
    return torch.cos(0.5 * torch.pi * u) ** 2


def _t_logit_normal(u):
    return torch.sigmoid(torch.special.ndtri(u.clamp(1e-6, 1 - 1e-6)))


#: name -> (u ~ U(0, 1) -> t); keys are ``fusereg.flow.config.TIME_SAMPLINGS`` (validated there).
TIME_SAMPLERS = {"uniform": _t_uniform, "cos2": _t_cos2, "logit_normal": _t_logit_normal}


def _assign(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Column index paired with each row by an exact squared-distance assignment."""
    from scipy.optimize import linear_sum_assignment

    cost = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    return linear_sum_assignment(cost)[1]


def ot_pairs(x0: np.ndarray, x1: np.ndarray, chunk: int) -> np.ndarray:
    """Permutation of x1 that pairs it with x0 by optimal transport within chunks of ``chunk``.

    The aim is straighter, non-crossing paths (a flow near the optimal transport map from the
    anchor, which varies stably with the shape). Measured on FAUST 000 -> 047 (pure GFE, 3000
    steps) it did not beat the independent coupling: 0.034-0.037 (chunks 256-1024, 65k pairs
    coupled once) against 0.032, and per-step coupling of chunks of 128 was 5x slower to train;
    hence "independent" is the default.
    """
    order = np.empty(len(x0), dtype=np.int64)
    for s in range(0, len(x0), chunk):
        e = min(s + chunk, len(x0))
        order[s:e] = s + _assign(x0[s:e], x1[s:e])
    return order


#: name -> (data (n, dim) -> (mean (dim,), std (dim,))). "isotropic" shifts per dimension but
#: scales all dimensions alike, so the relative geometry of the embedding is kept. Keys are
#: ``fusereg.flow.config.STANDARDIZATIONS`` (validated there).
STANDARDIZERS = {
    "per_dim": lambda x: (x.mean(axis=0), x.std(axis=0) + STD_FLOOR),
    "isotropic": lambda x: (x.mean(axis=0), np.full(x.shape[1], x.std() + STD_FLOOR)),
    "center": lambda x: (x.mean(axis=0), np.ones(x.shape[1])),
    "none": lambda x: (np.zeros(x.shape[1]), np.ones(x.shape[1])),
}


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device 'cuda' requested but CUDA is not available")
    return torch.device(device)


def _scheduler(opt, cfg: TrainConfig):
    if cfg.schedule == "onecycle":
        return torch.optim.lr_scheduler.OneCycleLR(
            opt, max_lr=cfg.lr, total_steps=cfg.steps, pct_start=max(cfg.warmup, 1e-3), anneal_strategy="cos"
        )
    if cfg.schedule == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.steps)
    return torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0)


def train_velocity(
    data: np.ndarray,
    arch: ArchConfig = ArchConfig(),
    cfg: TrainConfig = TrainConfig(),
    show_progress: bool = True,
    desc: str = "flow",
    init: VelocityMLP | None = None,
) -> tuple[VelocityMLP, dict]:
    """Train v(x, t) carrying N(0, I) to the empirical distribution ``data`` (n, dim), standardized.

    ``init`` starts from another network's weights (same dimension and architecture): a flow of
    a similar shape is most of the way there, so fewer steps at a lower rate fine-tune it.

    Returns the network holding the EMA weights (on the CPU, in eval mode) and a dict of training
    statistics (final loss, seconds).
    """
    data = np.asarray(data, dtype=np.float32)
    if data.ndim != 2 or len(data) < 2 or not np.isfinite(data).all():
        raise ConfigError(f"training data must be a finite (n >= 2, dim) array, got shape {data.shape}")
    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator(device=device).manual_seed(cfg.seed)
    model = VelocityMLP(data.shape[1], arch).to(device)
    if init is not None:
        if init.dim != data.shape[1] or init.arch != arch:
            raise ConfigError(f"init flow has dimension {init.dim} and {init.arch}; this one needs {data.shape[1]} and {arch}")
        model.load_state_dict(init.state_dict())
    ema = VelocityMLP(data.shape[1], arch).to(device)
    ema.load_state_dict(model.state_dict())
    ema.requires_grad_(False)
    # The fused kernel updates every tensor in one pass: a third of the foreach step's time here.
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=device.type in ("cpu", "cuda"))
    sched = _scheduler(opt, cfg)
    pool = torch.as_tensor(data, device=device)
    sample_t = TIME_SAMPLERS[cfg.time_sampling]
    if cfg.coupling == "ot":
        rng = np.random.default_rng(cfg.seed)
        x0_all = rng.standard_normal((cfg.ot_pairs, data.shape[1])).astype(np.float32)
        x1_all = data[rng.integers(0, len(data), cfg.ot_pairs)]
        x1_all = x1_all[ot_pairs(x0_all, x1_all, cfg.ot_chunk)]
        x0_pool, pool = torch.as_tensor(x0_all, device=device), torch.as_tensor(x1_all, device=device)
    params, ema_params = list(model.parameters()), list(ema.parameters())

    t_start = time.perf_counter()
    losses = []
    bar = progress(range(cfg.steps), desc=f"train {desc}", disable=not show_progress)
    for step in bar:
        idx = torch.randint(0, len(pool), (cfg.batch_size,), device=device, generator=gen)
        x1 = pool[idx]
        x0 = x0_pool[idx] if cfg.coupling == "ot" else torch.randn(x1.shape, device=device, generator=gen)
        t = sample_t(torch.rand(cfg.batch_size, device=device, generator=gen))
        xt = x0 + t[:, None] * (x1 - x0)
        loss = torch.mean((model(xt, t) - (x1 - x0)) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        with torch.no_grad():
            if cfg.ema > 0:
                # Warm the average up so early steps do not pin it to the initialization.
                decay = min(cfg.ema, (1 + step) / (10 + step))
                torch._foreach_lerp_(ema_params, params, 1 - decay)
            else:
                torch._foreach_copy_(ema_params, params)
        if step % 100 == 0 or step == cfg.steps - 1:
            losses.append(float(loss.detach()))
            bar.set_postfix(loss=f"{losses[-1]:.4f}", refresh=False)
    seconds = time.perf_counter() - t_start
    ema = ema.cpu().eval()
    return ema, {"final_loss": losses[-1], "train_s": seconds, "device": str(device)}
