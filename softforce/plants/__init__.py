"""Plants: the simulated cell. `AxisPlant` (tool z alone, fast) and `MJXPlant` (the UR10 in MJX, the reference)."""

from .axis import AxisPhysics, AxisPlant
from .base import (
    CONTROL_DT_S,
    MAX_LATENCY_STEPS,
    STATUS_DIVERGED,
    STATUS_NONFINITE,
    STATUS_OK,
    STATUS_PROTECTIVE_STOP,
    AxisArmParams,
    Observation,
    Plant,
    PlantParams,
    PlantState,
    describe_status,
    validate_params,
)


def make_plant(name: str, **kwargs) -> Plant:
    """A plant by name: ``"axis"`` or ``"mjx"``."""
    from ..errors import UsageError

    if name == "axis":
        return AxisPlant(**kwargs)
    if name == "mjx":
        from .mjx import MJXPlant

        return MJXPlant(**kwargs)
    raise UsageError(f"unknown plant {name!r}; allowed: 'axis', 'mjx'")


__all__ = [
    "AxisArmParams",
    "AxisPhysics",
    "AxisPlant",
    "CONTROL_DT_S",
    "MAX_LATENCY_STEPS",
    "Observation",
    "Plant",
    "PlantParams",
    "PlantState",
    "STATUS_DIVERGED",
    "STATUS_NONFINITE",
    "STATUS_OK",
    "STATUS_PROTECTIVE_STOP",
    "describe_status",
    "make_plant",
    "validate_params",
]
