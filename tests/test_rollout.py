"""Closed loop on the axis plant: safety, health flags, batch invariance, determinism, trials back to back."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softforce import trajectories as tr
from softforce.control import Controller, PIController, PIParams
from softforce.plants import STATUS_NONFINITE, STATUS_PROTECTIVE_STOP, AxisPlant
from softforce.rollout import SafetyLimits, rollout, rollout_trials

N = 400
PLANT = AxisPlant()
PARAMS = PLANT.default_params()
REF = tr.sinusoid(3.0, 0.25, n_samples=N)


@jax.jit
def _pi(kp, ki, key):
    return rollout(PLANT, PARAMS, PIController(), PIParams(kp, ki), key, force_ref=REF)


def test_pi_tracks_and_is_deterministic():
    a = _pi(3e-3, 3e-2, jax.random.key(1))
    b = _pi(3e-3, 3e-2, jax.random.key(1))
    np.testing.assert_array_equal(a.trace.force_n, b.trace.force_n)
    e = a.trace.force_ref_n - a.trace.force_n
    assert float(jnp.mean(e[100:] ** 2)) < 0.5
    assert int(a.status) == 0 and int(a.stop_step) == -1


def test_batch_invariance():
    kp = jnp.array([5e-4, 1e-3, 2e-3])
    keys = jax.random.split(jax.random.key(0), 3)
    batch = jax.jit(jax.vmap(lambda kp, k: rollout(PLANT, PARAMS, PIController(), PIParams(kp, 1e-2), k, force_ref=REF)))(kp, keys)
    single = _pi(kp[1], 1e-2, keys[1])
    np.testing.assert_allclose(batch.trace.force_n[1], single.trace.force_n, atol=1e-6)
    np.testing.assert_allclose(batch.trace.z_m[1], single.trace.z_m, atol=1e-9)


def test_velocity_clamp_and_protective_stop():
    out = jax.jit(lambda k: rollout(PLANT, PARAMS, PIController(), PIParams(0.5, 0.0), k,
                                    force_ref=tr.sinusoid(30.0, 0.2, n_samples=N),
                                    safety=SafetyLimits(max_speed_mps=0.02, max_force_n=15.0)))(jax.random.key(0))
    v = np.asarray(out.trace.v_cmd_mps)
    assert np.all(np.abs(v) <= 0.02 + 1e-9)
    assert int(out.status) & STATUS_PROTECTIVE_STOP
    stop = int(out.stop_step)
    assert 0 <= stop < N
    assert np.all(v[stop + 1 :] == 0.0)
    assert np.all(np.isfinite(np.asarray(out.trace.force_n)))


class _NaNController(Controller):
    name = "nan"

    def init(self, params, key):
        return jnp.zeros(())

    def step(self, params, state, inp):
        return state, jnp.where(inp.step >= 50, jnp.nan, 0.0)


def test_nan_is_flagged_with_first_step_not_propagated():
    out = jax.jit(lambda k: rollout(PLANT, PARAMS, _NaNController(), None, k, force_ref=REF))(jax.random.key(0))
    assert int(out.status) & STATUS_NONFINITE
    assert int(out.first_bad_step) == 50
    for name in ["force_n", "z_m", "force_true_n", "depth_m"]:
        assert np.all(np.isfinite(np.asarray(getattr(out.trace, name)))), name


def test_trials_back_to_back_carry_sponge_memory():
    refs = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), tr.study_force_reference("step", "old", n_samples=600))
    out = jax.jit(lambda k: rollout_trials(PLANT, PARAMS, PIController(), PIParams(1e-3, 1e-2), k, force_refs=refs))(jax.random.key(0))
    assert out.trace.force_n.shape == (2, 600)
    # The second trial starts from the first one's end, re-zeroed: measured z near 0 but true depth carried over.
    assert abs(float(out.trace.z_m[1, 0])) < 1e-3
    assert float(out.trace.depth_m[1, 0]) == pytest.approx(float(out.trace.depth_m[0, -1]), abs=1e-4)
