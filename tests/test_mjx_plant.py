"""The MJX plant: against MuJoCo's C engine, against the axis plant, batching, health flags, gradients.

Compilation dominates (each distinct MJX program compiles in 5-10 s on 2 cores with `fast_jit`),
so the module compiles four: the float64 reset and rollout (reused by every single-environment run
here, inside ``jax.enable_x64(True)``; the flag is never flipped globally), the axis plant's rollout,
and one vmapped reset-and-rollout for the batch. The float32 (default dtype) MJX batch is
tests/test_faults.py's `mjx_run`; the module doctest of `softforce.plants.mjx` steps it singly.

Measured tolerances (2-core CPU, mujoco 3.17.0, jax 0.10.2, float64; 3 s press/release profile
with a contact loss; docs/plants.md):

* MJX vs the same loop on MuJoCo's C engine: depth 1.7e-15 m, force 4.8e-12 N (asserted: 1e-10 m, 1e-7 N).
* axis plant (identified parameters) vs MJX: depth 1.0e-5 m, force 0.031 N (asserted: 2e-5 m, 0.1 N).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softforce.contact import default_sponge
from softforce.errors import UsageError
from softforce.plants import AxisPlant, PlantParams, make_plant
from softforce.plants.base import STATUS_DIVERGED, STATUS_NONFINITE, AxisArmParams
from softforce.plants.mjx import MJXPlant, c_reference_rollout, fast_jit, fit_axis_arm
from softforce.sensors import SensorParams

DT = 0.008


def press_release_profile():
    """3 s of commanded tool speed (m/s): a press/release sinusoid, a press, a hold, a retraction
    that loses contact, and a re-press."""
    t = np.arange(375) * DT
    v = np.where(t < 1.0, 0.006 * np.sin(2 * np.pi * t), 0.0)
    v += np.where((t >= 1.0) & (t < 1.5), 0.008, 0.0)
    v += np.where((t >= 2.0) & (t < 2.5), -0.020, 0.0)
    v += np.where(t >= 2.5, 0.010, 0.0)
    return v


def _np(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def _strong(params):
    """Every leaf a (strongly typed) array, so that parameters built either way share one compilation."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.asarray(x).dtype), params)


def _rollout(plant):
    return fast_jit(lambda p, s, v: jax.lax.scan(lambda s, v: plant.step(p, s, v), s, v))


@pytest.fixture(scope="module")
def x64():
    """Float64 runs of the MJX plant (one compilation), the C reference and the axis plant."""
    v = press_release_profile()
    out = {"v": v}
    with jax.enable_x64(True):
        plant = MJXPlant()
        params = _strong(PlantParams(sensor=SensorParams.ideal(), latency_steps=0))
        roll, reset = _rollout(plant), fast_jit(plant.reset)
        s0 = reset(params, jax.random.key(0))
        state, out["mjx"] = roll(params, s0, jnp.asarray(v))
        out["mjx"], out["qpos"] = _np(out["mjx"]), np.asarray(state.physics.data.qpos)
        out["zero"] = _np(roll(params, s0, jnp.zeros_like(jnp.asarray(v)))[1])
        v_nan = v.copy()
        v_nan[100] = np.nan
        out["nan"] = _np(roll(params, s0, jnp.asarray(v_nan))[1])
        v_big = v.copy()
        v_big[50:] = 1.0e3
        out["absurd"] = _np(roll(params, s0, jnp.asarray(v_big))[1])
        out["c"] = c_reference_rollout(plant, params, v)
        axis = AxisPlant()
        sa = axis.reset(params, jax.random.key(0))
        out["axis"] = _np(_rollout(axis)(params, sa, jnp.asarray(v))[1])
        out["home_tip_z"] = plant.home_tip_z_m
        out["plant"], out["roll"], out["reset"] = plant, roll, reset
    return out


def test_mjx_matches_mujoco_c_engine(x64):
    o, c = x64["mjx"], x64["c"]
    assert np.ptp(c["depth_m"]) > 5e-3  # the profile moves the tool several mm
    np.testing.assert_allclose(o.depth_m, c["depth_m"], rtol=0, atol=1e-10)
    np.testing.assert_allclose(o.force_true_n, c["force_n"], rtol=0, atol=1e-7)


def test_axis_plant_matches_mjx(x64):
    o, a = x64["mjx"], x64["axis"]
    assert not np.all(o.contact)  # the retraction loses contact: both regimes covered
    np.testing.assert_allclose(a.z_m, o.z_m, rtol=0, atol=2e-5)
    np.testing.assert_allclose(a.force_n, o.force_n, rtol=0, atol=0.1)


def test_zero_command_holds_the_preload_force(x64):
    o = x64["zero"]
    assert np.all(o.status == 0)
    assert o.force_true_n[0] == pytest.approx(default_sponge().k_eq_n_per_m * 0.006, rel=1e-6)
    np.testing.assert_allclose(o.force_n, 0.0, atol=1e-6)  # no initial transient
    np.testing.assert_allclose(o.z_m, 0.0, atol=1e-9)


def test_healthy_run_is_finite_and_ok(x64):
    o = x64["mjx"]
    assert np.all(o.status == 0)
    for leaf in jax.tree_util.tree_leaves(o):
        assert np.all(np.isfinite(leaf))
    assert np.all(np.isfinite(x64["qpos"]))


def test_nan_command_is_flagged_never_nan(x64):
    o = x64["nan"]
    assert np.all(o.status[:100] == 0) and np.all(o.status[100:] & STATUS_NONFINITE)
    for leaf in jax.tree_util.tree_leaves(o):
        assert np.all(np.isfinite(leaf))


def test_absurd_velocity_is_flagged_never_nan(x64):
    o = x64["absurd"]
    assert o.status[-1] & STATUS_DIVERGED
    for leaf in jax.tree_util.tree_leaves(o):
        assert np.all(np.isfinite(leaf))


@pytest.fixture(scope="module")
def batch(x64):
    """A vmapped batch of 3 cells (sponges, preloads and sensor keys differ) and each cell run alone
    through the x64 fixture's compiled single-environment reset and rollout (float64)."""
    with jax.enable_x64(True):
        plant = x64["plant"]
        base = plant.default_params()  # noisy sensors: the keys matter
        sponge = base.contact
        params = base.replace(
            contact=sponge.replace(k_eq_n_per_m=jnp.array([1300.0, 1900.0, 900.0])),
            preload_depth_m=jnp.array([0.006, 0.008, 0.004]),
        )
        axes = jax.tree_util.tree_map(lambda _: None, base)
        axes = axes.replace(contact=axes.contact.replace(k_eq_n_per_m=0), preload_depth_m=0)
        keys = jax.random.split(jax.random.key(1), 3)
        v = jnp.asarray(x64["v"])
        vb = jnp.stack([v, 0.5 * v, -0.5 * v], axis=1)  # (T, 3)
        step_b = jax.vmap(plant.step, in_axes=(axes, 0, 0))

        def batched(p, k, v):
            s = jax.vmap(plant.reset, in_axes=(axes, 0))(p, k)
            return jax.lax.scan(lambda s, v: step_b(p, s, v), s, v)[1]

        ob = fast_jit(batched)(params, keys, vb)
        singles = []
        for i in range(3):
            p_i = _strong(jax.tree_util.tree_map(lambda x, ax: x if ax is None else x[i], params, axes))
            singles.append(_np(x64["roll"](p_i, x64["reset"](p_i, keys[i]), vb[:, i])[1]))
    return _np(ob), singles


def test_batch_invariance(batch):
    ob, singles = batch
    for i, o in enumerate(singles):
        np.testing.assert_allclose(ob.z_m[:, i], o.z_m, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ob.force_n[:, i], o.force_n, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(ob.status[:, i], o.status)
    assert np.all(ob.status == 0) and np.all(np.isfinite(ob.force_n))
    # Different cells really differ.
    assert np.abs(ob.force_true_n[0, 1] - ob.force_true_n[0, 0]) > 1.0


def test_constructor_errors():
    with pytest.raises(UsageError, match="allowed: 'jax'"):
        MJXPlant(impl="warp")
    with pytest.raises(UsageError, match="cannot load MJCF"):
        MJXPlant(xml_path="/nonexistent/ur10.xml")
    with pytest.raises(UsageError, match="dls_damping"):
        MJXPlant(dls_damping=-1.0)
    assert make_plant("mjx").name == "mjx"


def test_mjx_plants_are_equal_by_their_model_file_and_settings(x64, tmp_path):
    plant = x64["plant"]
    assert MJXPlant() == plant and hash(MJXPlant()) == hash(plant)
    assert MJXPlant(dls_damping=2e-3) != plant and plant != AxisPlant()
    xml = tmp_path / "ur10.xml"  # another file, the same model: the same plant
    text = open(plant.xml_path, encoding="utf-8").read()
    xml.write_text(text.replace("<mujoco", "<!-- a copy -->\n<mujoco", 1), encoding="utf-8")
    assert MJXPlant(xml_path=xml) == plant
    assert 'armature="2.0"' in text  # one joint's armature changed: another model, another plant
    xml.write_text(text.replace('armature="2.0"', 'armature="2.5"', 1), encoding="utf-8")
    assert MJXPlant(xml_path=xml) != plant


@pytest.mark.slow
def test_grad_wrt_contact_stiffness_matches_finite_differences():
    with jax.enable_x64(True):
        plant = MJXPlant()
        params = PlantParams(contact=default_sponge(smooth=True), sensor=SensorParams.ideal(), latency_steps=0)
        v = jnp.full(10, 0.005)

        def final_force(k_eq):
            p = params.replace(contact=params.contact.replace(k_eq_n_per_m=k_eq))
            s = plant.reset(p, jax.random.key(0))
            _, o = jax.lax.scan(lambda s, v: plant.step(p, s, v), s, v)
            return o.force_true_n[-1]

        vg = fast_jit(jax.value_and_grad(final_force))
        k, eps = 1300.0, 0.1
        f0, g = vg(k)
        fd = (vg(k + eps)[0] - vg(k - eps)[0]) / (2 * eps)
        assert float(f0) > 5.0 and np.isfinite(float(g))
        assert float(g) == pytest.approx(float(fd), rel=1e-6)


@pytest.mark.slow
def test_identification_reproduces_the_axis_defaults():
    with jax.enable_x64(True):
        fit = fit_axis_arm(MJXPlant())
    d = AxisArmParams()
    assert fit.params.mass_kg == pytest.approx(d.mass_kg, rel=0.01)
    assert fit.params.stiffness_n_per_m == pytest.approx(d.stiffness_n_per_m, rel=0.01)
    assert fit.params.damping_ns_per_m == pytest.approx(d.damping_ns_per_m, rel=0.01)
    assert fit.z_rms_m < 1e-5 and fit.z_max_m < 5e-5
