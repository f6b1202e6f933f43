"""What every plant shares: parameters, state, observation, sensors, latency, faults and health flags.

A plant is a plain Python object (static under jit) with pure methods

* ``default_params() -> PlantParams``
* ``reset(params, key, contact_state=None) -> PlantState`` (tool at the preload depth, sensors zeroed)
* ``new_trial(params, state, key, rest_steps) -> PlantState`` (the next trial on the same sponge, as on the
  real cell: the tool back at the preload, sensors re-zeroed, the sponge's memory carried over)
* ``step(params, state, v_cmd_mps) -> (PlantState, Observation)`` (one 125 Hz control period)

Subclasses supply the arm's physics (`_init_physics`, `_tool_depth`, `_physics_substep`).
The caller decides what to jit and vmap: ``jax.vmap(plant.step, in_axes=(p_axes, 0, 0))``.

One-axis convention (tool frame, tool pointing down): ``z`` is along the tool axis,
positive into the sponge; forces are compressive-positive; ``v_cmd_mps`` positive presses.
"""

from __future__ import annotations

import abc

import jax
import jax.numpy as jnp
from flax import struct

from .. import contact as contact_lib
from ..errors import UsageError, check_range, check_whole
from ..sensors import (
    FAULT_CONTACT_LOSS,
    FAULT_FORCE_DROPOUT,
    FAULT_FORCE_SPIKE,
    FAULT_LATENCY_JITTER,
    FAULT_POSITION_SPIKE,
    FAULT_SLIDE,
    FAULT_SWAP,
    FaultParams,
    SensorParams,
    quantize,
    validate_faults,
    validate_sensor,
)

__all__ = [
    "CONTROL_DT_S",
    "MAX_LATENCY_STEPS",
    "STATUS_OK",
    "STATUS_NONFINITE",
    "STATUS_DIVERGED",
    "STATUS_PROTECTIVE_STOP",
    "Observation",
    "PlantParams",
    "PlantState",
    "Plant",
    "describe_status",
]

from ..timing import CONTROL_DT_S  # noqa: E402 (re-exported)
MAX_LATENCY_STEPS = 8

STATUS_OK = 0
STATUS_NONFINITE = 1
STATUS_DIVERGED = 2
STATUS_PROTECTIVE_STOP = 4

_STATUS_TEXT = {
    STATUS_NONFINITE: "non-finite state (NaN or inf)",
    STATUS_DIVERGED: "diverged (tool further than 0.2 m from the sponge or force above 10 kN)",
    STATUS_PROTECTIVE_STOP: "protective stop (force limit exceeded)",
}

DIVERGED_DEPTH_M = 0.2
DIVERGED_FORCE_N = 1.0e4
CONTACT_FORCE_THRESHOLD_N = 0.05
# Position-spike faults draw from a stream folded off the state's key, so adding them left
# every other random stream (sensor noise, force faults, jitter) bitwise as it was.
_POSITION_FAULT_STREAM = 0x5F


def describe_status(status: int) -> str:
    """Human-readable text of a status bit field.

    Examples:
      >>> describe_status(0)
      'ok'
      >>> describe_status(4)
      'protective stop (force limit exceeded)'
    """
    status = int(status)
    if status == 0:
        return "ok"
    return "; ".join(text for bit, text in _STATUS_TEXT.items() if status & bit)


@struct.dataclass
class AxisArmParams:
    """The arm's velocity-tracking dynamics along the tool axis (identified from the MJX plant).

    m z'' = k (z_sp - z) - c z' - F, with z_sp the integral of the commanded velocity.

    Attributes:
      mass_kg: effective mass along z (kg).
      stiffness_n_per_m: servo stiffness along z (N/m).
      damping_ns_per_m: servo damping along z (N s/m).
    """

    # Identified from the MJX plant by `softforce.plants.mjx.identify_axis_arm` (docs/plants.md).
    mass_kg: jax.Array = 6.76
    stiffness_n_per_m: jax.Array = 3.43e4
    damping_ns_per_m: jax.Array = 829.0


@struct.dataclass
class PlantParams:
    """Physical parameters of a cell; a pytree, so a batch of cells vmaps.

    Attributes:
      contact: the contact law (default: `softforce.contact.default_sponge()`).
      sensor: sensor noise (`SensorParams`).
      faults: injected faults (`FaultParams`, all off by default).
      arm: the axis plant's arm dynamics (`AxisArmParams`; the MJX plant uses its MuJoCo model instead).
      latency_steps: command latency in control samples, in [0, 7].
      preload_depth_m: tool depth at trial start, the sponge relaxed there (m).
    """

    contact: contact_lib.HystereticSponge = struct.field(default_factory=contact_lib.default_sponge)
    sensor: SensorParams = struct.field(default_factory=SensorParams)
    faults: FaultParams = struct.field(default_factory=FaultParams)
    arm: AxisArmParams = struct.field(default_factory=AxisArmParams)
    latency_steps: jax.Array = 2
    preload_depth_m: jax.Array = 0.006


def validate_params(p: PlantParams) -> None:
    """Check plant parameters before jit; raises `UsageError` naming the field and allowed range."""
    if not isinstance(p, PlantParams):
        raise UsageError(f"plant parameters must be a PlantParams (got {type(p).__name__})")
    contact_lib.validate_law(p.contact, "PlantParams.contact")
    validate_sensor(p.sensor, "PlantParams.sensor")
    validate_faults(p.faults, "PlantParams.faults")
    check_range("PlantParams.arm.mass_kg", p.arm.mass_kg, 0.0, None, low_inclusive=False)
    check_range("PlantParams.arm.stiffness_n_per_m", p.arm.stiffness_n_per_m, 0.0, None, low_inclusive=False)
    check_range("PlantParams.arm.damping_ns_per_m", p.arm.damping_ns_per_m, 0.0, None)
    check_range("PlantParams.latency_steps", p.latency_steps, 0, MAX_LATENCY_STEPS - 1)
    check_whole("PlantParams.latency_steps (samples)", p.latency_steps)
    check_range("PlantParams.preload_depth_m", p.preload_depth_m, 0.0, 0.05)


@struct.dataclass
class Observation:
    """What one control period returns.

    Attributes:
      force_n: measured force (N), zeroed at trial start, compressive positive.
      z_m: measured tool position (m), zeroed at trial start, positive into the sponge.
      force_true_n: true contact force (N), not zeroed.
      depth_m: true tool depth below the undeformed sponge top (m).
      surface_m: depth of the sponge top (m).
      contact: True while the tool touches the sponge.
      status: health bit field (`STATUS_*`), sticky.
      fault: `softforce.sensors.FAULT_*` bits of the faults that acted on this period and its
        readings (0: none); not sticky.
    """

    force_n: jax.Array
    z_m: jax.Array
    force_true_n: jax.Array
    depth_m: jax.Array
    surface_m: jax.Array
    contact: jax.Array
    status: jax.Array
    fault: jax.Array


@struct.dataclass
class PlantState:
    """State of a plant; the physics part is plant-specific.

    Attributes:
      physics: the arm's state (axis: `AxisPhysics`; MJX: `mjx.Data` and servo state).
      contact: state of the contact law.
      cmd_buffer: ring buffer of commanded velocities (m/s) for the latency.
      force_zero_n: force offset taken at trial start (N).
      z_zero_m: position offset taken at trial start (m).
      last_force_n: the last force reading (N), repeated on a dropout.
      step: control sample index within the trial.
      key: PRNG key of the sensor noise and faults.
      status: sticky health bit field; once non-zero the physics freezes.
      first_bad_step: control sample at which a health flag first rose (-1: never).
    """

    physics: object
    contact: dict
    cmd_buffer: jax.Array
    force_zero_n: jax.Array
    z_zero_m: jax.Array
    last_force_n: jax.Array
    step: jax.Array
    key: jax.Array
    status: jax.Array
    first_bad_step: jax.Array


def _scaled_law(law, factor):
    if isinstance(law, contact_lib.HystereticSponge):
        return law.replace(k_eq_n_per_m=law.k_eq_n_per_m * factor, k_branch_n_per_m=law.k_branch_n_per_m * factor)
    if isinstance(law, contact_lib.KelvinVoigt):
        return law.replace(stiffness_n_per_m=law.stiffness_n_per_m * factor)
    return law.replace(stiffness=law.stiffness * factor)


def _tree_where(cond, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(cond, x, y), a, b)


class Plant(abc.ABC):
    """Abstract base of the axis and MJX plants (see the module docstring).

    A subclass implements the physics hooks `_init_physics`, `_tool_depth` and `_physics_substep`;
    the contact layer, sensors, latency, faults, health and trials are shared here.

    Two plants of one class made with the same settings (`_settings`) are equal and hash alike, so a
    program cached or jitted for one (the jobs' program caches, a ``static_argnums`` plant) serves
    the other; a subclass that keeps other state overrides `_settings` (None: equal only to itself).
    """

    dt_s: float = CONTROL_DT_S
    n_substeps: int = 4

    def _settings(self) -> tuple | None:
        """What makes two plants of this class the same plant; None: only the plant itself.

        A class with no ``__init__`` of its own keeps no settings: all its plants are equal. One with an
        ``__init__`` and no `_settings` of its own may keep state of its own, so its plants are equal only to themselves.
        """
        return () if type(self).__init__ is object.__init__ else None

    def __eq__(self, other) -> bool:
        mine = self._settings()
        if mine is None or type(other) is not type(self):
            return self is other
        return other._settings() == mine

    def __hash__(self) -> int:
        mine = self._settings()
        return object.__hash__(self) if mine is None else hash((type(self), mine))

    @property
    def physics_dt_s(self) -> float:
        return self.dt_s / self.n_substeps

    def default_params(self) -> PlantParams:
        return PlantParams()

    # -- subclass hooks -------------------------------------------------------------------------
    @abc.abstractmethod
    def _init_physics(self, params: PlantParams):
        """The arm's physics state with the tool at the preload depth, holding the sponge's force."""

    @abc.abstractmethod
    def _tool_depth(self, params: PlantParams, physics) -> jax.Array:
        """The tool's depth below the undeformed sponge top (m)."""

    @abc.abstractmethod
    def _physics_substep(self, params: PlantParams, physics, v_applied_mps, force_n):
        """One physics substep under the applied velocity (m/s) and the contact force (N)."""

    def _physics_finite(self, physics) -> jax.Array:
        leaves = [x for x in jax.tree_util.tree_leaves(physics) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]
        return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))

    # -- shared logic ---------------------------------------------------------------------------
    def validate(self, params: PlantParams) -> None:
        validate_params(params)

    def reset(self, params: PlantParams, key: jax.Array, contact_state=None) -> PlantState:
        """Tool at the preload depth with the sponge relaxed there; sensors zeroed.

        Args:
          params: `PlantParams`.
          key: PRNG key for the sensors.
          contact_state: carry a sponge's memory over from an earlier trial (default: relaxed).
        """
        physics = self._init_physics(params)
        depth = self._tool_depth(params, physics)
        cstate = params.contact.init_state(params.preload_depth_m) if contact_state is None else contact_state
        _, force, _ = params.contact.step(cstate, depth, self.physics_dt_s)
        state = PlantState(
            physics=physics,
            contact=cstate,
            cmd_buffer=jnp.zeros(MAX_LATENCY_STEPS),
            force_zero_n=jnp.zeros(()),
            z_zero_m=jnp.zeros(()),
            last_force_n=jnp.zeros(()),
            step=jnp.zeros((), jnp.int32),
            key=key,
            status=jnp.zeros((), jnp.int32),
            first_bad_step=jnp.full((), -1, jnp.int32),
        )
        return self._zero_sensors(params, state, depth, force)

    def new_trial(self, params: PlantParams, state: PlantState, key: jax.Array, rest_steps: int = 0) -> PlantState:
        """The next trial of a multi-trial run, as the study ran them on the real cell.

        The tool goes back to the preload depth and the sensors are re-zeroed there ("every time a
        trial was initialized with the end effector already inside the sponge, the force was being
        set to zero"); the sponge's internal (memory) state carries over. With `rest_steps`, the
        tool first rests at the preload for that many control periods, the sponge relaxing.
        The sticky health bits (non-finite, diverged) carry over.

        Args:
          params: `PlantParams`.
          state: the state at the end of the last trial.
          key: PRNG key of the new trial's sensors.
          rest_steps: control periods of rest at the preload before the trial (static, >= 0).
        """
        physics = self._init_physics(params)
        depth = self._tool_depth(params, physics)
        cstate = state.contact
        if rest_steps:
            def relax(c, _):
                return params.contact.step(c, depth, self.physics_dt_s)[0], None

            cstate, _ = jax.lax.scan(relax, cstate, None, length=int(rest_steps) * self.n_substeps)
        _, force, _ = params.contact.step(cstate, depth, self.physics_dt_s)
        state = state.replace(physics=physics, contact=cstate, step=jnp.zeros((), jnp.int32), key=key,
                              cmd_buffer=jnp.zeros(MAX_LATENCY_STEPS))
        return self._zero_sensors(params, state, depth, force)

    def _zero_sensors(self, params, state, depth, force):
        key, kf, kz = jax.random.split(state.key, 3)
        f_noise = params.sensor.force_noise_std_n * jax.random.normal(kf)
        z_noise = params.sensor.position_noise_std_m * jax.random.normal(kz)
        return state.replace(
            key=key,
            force_zero_n=force + f_noise,
            z_zero_m=depth + z_noise,
            last_force_n=jnp.zeros(()),
        )

    def step(self, params: PlantParams, state: PlantState, v_cmd_mps) -> tuple[PlantState, Observation]:
        """Advance one control period (8 ms) under a commanded tool velocity (m/s, positive presses)."""
        faults = params.faults
        t = state.step
        key, k_jit, k_fn, k_zn, k_zs, k_zsgn, k_drop, k_fs, k_fsgn = jax.random.split(state.key, 9)

        buf = state.cmd_buffer.at[t % MAX_LATENCY_STEPS].set(jnp.asarray(v_cmd_mps, dtype=state.cmd_buffer.dtype))
        jitter = jax.random.uniform(k_jit) < faults.latency_jitter_prob
        late = params.latency_steps + jitter.astype(jnp.int32)
        late = jnp.minimum(late, MAX_LATENCY_STEPS - 1)  # slots not yet written hold 0: no command yet
        jitter = jitter & (late > params.latency_steps)
        v_applied = buf[(t - late) % MAX_LATENCY_STEPS]

        swapped = (faults.swap_step >= 0) & (t >= faults.swap_step)
        slid = (faults.slide_step >= 0) & (t >= faults.slide_step)
        law = _tree_where(swapped, _scaled_law(params.contact, faults.swap_stiffness_factor), params.contact)
        offset = jnp.where(slid, faults.slide_m, 0.0)
        in_loss = (faults.loss_step >= 0) & (t >= faults.loss_step) & (t < faults.loss_step + faults.loss_samples)
        offset = offset + jnp.where(in_loss, faults.loss_m, 0.0)

        def substep(carry, _):
            physics, cstate, _f, _s = carry
            depth = self._tool_depth(params, physics)
            cstate, force, surface = law.step(cstate, depth - offset, self.physics_dt_s)
            physics = self._physics_substep(params, physics, v_applied, force)
            return (physics, cstate, force, surface + offset), None

        zero = jnp.zeros(())
        (physics, cstate, force, surface), _ = jax.lax.scan(
            substep, (state.physics, state.contact, zero, zero), None, length=self.n_substeps
        )
        depth = self._tool_depth(params, physics)

        sp = params.sensor
        f_meas = force - state.force_zero_n + sp.force_noise_std_n * jax.random.normal(k_fn)
        force_spiked = jax.random.uniform(k_fs) < faults.force_spike_prob
        f_spike = jnp.where(force_spiked, faults.force_spike_n, 0.0)
        f_meas = f_meas + f_spike * jnp.sign(jax.random.uniform(k_fsgn) - 0.5)
        f_meas = quantize(f_meas, sp.force_resolution_n)
        dropped = jax.random.uniform(k_drop) < faults.force_dropout_prob
        f_meas = jnp.where(dropped, state.last_force_n, f_meas)
        spike = jnp.where(jax.random.uniform(k_zs) < sp.position_spike_prob, sp.position_spike_m, 0.0)
        z_meas = depth - state.z_zero_m + sp.position_noise_std_m * jax.random.normal(k_zn)
        z_meas = z_meas + spike * jnp.sign(jax.random.uniform(k_zsgn) - 0.5)
        k_pz, k_pzsgn = jax.random.split(jax.random.fold_in(state.key, _POSITION_FAULT_STREAM))
        z_spiked = jax.random.uniform(k_pz) < faults.position_spike_prob
        z_fault = jnp.where(z_spiked, faults.position_spike_m, 0.0) * jnp.sign(jax.random.uniform(k_pzsgn) - 0.5)
        z_meas = z_meas + z_fault
        fault = (
            jnp.where(dropped, FAULT_FORCE_DROPOUT, 0)
            | jnp.where(force_spiked & ~dropped, FAULT_FORCE_SPIKE, 0)
            | jnp.where(z_spiked, FAULT_POSITION_SPIKE, 0)
            | jnp.where(jitter, FAULT_LATENCY_JITTER, 0)
            | jnp.where(slid, FAULT_SLIDE, 0)
            | jnp.where(swapped, FAULT_SWAP, 0)
            | jnp.where(in_loss, FAULT_CONTACT_LOSS, 0)
        ).astype(jnp.int32)

        finite = self._physics_finite(physics) & jnp.isfinite(force) & jnp.all(jnp.isfinite(jnp.asarray(v_cmd_mps)))
        finite &= jnp.isfinite(f_meas) & jnp.isfinite(z_meas)  # e.g. a non-finite fault magnitude
        diverged = (jnp.abs(depth) > DIVERGED_DEPTH_M) | (force > DIVERGED_FORCE_N)
        new_flags = jnp.where(finite, jnp.where(diverged, STATUS_DIVERGED, 0), STATUS_NONFINITE).astype(jnp.int32)
        healthy = (state.status == 0) & (new_flags == 0)
        status = state.status | new_flags
        first_bad = jnp.where((state.first_bad_step < 0) & (new_flags != 0), t, state.first_bad_step)

        # Once unhealthy, freeze the last healthy physics so nothing non-finite propagates.
        physics = _tree_where(healthy, physics, state.physics)
        cstate = _tree_where(healthy, cstate, state.contact)
        force = jnp.where(healthy, force, 0.0)
        f_meas = jnp.where(healthy, f_meas, state.last_force_n)
        depth_obs = jnp.where(healthy, depth, self._tool_depth(params, state.physics))
        z_meas = jnp.where(healthy, z_meas, depth_obs - state.z_zero_m)
        surface = jnp.where(healthy, surface, depth_obs)

        new_state = state.replace(
            physics=physics,
            contact=cstate,
            cmd_buffer=buf,
            last_force_n=f_meas,
            step=t + 1,
            key=key,
            status=status,
            first_bad_step=first_bad,
        )
        obs = Observation(
            force_n=f_meas,
            z_m=z_meas,
            force_true_n=force,
            depth_m=depth_obs,
            surface_m=surface,
            contact=force > CONTACT_FORCE_THRESHOLD_N,
            status=status,
            fault=fault,
        )
        return new_state, obs
