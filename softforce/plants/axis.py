"""The axis plant: the tool's z alone, the fast path on CPUs.

The arm's velocity-tracking dynamics along the tool axis were identified from the
MJX plant (`softforce.plants.mjx.identify_axis_arm`) as a mass on a velocity servo:
``m z'' = k (z_sp - z) - c z' - F`` with ``z_sp`` the integral of the (delayed)
commanded velocity, integrated semi-implicitly at the MJX plant's physics rate
(4 substeps of 2 ms per 8 ms control period). Contact layer, sensors, latency and
faults are the shared ones of `softforce.plants.base`.

Examples:
  >>> import jax
  >>> plant = AxisPlant()
  >>> params = plant.default_params()
  >>> state = plant.reset(params, jax.random.key(0))
  >>> state, obs = jax.jit(plant.step)(params, state, 0.001)
  >>> obs.force_n.shape
  ()
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from .base import Plant, PlantParams

__all__ = ["AxisPlant", "AxisPhysics"]


@struct.dataclass
class AxisPhysics:
    """State of the axis arm: tool depth z (m), its rate (m/s), servo set-point (m)."""

    z_m: jax.Array
    v_mps: jax.Array
    z_sp_m: jax.Array


class AxisPlant(Plant):
    """Tool z on an identified velocity servo, with the shared contact layer and sensors."""

    name = "axis"

    def _init_physics(self, params: PlantParams) -> AxisPhysics:
        z0 = jnp.asarray(params.preload_depth_m, dtype=float)
        # Static equilibrium with the preload: the servo holds the sponge's force.
        _, f0, _ = params.contact.step(params.contact.init_state(z0), z0, self.physics_dt_s)
        z_sp = z0 + f0 / params.arm.stiffness_n_per_m
        return AxisPhysics(z_m=z0, v_mps=jnp.zeros_like(z0), z_sp_m=z_sp)

    def _tool_depth(self, params, physics: AxisPhysics):
        return physics.z_m

    def _physics_substep(self, params, physics: AxisPhysics, v_applied_mps, force_n):
        arm = params.arm
        h = self.physics_dt_s
        z_sp = physics.z_sp_m + v_applied_mps * h
        # Semi-implicit Euler, damping implicit: stable for the identified stiff servo.
        acc_ext = (arm.stiffness_n_per_m * (z_sp - physics.z_m) - force_n) / arm.mass_kg
        v = (physics.v_mps + h * acc_ext) / (1.0 + h * arm.damping_ns_per_m / arm.mass_kg)
        z = physics.z_m + h * v
        return AxisPhysics(z_m=z, v_mps=v, z_sp_m=z_sp)
