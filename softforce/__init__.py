"""softforce: differentiable simulation and data-driven force control of a UR10 pressing a sponge.

The public API, re-exported from the modules where each concept lives:

* contact laws: `HystereticSponge`, `KelvinVoigt`, `HuntCrossley`, `default_sponge`, `simulate_indentation`
* plants: `AxisPlant`, `MJXPlant` (lazy), `PlantParams`, `SensorParams`, `FaultParams`
* references: `softforce.trajectories`; filters: `softforce.signal`; metrics: `softforce.metrics`
* controllers: `PController`, `PIController`, `FeedforwardPIController`, `ComplianceController`,
  `ActorCriticController` and their parameter pytrees
* the closed loop: `rollout`, `rollout_trials`, their batch-inside forms `rollout_batch`,
  `rollout_trials_batch` (with `batch_axes`), `SafetyLimits`
* the real-time loop: `OnlineController`, `save_controller`, `load_controller` (`softforce.online`);
  robots `SimulatedRobot`, `RTDERobot` (`softforce.robot`)
* compiling: `enable_compilation_cache` (JAX's persistent cache in the command line's per-user folder, for
  scripts), `compile_stats` (this process's compiles and their seconds); docs/howto/fast-reruns.md

Imported before JAX, softforce keeps XLA's C++ log to fatal errors; imported, it lowers JAX's threefry
hash on the CPU unrolled, as on other backends (same bits, faster programs; `softforce._startup`).
"""

from . import _startup

_startup.configure()  # before anything imports JAX: XLA reads its log level once

from ._version import __version__

from ._cache import CompileStats, compile_stats, enable_compilation_cache

from . import contact, control, metrics, online, robot, signal, trajectories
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
from .online import OnlineController, load_controller, save_controller
from .plants import AxisPlant, Observation, PlantParams, PlantState, describe_status, make_plant
from .robot import RTDERobot, SimulatedRobot
from .rollout import RolloutResult, SafetyLimits, batch_axes, rollout, rollout_batch, rollout_trials, rollout_trials_batch
from .sensors import FaultParams, SensorParams

_startup.unrolled_threefry()  # same bits, faster CPU programs


def __getattr__(name):
    if name == "MJXPlant":
        from .plants.mjx import MJXPlant

        return MJXPlant
    raise AttributeError(f"module 'softforce' has no attribute {name!r}")


__all__ = [
    "ActorCriticController",
    "ActorCriticParams",
    "AxisPlant",
    "CompileStats",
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
    "OnlineController",
    "PController",
    "PIController",
    "PIParams",
    "PParams",
    "PlantParams",
    "PlantState",
    "RTDERobot",
    "RolloutResult",
    "SafetyLimits",
    "SensorParams",
    "SimulatedRobot",
    "SoftforceError",
    "UsageError",
    "contact",
    "control",
    "default_sponge",
    "describe_status",
    "load_controller",
    "make_plant",
    "metrics",
    "online",
    "robot",
    "rollout",
    "rollout_batch",
    "rollout_trials",
    "rollout_trials_batch",
    "batch_axes",
    "compile_stats",
    "enable_compilation_cache",
    "save_controller",
    "signal",
    "simulate_indentation",
    "trajectories",
]
