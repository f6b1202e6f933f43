"""Optimiser settings as values of a compiled step, not constants in it.

optax's schedules take their settings as Python numbers, which a jitted step bakes into its program: another
learning rate or step count compiles the step again. `tune` and `identify` instead keep their optimisers'
settings in an `optax.inject_hyperparams` state (`with_hyperparams`) and compute the learning rate's cosine
decay in the step (`cosine_decay`), so one compiled step serves every setting.

Examples:
  >>> import optax
  >>> [round(float(cosine_decay(0.3, t, 10.0, 0.1)), 6) for t in (0, 5, 20)]
  [0.3, 0.165, 0.03]
  >>> [round(float(optax.cosine_decay_schedule(0.3, 10, 0.1)(t)), 6) for t in (0, 5, 20)]  # optax's own
  [0.3, 0.165, 0.03]
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["cosine_decay", "with_hyperparams"]


def cosine_decay(init_value, count, decay_steps, alpha):
    """``optax.cosine_decay_schedule(init_value, decay_steps, alpha)(count)``, with every argument a value.

    Args:
      init_value: the starting rate.
      count: the step (an integer array, as an optax state's ``count``).
      decay_steps: steps over which the rate decays (as a float; it stays at its floor after them).
      alpha: the floor, as a fraction of `init_value`.

    Returns:
      ``init_value * ((1 - alpha) * 0.5 * (1 + cos(pi * min(count, decay_steps) / decay_steps)) + alpha)``, in the
      dtype of `decay_steps`.
    """
    t = jnp.minimum(jnp.asarray(count).astype(jnp.result_type(decay_steps)), decay_steps)
    return init_value * ((1.0 - alpha) * (0.5 * (1.0 + jnp.cos(jnp.pi * t / decay_steps))) + alpha)


def with_hyperparams(state, **values):
    """An `optax.inject_hyperparams` state with some of its hyperparameters replaced (arrays or numbers)."""
    return state._replace(hyperparams={**state.hyperparams, **values})
