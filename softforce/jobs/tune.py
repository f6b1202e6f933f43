"""Gradient-based tuning of P/PI gains through the differentiable closed loop.

`softforce tune --out DIR` minimises the force MSE (N^2) of a rollout on one of the study's
references (the old sinusoid, 3300 samples, by default) over the controller's gains with
optax Adam on their logarithms (``log kp``, ``log ki``; and ``log ff_scale`` for the neural
feedforward when a model is given). The gradient flows through the whole closed loop:
`softforce.plants.AxisPlant` on the cell ``cell`` (``--cell``, default ``study``; its
latency, preload, arm and sensors) with the cell's hysteretic sponge made smooth (the
contact switch of ``softforce.contact.default_sponge(smooth=True)``), the controller, the
safety clamp, and the force sensor, ideal or the cell's (its 0.1 N quantisation has a
straight-through gradient).
The full 3300-sample horizon is differentiated (reverse mode through `jax.lax.scan`); no
truncation was needed.

Each step averages the gradient over ``batch`` rollouts with fresh sensor-noise seeds and,
for robust tuning, sponges whose stiffness scale is drawn log-uniformly from
``stiffness_range`` (the expected cost over a distribution of sponges). Steps whose gradient
is not finite (an unstable candidate) are skipped and counted. Adam runs with ``b2 = 0.9``:
with the default 0.999 the large gradients of the first steps dominate the second moment
for the whole short run and the steps near the optimum, where gradients are 100 times
smaller, stall.

The cost, its gradient and the Adam loop are in `softforce.jobs.tune_grad` (`make_cost`,
`tune`, `gradient_statistics`); evaluation (`softforce.jobs.tune_eval`: `evaluate`,
`benchmark`) always uses the exact sponge (no smoothing) and the configured sensors, on
held-out seeds. This module holds the `TuneConfig`, the command and its plots.

`benchmark` compares with the grid search of `softforce.jobs.reproduce` at paper scale (a 32 x 32
log grid over the declared ranges, 8 seeds a candidate: 8192 rollouts) and counts a
gradient step as 3 rollouts per batch element (forward, backward at about twice the
forward's cost); it also measures that ratio. `gradient_statistics` gives the mean,
standard deviation and signal-to-noise ratio of the gradient over seeds.

Examples:
  >>> cfg = TuneConfig(controller="P", reference="step/old", iterations=20)
  >>> sorted(initial_theta(cfg)), cfg.iterations * cfg.batch * 3  # log-gains tuned; rollouts counted
  (['log_kp'], 120)
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from .. import trajectories as tr
from .._io import OutputLock, atomic_write_json, write_manifest
from ..cells import DEFAULT_CELL, check_cell, load_cell
from ..config import add_config_arguments, check_fields, from_args, to_dict
from ..control import MAX_GAINS
from ..errors import UsageError, check_range
from ..plots import backend, new_figure, save_figure
from ..rollout import rollout
from .runner import Writer, check_run_folder, file_digest
from .study import KI_RANGE, KP_RANGE, load_feedforward, model_folder, parse_reference
from .tune_eval import benchmark, evaluate
from .tune_grad import (
    TuneResult,
    at_bounds,
    cached_program,
    controller_of,
    gains_of,
    gradient_statistics,
    initial_theta,
    plant_params,
    tune,
)

__all__ = [
    "TuneConfig",
    "CONTROLLERS",
    "SENSORS",
    "add_arguments",
    "config_from_args",
    "main",
]

CONTROLLERS = ("P", "PI")
"""The controllers tuned (with a model, as P+FF and PI+FF; `softforce.jobs.study.make_controller`)."""
SENSORS = ("noisy", "ideal")
"""Sensor models in the loop: the default (noise, quantisation) or ideal."""


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """Settings of `softforce.jobs.tune_grad.tune`; serialised next to its outputs.

    Attributes:
      controller: ``"P"`` or ``"PI"`` (with a feedforward model: P+FF or PI+FF).
      reference: the study reference the cost is measured on (``shape/which``,
        `softforce.jobs.study.REFERENCES`).
      n_steps: samples of a rollout (3300, the study's trial, by default).
      sensors: ``"noisy"`` (the cell's sensors: in the study cell 0.22 N noise, 0.1 N
        quantisation) or ``"ideal"`` (noise-free, unquantised).
      iterations: Adam steps.
      batch: rollouts (seeds, and sponges when robust) averaged per step.
      learning_rate: Adam's initial step (in log-gain units); decays by cosine to
        ``final_lr_fraction`` of it.
      final_lr_fraction: in (0, 1] (dimensionless).
      b1: Adam's first-moment decay (dimensionless, in [0, 1)).
      b2: Adam's second-moment decay (dimensionless, in [0, 1)).
      clip_norm: global gradient-norm clip (N^2 per unit log gain, the cost's gradient).
      init_kp: initial kp (m/s per N); default the geometric centre of the study's
        declared search range.
      init_ki: initial ki (m/s per N s); default as `init_kp`.
      init_ff_scale: initial feedforward weight (dimensionless; with a model).
      tune_ff_scale: also tune the feedforward weight (with a model).
      stiffness_range: (low, high) of the sponge stiffness scale (dimensionless multiplier),
        drawn log-uniformly per rollout; (1, 1) tunes on the nominal sponge only.
      cell: the simulated cell tuned on, a name (``"study"``: calibrated to the study's
        measurements, ``"ideal"``: the quiet cell of earlier versions) or a cell file
        (`softforce.cells.load_cell`); written to ``cell.json``.
      seed: seed of the sensor noise and the sponge draws.

    Examples:
      >>> cfg = TuneConfig(controller="P", n_steps=200, stiffness_range=(0.5, 2.0))
      >>> cfg.controller, cfg.stiffness_range, f"{cfg.init_kp:.3g}"  # init_kp: centre of the kp range (m/s per N)
      ('P', (0.5, 2.0), '0.000316')
      >>> TuneConfig(stiffness_range=(2.0, 0.5))
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: TuneConfig.stiffness_range must have low <= high (got (2.0, 0.5))
    """

    controller: Literal["P", "PI"] = "PI"
    reference: Literal["sinusoid/old", "sinusoid/new", "step/old", "step/new"] = "sinusoid/old"
    n_steps: int = tr.EPISODE_SAMPLES
    sensors: Literal["noisy", "ideal"] = "noisy"
    iterations: int = 100
    batch: int = 2
    learning_rate: float = 0.3
    final_lr_fraction: float = 0.1
    b1: float = 0.8
    b2: float = 0.9
    clip_norm: float = 1.0
    init_kp: float = float(np.sqrt(KP_RANGE[0] * KP_RANGE[1]))
    init_ki: float = float(np.sqrt(KI_RANGE[0] * KI_RANGE[1]))
    init_ff_scale: float = 1.0
    tune_ff_scale: bool = True
    stiffness_range: tuple[float, float] = (1.0, 1.0)
    cell: str = DEFAULT_CELL
    seed: int = 0

    def __post_init__(self):
        check_fields(self)
        check_cell("TuneConfig.cell", self.cell)
        if self.controller not in CONTROLLERS:
            raise UsageError(f"controller must be one of {', '.join(CONTROLLERS)} (got {self.controller!r})")
        if self.sensors not in SENSORS:
            raise UsageError(f"sensors must be one of {', '.join(SENSORS)} (got {self.sensors!r})")
        parse_reference(self.reference)
        for name, low, high in (("n_steps", 2, 10**6), ("iterations", 1, 10**7), ("batch", 1, 2**20), ("seed", 0, 2**32 - 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not low <= v <= high:
                raise UsageError(f"TuneConfig.{name} must be an integer >= {low} and <= {high} (got {v!r})")
        check_range("TuneConfig.learning_rate", self.learning_rate, 0.0, 10.0, low_inclusive=False)
        check_range("TuneConfig.final_lr_fraction", self.final_lr_fraction, 0.0, 1.0, low_inclusive=False)
        check_range("TuneConfig.b1", self.b1, 0.0, 1.0, high_inclusive=False)
        check_range("TuneConfig.b2", self.b2, 0.0, 1.0, high_inclusive=False)
        check_range("TuneConfig.clip_norm", self.clip_norm, 0.0, None, low_inclusive=False)
        check_range("TuneConfig.init_kp", self.init_kp, 0.0, MAX_GAINS["kp_mps_per_n"], low_inclusive=False)
        check_range("TuneConfig.init_ki", self.init_ki, 0.0, MAX_GAINS["ki_mps_per_ns"], low_inclusive=False)
        check_range("TuneConfig.init_ff_scale", self.init_ff_scale, 0.0, MAX_GAINS["ff_scale"], low_inclusive=False)
        lo, hi = self.stiffness_range  # a pair: check_fields
        check_range("TuneConfig.stiffness_range", (lo, hi), 0.0, 100.0, low_inclusive=False)
        if lo > hi:
            raise UsageError(f"TuneConfig.stiffness_range must have low <= high (got {self.stiffness_range!r})")


# ---------------------------------------------------------------------------------------------
# The report's plots


def _plot_history(path: Path, res: TuneResult) -> None:
    fig, axes = new_figure(1, 2, figsize=(10, 3.8))
    axes[0].semilogy(res.history["cost"])
    axes[0].set_xlabel("Adam step")
    axes[0].set_ylabel("batch MSE (N²)")
    axes[1].semilogy(res.history["kp_mps_per_n"], label="kp (m/s per N)")
    if any(res.history["ki_mps_per_ns"]):
        axes[1].semilogy(res.history["ki_mps_per_ns"], label="ki (m/s per N s)")
    if "ff_scale" in res.history:
        axes[1].semilogy(res.history["ff_scale"], label="ff_scale")
    axes[1].set_xlabel("Adam step")
    axes[1].legend()
    save_figure(fig, path)


@cached_program
def _trace_program(cfg: TuneConfig, plant, ff=None):
    """The jitted trace of one rollout, ``(gains, key, base) -> Trace``: the cell an argument, one program for every cell."""
    ref = tr.study_force_reference(*parse_reference(cfg.reference), n_samples=cfg.n_steps)
    return jax.jit(lambda gains, key, base: rollout(plant, base, *controller_of(cfg, gains, ff), key, force_ref=ref).trace)


def _plot_tracking(path: Path, cfg: TuneConfig, res: TuneResult, ff) -> None:
    """Force and error of one held-out rollout (exact sponge, axis plant) with the initial and the tuned gains."""
    from .. import plots
    from ..plants import AxisPlant

    plant = AxisPlant()
    base = plant_params(cfg, plant, smooth=False)
    trace = _trace_program(cfg, plant, ff)
    rows = []
    for label, gains in (("initial", gains_of(initial_theta(cfg, ff is not None), cfg, ff)), ("tuned", res.gains)):
        gains = {k: jnp.asarray(v, float) for k, v in gains.items()}
        out = trace(gains, jax.random.key(20_000 + cfg.seed), base)
        text = f"kp {float(gains['kp_mps_per_n']):.3g} m/s/N" + (f", ki {float(gains['ki_mps_per_ns']):.3g} m/s/(N s)"
                                                                if cfg.controller == "PI" else "")
        rows.append((f"{label} gains: {text}", out.force_ref_n, out.force_n))
    plots.force_tracking(path, np.arange(cfg.n_steps) * tr.DT_S, rows,
                         title=f"{cfg.controller}{'+FF' if ff else ''} on {cfg.reference}, one held-out seed")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``softforce tune`` options: ``--out``, ``--model`` and the report's, then one per `TuneConfig` field.

    Args:
      p: the parser to add them to.

    Examples:
      >>> import argparse
      >>> parser = argparse.ArgumentParser()
      >>> add_arguments(parser)
      >>> args = parser.parse_args(["--out", "tuned", "--controller", "P", "--init-kp", "0.001"])
      >>> args.controller, args.init_kp, hasattr(args, "n_steps")  # init_kp in m/s per N; n_steps not given: the default
      ('P', 0.001, False)
    """
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (tuned.json, history.png, tracking.png, cell.json, config.json, manifest.json)")
    p.add_argument("--model", default=None, metavar="DIR",
                   help="a neural sponge model folder: tune P/PI + feedforward and its ff_scale (default: no feedforward)")
    p.add_argument("--gradient-seeds", type=int, default=16, metavar="N", help="seeds of the gradient statistics in the report")
    p.add_argument("--benchmark", action="store_true",
                   help="also run the 32 x 32 x 8 grid search and compare on held-out seeds (benchmark.json)")
    add_config_arguments(p, TuneConfig, aliases={"n_steps": ["--steps"], "learning_rate": ["--lr"]})


CONFIG_CLASS = TuneConfig


def config_from_args(args) -> TuneConfig:
    """The `TuneConfig` of parsed arguments (`softforce.config.from_args`).

    Args:
      args: the `argparse.Namespace` of a parser set up by `add_arguments`.

    Examples:
      >>> import argparse
      >>> parser = argparse.ArgumentParser()
      >>> add_arguments(parser)
      >>> cfg = config_from_args(parser.parse_args(["--out", "tuned", "--stiffness-range", "0.5,2"]))
      >>> cfg.stiffness_range, cfg.controller
      ((0.5, 2.0), 'PI')
    """
    return from_args(TuneConfig, args)


def main(args) -> int:
    """Run ``softforce tune``: tune, report and (with ``--benchmark``) compare, into ``args.out``.

    Args:
      args: the `argparse.Namespace` of a parser set up by `add_arguments`.

    Returns:
      The exit status, 0.
    """
    from .progress import bar as progress_bar

    cfg = config_from_args(args)
    if isinstance(args.gradient_seeds, bool) or not isinstance(args.gradient_seeds, int) or not 2 <= args.gradient_seeds <= 4096:
        raise UsageError(f"--gradient-seeds must be an integer in 2..4096 (got {args.gradient_seeds!r})")
    if args.benchmark and args.model:
        raise UsageError("--benchmark compares P/PI gains with the grid search; drop --model")
    ff = load_feedforward(model_folder(args.model)) if args.model else None
    out = Path(args.out)
    with OutputLock(out), Writer() as writer:  # the PNGs are drawn in the background while the report computes
        inputs = {"model_sha256": file_digest(model_folder(args.model)) if args.model else None,
                  "gradient_seeds": args.gradient_seeds, "benchmark": bool(args.benchmark)}
        check_run_folder(out, {"config.json": to_dict(cfg)}, what="a tune run", inputs=inputs)
        write_manifest(out, to_dict(cfg) | {"model": args.model}, seed=cfg.seed)
        writer.submit(backend)  # matplotlib's import, beside the compiles
        cell = load_cell(cfg.cell)
        cell.save(out / "cell.json")
        res = tune(cfg, ff=ff, progress=True)
        writer.submit(_plot_history, out / "history.png", res)
        writer.submit(_plot_tracking, out / "tracking.png", cfg, res, ff)
        with progress_bar(total=3, desc="report", unit="stage") as bar:  # held-out cost, gradient statistics at start and end
            keys = jax.random.split(jax.random.key(10_000 + cfg.seed), 8)
            held = evaluate(cfg, res.gains, keys, ff=ff)
            bar.update(1)
            stats = {"initial": gradient_statistics(cfg, initial_theta(cfg, ff is not None), args.gradient_seeds, ff=ff)}
            bar.update(1)
            stats["tuned"] = gradient_statistics(cfg, res.theta, args.gradient_seeds, ff=ff)
            bar.update(1)
        doc = {"gains": res.gains, "heldout_cost": float(held.mean()), "heldout_seeds": 8, "rollouts": res.rollouts,
               "wall_s": res.wall_s, "compile_s": res.compile_s, "skipped_steps": res.skipped_steps,
               "gradient_statistics": stats, "history": res.history, "config": to_dict(cfg), "cell": cell.to_dict()}
        writer.wait()  # tuned.json, the finished run's record, comes after its plots
        atomic_write_json(out / "tuned.json", doc)
        g = res.gains
        print(f"tuned {cfg.controller}{'+FF' if ff else ''}: kp={g['kp_mps_per_n']:.4g} m/s/N, ki={g['ki_mps_per_ns']:.4g} m/s/Ns"
              + (f", ff_scale={g['ff_scale']:.3g}" if "ff_scale" in g else "")
              + f"; held-out cost {doc['heldout_cost']:.5g} N^2; {res.rollouts} rollouts in {res.wall_s:.1f} s")
        for name in at_bounds(g):
            print(f"warning: {name} = {g[name]:.4g} is the largest the controller allows ({MAX_GAINS[name]:g}): the descent "
                  f"was stopped there; a smaller --lr or another start (--init-kp, --init-ki) may find an inner optimum",
                  file=sys.stderr)
        if args.benchmark:
            atomic_write_json(out / "benchmark.json", benchmark(cfg, progress=True))
    print(f"outputs in {out}/ (tuned.json, history.png, tracking.png, {'benchmark.json, ' if args.benchmark else ''}cell.json, config.json, "
          "manifest.json)")
    return 0
