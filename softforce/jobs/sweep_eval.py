"""The maths of a sweep: its points, and the one jitted, vmapped, sharded function that scores them.

A sweep (`softforce.jobs.sweep`) is the product gains x references x sponge scales x seeds.
`sweep_points` flattens it (gains outermost, seeds innermost); `make_evaluator` builds the
function that runs a chunk of those points as one `softforce.rollout.rollout_batch` sharded
along a 1-D `jax.sharding.Mesh` (``NamedSharding(mesh, P("sweep"))``) and returns only
their `METRICS` (`softforce.metrics.score_rollout`), never the traces; `shard_rows` puts a
chunk's host arrays on that mesh.

Examples:
  >>> from softforce.jobs.sweep import SweepConfig
  >>> cfg = SweepConfig(kp=(1e-3, 3e-3), ki=(1e-2,), references=("sinusoid/old",), n_seeds=1, n_steps=200)
  >>> points = sweep_points(cfg)
  >>> len(points["kp"]), points["reference"].tolist()
  (2, [0, 0])
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .. import metrics as metrics_lib
from .. import trajectories as tr
from ..cells import load_cell
from ..contact import scaled_sponge
from ..errors import UsageError
from ..jit import BoundJit
from ..rollout import SafetyLimits, batch_axes, rollout_batch
from .study import make_controller, parse_reference

__all__ = ["METRICS", "POINT_KEYS", "gain_settings", "sweep_points", "make_evaluator", "shard_rows"]

METRICS = (
    "mse",
    "transition_mean",
    "steady_state_mse",
    "settled_steps",
    "contact_losses",
    "max_abs_force_error",
    "status",
    "stop_step",
    "first_bad_step",
)
"""Per-rollout metrics, in the order of the CSV columns (`softforce.metrics.score_rollout`'s, plus
``first_bad_step``, the sample where a NaN, inf or divergence first appeared, -1 none)."""
POINT_KEYS = ("kp", "ki", "reference", "stiffness_scale", "recovery_scale", "seed")
"""The columns of `sweep_points`, what the evaluator takes."""


def gain_settings(cfg) -> tuple[np.ndarray, np.ndarray]:
    """The sweep's gain settings ``(kp, ki)`` (m/s per N, m/s per N s), each (n_gains,): the grid or the random draw.

    Args:
      cfg: a `softforce.jobs.sweep.SweepConfig`.

    Examples:
      >>> from softforce.jobs.sweep import SweepConfig
      >>> kp, ki = gain_settings(SweepConfig(kp=(1e-3, 2e-3), ki=(1e-2, 2e-2, 3e-2)))
      >>> kp.tolist(), ki.tolist()  # PI: the kp x ki grid, kp outermost
      ([0.001, 0.001, 0.001, 0.002, 0.002, 0.002], [0.01, 0.02, 0.03, 0.01, 0.02, 0.03])
    """
    if cfg.n_random:
        rng = np.random.default_rng(cfg.seed)
        lo, hi = np.log(min(cfg.kp)), np.log(max(cfg.kp))
        kp = np.exp(rng.uniform(lo, hi, cfg.n_random))
        if cfg.controller == "P" or max(cfg.ki) <= 0.0:
            return kp, np.zeros(cfg.n_random)
        lo_i = min(v for v in cfg.ki if v > 0)
        ki = np.exp(rng.uniform(np.log(lo_i), np.log(max(cfg.ki)), cfg.n_random))
        return kp, ki
    if cfg.controller == "P":
        return np.asarray(cfg.kp, float), np.zeros(len(cfg.kp))
    kp, ki = np.meshgrid(np.asarray(cfg.kp, float), np.asarray(cfg.ki, float), indexing="ij")
    return kp.ravel(), ki.ravel()


def sweep_points(cfg) -> dict[str, np.ndarray]:
    """Every rollout of a sweep as flat arrays (gains outermost, seeds innermost).

    Args:
      cfg: a `softforce.jobs.sweep.SweepConfig`.

    Returns:
      ``{"kp", "ki", "reference", "stiffness_scale", "recovery_scale", "seed"}``, each of
      shape (n_points,): gains (m/s per N, m/s per N s), the index into ``cfg.references``,
      the two sponge scales (dimensionless multipliers) and the seed index.

    Examples:
      >>> from softforce.jobs.sweep import SweepConfig
      >>> cfg = SweepConfig(controller="P", kp=(1e-3, 2e-3), references=("sinusoid/old", "step/old"), n_seeds=2)
      >>> points = sweep_points(cfg)
      >>> points["kp"].tolist()  # gains outermost
      [0.001, 0.001, 0.001, 0.001, 0.002, 0.002, 0.002, 0.002]
      >>> points["reference"].tolist(), points["seed"].tolist()  # seeds innermost
      ([0, 0, 1, 1, 0, 0, 1, 1], [0, 1, 0, 1, 0, 1, 0, 1])
    """
    kp, ki = gain_settings(cfg)
    g, r, s, q, n = np.meshgrid(
        np.arange(len(kp)),
        np.arange(len(cfg.references)),
        np.asarray(cfg.stiffness_scales, float),
        np.asarray(cfg.recovery_scales, float),
        np.arange(cfg.n_seeds),
        indexing="ij",
    )
    g = g.ravel()
    return {
        "kp": kp[g],
        "ki": ki[g],
        "reference": r.ravel().astype(np.int32),
        "stiffness_scale": s.ravel(),
        "recovery_scale": q.ravel(),
        "seed": n.ravel().astype(np.int32),
    }


def make_evaluator(cfg, plant=None, plant_params=None, safety: SafetyLimits = SafetyLimits(), devices=None):
    """The sweep's one jitted function and its input sharding.

    Args:
      cfg: the `softforce.jobs.sweep.SweepConfig` (references, horizon, controller, seed).
      plant: a plant (default `softforce.plants.AxisPlant`).
      plant_params: base `PlantParams` (default: the cell ``cfg.cell``,
        `softforce.cells.Cell.plant_params` of the plant's defaults); its contact law must be a
        `HystereticSponge` (the sponge scales act on its stiffnesses and time constants).
      safety: `SafetyLimits` of the rollouts.
      devices: devices of the 1-D mesh (default ``jax.devices()``, every device of every host).

    Returns:
      ``(fn, sharding)``: ``fn(points)`` takes a dict of arrays shaped (B,) like
      `sweep_points` (B a multiple of the device count), sharded with ``sharding``
      (`shard_rows`), and returns a dict of `METRICS`, each (B,), replicated on every device. It is a
      `softforce.jit.BoundJit`: the base plant parameters are bound as the compiled program's last
      argument, so the program of one plant, controller, reference set, horizon and seed serves
      every cell (built once per process).

    Examples:
      Building the function is cheap; it compiles on its first call:

      >>> from softforce.jobs.sweep import SweepConfig
      >>> cfg = SweepConfig(controller="P", kp=(1e-3,), references=("step/old",), n_seeds=1, n_steps=200)
      >>> fn, sharding = make_evaluator(cfg)
      >>> sharding.spec == jax.sharding.PartitionSpec("sweep"), sharding.mesh.size == len(jax.devices())
      (True, True)
      >>> from softforce.contact import KelvinVoigt
      >>> from softforce.plants import AxisPlant
      >>> make_evaluator(cfg, plant_params=AxisPlant().default_params().replace(contact=KelvinVoigt()))
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: sweeps scale a HystereticSponge's stiffness and recovery times; got a KelvinVoigt
    """
    from ..contact import HystereticSponge
    from ..plants import AxisPlant

    plant = AxisPlant() if plant is None else plant
    base = load_cell(cfg.cell).plant_params(plant.default_params()) if plant_params is None else plant_params
    if not isinstance(base.contact, HystereticSponge):
        raise UsageError(
            f"sweeps scale a HystereticSponge's stiffness and recovery times; got a {type(base.contact).__name__}"
        )
    devices = tuple(jax.devices() if devices is None else devices)
    program, sharded = _program(plant, cfg.controller, tuple(cfg.references), cfg.n_steps, cfg.seed, safety, devices)
    return BoundJit(program, base), sharded


@functools.lru_cache(maxsize=None)
def _program(plant, controller: str, references: tuple, n_steps: int, seed: int, safety: SafetyLimits, devices: tuple):
    """The jitted sweep of one plant, controller, reference set, horizon, seed and mesh, as ``batch(points, base)``:
    the base plant parameters (the cell) are its last argument, not constants in it, so that one program
    serves every cell and a changed cell parameter compiles nothing new (tests/test_cells_everywhere.py)."""
    refs = [tr.study_force_reference(*parse_reference(name), n_samples=n_steps) for name in references]
    ref_value = jnp.stack([r.value for r in refs])
    ref_rate = jnp.stack([r.rate for r in refs])
    is_step = jnp.asarray([parse_reference(name)[0] == "step" for name in references])
    onsets = tr.study_step_onsets(n_samples=n_steps)

    def scores(trace, status, stop_step, first_bad_step, ref_i):
        s = metrics_lib.score_rollout(trace, status, onsets, is_step=is_step[ref_i], stop_step=stop_step)
        s["first_bad_step"] = first_bad_step.astype(jnp.int32)
        return {k: s[k] for k in METRICS}

    mesh = jax.sharding.Mesh(np.asarray(devices), ("sweep",))
    sharded = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("sweep"))
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())

    def batch(points, base):
        kp, ki, ref_i, k_scale, t_scale, seed_i = (points[k] for k in POINT_KEYS)
        params = base.replace(contact=jax.vmap(scaled_sponge, in_axes=(None, 0, 0))(base.contact, k_scale, t_scale))
        ctrl, cparams = make_controller(controller, kp, ki)
        master = jax.random.key(seed)
        keys = jax.vmap(lambda s: jax.random.fold_in(master, s))(seed_i)
        ref = tr.Reference(value=ref_value[ref_i], rate=ref_rate[ref_i])
        out = rollout_batch(plant, params, ctrl, cparams, keys, in_axes=(batch_axes(params, "contact"), 0),
                            force_ref=ref, safety=safety)
        return jax.vmap(scores)(out.trace, out.status, out.stop_step, out.first_bad_step, ref_i)

    return jax.jit(batch, in_shardings=(sharded, replicated), out_shardings=replicated), sharded


def shard_rows(rows: dict[str, np.ndarray], sharding) -> dict[str, jax.Array]:
    """Global arrays of a chunk's rows that every process holds in full (works across hosts).

    Args:
      rows: `POINT_KEYS` columns of one chunk, their length a multiple of the devices
        (`softforce.jobs.runner.ChunkPlan.rows` pads them).
      sharding: the evaluator's input sharding (`make_evaluator`).
    """
    dtypes = {"reference": np.int32, "seed": np.int32}
    out = {}
    for k in POINT_KEYS:
        a = np.ascontiguousarray(rows[k], dtype=dtypes.get(k, jnp.result_type(float)))
        out[k] = jax.make_array_from_callback(a.shape, sharding, lambda idx, a=a: a[idx])
    return out
