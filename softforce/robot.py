"""Robots behind one small interface: the simulated plant, and a Universal Robots arm over RTDE.

A robot is anything with ``read() -> (force_n, z_m)`` and ``command(v_mps)`` (`Robot`);
`softforce.online.run` drives one with a controller. Two are provided:

* `SimulatedRobot`: a plant (`AxisPlant` by default, or `MJXPlant`), optionally paced at
  the control rate (125 Hz) in real time.
* `RTDERobot`: a UR10 (or any UR arm) through the ``ur-rtde`` package
  (``pip install "softforce[rtde]"``): ``speedL`` along one base axis, the actual TCP pose
  and force read back, zeroed at trial start, paced by the controller's ``initPeriod`` /
  ``waitPeriod``, with the protective stop of `softforce.rollout.SafetyLimits` enforced on
  the host side as well (speed clamp 0.05 m/s; beyond 40 N: ``speedStop`` and the arm stays
  halted until the next `RTDERobot.zero`).

Signals follow the one-axis convention of the whole package (docs/concepts.md): ``z_m``
positive into the sponge, ``force_n`` compressive positive, ``v_mps`` positive presses;
both zeroed at trial start.

Examples:
  >>> robot = SimulatedRobot(seed=0)
  >>> robot.command(0.001)          # press at 1 mm/s for one control period (8 ms)
  >>> force_n, z_m = robot.read()
  >>> z_m > 0
  True
"""

from __future__ import annotations

import functools
import math
import time
import weakref
from typing import Protocol

import jax
import jax.numpy as jnp
import numpy as np

from .control import CONTROL_DT_S
from .errors import SoftforceError, UsageError
from .plants import AxisPlant, Plant
from .rollout import SafetyLimits

__all__ = ["Robot", "SimulatedRobot", "RTDERobot", "RTDE_INSTALL_HINT"]

RTDE_INSTALL_HINT = 'pip install "softforce[rtde]"'
"""How to install the optional ``ur-rtde`` dependency of `RTDERobot`."""


class Robot(Protocol):
    """What the loop needs of a robot (real or simulated)."""

    def read(self) -> tuple[float, float]:
        """Measured force (N, compressive positive, zeroed at trial start) and tool z (m, into the sponge)."""

    def command(self, v_mps: float) -> None:
        """Command the tool velocity along its axis (m/s, positive presses) for one control period."""


class SimulatedRobot:
    """A plant behind the `Robot` interface; ``realtime=True`` paces it at the control rate.

    Args:
      plant: the plant (default `AxisPlant`); params: its `PlantParams` (default: the cell's).
      seed: PRNG seed of the sensors.
      realtime: sleep so that consecutive ``command`` calls are one control period (8 ms) apart.
      cell: the simulated cell, a name (``"study"``, ``"ideal"``), a cell file or a
        `softforce.cells.Cell`; used when `params` is not given (default: the plant's own
        parameters, the ideal cell).

    Attributes:
      status: the plant's health bits after the last command (0: healthy).

    Examples:
      >>> robot = SimulatedRobot(cell="study")
      >>> float(robot.params.sensor.force_noise_std_n), int(robot.params.latency_steps)
      (0.22, 3)
    """

    def __init__(self, plant: Plant | None = None, params=None, *, seed: int = 0, realtime: bool = False, cell=None):
        self.plant = plant if plant is not None else _default_plant()
        if params is None and cell is not None:
            from .cells import load_cell

            params = load_cell(cell).plant_params(self.plant.default_params())
        self.params = params if params is not None else self.plant.default_params()
        self.plant.validate(self.params)
        reset, self._step = _jitted(self.plant)
        self.state = reset(self.params, jax.random.key(seed))
        self._force, self._z = 0.0, 0.0
        self.realtime = realtime
        self._next = None
        self.status = 0

    def read(self):
        return self._force, self._z

    def command(self, v_mps: float) -> None:
        v = float(v_mps)
        if not math.isfinite(v):
            raise UsageError(f"SimulatedRobot.command: v_mps must be finite (got {v_mps!r})")
        self.state, obs = self._step(self.params, self.state, jnp.asarray(v, dtype=float))
        self._force, self._z, self.status = float(obs.force_n), float(obs.z_m), int(obs.status)
        if self.realtime:
            now = time.perf_counter()
            self._next = (self._next or now) + self.plant.dt_s
            if self._next > now:
                time.sleep(self._next - now)


@functools.lru_cache(maxsize=1)
def _default_plant() -> AxisPlant:
    """One default `AxisPlant` (a static description), so default robots share one compiled step."""
    return AxisPlant()


_JITTED: "weakref.WeakKeyDictionary[Plant, tuple]" = weakref.WeakKeyDictionary()


def _jitted(plant: Plant):
    """One compiled reset (from the robot's seed key) and ``plant.step`` per plant object, shared by its robots."""
    try:
        return _JITTED[plant]
    except KeyError:
        def reset(params, key):
            k_plant, _ = jax.random.split(key)
            return plant.reset(params, k_plant)

        return _JITTED.setdefault(plant, (jax.jit(reset), jax.jit(plant.step)))


class RTDERobot:
    """A Universal Robots arm through ``ur-rtde``: velocity along one base axis, TCP force and pose back.

    Each `command` sends ``speedL(xd, acceleration, time=dt_s)`` with ``xd`` zero except
    ``xd[axis] = direction * v`` (v clamped to ``safety.max_speed_mps``), then waits for the
    rest of the control period (``waitPeriod``). `read` returns the force and the position
    along the axis relative to their values at the last `zero`:
    ``force_n = force_sign * (F[axis] - F0)`` from ``getActualTCPForce`` (the external force on
    the TCP in the base frame) and ``z_m = direction * (p[axis] - p0)`` from ``getActualTCPPose``.

    Protective stop (host side, on top of the arm's own safety system): a force beyond
    ``safety.max_force_n``, the arm reporting a protective stop (``isProtectiveStopped``), a
    malformed reading or a non-finite command sends ``speedStop`` and sets `stopped`; further
    commands are not sent (the arm stays halted) until the next `zero`. A non-finite command or
    reading also raises `SoftforceError`.

    Defaults: the tool points down and presses along ``-z`` of the base (``axis=2``,
    ``direction=-1``), so the sponge pushes the TCP towards ``+z`` and a compressive force reads
    positive with ``force_sign = -direction = +1``. Check the sign on your cell before closing the
    loop (docs/robot.md): with the arm idle after `zero`, pushing the tool by hand against its
    pressing direction must make ``read()[0]`` positive.

    Args:
      host: the robot's IP address; ignored when `control` and `receive` are given.
      control: a ready ``rtde_control.RTDEControlInterface`` (or a stand-in with the same
        methods); by default one is created for `host` at ``frequency = 1 / dt_s``.
      receive: a ready ``rtde_receive.RTDEReceiveInterface`` (or a stand-in), likewise.
      axis: base-frame translation axis of the press, 0 (x), 1 (y) or 2 (z).
      direction: +1 or -1, the sign of the base axis along which the tool presses.
      force_sign: +1 or -1 applied to the TCP force along `axis` (default ``-direction``).
      acceleration_mps2: tool acceleration of ``speedL`` (m/s^2, > 0). ur-rtde's default,
        0.25, would limit a change of command to 2 mm/s per 8 ms period; 1.0 allows 8 mm/s.
      stop_deceleration_mps2: deceleration of ``speedStop`` (m/s^2, > 0).
      dt_s: control period (s), 0.008 for 125 Hz.
      safety: the speed clamp and force limit (`SafetyLimits`, 0.05 m/s and 40 N).
      zero_samples: readings averaged by `zero` (one per period; >= 1). 25 samples = 0.2 s.
      zero_ft_sensor: also call ``zeroFtSensor`` in `zero` (e-Series arms only; a CB3 UR10
        estimates the TCP force from the joint currents and has no sensor to zero).
      pace: wait for the rest of the period in `command` (``waitPeriod``); False for tests
        and benchmarks.
      watchdog_hz: if set, arm ur-rtde's watchdog at `zero` (``setWatchdog``) and kick it on
        every `command` (``kickWatchdog``): the controller ends the control script, halting the
        arm, when commands stop coming at this rate (Hz), e.g. a hung host. Off by default
        because it stays armed after the trial: keep commanding, or `close` promptly.

    Attributes:
      stopped: a protective stop is active (the arm is halted until the next `zero`).
      stop_reason: why, or None.

    Examples:
      ``with RTDERobot("192.168.1.10") as robot: log = run(robot, controller, reference)``
      (docs/robot.md has the whole script). Without an arm, a stand-in with the same methods:

      >>> class Arm:  # the fewest methods RTDERobot calls, holding still at 0.3 m height
      ...     def __init__(self): self.sent = []
      ...     def getActualTCPForce(self): return [0.0, 0.0, 1.5, 0.0, 0.0, 0.0]
      ...     def getActualTCPPose(self): return [0.1, 0.2, 0.3, 0.0, 3.14, 0.0]
      ...     def isProtectiveStopped(self): return False
      ...     def speedL(self, xd, acceleration, time): self.sent.append(xd)
      ...     def speedStop(self, a): pass
      ...     def stopScript(self): pass
      >>> arm = Arm()
      >>> with RTDERobot(control=arm, receive=arm, pace=False, zero_samples=1) as robot:
      ...     robot.command(0.2)   # clamped to 0.05 m/s, along -z of the base
      ...     robot.read()
      (0.0, 0.0)
      >>> arm.sent
      [[0.0, 0.0, -0.05, 0.0, 0.0, 0.0]]
    """

    def __init__(
        self,
        host: str | None = None,
        *,
        control=None,
        receive=None,
        axis: int = 2,
        direction: int = -1,
        force_sign: int | None = None,
        acceleration_mps2: float = 1.0,
        stop_deceleration_mps2: float = 10.0,
        dt_s: float = CONTROL_DT_S,
        safety: SafetyLimits = SafetyLimits(),
        zero_samples: int = 25,
        zero_ft_sensor: bool = False,
        pace: bool = True,
        watchdog_hz: float | None = None,
    ):
        if isinstance(axis, bool) or axis not in (0, 1, 2):
            raise UsageError(f"RTDERobot: axis must be 0 (x), 1 (y) or 2 (z) of the base frame (got {axis!r})")
        if isinstance(direction, bool) or direction not in (-1, 1):
            raise UsageError(f"RTDERobot: direction must be +1 or -1 (got {direction!r})")
        force_sign = -direction if force_sign is None else force_sign
        if isinstance(force_sign, bool) or force_sign not in (-1, 1):
            raise UsageError(f"RTDERobot: force_sign must be +1 or -1 (got {force_sign!r})")
        for name, value in [("acceleration_mps2", acceleration_mps2), ("stop_deceleration_mps2", stop_deceleration_mps2),
                            ("dt_s", dt_s), ("safety.max_speed_mps", safety.max_speed_mps),
                            ("safety.max_force_n", safety.max_force_n)]:
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise UsageError(f"RTDERobot: {name} must be a finite number > 0 (got {value!r})")
        if watchdog_hz is not None and not (isinstance(watchdog_hz, (int, float)) and math.isfinite(watchdog_hz)
                                            and 0 < watchdog_hz <= 1.0 / dt_s):
            raise UsageError(f"RTDERobot: watchdog_hz must be None or in (0, {1.0 / dt_s:g}] Hz (got {watchdog_hz!r})")
        if isinstance(zero_samples, bool) or not isinstance(zero_samples, int) or zero_samples < 1:
            raise UsageError(f"RTDERobot: zero_samples must be an integer >= 1 (got {zero_samples!r})")
        if (control is None) != (receive is None):
            raise UsageError("RTDERobot: pass both control= and receive= (interfaces or stand-ins), or neither and host=")
        if control is None:
            if not host or not isinstance(host, str):
                raise UsageError(f"RTDERobot: host must be the robot's IP address, e.g. '192.168.1.10' (got {host!r})")
            control, receive = _connect(host, 1.0 / dt_s)
        self.control, self.receive = control, receive
        self.axis, self.direction, self.force_sign = int(axis), int(direction), int(force_sign)
        self.acceleration_mps2, self.stop_deceleration_mps2 = float(acceleration_mps2), float(stop_deceleration_mps2)
        self.dt_s, self.safety = float(dt_s), safety
        self.zero_samples, self.zero_ft_sensor, self.pace = zero_samples, bool(zero_ft_sensor), bool(pace)
        self.watchdog_hz = None if watchdog_hz is None else float(watchdog_hz)
        self.stopped, self.stop_reason = False, None
        self._offsets = None  # signed force (N) and position (m) along the axis at the last zero()
        self._t_cycle = None
        self._closed = False

    # -- trial start -------------------------------------------------------------------------
    def zero(self) -> None:
        """Zero force and position at the current pose (trial start) and clear a protective stop.

        Averages `zero_samples` readings, one per control period; calls ``zeroFtSensor`` first
        when `zero_ft_sensor` is set. Raises `SoftforceError` if a reading is malformed.
        """
        self._check_open()
        if self.zero_ft_sensor:
            self.control.zeroFtSensor()
        forces, poses = [], []
        for i in range(self.zero_samples):
            t = self.control.initPeriod() if self.pace else None
            f, p = self._raw()
            forces.append(f)
            poses.append(p)
            if self.pace and i < self.zero_samples - 1:
                self.control.waitPeriod(t)
        # Offsets in the signed axis convention, so a reading at the zero pose is exactly +0.0.
        self._offsets = (self.force_sign * float(np.mean(forces)), self.direction * float(np.mean(poses)))
        self.stopped, self.stop_reason = False, None
        self._t_cycle = self.control.initPeriod() if self.pace else None
        if self.watchdog_hz is not None:
            self.control.setWatchdog(self.watchdog_hz)

    # -- the Robot interface -----------------------------------------------------------------
    def read(self) -> tuple[float, float]:
        """Force (N, compressive positive) and position (m, into the sponge) since the last `zero`.

        Trips the protective stop if the force exceeds ``safety.max_force_n`` or the arm reports one.
        """
        if self._offsets is None:
            raise UsageError("RTDERobot.read: call zero() at trial start first (or use the robot as a context manager)")
        self._check_open()
        f_raw, p_raw = self._raw()
        force_n = self.force_sign * f_raw - self._offsets[0]
        z_m = self.direction * p_raw - self._offsets[1]
        if not self.stopped:
            if abs(force_n) > self.safety.max_force_n:
                self._protective_stop(f"force {force_n:.1f} N beyond the limit of {self.safety.max_force_n} N")
            elif self.receive.isProtectiveStopped():
                self._protective_stop("the arm reports a protective stop")
        return force_n, z_m

    def command(self, v_mps: float) -> None:
        """Send ``speedL`` for one period at `v_mps` (m/s, positive presses; clamped), then wait out the period.

        Nothing is sent while `stopped`. Raises `SoftforceError` (after ``speedStop``) on a
        non-finite command.
        """
        self._check_open()
        if self._offsets is None:
            raise UsageError("RTDERobot.command: call zero() at trial start first (or use the robot as a context manager)")
        v = float(v_mps)
        if not math.isfinite(v):
            self._protective_stop(f"non-finite velocity command {v_mps!r}")
            raise SoftforceError(f"RTDERobot.command: the controller produced a non-finite velocity ({v_mps!r}); "
                                 "the arm was stopped (speedStop)")
        if not self.stopped:
            v = min(max(v, -self.safety.max_speed_mps), self.safety.max_speed_mps)
            xd = [0.0] * 6
            xd[self.axis] = self.direction * v
            self.control.speedL(xd, self.acceleration_mps2, self.dt_s)
        if self.watchdog_hz is not None:
            self.control.kickWatchdog()
        if self.pace:
            self.control.waitPeriod(self._t_cycle)
            self._t_cycle = self.control.initPeriod()

    # -- shutdown ----------------------------------------------------------------------------
    def stop(self) -> None:
        """Halt the arm (``speedStop``) and end the control script on the controller (``stopScript``).

        Idempotent; `stopScript` is sent even if ``speedStop`` fails.
        """
        if self._closed:
            return
        self._closed = True
        try:
            self.control.speedStop(self.stop_deceleration_mps2)
        finally:
            self.control.stopScript()

    def close(self) -> None:
        """`stop`, then disconnect both interfaces (when they have ``disconnect``)."""
        try:
            self.stop()
        finally:
            for iface in (self.receive, self.control):
                disconnect = getattr(iface, "disconnect", None)
                if disconnect is not None:
                    disconnect()

    def __enter__(self) -> "RTDERobot":
        try:
            self.zero()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    # -- internals ---------------------------------------------------------------------------
    def _check_open(self):
        if self._closed:
            raise SoftforceError("RTDERobot: the robot was stopped (stop() or close()); connect a new RTDERobot")

    def _raw(self) -> tuple[float, float]:
        wrench, pose = self.receive.getActualTCPForce(), self.receive.getActualTCPPose()
        try:
            f, p = float(wrench[self.axis]), float(pose[self.axis])
            ok = len(wrench) == 6 and len(pose) == 6 and math.isfinite(f) and math.isfinite(p)
        except (TypeError, ValueError, IndexError):
            ok = False
        if not ok:
            self._protective_stop("malformed RTDE reading")
            raise SoftforceError(
                f"RTDERobot: malformed reading from the arm (getActualTCPForce() = {wrench!r}, "
                f"getActualTCPPose() = {pose!r}; expected 6 finite numbers each); the arm was stopped. "
                "Is the RTDE connection alive?"
            )
        return f, p

    def _protective_stop(self, reason: str) -> None:
        self.stopped, self.stop_reason = True, reason
        self.control.speedStop(self.stop_deceleration_mps2)


def _connect(host: str, frequency_hz: float):
    """Open ur-rtde's control and receive interfaces to `host` (raises `SoftforceError` if unavailable)."""
    try:
        import rtde_control
        import rtde_receive
    except ImportError as e:
        raise SoftforceError(
            f"RTDERobot needs the ur-rtde package, which is not installed ({e}); install it with {RTDE_INSTALL_HINT}"
        ) from None
    receive = None
    try:
        receive = rtde_receive.RTDEReceiveInterface(host, frequency=frequency_hz)
        control = rtde_control.RTDEControlInterface(host, frequency=frequency_hz)
    except RuntimeError as e:
        if receive is not None:
            receive.disconnect()
        raise SoftforceError(f"RTDERobot: could not connect to the robot at {host} over RTDE: {e}") from None
    return control, receive
