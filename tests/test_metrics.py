"""Tests of softforce.metrics on synthetic signals with answers computed by hand."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softforce import metrics as mt
from softforce import trajectories as tr
from softforce.errors import UsageError

ONSETS = np.array([1000, 2000, 3000])


def _first_order_tracking(reference, tau_samples):
    """Force of a discrete first-order lag: e[n + 1] = a e[n] while the reference is constant, a = exp(-1/tau)."""
    a = math.exp(-1.0 / tau_samples)
    force = np.zeros_like(reference)
    for n in range(1, len(reference)):
        force[n] = force[n - 1] + (1.0 - a) * (reference[n - 1] - force[n - 1])
    return force


# ----------------------------------------------------------------------------- force_mse


def test_force_mse_known_value_and_mask():
    force = np.array([1.0, 2.0, 4.0, 0.0])
    ref = np.array([1.0, 1.0, 1.0, 1.0])
    assert float(mt.force_mse(force, ref)) == pytest.approx((0 + 1 + 9 + 1) / 4)
    mask = np.array([True, True, False, True])
    assert float(mt.force_mse(force, ref, mask)) == pytest.approx(2 / 3)
    assert np.isnan(float(mt.force_mse(force, ref, np.zeros(4, bool))))


def test_force_mse_batch_broadcast_jit_vmap():
    ref = np.sin(np.linspace(0, 6, 50))
    force = np.stack([ref, ref + 1.0, ref - 2.0])
    expected = np.array([0.0, 1.0, 4.0])
    np.testing.assert_allclose(mt.force_mse(force, ref), expected, atol=1e-6)
    np.testing.assert_allclose(jax.jit(mt.force_mse)(force, ref), expected, atol=1e-6)
    np.testing.assert_allclose(jax.vmap(mt.force_mse, in_axes=(0, None))(force, ref), expected, atol=1e-6)
    mask = np.ones((3, 50), bool)
    mask[1, 25:] = False
    np.testing.assert_allclose(jax.jit(mt.force_mse)(force, ref, mask), expected, atol=1e-6)
    np.testing.assert_allclose(mt.force_mse(force.T, ref[:, None], axis=0), expected, atol=1e-6)


def test_force_mse_shape_mismatch():
    with pytest.raises(UsageError, match="shapes must broadcast"):
        mt.force_mse(np.zeros(5), np.zeros(4))
    with pytest.raises(UsageError, match="mask"):
        mt.force_mse(np.zeros(5), np.zeros(5), np.ones(3, bool))


# ----------------------------------------------------------------------------- step_metrics


def test_first_order_response_on_study_steps():
    # e = 5 a^k after each onset (a = exp(-1/20)); |e| < 1 first at k > 20 ln 5 = 32.19, i.e. k = 33.
    tau = 20.0
    ref = np.asarray(tr.study_force_reference("step", "old").value, dtype=np.float64)
    force = _first_order_tracking(ref, tau)
    assert abs(ref - force)[1032] > 1.0 > abs(ref - force)[1033]  # the hand computation, checked
    m = mt.step_metrics(force, ref, tr.study_step_onsets())
    np.testing.assert_array_equal(m.transition_samples, [33, 33, 33])
    np.testing.assert_array_equal(m.settled, [True, True, True])
    assert float(m.transition_mean) == 33.0
    # Steady state: k = 33 .. L - 1 of each segment (L = 1000, 1000, 300), e^2 = 25 a^(2k), a geometric sum.
    a2 = math.exp(-2.0 / tau)
    sums = [25.0 * (a2**33 - a2**L) / (1.0 - a2) for L in (1000, 1000, 300)]
    count = (1000 - 33) + (1000 - 33) + (300 - 33)
    assert int(m.steady_state_samples) == count
    assert float(m.steady_state_mse) == pytest.approx(sum(sums) / count, rel=1e-3)
    settle = mt.step_metrics(force, ref, ONSETS, mode="settle")  # monotone: same answer
    np.testing.assert_array_equal(settle.transition_samples, [33, 33, 33])


def test_threshold_changes_transition():
    tau = 20.0
    ref = np.asarray(tr.square_step(5.0, 0.0625).value, dtype=np.float64)
    force = _first_order_tracking(ref, tau)
    m = mt.step_metrics(force, ref, ONSETS, threshold_n=0.5)  # k > 20 ln 10 = 46.05
    np.testing.assert_array_equal(m.transition_samples, [47, 47, 47])


def test_never_settles():
    ref = np.asarray(tr.square_step(5.0, 0.0625).value)
    force = np.where(ref > 0, 0.0, -5.0)  # always 5 N off
    m = mt.step_metrics(force, ref, ONSETS)
    np.testing.assert_array_equal(m.transition_samples, [1000, 1000, 300])
    np.testing.assert_array_equal(m.settled, [False, False, False])
    assert float(m.transition_mean) == pytest.approx(2300 / 3)
    assert int(m.steady_state_samples) == 0 and np.isnan(float(m.steady_state_mse))


def test_settles_immediately():
    ref = np.asarray(tr.square_step(5.0, 0.0625).value)
    force = ref + 0.5
    m = mt.step_metrics(force, ref, ONSETS)
    np.testing.assert_array_equal(m.transition_samples, [0, 0, 0])
    assert bool(m.settled.all())
    assert int(m.steady_state_samples) == 2300
    assert float(m.steady_state_mse) == pytest.approx(0.25)


def test_first_entry_versus_settle():
    # One segment from onset 2: |e| = 5, 3, 0.5 (enters), 1.5 (leaves), 0.2, 0.1, 0.0, 0.0.
    e = np.array([0.0, 0.0, 5.0, 3.0, 0.5, 1.5, 0.2, 0.1, 0.0, 0.0])
    ref = np.zeros(10)
    force = ref - e
    first = mt.step_metrics(force, ref, [2])
    settle = mt.step_metrics(force, ref, [2], mode="settle")
    assert first.transition_samples.tolist() == [2] and bool(first.settled[0])
    assert settle.transition_samples.tolist() == [4] and bool(settle.settled[0])
    # Steady state pools e from the end of the transition: first entry includes the 1.5 N excursion.
    assert float(first.steady_state_mse) == pytest.approx((0.25 + 2.25 + 0.04 + 0.01) / 6)
    assert float(settle.steady_state_mse) == pytest.approx((0.04 + 0.01) / 4)
    # Out of the band at the last sample of its segment: "settle" never settles, "first_entry" did.
    force2 = force.copy()
    force2[9] = -2.0
    s2 = mt.step_metrics(force2, ref, [2], mode="settle")
    assert s2.transition_samples.tolist() == [8] and not bool(s2.settled[0])
    assert mt.step_metrics(force2, ref, [2]).transition_samples.tolist() == [2]


def test_censored_at_next_onset_and_onset_zero():
    # Step 1 (onset 0) would enter the band only after the next onset (5): censored at 5 samples.
    e = np.array([4.0, 4.0, 4.0, 4.0, 4.0, 4.0, 0.5, 0.5])
    m = mt.step_metrics(np.zeros(8), e, [0, 5])
    assert m.transition_samples.tolist() == [5, 1]
    assert m.settled.tolist() == [False, True]
    assert int(m.steady_state_samples) == 2 and float(m.steady_state_mse) == pytest.approx(0.25)


def test_step_metrics_jit_vmap_traced_onsets():
    ref = np.asarray(tr.square_step(5.0, 0.0625).value, dtype=np.float32)
    forces = np.stack([_first_order_tracking(ref, tau) for tau in (10.0, 20.0)]).astype(np.float32)
    expected = [math.floor(tau * math.log(5.0)) + 1 for tau in (10.0, 20.0)]  # 17, 33
    fn = jax.jit(mt.step_metrics, static_argnames="mode")
    out = jax.vmap(fn, in_axes=(0, None, None))(forces, ref, jnp.asarray(ONSETS))
    np.testing.assert_array_equal(out.transition_samples, [[e] * 3 for e in expected])
    assert out.steady_state_mse.shape == (2,)
    eager = mt.step_metrics(forces[0], ref, ONSETS)
    np.testing.assert_allclose(out.steady_state_mse[0], eager.steady_state_mse, rtol=1e-6)
    # Threshold as a traced, vmapped parameter.
    thr = jnp.array([1.0, 0.5])
    by_thr = jax.vmap(lambda t: mt.step_metrics(forces[1], ref, ONSETS, t).transition_samples)(thr)
    np.testing.assert_array_equal(by_thr[:, 0], [33, 47])
    settle = fn(forces[1], ref, ONSETS, mode="settle")
    np.testing.assert_array_equal(settle.transition_samples, [33, 33, 33])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(onsets=[]), "non-empty"),
        (dict(onsets=[[1, 2]]), "1-D"),
        (dict(onsets=[3, 3]), "strictly increasing"),
        (dict(onsets=[5, 2]), "strictly increasing"),
        (dict(onsets=[2, 10]), r"\[0, 10\)"),
        (dict(onsets=[-1]), r"\[0, 10\)"),
        (dict(onsets=[1.5]), "integer"),
        (dict(onsets=[2], threshold_n=0.0), "threshold_n must be > 0"),
        (dict(onsets=[2], mode="last"), "mode must be one of 'first_entry', 'settle'"),
    ],
)
def test_step_metrics_validation(kwargs, match):
    with pytest.raises(UsageError, match=match):
        mt.step_metrics(np.zeros(10), np.zeros(10), **kwargs)


def test_step_metrics_shape_validation():
    with pytest.raises(UsageError, match="1-D of the same length"):
        mt.step_metrics(np.zeros((2, 10)), np.zeros((2, 10)), [2])
    with pytest.raises(UsageError, match="1-D of the same length"):
        mt.step_metrics(np.zeros(10), np.zeros(9), [2])
    with pytest.raises(UsageError, match="integer"):
        jax.jit(lambda o: mt.step_metrics(jnp.zeros(10), jnp.zeros(10), o))(jnp.array([1.0]))


# ----------------------------------------------------------------------------- count_events


@pytest.mark.parametrize(
    "flags, expected, expected_no_initial",
    [
        ([], 0, 0),
        ([False, False], 0, 0),
        ([True, True, True], 1, 0),
        ([False, True, True, False, True, False], 2, 2),
        ([True, False, True, False, True], 3, 2),
        ([0, 1, 0, 1, 1], 2, 2),
    ],
)
def test_count_events(flags, expected, expected_no_initial):
    assert int(mt.count_events(np.asarray(flags, dtype=bool))) == expected
    assert int(mt.count_events(np.asarray(flags), count_initial=False)) == expected_no_initial


def test_count_events_batch_axis_jit_vmap():
    flags = np.array([[0, 1, 1, 0, 1], [1, 1, 0, 0, 0]], dtype=bool)
    np.testing.assert_array_equal(mt.count_events(flags), [2, 1])
    np.testing.assert_array_equal(mt.count_events(flags.T, axis=0), [2, 1])
    np.testing.assert_array_equal(jax.jit(mt.count_events)(flags), [2, 1])
    np.testing.assert_array_equal(jax.vmap(mt.count_events)(flags), [2, 1])
    assert mt.count_events(flags).dtype == jnp.int32
