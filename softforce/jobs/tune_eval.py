"""Exact evaluation of tuned gains, the study's grid search, and the comparison of the two (`benchmark`).

Evaluation always uses the exact sponge (no smoothing) and the configured sensors, on
held-out seeds; a failed rollout counts `softforce.jobs.study.FAILED_COST`. `grid_search`
is the study's search at paper scale (a 32 x 32 log grid over the declared ranges, 8 seeds a
candidate); `benchmark` compares it with gradient tuning (`softforce.jobs.tune_grad.tune`)
at a tenth of its rollouts.

Examples:
  >>> from softforce.jobs.tune import TuneConfig
  >>> import jax
  >>> cfg = TuneConfig(controller="P", n_steps=100, sensors="ideal")
  >>> evaluate(cfg, {"kp_mps_per_n": 1e-3, "ki_mps_per_ns": 0.0}, jax.random.split(jax.random.key(0), 2)).shape
  (2,)
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from .. import trajectories as tr
from ..config import to_dict
from ..errors import UsageError
from ..jit import BoundJit
from ..rollout import SafetyLimits, rollout
from .study import FAILED_COST, KI_RANGE, KP_RANGE, parse_reference
from .tune_grad import (
    ROLLOUTS_PER_GRADIENT,
    controller_of,
    cached_program,
    measure_gradient_cost,
    plant_params,
    tune,
)

__all__ = ["evaluate", "grid_search", "benchmark"]

def _eval_fn(cfg, plant=None, ff=None, safety: SafetyLimits = SafetyLimits()):
    """jit fn(kp (C,), ki (C,), ff_scale (C,), keys (S,)) -> (mse, status), (C, S); exact sponge.

    A `softforce.jit.BoundJit`: the cell's plant parameters are an argument of the program, which is
    cached without feedforward and shared by every cell and sensor setting.
    """
    from ..plants import AxisPlant

    plant = AxisPlant() if plant is None else plant
    return BoundJit(_eval_program(cfg, plant, ff, safety), plant_params(cfg, plant, smooth=False))


@cached_program
def _eval_program(cfg, plant, ff, safety: SafetyLimits):
    ref = tr.study_force_reference(*parse_reference(cfg.reference), n_samples=cfg.n_steps)

    def one(kp, ki, ffs, key, base):
        ctrl, cparams = controller_of(cfg, {"kp_mps_per_n": kp, "ki_mps_per_ns": ki, "ff_scale": ffs}, ff)
        out = rollout(plant, base, ctrl, cparams, key, force_ref=ref, safety=safety)
        return jnp.mean(jnp.square(out.trace.force_ref_n - out.trace.force_n)), out.status

    return jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, None, None, 0, None)), in_axes=(0, 0, 0, None, None)))


def _costs(mse, status):
    mse, status = np.asarray(mse, float), np.asarray(status)
    return np.where((status != 0) | ~np.isfinite(mse), FAILED_COST, mse)


def evaluate(cfg, gains, keys, *, plant=None, ff=None) -> np.ndarray:
    """Per-seed cost (N^2) of fixed gains on the exact sponge with the configured sensors.

    Args:
      cfg: the `softforce.jobs.tune.TuneConfig` (reference, horizon, sensors, controller).
      gains: ``{"kp_mps_per_n", "ki_mps_per_ns"[, "ff_scale"]}``, or a list of them
        (evaluated in one call).
      keys: PRNG keys, shape (S,); every gain setting sees the same keys.

    Returns:
      (S,) MSE per seed, or (len(gains), S) for a list; a failed rollout counts `FAILED_COST`.
    """
    many = isinstance(gains, (list, tuple))
    rows = list(gains) if many else [gains]
    col = lambda k, d: jnp.asarray([float(g.get(k, d)) for g in rows])  # noqa: E731
    mse, status = _eval_fn(cfg, plant, ff)(col("kp_mps_per_n", 0.0), col("ki_mps_per_ns", 0.0), col("ff_scale", 1.0), keys)
    costs = _costs(mse, status)
    return costs if many else costs[0]


def grid_search(cfg, side: int = 32, n_seeds: int = 8, *, seed: int = 1, chunk: int = 1024, plant=None,
                progress: bool = False) -> dict:
    """The study's grid search at paper scale: a side x side log grid (P: side values) x n_seeds.

    Ranges: kp in `softforce.jobs.study.KP_RANGE`, ki in `softforce.jobs.study.KI_RANGE` (those of
    `softforce.jobs.reproduce`). The best candidate has the lowest mean cost over the seeds.

    Args:
      cfg: the `softforce.jobs.tune.TuneConfig` (controller, reference, sensors, rollout length).
      side: grid points per gain.
      n_seeds: seeds each candidate is scored on.
      seed: seed of those seeds.
      chunk: rollouts per jitted call.
      plant: the plant (default: the axis plant).
      progress: show a tqdm bar over the chunks.

    Returns:
      ``{"kp_mps_per_n", "ki_mps_per_ns", "cost", "rollouts", "wall_s", "compile_s", "candidates"}``.
    """
    from .progress import bar

    kp = np.exp(np.linspace(*np.log(KP_RANGE), side))
    if cfg.controller == "PI":
        kp, ki = np.meshgrid(kp, np.exp(np.linspace(*np.log(KI_RANGE), side)), indexing="ij")
        kp, ki = kp.ravel(), ki.ravel()
    else:
        ki = np.zeros_like(kp)
    keys = jax.random.split(jax.random.key(seed), n_seeds)
    fn = _eval_fn(cfg, plant)
    per = max(1, chunk // n_seeds)
    pad = (-len(kp)) % per
    kp_p, ki_p = np.r_[kp, np.repeat(kp[:1], pad)], np.r_[ki, np.repeat(ki[:1], pad)]
    ones = jnp.ones(per)
    t0 = time.perf_counter()
    jax.block_until_ready(fn.lower(jnp.asarray(kp_p[:per]), jnp.asarray(ki_p[:per]), ones, keys).compile())
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    costs = []
    for i in bar(range(0, len(kp_p), per), desc="grid", unit="chunk", enabled=progress):
        mse, status = fn(jnp.asarray(kp_p[i : i + per]), jnp.asarray(ki_p[i : i + per]), ones, keys)
        costs.append(_costs(mse, status))
    wall = time.perf_counter() - t0
    cost = np.concatenate(costs)[: len(kp)].mean(axis=1)
    i = int(np.argmin(cost))
    return {"kp_mps_per_n": float(kp[i]), "ki_mps_per_ns": float(ki[i]), "cost": float(cost[i]),
            "rollouts": int(len(kp) * n_seeds), "candidates": int(len(kp)), "wall_s": wall, "compile_s": compile_s}


def benchmark(
    cfg,
    *,
    grid_side: int = 32,
    grid_seeds: int = 8,
    eval_seeds: int = 16,
    budget_fraction: float = 0.1,
    plant=None,
    log=print,
    progress: bool = False,
) -> dict:
    """Gradient tuning against the grid search at a tenth of its rollouts, on held-out seeds.

    The grid (`grid_search`) picks its best candidate on ``grid_seeds`` seeds; `tune` runs
    with ``cfg`` (its rollouts must be at most ``budget_fraction`` of the grid's); then both
    gains are evaluated on the same ``eval_seeds`` held-out seeds (exact sponge). Prints and
    returns the numbers; ``progress`` shows tqdm bars over the grid's chunks and the tuning.

    Args:
      cfg: the `softforce.jobs.tune.TuneConfig` of the tuning and of every rollout.
      grid_side: grid points per gain.
      grid_seeds: seeds each grid candidate is scored on.
      eval_seeds: held-out seeds of the comparison.
      budget_fraction: largest allowed ratio of the tuning's rollouts to the grid's
        (dimensionless).
      plant: the plant (default: the axis plant).
      log: where the one-line messages go.
      progress: show tqdm bars.

    Returns:
      ``{"grid": {...}, "tuned": {...}, "gradient_cost": {...}, "budget_ok", "tuned_beats_grid", "config"}``;
      costs in N^2, times in s.

    Raises:
      UsageError: the tuning would use more rollouts than the budget.

    Examples:
      The budget is checked before anything runs:

      >>> from softforce.jobs.tune import TuneConfig
      >>> benchmark(TuneConfig(iterations=100, batch=2), grid_side=4, grid_seeds=2)
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: tuning counts 600 rollouts (iterations x batch x 3), more than 0.1 of the grid's 32; lower --iterations or --batch
    """
    grid_rollouts = (grid_side ** 2 if cfg.controller == "PI" else grid_side) * grid_seeds
    tune_rollouts = cfg.iterations * cfg.batch * ROLLOUTS_PER_GRADIENT
    if tune_rollouts > budget_fraction * grid_rollouts:
        raise UsageError(
            f"tuning counts {tune_rollouts} rollouts (iterations x batch x {ROLLOUTS_PER_GRADIENT}), more than "
            f"{budget_fraction:g} of the grid's {grid_rollouts}; lower --iterations or --batch"
        )
    grid = grid_search(cfg, grid_side, grid_seeds, plant=plant, progress=progress)
    log(f"grid: {grid['candidates']} candidates x {grid_seeds} seeds = {grid['rollouts']} rollouts in "
        f"{grid['wall_s']:.1f} s (+{grid['compile_s']:.1f} s compile); best kp={grid['kp_mps_per_n']:.3g}, "
        f"ki={grid['ki_mps_per_ns']:.3g}, cost {grid['cost']:.5g} N^2 on its own seeds")
    res = tune(cfg, plant=plant, progress=progress)
    log(f"tune: {cfg.iterations} steps x {cfg.batch} rollouts = {res.rollouts} rollouts counted in {res.wall_s:.1f} s "
        f"(+{res.compile_s:.1f} s compile); kp={res.gains['kp_mps_per_n']:.3g}, ki={res.gains['ki_mps_per_ns']:.3g}")
    keys = jax.random.split(jax.random.key(10_000 + cfg.seed), eval_seeds)
    grid_keys = jax.random.split(jax.random.key(1), grid_seeds)
    both = evaluate(cfg, [grid, res.gains], jnp.concatenate([keys, grid_keys]), plant=plant)
    g_eval, t_eval, t_on_grid_seeds = both[0, :eval_seeds], both[1, :eval_seeds], both[1, eval_seeds:]
    gc = measure_gradient_cost(cfg, plant=plant)
    out = {
        "grid": grid | {"heldout_cost": float(g_eval.mean()), "heldout_cost_sem": float(g_eval.std(ddof=1) / np.sqrt(eval_seeds))},
        "tuned": {**res.gains, "rollouts": res.rollouts, "wall_s": res.wall_s, "compile_s": res.compile_s,
                  "skipped_steps": res.skipped_steps, "heldout_cost": float(t_eval.mean()),
                  "heldout_cost_sem": float(t_eval.std(ddof=1) / np.sqrt(eval_seeds)),
                  "cost_on_grid_seeds": float(t_on_grid_seeds.mean()),
                  "heldout_paired_difference": float((t_eval - g_eval).mean()),
                  "heldout_paired_difference_sem": float((t_eval - g_eval).std(ddof=1) / np.sqrt(eval_seeds))},
        "gradient_cost": gc,
        "rollout_fraction": tune_rollouts / grid_rollouts,
        "eval_seeds": eval_seeds,
        "config": to_dict(cfg),
    }
    out["budget_ok"] = tune_rollouts <= budget_fraction * grid_rollouts
    out["tuned_beats_grid"] = out["tuned"]["heldout_cost"] <= out["grid"]["heldout_cost"]
    log(f"held-out ({eval_seeds} seeds): grid {out['grid']['heldout_cost']:.5g} N^2, tuned {out['tuned']['heldout_cost']:.5g} N^2 "
        f"(paired difference {out['tuned']['heldout_paired_difference']:+.3g} +- {out['tuned']['heldout_paired_difference_sem']:.2g}); "
        f"tuned on the grid's seeds {out['tuned']['cost_on_grid_seeds']:.5g} N^2; rollouts {res.rollouts} vs {grid['rollouts']} "
        f"({100 * out['rollout_fraction']:.1f} %); a gradient costs {gc['ratio']:.2f} forward rollouts (measured)")
    return out
