"""Sensors of the cell: the Optoforce z force and the tool position from forward kinematics.

Both are zeroed at trial start, as the real driver does. The force sensor adds
Gaussian noise and rounds to its resolution (0.1 N), with a straight-through
gradient so closed loops stay differentiable; the position adds noise and
occasional spikes (`SensorParams`: the nominal sensor, on by default, never flagged).

Faults are injected through `FaultParams`, all off by default: force dropouts and
spikes, position spikes (the measured position only; the physics is untouched),
latency jitter, a sponge that slides or is swapped for a stiffer one mid-trial, and
a forced contact loss. Each sample reports which faults acted on it as a bit field
of `FAULT_*` flags (`softforce.plants.Observation.fault`, `softforce.rollout.Trace.fault`,
the ``fault`` column of collected logs); `describe_faults` names them.

Examples:
  >>> describe_faults(FAULT_FORCE_SPIKE | FAULT_CONTACT_LOSS)
  'force spike; contact loss'
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from .errors import check_range, check_whole

__all__ = [
    "SensorParams",
    "FaultParams",
    "FAULT_FORCE_DROPOUT",
    "FAULT_FORCE_SPIKE",
    "FAULT_POSITION_SPIKE",
    "FAULT_LATENCY_JITTER",
    "FAULT_SLIDE",
    "FAULT_SWAP",
    "FAULT_CONTACT_LOSS",
    "FAULT_KINDS",
    "describe_faults",
    "quantize",
    "validate_sensor",
    "validate_faults",
]

FAULT_FORCE_DROPOUT = 1
"""The force reading was lost; the driver repeated the last one."""
FAULT_FORCE_SPIKE = 2
"""A spike was added to the force reading."""
FAULT_POSITION_SPIKE = 4
"""A spike was added to the measured position (not to the tool)."""
FAULT_LATENCY_JITTER = 8
"""The command applied in this period was one sample later than the nominal latency."""
FAULT_SLIDE = 16
"""The sponge has slid from its place (from `FaultParams.slide_step` on)."""
FAULT_SWAP = 32
"""The sponge has been swapped for a stiffer one (from `FaultParams.swap_step` on)."""
FAULT_CONTACT_LOSS = 64
"""The sponge is pulled away from the tool (the forced contact-loss window)."""

FAULT_KINDS = {
    FAULT_FORCE_DROPOUT: "force dropout",
    FAULT_FORCE_SPIKE: "force spike",
    FAULT_POSITION_SPIKE: "position spike",
    FAULT_LATENCY_JITTER: "latency jitter",
    FAULT_SLIDE: "sponge slid",
    FAULT_SWAP: "stiffer sponge",
    FAULT_CONTACT_LOSS: "contact loss",
}
"""Every fault flag and its name, in bit order."""


def describe_faults(bits: int) -> str:
    """Names of the faults in a `FAULT_*` bit field, ``"none"`` for 0.

    Examples:
      >>> describe_faults(FAULT_FORCE_DROPOUT | FAULT_CONTACT_LOSS)
      'force dropout; contact loss'
    """
    bits = int(bits)
    if bits == 0:
        return "none"
    return "; ".join(text for bit, text in FAULT_KINDS.items() if bits & bit)


@struct.dataclass
class SensorParams:
    """Sensor noise model.

    Attributes:
      force_noise_std_n: white noise on the force reading (N).
      force_resolution_n: quantisation step of the force reading (N); 0 disables it.
      position_noise_std_m: white noise on the tool position (m).
      position_spike_prob: probability per sample of a position spike.
      position_spike_m: magnitude of a position spike (m), random sign.
    """

    force_noise_std_n: jax.Array = 0.03
    force_resolution_n: jax.Array = 0.1
    position_noise_std_m: jax.Array = 2e-5
    position_spike_prob: jax.Array = 0.002
    position_spike_m: jax.Array = 5e-4

    @classmethod
    def ideal(cls) -> "SensorParams":
        """Noise-free, unquantised sensors (for gradients and checks)."""
        return cls(0.0, 0.0, 0.0, 0.0, 0.0)


@struct.dataclass
class FaultParams:
    """Faults injected into the simulated cell; all off by default.

    A pytree: vmap a batch of fault configurations like any other plant parameter.

    Attributes:
      force_dropout_prob: probability per sample that the force reading is lost
        (the driver then repeats the last reading).
      force_spike_prob: probability per sample of a force spike.
      force_spike_n: magnitude of a force spike (N), random sign.
      latency_jitter_prob: probability per sample that the command is one sample late.
      slide_step: sample at which the sponge slides along z (-1: never).
      slide_m: how far the sponge top moves at `slide_step` (m, positive: away from the tool).
      swap_step: sample at which the sponge is swapped for a stiffer one (-1: never).
      swap_stiffness_factor: stiffness multiplier of the swapped sponge.
      loss_step: sample at which the sponge is pulled away for `loss_samples` samples (-1: never).
      loss_samples: duration of the forced contact loss (samples).
      loss_m: how far the sponge is pulled away during the loss (m).
      position_spike_prob: probability per sample of a spike on the measured position.
      position_spike_m: magnitude of a position spike (m), random sign; the tool does not move.
    """

    force_dropout_prob: jax.Array = 0.0
    force_spike_prob: jax.Array = 0.0
    force_spike_n: jax.Array = 5.0
    latency_jitter_prob: jax.Array = 0.0
    slide_step: jax.Array = -1
    slide_m: jax.Array = 0.002
    swap_step: jax.Array = -1
    swap_stiffness_factor: jax.Array = 2.0
    loss_step: jax.Array = -1
    loss_samples: jax.Array = 60
    loss_m: jax.Array = 0.02
    position_spike_prob: jax.Array = 0.0
    position_spike_m: jax.Array = 0.002


def quantize(x, resolution):
    """Round `x` to `resolution` with a straight-through gradient (d/dx = 1); resolution 0 is a no-op.

    Args:
      x: value (e.g. a force in N).
      resolution: quantisation step, in the unit of `x` (the force sensor's: 0.1 N).

    Examples:
      >>> import jax
      >>> round(float(quantize(1.234, 0.1)), 6), float(jax.grad(quantize)(1.234, 0.1))
      (1.2, 1.0)
    """
    r = jnp.maximum(resolution, 1e-12)
    rounded = jnp.where(resolution > 0, jnp.round(x / r) * r, x)
    return x + jax.lax.stop_gradient(rounded - x)


def validate_sensor(p: SensorParams, where="SensorParams") -> None:
    check_range(f"{where}.force_noise_std_n", p.force_noise_std_n, 0.0, 10.0)
    check_range(f"{where}.force_resolution_n", p.force_resolution_n, 0.0, 10.0)
    check_range(f"{where}.position_noise_std_m", p.position_noise_std_m, 0.0, 0.01)
    check_range(f"{where}.position_spike_prob", p.position_spike_prob, 0.0, 1.0)
    check_range(f"{where}.position_spike_m", p.position_spike_m, 0.0, 0.1)


def validate_faults(p: FaultParams, where="FaultParams") -> None:
    for name in ["force_dropout_prob", "force_spike_prob", "position_spike_prob", "latency_jitter_prob"]:
        check_range(f"{where}.{name}", getattr(p, name), 0.0, 1.0)
    check_range(f"{where}.force_spike_n", p.force_spike_n, 0.0, 1000.0)
    check_range(f"{where}.position_spike_m", p.position_spike_m, 0.0, 0.1)
    check_range(f"{where}.slide_m", p.slide_m, -0.1, 0.1)
    check_range(f"{where}.loss_m", p.loss_m, 0.0, 0.5)
    check_range(f"{where}.swap_stiffness_factor", p.swap_stiffness_factor, 0.0, 100.0, low_inclusive=False)
    check_range(f"{where}.loss_samples", p.loss_samples, 0, None)
    check_whole(f"{where}.loss_samples", p.loss_samples)
    for name in ["slide_step", "swap_step", "loss_step"]:
        check_range(f"{where}.{name}", getattr(p, name), -1, None)
        check_whole(f"{where}.{name} (sample)", getattr(p, name))
