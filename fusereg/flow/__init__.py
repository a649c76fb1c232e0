"""Per-shape flows: velocity network, flow-matching training, ODE solvers, saved flows."""

from fusereg.flow.model import ArchConfig, VelocityMLP
from fusereg.flow.shape_flow import ODEConfig, ShapeFlow, train_flow
from fusereg.flow.solver import STEPPERS, integrate
from fusereg.flow.train import COUPLINGS, TIME_SAMPLERS, TrainConfig, train_velocity

__all__ = [
    "ArchConfig",
    "VelocityMLP",
    "ODEConfig",
    "ShapeFlow",
    "train_flow",
    "STEPPERS",
    "integrate",
    "COUPLINGS",
    "TIME_SAMPLERS",
    "TrainConfig",
    "train_velocity",
]
