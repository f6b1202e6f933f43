"""The maths of a robustness study: the gains it runs with, its rows, and the jitted evaluation.

`softforce.jobs.robustness` evaluates the study's controllers, gains unchanged, on cells unlike
the one they were tuned on. This module holds what it computes:

* `available_controllers`, `check_controllers`: which controllers the gains
  (`softforce.jobs.robustness.resolve_gains`) allow;
* `robustness_points`: every row (one-factor-at-a-time curves, then the joint random sample);
* `train_ac_nominal`: the actor-critic's training on the nominal cell (the configured
  ``cell``, `softforce.cells`) before evaluation;
* `make_evaluator`: one jitted ``jax.vmap`` of `softforce.rollout.rollout` per controller
  family (the four fixed-gain controllers share one compiled function, the two actor-critics
  another) that returns only the metrics (`softforce.metrics.score_rollout`), never the traces;
  `controller_arrays`: the per-row controller inputs of a chunk.

Examples:
  >>> from softforce.jobs.robustness import RobustnessConfig
  >>> cfg = RobustnessConfig(controllers=("P",), references=("step/old",), stiffness_scales=(0.5, 1.0),
  ...                        recovery_scales=(1.0,), latency_steps=(2,), force_noise_std_n=(0.03,),
  ...                        n_seeds=2, n_joint=3)
  >>> pts = robustness_points(cfg, nominal_latency=2, nominal_noise=0.03)
  >>> len(pts["seed"]), pts["factor"][:4].tolist()
  (13, [0, 0, 0, 0])
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .. import trajectories as tr
from ..cells import DEFAULT_CELL, load_cell
from ..contact import HystereticSponge, scaled_sponge
from ..control import ActorCriticController
from ..errors import UsageError
from ..metrics import score_rollout
from ..jit import BoundJit, fast_jit
from ..rollout import rollout, rollout_trials
from .study import (
    AC_RANGES,
    AC_STUDY,
    FF_CONTROLLERS,
    FIXED_GAIN,
    SHAPES,
    ac_params,
    make_controller,
    parse_reference,
)

__all__ = [
    "CONTROLLERS",
    "FACTORS",
    "FACTOR_LABELS",
    "POINT_KEYS",
    "METRICS",
    "available_controllers",
    "check_controllers",
    "robustness_points",
    "cell_params",
    "ac_hyper",
    "train_ac_nominal",
    "eval_keys",
    "make_evaluator",
    "shared_plant",
    "controller_arrays",
    "row_train_status",
]

CONTROLLERS = ("P", "PI", "P+FF", "PI+FF", "AC", "AC-frozen")
"""Controllers: the study's five, the actor-critic twice (learning on, and frozen after nominal training)."""
FACTORS = ("stiffness", "recovery", "latency", "noise")
"""The one-factor-at-a-time axes; rows of the joint random sample have factor ``"joint"``."""
FACTOR_LABELS = {
    "stiffness": "sponge stiffness scale (x nominal k_eq and k_i)",
    "recovery": "sponge recovery-time scale (x nominal tau_i)",
    "latency": "command latency (samples of 8 ms)",
    "noise": "force-sensor noise std (N)",
}
POINT_KEYS = ("factor", "factor_value", "reference", "seed", "stiffness_scale", "recovery_scale",
               "latency_steps", "force_noise_std_n")
"""The columns of `robustness_points`."""

_FLOAT_METRICS = ("mse", "max_abs_force_error", "transition_mean", "steady_state_mse")
_INT_METRICS = ("settled_steps", "steady_state_samples", "contact_losses", "status", "stop_step", "train_status")
METRICS = _FLOAT_METRICS + _INT_METRICS
"""Per-rollout metrics (plus ``transition_samples``, one per step onset): force MSE (N^2), the
largest |error| (N), the step metrics of `softforce.metrics.step_metrics` (steps only), contact
losses (`softforce.metrics.count_events`), the status bit field (1 non-finite, 2 diverged, 4
protective stop), the protective stop's sample, and the actor-critic's nominal-training status."""
_EVALUATED = ("mse", "max_abs_force_error", "transition_mean", "transition_samples", "steady_state_mse", "settled_steps",
              "steady_state_samples", "contact_losses", "status", "stop_step")


def available_controllers(gains: dict) -> tuple[str, ...]:
    """The controllers `gains` (`resolve_gains`) has everything for: gains per shape, and a model for +FF."""
    out = []
    for c in CONTROLLERS:
        if c in FF_CONTROLLERS and gains["model_dir"] is None:
            continue
        shapes_ok = all(f"{c}/{s}" in gains["fixed"] for s in SHAPES) if c in FIXED_GAIN else all(s in gains["ac"] for s in SHAPES)
        if shapes_ok:
            out.append(c)
    return tuple(out)


def check_controllers(cfg, gains: dict):
    """`cfg` (a `softforce.jobs.robustness.RobustnessConfig`) with its controllers checked against `gains`, or
    every available one when it names none.

    Raises:
      UsageError: a controller without its gains (or, for +FF, without a model).
    """
    avail = available_controllers(gains)
    if cfg.controllers is None:
        return dataclasses.replace(cfg, controllers=avail)
    for c in cfg.controllers:
        if c in FF_CONTROLLERS and gains["model_dir"] is None:
            raise UsageError(f"controller {c} needs the neural model of a reproduce run: pass --from RUN_DIR "
                             f"(available without it: {', '.join(avail)})")
        for s in cfg.shapes:
            if (c in FIXED_GAIN and f"{c}/{s}" not in gains["fixed"]) or (c not in FIXED_GAIN and s not in gains["ac"]):
                raise UsageError(f"no gains for controller {c} on {s} references in {gains['source']}")
    return cfg


def robustness_points(cfg, *, nominal_latency: int = 2, nominal_noise: float = 0.03) -> dict[str, np.ndarray]:
    """Every row of the study as flat arrays: the curves (factor, value, reference, seed; seeds innermost), then the joint sample.

    Args:
      cfg: the `softforce.jobs.robustness.RobustnessConfig`.
      nominal_latency: command latency (samples) of the curves that do not vary it.
      nominal_noise: force-noise std (N) of the curves that do not vary it.

    Returns:
      ``{"factor"`` (index into `FACTORS`; ``len(FACTORS)`` for the joint sample), ``"factor_value"``
      (NaN for the joint sample), ``"reference"`` (index into ``cfg.references``), ``"seed"``,
      ``"stiffness_scale"``, ``"recovery_scale"``, ``"latency_steps"``, ``"force_noise_std_n"}``.
    """
    nominal = {"stiffness": 1.0, "recovery": 1.0, "latency": float(nominal_latency), "noise": float(nominal_noise)}
    values = {"stiffness": cfg.stiffness_scales, "recovery": cfg.recovery_scales,
              "latency": tuple(float(v) for v in cfg.latency_steps), "noise": cfg.force_noise_std_n}
    cols = ("stiffness_scale", "recovery_scale", "latency_steps", "force_noise_std_n")
    rows = {k: [] for k in POINT_KEYS}
    n_ref = len(cfg.references)
    for fi, name in enumerate(FACTORS):
        for v in values[name]:
            for r in range(n_ref):
                for s in range(cfg.n_seeds):
                    cell = dict(nominal, **{name: float(v)})
                    rows["factor"].append(fi)
                    rows["factor_value"].append(float(v))
                    rows["reference"].append(r)
                    rows["seed"].append(s)
                    for col, f in zip(cols, FACTORS):
                        rows[col].append(cell[f])
    if cfg.n_joint:
        rng = np.random.default_rng(cfg.seed)
        k_lo, k_hi = min(cfg.stiffness_scales), max(cfg.stiffness_scales)
        t_lo, t_hi = min(cfg.recovery_scales), max(cfg.recovery_scales)
        stiff = rng.uniform(k_lo, k_hi, cfg.n_joint)
        rec = np.exp(rng.uniform(np.log(t_lo), np.log(t_hi), cfg.n_joint))
        lat = rng.integers(min(cfg.latency_steps), max(cfg.latency_steps) + 1, cfg.n_joint)
        noise = rng.uniform(min(cfg.force_noise_std_n), max(cfg.force_noise_std_n), cfg.n_joint)
        for j in range(cfg.n_joint):
            for r in range(n_ref):
                rows["factor"].append(len(FACTORS))
                rows["factor_value"].append(np.nan)
                rows["reference"].append(r)
                rows["seed"].append(j % cfg.n_seeds)
                for col, v in zip(cols, (stiff[j], rec[j], float(lat[j]), noise[j])):
                    rows[col].append(float(v))
    ints = ("factor", "reference", "seed", "latency_steps")
    return {k: np.asarray(v, dtype=np.int32 if k in ints else float) for k, v in rows.items()}


def cell_params(base, k_scale, t_scale, latency, noise):
    """`base` plant parameters with the sponge scaled (stiffness, recovery time), the latency (samples) and force noise (N)."""
    return base.replace(
        contact=scaled_sponge(base.contact, k_scale, t_scale),
        latency_steps=latency,
        sensor=base.sensor.replace(force_noise_std_n=noise),
    )


def ac_hyper(shape: str, ac: dict) -> dict:
    """Actor-critic candidate dict of a shape: tuned hyperparameters plus the study's reward weights."""
    return {k: float(ac[shape][k]) for k in AC_RANGES} | dict(AC_STUDY[shape])


def train_ac_nominal(plant, shape: str, hyper: dict, n_train: int, keys, n_steps: int = tr.EPISODE_SAMPLES,
                     cell=DEFAULT_CELL):
    """The actor-critic after `n_train` episodes on the nominal cell and the old reference of `shape`.

    Args:
      plant: the plant (the nominal cell is `cell` on its default `PlantParams`).
      shape: ``"sinusoid"`` or ``"step"``.
      hyper: hyperparameters and reward weights (`softforce.jobs.study.ac_params` keys).
      n_train: training episodes, back to back on one sponge (`softforce.rollout.rollout_trials`).
      keys: PRNG keys, shape (S,), one training run each.
      n_steps: samples per episode.
      cell: the nominal cell, a `softforce.cells.Cell` or a name or cell file (`softforce.cells.load_cell`).

    Returns:
      ``{"actor_w", "critic_w"`` (S, n_features), ``"samples"`` (S,) (the schedules' sample count),
      ``"status"`` (S,) (bit field over the training episodes)``}``, numpy.
    """
    ctrl = ActorCriticController()
    n = len(keys)
    if n_train == 0:
        z = np.zeros((n, ctrl.n_features), np.float32)
        return {"actor_w": z, "critic_w": z.copy(), "samples": np.zeros(n, np.int32), "status": np.zeros(n, np.int32)}
    ref = tr.study_force_reference(shape, "old", n_samples=n_steps)
    refs = jax.tree_util.tree_map(lambda a: jnp.stack([a] * n_train), ref)
    base = load_cell(cell).plant_params(plant.default_params())
    out = _ac_trainer(plant)({k: jnp.asarray(v, float) for k, v in hyper.items()}, refs, keys, base)
    return {k: np.asarray(v) for k, v in out.items()}


@functools.lru_cache(maxsize=None)
def _ac_trainer(plant):
    """One compiled nominal training for every cell, shape and episode count (the cell's plant parameters and
    the references are arguments)."""
    ctrl = ActorCriticController()

    def one(c, refs, key, base):
        out = rollout_trials(plant, base, ctrl, ac_params(None, c), key, force_refs=refs)
        s = out.ctrl_state
        return {"actor_w": s.actor_w, "critic_w": s.critic_w, "samples": s.samples,
                "status": jnp.bitwise_or.reduce(out.status).astype(jnp.int32)}

    return fast_jit(jax.vmap(one, in_axes=(None, None, 0, None)))


def eval_keys(seed: int, seeds) -> jax.Array:
    """The rollout keys of seed indices: ``fold_in(key(seed), s)``; the actor-critic trains on ``fold_in(that, 1)``."""
    master = jax.random.key(seed)
    return jax.vmap(lambda s: jax.random.fold_in(master, s))(jnp.asarray(seeds, jnp.int32))


def make_evaluator(plant, kind: str, references: tuple[str, ...], n_steps: int, with_ff: bool, cell=DEFAULT_CELL):
    """The jitted, vmapped evaluation of one controller family on rows of a chunk.

    Args:
      plant: the plant (the nominal cell is `cell` on its default `PlantParams`; its contact law
        must be a `softforce.contact.HystereticSponge`).
      kind: ``"fixed"`` (P, PI, P+FF, PI+FF: `FeedforwardPIController` with ki = 0 and/or a
        feedforward weight of 0 when ``with_ff``, else `PIController`) or ``"ac"`` (the
        actor-critic from trained weights).
      references: names from `softforce.jobs.study.REFERENCES`, indexed by the rows' ``reference``.
      n_steps: samples per episode.
      with_ff: the fixed family carries the neural feedforward model.
      cell: the nominal cell the rows perturb, a `softforce.cells.Cell` or a name or cell file
        (`softforce.cells.load_cell`).

    Returns:
      ``fn(seed, rows, ctrl, ff)``: ``seed`` the master seed, ``rows`` a dict of the
      `robustness_points` arrays (B,), ``ctrl`` per-row controller arrays (fixed: ``kp``,
      ``ki``, ``ffw``; ac: the hyperparameters, ``actor_w``, ``critic_w``, ``samples``,
      ``learn``), ``ff`` the feedforward pytree or None; returns the metrics, each (B,)
      (``transition_samples`` (B, n_onsets)). It is a `softforce.jit.BoundJit`: the nominal cell's plant
      parameters are the compiled program's last argument, so one program (built once per process)
      serves every cell.
    """
    base = load_cell(cell).plant_params(plant.default_params())
    if not isinstance(base.contact, HystereticSponge):
        raise UsageError(f"robustness scales a HystereticSponge; the plant's contact law is a {type(base.contact).__name__}")
    return BoundJit(_program(plant, kind, references, n_steps, with_ff), base)


@functools.lru_cache(maxsize=None)
def _program(plant, kind: str, references: tuple[str, ...], n_steps: int, with_ff: bool):
    """`make_evaluator`'s program, ``batch(seed, rows, ctrl, ff, base)``: the nominal cell's plant parameters
    are its last argument, not constants in it, so one program serves every cell (tests/test_cells_everywhere.py)."""
    refs = [tr.study_force_reference(*parse_reference(name), n_samples=n_steps) for name in references]
    ref_value = jnp.stack([r.value for r in refs])
    ref_rate = jnp.stack([r.rate for r in refs])
    is_step = jnp.asarray([parse_reference(name)[0] == "step" for name in references])
    onsets = tr.study_step_onsets(n_samples=n_steps)

    def one(master, row, c, ff, base):
        pp = cell_params(base, row["stiffness_scale"], row["recovery_scale"], row["latency_steps"], row["force_noise_std_n"])
        ref = tr.Reference(value=ref_value[row["reference"]], rate=ref_rate[row["reference"]])
        key = jax.random.fold_in(master, row["seed"])
        if kind == "fixed":  # P and P+FF are PI(+FF) with ki = 0, P and PI carry a feedforward weight of 0
            ctrl, params = make_controller("PI+FF" if with_ff else "PI", c["kp"], c["ki"], ff)
            if with_ff:
                params = params.replace(ff_scale=c["ffw"])
            out = rollout(plant, pp, ctrl, params, key, force_ref=ref)
        else:
            ctrl = ActorCriticController()
            hyper = {k: c[k] for k in (*AC_RANGES, "q11", "q22", "r")}
            params = ac_params(None, hyper).replace(learn=c["learn"])
            init = params.replace(actor_w=c["actor_w"], critic_w=c["critic_w"])
            state = ctrl.init(init, jax.random.fold_in(key, 2)).replace(samples=c["samples"])
            out = rollout(plant, pp, ctrl, params, key, force_ref=ref, ctrl_state=state)
        s = score_rollout(out.trace, out.status, onsets, is_step=is_step[row["reference"]], stop_step=out.stop_step)
        return {k: s[k] for k in _EVALUATED}

    def batch(seed, rows, c, ff, base):
        master = jax.random.key(seed)
        return jax.vmap(one, in_axes=(None, 0, 0, None, None))(master, rows, c, ff, base)

    return fast_jit(batch)


@functools.lru_cache(maxsize=None)
def shared_plant(name: str):
    """The plant `name` (``"axis"``, ``"mjx"``), one instance per process: `make_evaluator`'s compilations are reused."""
    from ..plants import make_plant

    return make_plant(name)


def controller_arrays(name: str, cfg, gains: dict, rows: dict, ac_state: dict | None) -> dict[str, np.ndarray]:
    """Per-row controller inputs of `name` for the rows of a chunk (what `make_evaluator`'s ``ctrl`` takes).

    Args:
      name: one of `CONTROLLERS`.
      cfg: the `softforce.jobs.robustness.RobustnessConfig` (its references).
      gains: `resolve_gains`'s dict.
      rows: the chunk's rows (`robustness_points` columns).
      ac_state: the actor-critics' nominal training per shape (`train_ac_nominal`), or None.
    """
    shapes = np.asarray([parse_reference(r)[0] for r in cfg.references])[rows["reference"]]
    if name in FIXED_GAIN:
        base = name.replace("+FF", "")
        kp = np.asarray([gains["fixed"][f"{name}/{s}"]["kp_mps_per_n"] for s in shapes], float)
        ki = np.asarray([gains["fixed"][f"{name}/{s}"]["ki_mps_per_ns"] for s in shapes], float)
        if base == "P":
            ki = np.zeros_like(ki)
        ffw = np.full(len(kp), 1.0 if name in FF_CONTROLLERS else 0.0)
        return {"kp": kp, "ki": ki, "ffw": ffw}
    out = {k: np.asarray([ac_hyper(s, gains["ac"])[k] for s in shapes], float) for k in (*AC_RANGES, "q11", "q22", "r")}
    for k in ("actor_w", "critic_w", "samples"):
        out[k] = np.stack([ac_state[s][k][seed] for s, seed in zip(shapes, rows["seed"])])
    out["learn"] = np.full(len(shapes), 1.0 if name == "AC" else 0.0)
    return out


def row_train_status(name, cfg, rows, ac_state) -> np.ndarray:
    """Per row, the status bits of the actor-critic's nominal training (-1 for a fixed-gain controller)."""
    if name in FIXED_GAIN:
        return np.full(len(rows["seed"]), -1, np.int32)
    shapes = np.asarray([parse_reference(r)[0] for r in cfg.references])[rows["reference"]]
    return np.asarray([ac_state[s]["status"][seed] for s, seed in zip(shapes, rows["seed"])], np.int32)
