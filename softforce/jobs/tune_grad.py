"""The differentiable cost of gain tuning, its gradient, and the Adam loop (`tune`).

`make_cost` is the force MSE (N^2) of one closed-loop rollout as a pure function of the
log-gains (``log kp``, ``log ki``, ``log ff_scale``) and a key, on the cell ``cfg.cell``
(`plant_params`) with its sponge's contact switch smoothed (the width of
``softforce.contact.default_sponge(smooth=True)``); `tune` descends it with optax Adam,
averaging the gradient over a batch of seeds (and sponges, for robust tuning);
`gradient_statistics` and `measure_gradient_cost` describe the gradient. The command is
`softforce.jobs.tune`; exact evaluation and the grid-search comparison are in
`softforce.jobs.tune_eval`.

`tune` and `gradient_statistics` run one compiled program, the per-seed values and gradients of a
batch of ``cfg.batch`` seeds (`per_seed_value_and_grad_fn`): the step averages them, the
statistics call it on their seeds a batch at a time, so a tune run compiles it once.

Examples:
  >>> from softforce.jobs.tune import TuneConfig
  >>> cfg = TuneConfig(n_steps=100, iterations=2, batch=1, sensors="ideal")
  >>> res = tune(cfg)
  >>> sorted(res.gains), len(res.history["cost"])
  (['ki_mps_per_ns', 'kp_mps_per_n'], 2)
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from .. import trajectories as tr
from ..cells import load_cell
from ..contact import default_sponge, scaled_sponge
from ..control import MAX_GAINS
from ..errors import SoftforceError
from ..jit import BoundJit
from ..optim import cosine_decay, with_hyperparams
from ..rollout import SafetyLimits, rollout
from ..sensors import SensorParams
from .study import make_controller, parse_reference

__all__ = [
    "ROLLOUTS_PER_GRADIENT",
    "at_bounds",
    "TuneResult",
    "initial_theta",
    "gains_of",
    "controller_of",
    "plant_params",
    "programs_key",
    "cached_program",
    "make_cost",
    "value_and_grad_fn",
    "per_seed_value_and_grad_fn",
    "tune",
    "gradient_statistics",
    "measure_gradient_cost",
]

ROLLOUTS_PER_GRADIENT = 3
"""Rollouts a gradient of one rollout counts for (a forward and a backward pass of about twice its cost)."""


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """What `tune` returns.

    Attributes:
      gains: ``{"kp_mps_per_n", "ki_mps_per_ns"[, "ff_scale"]}`` of the last step.
      theta: the log-parameters (``log_kp``, ...), the optimiser's variables.
      history: per step ``cost`` (the batch's mean MSE before the step, N^2), ``kp``, ``ki``
        (and ``ff_scale``), ``grad_norm``, ``skipped`` (1: non-finite gradient).
      rollouts: rollouts counted (iterations x batch x `ROLLOUTS_PER_GRADIENT`).
      wall_s: wall time of the steps (s), compilation excluded.
      compile_s: compilation time of the gradient (s).
      skipped_steps: steps skipped for a non-finite gradient.
    """

    gains: dict
    theta: dict
    history: dict
    rollouts: int
    wall_s: float
    compile_s: float
    skipped_steps: int


def initial_theta(cfg, with_ff: bool = False) -> dict:
    """The optimiser's starting point: logs of the initial gains.

    Args:
      cfg: the `softforce.jobs.tune.TuneConfig` (controller, ``init_kp`` (m/s per N), ``init_ki`` (m/s per N s),
        ``init_ff_scale``).
      with_ff: a feedforward model is tuned too (adds ``log_ff_scale`` when
        ``cfg.tune_ff_scale``).

    Examples:
      >>> from softforce.jobs.tune import TuneConfig
      >>> theta = initial_theta(TuneConfig(controller="P", init_kp=1e-3))
      >>> sorted(theta), round(float(jnp.exp(theta["log_kp"])), 6)
      (['log_kp'], 0.001)
    """
    theta = {"log_kp": jnp.log(jnp.asarray(cfg.init_kp, dtype=float))}
    if cfg.controller == "PI":
        theta["log_ki"] = jnp.log(jnp.asarray(cfg.init_ki, dtype=float))
    if with_ff and cfg.tune_ff_scale:
        theta["log_ff_scale"] = jnp.log(jnp.asarray(cfg.init_ff_scale, dtype=float))
    return theta


_THETA_HIGH = {"log_kp": float(np.log(MAX_GAINS["kp_mps_per_n"])), "log_ki": float(np.log(MAX_GAINS["ki_mps_per_ns"])),
               "log_ff_scale": float(np.log(MAX_GAINS["ff_scale"]))}
"""The log-parameters' upper bounds: each Adam step of `tune` is projected onto the controllers' gains
(`softforce.control.MAX_GAINS`)."""


def at_bounds(gains: dict) -> list[str]:
    """The names of `gains` that sit on their upper bound (`softforce.control.MAX_GAINS`), where the projection stopped them.

    Examples:
      >>> at_bounds({"kp_mps_per_n": 1.0, "ki_mps_per_ns": 0.5})
      ['kp_mps_per_n']
    """
    return [k for k, v in gains.items() if k in MAX_GAINS and float(v) >= MAX_GAINS[k] * (1 - 1e-6)]


def _gains_of_exp(exp_theta: dict, cfg, ff=None) -> dict:
    """`gains_of` from the exponentials of the log-parameters (as `tune`'s compiled step returns them)."""
    out = {"kp_mps_per_n": exp_theta["log_kp"],
           "ki_mps_per_ns": exp_theta["log_ki"] if "log_ki" in exp_theta else jnp.zeros_like(exp_theta["log_kp"])}
    if ff is not None:
        out["ff_scale"] = exp_theta["log_ff_scale"] if "log_ff_scale" in exp_theta else jnp.asarray(cfg.init_ff_scale, float)
    return out


def gains_of(theta: dict, cfg, ff=None) -> dict:
    """Physical gains of log-parameters: ``kp_mps_per_n``, ``ki_mps_per_ns`` (0 for P), ``ff_scale``.

    Args:
      theta: log-parameters, as `initial_theta` or `TuneResult.theta`.
      cfg: the `softforce.jobs.tune.TuneConfig` (``init_ff_scale`` when the weight is not tuned).
      ff: the feedforward, or None (then no ``ff_scale``).

    Returns:
      ``kp_mps_per_n`` (m/s per N), ``ki_mps_per_ns`` (m/s per N s)[, ``ff_scale``], as arrays.

    Examples:
      >>> from softforce.jobs.tune import TuneConfig
      >>> cfg = TuneConfig(init_kp=1e-3, init_ki=1e-2)
      >>> gains = gains_of(initial_theta(cfg), cfg)
      >>> {k: round(float(v), 6) for k, v in gains.items()}
      {'kp_mps_per_n': 0.001, 'ki_mps_per_ns': 0.01}
    """
    return _gains_of_exp(jax.tree_util.tree_map(jnp.exp, theta), cfg, ff)


def controller_of(cfg, gains: dict, ff):
    """The study controller of `gains`: ``cfg.controller`` (P or PI), with the feedforward `ff` P+FF or PI+FF.

    Args:
      cfg: the `softforce.jobs.tune.TuneConfig` (its controller).
      gains: ``{"kp_mps_per_n", "ki_mps_per_ns"[, "ff_scale"]}`` (`gains_of`), arrays or traced.
      ff: the feedforward (`softforce.jobs.study.load_feedforward`), or None.

    Returns:
      ``(controller, params)`` (`softforce.jobs.study.make_controller`).
    """
    if ff is not None:
        ctrl, params = make_controller(f"{cfg.controller}+FF", gains["kp_mps_per_n"], gains["ki_mps_per_ns"], ff)
        return ctrl, params.replace(ff_scale=gains["ff_scale"])
    return make_controller(cfg.controller, gains["kp_mps_per_n"], gains["ki_mps_per_ns"])


def plant_params(cfg, plant, smooth: bool):
    """The cell ``cfg.cell`` on the plant's defaults, its sponge smooth (for gradients) or exact, with the configured sensors.

    Examples:
      >>> from softforce.jobs.tune import TuneConfig
      >>> from softforce.plants import AxisPlant
      >>> p = plant_params(TuneConfig(cell="study"), AxisPlant(), smooth=True)
      >>> int(p.latency_steps), float(p.sensor.force_noise_std_n), float(p.contact.smooth_width_m)  # samples, N, m
      (3, 0.22, 0.0002)
      >>> float(plant_params(TuneConfig(sensors="ideal"), AxisPlant(), smooth=False).sensor.force_noise_std_n)
      0.0
    """
    p = load_cell(cfg.cell).plant_params(plant.default_params())
    sensor = SensorParams.ideal() if cfg.sensors == "ideal" else p.sensor
    return p.replace(contact=p.contact.replace(smooth_width_m=default_sponge(smooth=smooth).smooth_width_m), sensor=sensor)


def make_cost(cfg, *, plant=None, ff=None, smooth: bool = True, safety: SafetyLimits = SafetyLimits()):
    """The differentiable cost of one rollout, ``cost(theta, key) -> MSE (N^2)``.

    Args:
      cfg: the `softforce.jobs.tune.TuneConfig` (reference, horizon, sensors, controller, stiffness range).
      plant: default `softforce.plants.AxisPlant`.
      ff: optional feedforward ``{"neural": NeuralParams, "filter": ButterworthCoeffs}``.
      smooth: the smooth sponge (for gradients) or the exact one (for evaluation).
      safety: `SafetyLimits`.

    Returns:
      ``cost(theta, key)``: the force MSE of one rollout whose sensor noise and sponge
      stiffness scale (log-uniform in ``cfg.stiffness_range``) come from `key`; pure,
      works under `jax.grad`, `jax.jit` and `jax.vmap` over keys.

    Examples:
      >>> from softforce.jobs.tune import TuneConfig
      >>> cfg = TuneConfig(n_steps=200, sensors="ideal")
      >>> cost = make_cost(cfg)  # cheap: the rollout compiles on the first call
      >>> callable(cost)  # cost(initial_theta(cfg), jax.random.key(0)) -> MSE (N^2)
      True
    """
    plant = _axis(plant)
    cost, base = _cost_of_params(cfg, plant, ff, safety), plant_params(cfg, plant, smooth)
    return lambda theta, key: cost(theta, key, base)


def _axis(plant):
    from ..plants import AxisPlant

    return AxisPlant() if plant is None else plant


def _cost_of_params(cfg, plant, ff, safety: SafetyLimits = SafetyLimits()):
    """`make_cost`'s cost with the cell's plant parameters as an argument: ``cost(theta, key, base)``."""
    ref = tr.study_force_reference(*parse_reference(cfg.reference), n_samples=cfg.n_steps)
    lo, hi = (float(np.log(v)) for v in cfg.stiffness_range)

    def cost(theta, key, base):
        k_noise, k_sponge = jax.random.split(key)
        scale = jnp.exp(jax.random.uniform(k_sponge, (), minval=lo, maxval=hi) if hi > lo else lo)
        params = base.replace(contact=scaled_sponge(base.contact, scale, 1.0))
        ctrl, cparams = controller_of(cfg, gains_of(theta, cfg, ff), ff)
        out = rollout(plant, params, ctrl, cparams, k_noise, force_ref=ref, safety=safety)
        return jnp.mean(jnp.square(out.trace.force_ref_n - out.trace.force_n))

    return cost


def programs_key(cfg):
    """A `TuneConfig` as the key of the cached programs: `cfg` with the fields that no program depends on set to their defaults.

    The programs take the plant parameters (`softforce.jit.BoundJit`), the log-gains and the keys as
    arguments, so every cell, sensor setting, start, seed, batch and optimiser setting shares them
    (`_NOT_IN_PROGRAMS`); the controller, reference, rollout length and stiffness range are in the key.

    Examples:
      >>> from softforce.jobs.tune import TuneConfig
      >>> programs_key(TuneConfig(cell="ideal", sensors="ideal", learning_rate=0.1, seed=3)) == programs_key(TuneConfig())
      True
      >>> programs_key(TuneConfig(n_steps=100)) == programs_key(TuneConfig())
      False
    """
    defaults = type(cfg)()
    return dataclasses.replace(cfg, **{f: getattr(defaults, f) for f in _NOT_IN_PROGRAMS})


_NOT_IN_PROGRAMS = ("cell", "sensors",  # the plant parameters: an argument
                    "iterations", "batch", "learning_rate", "final_lr_fraction", "b1", "b2", "clip_norm",  # the optimiser's
                    "init_kp", "init_ki", "seed")  # the start and the keys: arguments
"""`TuneConfig` fields that no compiled program of tune depends on; every other field is part of the programs' key."""


def cached_program(builder):
    """Cache a program builder ``builder(cfg, plant, ff=None, *statics)`` by `programs_key`, plant and statics.

    Without a feedforward the program is built once per key and plant (and served to every cell, sensor
    setting, seed and optimiser setting). A feedforward's weights are constants in its programs, so
    with one it is built afresh.
    """
    cache = functools.lru_cache(maxsize=16)(lambda key, plant, statics: builder(key, plant, None, *statics))

    @functools.wraps(builder)
    def get(cfg, plant, ff=None, *statics):
        return builder(cfg, plant, ff, *statics) if ff is not None else cache(programs_key(cfg), plant, statics)

    return get


def value_and_grad_fn(cfg, plant=None, ff=None):
    """``(theta, keys (B,)) -> (mean cost, mean gradient)`` of a batch on the smooth sponge: the mean over seeds of
    `per_seed_value_and_grad_fn`, whose compiled program it runs (cached and shared by every cell); its ``lower``
    is that program's. `tune` takes the same mean inside its compiled optimiser step."""
    return _mean_value_and_grad(per_seed_value_and_grad_fn(cfg, plant, ff))


@cached_program
def _forward_program(cfg, plant, ff=None):
    cost = _cost_of_params(cfg, plant, ff)
    return jax.jit(lambda th, ks, base: jnp.mean(jax.vmap(cost, in_axes=(None, 0, None))(th, ks, base)))


def _forward_fn(cfg, plant=None):
    plant = _axis(plant)
    return BoundJit(_forward_program(cfg, plant), plant_params(cfg, plant, smooth=True))


@cached_program
def _per_seed_program(cfg, plant, ff=None):
    return jax.jit(jax.vmap(jax.value_and_grad(_cost_of_params(cfg, plant, ff)), in_axes=(None, 0, None)))


def per_seed_value_and_grad_fn(cfg, plant=None, ff=None):
    """The jitted ``(theta, keys (B,)) -> (costs (B,), gradients {name: (B,)})``: one rollout's cost (N^2) and its
    gradient per seed, on the smooth sponge (a `BoundJit`; without `ff` its program is cached and shared by every
    cell). `tune` averages it over a batch; `gradient_statistics` calls it on its seeds a batch at a time.

    Examples:
      >>> from softforce.jobs.tune import TuneConfig
      >>> cfg = TuneConfig(n_steps=100, batch=1, sensors="ideal")
      >>> costs, grads = per_seed_value_and_grad_fn(cfg)(initial_theta(cfg), jax.random.split(jax.random.key(0), 1))
      >>> costs.shape, sorted(grads)
      ((1,), ['log_ki', 'log_kp'])
    """
    plant = _axis(plant)
    return BoundJit(_per_seed_program(cfg, plant, ff), plant_params(cfg, plant, smooth=True))


def _mean_value_and_grad(per_seed):
    """``(theta, keys) -> (mean cost, mean gradient)`` of a `per_seed_value_and_grad_fn`; its ``lower`` is the per-seed program's."""
    @functools.wraps(per_seed)
    def vg(theta, keys):
        costs, grads = per_seed(theta, keys)
        return jnp.mean(costs), jax.tree_util.tree_map(lambda g: jnp.mean(g, axis=0), grads)

    vg.lower = per_seed.lower
    return vg


def _clipped_adam(learning_rate, b1, b2, clip_norm):
    import optax

    return optax.chain(optax.clip_by_global_norm(clip_norm), optax.adam(learning_rate, b1=b1, b2=b2))


def _hyperparams(cfg) -> dict:
    """`tune`'s optimiser settings as float32 scalars: arguments of its compiled steps, not constants in them."""
    return {k: np.float32(v) for k, v in (("learning_rate", cfg.learning_rate), ("final_lr_fraction", cfg.final_lr_fraction),
                                          ("iterations", cfg.iterations), ("b1", cfg.b1), ("b2", cfg.b2),
                                          ("clip_norm", cfg.clip_norm))}


@functools.cache
def _optimizer_programs():
    """`tune`'s host side as two jitted programs that serve every `TuneConfig` and batch shape: ``init(theta, hp)``
    and ``step(theta, state, costs, grads, hp) -> (theta, state, mean cost, gradient norm, exp(theta) before the step)``.

    The optimiser is ``clip_by_global_norm`` then ``adam`` (optax) with their settings as traced hyperparameters
    (`optax.inject_hyperparams`), each step projected onto the controllers' allowed gains (`softforce.control.MAX_GAINS`), the learning rate decaying by cosine (`softforce.optim.cosine_decay`)
    from ``learning_rate`` to ``final_lr_fraction`` of it over ``iterations`` steps. A non-finite gradient is
    replaced by zeros (the step is skipped, the moments decay). Another learning rate, decay or seed compiles
    nothing new (tests/test_tune.py).
    """
    import optax

    opt = optax.inject_hyperparams(_clipped_adam)(learning_rate=0.0, b1=0.0, b2=0.0, clip_norm=0.0)

    def init(theta, hp):
        state = opt.init(theta)
        return with_hyperparams(state, **{k: hp[k] for k in state.hyperparams})

    def step(theta, state, costs, grads, hp):
        grad = jax.tree_util.tree_map(lambda g: jnp.mean(g, axis=0), grads)
        gnorm = optax.tree.norm(grad)
        grad = jax.tree_util.tree_map(lambda g: jnp.where(jnp.isfinite(gnorm), g, jnp.zeros_like(g)), grad)
        lr = cosine_decay(hp["learning_rate"], state.count, hp["iterations"], hp["final_lr_fraction"])
        updates, state = opt.update(grad, with_hyperparams(state, learning_rate=lr), theta)
        new = {k: jnp.minimum(v, _THETA_HIGH[k]) for k, v in optax.apply_updates(theta, updates).items()}  # MAX_GAINS
        return new, state, jnp.mean(costs), gnorm, jax.tree_util.tree_map(jnp.exp, theta)

    return jax.jit(init), jax.jit(step)


@functools.partial(jax.jit, static_argnums=2)
def _step_keys(master, i, batch: int):
    return jax.random.split(jax.random.fold_in(master, i), batch)


def tune(cfg, *, plant=None, ff=None, progress: bool = False) -> TuneResult:
    """Tune the gains by Adam on their logs through the differentiable closed loop.

    Args:
      cfg: the `softforce.jobs.tune.TuneConfig`.
      plant: default `softforce.plants.AxisPlant`.
      ff: optional feedforward (see `make_cost`); with it, ``ff_scale`` is tuned too
        (``cfg.tune_ff_scale``).
      progress: show a tqdm bar over the steps.

    Returns:
      `TuneResult`.

    Raises:
      SoftforceError: every step's gradient was non-finite.
    """
    from .progress import bar

    per_seed = per_seed_value_and_grad_fn(cfg, plant, ff)
    init, step = _optimizer_programs()
    hp = _hyperparams(cfg)
    theta = initial_theta(cfg, with_ff=ff is not None)
    state = init(theta, hp)
    master = jax.random.key(cfg.seed)

    t0 = time.perf_counter()
    jax.block_until_ready(per_seed.lower(theta, _step_keys(master, 0, cfg.batch)).compile())
    compile_s = time.perf_counter() - t0
    hist = {"cost": [], "grad_norm": [], "skipped": []} | {n: [] for n in _gains_of_exp(theta, cfg, ff)}  # its keys
    t0 = time.perf_counter()
    for i in bar(range(cfg.iterations), desc="tune", unit="step", enabled=progress):
        costs, grads = per_seed(theta, _step_keys(master, i, cfg.batch))
        theta, state, value, gnorm, exp_theta = step(theta, state, costs, grads, hp)
        gnorm = float(gnorm)
        for n, v in _gains_of_exp(exp_theta, cfg, ff).items():
            hist[n].append(float(v))
        hist["cost"].append(float(value))
        hist["grad_norm"].append(gnorm)
        hist["skipped"].append(int(not np.isfinite(gnorm)))
    jax.block_until_ready(theta)
    wall = time.perf_counter() - t0
    skipped = int(sum(hist["skipped"]))
    if skipped == cfg.iterations:
        raise SoftforceError("every gradient step was non-finite; start from smaller gains (--init-kp, --init-ki)")
    return TuneResult(
        gains={k: float(v) for k, v in gains_of(theta, cfg, ff).items()},
        theta={k: float(v) for k, v in theta.items()},
        history=hist,
        rollouts=cfg.iterations * cfg.batch * ROLLOUTS_PER_GRADIENT,
        wall_s=wall,
        compile_s=compile_s,
        skipped_steps=skipped,
    )


def gradient_statistics(cfg, theta: dict, n_seeds: int = 16, *, seed: int = 7, plant=None, ff=None) -> dict:
    """Mean, standard deviation and signal-to-noise ratio over seeds of one rollout's gradient.

    Args:
      cfg: the `softforce.jobs.tune.TuneConfig` (its sensors and stiffness range set the randomness).
      theta: log-parameters, as `TuneResult.theta` or `initial_theta`.
      n_seeds: rollouts, one gradient each.

    Returns:
      per parameter name: ``{"mean", "std", "snr"}`` (snr = |mean| / std; d cost / d log gain,
      N^2 per unit log), plus ``"cost_mean"``, ``"cost_std"`` (N^2) and ``"n_seeds"``.
    """
    fn = per_seed_value_and_grad_fn(cfg, plant, ff)
    theta = {k: jnp.asarray(v, dtype=float) for k, v in theta.items()}
    keys = jax.random.split(jax.random.key(seed), n_seeds)
    pad = -n_seeds % cfg.batch  # the program's batch: the last call repeats the last key
    keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad, axis=0)]) if pad else keys
    parts = [fn(theta, keys[i:i + cfg.batch]) for i in range(0, n_seeds + pad, cfg.batch)]
    v = np.concatenate([np.asarray(p[0], float) for p in parts])[:n_seeds]
    g = {k: np.concatenate([np.asarray(p[1][k], float) for p in parts])[:n_seeds] for k in parts[0][1]}
    out = {}
    for k, gk in g.items():
        m, s = float(gk.mean()), float(gk.std(ddof=1)) if n_seeds > 1 else 0.0
        out[k] = {"mean": m, "std": s, "snr": abs(m) / s if s > 0 else float("inf")}
    return out | {"cost_mean": float(v.mean()), "cost_std": float(v.std(ddof=1)) if n_seeds > 1 else 0.0, "n_seeds": n_seeds}


def measure_gradient_cost(cfg, *, repeats: int = 5, plant=None) -> dict:
    """Wall time of a batch's gradients (the per-seed program `tune` runs) against its forward rollouts (same batch, compiled).

    Returns:
      ``{"forward_s", "gradient_s", "ratio"}``: seconds per call (best of `repeats`) and
      gradient / forward, the measured rollouts a gradient of one rollout costs.
    """
    theta = initial_theta(cfg)
    keys = jax.random.split(jax.random.key(0), cfg.batch)
    fwd, vg = _forward_fn(cfg, plant), per_seed_value_and_grad_fn(cfg, plant)

    def best(f):
        jax.block_until_ready(f(theta, keys))
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(f(theta, keys))
            ts.append(time.perf_counter() - t0)
        return min(ts)

    f, g = best(fwd), best(vg)
    return {"forward_s": f, "gradient_s": g, "ratio": g / f}
