"""The closed loop: a controller driving a plant along a reference, with the arm's safety limits.

`rollout` is pure and jittable; vmap it over gains, references, sponge parameters
and keys. Trials can run back to back on the same sponge (`rollout_trials`), so
its memory carries over as on the real cell.

Health is reported per environment, never by raising inside jit: a NaN or inf
anywhere in the loop (controller output, physics, a reading) sets the plant's
sticky `STATUS_NONFINITE` bit and freezes its physics, so nothing non-finite
reaches the trace; `RolloutResult.first_bad_step` is the sample where it first
appeared. After a vmapped batch, `failures` lists the flagged environments by index.

Implausible input is refused before anything runs: every entry point checks the plant's and the
controller's parameters (`Plant.validate`, `Controller.check`), the `SafetyLimits` and ``n_steps``
when they are concrete, and raises `softforce.errors.UsageError` naming the field and its range (a
negative stiffness, a latency of 100 samples, a negative gain, a negative speed limit). Values traced
by the caller's ``jit`` or ``vmap`` (gains swept as an argument, say) are the caller's to check.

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

import contextlib
import dataclasses
import functools

import jax
import jax.numpy as jnp
from flax import struct

from .control import ControlInput, Controller
from .errors import UsageError, check_range
from .plants.base import STATUS_PROTECTIVE_STOP, Plant, PlantParams
from .timing import CONTROL_DT_S
from .trajectories import Reference

__all__ = ["SafetyLimits", "Trace", "RolloutResult", "Failure", "rollout", "rollout_batch", "batch_axes", "rollout_trials",
           "rollout_trials_batch", "failures", "as_reference"]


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


def as_reference(ref, *, name: str = "force_ref", ndims=(1,), dt_s: float = CONTROL_DT_S):
    """A reference: a `softforce.trajectories.Reference` as it is, or a plain array of its samples.

    The references of `rollout` and the batched and multi-trial loops may be given as arrays
    (N for a force, m for a position): the rate (N/s, m/s) is then their finite difference
    (``jnp.gradient``, central inside, one-sided at the ends).

    Args:
      ref: a `Reference`, an array-like of samples, or None.
      name: the argument's name, for the message.
      ndims: the numbers of dimensions allowed (1: ``(T,)``; 2: also ``(B, T)``; ...).
      dt_s: the sample period (s), for the rate.

    Raises:
      UsageError: not a reference nor numbers, or an array of another shape: one line naming
        `name`, its shape and the shapes allowed.

    Examples:
      >>> r = as_reference([0.0, 1.0, 2.0], dt_s=0.5)   # N, every 0.5 s
      >>> r.value.tolist(), r.rate.tolist()              # N, N/s
      ([0.0, 1.0, 2.0], [2.0, 2.0, 2.0])
      >>> as_reference([[0.0, 1.0]])
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: force_ref as an array must have shape (T,) (samples, at least 2), got shape (1, 2)
    """
    if ref is None or isinstance(ref, Reference) or (hasattr(ref, "value") and hasattr(ref, "rate")):
        return ref
    labels = {2: "(n_trials, T)", 3: "(B, n_trials, T)"} if name.endswith("refs") else {1: "(T,)", 2: "(B, T)"}
    shapes = " or ".join(labels.get(n, f"{n}-D") for n in ndims)
    try:
        value = jnp.asarray(ref, dtype=float)
    except (TypeError, ValueError):
        raise UsageError(f"{name} must be a softforce.trajectories.Reference or an array of samples of shape {shapes} "
                         f"(got {type(ref).__name__})") from None
    if value.ndim not in ndims or value.shape[-1] < 2:
        raise UsageError(f"{name} as an array must have shape {shapes} (samples, at least 2), got shape {value.shape}")
    return Reference(value=value, rate=jnp.gradient(value, dt_s, axis=-1))


def _ref_arrays(ref, n):
    """(value, rate) of a reference cut to its first n samples; zeros without one."""
    if ref is None:
        z = jnp.zeros(n)
        return z, z
    value, rate = jnp.asarray(ref.value, float), jnp.asarray(ref.rate, float)
    if value.shape[-1] < n:
        raise UsageError(f"the reference has {value.shape[-1]} samples, fewer than n_steps={n}")
    return value[..., :n], rate[..., :n]


def _lift(fn, axes):
    """`fn` itself for one environment (axes None), else `jax.vmap(fn, in_axes=axes)`."""
    return fn if axes is None else jax.vmap(fn, in_axes=axes)


def _split(n):
    return lambda k: tuple(jax.random.split(k, n))


def _loop(plant, plant_params, controller, ctrl_params, key, xs, safety, plant_state, ctrl_state, axes):
    """One trial. axes None: one environment, xs leaves (T,). Otherwise axes = (plant_params axes,
    ctrl_params axes, xs axes): key (B,), xs leaves (T,) shared or (T, B), and the vmap is applied to
    one sample of the loop inside the time scan."""
    pp_ax, cp_ax, xs_ax = (None, None, None) if axes is None else axes
    bat = (lambda *a: None) if axes is None else (lambda *a: a)
    k_plant, k_ctrl = _lift(_split(2), bat(0))(key)
    if plant_state is None:
        plant_state = _lift(plant.reset, bat(pp_ax, 0))(plant_params, k_plant)
    if ctrl_state is None:
        ctrl_state = _lift(controller.init, bat(cp_ax, 0))(ctrl_params, k_ctrl)

    def sample(pp, cp, carry, x):
        pstate, cstate, force_n, z_m, fault, stopped, stop_step = carry
        fr, zr, zrr = x
        t = pstate.step
        inp = ControlInput(force_n=force_n, z_m=z_m, force_ref_n=fr, z_ref_m=zr, z_ref_rate_mps=zrr, step=t, active=~stopped)
        cstate, v = controller.step(cp, cstate, inp)
        v = jnp.clip(v, -safety.max_speed_mps, safety.max_speed_mps)
        v = jnp.where(stopped, 0.0, v)
        pstate, obs = plant.step(pp, pstate, v)  # flags a non-finite v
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

    def start(pstate, cstate):
        zero = jnp.zeros(())
        return (pstate, cstate, zero, zero, jnp.zeros((), jnp.int32), jnp.zeros((), bool), jnp.full((), -1, jnp.int32))

    one_sample = _lift(sample, bat(pp_ax, cp_ax, 0, xs_ax))
    init = _lift(start, bat(0, 0))(plant_state, ctrl_state)
    (pstate, cstate, _, _, _, stopped, stop_step), trace = jax.lax.scan(
        lambda c, x: one_sample(plant_params, ctrl_params, c, x), init, xs)
    if axes is not None:
        trace = jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, 0, 1), trace)  # (T, B) -> (B, T)
    status = pstate.status | jnp.where(stopped, STATUS_PROTECTIVE_STOP, 0).astype(jnp.int32)
    return RolloutResult(
        trace=trace,
        plant_state=pstate,
        ctrl_state=cstate,
        status=status,
        first_bad_step=pstate.first_bad_step,
        stop_step=stop_step,
    )


def _n_steps(refs, n_steps, axis=-1):
    if n_steps is None:
        if not refs:
            raise UsageError("a rollout needs n_steps or a reference (force_ref or position_ref)")
        n_steps = int(jnp.shape(refs[0].value)[axis])
    if isinstance(n_steps, bool) or int(n_steps) != n_steps or n_steps < 1:
        raise UsageError(f"n_steps must be a whole number of samples >= 1 (got {n_steps!r})")
    return int(n_steps)


def _check_inputs(plant, plant_params, controller, ctrl_params, safety) -> None:
    """The plant's and the controller's parameters and the safety limits, checked before tracing (`UsageError`).

    Traced values (a parameter the caller's jit or vmap passes in) are skipped; the concrete ones, such as a
    `PlantParams` built outside the jitted function, are checked once, when the rollout is traced.
    """
    if not isinstance(plant, Plant):
        raise UsageError(f"plant must be a softforce plant (AxisPlant, MJXPlant; got {type(plant).__name__})")
    if not isinstance(controller, Controller):
        raise UsageError(f"controller must be a softforce controller (got {type(controller).__name__})")
    plant.validate(plant_params)
    controller.check(ctrl_params)
    if not isinstance(safety, SafetyLimits):
        raise UsageError(f"safety must be a SafetyLimits (got {type(safety).__name__})")
    check_range("SafetyLimits.max_speed_mps", safety.max_speed_mps, 0.0, None, low_inclusive=False)
    check_range("SafetyLimits.max_force_n", safety.max_force_n, 0.0, None, low_inclusive=False)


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
      force_ref: force reference (`trajectories.Reference`, N and N/s; or an array of forces
        in N, shape (T,): see `as_reference`), or None.
      position_ref: position reference (m and m/s; or an array of positions in m), or None
        (compliance controller).
      n_steps: samples (default: the reference's length; fewer runs the reference's first n_steps).
      safety: `SafetyLimits` (static).
      plant_state: continue from this `PlantState` instead of a fresh reset.
      ctrl_state: continue from this controller state instead of a fresh init.

    Returns:
      `RolloutResult`.

    The module docstring's example runs one jitted trial (a tiny one still costs seconds of XLA compile,
    so it is not repeated here). For large batches on the MJX plant, `rollout_batch` gives the same
    result as a `jax.vmap` of this function and traces several times faster.
    """
    _check_inputs(plant, plant_params, controller, ctrl_params, safety)
    force_ref = as_reference(force_ref, name="force_ref", dt_s=plant.dt_s)
    position_ref = as_reference(position_ref, name="position_ref", dt_s=plant.dt_s)
    n_steps = _n_steps([r for r in (force_ref, position_ref) if r is not None], n_steps)
    f_ref, _ = _ref_arrays(force_ref, n_steps)
    xs = (f_ref, *_ref_arrays(position_ref, n_steps))
    return _loop(plant, plant_params, controller, ctrl_params, key, xs, safety, plant_state, ctrl_state, None)


def _batched_xs(refs, n_steps, batch):
    """Scan inputs of a batch: each reference shared (T,) or per environment (B, T) -> (T, B), with its vmap axis."""
    xs, axes = [], []
    for i, ref in enumerate(refs):
        arrs = _ref_arrays(ref, n_steps)[: 1 if i == 0 else 2]
        for a in arrs:
            per_env = a.ndim == 2
            if per_env and a.shape[0] != batch:
                raise UsageError(f"a per-environment reference has {a.shape[0]} rows for {batch} keys")
            xs.append(jnp.swapaxes(a, 0, 1) if per_env else a)
            axes.append(0 if per_env else None)
    return tuple(xs), tuple(axes)


def batch_axes(params, *batched: str):
    """`in_axes` of a parameter dataclass for `rollout_batch`: 0 on the named fields, None elsewhere.

    Args:
      params: a parameter pytree dataclass (e.g. `softforce.control.PIParams`).
      *batched: names of its fields that carry a leading batch axis.

    Examples:
      >>> from softforce.control import PIParams
      >>> batch_axes(PIParams(1e-3, 1e-2), "kp_mps_per_n")
      PIParams(kp_mps_per_n=0, ki_mps_per_ns=None)
    """
    names = {f.name for f in dataclasses.fields(params)}
    unknown = sorted(set(batched) - names)
    if unknown:
        raise UsageError(f"{type(params).__name__} has no field {unknown[0]!r}; its fields are {sorted(names)}")
    none = jax.tree_util.tree_map(lambda _: None, params)
    return dataclasses.replace(none, **{n: 0 for n in batched})


def rollout_batch(
    plant: Plant,
    plant_params: PlantParams,
    controller: Controller,
    ctrl_params,
    keys,
    *,
    in_axes=(None, None),
    force_ref=None,
    position_ref=None,
    n_steps: int | None = None,
    safety: SafetyLimits = SafetyLimits(),
    plant_state=None,
    ctrl_state=None,
) -> RolloutResult:
    """A batch of trials, equal to ``jax.vmap(rollout)`` over `keys` and the batched arguments.

    The vmap is applied to one sample of the loop inside the time scan, not to the scan, so JAX
    traces and batches the plant step once; for the MJX plant this cuts tracing several times
    against a vmapped `rollout` (no fixed-point search over the scan's carry).

    Args:
      plant: `AxisPlant` or `MJXPlant`.
      plant_params: `PlantParams`, shared or with a leading batch axis (see `in_axes`).
      controller: a `softforce.control` controller.
      ctrl_params: the controller's parameter pytree, shared or batched (see `in_axes`).
      keys: PRNG keys, shape (B,): one environment each.
      in_axes: vmap axes (0 or None, or a pytree prefix of them) of `plant_params` and `ctrl_params`.
      force_ref: a force `Reference` (N) shared by the batch (value shape (T,)) or one per
        environment (value shape (B, T)), or such an array of forces (`as_reference`), or None.
      position_ref: a position `Reference` (m), shared or per environment as `force_ref`, or None.
      n_steps: samples (default: the references' length).
      safety: `SafetyLimits` (static).
      plant_state: batched `PlantState` (leading axis B) to continue from, or None.
      ctrl_state: batched controller state to continue from, or None.

    Returns:
      `RolloutResult` with a leading batch axis B (traces (B, T)).

    Examples:
      >>> import jax, jax.numpy as jnp
      >>> from softforce.plants import AxisPlant
      >>> from softforce.control import PIController, PIParams
      >>> from softforce import trajectories
      >>> plant, ref = AxisPlant(), trajectories.study_force_reference("step", "old")
      >>> gains = PIParams(jnp.array([2e-4, 5e-4]), jnp.array([1e-3, 1e-3]))
      >>> out = jax.jit(lambda k: rollout_batch(plant, plant.default_params(), PIController(), gains, k,
      ...                                       in_axes=(None, 0), force_ref=ref, n_steps=50))(
      ...     jax.random.split(jax.random.key(0), 2))
      >>> out.trace.force_n.shape, out.status.shape
      ((2, 50), (2,))
    """
    _check_inputs(plant, plant_params, controller, ctrl_params, safety)
    batch = int(jnp.shape(keys)[0])
    force_ref = as_reference(force_ref, name="force_ref", ndims=(1, 2), dt_s=plant.dt_s)
    position_ref = as_reference(position_ref, name="position_ref", ndims=(1, 2), dt_s=plant.dt_s)
    refs = [r for r in (force_ref, position_ref) if r is not None]
    n_steps = _n_steps(refs, n_steps)
    xs, xs_ax = _batched_xs((force_ref, position_ref), n_steps, batch)
    with _batch_sizes(batch):
        return _loop(plant, plant_params, controller, ctrl_params, keys, xs, safety, plant_state, ctrl_state,
                     (in_axes[0], in_axes[1], xs_ax))


@contextlib.contextmanager
def _batch_sizes(batch: int):
    """JAX's vmap error on batched arguments of another size than the keys', as a `UsageError` naming the fix."""
    try:
        yield
    except ValueError as e:
        if "inconsistent sizes" not in str(e):
            raise
        raise UsageError(f"the batch has {batch} environments (keys has shape ({batch},)), but a batched argument has "
                         f"another size: give every leaf that in_axes batches a leading axis of {batch}, or share it "
                         f"(in_axes None). JAX: {' '.join(str(e).split())}") from None


def _trials(plant, plant_params, controller, ctrl_params, key, force_refs, position_refs, safety, in_axes, rest_steps=0):
    _check_inputs(plant, plant_params, controller, ctrl_params, safety)
    if force_refs is None and position_refs is None:
        raise UsageError("rollout_trials needs force_refs or position_refs (one reference per trial)")
    batched = in_axes is not None
    ndims = (2, 3) if batched else (2,)
    force_refs = as_reference(force_refs, name="force_refs", ndims=ndims, dt_s=plant.dt_s)
    position_refs = as_reference(position_refs, name="position_refs", ndims=ndims, dt_s=plant.dt_s)
    refs = force_refs if force_refs is not None else position_refs
    n_trials = int(jnp.shape(refs.value)[1 if batched and refs.value.ndim == 3 else 0])
    pp_ax, cp_ax = (None, None) if not batched else in_axes
    bat = (lambda *a: None) if not batched else (lambda *a: a)
    keys = _lift(lambda k: jax.random.split(k, n_trials + 1), bat(0))(key)
    if batched:
        keys = jnp.swapaxes(keys, 0, 1)  # (n_trials + 1, B)
    k_plant, k_ctrl = _lift(_split(2), bat(0))(keys[0])
    pstate = _lift(plant.reset, bat(pp_ax, 0))(plant_params, k_plant)
    cstate = _lift(controller.init, bat(cp_ax, 0))(ctrl_params, k_ctrl)

    def trial_major(ref):
        if ref is None or not batched or ref.value.ndim == 2:
            return ref
        return jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, 0, 1), ref)  # (B, n, T) -> (n, B, T)

    def one(carry, xs):
        pstate, cstate, first = carry
        k, fref, pref = xs
        kp, kc, kr = _lift(_split(3), bat(0))(k)
        next_trial = _lift(functools.partial(plant.new_trial, rest_steps=rest_steps), bat(pp_ax, 0, 0))
        new_trial = _lift(controller.new_trial, bat(cp_ax, 0, 0))
        pstate = jax.lax.cond(first, lambda s: s, lambda s: next_trial(plant_params, s, kp), pstate)
        cstate = jax.lax.cond(first, lambda s: s, lambda s: new_trial(ctrl_params, s, kc), cstate)
        refs = [r for r in (fref, pref) if r is not None]
        n_steps = _n_steps(refs, None)
        if batched:
            xs_t, xs_ax = _batched_xs((fref, pref), n_steps, int(jnp.shape(kr)[0]))
            axes = (pp_ax, cp_ax, xs_ax)
        else:
            xs_t, axes = (_ref_arrays(fref, n_steps)[0], *_ref_arrays(pref, n_steps)), None
        out = _loop(plant, plant_params, controller, ctrl_params, kr, xs_t, safety, pstate, cstate, axes)
        return (out.plant_state, out.ctrl_state, jnp.zeros((), bool)), (out.trace, out.status, out.stop_step)

    (pstate, cstate, _), (trace, status, stop_step) = jax.lax.scan(
        one, (pstate, cstate, jnp.ones((), bool)), (keys[1:], trial_major(force_refs), trial_major(position_refs))
    )
    if batched:  # trial-major (n, B, ...) -> (B, n, ...)
        trace, status, stop_step = jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, 0, 1), (trace, status, stop_step))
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
    rest_s: float = 0.0,
) -> RolloutResult:
    """Several trials on the same sponge and the same controller, as the study ran them.

    Each trial after the first starts as on the real cell (`Plant.new_trial`): the tool back at
    the preload, the sensors re-zeroed there, the sponge's memory carried over (after `rest_s`
    of rest at the preload); the controller starts a new trial (`Controller.new_trial`: the
    actor-critic keeps its learnt weights and its schedules).

    Args:
      plant: `AxisPlant` or `MJXPlant`.
      plant_params: `PlantParams`.
      controller: a `softforce.control` controller.
      ctrl_params: the controller's parameter pytree.
      key: PRNG key.
      force_refs: force references (N) with a leading trial axis, value shape (n_trials, T), or None.
      position_refs: position references (m) with a leading trial axis, value shape (n_trials, T), or None.
      safety: `SafetyLimits` (static).
      rest_s: rest between trials (s), the tool held at the preload (static; rounded to control periods).

    Returns:
      `RolloutResult` whose trace has shape (n_trials, T); states are the last trial's.
    """
    return _trials(plant, plant_params, controller, ctrl_params, key, force_refs, position_refs, safety, None,
                   _rest_steps(rest_s))


def rollout_trials_batch(
    plant: Plant,
    plant_params: PlantParams,
    controller: Controller,
    ctrl_params,
    keys,
    *,
    in_axes=(None, None),
    force_refs=None,
    position_refs=None,
    safety: SafetyLimits = SafetyLimits(),
    rest_s: float = 0.0,
) -> RolloutResult:
    """A batch of multi-trial runs, equal to ``jax.vmap(rollout_trials)`` (see `rollout_batch`).

    Args:
      plant: `AxisPlant` or `MJXPlant`.
      plant_params: `PlantParams`, shared or batched (see `in_axes`).
      controller: a `softforce.control` controller.
      ctrl_params: the controller's parameter pytree, shared or batched (see `in_axes`).
      keys: PRNG keys, shape (B,).
      in_axes: vmap axes of `plant_params` and `ctrl_params`, as in `rollout_batch`.
      force_refs: force references (N) with a trial axis, shared (value shape (n_trials, T)) or one
        sequence per environment ((B, n_trials, T)), or None.
      position_refs: position references (m), shaped as `force_refs`, or None.
      safety: `SafetyLimits` (static).
      rest_s: rest between trials (s), as in `rollout_trials`.

    Returns:
      `RolloutResult` with traces (B, n_trials, T), status and stop_step (B, n_trials), states (B, ...).
    """
    with _batch_sizes(int(jnp.shape(keys)[0])):
        return _trials(plant, plant_params, controller, ctrl_params, keys, force_refs, position_refs, safety,
                       tuple(in_axes), _rest_steps(rest_s))


def _rest_steps(rest_s: float) -> int:
    check_range("rest_s", rest_s, 0.0, 3600.0)
    return int(round(float(rest_s) / CONTROL_DT_S))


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
