"""The closed loop: a controller driving a plant along a reference, with the arm's safety limits.

`rollout` is pure and jittable; vmap it over gains, references, sponge parameters
and keys. Trials can run back to back on the same sponge (`rollout_trials`), so
its memory carries over as on the real cell.

Health is reported per environment, never by raising inside jit: a NaN or inf
anywhere in the loop (controller output, physics, a reading) sets the plant's
sticky `STATUS_NONFINITE` bit and freezes its physics, so nothing non-finite
reaches the trace; `RolloutResult.first_bad_step` is the sample where it first
appeared. After a vmapped batch, `failures` lists the flagged environments by index.

Examples:
  >>> import jax
  >>> from softforce.plants import AxisPlant
  >>> from softforce.control import PIController, PIParams
  >>> from softforce import trajectories
  >>> plant, ctrl = AxisPlant(), PIController()
  >>> ref = trajectories.study_force_reference("sinusoid", "old")
  >>> out = jax.jit(lambda k: rollout(plant, plant.default_params(), ctrl, PIParams(5e-4, 5e-3), k,
  ...                                  force_ref=ref))(jax.random.key(0))
  >>> out.trace.force_n.shape
  (3300,)
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from .control import ControlInput, Controller
from .plants.base import STATUS_PROTECTIVE_STOP, Plant, PlantParams

__all__ = ["SafetyLimits", "Trace", "RolloutResult", "Failure", "rollout", "rollout_trials", "failures"]


@dataclasses.dataclass(frozen=True)
class SafetyLimits:
    """Limits enforced as on the real arm.

    Attributes:
      max_speed_mps: commanded tool speed is clamped to +-this (m/s).
      max_force_n: a measured force beyond +-this (N, relative to the trial-start zero)
        is a protective stop: the arm halts (zero velocity) for the rest of the trial
        and the trial is flagged.

    Examples:
      >>> limits = SafetyLimits(max_force_n=20.0)
      >>> limits.max_speed_mps, limits.max_force_n  # m/s, N
      (0.05, 20.0)
    """

    max_speed_mps: float = 0.05
    max_force_n: float = 40.0


@struct.dataclass
class Trace:
    """Signals of a rollout, one entry per control sample (index t: what the controller saw at t).

    Attributes:
      force_n: measured force (N).
      force_ref_n: reference force (N).
      z_m: measured position (m).
      z_ref_m: reference position (m).
      v_cmd_mps: commanded velocity after the clamp (m/s); a non-finite command is
        recorded as 0 (the plant flags it and halts).
      force_true_n: true contact force of the simulator (N).
      depth_m: true tool depth below the undeformed sponge top (m).
      surface_m: true depth of the sponge surface (m).
      contact: tool touching the sponge.
      stopped: protective stop active.
      status: plant health bit field (sticky).
      fault: `softforce.sensors.FAULT_*` bits of the faults behind the readings at t
        (force_n, z_m): sensor faults on them and cell faults of the period that produced them.

    The module docstring's example shows a trace.
    """

    force_n: jax.Array
    force_ref_n: jax.Array
    z_m: jax.Array
    z_ref_m: jax.Array
    v_cmd_mps: jax.Array
    force_true_n: jax.Array
    depth_m: jax.Array
    surface_m: jax.Array
    contact: jax.Array
    stopped: jax.Array
    status: jax.Array
    fault: jax.Array


@struct.dataclass
class RolloutResult:
    """Result of `rollout`.

    Attributes:
      trace: the `Trace`.
      plant_state: final `PlantState` (continue a trial, or start the next on the same sponge).
      ctrl_state: final controller state.
      status: plant health bits | STATUS_PROTECTIVE_STOP if the force limit tripped.
      first_bad_step: first sample of a health flag (-1: none).
      stop_step: sample of the protective stop (-1: none).

    The module docstring's example shows one; that of `failures` builds one by hand.
    """

    trace: Trace
    plant_state: object
    ctrl_state: object
    status: jax.Array
    first_bad_step: jax.Array
    stop_step: jax.Array


def _ref_arrays(ref, n):
    if ref is None:
        z = jnp.zeros(n)
        return z, z
    return jnp.asarray(ref.value, float), jnp.asarray(ref.rate, float)


def rollout(
    plant: Plant,
    plant_params: PlantParams,
    controller: Controller,
    ctrl_params,
    key,
    *,
    force_ref=None,
    position_ref=None,
    n_steps: int | None = None,
    safety: SafetyLimits = SafetyLimits(),
    plant_state=None,
    ctrl_state=None,
) -> RolloutResult:
    """Run one trial of the closed loop.

    Args:
      plant: `AxisPlant` or `MJXPlant`.
      plant_params: `PlantParams` (a pytree; vmap it for domain randomisation).
      controller: a `softforce.control` controller.
      ctrl_params: the controller's parameter pytree (e.g. `PIParams`).
      key: PRNG key (plant sensors and controller exploration).
      force_ref: force reference (`trajectories.Reference`, N and N/s), or None.
      position_ref: position reference (m and m/s), or None (compliance controller).
      n_steps: samples (default: the reference's length).
      safety: `SafetyLimits` (static).
      plant_state: continue from this `PlantState` instead of a fresh reset.
      ctrl_state: continue from this controller state instead of a fresh init.

    Returns:
      `RolloutResult`.

    The module docstring's example runs one jitted trial (a tiny one still costs seconds of XLA compile,
    so it is not repeated here).
    """
    refs = [r for r in (force_ref, position_ref) if r is not None]
    if n_steps is None:
        if not refs:
            raise ValueError("rollout needs n_steps or a reference")
        n_steps = int(jnp.shape(refs[0].value)[-1])
    f_ref, _ = _ref_arrays(force_ref, n_steps)
    z_ref, z_ref_rate = _ref_arrays(position_ref, n_steps)
    k_plant, k_ctrl = jax.random.split(key)
    if plant_state is None:
        plant_state = plant.reset(plant_params, k_plant)
    if ctrl_state is None:
        ctrl_state = controller.init(ctrl_params, k_ctrl)

    def body(carry, xs):
        pstate, cstate, force_n, z_m, fault, stopped, stop_step = carry
        fr, zr, zrr = xs
        t = pstate.step
        inp = ControlInput(force_n=force_n, z_m=z_m, force_ref_n=fr, z_ref_m=zr, z_ref_rate_mps=zrr, step=t, active=~stopped)
        cstate, v = controller.step(ctrl_params, cstate, inp)
        v = jnp.clip(v, -safety.max_speed_mps, safety.max_speed_mps)
        v = jnp.where(stopped, 0.0, v)
        pstate, obs = plant.step(plant_params, pstate, v)  # flags a non-finite v
        v = jnp.where(jnp.isfinite(v), v, 0.0)
        trip = (~stopped) & (jnp.abs(obs.force_n) > safety.max_force_n)
        stop_step = jnp.where(trip, t, stop_step)
        rec = Trace(
            force_n=force_n,
            force_ref_n=fr,
            z_m=z_m,
            z_ref_m=zr,
            v_cmd_mps=v,
            force_true_n=obs.force_true_n,
            depth_m=obs.depth_m,
            surface_m=obs.surface_m,
            contact=obs.contact,
            stopped=stopped,
            status=obs.status,
            fault=fault,
        )
        return (pstate, cstate, obs.force_n, obs.z_m, obs.fault, stopped | trip, stop_step), rec

    zero = jnp.zeros(())
    no_fault = jnp.zeros((), jnp.int32)
    init = (plant_state, ctrl_state, zero, zero, no_fault, jnp.zeros((), bool), jnp.full((), -1, jnp.int32))
    (pstate, cstate, _, _, _, stopped, stop_step), trace = jax.lax.scan(body, init, (f_ref, z_ref, z_ref_rate))
    status = pstate.status | jnp.where(stopped, STATUS_PROTECTIVE_STOP, 0).astype(jnp.int32)
    return RolloutResult(
        trace=trace,
        plant_state=pstate,
        ctrl_state=cstate,
        status=status,
        first_bad_step=pstate.first_bad_step,
        stop_step=stop_step,
    )


def rollout_trials(
    plant: Plant,
    plant_params: PlantParams,
    controller: Controller,
    ctrl_params,
    key,
    *,
    force_refs=None,
    position_refs=None,
    safety: SafetyLimits = SafetyLimits(),
) -> RolloutResult:
    """Several trials back to back on the same sponge and the same controller.

    Between trials the sensors are re-zeroed and the controller starts a new trial
    (`Controller.new_trial`: the actor-critic keeps its learnt weights); the sponge's
    memory and the arm's pose carry over.

    Args:
      plant: `AxisPlant` or `MJXPlant`.
      plant_params: `PlantParams`.
      controller: a `softforce.control` controller.
      ctrl_params: the controller's parameter pytree.
      key: PRNG key.
      force_refs: force references (N) with a leading trial axis, value shape (n_trials, T), or None.
      position_refs: position references (m) with a leading trial axis, value shape (n_trials, T), or None.
      safety: `SafetyLimits` (static).

    Returns:
      `RolloutResult` whose trace has shape (n_trials, T); states are the last trial's.
    """
    refs = force_refs if force_refs is not None else position_refs
    n_trials = int(jnp.shape(refs.value)[0])
    keys = jax.random.split(key, n_trials + 1)
    k_plant, k_ctrl = jax.random.split(keys[0])
    pstate = plant.reset(plant_params, k_plant)
    cstate = controller.init(ctrl_params, k_ctrl)

    def one(carry, xs):
        pstate, cstate, first = carry
        k, fref, pref = xs
        kp, kc, kr = jax.random.split(k, 3)
        pstate = jax.lax.cond(first, lambda s: s, lambda s: plant.rezero(plant_params, s, kp), pstate)
        cstate = jax.lax.cond(first, lambda s: s, lambda s: controller.new_trial(ctrl_params, s, kc), cstate)
        out = rollout(
            plant, plant_params, controller, ctrl_params, kr,
            force_ref=fref, position_ref=pref, safety=safety, plant_state=pstate, ctrl_state=cstate,
        )
        return (out.plant_state, out.ctrl_state, jnp.zeros((), bool)), (out.trace, out.status, out.stop_step)

    (pstate, cstate, _), (trace, status, stop_step) = jax.lax.scan(
        one, (pstate, cstate, jnp.ones((), bool)), (keys[1:], force_refs, position_refs)
    )
    return RolloutResult(
        trace=trace,
        plant_state=pstate,
        ctrl_state=cstate,
        status=status,
        first_bad_step=pstate.first_bad_step,
        stop_step=stop_step,
    )


@dataclasses.dataclass(frozen=True)
class Failure:
    """One flagged environment of a batch (see `failures`).

    Attributes:
      index: flat index of the environment in the batch (row-major over the batch axes).
      status: its status bit field (`softforce.plants.describe_status`).
      first_bad_step: sample where a NaN, inf or divergence first appeared (-1: none, e.g. a
        protective stop alone).
      stop_step: sample of the protective stop (-1: none).
      text: one line naming all of it.

    Examples:
      >>> import numpy as np
      >>> r = RolloutResult(trace=None, plant_state=None, ctrl_state=None, status=np.array([0, 4]),
      ...                   first_bad_step=np.array([-1, -1]), stop_step=np.array([-1, 7]))
      >>> f = failures(r)[0]
      >>> f.index, f.status, f.first_bad_step, f.stop_step
      (1, 4, -1, 7)
    """

    index: int
    status: int
    first_bad_step: int
    stop_step: int
    text: str


def failures(result: RolloutResult, *, include_stops: bool = True) -> list[Failure]:
    """The environments of a (vmapped) `RolloutResult` whose status is not ok, by index.

    Call it on the host after the jitted batch.

    Args:
      result: a `RolloutResult`, batched over any number of leading axes (or a single one).
      include_stops: list environments whose only flag is a protective stop (the safety
        limits catching a controller); False lists NaN, inf and divergence only.

    Returns:
      A `Failure` per flagged environment, in index order.

    Examples:
      >>> import numpy as np
      >>> r = RolloutResult(trace=None, plant_state=None, ctrl_state=None, status=np.array([0, 1, 4]),
      ...                   first_bad_step=np.array([-1, 50, -1]), stop_step=np.array([-1, -1, 7]))
      >>> for f in failures(r):
      ...     print(f.text)
      environment 1: non-finite state (NaN or inf) first at sample 50
      environment 2: protective stop (force limit exceeded) at sample 7
    """
    import numpy as np

    from .plants.base import describe_status

    shape = np.shape(result.status)
    status = np.asarray(result.status).reshape(-1)
    first = np.broadcast_to(np.asarray(result.first_bad_step), shape).reshape(-1)
    stop = np.broadcast_to(np.asarray(result.stop_step), shape).reshape(-1)
    out = []
    for i in np.flatnonzero(status != 0):
        s = int(status[i])
        health = s & ~STATUS_PROTECTIVE_STOP
        if not health and not include_stops:
            continue
        parts = []
        if health:
            parts.append(f"{describe_status(health)} first at sample {int(first[i])}")
        if s & STATUS_PROTECTIVE_STOP:
            parts.append(f"{describe_status(STATUS_PROTECTIVE_STOP)} at sample {int(stop[i])}")
        out.append(Failure(int(i), s, int(first[i]), int(stop[i]), f"environment {int(i)}: " + "; ".join(parts)))
    return out
