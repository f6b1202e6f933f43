"""Butterworth filters against scipy in float64, the online filter, and argument validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from softforce.errors import UsageError
from softforce.signal import (
    WARMUP_SAMPLES,
    ButterworthState,
    butterworth_coeffs,
    butterworth_lowpass,
    filtfilt_padlen,
    lowpass_init,
    lowpass_step,
)

FS = 125.0
CASES = [(1, 0.5), (2, 0.5), (2, 0.05), (2, 10.0), (2, 60.0), (3, 1.0), (4, 0.5), (5, 2.0), (6, 5.0), (8, 10.0), (8, 60.0)]


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def _signal(shape, seed=0):
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(size=shape), axis=-1) * 1e-4 + 0.05 * rng.normal(size=shape)


def _rel(y, ref):
    return float(np.max(np.abs(np.asarray(y) - ref)) / np.max(np.abs(ref)))


@pytest.mark.parametrize("fs", [50.0, FS, 1000.0])
def test_design_is_scipys_bit_for_bit(fs):
    """The NumPy design (no scipy.signal import at run time) gives scipy's butter and lfilter_zi exactly."""
    from softforce.signal import _butter, _design, _lfilter_zi

    for order in range(1, 9):
        for cutoff in np.geomspace(0.02, 0.45 * fs, 9):
            b, a = scipy.signal.butter(order, cutoff, btype="low", fs=fs)
            _, poles, _ = scipy.signal.butter(order, cutoff, btype="low", fs=fs, output="zpk")
            p2, b2, a2 = _butter(order, float(cutoff), fs)
            assert np.array_equal(b2, b) and np.array_equal(a2, a) and np.array_equal(p2, poles), (order, cutoff)
            assert b2.dtype == a2.dtype == np.float64 and p2.dtype == np.complex128, (order, cutoff)
            bn, an = b / a[0], a / a[0]
            assert np.array_equal(_lfilter_zi(bn, an), scipy.signal.lfilter_zi(bn, an)), (order, cutoff)
    b, a, zi = _design(0.5, FS, 2)
    assert [x.dtype for x in (b, a, zi)] == [np.float64] * 3


@pytest.mark.parametrize("order,cutoff", CASES)
def test_causal_matches_lfilter(x64, order, cutoff):
    x = _signal((2, 3, 700))
    b, a = scipy.signal.butter(order, cutoff, fs=FS)
    y = butterworth_lowpass(x, cutoff, FS, order)
    assert y.dtype == jnp.float64 and y.shape == x.shape
    assert _rel(y, scipy.signal.lfilter(b, a, x)) < 1e-6


@pytest.mark.parametrize("order,cutoff", CASES)
def test_zero_phase_matches_filtfilt(x64, order, cutoff):
    x = _signal((3, 700), seed=1)
    b, a = scipy.signal.butter(order, cutoff, fs=FS)
    y = butterworth_lowpass(x, cutoff, FS, order, zero_phase=True)
    assert _rel(y, scipy.signal.filtfilt(b, a, x)) < 1e-6


def test_zero_phase_shortest_signal(x64):
    n = filtfilt_padlen(2) + 1
    x = _signal((n,), seed=2)
    b, a = scipy.signal.butter(2, 0.5, fs=FS)
    assert _rel(butterworth_lowpass(x, 0.5, FS, zero_phase=True), scipy.signal.filtfilt(b, a, x)) < 1e-6


@pytest.mark.parametrize("order,cutoff", [(2, 0.5), (4, 3.0)])
def test_online_step_equals_lfilter(x64, order, cutoff):
    x = _signal((500,), seed=3)
    coeffs = butterworth_coeffs(cutoff, FS, order)
    b, a = scipy.signal.butter(order, cutoff, fs=FS)

    state = lowpass_init(coeffs)
    ys = []
    for xt in x[:50]:  # sample by sample from Python, as a loop would
        state, y = lowpass_step(coeffs, state, xt)
        ys.append(float(y))
    assert _rel(ys, scipy.signal.lfilter(b, a, x[:50])) < 1e-6

    step = jax.jit(lambda s, xt: lowpass_step(coeffs, s, xt))
    _, y = jax.lax.scan(step, lowpass_init(coeffs), jnp.asarray(x))
    assert _rel(y, scipy.signal.lfilter(b, a, x)) < 1e-6


def test_online_init_at_rest_and_batched(x64):
    coeffs = butterworth_coeffs(0.5, FS)
    x = _signal((4, 400), seed=4) + 0.01
    b, a = scipy.signal.butter(2, 0.5, fs=FS)
    zi = scipy.signal.lfilter_zi(b, a)
    state = lowpass_init(coeffs, x[:, 0])
    assert isinstance(state, ButterworthState) and state.z.shape == (4, 2)
    _, y = jax.lax.scan(lambda s, xt: lowpass_step(coeffs, s, xt), state, jnp.asarray(x.T))
    ref = scipy.signal.lfilter(b, a, x, zi=zi[None, :] * x[:, :1])[0]
    assert _rel(np.asarray(y).T, ref) < 1e-6
    # vmap over a batch of scalar filters gives the same as the batched state
    _, yv = jax.vmap(lambda s, xs: jax.lax.scan(lambda c, xt: lowpass_step(coeffs, c, xt), s, xs))(state, jnp.asarray(x))
    np.testing.assert_allclose(yv, np.asarray(y).T, rtol=1e-12, atol=1e-15)


def test_float32_default():
    y = butterworth_lowpass(np.ones((2, 60), np.float32), 0.5, FS, zero_phase=True)
    assert y.dtype == jnp.float32
    np.testing.assert_allclose(y, 1.0, atol=1e-4)
    y = butterworth_lowpass(np.arange(60), 5.0, FS)  # integers are promoted
    assert jnp.issubdtype(y.dtype, jnp.floating)


def test_warmup_constant():
    assert WARMUP_SAMPLES == 300


def test_jit_through_tracer():
    f = jax.jit(lambda x: butterworth_lowpass(x, 0.5, FS, zero_phase=True))
    assert f(jnp.ones(100)).shape == (100,)


@pytest.mark.parametrize(
    "kwargs,words",
    [
        (dict(cutoff_hz=0.0), ["cutoff_hz", "(0, 62.5)"]),
        (dict(cutoff_hz=-1.0), ["cutoff_hz", "(0, 62.5)"]),
        (dict(cutoff_hz=62.5), ["cutoff_hz", "Nyquist"]),
        (dict(cutoff_hz=float("nan")), ["cutoff_hz"]),
        (dict(cutoff_hz="fast"), ["cutoff_hz"]),
        (dict(sample_rate_hz=0.0), ["sample_rate_hz", "> 0"]),
        (dict(sample_rate_hz=float("inf")), ["sample_rate_hz"]),
        (dict(order=0), ["order", "1..8"]),
        (dict(order=9), ["order", "1..8"]),
        (dict(order=2.5), ["order", "integer"]),
        (dict(order=True), ["order", "integer"]),
        (dict(order=8), ["ill-conditioned", "order <= 5"]),
        (dict(zero_phase="yes"), ["zero_phase"]),
    ],
)
def test_bad_arguments(kwargs, words):
    args = dict(cutoff_hz=0.5, sample_rate_hz=FS, order=2)
    args.update(kwargs)
    with pytest.raises(UsageError) as e:
        butterworth_lowpass(np.ones(100), **args)
    for w in words:
        assert w in str(e.value)


@pytest.mark.parametrize(
    "x,words",
    [
        (np.array([1.0, np.nan] * 30), ["finite"]),
        (np.array([1.0, np.inf] * 30), ["finite"]),
        (np.float64(1.0), ["time axis"]),
        (np.ones((2, 0)), ["at least 1"]),
        (np.ones(9), ["more than 9", "zero_phase"]),
        (["a", "b"], ["numbers"]),
    ],
)
def test_bad_signal(x, words):
    with pytest.raises(UsageError) as e:
        butterworth_lowpass(x, 0.5, FS, zero_phase=True)
    for w in words:
        assert w in str(e.value)


def test_bad_coeff_arguments():
    with pytest.raises(UsageError, match="cutoff_hz"):
        butterworth_coeffs(100.0, FS)
