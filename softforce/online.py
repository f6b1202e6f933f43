"""The real-time loop: any controller one sample at a time behind a small robot interface.

`OnlineController` holds a controller, its parameters and its state, and runs one
jitted ``step`` per sample (integral, filter warm-up and actor-critic learning live in
the controller's state; ``learn=False`` freezes an actor-critic). A robot is anything
with ``read() -> (force_n, z_m)`` and ``command(v_mps)``; `SimulatedRobot` is the
plant behind that interface, optionally paced at 125 Hz in real time. `run` drives
the loop with the same safety limits as `softforce.rollout`.

Examples:
  >>> import jax
  >>> from softforce import trajectories as tr
  >>> from softforce.control import PIController, PIParams
  >>> ctrl = OnlineController(PIController(), PIParams(1e-3, 1e-2))
  >>> robot = SimulatedRobot(seed=0)
  >>> log = run(robot, ctrl, tr.sinusoid(3.0, 0.25, n_samples=50))
  >>> log["force_n"].shape
  (50,)
"""

from __future__ import annotations

import time
from typing import Protocol

import jax
import jax.numpy as jnp
import numpy as np

from .control import ActorCriticController, ActorCriticParams, ControlInput, Controller
from .plants import AxisPlant, Plant
from .rollout import SafetyLimits

__all__ = ["Robot", "OnlineController", "SimulatedRobot", "run"]


class Robot(Protocol):
    """What the loop needs of a robot (real or simulated)."""

    def read(self) -> tuple[float, float]:
        """Measured force (N, compressive positive, zeroed at trial start) and tool z (m, into the sponge)."""

    def command(self, v_mps: float) -> None:
        """Command the tool velocity along its axis (m/s, positive presses)."""


class OnlineController:
    """A controller with its state, stepped one sample at a time (one compiled call per sample).

    Args:
      controller: a `softforce.control` controller.
      params: its parameter pytree.
      seed: PRNG seed of the controller's state (actor-critic exploration).
      learn: for an actor-critic, keep learning online (True) or freeze the weights.
    """

    def __init__(self, controller: Controller, params, *, seed: int = 0, learn: bool = True):
        if isinstance(controller, ActorCriticController) and isinstance(params, ActorCriticParams):
            params = params.replace(learn=jnp.asarray(1.0 if learn else 0.0))
        self.controller, self.params = controller, params
        controller.validate(params)

        def step(state, x):
            inp = ControlInput(force_n=x[0], z_m=x[1], force_ref_n=x[2], z_ref_m=x[3], z_ref_rate_mps=x[4],
                               step=x[5].astype(jnp.int32), active=x[6] > 0.5)
            return controller.step(params, state, inp)

        # Parameters are baked into the compiled step and one float32 vector goes in per sample:
        # the fewest host-to-device transfers keep the call short.
        self._step = jax.jit(step)
        self.state = controller.init(params, jax.random.key(seed))
        self.t = 0

    def reset(self, seed: int = 0, *, keep_learning_state: bool = True) -> None:
        """Start a new trial (the actor-critic keeps its weights unless `keep_learning_state` is False)."""
        key = jax.random.key(seed)
        self.state = (self.controller.new_trial(self.params, self.state, key) if keep_learning_state
                      else self.controller.init(self.params, key))
        self.t = 0

    def step(self, force_n, z_m, force_ref_n=0.0, z_ref_m=0.0, z_ref_rate_mps=0.0, active=True) -> float:
        """One sample: measurements in, commanded velocity (m/s) out."""
        x = np.array([force_n, z_m, force_ref_n, z_ref_m, z_ref_rate_mps, self.t, 1.0 if active else 0.0], np.float32)
        self.state, v = self._step(self.state, x)
        self.t += 1
        return float(v)


class SimulatedRobot:
    """A plant behind the `Robot` interface; ``realtime=True`` paces it at the control rate.

    Args:
      plant: the plant (default `AxisPlant`); params: its `PlantParams` (default: its defaults).
      seed: PRNG seed of the sensors.
      realtime: sleep so that one ``command`` takes one control period (8 ms).
    """

    def __init__(self, plant: Plant | None = None, params=None, *, seed: int = 0, realtime: bool = False):
        self.plant = plant or AxisPlant()
        self.params = params if params is not None else self.plant.default_params()
        self.plant.validate(self.params)
        self._step = jax.jit(self.plant.step)
        k_plant, _ = jax.random.split(jax.random.key(seed))
        self.state = self.plant.reset(self.params, k_plant)
        self._force, self._z = 0.0, 0.0
        self.realtime = realtime
        self._next = None
        self.status = 0

    def read(self):
        return self._force, self._z

    def command(self, v_mps: float) -> None:
        self.state, obs = self._step(self.params, self.state, jnp.asarray(v_mps, dtype=float))
        self._force, self._z, self.status = float(obs.force_n), float(obs.z_m), int(obs.status)
        if self.realtime:
            now = time.perf_counter()
            self._next = (self._next or now) + self.plant.dt_s
            if self._next > now:
                time.sleep(self._next - now)


def run(robot: Robot, ctrl: OnlineController, force_ref=None, position_ref=None, *, n_steps=None,
        safety: SafetyLimits = SafetyLimits()) -> dict:
    """Drive `robot` with `ctrl` along a reference, with the speed clamp and protective stop.

    Returns:
      dict of numpy arrays: ``force_n``, ``z_m``, ``v_cmd_mps``, ``force_ref_n``, ``stopped``,
      and ``step_s`` (wall time of each controller step).
    """
    ref = force_ref if force_ref is not None else position_ref
    n = n_steps or int(np.shape(ref.value)[-1])
    fr = np.zeros(n) if force_ref is None else np.asarray(force_ref.value, float)
    zr = np.zeros(n) if position_ref is None else np.asarray(position_ref.value, float)
    zrr = np.zeros(n) if position_ref is None else np.asarray(position_ref.rate, float)
    out = {k: np.zeros(n) for k in ("force_n", "z_m", "v_cmd_mps", "force_ref_n", "step_s")}
    out["stopped"] = np.zeros(n, bool)
    stopped = False
    for t in range(n):
        f, z = robot.read()
        t0 = time.perf_counter()
        v = ctrl.step(f, z, fr[t], zr[t], zrr[t], active=not stopped)
        out["step_s"][t] = time.perf_counter() - t0
        v = 0.0 if stopped else float(np.clip(v, -safety.max_speed_mps, safety.max_speed_mps))
        robot.command(v)
        out["force_n"][t], out["z_m"][t], out["v_cmd_mps"][t], out["force_ref_n"][t] = f, z, v, fr[t]
        out["stopped"][t] = stopped
        if abs(robot.read()[0]) > safety.max_force_n:
            stopped = True
    return out
