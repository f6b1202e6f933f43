"""Contact-law invariants (hypothesis), gradients vs finite differences, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from softforce import contact
from softforce.errors import UsageError

DT = 0.008
LAWS = [contact.default_sponge(), contact.default_sponge(smooth=True), contact.KelvinVoigt(), contact.HuntCrossley()]
_sim = jax.jit(lambda law, d: contact.simulate_indentation(law, d, DT))


def _random_depth(seed, n=300):
    rng = np.random.default_rng(seed)
    steps = rng.normal(0, 2e-4, n)
    return np.clip(np.cumsum(steps) + 0.004, -0.01, 0.02)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), law_i=st.integers(0, len(LAWS) - 1))
def test_force_never_negative_and_finite(seed, law_i):
    out = _sim(LAWS[law_i], jnp.asarray(_random_depth(seed)))
    assert np.all(np.isfinite(out.force)) and np.all(np.asarray(out.force) >= 0)


@settings(max_examples=20, deadline=None)
@given(amp_mm=st.floats(1.0, 8.0), freq=st.floats(0.05, 1.0))
def test_loop_energy_loss_nonnegative_and_in_band(amp_mm, freq):
    """A slow press-release cycle loses energy (20-40 % at the default sponge near 0.1 Hz)."""
    n = int(round(1 / freq / DT))
    t = np.arange(3 * n) * DT
    d = amp_mm * 1e-3 * (1 - np.cos(2 * np.pi * freq * t)) / 2
    f = np.asarray(_sim(LAWS[0], jnp.asarray(d)).force)[-n:]
    dd = np.diff(d[-n:])
    fm = 0.5 * (f[1:] + f[:-1])
    w_in = np.sum(fm * dd * (dd > 0))
    w_out = -np.sum(fm * dd * (dd < 0))
    assert w_in - w_out >= -1e-6 * w_in
    if 0.05 <= freq <= 0.2:
        assert 0.2 <= (w_in - w_out) / w_in <= 0.4


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), depth_mm=st.floats(-5.0, 15.0), law_i=st.integers(0, len(LAWS) - 1))
def test_continuity(seed, depth_mm, law_i):
    """At any sponge state the force is Lipschitz in the depth: no jump at the contact switch."""
    law = LAWS[law_i]
    state = law.init_state(jnp.asarray(_random_depth(seed, 1)[0]))
    h = 1e-7
    d = depth_mm * 1e-3
    _, f0, _ = law.step(state, jnp.asarray(d), DT)
    _, f1, _ = law.step(state, jnp.asarray(d + h), DT)
    assert abs(float(f1) - float(f0)) <= 0.05  # a jump would be O(1) N whatever h is


def test_default_magnitude_and_slow_recovery():
    sponge = contact.default_sponge()
    t = np.arange(int(20 / DT)) * DT
    d = 0.006 * (1 - np.cos(2 * np.pi * 0.1 * t)) / 2
    assert 8.0 <= float(np.max(_sim(sponge, jnp.asarray(d)).force)) <= 13.0  # about 10 N at 6 mm

    def recovery_time(hold_s):
        nh = int(hold_s / DT)
        depth = np.concatenate([np.full(nh, 0.006), np.full(int(30 / DT), -0.01)])
        s = np.asarray(_sim(sponge, jnp.asarray(depth)).surface)[nh:]
        below = np.nonzero(s < 0.001)[0]
        return below[0] if below.size else len(s)

    assert recovery_time(1.0) < recovery_time(10.0) < recovery_time(60.0)


def test_loses_contact_on_fast_retraction_and_regains_smoothly():
    sponge = contact.default_sponge()
    n = 400
    d = np.concatenate([np.full(n, 0.006), np.linspace(0.006, 0.0, 25), np.full(50, 0.0), np.linspace(0.0, 0.006, 200)])
    out = _sim(sponge, jnp.asarray(d), )
    f = np.asarray(out.force)
    assert np.any(f[n + 25 : n + 75] == 0.0)  # surface still compressed: no contact
    assert f[-1] > 1.0
    assert np.max(np.abs(np.diff(f[n + 75 :]))) < 0.5


@pytest.mark.parametrize("law_i", range(len(LAWS)))
def test_eager_call_is_the_jitted_call_bit_for_bit(law_i):
    """Called eagerly, `simulate_indentation` runs the program a jitted caller gets (the law's parameters
    and dt are arguments in both, never constants folded at compile time): the same bits."""
    d = _random_depth(law_i)
    eager = contact.simulate_indentation(LAWS[law_i], d, DT)
    traced = jax.jit(contact.simulate_indentation)(LAWS[law_i], d, DT)
    np.testing.assert_array_equal(eager.force, traced.force)
    np.testing.assert_array_equal(eager.surface, traced.surface)


def test_shapes_vmap_batches_of_models_and_depths():
    d = jnp.asarray(np.stack([_random_depth(i, 50) for i in range(3)]))
    out = contact.simulate_indentation(LAWS[0], d, DT)
    assert out.force.shape == d.shape and out.surface.shape == d.shape
    k = jnp.array([1000.0, 1300.0, 1600.0])
    batch = jax.vmap(lambda k: contact.HystereticSponge(k_eq_n_per_m=k))(k)
    f = jax.vmap(lambda law, dd: contact.simulate_indentation(law, dd, DT).force)(batch, d)
    assert f.shape == d.shape
    np.testing.assert_allclose(f[1], out.force[1], rtol=1e-6)


@pytest.mark.parametrize("field", ["k_eq_n_per_m", "tau_slow"])
def test_gradient_matches_finite_differences(field):
    with jax.enable_x64(True):
        d = jnp.asarray(_random_depth(3, 120), dtype=jnp.float64)
        base = contact.HystereticSponge(
            k_eq_n_per_m=jnp.float64(1300.0),
            k_branch_n_per_m=jnp.array([900.0, 600.0, 600.0], jnp.float64),
            tau_branch_s=jnp.array([0.1, 1.0, 10.0], jnp.float64),
            smooth_width_m=jnp.float64(2e-4),
        )

        def loss(x):
            law = base.replace(k_eq_n_per_m=x) if field == "k_eq_n_per_m" else base.replace(tau_branch_s=base.tau_branch_s.at[2].set(x))
            return jnp.sum(contact.simulate_indentation(law, d, DT).force ** 2)

        x0 = jnp.float64(1300.0 if field == "k_eq_n_per_m" else 10.0)
        g = jax.grad(loss)(x0)
        h = 1e-4 * x0
        fd = (loss(x0 + h) - loss(x0 - h)) / (2 * h)
        np.testing.assert_allclose(float(g), float(fd), rtol=1e-5)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"k_eq_n_per_m": -1.0}, "k_eq_n_per_m must be > 0"),
        ({"tau_branch_s": jnp.array([0.1, -1.0, 10.0])}, "tau_branch_s must be > 0"),
        ({"k_branch_n_per_m": jnp.array([1.0, 2.0])}, "same shape"),
    ],
)
def test_bad_parameters_raise(kwargs, match):
    with pytest.raises(UsageError, match=match):
        contact.simulate_indentation(contact.HystereticSponge(**kwargs), jnp.zeros(5), DT)


def test_bad_dt_and_depth_raise():
    with pytest.raises(UsageError, match=r"dt \(s\) must be in \(0.0, 1.0\]"):
        contact.simulate_indentation(contact.default_sponge(), jnp.zeros(5), 0.0)
    with pytest.raises(UsageError, match=r"dt \(s\) must be in"):
        contact.simulate_indentation(contact.default_sponge(), jnp.zeros(5), 8.0)  # ms given as s
    with pytest.raises(UsageError, match=r"depth reaches 6 m, beyond the 0.1 m of any sponge: is it in mm\?"):
        contact.simulate_indentation(contact.default_sponge(), jnp.full(5, 6.0), DT)
    with pytest.raises(UsageError, match="depth has no samples"):
        contact.simulate_indentation(contact.default_sponge(), jnp.zeros(0), DT)
    with pytest.raises(UsageError, match="initial_depth_m"):
        contact.simulate_indentation(contact.default_sponge(), jnp.zeros(5), DT, initial_depth_m=float("nan"))
    with pytest.raises(UsageError, match="finite"):
        contact.simulate_indentation(contact.default_sponge(), jnp.array([0.0, jnp.nan]), DT)
    with pytest.raises(UsageError, match="KelvinVoigt, HuntCrossley or HystereticSponge"):
        contact.simulate_indentation("sponge", jnp.zeros(5), DT)
