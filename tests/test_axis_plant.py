"""The axis plant: equilibrium at reset, latency, vmapped domain randomisation, bad parameters (faults: test_faults.py)."""

import functools

import jax
import numpy as np
import pytest

from softforce import trajectories as tr
from softforce.control import PIController, PIParams
from softforce.errors import UsageError
from softforce.plants import AxisPlant, PlantParams
from softforce.rollout import rollout
from softforce.sensors import FaultParams, SensorParams

PLANT = AxisPlant()
IDEAL = PLANT.default_params().replace(sensor=SensorParams.ideal())


@functools.partial(jax.jit, static_argnums=0)
def _constant_command(plant, params, key, v_mps):
    """200 samples of a constant commanded speed (m/s) from reset: one compilation for every test here.

    The plant is a static argument: an equal plant reuses the program
    (`test_plants_with_the_same_settings_are_equal_and_share_compiled_programs`)."""
    def body(s, _):
        s, o = plant.step(params, s, v_mps)
        return s, o

    return jax.lax.scan(body, plant.reset(params, key), None, length=200)[1]


def test_reset_is_static_equilibrium():
    obs = _constant_command(PLANT, IDEAL, jax.random.key(0), 0.0)
    assert np.max(np.abs(np.asarray(obs.z_m))) < 1e-6
    assert np.max(np.abs(np.asarray(obs.force_n))) < 0.05
    assert np.all(np.asarray(obs.contact))


def test_latency_delays_response():
    def first_move(latency):
        zs = np.asarray(_constant_command(PLANT, IDEAL.replace(latency_steps=latency), jax.random.key(0), 0.01).z_m)[:8]
        return int(np.argmax(np.abs(zs) > 1e-6))

    assert first_move(4) - first_move(0) == 4


def test_vmap_over_sponges_matches_single():
    c = IDEAL.contact
    sponges = [jax.device_get(IDEAL.replace(contact=c.replace(k_eq_n_per_m=c.k_eq_n_per_m * s))) for s in (0.5, 1.0, 1.5)]
    batch = jax.tree_util.tree_map(lambda *x: np.stack(x), *sponges)  # every leaf batched, built in numpy
    ref = tr.sinusoid(3.0, 0.25, n_samples=300)
    f = jax.vmap(lambda p: rollout(PLANT, p, PIController(), PIParams(1e-3, 1e-2), jax.random.key(0), force_ref=ref).trace.force_n)
    out = np.asarray(jax.jit(f)(batch))
    single = jax.jit(lambda p: rollout(PLANT, p, PIController(), PIParams(1e-3, 1e-2), jax.random.key(0), force_ref=ref).trace.force_n)(IDEAL)
    np.testing.assert_allclose(out[1], single, atol=1e-6)
    assert not np.allclose(out[0], out[2])


@pytest.mark.parametrize(
    "params, match",
    [
        (PlantParams(latency_steps=9), "latency_steps must be in"),
        (PlantParams(preload_depth_m=-0.001), "preload_depth_m must be in"),
        (PlantParams(sensor=SensorParams(force_noise_std_n=-1.0)), "force_noise_std_n"),
        (PlantParams(faults=FaultParams(force_dropout_prob=2.0)), "force_dropout_prob"),
    ],
)
def test_bad_params_raise(params, match):
    with pytest.raises(UsageError, match=match):
        PLANT.validate(params)


def test_plants_with_the_same_settings_are_equal_and_share_compiled_programs():
    """Plants compare and hash by their settings, so a program cached or jitted for one plant serves an equal one."""
    from softforce._cache import compile_stats

    class Tuned(AxisPlant):  # an __init__ of its own may keep state: equal only to itself
        def __init__(self, gain):
            self.gain = gain

    assert AxisPlant() == PLANT and hash(AxisPlant()) == hash(PLANT) and {PLANT: 1}[AxisPlant()] == 1
    assert Tuned(1.0) != Tuned(1.0) and Tuned(1.0) != PLANT
    key = jax.random.key(0)
    first = _constant_command(PLANT, IDEAL, key, 0.0)  # compiled here or by an earlier test of this file
    before = compile_stats()
    again = _constant_command(AxisPlant(), IDEAL, key, 0.0)
    assert (compile_stats() - before).programs == 0
    np.testing.assert_array_equal(again.force_n, first.force_n)
