"""The study's tracking metrics: force MSE for sinusoids, transition periods and steady-state MSE for steps.

The error is ``e = reference - force`` (N). For sinusoids the study reports the
mean squared error (N^2, `force_mse`). For steps (`step_metrics`) it reports,
for each step of a trial, the transition period in samples from the step's
onset until ``|e| < 1 N`` (its definition of steady state), their mean, and the
MSE in steady state. `count_events` counts events such as contact losses from a
boolean flag series (rising edges, not flagged samples). `fault_metrics` counts,
per rollout, the samples each injected fault acted on, the contact losses and the
protective stops (`softforce.sensors` fault flags, `softforce.rollout.Trace`).

All functions are pure JAX (``jax.jit`` and ``jax.vmap`` work; step onsets are
integer arrays of static length and may be traced), and accept numpy inputs.

Examples:
  >>> import numpy as np
  >>> n = np.arange(30)
  >>> ref = np.where((n >= 10) & (n < 20), 5.0, 0.0)  # up at 10, down at 20
  >>> force = np.where((n >= 13) & (n < 22), 5.0, 0.0)  # 3 and 2 samples late
  >>> m = step_metrics(force, ref, [10, 20])
  >>> m.transition_samples.tolist(), m.settled.tolist(), float(m.transition_mean), float(m.steady_state_mse)
  ([3, 2], [True, True], 2.5, 0.0)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .errors import UsageError, check_range
from .jit import eager_jit

__all__ = [
    "StepMetrics",
    "force_mse",
    "step_metrics",
    "count_events",
    "FaultMetrics",
    "fault_metrics",
    "score_rollout",
    "STEADY_STATE_THRESHOLD_N",
    "TRANSITION_MODES",
]

STEADY_STATE_THRESHOLD_N = 1.0
"""The study's steady-state band: |e| < 1 N."""
TRANSITION_MODES = ("first_entry", "settle")
"""How `step_metrics` ends a transition (see there)."""


@struct.dataclass
class StepMetrics:
    """Metrics of a step response, one entry per step onset.

    Attributes:
      transition_samples: (n_steps,) int, samples from each onset until the end
        of the transition; a step that never settles counts its whole segment
        (to the next onset or the end of the trial), a lower bound.
      settled: (n_steps,) bool, whether the step reached steady state within its
        segment.
      transition_mean: () float, mean of `transition_samples` over all steps
        (unsettled steps included at their censored length).
      steady_state_mse: () float, mean squared error (N^2) over the steady-state
        samples of all steps pooled (from the end of each transition to the
        next onset); NaN when there are none.
      steady_state_samples: () int, number of samples pooled in `steady_state_mse`.
    """

    transition_samples: jax.Array
    settled: jax.Array
    transition_mean: jax.Array
    steady_state_mse: jax.Array
    steady_state_samples: jax.Array


def _is_tracer(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _shape(x):
    return tuple(x.shape) if hasattr(x, "shape") else np.shape(x)


def _broadcast_shape(**arrays):
    shapes = {name: _shape(a) for name, a in arrays.items()}
    try:
        return np.broadcast_shapes(*shapes.values())
    except ValueError:
        txt = ", ".join(f"{k} {v}" for k, v in shapes.items())
        raise UsageError(f"shapes must broadcast together (got {txt})") from None


def _float(x):
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))


def _array(x):
    """`x` as one argument of a jitted core (a list or tuple would be a pytree of scalars)."""
    return np.asarray(x) if isinstance(x, (list, tuple)) else x


def force_mse(force_n, reference_n, mask=None, *, axis: int = -1) -> jax.Array:
    """Mean squared force error (N^2), ``mean((reference_n - force_n)^2)`` over `axis`.

    Args:
      force_n: measured force (N), shape ``(..., T)``.
      reference_n: reference force (N), broadcastable with `force_n`.
      mask: optional boolean array broadcastable with `force_n`; only samples
        where it is True count (e.g. False after a protective stop or during a
        filter's start-up transient). A row with no True sample gives NaN.
      axis: time axis (static), the last by default.

    Returns:
      Array of the broadcast shape without `axis` (a scalar for 1-D inputs).

    Examples:
      >>> round(float(force_mse([1.0, 2.0, 4.0], [1.0, 1.0, 1.0])), 4)
      3.3333
      >>> float(force_mse([1.0, 2.0, 4.0], [1.0, 1.0, 1.0], mask=[True, True, False]))
      0.5
    """
    if mask is None:
        _broadcast_shape(force_n=force_n, reference_n=reference_n)
    else:
        _broadcast_shape(force_n=force_n, reference_n=reference_n, mask=mask)
        mask = _array(mask)
    return _force_mse(_array(force_n), _array(reference_n), mask, axis=axis)


# The array arithmetic of each metric: called eagerly, one program per shape (not one per operation); traced
# (a job's jit and vmap), inline as written (`softforce.jit.eager_jit`).
@eager_jit(static_argnames=("axis",))
def _force_mse(force_n, reference_n, mask, *, axis):
    e2 = jnp.square(_float(reference_n) - _float(force_n))
    if mask is None:
        return jnp.mean(e2, axis=axis)
    m = jnp.broadcast_to(jnp.asarray(mask, dtype=bool), e2.shape)
    count = jnp.sum(m, axis=axis)
    total = jnp.sum(jnp.where(m, e2, 0.0), axis=axis)
    return jnp.where(count > 0, total / jnp.maximum(count, 1), jnp.nan)


def _check_onsets(onsets, n_samples):
    """Integer onsets, 1-D, non-empty; when concrete, strictly increasing inside [0, n_samples)."""
    if _is_tracer(onsets):
        if onsets.ndim != 1 or onsets.shape[0] < 1 or not jnp.issubdtype(onsets.dtype, jnp.integer):
            raise UsageError(
                f"onsets must be a non-empty 1-D integer array (got {onsets.dtype} of shape {onsets.shape})"
            )
        return onsets.astype(jnp.int32)
    arr = np.asarray(onsets)
    if arr.ndim != 1 or arr.size < 1:
        raise UsageError(f"onsets must be a non-empty 1-D array of sample indices (got shape {arr.shape})")
    whole = np.issubdtype(arr.dtype, np.floating) and np.all(arr == np.round(arr))
    if not (np.issubdtype(arr.dtype, np.integer) or whole):
        raise UsageError(f"onsets must be integer sample indices (got {arr.tolist()})")
    arr = arr.astype(np.int64)
    if arr.min() < 0 or arr.max() >= n_samples:
        raise UsageError(f"onsets must lie in [0, {n_samples}) (got min {arr.min()}, max {arr.max()})")
    if np.any(np.diff(arr) <= 0):
        raise UsageError(f"onsets must be strictly increasing (got {arr.tolist()})")
    return jnp.asarray(arr, dtype=jnp.int32)


def step_metrics(
    force_n,
    reference_n,
    onsets,
    threshold_n=STEADY_STATE_THRESHOLD_N,
    *,
    mode: str = "first_entry",
) -> StepMetrics:
    """Transition periods and steady-state MSE of a step response (the study's step metrics).

    Each onset starts a segment that ends at the next onset (or at the end of
    the trial); samples before the first onset are ignored. Within a segment,
    with ``e = reference_n - force_n``, the transition ends at:

    * ``mode="first_entry"`` (the study's definition): the first sample with
      ``|e| < threshold_n``; 0 if the error is already in the band at the onset.
    * ``mode="settle"``: the first sample after which ``|e|`` stays below
      `threshold_n` to the end of the segment (settles and stays), i.e. one
      past the last sample with ``|e| >= threshold_n``.

    A step whose transition does not end inside its segment has
    ``settled=False`` and a transition equal to the segment length. Steady
    state is the rest of each segment, from the end of its transition to the
    next onset; `steady_state_mse` pools those samples over all steps (in
    ``"first_entry"`` mode they may include excursions out of the band).

    Args:
      force_n: measured force (N), shape ``(T,)``; ``jax.vmap`` for batches.
      reference_n: reference force (N), shape ``(T,)``.
      onsets: step onsets, integer sample indices, shape ``(n_steps,)``,
        strictly increasing in ``[0, T)`` (checked when concrete); e.g.
        `softforce.trajectories.study_step_onsets()`. May be traced (its length
        is static).
      threshold_n: steady-state band (N), > 0; 1 N in the study. May be traced.
      mode: ``"first_entry"`` or ``"settle"`` (static).

    Returns:
      `StepMetrics`.

    Examples:
      >>> import numpy as np
      >>> n = np.arange(40)
      >>> ref = np.where(n >= 10, 5.0, 0.0)
      >>> force = np.where(n >= 10, 5.0 * (1.0 - 0.5 ** (n - 10)), 0.0)  # e = 5 / 2^k
      >>> m = step_metrics(force, ref, [10])
      >>> int(m.transition_samples[0]), bool(m.settled[0]), int(m.steady_state_samples)
      (3, True, 27)
      >>> force[20] = 0.0  # a dip out of the band in steady state
      >>> step_metrics(force, ref, [10], mode="settle").transition_samples.tolist()
      [11]
    """
    if mode not in TRANSITION_MODES:
        raise UsageError(f"mode must be one of {', '.join(map(repr, TRANSITION_MODES))} (got {mode!r})")
    check_range("threshold_n", threshold_n, 0.0, None, low_inclusive=False)
    f_shape, r_shape = _shape(force_n), _shape(reference_n)
    if len(f_shape) != 1 or f_shape != r_shape:
        raise UsageError(
            f"force_n and reference_n must be 1-D of the same length (got shapes {f_shape} and "
            f"{r_shape}); use jax.vmap for batches"
        )
    starts = _check_onsets(onsets, f_shape[0])
    return _step_metrics(_array(force_n), _array(reference_n), starts, _array(threshold_n), mode=mode)


@eager_jit(static_argnames=("mode",))
def _step_metrics(force_n, reference_n, starts, threshold_n, *, mode):
    n_samples = force_n.shape[0]
    e = _float(reference_n) - _float(force_n)
    in_band = jnp.abs(e) < threshold_n

    ends = jnp.concatenate([starts[1:], jnp.array([n_samples], dtype=jnp.int32)])
    seg_len = ends - starts
    k = jnp.arange(n_samples, dtype=jnp.int32)
    in_seg = (k >= starts[:, None]) & (k < ends[:, None])  # (n_steps, T)

    if mode == "first_entry":
        hit = in_seg & in_band
        settled = jnp.any(hit, axis=1)
        first = jnp.argmax(hit, axis=1).astype(jnp.int32)
        transition = jnp.where(settled, first - starts, seg_len)
    else:
        out = in_seg & ~in_band
        last_out = jnp.max(jnp.where(out, k, starts[:, None] - 1), axis=1)
        transition = last_out + 1 - starts
        settled = transition < seg_len

    steady = in_seg & (k >= (starts + transition)[:, None])
    count = jnp.sum(steady)
    total = jnp.sum(jnp.where(steady, jnp.square(e), 0.0))
    mse = jnp.where(count > 0, total / jnp.maximum(count, 1), jnp.nan)
    return StepMetrics(
        transition_samples=transition,
        settled=settled,
        transition_mean=jnp.mean(transition.astype(e.dtype)),
        steady_state_mse=mse,
        steady_state_samples=count.astype(jnp.int32),
    )


def count_events(flags, *, axis: int = -1, count_initial: bool = True) -> jax.Array:
    """Number of events in a boolean flag series: its rising edges (False -> True).

    A run of consecutive True samples (e.g. one contact loss lasting many
    samples) is one event.

    Args:
      flags: boolean (or 0/1) array, time along `axis`.
      axis: time axis (static), the last by default.
      count_initial: whether a flag already True at the first sample counts as
        an event (as if it were False before the trial), True by default.

    Returns:
      int32 array of the input shape without `axis`.

    Examples:
      >>> int(count_events([False, True, True, False, True, False]))
      2
      >>> flags = [True, True, False, True]
      >>> int(count_events(flags)), int(count_events(flags, count_initial=False))
      (2, 1)
    """
    return _count_events(_array(flags), axis=axis, count_initial=count_initial)


@eager_jit(static_argnames=("axis", "count_initial"))
def _count_events(flags, *, axis, count_initial):
    f = jnp.moveaxis(jnp.asarray(flags).astype(bool), axis, -1)
    if f.shape[-1] == 0:
        return jnp.zeros(f.shape[:-1], dtype=jnp.int32)
    rising = jnp.sum(f[..., 1:] & ~f[..., :-1], axis=-1, dtype=jnp.int32)
    if count_initial:
        rising = rising + f[..., 0].astype(jnp.int32)
    return rising


@struct.dataclass
class FaultMetrics:
    """What went wrong in a rollout, counted (see `fault_metrics`).

    Attributes:
      fault_samples: () int, samples with any fault flag.
      samples_by_fault: (n_kinds,) int, samples flagged with each fault, in the order of
        `softforce.sensors.FAULT_KINDS` (force dropout, force spike, position spike,
        latency jitter, sponge slid, stiffer sponge, contact loss).
      contact_losses: () int, contact-loss events (the tool leaving the sponge; a trial
        starting out of contact does not count).
      protective_stops: () int, protective stops (0 or 1 per trial: the arm stays stopped).
    """

    fault_samples: jax.Array
    samples_by_fault: jax.Array
    contact_losses: jax.Array
    protective_stops: jax.Array


def fault_metrics(fault, contact, stopped, *, axis: int = -1) -> FaultMetrics:
    """Count fault-flagged samples, contact losses and protective stops of rollouts.

    Args:
      fault: int bit fields of `softforce.sensors.FAULT_*` flags (`Trace.fault`), time along `axis`.
      contact: bool, tool touching the sponge (`Trace.contact`), same shape.
      stopped: bool, protective stop active (`Trace.stopped`), same shape.
      axis: time axis (static), the last by default.

    Returns:
      `FaultMetrics`, each field of the input shape without `axis` (plus the kinds axis
      last for `samples_by_fault`).

    Examples:
      >>> import numpy as np
      >>> fault = np.array([0, 1, 1, 64, 64, 0])      # two dropouts, then a forced contact loss
      >>> contact = np.array([1, 1, 1, 0, 0, 1], bool)
      >>> stopped = np.zeros(6, bool)
      >>> m = fault_metrics(fault, contact, stopped)
      >>> int(m.fault_samples), m.samples_by_fault.tolist(), int(m.contact_losses), int(m.protective_stops)
      (4, [2, 0, 0, 0, 0, 0, 2], 1, 0)
    """
    _broadcast_shape(fault=fault, contact=contact, stopped=stopped)
    return _fault_metrics(_array(fault), _array(contact), _array(stopped), axis=axis)


@eager_jit(static_argnames=("axis",))
def _fault_metrics(fault, contact, stopped, *, axis):
    from .sensors import FAULT_KINDS

    f = jnp.moveaxis(jnp.asarray(fault).astype(jnp.int32), axis, -1)
    bits = jnp.asarray(list(FAULT_KINDS), jnp.int32)
    by_kind = jnp.sum((f[..., None] & bits) != 0, axis=-2, dtype=jnp.int32)
    return FaultMetrics(
        fault_samples=jnp.sum(f != 0, axis=-1, dtype=jnp.int32),
        samples_by_fault=by_kind,
        contact_losses=_count_events(~jnp.asarray(contact, bool), axis=axis, count_initial=False),
        protective_stops=_count_events(stopped, axis=axis, count_initial=True),
    )


def score_rollout(trace, status, onsets=(), *, is_step=True, stop_step=None) -> dict:
    """Every job's metrics of one rollout, on device: the one scorer of softforce.

    Reproduce, sweep, tune's reports and robustness all score rollouts with this function
    (``jax.vmap`` it over a batch), so a metric means the same everywhere.

    Args:
      trace: a `softforce.rollout.Trace` of one rollout, fields of shape ``(T,)``.
      status: the rollout's status bits (0: ran to the end); nonzero counts as failed.
      onsets: step onsets (samples); empty for a sinusoid or a horizon shorter than the first
        step (the step metrics are then NaN / -1).
      is_step: whether the reference is a step; may be traced (a batch of mixed references):
        the step metrics are NaN / -1 where it is False.
      stop_step: the sample of a protective stop (-1: none), passed through when given.

    Returns:
      ``{"mse" (N^2), "max_abs_force_error" (N), "contact_losses", "failed", "status",
      "transition_samples" (per step, samples), "transition_mean" (samples),
      "steady_state_mse" (N^2), "settled_steps", "steady_state_samples"}`` plus
      ``"stop_step"`` when given.

    Examples:
      >>> import types, jax.numpy as jnp
      >>> f = jnp.linspace(0.0, 5.0, 20)  # any object with force_n, force_ref_n, contact
      >>> tr = types.SimpleNamespace(force_n=f, force_ref_n=jnp.full(20, 5.0), contact=jnp.ones(20, bool))
      >>> s = score_rollout(tr, 0, [0])
      >>> round(float(s["mse"]), 3), int(s["transition_samples"][0]), bool(s["failed"])
      (8.553, 16, False)
    """
    starts = _check_onsets(onsets, _shape(trace.force_n)[-1]) if len(onsets) else np.zeros((0,), np.int32)
    stop = None if stop_step is None else _array(stop_step)
    return _score_rollout(_array(trace.force_n), _array(trace.force_ref_n), _array(trace.contact), _array(status),
                          starts, _array(is_step), stop)


@eager_jit
def _score_rollout(f, r, contact, status, starts, is_step, stop_step):
    nan = jnp.full((), jnp.nan, _float(f).dtype)
    if starts.shape[0]:
        sm = _step_metrics(f, r, starts, STEADY_STATE_THRESHOLD_N, mode="first_entry")
        out_step = {
            "transition_samples": jnp.where(is_step, sm.transition_samples, -1).astype(jnp.int32),
            "transition_mean": jnp.where(is_step, sm.transition_mean, nan),
            "steady_state_mse": jnp.where(is_step, sm.steady_state_mse, nan),
            "settled_steps": jnp.where(is_step, jnp.sum(sm.settled), -1).astype(jnp.int32),
            "steady_state_samples": jnp.where(is_step, sm.steady_state_samples, -1).astype(jnp.int32),
        }
    else:
        minus = jnp.full((), -1, jnp.int32)
        out_step = {"transition_samples": jnp.zeros((0,), jnp.int32), "transition_mean": nan, "steady_state_mse": nan,
                    "settled_steps": minus, "steady_state_samples": minus}
    status = jnp.asarray(status)
    out = {
        "mse": _force_mse(f, r, None, axis=-1),
        "max_abs_force_error": jnp.max(jnp.abs(_float(r) - _float(f))),
        "contact_losses": _count_events(~contact, axis=-1, count_initial=False).astype(jnp.int32),
        "failed": status != 0,
        "status": status.astype(jnp.int32),
        **out_step,
    }
    if stop_step is not None:
        out["stop_step"] = jnp.asarray(stop_step).astype(jnp.int32)
    return out
