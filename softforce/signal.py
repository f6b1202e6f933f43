"""Butterworth low-pass filters in JAX: offline (causal or zero-phase) and online (one sample a step).

The study low-passed position and force with a second-order Butterworth filter,
cutoff 0.5 Hz at 125 Hz. Offline (building the training set) the filter runs
forwards and backwards (zero phase); online (inside a 125 Hz controller) it runs
causally, one sample a step, and needs a transient: the study gave it
`WARMUP_SAMPLES` = 300 samples at the start of each trial.

* ``butterworth_lowpass(x, cutoff_hz, sample_rate_hz, order=2, zero_phase=False)``
  filters along the last axis (leading axes are a batch). Causal equals
  ``scipy.signal.lfilter`` with a zero initial state; zero phase equals
  ``scipy.signal.filtfilt`` with its default odd padding.
* ``butterworth_coeffs(cutoff_hz, sample_rate_hz, order)`` -> `ButterworthCoeffs`
  (a pytree), ``lowpass_init(coeffs, x0=0.0)`` -> `ButterworthState` and
  ``lowpass_step(coeffs, state, x) -> (state, y)``: the pure online filter a
  controller carries through ``jax.lax.scan``.

Both are direct-form II transposed, the structure of ``scipy.signal.lfilter``.

Examples:
  >>> import jax, jax.numpy as jnp
  >>> coeffs = butterworth_coeffs(0.5, 125.0)
  >>> state = lowpass_init(coeffs, x0=1.0)          # at rest on a constant 1.0
  >>> def body(s, x):
  ...     return lowpass_step(coeffs, s, x)
  >>> _, y = jax.lax.scan(body, state, jnp.ones(5))
  >>> [round(float(v), 4) for v in y]
  [1.0, 1.0, 1.0, 1.0, 1.0]
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .errors import UsageError

__all__ = [
    "WARMUP_SAMPLES",
    "MAX_ORDER",
    "ButterworthCoeffs",
    "ButterworthState",
    "butterworth_coeffs",
    "butterworth_lowpass",
    "filtfilt_padlen",
    "lowpass_init",
    "lowpass_step",
]

WARMUP_SAMPLES = 300
"""Samples the study let the online filter settle at the start of each trial (2.4 s at 125 Hz)."""

MAX_ORDER = 8
"""Highest Butterworth order accepted (higher orders are ill-conditioned as one transfer function)."""


@struct.dataclass
class ButterworthCoeffs:
    """Transfer-function coefficients of a digital low-pass, normalised so ``a[0] == 1``.

    Attributes:
      b: numerator, shape (order + 1,).
      a: denominator, shape (order + 1,), ``a[0] == 1``.
      zi: steady-state filter state for a unit step input (``scipy.signal.lfilter_zi``),
        shape (order,); the state at rest on a constant input ``x0`` is ``zi * x0``.
    """

    b: jax.Array
    a: jax.Array
    zi: jax.Array

    @property
    def order(self) -> int:
        return int(np.shape(self.a)[-1]) - 1


@struct.dataclass
class ButterworthState:
    """State of the online filter: the direct-form II transposed delays, shape (..., order)."""

    z: jax.Array


def _check_design(cutoff_hz, sample_rate_hz, order):
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)):
        raise UsageError(f"order must be an integer in 1..{MAX_ORDER} (got {order!r})")
    if not 1 <= int(order) <= MAX_ORDER:
        raise UsageError(f"order must be an integer in 1..{MAX_ORDER} (got {order})")
    try:
        fs = float(sample_rate_hz)
    except (TypeError, ValueError):
        raise UsageError(f"sample_rate_hz must be a number > 0 Hz (got {sample_rate_hz!r})") from None
    if not np.isfinite(fs) or fs <= 0:
        raise UsageError(f"sample_rate_hz must be a finite number > 0 Hz (got {sample_rate_hz!r})")
    try:
        fc = float(cutoff_hz)
    except (TypeError, ValueError):
        raise UsageError(f"cutoff_hz must be a number in (0, {fs / 2:g}) Hz (got {cutoff_hz!r})") from None
    nyq = fs / 2.0
    if not np.isfinite(fc) or not 0.0 < fc < nyq:
        raise UsageError(
            f"cutoff_hz must be in (0, {nyq:g}) Hz, exclusive: below the Nyquist frequency of "
            f"sample_rate_hz={fs:g} Hz (got {cutoff_hz!r})"
        )
    order = int(order)
    if _conditioning(fc, fs, order) > _MAX_CONDITIONING:
        ok = [n for n in range(1, order) if _conditioning(fc, fs, n) <= _MAX_CONDITIONING]
        raise UsageError(
            f"order={order} with cutoff_hz={fc:g} at sample_rate_hz={fs:g} is numerically ill-conditioned "
            f"as one transfer function (scipy's own lfilter/filtfilt are inaccurate there); "
            f"use order <= {max(ok) if ok else 1} for this cutoff, or a higher cutoff"
        )
    return fc, fs, order


_MAX_CONDITIONING = 1e-5


def _poly(roots: np.ndarray) -> np.ndarray:
    """The monic polynomial of `roots` (``np.poly``, 1-D; real when the roots are conjugate pairs)."""
    a = np.ones((1,), dtype=roots.dtype)
    one = np.ones_like(roots[0])
    for root in roots:
        a = np.convolve(a, np.stack((one, -root)), mode="full")
    if np.iscomplexobj(a):
        r = np.asarray(roots, dtype=np.complex128)
        if np.all(np.sort(np.imag(r)) == np.sort(np.imag(np.conj(r)))):
            a = np.real(a).copy()
    return a


def _butter(order: int, cutoff_hz: float, sample_rate_hz: float):
    """A digital Butterworth low-pass: ``(poles, b, a)``, the same bits as ``scipy.signal.butter``.

    The analog prototype's poles, the pre-warped bilinear transform and the expansion into a
    transfer function, in scipy's operations and order (`scipy.signal.iirfilter`), so that a
    design costs no ``scipy.signal`` import (about 1 s); tests/test_signal.py checks the bits.
    """
    wn = np.asarray(cutoff_hz, dtype=np.float64) / (float(sample_rate_hz) / 2)
    m = np.arange(-order + 1, order, 2, dtype=np.float64)
    p = -np.exp(1j * np.pi * m / (2 * order))  # the middle pole exactly real
    fs = 2.0
    wo = float(2 * fs * np.tan(np.pi * wn / fs))
    p, k = wo * p, 1.0 * wo**order
    fs2 = 2.0 * fs
    poles = (fs2 + p) / (fs2 - p)
    zeros = -np.ones(order)
    k = k * np.real(np.prod(fs2 - np.asarray([], dtype=np.float64)) / np.prod(fs2 - p))
    b = np.multiply(np.atleast_1d(np.asarray(k, dtype=np.float64)), _poly(zeros))
    return poles, b, np.atleast_1d(_poly(poles))


def _lfilter_zi(b: np.ndarray, a: np.ndarray) -> np.ndarray:
    """The steady-state initial delays of a step (``scipy.signal.lfilter_zi``, for ``a[0] == 1``, equal lengths)."""
    n = a.shape[0]
    companion = np.zeros((n - 1, n - 1))
    companion[0, :] = -a[1:] / (1.0 * a[0:1])
    companion[np.arange(1, n - 1), np.arange(0, n - 2)] = 1
    return np.linalg.solve(np.eye(n - 1) - companion.T, b[1:] - a[1:] * b[0])


@functools.lru_cache(maxsize=256)
def _conditioning(cutoff_hz: float, sample_rate_hz: float, order: int) -> float:
    """Pole error of the (b, a) realisation relative to the poles' distance to the unit circle."""
    poles, _, a = _butter(order, cutoff_hz, sample_rate_hz)
    roots = np.roots(a)
    err = max(float(np.min(np.abs(roots - p))) for p in poles)
    margin = float(np.min(1.0 - np.abs(poles)))
    return err / max(margin, 1e-300)


@functools.lru_cache(maxsize=64)
def _design(cutoff_hz: float, sample_rate_hz: float, order: int):
    _, b, a = _butter(order, cutoff_hz, sample_rate_hz)
    b, a = b / a[0], a / a[0]
    zi = _lfilter_zi(b, a)
    return np.asarray(b, float), np.asarray(a, float), np.asarray(zi, float)


def butterworth_coeffs(cutoff_hz: float, sample_rate_hz: float, order: int = 2) -> ButterworthCoeffs:
    """Design a digital Butterworth low-pass: ``scipy.signal.butter``'s coefficients, bit for bit.

    Args:
      cutoff_hz: -3 dB frequency (Hz), in (0, sample_rate_hz / 2) exclusive.
      sample_rate_hz: sample rate (Hz), > 0.
      order: filter order, integer in 1..8, and low enough that the transfer
        function is well conditioned (an 8th order filter needs a cutoff above
        about 2 Hz at 125 Hz; order 2 works down to far below 0.1 Hz).

    Returns:
      `ButterworthCoeffs` as float arrays of JAX's default float type.

    Raises:
      UsageError: an argument out of its range.

    Examples:
      >>> c = butterworth_coeffs(0.5, 125.0)
      >>> c.order, round(float(c.a[1]), 4)
      (2, -1.9645)
    """
    fc, fs, order = _check_design(cutoff_hz, sample_rate_hz, order)
    b, a, zi = _design(fc, fs, order)
    return ButterworthCoeffs(*jax.device_put((b, a, zi)))  # on the device without a compiled program


def filtfilt_padlen(order: int) -> int:
    """Samples of odd padding ``scipy.signal.filtfilt`` adds at each end: 3 * (order + 1).

    A signal must be longer than this to be filtered with ``zero_phase=True``.

    Examples:
      >>> filtfilt_padlen(2)
      9
    """
    return 3 * (int(order) + 1)


def _df2t_step(b, a, z, x):
    """One direct-form II transposed step; z has shape (..., order), x shape (...)."""
    y = b[0] * x + z[..., 0]
    n = b.shape[0] - 1
    parts = []
    for i in range(n):
        nxt = z[..., i + 1] if i + 1 < n else 0.0
        parts.append(b[i + 1] * x + nxt - a[i + 1] * y)
    return jnp.stack(parts, axis=-1), y


def _lfilter(b, a, x, z0):
    """Filter x (..., T) along its last axis from state z0 (..., order); returns (y, z_final)."""

    def body(z, xt):
        z, y = _df2t_step(b, a, z, xt)
        return z, y

    z, y = jax.lax.scan(body, z0, jnp.moveaxis(x, -1, 0))
    return jnp.moveaxis(y, 0, -1), z


@jax.jit
def _causal(b, a, x):
    z0 = jnp.zeros(x.shape[:-1] + (b.shape[0] - 1,), x.dtype)
    return _lfilter(b, a, x, z0)[0]


@functools.partial(jax.jit, static_argnames="padlen")
def _zero_phase(b, a, zi, x, padlen):
    # scipy.signal.filtfilt(b, a, x, padtype="odd", padlen=3 * max(len(a), len(b))).
    first, last = x[..., :1], x[..., -1:]
    left = 2 * first - jnp.flip(x[..., 1 : padlen + 1], axis=-1)
    right = 2 * last - jnp.flip(x[..., -padlen - 1 : -1], axis=-1)
    ext = jnp.concatenate([left, x, right], axis=-1)
    y, _ = _lfilter(b, a, ext, zi * ext[..., :1])
    y_rev = jnp.flip(y, axis=-1)
    y, _ = _lfilter(b, a, y_rev, zi * y_rev[..., :1])
    y = jnp.flip(y, axis=-1)
    return y[..., padlen:-padlen]


def butterworth_lowpass(x, cutoff_hz: float, sample_rate_hz: float, order: int = 2, zero_phase: bool = False):
    """Low-pass `x` along its last axis with a Butterworth filter.

    Args:
      x: signal, shape (..., T); the last axis is time, leading axes are a batch.
        Must be finite.
      cutoff_hz: -3 dB frequency (Hz) of one pass, in (0, sample_rate_hz / 2) exclusive.
      sample_rate_hz: sample rate (Hz), > 0.
      order: filter order, integer in 1..8 (and well conditioned, see
        `butterworth_coeffs`).
      zero_phase: False: causal, like ``scipy.signal.lfilter(b, a, x)`` (zero initial
        state). True: forwards-backwards, like ``scipy.signal.filtfilt(b, a, x)``
        (odd padding of ``3 * (order + 1)`` samples, initial states from
        ``lfilter_zi``); needs ``T > 3 * (order + 1)``.

    Returns:
      The filtered signal, same shape as `x`, floating dtype (float64 when x is
      float64 and JAX x64 is enabled).

    Raises:
      UsageError: an argument out of range, a non-finite or too short `x`.

    Validation runs before jit (skipped for tracers); the filtering itself is jitted.

    Examples:
      >>> import numpy as np
      >>> y = butterworth_lowpass(np.ones(100), 0.5, 125.0, zero_phase=True)
      >>> round(float(y[50]), 6)
      1.0
    """
    fc, fs, order = _check_design(cutoff_hz, sample_rate_hz, order)
    if not isinstance(zero_phase, (bool, np.bool_)):
        raise UsageError(f"zero_phase must be True or False (got {zero_phase!r})")
    if not isinstance(x, jax.core.Tracer):
        try:
            x_np = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            raise UsageError("x must be an array of numbers, shape (..., T)") from None
        if x_np.ndim == 0:
            raise UsageError("x must have a time axis, shape (..., T) (got a scalar)")
        if not np.all(np.isfinite(x_np)):
            raise UsageError("x must be finite (found NaN or inf)")
        n = x_np.shape[-1]
        if n < 1:
            raise UsageError("x must have at least 1 sample along its last (time) axis (got 0)")
        if zero_phase and n <= filtfilt_padlen(order):
            raise UsageError(
                f"x must have more than {filtfilt_padlen(order)} samples along its last axis for "
                f"zero_phase=True with order={order} (3 * (order + 1) samples of padding); got {n}"
            )
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(float)
    b, a, zi = (jnp.asarray(v, x.dtype) for v in _design(fc, fs, order))
    if zero_phase:
        return _zero_phase(b, a, zi, x, filtfilt_padlen(order))
    return _causal(b, a, x)


def lowpass_init(coeffs: ButterworthCoeffs, x0=0.0) -> ButterworthState:
    """State of the online filter at rest on a constant input `x0`.

    Args:
      coeffs: from `butterworth_coeffs`.
      x0: the constant input (same units as the signal), scalar or array of batch
        shape (...,). ``0.0`` gives the zero state, the state of ``lfilter``.

    Returns:
      `ButterworthState` with ``z`` of shape (..., order).

    Examples:
      >>> coeffs = butterworth_coeffs(0.5, 125.0, 2)   # 0.5 Hz at 125 Hz, the study's filter
      >>> state = lowpass_init(coeffs, 2.0)             # at rest on 2.0: the output stays there
      >>> state, y = lowpass_step(coeffs, state, 2.0)
      >>> round(float(y), 6)
      2.0
    """
    x0 = jnp.asarray(x0)
    if not jnp.issubdtype(x0.dtype, jnp.floating):
        x0 = x0.astype(jnp.asarray(coeffs.zi).dtype)
    return ButterworthState(z=jnp.asarray(coeffs.zi, x0.dtype) * x0[..., None])


def lowpass_step(coeffs: ButterworthCoeffs, state: ButterworthState, x):
    """Filter one sample (pure; jit, vmap and scan it).

    Args:
      coeffs: from `butterworth_coeffs`.
      state: the state before this sample.
      x: the new sample, scalar or batch (...,).

    Returns:
      ``(state, y)``: the next state and the filtered sample, shaped like `x`.

    Examples:
      >>> coeffs = butterworth_coeffs(0.5, 125.0, 2)
      >>> state = lowpass_init(coeffs)                  # zero state; then a unit step
      >>> for _ in range(3):
      ...     state, y = lowpass_step(coeffs, state, 1.0)
      >>> round(float(y), 6)
      0.001984
    """
    x = jnp.asarray(x)
    dtype = jnp.result_type(x.dtype, state.z.dtype)
    b, a = jnp.asarray(coeffs.b, dtype), jnp.asarray(coeffs.a, dtype)
    z, y = _df2t_step(b, a, state.z.astype(dtype), x.astype(dtype))
    return ButterworthState(z=z), y
