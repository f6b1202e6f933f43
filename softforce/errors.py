"""Exceptions of softforce and the exit codes the command line maps them to.

`UsageError` (exit code 2) is bad input: a parameter out of range, a malformed
log, an unknown configuration key. It subclasses `ValueError` so library users
can catch it as one. `SoftforceError` (exit code 1) is a failure while running:
a simulation that blew up, a non-finite training loss, a locked output folder.
"""

from __future__ import annotations


class SoftforceError(RuntimeError):
    """A run failed (command-line exit code 1)."""

    exit_code = 1


class UsageError(ValueError):
    """Bad input: the message names what is wrong and what is allowed (exit code 2)."""

    exit_code = 2


def check_range(name: str, value, low=None, high=None, *, low_inclusive=True, high_inclusive=True):
    """Raise `UsageError` unless every element of `value` lies in the allowed range.

    Skips silently when `value` is a JAX tracer (checks run before jit).

    Args:
      name: field name used in the message, e.g. ``"HystereticSponge.k_eq_n_per_m"``.
      value: scalar or array-like.
      low: lower bound; ``None`` for unbounded.
      high: upper bound; ``None`` for unbounded.
      low_inclusive: whether `low` itself is allowed.
      high_inclusive: whether `high` itself is allowed.

    Examples:
      >>> check_range("dt_s", 0.008, 0.0, None, low_inclusive=False)
      >>> check_range("dt_s", -1.0, 0.0, None, low_inclusive=False)
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: dt_s must be > 0.0 (got -1.0)
      >>> check_range("n_trials", 0, 1, 100)  # an integer is shown as one
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: n_trials must be in [1, 100] (got 0)
    """
    import numpy as np
    import jax

    if isinstance(value, jax.core.Tracer):
        return
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise UsageError(f"{name} must be finite (got {_fmt(arr)})")
    bad_low = low is not None and np.any(arr < low if low_inclusive else arr <= low)
    bad_high = high is not None and np.any(arr > high if high_inclusive else arr >= high)
    if bad_low or bad_high:
        got = repr(int(value)) if isinstance(value, (int, np.integer)) and not isinstance(value, bool) else _fmt(arr)
        raise UsageError(f"{name} must be {_range_txt(low, high, low_inclusive, high_inclusive)} (got {got})")


def check_whole(name: str, value) -> None:
    """Raise `UsageError` unless every element of `value` is a whole number (a count of samples, say).

    Skips silently when `value` is a JAX tracer.

    Examples:
      >>> check_whole("latency_steps", 3)
      >>> check_whole("latency_steps", 2.5)
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: latency_steps must be a whole number (got 2.5)
    """
    import numpy as np
    import jax

    if isinstance(value, jax.core.Tracer):
        return
    arr = np.asarray(value, dtype=float)
    if np.any(np.isfinite(arr) & (arr != np.round(arr))):
        raise UsageError(f"{name} must be a whole number (got {_fmt(arr)})")


def _range_txt(low, high, li, hi):
    if low is not None and high is not None:
        return f"in {'[' if li else '('}{low}, {high}{']' if hi else ')'}"
    if low is not None:
        return f"{'>=' if li else '>'} {low}"
    return f"{'<=' if hi else '<'} {high}"


def _fmt(arr):
    if arr.ndim == 0:
        return repr(float(arr))
    return f"array of shape {arr.shape}, min {arr.min():.4g}, max {arr.max():.4g}" if arr.size else "empty array"
