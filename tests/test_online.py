"""The online loop reproduces the jitted rollout sample for sample; the actor-critic learns or is frozen."""

import jax
import numpy as np

from softforce import trajectories as tr
from softforce.control import ActorCriticController, ActorCriticParams, PIController, PIParams
from softforce.online import OnlineController, SimulatedRobot, run
from softforce.plants import AxisPlant
from softforce.rollout import rollout

REF = tr.sinusoid(3.0, 0.25, n_samples=120)


def test_online_loop_matches_rollout():
    plant = AxisPlant()
    params = plant.default_params()
    key = jax.random.key(4)
    k_plant, k_ctrl = jax.random.split(key)
    ref_out = rollout(plant, params, PIController(), PIParams(1e-3, 1e-2), key, force_ref=REF)
    robot = SimulatedRobot(plant, params, seed=0)
    robot.state = plant.reset(params, k_plant)
    ctrl = OnlineController(PIController(), PIParams(1e-3, 1e-2))
    log = run(robot, ctrl, REF)
    np.testing.assert_allclose(log["force_n"], np.asarray(ref_out.trace.force_n), atol=1e-6)
    np.testing.assert_allclose(log["v_cmd_mps"], np.asarray(ref_out.trace.v_cmd_mps), atol=1e-9)


def test_actor_critic_learning_switch():
    ctrl = ActorCriticController()
    frozen = OnlineController(ctrl, ActorCriticParams(actor_lr=1e-9), learn=False)
    w0 = np.asarray(frozen.state.actor_w).copy()
    run(SimulatedRobot(seed=1), frozen, REF)
    np.testing.assert_array_equal(np.asarray(frozen.state.actor_w), w0)
    learning = OnlineController(ctrl, ActorCriticParams(actor_lr=1e-9), learn=True)
    run(SimulatedRobot(seed=1), learning, REF)
    assert not np.array_equal(np.asarray(learning.state.critic_w), w0)
