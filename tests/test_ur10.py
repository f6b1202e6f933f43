"""The UR10 model: MJCF vs UR's DH kinematics, the cell's geometry, servos, and the velocity interface.

Everything here runs on MuJoCo's C engine or eager JAX: no MJX compilation, a few seconds.
"""

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from softforce import ur10
from softforce.assets import asset_path
from softforce.errors import UsageError


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_path(str(ur10.xml_path()))


def _home_data(m):
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.keyframe("home").id)
    mujoco.mj_forward(m, d)
    return d


def test_asset_finder():
    assert ur10.xml_path() == asset_path("ur10_sponge.xml")
    assert ur10.xml_path().is_file()


def test_dh_fk_matches_mjcf_flange_for_random_joint_vectors(model):
    d = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    flange, tip = model.site(ur10.FLANGE_SITE).id, model.site(ur10.TOOL_TIP_SITE).id
    for q in rng.uniform(-2 * np.pi, 2 * np.pi, size=(25, 6)):
        d.qpos[:] = q
        mujoco.mj_kinematics(model, d)
        T = ur10.dh_fk(q)
        np.testing.assert_allclose(d.site_xpos[flange], T[:3, 3], atol=1e-6)
        np.testing.assert_allclose(d.site_xmat[flange].reshape(3, 3), T[:3, :3], atol=1e-6)
        np.testing.assert_allclose(d.site_xpos[tip], ur10.tool_tip_fk(q)[:3, 3], atol=1e-6)


def test_joint_names_limits_efforts_masses(model):
    assert tuple(model.joint(i).name for i in range(model.njnt)) == ur10.JOINT_NAMES
    assert tuple(model.actuator(i).name for i in range(model.nu)) == ur10.JOINT_NAMES
    np.testing.assert_allclose(model.actuator_ctrlrange[:, 1], ur10.JOINT_VELOCITY_LIMITS_RAD_S)
    np.testing.assert_allclose(model.actuator_ctrlrange[:, 0], -ur10.JOINT_VELOCITY_LIMITS_RAD_S)
    np.testing.assert_allclose(model.actuator_forcerange[:, 1], ur10.JOINT_EFFORT_LIMITS_NM)
    np.testing.assert_allclose(model.jnt_actfrcrange[:, 1], ur10.JOINT_EFFORT_LIMITS_NM)
    assert np.all(model.actuator_dyntype == mujoco.mjtDyn.mjDYN_INTEGRATOR)  # intvelocity
    assert np.all(model.actuator_actlimited)
    names = ["base_link", "shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link"]
    np.testing.assert_allclose([model.body(n).mass[0] for n in names], ur10.LINK_MASSES_KG)
    assert 0.08 <= model.body("ft_sensor").mass[0] <= 0.12
    assert np.all(model.dof_armature > 0)
    assert np.all(model.body_gravcomp[model.body("shoulder_link").id:] == 1.0)
    assert np.all(model.jnt_actgravcomp)


def test_options_and_collisions_off(model):
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert model.opt.timestep == pytest.approx(0.002)
    assert np.all(model.geom_contype == 0) and np.all(model.geom_conaffinity == 0)


def test_home_tool_down_tip_on_sponge_top(model):
    d = _home_data(model)
    tip = model.site(ur10.TOOL_TIP_SITE).id
    np.testing.assert_allclose(d.qpos, ur10.HOME_Q, atol=1e-12)
    np.testing.assert_allclose(d.site_xmat[tip].reshape(3, 3)[:, 2], [0, 0, -1], atol=1e-12)
    sponge = model.geom("sponge").id
    top = d.geom_xpos[sponge][2] + model.geom_size[sponge][2]
    assert d.site_xpos[tip][2] == pytest.approx(top, abs=1e-6)
    np.testing.assert_allclose(d.geom_xpos[sponge][:2], d.site_xpos[tip][:2], atol=1e-6)
    assert 2 * model.geom_size[sponge][1] == pytest.approx(0.070)
    tool = model.geom(model.body("tool").geomadr[0])
    assert 2 * tool.size[0] == pytest.approx(0.020) and 2 * tool.size[1] == pytest.approx(0.10)


def test_gravity_is_compensated(model):
    d = _home_data(model)
    for _ in range(500):  # 1 s, zero command, no load
        mujoco.mj_step(model, d)
    np.testing.assert_allclose(d.qpos, ur10.HOME_Q, atol=1e-9)


def test_servo_holds_20n_with_sub_mm_error_and_fast_response(model):
    """A 20 N push up on the tip: static deflection < 1 mm, settled within 0.2 s."""
    d = _home_data(model)
    tip = model.site(ur10.TOOL_TIP_SITE).id
    z0 = d.site_xpos[tip][2]
    jacp = np.zeros((3, model.nv))
    zs = []
    for _ in range(500):
        mujoco.mj_jacSite(model, d, jacp, None, tip)
        d.qfrc_applied[:] = jacp.T @ np.array([0.0, 0.0, 20.0])
        mujoco.mj_step(model, d)
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        zs.append(d.site_xpos[tip][2] - z0)
    zs = np.array(zs)
    assert 0.0 < zs[-1] < 1e-3
    assert np.all(np.abs(zs[100:] - zs[-1]) < 0.05 * zs[-1])  # settled after 0.2 s: tens of rad/s


def test_unknown_joint_names_raise():
    assert ur10.joint_index("wrist_2") == 4
    assert ur10.joint_limit("shoulder_lift") == (2.094, 330.0)
    with pytest.raises(UsageError, match="allowed: shoulder_pan, shoulder_lift, elbow, wrist_1, wrist_2, wrist_3"):
        ur10.joint_index("wrist_4")
    with pytest.raises(UsageError, match="shape"):
        ur10.dh_fk(np.zeros(5))


def _tip_jacobian(model, q):
    d = mujoco.MjData(model)
    d.qpos[:] = q
    mujoco.mj_forward(model, d)
    jacp, jacr = np.zeros((3, 6)), np.zeros((3, 6))
    mujoco.mj_jacSite(model, d, jacp, jacr, model.site(ur10.TOOL_TIP_SITE).id)
    return jacp, jacr


def test_dls_tracks_the_twist(model):
    jacp, jacr = _tip_jacobian(model, ur10.HOME_Q)
    v, w = np.array([0.001, -0.002, -0.01]), np.array([0.003, 0.0, -0.002])
    qdot = np.asarray(ur10.cartesian_to_joint_velocity(jnp.asarray(jacp), jnp.asarray(jacr), v, w, 1e-4))
    np.testing.assert_allclose(jacp @ qdot, v, atol=1e-8)
    np.testing.assert_allclose(jacr @ qdot, w, atol=1e-8)


def test_dls_clamps_to_velocity_limits_keeping_direction(model):
    jacp, jacr = _tip_jacobian(model, ur10.HOME_Q)
    v, w = np.array([0.0, 0.0, -50.0]), np.zeros(3)  # absurd: 50 m/s down
    qdot = np.asarray(ur10.cartesian_to_joint_velocity(jnp.asarray(jacp), jnp.asarray(jacr), v, w, 1e-3))
    assert np.all(np.abs(qdot) <= ur10.JOINT_VELOCITY_LIMITS_RAD_S * (1 + 1e-6))
    assert np.max(np.abs(qdot) / ur10.JOINT_VELOCITY_LIMITS_RAD_S) == pytest.approx(1.0, rel=1e-6)
    twist = np.concatenate([jacp @ qdot, jacr @ qdot])
    np.testing.assert_allclose(twist / np.linalg.norm(twist), [0, 0, -1, 0, 0, 0], atol=1e-5)  # DLS bias ~3e-6


def test_rotation_error_and_hold_twist():
    a = 0.1
    Rz = jnp.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(ur10.rotation_error(Rz, jnp.eye(3)), [0, 0, -a], atol=1e-6)
    np.testing.assert_allclose(ur10.rotation_error(jnp.eye(3), Rz), [0, 0, a], atol=1e-6)
    pos, R = jnp.array([0.1, 0.2, 0.3]), jnp.eye(3)
    v_lin, w = ur10.hold_pose_twist(pos, R, pos, R, 0.004, 5.0, 5.0)
    np.testing.assert_allclose(v_lin, [0, 0, -0.004], atol=1e-7)
    np.testing.assert_allclose(w, 0.0, atol=1e-7)
    v_lin, _ = ur10.hold_pose_twist(pos + jnp.array([0.001, 0.0, 0.005]), R, pos, R, 0.0, 5.0, 5.0)
    np.testing.assert_allclose(v_lin, [-0.005, 0, 0], atol=1e-7)  # x drift pulled back, z free
