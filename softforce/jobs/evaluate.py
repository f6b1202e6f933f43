"""Batched evaluation of the study's controllers on a cell: the searches' and the evaluation's rollouts.

Every function here builds one jitted program that runs many *cases* (a controller with its gains
or hyperparameters and a reference) times many seeds as one `softforce.rollout.rollout_batch` /
`rollout_trials_batch` (the vmap inside the time scan, fast to trace on MJX), and scores each
rollout on the device with `softforce.metrics.score_rollout`, so a paper-scale search never moves
traces to the host. The programs are cached per plant and shape, and take the cell's plant
parameters as an argument, so the tuning, the evaluation and the protocol check of one run compile
each program once, and a run on another cell (or a cell with a parameter changed) reuses them.

Examples:
  >>> from softforce.cells import load_cell
  >>> from softforce.plants import AxisPlant
  >>> plant = AxisPlant()
  >>> fn = fixed_cases_fn(plant, load_cell("ideal"), keep_trace=False)
  >>> fn is fixed_cases_fn(plant, load_cell("ideal"), keep_trace=False)  # one program per plant object and cell
  True
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .. import metrics as metrics_lib
from .. import trajectories as tr
from ..control import (ActorCriticController, EitherController, EitherParams, FeedforwardParams, FeedforwardPIController,
                       PIController, PIParams)
from ..jit import BoundJit, fast_jit
from ..rollout import batch_axes, rollout_batch, rollout_trials_batch
from .study import AC_RANGES, AC_STUDY, FAILED_COST, FF_CONTROLLERS, ac_params

__all__ = ["fixed_cases_fn", "ac_cases_fn", "protocol_check_fn", "ac_and_check_fn", "fixed_case_arrays", "ac_candidate_arrays",
           "stack_refs", "host_scores", "cost", "AC_BATCHED"]

AC_BATCHED = ("actor_lr", "critic_lr", "lam", "explore_std_mps", "explore_std_init_mps", "q11", "q22", "r")
"""The actor-critic parameters that vary per case (the rest are shared)."""


def _per_env(tree, n_seeds):
    """Case-major arrays (C, ...) -> one row per environment (C * S, ...), each case repeated per seed."""
    return jax.tree_util.tree_map(lambda a: jnp.repeat(a, n_seeds, axis=0), tree)


def _env_keys(keys, n_cases):
    """Seed keys (S,) -> (C * S,): case c, seed s at row c * S + s."""
    return keys[jnp.tile(jnp.arange(keys.shape[0]), n_cases)]


def _by_case(tree, n_cases):
    """(C * S, ...) -> (C, S, ...)."""
    return jax.tree_util.tree_map(lambda a: a.reshape((n_cases, -1) + a.shape[1:]), tree)


def _first_seed(trace, keep_trace):
    return jax.tree_util.tree_map(lambda x: x[:, 0], trace) if keep_trace else None


@functools.lru_cache(maxsize=None)
def _onsets():
    return tr.study_step_onsets()  # concrete: computed outside any trace


def _score(trace, status):
    return jax.vmap(metrics_lib.score_rollout, in_axes=(0, 0, None))(trace, status, _onsets())


@functools.lru_cache(maxsize=None)
def fixed_cases_fn(plant, cell, keep_trace: bool, shared: bool = False):
    """Fixed-gain rollouts of cases (C,) that each have their own gains, feedforward weight and reference.

    Args:
      plant: the plant (hashable; the cache key).
      cell: the `softforce.cells.Cell` simulated.
      keep_trace: also return the first seed's trace of every case (for plots).
      shared: the feedforward weight and the reference are one for all cases (a search).

    Returns:
      ``cases(kp, ki, ffw, refs, ff, keys) -> (scores (C, S, ...), trace or None)``: a `softforce.jit.BoundJit`:
      a jitted program with the cell's plant parameters bound as its last argument.
    """
    return BoundJit(_fixed_program(plant, keep_trace, shared), _cell_params(plant, cell))


@functools.lru_cache(maxsize=None)
def _fixed_program(plant, keep_trace: bool, shared: bool):
    ctrl = FeedforwardPIController()
    _onsets()

    def cases(kp, ki, ffw, refs, ff, keys, pp):
        n_cases, n_seeds = kp.shape[0], keys.shape[0]
        batched = ("kp_mps_per_n", "ki_mps_per_ns") + (() if shared else ("ff_scale",))
        params = FeedforwardParams(kp_mps_per_n=kp, ki_mps_per_ns=ki, neural=ff["neural"], filter=ff["filter"], ff_scale=ffw)
        params = dataclasses.replace(params, **{n: _per_env(getattr(params, n), n_seeds) for n in batched})
        out = rollout_batch(plant, pp, ctrl, params, _env_keys(keys, n_cases), in_axes=(None, batch_axes(params, *batched)),
                            force_ref=refs if shared else _per_env(refs, n_seeds))
        return _by_case(_score(out.trace, out.status), n_cases), _first_seed(_by_case(out.trace, n_cases), keep_trace)

    return fast_jit(cases)


@functools.lru_cache(maxsize=None)
def ac_cases_fn(plant, cell, n_train: int, keep_trace: bool, shared: bool = False,
                controller: ActorCriticController = ActorCriticController()):
    """Actor-critic cases (C,): `n_train` training episodes, then one scored episode, per seed.

    Episodes follow the study's protocol (`softforce.rollout.rollout_trials`: each starts with the
    tool back at the preload, sensors re-zeroed, the sponge's memory kept, after the cell's rest);
    the actor-critic keeps its weights and schedules across them.

    Args:
      plant: the plant.
      cell: the `softforce.cells.Cell`.
      n_train: training episodes before the scored one.
      keep_trace: also return the first seed's trace of the scored episode.
      shared: the training and evaluation references are one for all cases (a search).
      controller: the `ActorCriticController` (its static options select a variant).

    Returns:
      ``cases(c, train_refs, eval_refs, keys) -> (scores, trace or None, episode_mse)`` (jitted, the cell's
      plant parameters bound):
      scores of the last episode (C, S, ...), and every episode's MSE (C, S, n_train + 1), the
      learning curve.
    """
    program = _ac_program(plant, float(cell.rest_between_trials_s), n_train, keep_trace, shared, controller)
    return BoundJit(program, _cell_params(plant, cell))


@functools.lru_cache(maxsize=None)
def _ac_program(plant, rest_s: float, n_train: int, keep_trace: bool, shared: bool, controller: ActorCriticController):
    _onsets()

    def cases(c, train_refs, eval_refs, keys, pp):
        n_cases, n_seeds = next(iter(c.values())).shape[0], keys.shape[0]
        params, axes = _ac_env_params(c, n_seeds)
        lead = 0 if shared else 1
        refs = jax.tree_util.tree_map(
            lambda a, b: jnp.concatenate([jnp.stack([a] * n_train, axis=lead), jnp.expand_dims(b, lead)], axis=lead),
            train_refs, eval_refs)
        out = rollout_trials_batch(plant, pp, controller, params, _env_keys(keys, n_cases), in_axes=(None, axes),
                                   force_refs=refs if shared else _per_env(refs, n_seeds), rest_s=rest_s)
        last = jax.tree_util.tree_map(lambda x: x[:, -1], out.trace)
        scores = _score(last, jnp.bitwise_or.reduce(out.status, axis=1))
        episode_mse = jnp.mean((out.trace.force_n - out.trace.force_ref_n) ** 2, axis=-1)
        return (_by_case(scores, n_cases), _first_seed(_by_case(last, n_cases), keep_trace),
                _by_case(episode_mse, n_cases))

    return fast_jit(cases)


def _ac_env_params(c, n_seeds):
    """Case-major actor-critic candidates (C,) -> one row per environment (C * S) and their vmap axes."""
    per = _per_env(c, n_seeds)
    extra = {k: per[k] for k in ("actor_w", "lr_boost", "decay_samples") if k in per}
    params = ac_params(None, per).replace(**extra)
    return params, batch_axes(params, *(AC_BATCHED + tuple(extra)))


@functools.lru_cache(maxsize=None)
def protocol_check_fn(plant, cell, n_trials: int):
    """A PI through the multi-trial protocol: the protocol's own check.

    Compare its trials with the same PI's fresh rollouts on the same keys (the evaluation's PI row:
    `fixed_cases_fn` gives seed s the key ``keys[s]`` too); a faithful protocol gives every trial the
    MSE of a fresh rollout, within the seeds' spread.

    Returns:
      ``check(kp, ki, ref, keys) -> (trial_mse (S, n_trials), trial_failed (S, n_trials))`` (jitted, the
      cell's plant parameters bound).
    """
    return BoundJit(_protocol_program(plant, float(cell.rest_between_trials_s), n_trials), _cell_params(plant, cell))


@functools.lru_cache(maxsize=None)
def _protocol_program(plant, rest_s: float, n_trials: int):
    ctrl = PIController()

    def check(kp, ki, ref, keys, pp):
        params = PIParams(kp, ki)
        refs = jax.tree_util.tree_map(lambda a: jnp.stack([a] * n_trials), ref)
        multi = rollout_trials_batch(plant, pp, ctrl, params, keys, force_refs=refs, rest_s=rest_s)
        return jnp.mean((multi.trace.force_n - multi.trace.force_ref_n) ** 2, axis=-1), multi.status != 0

    return fast_jit(check)


@functools.lru_cache(maxsize=None)
def ac_and_check_fn(plant, cell, n_train: int, n_check: int, keep_trace: bool,
                    controller: ActorCriticController = ActorCriticController()):
    """`ac_cases_fn` (not shared) and `protocol_check_fn` as one multi-trial rollout: one time loop for both.

    The actor-critic's environments and the check's PI environments are one batch of an
    `softforce.control.EitherController`, run for ``max(n_train + 1, n_check)`` trials; each kind
    reads its own trials (an actor-critic's scored episode is its ``n_train``-th, the check's are the
    first `n_check`). Every environment keeps its key and its trajectory: the traces, scores and
    failures are the two programs' bits, the episodes' mean squared errors (reduced over a larger
    array) agree to float32 rounding (tests/test_study.py). On a GPU, where each time loop costs
    its steps' latency whatever the batch, the evaluation runs one multi-trial loop instead of two.

    Returns:
      ``fn(c, train_refs, eval_refs, keys, kp, ki, check_ref) -> (scores, trace or None, episode_mse,
      trial_mse, trial_failed)`` (jitted, the cell's plant parameters bound): `ac_cases_fn`'s three
      results and `protocol_check_fn`'s two.
    """
    program = _ac_and_check_program(plant, float(cell.rest_between_trials_s), n_train, n_check, keep_trace, controller)
    return BoundJit(program, _cell_params(plant, cell))


@functools.lru_cache(maxsize=None)
def _ac_and_check_program(plant, rest_s: float, n_train: int, n_check: int, keep_trace: bool,
                          controller: ActorCriticController):
    _onsets()
    either = EitherController(controller, PIController())
    n_trials = max(n_train + 1, n_check)

    def cases(c, train_refs, eval_refs, keys, kp, ki, check_ref, pp):
        n_cases, n_seeds = next(iter(c.values())).shape[0], keys.shape[0]
        ac, ac_axes = _ac_env_params(c, n_seeds)
        # The check's environments take the first case's actor-critic parameters (never used: the PI drives them).
        ac = jax.tree_util.tree_map(lambda a, ax: a if ax is None else jnp.concatenate([a, jnp.repeat(a[:1], n_seeds, axis=0)]),
                                    ac, ac_axes)
        n_ac = n_cases * n_seeds
        pi = PIParams(jnp.full((n_ac + n_seeds,), kp), jnp.full((n_ac + n_seeds,), ki))
        params = EitherParams(ac, pi, jnp.arange(n_ac + n_seeds) >= n_ac)
        axes = EitherParams(ac_axes, PIParams(0, 0), 0)
        ac_refs = jax.tree_util.tree_map(lambda a, b: jnp.stack([a] * n_train + [b] * (n_trials - n_train), axis=1),
                                         train_refs, eval_refs)  # (C, trials, T): trained, scored, then unread
        check_refs = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n_seeds, n_trials) + a.shape), check_ref)
        refs = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([_per_env(a, n_seeds), b]), ac_refs, check_refs)
        out = rollout_trials_batch(plant, pp, either, params, jnp.concatenate([_env_keys(keys, n_cases), keys]),
                                   in_axes=(None, axes), force_refs=refs, rest_s=rest_s)
        trace = jax.tree_util.tree_map(lambda x: x[:n_ac], out.trace)
        last = jax.tree_util.tree_map(lambda x: x[:, n_train], trace)
        scores = _score(last, jnp.bitwise_or.reduce(out.status[:n_ac, : n_train + 1], axis=1))
        mse = jnp.mean((out.trace.force_n - out.trace.force_ref_n) ** 2, axis=-1)  # to float32 rounding of the two programs
        return (_by_case(scores, n_cases), _first_seed(_by_case(last, n_cases), keep_trace),
                _by_case(mse[:n_ac, : n_train + 1], n_cases), mse[n_ac:, :n_check], out.status[n_ac:, :n_check] != 0)

    return fast_jit(cases)


def _cell_params(plant, cell):
    """The cell's plant parameters, an argument of the programs above (not a constant in them): the
    programs of one plant serve every cell with the same structure, so a run on another cell, or on
    a cell with one parameter changed, compiles nothing new (tests/test_study.py)."""
    return cell.plant_params(plant.default_params())


def stack_refs(refs):
    """Stack references (pytrees) along a new leading case axis."""
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *refs)


def fixed_case_arrays(jobs):
    """jobs: [(controller name, kp array, ki array, reference or None)] -> concatenated case arrays.

    Returns:
      ``(kp, ki, ffw, refs)``: gains (m/s per N, m/s per N s; ki 0 for P and P+FF), the
      feedforward weight (1 for P+FF and PI+FF) and the stacked references (None if none given).
    """
    kp, ki, ffw, refs = [], [], [], []
    for name, kp_, ki_, ref in jobs:
        kp_ = np.asarray(kp_, float)
        kp.append(kp_)
        ki.append(np.zeros_like(kp_) if name in ("P", "P+FF") else np.asarray(ki_, float))
        ffw.append(np.full(kp_.shape, 1.0 if name in FF_CONTROLLERS else 0.0))
        refs += [ref] * len(kp_)
    refs = None if refs[0] is None else stack_refs(refs)
    return jax.device_put((_host_float(np.concatenate(kp)), _host_float(np.concatenate(ki)),
                           _host_float(np.concatenate(ffw)))) + (refs,)


def _host_float(x):
    """`x` as a host array of JAX's default float (what ``jnp.asarray(x, float)`` gives, without a compiled program)."""
    return np.asarray(x, jnp.result_type(float))


def ac_candidate_arrays(shape, cands):
    """Actor-critic candidates as case arrays, with the study's reward weights for `shape`."""
    n = len(next(iter(cands.values())))
    cj = {k: _host_float(v) for k, v in cands.items() if k in AC_RANGES or k in ("lr_boost", "decay_samples")}
    if "actor_w" in cands:
        cj["actor_w"] = _host_float(cands["actor_w"])
    return jax.device_put(cj | {k: np.full(n, v, jnp.result_type(float)) for k, v in AC_STUDY[shape].items()})


def host_scores(scores, shape, lo, hi):
    """Rows lo:hi of device scores as numpy; the step metrics only for steps."""
    keep = ("mse", "contact_losses", "failed") + (("transition_samples", "transition_mean", "steady_state_mse") if shape == "step" else ())
    return {k: np.asarray(scores[k])[lo:hi] for k in keep}


def cost(scores):
    """The search cost of candidates: mean over seeds of the MSE (N^2), `FAILED_COST` for a failed rollout."""
    return np.where(scores["failed"], FAILED_COST, scores["mse"]).mean(axis=-1)
