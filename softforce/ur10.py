"""The UR10 (CB3): constants, DH forward kinematics and the Cartesian velocity interface.

Everything about the arm that is not MuJoCo lives here: the Denavit-Hartenberg table
published by Universal Robots, joint names and limits, the site names of
``assets/ur10_sponge.xml``, a numpy forward kinematics (`dh_fk`, the reference the
MJCF is tested against) and the JAX velocity interface the MJX plant drives the arm
through (`cartesian_to_joint_velocity`, `hold_pose_twist`).

Joint angles follow the real robot's convention: a joint vector logged from a real
UR10 gives the same flange pose through `dh_fk` and through the MJCF.

Examples:
  >>> import numpy as np
  >>> T = dh_fk(HOME_Q)
  >>> (np.round(T[:3, 2], 6) + 0.0).tolist()      # flange z axis: the tool points straight down
  [0.0, 0.0, -1.0]
  >>> joint_index("elbow")
  2
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .errors import UsageError

__all__ = [
    "DH_D_M",
    "DH_A_M",
    "DH_ALPHA_RAD",
    "JOINT_NAMES",
    "JOINT_VELOCITY_LIMITS_RAD_S",
    "JOINT_EFFORT_LIMITS_NM",
    "LINK_MASSES_KG",
    "HOME_Q",
    "FLANGE_SITE",
    "TOOL_TIP_SITE",
    "TOOL_LENGTH_M",
    "SENSOR_LENGTH_M",
    "XML_NAME",
    "xml_path",
    "joint_index",
    "joint_limit",
    "dh_fk",
    "dh_frames",
    "tool_tip_fk",
    "rotation_error",
    "hold_pose_twist",
    "cartesian_to_joint_velocity",
]

# -- Universal Robots' DH table of the UR10 (CB3), standard DH: T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i).
DH_D_M = np.array([0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922])
DH_A_M = np.array([0.0, -0.612, -0.5723, 0.0, 0.0, 0.0])
DH_ALPHA_RAD = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])

JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
JOINT_VELOCITY_LIMITS_RAD_S = np.array([2.094, 2.094, 3.1416, 3.1416, 3.1416, 3.1416])
JOINT_EFFORT_LIMITS_NM = np.array([330.0, 330.0, 150.0, 56.0, 56.0, 56.0])
#: base, shoulder, upper arm, forearm, wrist 1, wrist 2, wrist 3 (kg).
LINK_MASSES_KG = np.array([4.0, 7.778, 12.93, 3.87, 1.96, 1.96, 0.202])

#: Home: upper arm vertical, forearm horizontal, tool pointing straight down; the
#: keyframe ``home`` of the MJCF (rad).
HOME_Q = np.array([0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])

FLANGE_SITE = "flange"
TOOL_TIP_SITE = "tool_tip"
#: Optoforce sensor body between flange and tool (m, along the flange z axis).
SENSOR_LENGTH_M = 0.031
#: Poking tool, from the sensor face to the tip (m).
TOOL_LENGTH_M = 0.10

XML_NAME = "ur10_sponge.xml"


def xml_path() -> Path:
    """Path of ``ur10_sponge.xml``, from an installed wheel or from the checkout."""
    from .assets import asset_path

    return asset_path(XML_NAME)


def joint_index(name: str) -> int:
    """Index (0..5) of a joint by name; raises `UsageError` naming the allowed names."""
    if name not in JOINT_NAMES:
        raise UsageError(f"unknown UR10 joint {name!r}; allowed: {', '.join(JOINT_NAMES)}")
    return JOINT_NAMES.index(name)


def joint_limit(name: str) -> tuple[float, float]:
    """(velocity limit rad/s, effort limit N m) of a joint by name.

    Examples:
      >>> joint_limit("elbow")
      (3.1416, 150.0)
    """
    i = joint_index(name)
    return float(JOINT_VELOCITY_LIMITS_RAD_S[i]), float(JOINT_EFFORT_LIMITS_NM[i])


def _dh(theta, d, a, alpha):
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def dh_frames(q) -> np.ndarray:
    """All DH frames 0..6 in the base frame, shape (7, 4, 4) (frame 6 is the flange)."""
    q = np.asarray(q, dtype=float)
    if q.shape != (6,):
        raise UsageError(f"q must have shape (6,) (one angle per joint, rad); got {q.shape}")
    frames = [np.eye(4)]
    for i in range(6):
        frames.append(frames[-1] @ _dh(q[i], DH_D_M[i], DH_A_M[i], DH_ALPHA_RAD[i]))
    return np.stack(frames)


def dh_fk(q) -> np.ndarray:
    """Flange pose (4x4 homogeneous, m) in the robot base frame from UR's DH table.

    Args:
      q: joint angles (6,) in rad, the real robot's convention.

    Returns:
      T (4, 4): rotation and position (m) of DH frame 6 (the flange).

    Examples:
      >>> import numpy as np
      >>> np.round(dh_fk(HOME_Q)[:3, 3], 4).tolist()     # flange at home (m)
      [-0.688, -0.1639, 0.6471]
    """
    return dh_frames(q)[-1]


def tool_tip_fk(q) -> np.ndarray:
    """Tool-tip pose (4x4): the flange frame moved along its z by sensor + tool length (m).

    Examples:
      >>> import numpy as np
      >>> T = tool_tip_fk(HOME_Q)
      >>> np.round(T[:3, 3], 4).tolist(), np.round(T[:3, 2], 6).tolist() == [0.0, 0.0, -1.0]
      ([-0.688, -0.1639, 0.5161], True)
    """
    T = dh_fk(q).copy()
    T[:3, 3] += T[:3, 2] * (SENSOR_LENGTH_M + TOOL_LENGTH_M)
    return T


# -- Cartesian velocity interface (JAX) ---------------------------------------------------------


def rotation_error(R, R_ref):
    """Rotation vector (rad, world frame) that turns `R` into `R_ref`: log(R_ref R^T).

    Small-angle accurate and smooth (uses the skew part, exact direction, angle via atan2).

    Examples:
      >>> import numpy as np
      >>> c, s = np.cos(0.1), np.sin(0.1)
      >>> Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])   # 0.1 rad about z
      >>> [round(float(v), 6) for v in rotation_error(np.eye(3), Rz)]
      [0.0, 0.0, 0.1]
    """
    E = R_ref @ R.T
    v = 0.5 * jnp.stack([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    s = jnp.sqrt(jnp.sum(v * v) + 1e-30)
    c = 0.5 * (jnp.trace(E) - 1.0)
    angle = jnp.arctan2(s, c)
    return v * (angle / s)


def hold_pose_twist(tip_pos, tip_mat, start_pos, start_mat, v_down_mps, gain_pos_per_s, gain_rot_per_s):
    """The tool twist that presses along world -z while holding x, y and orientation.

    Args:
      tip_pos: tool-tip position (3,) in world (m).
      tip_mat: its rotation matrix (3, 3).
      start_pos: position held (3,) in world (m), the trial-start position.
      start_mat: rotation held (3, 3), the trial-start orientation.
      v_down_mps: commanded tool speed along world -z (m/s, positive presses down).
      gain_pos_per_s: P gain on the x/y drift (1/s).
      gain_rot_per_s: P gain on the orientation error (1/s).

    Returns:
      (v_lin (3,) m/s, w (3,) rad/s) in world.
    """
    dxy = (start_pos - tip_pos) * jnp.array([1.0, 1.0, 0.0])
    v_lin = gain_pos_per_s * dxy + jnp.array([0.0, 0.0, -1.0]) * v_down_mps
    w = gain_rot_per_s * rotation_error(tip_mat, start_mat)
    return v_lin, w


def cartesian_to_joint_velocity(jac_pos, jac_rot, v_lin, w, damping, qdot_max=None):
    """Joint velocities for a tool twist: damped least squares, clamped to the velocity limits.

    ``qdot = J^T (J J^T + damping^2 I)^-1 [v_lin; w]`` on the 6xN tool Jacobian
    ``J = [jac_pos; jac_rot]``. If a joint would exceed its limit, the whole vector is
    scaled down (the Cartesian direction is kept).

    Args:
      jac_pos: (3, nv) positional Jacobian of the tool point (m/rad).
      jac_rot: (3, nv) rotational Jacobian (rad/rad).
      v_lin: (3,) commanded linear velocity (m/s, world).
      w: (3,) commanded angular velocity (rad/s, world).
      damping: DLS damping (>= 0; 1e-3 is ample away from singularities).
      qdot_max: (nv,) joint velocity limits (rad/s); default the UR10's.

    Returns:
      qdot (nv,) in rad/s.

    Examples:
      >>> import numpy as np
      >>> jac_pos, jac_rot = np.eye(3, 6), np.eye(3, 6, k=3)   # a toy 6-joint Jacobian
      >>> qdot = cartesian_to_joint_velocity(jac_pos, jac_rot, np.array([0.0, 0.0, -0.01]), np.zeros(3), 1e-3)
      >>> [round(float(v), 6) for v in qdot]
      [0.0, 0.0, -0.01, 0.0, 0.0, 0.0]
    """
    J = jnp.concatenate([jac_pos, jac_rot], axis=0)
    twist = jnp.concatenate([jnp.asarray(v_lin), jnp.asarray(w)])
    A = J @ J.T + (damping**2) * jnp.eye(6, dtype=J.dtype)
    qdot = J.T @ jnp.linalg.solve(A, twist)
    limit = jnp.asarray(JOINT_VELOCITY_LIMITS_RAD_S if qdot_max is None else qdot_max, dtype=qdot.dtype)
    ratio = jnp.max(jnp.abs(qdot) / limit)
    return qdot / jnp.maximum(ratio, 1.0)
