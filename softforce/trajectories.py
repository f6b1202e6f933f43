"""Reference trajectories: the study's sinusoids and square steps, and random families for data coverage.

A reference is a `Reference` pytree holding ``value`` and its time derivative
``rate`` (per second), sampled at ``dt_s`` (0.008 s, 125 Hz, by default) over
``n_samples`` (3300, one trial, by default). The same shapes serve position
references (m, m/s) and force references (N, N/s); the unit of ``amplitude``
is the unit of the reference.

Every reference starts at 0 with no jump: the robot's position and the force
sensor are zeroed at trial start, so "start from the current position or
force" means ``value[0] == 0``.

All generators are pure JAX: amplitudes, frequencies and levels may be traced
arrays (``jax.jit``, ``jax.vmap`` over parameters or PRNG keys), while lengths
(``n_samples``) and the few arguments documented as static are Python numbers.
Python-number arguments are checked before tracing and raise `UsageError`.
`sinusoid` and `square_step` also broadcast: parameters of shape ``S`` give a
``value`` of shape ``S + (n_samples,)``.

The study's references (see ``STUDY_REFERENCES``) are defined by their period
in whole samples, as the study reports them: the "0.099 Hz" sinusoid has a
period of 1256 samples (10.048 s, 0.0995 Hz), the new "0.159 Hz" one 785 samples
(6.28 s, 0.1592 Hz), the 0.0625 Hz step 2000 samples (16 s).

Examples:
  >>> ref = study_force_reference("step", "old")
  >>> ref.value.shape, float(ref.value[0]), float(ref.value[1000])
  ((3300,), 0.0, 5.0)
  >>> study_step_onsets().tolist()
  [1000, 2000, 3000]
"""

from __future__ import annotations

import dataclasses
import functools
import operator

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .errors import UsageError, check_range
from .jit import eager_jit

__all__ = [
    "DT_S",
    "SAMPLE_RATE_HZ",
    "EPISODE_SAMPLES",
    "STUDY_SINUSOID_PERIOD_SAMPLES",
    "STUDY_SINUSOID_FREQUENCY_HZ",
    "NEW_SINUSOID_PERIOD_SAMPLES",
    "NEW_SINUSOID_FREQUENCY_HZ",
    "STUDY_STEP_PERIOD_SAMPLES",
    "STUDY_STEP_FREQUENCY_HZ",
    "STUDY_REFERENCES",
    "Reference",
    "ReferenceSpec",
    "time_s",
    "sinusoid",
    "square_step",
    "square_step_onsets",
    "step_onsets",
    "study_reference_spec",
    "study_force_reference",
    "study_position_reference",
    "study_step_onsets",
    "random_sinusoid",
    "multisine",
    "random_steps",
]

from .timing import CONTROL_DT_S as DT_S  # noqa: E402 (re-exported)
"""Control period (s) of the study's ROS loop."""
from .timing import CONTROL_RATE_HZ as SAMPLE_RATE_HZ  # noqa: E402
"""Sample rate (Hz), 1 / DT_S."""
EPISODE_SAMPLES = 3300
"""Samples in one trial (26.4 s)."""

STUDY_SINUSOID_PERIOD_SAMPLES = 1256
"""Period (samples) of the study's sinusoid, 10.048 s."""
STUDY_SINUSOID_FREQUENCY_HZ = 1.0 / (STUDY_SINUSOID_PERIOD_SAMPLES * DT_S)
"""Frequency (Hz) of the study's sinusoid, 0.0995 Hz (reported as 0.099 Hz)."""
NEW_SINUSOID_PERIOD_SAMPLES = 785
"""Period (samples) of the "new" force sinusoid, 6.28 s."""
NEW_SINUSOID_FREQUENCY_HZ = 1.0 / (NEW_SINUSOID_PERIOD_SAMPLES * DT_S)
"""Frequency (Hz) of the "new" force sinusoid, 0.1592 Hz (reported as 0.159 Hz)."""
STUDY_STEP_PERIOD_SAMPLES = 2000
"""Period (samples) of the study's square step, 16 s."""
STUDY_STEP_FREQUENCY_HZ = 0.0625
"""Frequency (Hz) of the study's square step."""

_SHAPES = ("sinusoid", "step")
_WHICH = ("old", "new")


@struct.dataclass
class Reference:
    """A sampled reference and its time derivative.

    Attributes:
      value: reference, shape ``(..., T)``, in m (position) or N (force).
      rate: its time derivative per second, same shape, in m/s or N/s. At the
        jumps of a square step it is 0 (see `square_step`).
    """

    value: jax.Array
    rate: jax.Array

    @property
    def n_samples(self) -> int:
        """Number of samples T (static)."""
        return self.value.shape[-1]


@dataclasses.dataclass(frozen=True)
class ReferenceSpec:
    """A named reference of the study: its shape, amplitude and frequency.

    Attributes:
      shape: ``"sinusoid"`` or ``"step"``.
      amplitude: peak (sinusoid) or high level (step), in ``unit``.
      frequency_hz: frequency (Hz).
      unit: ``"m"`` (position) or ``"N"`` (force).
    """

    shape: str
    amplitude: float
    frequency_hz: float
    unit: str

    def make(self, n_samples: int = EPISODE_SAMPLES, dt_s: float = DT_S) -> Reference:
        """Sample this reference (see `sinusoid` and `square_step`)."""
        fn = sinusoid if self.shape == "sinusoid" else square_step
        return fn(self.amplitude, self.frequency_hz, n_samples=n_samples, dt_s=dt_s)


STUDY_REFERENCES: dict[str, ReferenceSpec] = {
    "position_sinusoid": ReferenceSpec("sinusoid", 0.005, STUDY_SINUSOID_FREQUENCY_HZ, "m"),
    "position_step": ReferenceSpec("step", 0.007, STUDY_STEP_FREQUENCY_HZ, "m"),
    "force_sinusoid_old": ReferenceSpec("sinusoid", 5.0, STUDY_SINUSOID_FREQUENCY_HZ, "N"),
    "force_step_old": ReferenceSpec("step", 5.0, STUDY_STEP_FREQUENCY_HZ, "N"),
    "force_sinusoid_new": ReferenceSpec("sinusoid", 8.0, NEW_SINUSOID_FREQUENCY_HZ, "N"),
    "force_step_new": ReferenceSpec("step", 10.0, STUDY_STEP_FREQUENCY_HZ, "N"),
}
"""The study's references by name: position ones (data collection) and the
original ("old", gains tuned on them) and "new" (adaptability test) force ones."""


# --------------------------------------------------------------------------- checks


def _is_tracer(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _check_n_samples(n_samples, name: str = "n_samples") -> int:
    if _is_tracer(n_samples) or isinstance(n_samples, bool):
        raise UsageError(f"{name} must be a static Python int >= 1 (got {n_samples!r})")
    try:
        n = operator.index(n_samples)
    except TypeError:
        raise UsageError(f"{name} must be a static Python int >= 1 (got {n_samples!r})") from None
    if n < 1:
        raise UsageError(f"{name} must be a static Python int >= 1 (got {n})")
    return n


def _check_dt(dt_s):
    check_range("dt_s", dt_s, 0.0, None, low_inclusive=False)


def _nyquist_hz(dt_s):
    """Nyquist frequency (Hz) for a concrete dt_s, else None."""
    if _is_tracer(dt_s):
        return None
    return 0.5 / float(np.max(np.asarray(dt_s, dtype=float)))


def _check_frequency(name, frequency_hz, dt_s):
    check_range(name, frequency_hz, 0.0, _nyquist_hz(dt_s), low_inclusive=False, high_inclusive=False)


def _check_pair(name, pair, low=None, high=None, low_inclusive=True, high_inclusive=True):
    """A static (low, high) range with low <= high inside the allowed bounds."""
    try:
        lo, hi = pair
    except (TypeError, ValueError):
        raise UsageError(f"{name} must be a pair (low, high) (got {pair!r})") from None
    check_range(f"{name}[0]", lo, low, high, low_inclusive=low_inclusive, high_inclusive=high_inclusive)
    check_range(f"{name}[1]", hi, low, high, low_inclusive=low_inclusive, high_inclusive=high_inclusive)
    if not (_is_tracer(lo) or _is_tracer(hi)) and np.any(np.asarray(lo, float) > np.asarray(hi, float)):
        raise UsageError(f"{name} must have low <= high (got {pair!r})")
    return lo, hi


def _check_choice(name, value, allowed):
    if value not in allowed:
        raise UsageError(f"{name} must be one of {', '.join(map(repr, allowed))} (got {value!r})")


def _float(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


# --------------------------------------------------------------------------- basic shapes


def time_s(n_samples: int = EPISODE_SAMPLES, dt_s: float = DT_S) -> jax.Array:
    """Sample times (s), ``n * dt_s`` for ``n = 0 .. n_samples - 1``.

    Args:
      n_samples: number of samples (static int >= 1).
      dt_s: sample period (s), > 0.

    Returns:
      Array of shape ``(n_samples,)``.

    Examples:
      >>> time_s(4, 0.5).tolist()
      [0.0, 0.5, 1.0, 1.5]
    """
    n = _check_n_samples(n_samples)
    _check_dt(dt_s)
    return jnp.arange(n, dtype=jnp.result_type(float)) * _float(dt_s)


def sinusoid(amplitude, frequency_hz, *, n_samples: int = EPISODE_SAMPLES, dt_s: float = DT_S) -> Reference:
    """Sinusoid ``A sin(2 pi f t)`` starting at 0, with its analytic rate ``A 2 pi f cos(2 pi f t)``.

    Args:
      amplitude: A (m or N), >= 0; may be traced, broadcasts with `frequency_hz`.
      frequency_hz: f (Hz), in (0, Nyquist = 0.5 / dt_s); may be traced.
      n_samples: number of samples (static int >= 1).
      dt_s: sample period (s), > 0.

    Returns:
      `Reference` of shape ``broadcast(amplitude, frequency_hz).shape + (n_samples,)``.

    Examples:
      >>> ref = sinusoid(2.0, 1.0, n_samples=5, dt_s=0.25)
      >>> [round(float(v), 4) + 0.0 for v in ref.value]
      [0.0, 2.0, 0.0, -2.0, 0.0]
      >>> round(float(ref.rate[0]), 4)  # 2 pi A f
      12.5664
    """
    n = _check_n_samples(n_samples)
    _check_dt(dt_s)
    check_range("amplitude", amplitude, 0.0, None)
    _check_frequency("frequency_hz", frequency_hz, dt_s)
    return _sinusoid(amplitude, frequency_hz, dt_s, n)


# The arithmetic of `sinusoid` and `square_step` as one compiled program (inlined where they are traced):
# called eagerly, each would compile a program per array operation.
@functools.partial(jax.jit, static_argnums=3)
def _sinusoid(amplitude, frequency_hz, dt_s, n: int) -> Reference:
    a = _float(amplitude)[..., None]
    w = 2.0 * jnp.pi * _float(frequency_hz)[..., None]
    t = jnp.arange(n, dtype=a.dtype) * _float(dt_s)
    return Reference(value=a * jnp.sin(w * t), rate=a * w * jnp.cos(w * t))


@functools.partial(jax.jit, static_argnums=3)
def _square_step(amplitude, frequency_hz, dt_s, n: int) -> Reference:
    a = _float(amplitude)[..., None]
    h = _half_period_samples(frequency_hz, dt_s)[..., None]
    k = jnp.arange(n, dtype=jnp.int32)
    high = (k // h) % 2 == 1
    value = jnp.where(high, a, jnp.zeros_like(a))
    return Reference(value=value, rate=jnp.zeros_like(value))


def _half_period_samples(frequency_hz, dt_s):
    """Half period of a square wave in whole samples, round(1 / (2 f dt)), at least 1."""
    h = jnp.round(0.5 / (_float(frequency_hz) * _float(dt_s)))
    return jnp.maximum(h, 1.0).astype(jnp.int32)


def square_step(amplitude, frequency_hz, *, n_samples: int = EPISODE_SAMPLES, dt_s: float = DT_S) -> Reference:
    """Square wave between 0 and A: 0 for the first half period, then A, then 0, ...

    The half period is rounded to whole samples, ``h = round(1 / (2 f dt_s))``
    (1000 at 0.0625 Hz and 125 Hz), so the jumps fall on samples ``h, 2h, 3h``
    (see `square_step_onsets`). ``rate`` is 0 everywhere, jumps included: a
    feed-forward of the reference rate (the compliance controller's ``p_r'``)
    must not see a ``A / dt`` spike.

    Args:
      amplitude: A, the high level (m or N), >= 0; may be traced, broadcasts.
      frequency_hz: f (Hz), in (0, Nyquist = 0.5 / dt_s); may be traced.
      n_samples: number of samples (static int >= 1).
      dt_s: sample period (s), > 0.

    Returns:
      `Reference` of shape ``broadcast(amplitude, frequency_hz).shape + (n_samples,)``.

    Examples:
      >>> ref = square_step(5.0, 0.25, n_samples=10, dt_s=0.5)  # half period 4 samples
      >>> ref.value.tolist()
      [0.0, 0.0, 0.0, 0.0, 5.0, 5.0, 5.0, 5.0, 0.0, 0.0]
      >>> float(abs(ref.rate).max())
      0.0
    """
    n = _check_n_samples(n_samples)
    _check_dt(dt_s)
    check_range("amplitude", amplitude, 0.0, None)
    _check_frequency("frequency_hz", frequency_hz, dt_s)
    return _square_step(amplitude, frequency_hz, dt_s, n)


def square_step_onsets(frequency_hz: float, n_samples: int = EPISODE_SAMPLES, dt_s: float = DT_S) -> np.ndarray:
    """Sample indices of the jumps (up and down) of `square_step`, as static numpy ints.

    Args:
      frequency_hz: f (Hz), a Python number in (0, Nyquist).
      n_samples: number of samples (static int >= 1).
      dt_s: sample period (s), a Python number > 0.

    Returns:
      ``np.ndarray`` of int, the samples ``h, 2h, ... < n_samples`` where the
      value changes (first up, then alternately down and up).

    Examples:
      >>> square_step_onsets(0.0625).tolist()
      [1000, 2000, 3000]
    """
    n = _check_n_samples(n_samples)
    if _is_tracer(frequency_hz) or _is_tracer(dt_s):
        raise UsageError(
            "square_step_onsets needs static Python numbers for frequency_hz and dt_s (got a traced value)"
        )
    _check_dt(dt_s)
    _check_frequency("frequency_hz", frequency_hz, dt_s)
    # Same arithmetic as `square_step` (JAX's default float, IEEE in numpy too) so the indices agree.
    f = np.dtype(jnp.result_type(float)).type
    h = max(int(np.round(f(0.5) / (f(frequency_hz) * f(dt_s)))), 1)
    return np.arange(h, n, h, dtype=np.int64)


def step_onsets(value) -> np.ndarray:
    """Sample indices where a concrete piecewise-constant reference changes value.

    Use it on the output of `square_step` or of `random_steps` (with
    ``rise_time_s=0``) to get the static onsets that `softforce.metrics.step_metrics`
    wants.

    Args:
      value: concrete 1-D array (numpy or JAX, not traced).

    Returns:
      ``np.ndarray`` of int, the samples ``n >= 1`` with ``value[n] != value[n - 1]``.

    Examples:
      >>> step_onsets([0.0, 0.0, 3.0, 3.0, 1.0]).tolist()
      [2, 4]
    """
    if _is_tracer(value):
        raise UsageError("step_onsets needs a concrete array (got a traced value); call it outside jit")
    v = np.asarray(value)
    if v.ndim != 1:
        raise UsageError(f"step_onsets needs a 1-D array (got shape {v.shape})")
    return np.flatnonzero(v[1:] != v[:-1]).astype(np.int64) + 1


# --------------------------------------------------------------------------- study references


def study_reference_spec(quantity: str, shape: str, which: str = "old") -> ReferenceSpec:
    """The `ReferenceSpec` of one of the study's references.

    Args:
      quantity: ``"position"`` or ``"force"``.
      shape: ``"sinusoid"`` or ``"step"``.
      which: ``"old"`` (the references the gains were tuned on) or ``"new"``
        (8 N at 0.159 Hz, 10 N step); position references only have ``"old"``.

    Returns:
      The `ReferenceSpec`.

    Examples:
      >>> study_reference_spec("force", "sinusoid", "new").amplitude
      8.0
    """
    _check_choice("quantity", quantity, ("position", "force"))
    _check_choice("shape", shape, _SHAPES)
    _check_choice("which", which, _WHICH if quantity == "force" else ("old",))
    key = f"position_{shape}" if quantity == "position" else f"force_{shape}_{which}"
    return STUDY_REFERENCES[key]


def study_force_reference(
    shape: str, which: str = "old", *, n_samples: int = EPISODE_SAMPLES, dt_s: float = DT_S
) -> Reference:
    """One of the study's force references (N, N/s).

    ``"old"``: sinusoid 5 N at 0.0995 Hz (1256 samples), step 5 N at 0.0625 Hz.
    ``"new"``: sinusoid 8 N at 0.1592 Hz (785 samples), step 10 N at 0.0625 Hz.

    Args:
      shape: ``"sinusoid"`` or ``"step"``.
      which: ``"old"`` or ``"new"``.
      n_samples: number of samples (static int), one trial by default.
      dt_s: sample period (s).

    Returns:
      `Reference` of shape ``(n_samples,)``.

    Examples:
      >>> ref = study_force_reference("sinusoid", "new")
      >>> round(float(ref.value.max()), 3)
      8.0
    """
    return study_reference_spec("force", shape, which).make(n_samples, dt_s)


def study_position_reference(shape: str, *, n_samples: int = EPISODE_SAMPLES, dt_s: float = DT_S) -> Reference:
    """One of the study's position references for data collection (m, m/s).

    Sinusoid 5 mm at 0.0995 Hz (1256 samples); step 7 mm at 0.0625 Hz.

    Args:
      shape: ``"sinusoid"`` or ``"step"``.
      n_samples: number of samples (static int), one trial by default.
      dt_s: sample period (s).

    Returns:
      `Reference` of shape ``(n_samples,)``.

    Examples:
      >>> ref = study_position_reference("step")
      >>> round(float(ref.value.max()), 6), int(ref.value.argmax())
      (0.007, 1000)
    """
    return study_reference_spec("position", shape).make(n_samples, dt_s)


def study_step_onsets(n_samples: int = EPISODE_SAMPLES, dt_s: float = DT_S) -> np.ndarray:
    """Onsets of the study's three steps in a trial, ``[1000, 2000, 3000]``.

    Examples:
      >>> study_step_onsets().tolist()
      [1000, 2000, 3000]
    """
    return square_step_onsets(STUDY_STEP_FREQUENCY_HZ, n_samples, dt_s)


# --------------------------------------------------------------------------- random families


def _log_uniform(key, low, high, shape=()):
    u = jax.random.uniform(key, shape)
    lo, hi = jnp.log(_float(low)), jnp.log(_float(high))
    return jnp.exp(lo + u * (hi - lo))


def random_sinusoid(
    key: jax.Array,
    *,
    amplitude_range=(0.001, 0.007),
    frequency_range_hz=(0.03, 0.5),
    n_samples: int = EPISODE_SAMPLES,
    dt_s: float = DT_S,
) -> Reference:
    """A `sinusoid` of random amplitude (uniform) and frequency (log-uniform), starting at 0.

    Defaults cover position references for data collection (1-7 mm, 0.03-0.5 Hz).
    Deterministic in `key`; ``jax.vmap`` over keys gives a batch.

    Args:
      key: JAX PRNG key.
      amplitude_range: (low, high) of the amplitude (m or N), 0 <= low <= high.
      frequency_range_hz: (low, high) of the frequency (Hz), 0 < low <= high < Nyquist.
      n_samples: number of samples (static int >= 1).
      dt_s: sample period (s), > 0.

    Returns:
      `Reference` of shape ``(n_samples,)``.

    Examples:
      >>> import jax
      >>> refs = jax.vmap(random_sinusoid)(jax.random.split(jax.random.key(0), 8))
      >>> refs.value.shape, float(abs(refs.value[:, 0]).max())
      ((8, 3300), 0.0)
      >>> bool(abs(refs.value).max() <= 0.007)
      True
    """
    n = _check_n_samples(n_samples)
    _check_dt(dt_s)
    a_lo, a_hi = _check_pair("amplitude_range", amplitude_range, 0.0, None)
    f_lo, f_hi = _check_pair(
        "frequency_range_hz", frequency_range_hz, 0.0, _nyquist_hz(dt_s), low_inclusive=False, high_inclusive=False
    )
    return _random_sinusoid(key, a_lo, a_hi, f_lo, f_hi, dt_s, n)


# The random families' arithmetic: called eagerly, one program each (the ranges and dt_s arguments, not
# constants, so that XLA folds nothing the eager operations did not); traced (collect), inline as written.
@eager_jit(static_argnums=6)
def _random_sinusoid(key, a_lo, a_hi, f_lo, f_hi, dt_s, n: int) -> Reference:
    k_a, k_f = jax.random.split(key)
    amplitude = jax.random.uniform(k_a, (), minval=_float(a_lo), maxval=_float(a_hi))
    frequency = _log_uniform(k_f, f_lo, f_hi)
    return _sinusoid(amplitude, frequency, dt_s, n)


def multisine(
    key: jax.Array,
    n_components: int = 4,
    *,
    amplitude=0.005,
    frequency_range_hz=(0.03, 0.5),
    n_samples: int = EPISODE_SAMPLES,
    dt_s: float = DT_S,
) -> Reference:
    """Sum of sines of random frequencies, phases and weights, starting at 0, scaled to a peak.

    ``s(t) = sum_i w_i (sin(2 pi f_i t + phi_i) - sin(phi_i))`` with ``f_i``
    log-uniform in `frequency_range_hz`, ``phi_i`` uniform in [0, 2 pi) and
    ``w_i`` uniform in [0.5, 1]; subtracting ``sin(phi_i)`` makes ``s(0) = 0``.
    The result is scaled so that ``max |value| == amplitude`` over the samples;
    ``rate`` is the analytic derivative, scaled the same way.

    Args:
      key: JAX PRNG key.
      n_components: number of sines (static int >= 1).
      amplitude: peak |value| (m or N), >= 0; may be traced.
      frequency_range_hz: (low, high) (Hz), 0 < low <= high < Nyquist.
      n_samples: number of samples (static int >= 2).
      dt_s: sample period (s), > 0.

    Returns:
      `Reference` of shape ``(n_samples,)``.

    Examples:
      >>> import jax
      >>> ref = multisine(jax.random.key(1), 3, amplitude=5.0)
      >>> float(ref.value[0]), round(float(abs(ref.value).max()), 4)
      (0.0, 5.0)
    """
    m = _check_n_samples(n_components, "n_components")
    n = _check_n_samples(n_samples)
    if n < 2:
        raise UsageError(f"n_samples must be a static Python int >= 2 for multisine (got {n})")
    _check_dt(dt_s)
    check_range("amplitude", amplitude, 0.0, None)
    f_lo, f_hi = _check_pair(
        "frequency_range_hz", frequency_range_hz, 0.0, _nyquist_hz(dt_s), low_inclusive=False, high_inclusive=False
    )
    return _multisine(key, f_lo, f_hi, amplitude, dt_s, m, n)


@eager_jit(static_argnums=(5, 6))
def _multisine(key, f_lo, f_hi, amplitude, dt_s, m: int, n: int) -> Reference:
    k_f, k_p, k_w = jax.random.split(key, 3)
    w = 2.0 * jnp.pi * _log_uniform(k_f, f_lo, f_hi, (m,))[:, None]
    phase = jax.random.uniform(k_p, (m,), maxval=2.0 * jnp.pi)[:, None]
    weight = jax.random.uniform(k_w, (m,), minval=0.5, maxval=1.0)[:, None]
    t = jnp.arange(n, dtype=w.dtype) * _float(dt_s)
    s = jnp.sum(weight * (jnp.sin(w * t + phase) - jnp.sin(phase)), axis=0)
    ds = jnp.sum(weight * w * jnp.cos(w * t + phase), axis=0)
    peak = jnp.max(jnp.abs(s))
    scale = jnp.where(peak > 0, _float(amplitude) / jnp.where(peak > 0, peak, 1.0), 0.0)
    return Reference(value=scale * s, rate=scale * ds)


def random_steps(
    key: jax.Array,
    *,
    level_range=(0.0, 0.007),
    hold_range_s=(2.0, 8.0),
    rise_time_s: float = 0.0,
    n_samples: int = EPISODE_SAMPLES,
    dt_s: float = DT_S,
) -> Reference:
    """Random levels held for random durations, starting at 0.

    The reference holds 0 for the first hold, then a new level (uniform in
    `level_range`) for each following hold. Hold durations are whole samples,
    uniform in ``[round(hold_range_s[0] / dt_s), round(hold_range_s[1] / dt_s)]``.
    With ``rise_time_s = 0`` the jumps are sharp and ``rate`` is 0 (as in
    `square_step`; `step_onsets` recovers the jump samples); with
    ``rise_time_s > 0`` each jump becomes a half-cosine ramp of that duration
    starting at the jump sample, and ``rate`` is its analytic derivative.

    Args:
      key: JAX PRNG key.
      level_range: (low, high) of the levels (m or N), low <= high; may be traced.
      hold_range_s: (low, high) of hold durations (s), static, 0 < low <= high;
        at least one sample each.
      rise_time_s: ramp duration (s), static, in [0, hold_range_s[0]].
      n_samples: number of samples (static int >= 1).
      dt_s: sample period (s), a static Python number > 0.

    Returns:
      `Reference` of shape ``(n_samples,)``.

    Examples:
      >>> import jax
      >>> ref = random_steps(jax.random.key(0), level_range=(2.0, 10.0), rise_time_s=0.2)
      >>> float(ref.value[0]), bool(ref.value.max() <= 10.0)
      (0.0, True)
      >>> sharp = random_steps(jax.random.key(0), level_range=(2.0, 10.0))
      >>> onsets = step_onsets(sharp.value)  # static indices for metrics.step_metrics
      >>> bool(onsets[0] >= 250), bool(abs(sharp.rate).max() == 0.0)
      (True, True)
    """
    n = _check_n_samples(n_samples)
    h_lo, h_hi = _check_pair("hold_range_s", hold_range_s, 0.0, None, low_inclusive=False)
    if any(map(_is_tracer, (dt_s, h_lo, h_hi, rise_time_s))):
        raise UsageError(
            "random_steps needs static Python numbers for dt_s, hold_range_s and rise_time_s (got a traced value)"
        )
    _check_dt(dt_s)
    l_lo, l_hi = _check_pair("level_range", level_range)
    check_range("rise_time_s", rise_time_s, 0.0, float(h_lo))
    dt = float(dt_s)
    min_hold = max(1, int(round(float(h_lo) / dt)))
    max_hold = max(min_hold, int(round(float(h_hi) / dt)))
    n_segments = n // min_hold + 2  # enough holds to cover the trial (static)
    rise = float(rise_time_s)
    return _random_steps(key, l_lo, l_hi, dt, rise, min_hold, max_hold, n_segments, n, rise != 0.0)


@eager_jit(static_argnums=(5, 6, 7, 8, 9))
def _random_steps(key, l_lo, l_hi, dt, rise, min_hold: int, max_hold: int, n_segments: int, n: int,
                  ramp: bool) -> Reference:
    k_h, k_l = jax.random.split(key)
    holds = jax.random.randint(k_h, (n_segments,), min_hold, max_hold + 1)
    jumps = jnp.cumsum(holds)  # sample where hold i ends and level i + 1 starts
    levels = jax.random.uniform(k_l, (n_segments,), minval=_float(l_lo), maxval=_float(l_hi))
    levels = jnp.concatenate([jnp.zeros((1,), levels.dtype), levels])  # level 0 first
    k = jnp.arange(n, dtype=jumps.dtype)
    seg = jnp.searchsorted(jumps, k, side="right")  # index of the level at sample k
    current = levels[seg]
    if not ramp:
        return Reference(value=current, rate=jnp.zeros_like(current))
    previous = levels[jnp.maximum(seg - 1, 0)]
    start = jnp.where(seg > 0, jumps[jnp.maximum(seg - 1, 0)], 0)
    tau = jnp.clip((k - start).astype(current.dtype) * dt / rise, 0.0, 1.0)
    delta = current - previous
    value = previous + delta * 0.5 * (1.0 - jnp.cos(jnp.pi * tau))
    rate = jnp.where(tau < 1.0, delta * 0.5 * jnp.pi / rise * jnp.sin(jnp.pi * tau), 0.0)
    return Reference(value=value, rate=rate)
