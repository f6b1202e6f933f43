"""The real-time loop: any controller one sample at a time behind a small robot interface.

`OnlineController` holds a controller, its parameters and its state, and runs one
jitted ``step`` per sample (integral, filter warm-up and actor-critic learning live in
the controller's state; ``learn=False`` freezes an actor-critic). A robot is anything
with ``read() -> (force_n, z_m)`` and ``command(v_mps)`` (`softforce.robot`: `Robot`,
`SimulatedRobot`, `RTDERobot`; re-exported here). `run` drives the loop with the same
safety limits as `softforce.rollout`. `save_controller` / `load_controller` carry a
controller (gains or actor-critic weights, neural model and scaler, filter and integral
state, sample counter) to another process, which then issues the same commands bit for bit.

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

import dataclasses
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import checkpoint
from .control import (
    ActorCriticController,
    ActorCriticParams,
    ComplianceController,
    ComplianceParams,
    ControlInput,
    Controller,
    FeedforwardParams,
    FeedforwardPIController,
    PController,
    PIController,
    PIParams,
    PParams,
)
from .errors import UsageError
from .robot import Robot, RTDERobot, SimulatedRobot
from .rollout import SafetyLimits

__all__ = [
    "Robot",
    "OnlineController",
    "SimulatedRobot",
    "RTDERobot",
    "run",
    "save_controller",
    "load_controller",
    "CONTROLLER_FILE",
]


class OnlineController:
    """A controller with its state, stepped one sample at a time (one compiled call per sample).

    Args:
      controller: a `softforce.control` controller.
      params: its parameter pytree.
      seed: PRNG seed of the controller's state (actor-critic exploration), when `state` is None.
      learn: for an actor-critic, keep learning online (True) or freeze the weights (False);
        None keeps ``params.learn`` as given.
      state: resume from this controller state (default: a fresh ``controller.init``).
      step: the sample index within the trial to resume at (0 for a new trial); the
        feedforward's warm-up counts it.
      meta: free-form, JSON-ready description carried by `save_controller`.

    The step is compiled at construction (typically well under a second), not at the first sample.
    """

    def __init__(self, controller: Controller, params, *, seed: int = 0, learn: bool | None = True, state=None,
                 step: int = 0, meta: dict | None = None):
        if learn is not None and isinstance(controller, ActorCriticController) and isinstance(params, ActorCriticParams):
            params = params.replace(learn=jnp.asarray(1.0 if learn else 0.0))
        if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
            raise UsageError(f"OnlineController: step must be an integer >= 0 (got {step!r})")
        self.controller, self.params = controller, params
        controller.check(params)

        def step_fn(state, x):
            inp = ControlInput(force_n=x[0], z_m=x[1], force_ref_n=x[2], z_ref_m=x[3], z_ref_rate_mps=x[4],
                               step=x[5].astype(jnp.int32), active=x[6] > 0.5)
            return controller.step(params, state, inp)

        # Parameters are baked into the compiled step and one float32 vector goes in per sample:
        # the fewest host-to-device transfers keep the call short.
        self._step = jax.jit(step_fn)
        self.state = state if state is not None else controller.init(params, jax.random.key(seed))
        # Compile now (the step is pure: the result is dropped), so that the first sample of a trial is
        # as fast as the others; on a real arm it comes right after zeroing, with the watchdog armed.
        jax.block_until_ready(self._step(self.state, np.zeros(7, np.float32)))
        self.t = int(step)
        self.meta = dict(meta or {})

    def reset(self, seed: int = 0, *, keep_learning_state: bool = True) -> None:
        """Start a new trial (the actor-critic keeps its weights unless `keep_learning_state` is False)."""
        key = jax.random.key(seed)
        self.state = (self.controller.new_trial(self.params, self.state, key) if keep_learning_state
                      else self.controller.init(self.params, key))
        self.t = 0

    def step(self, force_n, z_m, force_ref_n=0.0, z_ref_m=0.0, z_ref_rate_mps=0.0, active=True) -> float:
        """One sample: measurements in, commanded velocity (m/s) out.

        Raises:
          UsageError: a reading or reference is NaN or inf. The sample is refused and the state is kept (a NaN
            would stay in an integrator or a filter for the rest of the trial); `run` stops the arm on one.
        """
        x = np.array([force_n, z_m, force_ref_n, z_ref_m, z_ref_rate_mps, self.t, 1.0 if active else 0.0], np.float32)
        if not np.all(np.isfinite(x[:5])):
            names = ("force_n", "z_m", "force_ref_n", "z_ref_m", "z_ref_rate_mps")
            bad = ", ".join(f"{n}={float(v)!r}" for n, v in zip(names, x[:5]) if not np.isfinite(v))
            raise UsageError(f"OnlineController.step: a non-finite input ({bad}) at sample {self.t}: refused, the "
                             "controller's state kept; skip the sample or stop the arm")
        self.state, v = self._step(self.state, x)
        self.t += 1
        return float(v)


def run(robot: Robot, ctrl: OnlineController, force_ref=None, position_ref=None, *, n_steps=None,
        safety: SafetyLimits = SafetyLimits()) -> dict:
    """Drive `robot` with `ctrl` along a reference, with the speed clamp and protective stop.

    The stop trips when the force read after a command exceeds ``safety.max_force_n``, when a reading is
    NaN or inf, or when the robot reports one itself (a ``stopped`` attribute, as `RTDERobot` has); from then on the
    command is 0 and the controller is told it is inactive (learning pauses).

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
        if not (np.isfinite(f) and np.isfinite(z)):  # a sensor glitch: a protective stop, the controller left as it was
            stopped, v = True, 0.0
        else:
            v = ctrl.step(f, z, fr[t], zr[t], zrr[t], active=not stopped)
        out["step_s"][t] = time.perf_counter() - t0
        v = 0.0 if stopped else float(np.clip(v, -safety.max_speed_mps, safety.max_speed_mps))
        robot.command(v)
        out["force_n"][t], out["z_m"][t], out["v_cmd_mps"][t], out["force_ref_n"][t] = f, z, v, fr[t]
        out["stopped"][t] = stopped
        after = robot.read()[0]
        if not np.isfinite(after) or abs(after) > safety.max_force_n or getattr(robot, "stopped", False):
            stopped = True
    return out


# ---------------------------------------------------------------------------------------------
# Saved controllers

CONTROLLER_FILE = "controller.ckpt"
"""The file in a saved controller's folder (`softforce.checkpoint` format, kind ``"controller"``)."""

_OLD_FILES = ("controller.json", "controller.npz")
_RESAVE = ("save it again with softforce.online.save_controller from its parameters (softforce reproduce "
           "writes its controllers/ again), which writes the current format")
_KINDS = {cls.name: (cls, pcls) for cls, pcls in [
    (PController, PParams), (PIController, PIParams), (FeedforwardPIController, FeedforwardParams),
    (ComplianceController, ComplianceParams), (ActorCriticController, ActorCriticParams),
]}
_COEFF_FIELDS = ("b", "a", "zi")


def _readable(value):
    """A parameter's value for the header where it is small (a number or up to 8 of them), else None."""
    if value is None or isinstance(value, (bool, int, float)):
        return value
    dtype = getattr(value, "dtype", None)
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        return None
    a = np.asarray(value)
    return a.tolist() if a.dtype.kind in "biuf" and a.size <= 8 else None


def save_controller(path: str | os.PathLike, controller, params=None, state=None, *, step: int = 0,
                    meta: dict | None = None) -> Path:
    """Save a controller to the folder `path`, for `load_controller` in any process.

    Saved, in one `softforce.checkpoint` file ``path/controller.ckpt`` written atomically: the kind
    and static settings of the controller, every parameter (gains, or the actor-critic's
    hyperparameters and initial weights; the neural model with its scalers and the filter
    coefficients), the controller state (integral, online filter, previous filtered position,
    actor-critic weights, trace and PRNG key) and the sample counter. Its header
    (``head -1 controller.ckpt``) shows the kind, settings and the small parameters.

    Args:
      path: output folder (created).
      controller: a `softforce.control` controller, or an `OnlineController` (then `params`,
        `state` and `step` come from it and must not be given).
      params: the controller's parameter pytree.
      state: its state (default: none saved; `load_controller` starts a fresh ``init``).
      step: sample index within the trial (the feedforward's warm-up counts it).
      meta: free-form JSON-ready description (provenance, tuning cost).

    Returns:
      The folder.

    Raises:
      UsageError: an unknown controller kind, parameters out of range, or values that cannot be saved.

    Examples:
      >>> import tempfile
      >>> from softforce.control import PIController, PIParams
      >>> ctrl = OnlineController(PIController(), PIParams(1e-3, 1e-2))
      >>> _ = ctrl.step(1.0, 0.0, 3.0)
      >>> with tempfile.TemporaryDirectory() as d:
      ...     _ = save_controller(d, ctrl)
      ...     again = load_controller(d)
      >>> again.t, again.step(1.2, 0.0, 3.0) == ctrl.step(1.2, 0.0, 3.0)
      (1, True)
    """
    from .model import SpongeModel

    if isinstance(controller, OnlineController):
        if params is not None or state is not None or step:
            raise UsageError("save_controller: with an OnlineController, do not pass params, state or step (they come from it)")
        online = controller
        controller, params, state, step, meta = online.controller, online.params, online.state, online.t, (meta or online.meta)
    kind = getattr(controller, "name", None)
    if kind not in _KINDS or type(controller) is not _KINDS[kind][0]:
        raise UsageError(f"save_controller: cannot save a {type(controller).__name__}; "
                         f"allowed: {', '.join(c.__name__ for c, _ in _KINDS.values())}")
    if not isinstance(params, _KINDS[kind][1]):
        raise UsageError(f"save_controller: a {type(controller).__name__} needs {_KINDS[kind][1].__name__} "
                         f"(got {type(params).__name__})")
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
        raise UsageError(f"save_controller: step must be an integer >= 0 (got {step!r})")
    controller.check(params)
    neural = getattr(params, "neural", None)
    header = {
        "kind": kind,
        "class": type(controller).__name__,
        "controller": {f.name: getattr(controller, f.name) for f in dataclasses.fields(controller)},
        "dt_s": controller.dt_s,
        "step": int(step),
        "has_state": state is not None,
        "none_params": [f.name for f in dataclasses.fields(params) if getattr(params, f.name) is None],
        "params": {f.name: _readable(getattr(params, f.name)) for f in dataclasses.fields(params)
                   if f.name not in ("neural", "filter")},
        "neural_architecture": None if neural is None else SpongeModel(neural).architecture,
        "meta": dict(meta or {}),
    }
    try:
        json.dumps(header, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise UsageError(f"save_controller: cannot write {Path(path) / CONTROLLER_FILE} ({e}); meta must be JSON-ready") from None
    checkpoint.save(Path(path) / CONTROLLER_FILE, {"params": params, "state": state}, header, kind="controller")
    return Path(path)


def load_controller(path: str | os.PathLike, *, learn: bool | None = None) -> OnlineController:
    """Load a folder written by `save_controller` as an `OnlineController`, ready to step.

    The loaded controller resumes where the saved one stopped (same state, same sample
    counter) and, fed the same measurements, commands the same velocities bit for bit.

    Args:
      path: the folder.
      learn: for an actor-critic, override the saved learning switch (None keeps it).

    Raises:
      UsageError: a missing folder or file, a folder of the previous format (controller.json +
        controller.npz: save it again), a corrupt file (`softforce.checkpoint.load`), an unknown
        kind, parameters or a state of another structure, or values this controller rejects; the
        message names the file.
    """
    from .model import NeuralParams, check_params
    from .signal import ButterworthCoeffs

    directory = Path(path)
    file = directory / CONTROLLER_FILE
    if not directory.is_dir():
        raise UsageError(f"saved controller folder {directory} does not exist (expected {CONTROLLER_FILE} in it)")
    if not file.is_file():
        if any((directory / name).exists() for name in _OLD_FILES):
            raise UsageError(
                f"{directory} holds a controller saved in the previous format ({' + '.join(_OLD_FILES)}, "
                f"format_version 1), which this softforce no longer reads (it reads {CONTROLLER_FILE}, "
                f"format_version {checkpoint.FORMAT_VERSION}); {_RESAVE}"
            )
        raise UsageError(f"{directory} is not a saved softforce controller: {CONTROLLER_FILE} is missing")
    ck = checkpoint.load(file, kind="controller", regenerate=_RESAVE)
    doc = ck.meta

    def bad(msg):
        return UsageError(f"saved controller {file}: {msg}")

    kind = doc.get("kind")
    if kind not in _KINDS:
        raise bad(f"unknown controller kind {kind!r}; allowed: {', '.join(_KINDS)}")
    cls, pcls = _KINDS[kind]
    if doc.get("dt_s") != cls.dt_s:
        raise bad(f"saved for a control period of {doc.get('dt_s')!r} s; this softforce runs at {cls.dt_s} s")
    try:
        settings = dict(doc.get("controller") or {})
        names = {f.name for f in dataclasses.fields(cls)}
        if set(settings) - names:
            raise TypeError(f"unknown settings {sorted(set(settings) - names)}")
        settings = {k: tuple(v) if isinstance(v, list) else v for k, v in settings.items()}
        controller = cls(**settings)
    except TypeError as e:
        raise bad(f"corrupt controller settings ({e})") from None
    step = doc.get("step")
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise bad(f"corrupt: step must be an integer >= 0 (got {step!r})")
    none_params = doc.get("none_params")
    fields = [f.name for f in dataclasses.fields(pcls)]
    if not isinstance(none_params, list) or not set(none_params) <= set(fields):
        raise bad(f"corrupt: none_params must list fields of {pcls.__name__}")

    saved = ck.tree.get("params", {})
    values = {}
    for name in fields:
        if name in none_params:
            values[name] = None
        elif name == "neural":
            arch = doc.get("neural_architecture")
            try:
                hidden = tuple(int(h) for h in arch["hidden"])
            except (KeyError, TypeError, ValueError):
                raise bad("corrupt: neural_architecture needs the hidden widths") from None
            values[name] = check_params(ck.restore(NeuralParams.template(hidden), at=("params", "neural")),
                                        f"saved controller {file}")
        elif name == "filter":
            coeffs = saved.get("filter")
            if not isinstance(coeffs, dict) or set(coeffs) != set(_COEFF_FIELDS):
                raise bad(f"corrupt: params.filter needs {', '.join(_COEFF_FIELDS)}")
            values[name] = ButterworthCoeffs(**{g: coeffs[g] for g in _COEFF_FIELDS})
        elif name not in saved or isinstance(saved[name], dict):
            raise bad(f"corrupt: params.{name} is missing")
        else:
            values[name] = saved[name]
    if set(saved) - set(fields):
        raise bad(f"corrupt: params {sorted(set(saved) - set(fields))} are not fields of {pcls.__name__}")
    params = pcls(**values)
    try:
        controller.check(params)
    except UsageError as e:
        raise bad(f"parameters out of range: {e}") from None
    ck.restore(params, at=("params",))  # refuses saved leaves the parameters do not account for

    state = None
    if doc.get("has_state") is True:
        state = ck.restore(controller.init(params, jax.random.key(0)), at=("state",))
    elif any(k[:1] == ("state",) for k in ck.leaves):
        raise bad("corrupt: a state is saved but has_state is not true")
    meta = doc.get("meta") if isinstance(doc.get("meta"), dict) else {}
    return OnlineController(controller, params, learn=learn, state=state, step=step, meta=meta)
