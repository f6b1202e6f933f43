"""The MJX plant: the UR10 of ``assets/ur10_sponge.xml`` in MuJoCo MJX, the reference plant.

The arm is velocity-servoed as the real one (`intvelocity` actuators: the commanded joint
velocity integrates into a position set-point held by a stiff PD servo; gravity compensated).
Each 2 ms physics substep:

1. the shared contact layer (`softforce.plants.base`) turns the tool tip's depth into a
   force ``F`` (N, compressive positive);
2. the commanded tool speed (m/s, positive presses down, i.e. world -z) becomes a tool
   twist that also holds x, y and orientation at the trial-start pose with small P terms
   (`softforce.ur10.hold_pose_twist`), then joint velocities through damped least squares
   on the tool Jacobian (`softforce.ur10.cartesian_to_joint_velocity`): the actuator ctrl;
3. the sponge pushes the tool up: ``qfrc_applied = J_pos^T [0, 0, +F]``;
4. one MuJoCo step (forward dynamics + implicitfast integration).

Kinematics are kept current: step 4 is `mjx.step` split as MuJoCo's ``mj_step2`` (actuation,
acceleration, integration) followed by ``mj_step1`` (position and velocity stages at the new
state), so ``site_xpos`` in the state always belongs to its ``qpos`` (plain `mjx.step` leaves
``site_xpos`` at the state *before* integration). The arithmetic is the same as `mjx.step`:
a rollout of mj_step with the same loop matches it (tests/test_mjx_plant.py).

The tool depth is ``sponge_top_z - tip_z`` (world z, m). The arm starts at the ``home``
keyframe, and the undeformed sponge top is put ``preload_depth_m`` above the tip there, so the
tool starts at the preload depth; the servo set-points are warm-started to hold the preload
force statically, so a zero command holds the force constant.

The MuJoCo model is loaded and `mjx.put_model` once per plant and shared by every
environment; the vmappable parameters are the shared `PlantParams` (contact law, sensors,
latency, faults). Build the plant inside ``jax.enable_x64(True)`` for float64 physics.

On a CPU, XLA's newer fusion emitters make MJX code 100-500x slower. An `MJXPlant` made in your
code before anything has run in JAX turns them off for the whole process
(`softforce._startup.fast_cpu_path`), so a plain `jax.jit` is fast; where JAX started first it
warns once, and `fast_jit` (the same option per compilation, what softforce's jobs use) is the way.

Examples:
  >>> import jax
  >>> plant = MJXPlant()
  >>> params = plant.default_params()
  >>> state = fast_jit(plant.reset)(params, jax.random.key(0))   # jitted: one program, not one per operation
  >>> state, obs = fast_jit(plant.step)(params, state, 0.0)
  >>> round(float(obs.force_true_n), 1)     # the preload force, held: k_eq * 6 mm
  7.8
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import sys
import warnings

import mujoco
import numpy as np
import jax
import jax.numpy as jnp
from flax import struct

from .. import _startup, ur10
from ..jit import cpu_compiler_options, fast_jit  # re-exported: the name the README gives
from ..errors import UsageError, check_range
from .base import AxisArmParams, Plant, PlantParams


def _import_mjx():
    """`mujoco.mjx`, without the two lines it prints on stdout when the optional Warp backend is missing.

    MJXPlant runs MJX's JAX implementation only (``impl="jax"``), so Warp is never needed;
    anything else the import prints is passed on.
    """
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        from mujoco import mjx as module
    rest = [line for line in buf.getvalue().splitlines(keepends=True)
            if not line.startswith(("Failed to import warp:", "Failed to import mujoco_warp:"))]
    sys.stdout.write("".join(rest))
    return module


mjx = _import_mjx()

__all__ = [
    "MJXPlant",
    "MJXPhysics",
    "identify_axis_arm",
    "fit_axis_arm",
    "AxisFit",
    "c_reference_rollout",
    "cpu_compiler_options",
    "fast_jit",
]

_UP = (0.0, 0.0, 1.0)

def _user_frame_depth() -> int | None:
    """Frames up to the code that makes the plant, or None where that is softforce's (its jobs use `fast_jit`)."""
    frame, depth = sys._getframe(2), 2  # the frame that called _cpu_fast_path (MJXPlant.__init__)
    while frame is not None and frame.f_globals.get("__name__", "").startswith("softforce.plants"):
        frame, depth = frame.f_back, depth + 1
    if frame is not None and frame.f_globals.get("__name__", "").startswith("softforce."):
        return None
    return depth


def _cpu_fast_path() -> None:
    """For user code: XLA's fast CPU path if JAX has not started, else one warning if it is off on a CPU."""
    depth = _user_frame_depth()
    if depth is None or _startup.fast_cpu_path() or _WARNED or jax.default_backend() != "cpu":
        return
    _WARNED.append(True)
    warnings.warn(
        "MJXPlant on a CPU with XLA's fusion emitters on (JAX ran before the plant was made, or XLA_FLAGS / "
        "SOFTFORCE_XLA_DEFAULTS asks for them): a plain jax.jit of MJX code runs 100-500x slower. Jit it with "
        "softforce.plants.mjx.fast_jit, or make the plant before anything runs in JAX.",
        RuntimeWarning, stacklevel=depth)


_WARNED: list = []  # not empty once the warning was given


@struct.dataclass
class MJXPhysics:
    """State of the MJX arm.

    Attributes:
      data: the `mjx.Data`, its kinematics current with its ``qpos``.
      start_pos_m: tool-tip position held in x and y (world, m): the trial-start pose.
      start_mat: tool-tip orientation held (3, 3).
      sponge_top_z_m: world z of the undeformed sponge top (m).
    """

    data: mjx.Data
    start_pos_m: jax.Array
    start_mat: jax.Array
    sponge_top_z_m: jax.Array


def _step2(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """MuJoCo's mj_step2: actuation, acceleration, constraints, integration."""
    d = mjx.fwd_actuation(m, d)
    d = mjx.fwd_acceleration(m, d)
    if d._impl.efc_J.size == 0:  # no constraint rows: as mjx.forward does
        d = d.replace(qacc=d.qacc_smooth)
    else:
        d = mjx.solve(m, d)
    if m.nsensor:
        d = mjx.sensor_acc(m, d)
    if m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER:
        return mjx.euler(m, d)
    return mjx.implicit(m, d)


def _step1(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """MuJoCo's mj_step1: position and velocity stages (kinematics, inertia, passive, bias)."""
    d = mjx.fwd_position(m, d)
    if m.nsensor:
        d = mjx.sensor_pos(m, d)
    d = mjx.fwd_velocity(m, d)
    if m.nsensor:
        d = mjx.sensor_vel(m, d)
    return d


def _model_digest(m) -> str:
    """SHA-256 of a compiled `mujoco.MjModel` (its MJB bytes): covers the files an MJCF includes and its assets."""
    buf = np.zeros(mujoco.mj_sizeModel(m), np.uint8)
    mujoco.mj_saveModel(m, None, buf)
    return hashlib.sha256(buf.tobytes()).hexdigest()


class MJXPlant(Plant):
    """The UR10 pressing the sponge, simulated in MJX (see the module docstring).

    Args:
      xml_path: MJCF file (default: the packaged ``ur10_sponge.xml``). It must have the joints
        of `softforce.ur10.JOINT_NAMES`, one joint-driven actuator per joint in that order,
        the site ``tool_tip``, a ``home`` keyframe, timestep 2 ms, Euler or implicitfast.
      impl: MJX implementation; ``"jax"`` only (gradients, CPU tests, the split step).
      dls_damping: damping of the least-squares velocity interface (m or rad).
      hold_gain_pos_per_s: P gain holding the tip's x, y at the trial start (1/s).
      hold_gain_rot_per_s: P gain holding the tool orientation (1/s).

    Attributes:
      mj_model: the `mujoco.MjModel` (C engine), for reference runs.
      model: the `mjx.Model`, shared by every environment.
      home_tip_z_m: world z of the tool tip at the home keyframe (m).

    Examples:
      Building the plant loads the MJCF and puts the model on the device; nothing compiles yet
      (the module example steps it):

      >>> plant = MJXPlant(hold_gain_pos_per_s=2.0)
      >>> plant.name, plant.model.nv, plant.hold_gain_pos_per_s
      ('mjx', 6, 2.0)
      >>> MJXPlant(impl="warp")
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: MJXPlant impl must be 'jax' (got 'warp'); allowed: 'jax'
    """

    name = "mjx"

    def __init__(
        self,
        xml_path=None,
        impl: str = "jax",
        *,
        dls_damping: float = 1e-3,
        hold_gain_pos_per_s: float = 5.0,
        hold_gain_rot_per_s: float = 5.0,
    ):
        if impl != "jax":
            raise UsageError(f"MJXPlant impl must be 'jax' (got {impl!r}); allowed: 'jax'")
        _cpu_fast_path()
        check_range("MJXPlant.dls_damping", dls_damping, 0.0, 1.0)
        check_range("MJXPlant.hold_gain_pos_per_s", hold_gain_pos_per_s, 0.0, 50.0)
        check_range("MJXPlant.hold_gain_rot_per_s", hold_gain_rot_per_s, 0.0, 50.0)
        path = ur10.xml_path() if xml_path is None else xml_path
        try:
            m = mujoco.MjModel.from_xml_path(str(path))
        except ValueError as err:
            raise UsageError(f"cannot load MJCF {str(path)!r}: {err}") from err
        self._check_model(m, path)
        self.xml_path = str(path)
        self._model_sha256 = _model_digest(m)
        self.impl = impl
        self.dls_damping = float(dls_damping)
        self.hold_gain_pos_per_s = float(hold_gain_pos_per_s)
        self.hold_gain_rot_per_s = float(hold_gain_rot_per_s)
        self.mj_model = m
        self.model = mjx.put_model(m, impl=impl)
        self.tip_site_id = int(m.site(ur10.TOOL_TIP_SITE).id)
        self.tip_body_id = int(m.site_bodyid[self.tip_site_id])
        self.servo_kp = np.asarray(m.actuator_gainprm[:, 0], dtype=float)
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, m.keyframe("home").id)
        mujoco.mj_forward(m, d)
        self.home_tip_z_m = float(d.site_xpos[self.tip_site_id, 2])
        self._home = mjx.put_data(m, d, impl=impl)
        # A jit of its own inside every program that steps this plant: JAX traces MJX's step once per process
        # and argument types, not once per program (the compiled code is the same: XLA inlines it).
        self._substep_jit = jax.jit(self._mjx_substep)

    def _settings(self) -> tuple:
        """Equal plants: the same compiled model (from any file) and the same settings (`softforce.plants.base.Plant`)."""
        return (self._model_sha256, self.impl, self.dls_damping, self.hold_gain_pos_per_s, self.hold_gain_rot_per_s)

    @staticmethod
    def _check_model(m, path):
        where = f"MJCF {str(path)!r}"
        names = tuple(m.joint(i).name for i in range(m.njnt))
        if names != ur10.JOINT_NAMES or m.nv != 6:
            raise UsageError(f"{where}: joints must be {', '.join(ur10.JOINT_NAMES)} (got {', '.join(names)})")
        trn = [int(m.actuator_trnid[i, 0]) for i in range(m.nu)]
        if m.nu != 6 or trn != list(range(6)) or m.na != 6:
            raise UsageError(f"{where}: needs one intvelocity actuator per joint, in joint order")
        if ur10.TOOL_TIP_SITE not in [m.site(i).name for i in range(m.nsite)]:
            raise UsageError(f"{where}: no site {ur10.TOOL_TIP_SITE!r}")
        if "home" not in [m.key(i).name for i in range(m.nkey)]:
            raise UsageError(f"{where}: no keyframe 'home'")
        if m.opt.integrator not in (mujoco.mjtIntegrator.mjINT_EULER, mujoco.mjtIntegrator.mjINT_IMPLICITFAST):
            raise UsageError(f"{where}: integrator must be Euler or implicitfast")
        if abs(m.opt.timestep * Plant.n_substeps - Plant.dt_s) > 1e-12:
            raise UsageError(f"{where}: timestep must be {Plant.dt_s / Plant.n_substeps} s (got {m.opt.timestep})")

    # -- kinematics helpers -----------------------------------------------------------------------
    def tip_jacobian(self, d: mjx.Data):
        """(jac_pos (3, nv), jac_rot (3, nv)) of the tool tip from the data's (current) kinematics."""
        jacp, jacr = mjx.jac(self.model, d, d.site_xpos[self.tip_site_id], self.tip_body_id)
        return jacp.T, jacr.T

    def joint_command(self, physics: MJXPhysics, v_down_mps):
        """Joint velocity command (rad/s) for a tool speed along world -z (m/s), holding the rest."""
        d = physics.data
        tip_pos = d.site_xpos[self.tip_site_id]
        tip_mat = d.site_xmat[self.tip_site_id].reshape(3, 3)
        jac_pos, jac_rot = self.tip_jacobian(d)
        v_lin, w = ur10.hold_pose_twist(
            tip_pos, tip_mat, physics.start_pos_m, physics.start_mat, v_down_mps,
            self.hold_gain_pos_per_s, self.hold_gain_rot_per_s,
        )
        return ur10.cartesian_to_joint_velocity(jac_pos, jac_rot, v_lin, w, self.dls_damping), jac_pos

    # -- Plant hooks --------------------------------------------------------------------------------
    def _init_physics(self, params: PlantParams) -> MJXPhysics:
        d = self._home
        dtype = d.qpos.dtype
        preload = jnp.asarray(params.preload_depth_m, dtype)
        tip = d.site_xpos[self.tip_site_id]
        sponge_top = tip[2] + preload
        # Warm start: the set-points hold the preload force, kp (act - q) + J^T F = 0.
        _, f0, _ = params.contact.step(params.contact.init_state(preload), preload, self.physics_dt_s)
        jac_pos, _ = self.tip_jacobian(d)
        qfrc = jac_pos.T @ (jnp.asarray(_UP, dtype) * f0)
        act = d.qpos - qfrc / jnp.asarray(self.servo_kp, dtype)
        d = d.replace(act=act.astype(dtype), qfrc_applied=qfrc.astype(dtype), ctrl=jnp.zeros_like(d.ctrl))
        return MJXPhysics(
            data=d,
            start_pos_m=tip,
            start_mat=d.site_xmat[self.tip_site_id].reshape(3, 3),
            sponge_top_z_m=sponge_top,
        )

    def _tool_depth(self, params, physics: MJXPhysics):
        return physics.sponge_top_z_m - physics.data.site_xpos[self.tip_site_id, 2]

    def _physics_substep(self, params, physics: MJXPhysics, v_applied_mps, force_n):
        return self._substep_jit(physics, v_applied_mps, force_n)

    def _mjx_substep(self, physics: MJXPhysics, v_applied_mps, force_n):
        d = physics.data
        dtype = d.qpos.dtype
        qdot, jac_pos = self.joint_command(physics, jnp.asarray(v_applied_mps, dtype))
        qfrc = jac_pos.T @ (jnp.asarray(_UP, dtype) * jnp.asarray(force_n, dtype))
        d = d.replace(ctrl=qdot.astype(dtype), qfrc_applied=qfrc.astype(dtype))
        d = _step1(self.model, _step2(self.model, d))
        return physics.replace(data=d)

    def _physics_finite(self, physics: MJXPhysics) -> jax.Array:
        d = physics.data
        return jnp.all(jnp.isfinite(jnp.concatenate([d.qpos, d.qvel, d.act, d.qacc, d.site_xpos.ravel()])))


# -- identification of the axis plant ---------------------------------------------------------------


@struct.dataclass
class AxisFit:
    """Result of `fit_axis_arm`.

    Attributes:
      params: the identified `AxisArmParams` (output-error least squares).
      equation_error_params: the linear (equation-error) least-squares start (`AxisArmParams`).
      z_rms_m: RMS of axis-model minus MJX depth over the identification runs (m).
      z_max_m: largest absolute depth error (m).
      z_span_m: peak-to-peak depth excursion of the identification runs (m), for scale.
    """

    params: AxisArmParams
    equation_error_params: AxisArmParams
    z_rms_m: float
    z_max_m: float
    z_span_m: float


def identification_inputs(dt_s: float):
    """The identification experiments: per-substep tool speed (m/s) and external force (N).

    Three runs of 1.2 s from rest with no force: (a) velocity steps +10, 0, -10, 0 mm/s of 0.3 s each;
    (b) the same with a constant 15 N push switched on at t = 0; (c) zero velocity and force steps
    0 -> 15 -> 5 -> 20 N. Shapes (3, n).

    Args:
      dt_s: the physics substep (s).

    Returns:
      ``(v_mps, force_n)``: tool speed (m/s, positive presses) and external force (N), each (3, n).

    Examples:
      >>> v, f = identification_inputs(0.002)
      >>> v.shape, float(v.max()), float(f.max())
      ((3, 600), 0.01, 20.0)
    """
    n = int(round(0.3 / dt_s))
    v = np.concatenate([np.full(n, 0.01), np.zeros(n), np.full(n, -0.01), np.zeros(n)])
    f_steps = np.concatenate([np.full(n // 3, 0.0), np.full(n, 15.0), np.full(n, 5.0), np.full(4 * n - n - n - n // 3, 20.0)])
    vs = np.stack([v, v, np.zeros_like(v)])
    fs = np.stack([np.zeros_like(v), np.full_like(v, 15.0), f_steps])
    return vs, fs


def _mjx_open_loop(plant: "MJXPlant", v_mps, force_n):
    """Tool depth (m) after each substep under given per-substep speed and force (no contact law)."""
    params = PlantParams(preload_depth_m=0.0)
    ph0 = plant._init_physics(params)
    z0 = plant._tool_depth(params, ph0)

    def body(ph, x):
        ph = plant._physics_substep(params, ph, x[0], x[1])
        return ph, plant._tool_depth(params, ph)

    run = fast_jit(jax.vmap(lambda v, f: jax.lax.scan(body, ph0, (v, f))[1]))
    dtype = ph0.data.qpos.dtype
    return np.asarray(run(jnp.asarray(v_mps, dtype), jnp.asarray(force_n, dtype)), dtype=float) - float(z0)


def _axis_open_loop(theta, v_mps, force_n, h):
    """The axis plant's substep recursion (softforce.plants.axis) from rest; depth after each substep."""
    m, c, k = theta[0], theta[1], theta[2]

    def body(carry, x):
        z, v, zsp = carry
        zsp = zsp + x[0] * h
        v = (v + h * (k * (zsp - z) - x[1]) / m) / (1.0 + h * c / m)
        z = z + h * v
        return (z, v, zsp), z

    zero = jnp.zeros((), theta.dtype)
    return jax.lax.scan(body, (zero, zero, zero), (v_mps, force_n))[1]


def fit_axis_arm(plant: "MJXPlant", *, iterations: int = 20) -> AxisFit:
    """Identify the axis plant's m, c, k from MJX step responses, by least squares.

    The MJX plant runs the experiments of `identification_inputs` (commanded velocity steps,
    with and without a constant external force, and force steps) open loop, through its own
    velocity interface. The axis model ``m z'' = k (z_sp - z) - c z' - F`` in the axis plant's
    own discretisation (semi-implicit Euler at the substep) is fitted first by linear
    equation-error least squares, ``m (v_n+1 - v_n)/h + c v_n+1 - k (z_sp,n+1 - z_n) = -F_n``
    with ``v`` from differences of the MJX depth, then refined by Gauss-Newton on the
    output error (axis-simulated minus MJX depth, all runs), in log parameters.

    Args:
      plant: an `MJXPlant`.
      iterations: Gauss-Newton iterations of the refinement.

    Returns:
      `AxisFit` (``fit.params`` is the `AxisArmParams` to use).
    """
    h = plant.physics_dt_s
    vs, fs = identification_inputs(h)
    z = _mjx_open_loop(plant, vs, fs)

    # Equation error: linear in (m, c, k).
    rows, rhs = [], []
    for zi, vi, fi in zip(z, vs, fs):
        zz = np.concatenate([[0.0], zi])  # depth before each substep, then after the last
        vel = np.diff(zz) / h  # v_{n+1}
        vel_prev = np.concatenate([[0.0], vel[:-1]])
        zsp = np.cumsum(vi) * h  # z_sp,n+1
        rows.append(np.stack([(vel - vel_prev) / h, vel, -(zsp - zz[:-1])], axis=1))
        rhs.append(-fi)
    A, b = np.concatenate(rows), np.concatenate(rhs)
    theta_eq = np.linalg.lstsq(A, b, rcond=None)[0]

    # Output error, Gauss-Newton in log parameters (float64 on the host data).
    with jax.enable_x64(True):
        vs64, fs64, z64 = (jnp.asarray(x, jnp.float64) for x in (vs, fs, z))

        def residual(log_theta):
            sim = jax.vmap(lambda v, f: _axis_open_loop(jnp.exp(log_theta), v, f, h))(vs64, fs64)
            return (sim - z64).ravel()

        res_jac = jax.jit(lambda p: (residual(p), jax.jacfwd(residual)(p)))
        p = jnp.log(jnp.asarray(np.abs(theta_eq), jnp.float64))
        r, J = res_jac(p)
        cost = float(r @ r)
        lam = 1e-3
        for _ in range(iterations):
            step = jnp.linalg.solve(J.T @ J + lam * jnp.diag(jnp.diag(J.T @ J)), -J.T @ r)
            r_new, J_new = res_jac(p + step)
            c_new = float(r_new @ r_new)
            if c_new < cost:
                p, r, J, cost, lam = p + step, r_new, J_new, c_new, lam * 0.3
            else:
                lam *= 10.0
        theta = np.exp(np.asarray(p))
        r = np.asarray(r)

    def arm(t):
        return AxisArmParams(mass_kg=float(t[0]), damping_ns_per_m=float(t[1]), stiffness_n_per_m=float(t[2]))

    return AxisFit(
        params=arm(theta),
        equation_error_params=arm(theta_eq),
        z_rms_m=float(np.sqrt(np.mean(r * r))),
        z_max_m=float(np.max(np.abs(r))),
        z_span_m=float(np.ptp(z)),
    )


def identify_axis_arm(plant: "MJXPlant") -> AxisArmParams:
    """The axis plant's arm dynamics (m, k, c) identified from the MJX plant (see `fit_axis_arm`).

    Examples:
      >>> import jax
      >>> with jax.enable_x64(True):             # doctest: +SKIP
      ...     arm = identify_axis_arm(MJXPlant())
      >>> round(arm.mass_kg, 2), round(arm.stiffness_n_per_m, -2), round(arm.damping_ns_per_m)  # doctest: +SKIP
      (6.76, 34300.0, 829)
    """
    return fit_axis_arm(plant).params


# -- the same loop on MuJoCo's C engine (numpy), the reference of the MJX plant --------------------


def _np_rotation_error(R, R_ref):
    E = R_ref @ R.T
    v = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    s = np.sqrt(v @ v + 1e-30)
    return v * (np.arctan2(s, 0.5 * (np.trace(E) - 1.0)) / s)


def _np_sponge(law):
    """A numpy step of a `HystereticSponge` (exact contact switch only), for the C reference loop."""
    from ..contact import HystereticSponge

    if not isinstance(law, HystereticSponge) or float(law.smooth_width_m) != 0.0:
        raise UsageError("the C reference loop supports the exact HystereticSponge only (smooth_width_m = 0)")
    k_b = np.asarray(law.k_branch_n_per_m, float)
    tau = np.asarray(law.tau_branch_s, float)
    k_sum = float(law.k_eq_n_per_m) + k_b.sum()

    def step(q, depth, dt):
        s_free = (k_b @ q) / k_sum
        pen = max(depth - s_free, 0.0)
        surface = s_free + pen
        return surface + (q - surface) * np.exp(-dt / tau), k_sum * pen

    return step


def c_reference_rollout(plant: "MJXPlant", params: PlantParams, v_applied_mps, *, contact: bool = True):
    """The MJX plant's loop on MuJoCo's C engine, in numpy: the reference for tests and benchmarks.

    Same warm start, contact coupling, velocity interface and step as `MJXPlant` (float64),
    with ``mujoco.mj_step`` followed by ``mj_kinematics`` + ``mj_comPos`` so the tool tip's
    position and Jacobian are those of the new state. No latency, sensors or faults: feed it the
    applied speeds.

    Args:
      plant: the `MJXPlant` whose MuJoCo model and gains to use.
      params: `PlantParams` (the contact law must be an exact `HystereticSponge`; preload used).
      v_applied_mps: applied tool speed per control period (m/s, positive presses), shape (T,).
      contact: False runs the bare arm (no contact force).

    Returns:
      dict of numpy arrays (T,): ``depth_m`` after each control period, ``force_n`` of its last substep.

    Examples:
      >>> plant = MJXPlant()
      >>> held = c_reference_rollout(plant, plant.default_params(), np.zeros(4))
      >>> held["force_n"].round(1).tolist(), held["depth_m"].round(4).tolist()  # zero command: the preload held
      ([7.8, 7.8, 7.8, 7.8], [0.006, 0.006, 0.006, 0.006])
      >>> pressed = c_reference_rollout(plant, plant.default_params(), np.full(4, 0.01))  # 10 mm/s down
      >>> bool(np.all(np.diff(pressed["force_n"]) > 0))
      True
    """
    m = plant.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.keyframe("home").id)
    mujoco.mj_forward(m, d)
    tip, h = plant.tip_site_id, m.opt.timestep
    preload = float(params.preload_depth_m)
    top = d.site_xpos[tip, 2] + preload
    start_pos, start_mat = d.site_xpos[tip].copy(), d.site_xmat[tip].reshape(3, 3).copy()
    law = params.contact
    sponge = _np_sponge(law)
    q_branch = np.full(np.shape(law.tau_branch_s), max(preload, 0.0))
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jacp, jacr, tip)
    _, f0 = sponge(q_branch.copy(), preload, h)
    f0 = f0 if contact else 0.0
    d.act[:] = d.qpos - jacp.T @ np.array([0.0, 0.0, f0]) / plant.servo_kp
    lim = ur10.JOINT_VELOCITY_LIMITS_RAD_S
    kp_pos, kp_rot, lam = plant.hold_gain_pos_per_s, plant.hold_gain_rot_per_s, plant.dls_damping
    v_applied_mps = np.asarray(v_applied_mps, float)
    depth_out, force_out = np.zeros(len(v_applied_mps)), np.zeros(len(v_applied_mps))
    for t, v in enumerate(v_applied_mps):
        for _ in range(plant.n_substeps):
            depth = top - d.site_xpos[tip, 2]
            q_branch, force = sponge(q_branch, depth, h)
            force = force if contact else 0.0
            mujoco.mj_jacSite(m, d, jacp, jacr, tip)
            tip_pos, tip_mat = d.site_xpos[tip], d.site_xmat[tip].reshape(3, 3)
            v_lin = kp_pos * (start_pos - tip_pos) * np.array([1.0, 1.0, 0.0]) + np.array([0.0, 0.0, -v])
            w = kp_rot * _np_rotation_error(tip_mat, start_mat)
            J = np.vstack([jacp, jacr])
            qdot = J.T @ np.linalg.solve(J @ J.T + lam**2 * np.eye(6), np.concatenate([v_lin, w]))
            qdot = qdot / max(np.max(np.abs(qdot) / lim), 1.0)
            d.ctrl[:] = qdot
            d.qfrc_applied[:] = jacp.T @ np.array([0.0, 0.0, force])
            mujoco.mj_step(m, d)
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
        depth_out[t] = top - d.site_xpos[tip, 2]
        force_out[t] = force
    return {"depth_m": depth_out, "force_n": force_out}
