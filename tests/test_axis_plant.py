"""The axis plant: equilibrium at reset, latency, vmapped domain randomisation, faults survived."""

import jax
import jax.numpy as jnp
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


@jax.jit
def _hold(params, key):
    def body(s, _):
        s, o = PLANT.step(params, s, 0.0)
        return s, o

    return jax.lax.scan(body, PLANT.reset(params, key), None, length=200)[1]


def test_reset_is_static_equilibrium():
    obs = _hold(IDEAL, jax.random.key(0))
    assert np.max(np.abs(np.asarray(obs.z_m))) < 1e-6
    assert np.max(np.abs(np.asarray(obs.force_n))) < 0.05
    assert np.all(np.asarray(obs.contact))


def test_latency_delays_response():
    def first_move(latency):
        p = IDEAL.replace(latency_steps=latency)
        s = PLANT.reset(p, jax.random.key(0))
        zs = []
        for _ in range(8):
            s, o = PLANT.step(p, s, 0.01)
            zs.append(float(o.z_m))
        return int(np.argmax(np.abs(np.array(zs)) > 1e-6))

    assert first_move(4) - first_move(0) == 4


def test_vmap_over_sponges_matches_single():
    scales = jnp.array([0.5, 1.0, 1.5])
    c = IDEAL.contact
    batch = jax.vmap(lambda s: IDEAL.replace(contact=c.replace(k_eq_n_per_m=c.k_eq_n_per_m * s)))(scales)
    ref = tr.sinusoid(3.0, 0.25, n_samples=300)
    f = jax.vmap(lambda p: rollout(PLANT, p, PIController(), PIParams(1e-3, 1e-2), jax.random.key(0), force_ref=ref).trace.force_n)
    out = jax.jit(f)(batch)
    single = jax.jit(lambda p: rollout(PLANT, p, PIController(), PIParams(1e-3, 1e-2), jax.random.key(0), force_ref=ref).trace.force_n)(IDEAL)
    np.testing.assert_allclose(out[1], single, atol=1e-6)
    assert not np.allclose(out[0], out[2])


FAULTS = {
    "force dropouts": FaultParams(force_dropout_prob=0.2),
    "force spikes": FaultParams(force_spike_prob=0.02, force_spike_n=8.0),
    "latency jitter": FaultParams(latency_jitter_prob=0.3),
    "sponge slides": FaultParams(slide_step=150, slide_m=0.003),
    "stiffer sponge": FaultParams(swap_step=150, swap_stiffness_factor=3.0),
    "contact loss": FaultParams(loss_step=150, loss_samples=60, loss_m=0.02),
}


@pytest.mark.parametrize("name", list(FAULTS))
def test_faults_are_survived(name):
    p = PLANT.default_params().replace(faults=FAULTS[name])
    ref = tr.sinusoid(3.0, 0.25, n_samples=400)
    out = jax.jit(lambda p: rollout(PLANT, p, PIController(), PIParams(2e-3, 2e-2), jax.random.key(1), force_ref=ref))(p)
    for field in ("force_n", "z_m", "v_cmd_mps", "force_true_n"):
        assert np.all(np.isfinite(np.asarray(getattr(out.trace, field))))
    assert np.all(np.abs(np.asarray(out.trace.v_cmd_mps)) <= 0.05 + 1e-9)
    assert int(out.status) & 3 == 0  # no NaN, no divergence (a protective stop is allowed)
    if name == "contact loss":
        assert not np.all(np.asarray(out.trace.contact[150:210]))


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
