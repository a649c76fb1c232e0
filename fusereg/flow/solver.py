"""ODE integration of a velocity field, batched over all points at once.

The forward flow carries the Gaussian anchor (t = 0) to the shape (t = 1); the inverse flow is the
same integration on a descending time grid. Methods form a registry of single-step functions.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from fusereg.errors import ConfigError

__all__ = ["integrate", "STEPPERS"]

Velocity = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def _euler(v: Velocity, x, t, h):
    return x + h * v(x, t)


def _midpoint(v: Velocity, x, t, h):
    return x + h * v(x + 0.5 * h * v(x, t), t + 0.5 * h)


def _heun(v: Velocity, x, t, h):
    k1 = v(x, t)
    k2 = v(x + h * k1, t + h)
    return x + 0.5 * h * (k1 + k2)


def _rk4(v: Velocity, x, t, h):
    k1 = v(x, t)
    k2 = v(x + 0.5 * h * k1, t + 0.5 * h)
    k3 = v(x + 0.5 * h * k2, t + 0.5 * h)
    k4 = v(x + h * k3, t + h)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


#: name -> (step function, velocity evaluations per step); keys are ``fusereg.flow.config.ODE_METHODS``.
STEPPERS = {"euler": (_euler, 1), "midpoint": (_midpoint, 2), "heun": (_heun, 2), "rk4": (_rk4, 4)}


def integrate(velocity: Velocity, x: torch.Tensor, t0: float, t1: float, steps: int, method: str = "midpoint") -> torch.Tensor:
    """Integrate dx/dt = velocity(x, t) from t0 to t1 (either direction) in ``steps`` uniform steps."""
    if method not in STEPPERS:
        raise ConfigError(f"ODE method {method!r} unknown; allowed: {sorted(STEPPERS)}")
    if steps < 1:
        raise ConfigError(f"ODE steps must be >= 1, got {steps}")
    step, _ = STEPPERS[method]
    h = (t1 - t0) / steps
    for i in range(steps):
        t = torch.tensor(t0 + i * h, dtype=x.dtype, device=x.device)
        x = step(velocity, x, t, h)
    return x
