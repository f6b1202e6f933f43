"""softforce: differentiable simulation and data-driven force control of a UR10 pressing a sponge.

The public API, re-exported from the modules where each concept lives:

* contact laws: `HystereticSponge`, `KelvinVoigt`, `HuntCrossley`, `default_sponge`, `simulate_indentation`
* plants: `AxisPlant`, `MJXPlant` (lazy), `PlantParams`, `SensorParams`, `FaultParams`
* references: `softforce.trajectories`; filters: `softforce.signal`; metrics: `softforce.metrics`
* controllers: `PController`, `PIController`, `FeedforwardPIController`, `ComplianceController`,
  `ActorCriticController` and their parameter pytrees
* the closed loop: `rollout`, `rollout_trials`, `SafetyLimits`
"""

__version__ = "0.1.0"

from . import contact, control, metrics, signal, trajectories
from .contact import HuntCrossley, HystereticSponge, KelvinVoigt, default_sponge, simulate_indentation
from .control import (
    ActorCriticController,
    ActorCriticParams,
    ComplianceController,
    ComplianceParams,
    ControlInput,
    FeedforwardParams,
    FeedforwardPIController,
    PController,
    PIController,
    PIParams,
    PParams,
)
from .errors import SoftforceError, UsageError
from .plants import AxisPlant, Observation, PlantParams, PlantState, describe_status, make_plant
from .rollout import RolloutResult, SafetyLimits, rollout, rollout_trials
from .sensors import FaultParams, SensorParams


def __getattr__(name):
    if name == "MJXPlant":
        from .plants.mjx import MJXPlant

        return MJXPlant
    raise AttributeError(f"module 'softforce' has no attribute {name!r}")


__all__ = [
    "ActorCriticController",
    "ActorCriticParams",
    "AxisPlant",
    "ComplianceController",
    "ComplianceParams",
    "ControlInput",
    "FaultParams",
    "FeedforwardPIController",
    "FeedforwardParams",
    "HuntCrossley",
    "HystereticSponge",
    "KelvinVoigt",
    "MJXPlant",
    "Observation",
    "PController",
    "PIController",
    "PIParams",
    "PParams",
    "PlantParams",
    "PlantState",
    "RolloutResult",
    "SafetyLimits",
    "SensorParams",
    "SoftforceError",
    "UsageError",
    "contact",
    "control",
    "default_sponge",
    "describe_status",
    "make_plant",
    "metrics",
    "rollout",
    "rollout_trials",
    "signal",
    "simulate_indentation",
    "trajectories",
]
