"""Closed loop on the axis plant: safety, health flags, batch invariance, determinism, trials back to back."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import softforce as sf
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
    """One PI rollout; pass the gains as Python floats (`float(kp[1])`) so that every call shares one program."""
    return rollout(PLANT, PARAMS, PIController(), PIParams(kp, ki), key, force_ref=REF)


@jax.jit
def _pi_vmapped(pp, gains, keys, refs):
    """jax.vmap of `rollout` over plant parameters, gains, keys and references: one program for
    `test_batch_invariance` and `test_rollout_batch_equals_vmapped_rollout` (3 environments each)."""
    return jax.vmap(lambda p, c, k, r: rollout(PLANT, p, PIController(), c, k, force_ref=r))(pp, gains, keys, refs)


def _stack(*trees):
    """The trees stacked leaf by leaf on a new first axis, in numpy (no eager jnp programs)."""
    return jax.tree_util.tree_map(lambda *x: np.stack([np.asarray(v) for v in x]), *trees)


def test_pi_tracks_and_is_deterministic():
    a = _pi(3e-3, 3e-2, jax.random.key(1))
    b = _pi(3e-3, 3e-2, jax.random.key(1))
    np.testing.assert_array_equal(a.trace.force_n, b.trace.force_n)
    e = np.asarray(a.trace.force_ref_n) - np.asarray(a.trace.force_n)
    assert float(np.mean(e[100:] ** 2)) < 0.5
    assert int(a.status) == 0 and int(a.stop_step) == -1


def test_batch_invariance():
    kp = np.float32([5e-4, 1e-3, 2e-3])
    keys = jax.random.split(jax.random.key(0), 3)
    # Only kp and the key differ between the environments.
    batch = _pi_vmapped(_stack(PARAMS, PARAMS, PARAMS), PIParams(kp, np.full(3, 1e-2, np.float32)), keys, _stack(REF, REF, REF))
    single = _pi(float(kp[1]), 1e-2, keys[1])
    np.testing.assert_allclose(np.asarray(batch.trace.force_n)[1], single.trace.force_n, atol=1e-6)
    np.testing.assert_allclose(np.asarray(batch.trace.z_m)[1], single.trace.z_m, atol=1e-9)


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
    ref = tr.study_force_reference("step", "old", n_samples=600)
    refs = _stack(ref, ref)
    out = jax.jit(lambda k: rollout_trials(PLANT, PARAMS, PIController(), PIParams(1e-3, 1e-2), k, force_refs=refs))(jax.random.key(0))
    assert out.trace.force_n.shape == (2, 600)
    # The second trial starts from the first one's end, re-zeroed: measured z near 0 but true depth carried over.
    z, depth = np.asarray(out.trace.z_m), np.asarray(out.trace.depth_m)
    assert abs(float(z[1, 0])) < 1e-3
    assert float(depth[1, 0]) == pytest.approx(float(depth[0, -1]), abs=1e-4)


def _close(a, b, rtol=1e-5, atol=1e-6):
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves(b)):
        assert np.shape(x) == np.shape(y), jax.tree_util.keystr(path)
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        np.testing.assert_allclose(np.asarray(x, float), np.asarray(y, float), rtol=rtol, atol=atol, err_msg=jax.tree_util.keystr(path))


def test_rollout_batch_equals_vmapped_rollout():
    """The batch-inside loop gives what jax.vmap of rollout gives (to float32 rounding): gains, sponge
    parameters and references per environment, and a shared reference."""
    from softforce.rollout import batch_axes, rollout_batch

    keys = jax.random.split(jax.random.key(4), 3)
    gains = PIParams(np.float32([5e-4, 1e-3, 2e-3]), np.float32([1e-2, 3e-2, 1e-3]))
    pp = jax.tree_util.tree_map(
        lambda a: np.stack([a, a * 1.2, a * 0.8]) if np.issubdtype(np.asarray(a).dtype, np.floating) else np.stack([a] * 3),
        jax.device_get(PARAMS))
    refs = jax.tree_util.tree_map(lambda a: np.stack([a, 2 * a, -a]), jax.device_get(REF))
    want = _pi_vmapped(pp, gains, keys, refs)
    got = jax.jit(lambda p, c, k, r: rollout_batch(PLANT, p, PIController(), c, k, in_axes=(0, 0), force_ref=r))(pp, gains, keys, refs)
    _close(want, got)
    assert got.trace.force_n.shape == (3, N) and got.status.shape == (3,)
    shared = jax.jit(lambda c, k: rollout_batch(PLANT, PARAMS, PIController(), c, k, in_axes=(None, batch_axes(c, "kp_mps_per_n")),
                                                force_ref=REF))(PIParams(gains.kp_mps_per_n, 1e-2), keys)
    _close(np.asarray(shared.trace.force_n)[1], _pi(float(gains.kp_mps_per_n[1]), 1e-2, keys[1]).trace.force_n)


def test_rollout_trials_batch_equals_vmapped_rollout_trials():
    from softforce.control import ActorCriticController, ActorCriticParams
    from softforce.rollout import batch_axes, rollout_trials_batch

    ctrl = ActorCriticController()
    params = ActorCriticParams(actor_lr=np.float32([1e-9, 1e-8]), critic_lr=np.float32([1e-4, 1e-5]))
    ax = batch_axes(params, "actor_lr", "critic_lr")
    refs = jax.tree_util.tree_map(lambda x: np.stack([x[:300], x[:300]]), jax.device_get(REF))
    keys = jax.random.split(jax.random.key(2), 2)
    want = jax.jit(jax.vmap(lambda c, k: rollout_trials(PLANT, PARAMS, ctrl, c, k, force_refs=refs), in_axes=(ax, 0)))(params, keys)
    got = jax.jit(lambda c, k: rollout_trials_batch(PLANT, PARAMS, ctrl, c, k, in_axes=(None, ax), force_refs=refs))(params, keys)
    _close(want, got, rtol=1e-4)
    assert got.trace.force_n.shape == (2, 2, 300) and got.status.shape == (2, 2)
    per_env = jax.tree_util.tree_map(lambda x: np.stack([x, 0.5 * x]), refs)
    got2 = jax.jit(lambda c, k: rollout_trials_batch(PLANT, PARAMS, ctrl, c, k, in_axes=(None, ax), force_refs=per_env))(params, keys)
    _close(np.asarray(got.trace.force_n)[0], np.asarray(got2.trace.force_n)[0], rtol=1e-4)
    assert not np.allclose(np.asarray(got.trace.force_ref_n)[1], np.asarray(got2.trace.force_ref_n)[1])


def test_batch_axes_names_a_wrong_field():
    from softforce.rollout import batch_axes

    with pytest.raises(ValueError, match="has no field 'kp'"):
        batch_axes(PIParams(1e-3, 1e-2), "kp")


@pytest.mark.parametrize("change, message", [
    (dict(pp=lambda pp: pp.replace(latency_steps=100)), "PlantParams.latency_steps must be in [0, 7]"),
    (dict(pp=lambda pp: pp.replace(contact=pp.contact.replace(k_eq_n_per_m=-1300.0))), "k_eq_n_per_m"),
    (dict(pp=lambda pp: pp.replace(faults=pp.faults.replace(force_dropout_prob=2.0))), "force_dropout_prob must be in [0.0, 1.0]"),
    (dict(gains=sf.PIParams(-5e-4, 5e-3)), "PIParams.kp_mps_per_n must be in [0.0, 1.0]"),
    (dict(safety=sf.SafetyLimits(max_speed_mps=-0.05)), "SafetyLimits.max_speed_mps must be > 0.0"),
    (dict(n_steps=0), "n_steps must be a whole number of samples >= 1"),
    (dict(n_steps=5000), "fewer than n_steps=5000"),
    (dict(gains=sf.PParams(1e-3)), "PIController takes PIParams, not PParams"),
], ids=lambda c: next(iter(c)) if isinstance(c, dict) else "")
def test_a_rollout_refuses_implausible_parameters_before_it_runs(change, message):
    """Every entry point checks the concrete parameters it is given (traced ones are the caller's to check)."""
    plant = sf.AxisPlant()
    pp = change.get("pp", lambda p: p)(plant.default_params())
    gains = change.get("gains", sf.PIParams(5e-4, 5e-3))
    ref = sf.trajectories.study_force_reference("sinusoid", "old", n_samples=3300)
    kw = dict(safety=change.get("safety", sf.SafetyLimits()))
    key = jax.random.key(0)
    with pytest.raises(sf.UsageError, match=re.escape(message)):
        sf.rollout(plant, pp, sf.PIController(), gains, key, force_ref=ref, n_steps=change.get("n_steps", 100), **kw)
    if "n_steps" not in change:
        with pytest.raises(sf.UsageError, match=re.escape(message)):
            sf.rollout_batch(plant, pp, sf.PIController(), gains, jax.random.split(key, 2), force_ref=ref, n_steps=100, **kw)
        with pytest.raises(sf.UsageError, match=re.escape(message)):
            sf.rollout_trials(plant, pp, sf.PIController(), gains, key, force_refs=jax.tree_util.tree_map(
                lambda a: a[None, :100], ref), **kw)


def test_batched_gains_of_another_size_than_the_keys_are_a_usage_error():
    """rollout_batch and rollout_trials_batch with gains for 3 environments and 4 keys: JAX's ValueError before."""
    plant = sf.AxisPlant()
    gains = sf.PIParams(jnp.full((3,), 5e-4), jnp.full((3,), 5e-3))
    keys = jax.random.split(jax.random.key(0), 4)
    ref = sf.trajectories.study_force_reference("step", "old", n_samples=20)
    message = "the batch has 4 environments (keys has shape (4,)), but a batched argument has another size"
    with pytest.raises(sf.UsageError, match=re.escape(message)):
        sf.rollout_batch(plant, plant.default_params(), sf.PIController(), gains, keys, in_axes=(None, 0), force_ref=ref)
    with pytest.raises(sf.UsageError, match=re.escape(message)):
        sf.rollout_trials_batch(plant, plant.default_params(), sf.PIController(), gains, keys, in_axes=(None, 0),
                                force_refs=jax.tree_util.tree_map(lambda a: a[None], ref))
