"""Robustness: every controller over a distribution of sponges, latencies and sensor noise.

`softforce robust --out DIR [--from RUN_DIR] [--cell NAME_OR_FILE]` evaluates the study's
controllers, with their gains unchanged, on cells unlike the one they were tuned on. Four
factors, each around the nominal cell (``cell``: a named cell or a cell file,
`softforce.cells.load_cell`; default ``study``):

* ``stiffness``: scale of every sponge stiffness (``k_eq`` and the branches), 0.5 to 1.5
  (`softforce.contact.scaled_sponge`);
* ``recovery``: scale of the sponge's branch time constants ``tau_i`` (> 1: slower recovery),
  0.3 to 3, log-spaced on either side of 1;
* ``latency``: command latency, 0 to 6 samples of 8 ms (nominal: the cell's, 3 in the study
  cell, 2 in the ideal one);
* ``noise``: white force-sensor noise, standard deviation 0 to 1 N (nominal: the cell's,
  0.22 N in the study cell, 0.03 N in the ideal one; the cell's quantisation stays).

Each factor gives a one-factor-at-a-time curve (the others nominal), every value on
``n_seeds`` paired seeds (seed ``s`` is the same sensor noise for every controller and
value); a joint random sample (``n_joint`` cells, every factor drawn at once: stiffness
uniform, recovery log-uniform, latency a uniform integer, noise uniform, each over its
range) summarises the distribution. Every row runs on every reference of ``references``.

Controllers: ``P``, ``PI``, ``P+FF``, ``PI+FF`` with the gains tuned per reference shape, and
the actor-critic twice, to show what its online adaptation is worth:

* ``AC``: trains ``ac_train_episodes`` episodes (2, as in the study) on the *nominal* sponge
  and the old reference of the shape, then runs the evaluated episode on the perturbed cell
  with learning on (its learning rates and exploration continue their schedules);
* ``AC-frozen``: the same trained weights (the same training run, seed for seed), evaluated
  with ``learn = 0`` (`softforce.control.ActorCriticParams`): no weight updates and no
  exploration noise, the learnt greedy policy as a fixed controller.

The evaluated episode starts on a fresh sponge (relaxed at the preload), for every controller.

Gains: from a finished ``softforce reproduce`` folder (``--from RUN_DIR``: its ``stages/tune.json``
gains, ``stages/tune_ac.json`` actor-critic hyperparameters, ``stages/train.json`` neural model
and its configured training episodes), else `DEFAULT_GAINS` and `DEFAULT_AC`, the tuned values
of the default CPU reproduction (``softforce reproduce --scale cpu``, seed 0); without a run
folder there is no neural model, so ``P+FF`` and ``PI+FF`` need ``--from``.

How it runs: per controller, the rows (factor values x references x seeds, then the joint
sample) are cut into equal chunks; one jitted ``jax.vmap`` of `softforce.rollout.rollout`
per controller evaluates a chunk and returns only the metrics
(`softforce.metrics.score_rollout`), never the traces. The four fixed-gain controllers share
one compiled function (as in `softforce.jobs.reproduce`), the two actor-critics another
(`softforce.jobs.robustness_eval`). The runner of the jobs (`softforce.jobs.runner`) saves
each finished chunk atomically under ``DIR/chunks/``, so an interrupted run resumes; the
actor-critic's nominal training is a stage of its own (``DIR/stages/ac_train.npz``). The
CSV, summary and plots come from `softforce.jobs.robustness_report`.

Outputs in ``DIR``: ``results.csv`` (one row per rollout), ``summary.json`` (median and
quartiles per controller, factor value and reference), ``robustness_<shape>_<which>.png``
(metric against each factor, one line per controller, median and quartile band),
``distribution.png`` (ECDF over the joint sample), ``cell.json`` (the nominal cell, also in
``summary.json``), ``config.json``, ``gains.json``, ``manifest.json``.

Examples:
  >>> tiny = SCALES["tiny"]
  >>> tiny.references, tiny.n_steps, tiny.shapes  # n_steps: samples of 8 ms
  (('sinusoid/old', 'step/old'), 1100, ('sinusoid', 'step'))
  >>> sorted(resolve_gains()["ac"]), resolve_gains()["model_dir"]  # no run folder: no model, so no +FF
  (['sinusoid', 'step'], None)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from typing import Literal
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import trajectories as tr
from .._io import OutputLock, atomic_write_json, write_manifest
from ..cells import DEFAULT_CELL, check_axis_step, check_cell, load_cell
from ..config import add_config_arguments, check_fields, from_args, grid, parse_values, to_dict
from ..errors import UsageError, check_range
from ..plants.base import MAX_LATENCY_STEPS
from .robustness_eval import (
    CONTROLLERS,
    METRICS,
    ac_hyper,
    check_controllers,
    controller_arrays,
    eval_keys,
    make_evaluator,
    robustness_points,
    row_train_status,
    shared_plant,
    train_ac_nominal,
)
from .robustness_report import plots as draw_plots
from .robustness_report import summarize, summary_text, write_results
from .runner import ChunkPlan, Stages, assemble, check_run_folder, run_chunks
from .study import AC_RANGES, FF_CONTROLLERS, FIXED_GAIN, REFERENCES, SHAPES, load_feedforward, parse_reference

__all__ = [
    "RobustnessConfig",
    "SCALES",
    "DEFAULT_GAINS",
    "DEFAULT_AC",
    "resolve_gains",
    "run_robustness",
    "add_arguments",
    "main",
]


# The tuned values of the default CPU reproduction (`softforce reproduce --scale cpu`, seed 0, run
# 2026-12-13): used when no run folder is given. The fixed gains are those of
# docs/results/reproduce_cpu_results.json; its step actor-critic came from an earlier version.
DEFAULT_GAINS = {
    "P/sinusoid": {"kp_mps_per_n": 0.010000000000000004, "ki_mps_per_ns": 0.0},
    "P/step": {"kp_mps_per_n": 0.006449466771037628, "ki_mps_per_ns": 0.0},
    "PI/sinusoid": {"kp_mps_per_n": 0.0037275937203149418, "ki_mps_per_ns": 0.03727593720314943},
    "PI/step": {"kp_mps_per_n": 0.0037275937203149418, "ki_mps_per_ns": 0.0019306977288832518},
}
"""Fixed gains (kp m/s per N, ki m/s per N s) per ``controller/shape`` without ``--from``."""
DEFAULT_AC = {
    "sinusoid": {"actor_lr": 5.0422280307889384e-11, "critic_lr": 2.3995810188590607e-05,
                 "explore_std_mps": 5.226492e-05, "explore_boost": 1.181042, "lam": 0.8833441605054155},
    "step": {"actor_lr": 1.3232290658008039e-10, "critic_lr": 1.5422464090561264e-06,
             "explore_std_mps": 5.291418e-05, "explore_boost": 5.941475, "lam": 0.780041013671867},
}
"""Actor-critic hyperparameters per shape without ``--from`` (reward weights: `softforce.jobs.study.AC_STUDY`)."""


@dataclasses.dataclass(frozen=True)
class RobustnessConfig:
    """What a robustness study evaluates; serialised to ``config.json`` next to its outputs.

    Attributes:
      scale: preset name (`SCALES`), recorded.
      controllers: names from `CONTROLLERS`; None: every controller the gains allow (``P+FF``
        and ``PI+FF`` need a run folder with a neural model).
      references: from `softforce.jobs.study.REFERENCES` (``shape/which``).
      stiffness_scales: sponge stiffness multipliers (> 0) of the stiffness curve.
      recovery_scales: multipliers (> 0) of the branch time constants, the recovery curve.
      latency_steps: command latencies (samples of 8 ms, integers in [0, 7]), the latency curve.
      force_noise_std_n: force-noise standard deviations (N, in [0, 10]), the noise curve.
      n_seeds: paired seeds per curve point (>= 1).
      n_joint: cells of the joint random sample (>= 0), each on seed ``draw % n_seeds``.
      n_steps: samples per episode (3300, one 26.4 s trial).
      ac_train_episodes: nominal training episodes of the actor-critic; None: the run folder's
        (``ac_train_trials`` of its config), else 2 (the study's).
      plant: ``"axis"`` (fast, CPU) or ``"mjx"`` (the UR10 in MJX).
      run_dir: a finished ``softforce reproduce`` output folder to take gains and the model
        from; None: `DEFAULT_GAINS`, `DEFAULT_AC`.
      chunk_size: most rollouts per jitted call (>= 1); the rows are cut into equal chunks.
      cell: the nominal cell every factor varies around and the actor-critic trains on, a name
        (``"study"``: calibrated to the study's measurements, ``"ideal"``: the quiet cell of
        earlier versions) or a cell file (`softforce.cells.load_cell`); written to ``cell.json``.
      seed: master seed (sensor noise, exploration, the joint sample).
    """

    scale: Literal["tiny", "cpu", "paper"] = "cpu"
    controllers: tuple[Literal["P", "PI", "P+FF", "PI+FF", "AC", "AC-frozen"], ...] | None = None
    references: tuple[Literal["sinusoid/old", "sinusoid/new", "step/old", "step/new"], ...] = REFERENCES
    stiffness_scales: tuple[float, ...] = grid(0.5, 1.5, 5, "linear")
    recovery_scales: tuple[float, ...] = grid(0.3, 3.0, 5, "log-through-1")
    latency_steps: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6)
    force_noise_std_n: tuple[float, ...] = (0.0, 0.03, 0.1, 0.3, 1.0)
    n_seeds: int = 4
    n_joint: int = 128
    n_steps: int = tr.EPISODE_SAMPLES
    ac_train_episodes: int | None = None
    plant: Literal["axis", "mjx"] = "axis"
    run_dir: str | None = None
    chunk_size: int = 512
    cell: str = DEFAULT_CELL
    seed: int = 0

    def __post_init__(self):
        check_fields(self)
        cell = check_cell("RobustnessConfig.cell", self.cell)
        if self.controllers is not None:
            if len(self.controllers) == 0:
                raise UsageError(f"RobustnessConfig.controllers needs at least one of {', '.join(CONTROLLERS)}")
            for c in self.controllers:
                if c not in CONTROLLERS:
                    raise UsageError(f"unknown controller {c!r}; allowed: {', '.join(CONTROLLERS)}")
            if len(set(self.controllers)) != len(self.controllers):
                raise UsageError(f"RobustnessConfig.controllers has duplicates (got {', '.join(self.controllers)})")
        if len(self.references) == 0:
            raise UsageError(f"RobustnessConfig.references needs at least one of {', '.join(REFERENCES)}")
        for ref in self.references:
            parse_reference(ref)
        if len(set(self.references)) != len(self.references):
            raise UsageError(f"RobustnessConfig.references has duplicates (got {', '.join(self.references)})")
        for name in ("stiffness_scales", "recovery_scales", "latency_steps", "force_noise_std_n"):
            if len(getattr(self, name)) == 0:
                raise UsageError(f"RobustnessConfig.{name} needs at least one value")
        check_range("RobustnessConfig.stiffness_scales (stiffness scale)", self.stiffness_scales, 0.0, 100.0, low_inclusive=False)
        check_range("RobustnessConfig.recovery_scales (recovery-time scale)", self.recovery_scales, 0.0, 100.0, low_inclusive=False)
        check_range("RobustnessConfig.latency_steps (samples)", self.latency_steps, 0, MAX_LATENCY_STEPS - 1)
        if any(isinstance(v, bool) or int(v) != v for v in self.latency_steps):
            raise UsageError(f"RobustnessConfig.latency_steps must be whole samples (got {list(self.latency_steps)})")
        check_range("RobustnessConfig.force_noise_std_n (N)", self.force_noise_std_n, 0.0, 10.0)
        for name, low in (("n_seeds", 1), ("n_joint", 0), ("n_steps", 2), ("chunk_size", 1), ("seed", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
                raise UsageError(f"RobustnessConfig.{name} must be an integer >= {low} (got {v!r})")
        v = self.ac_train_episodes
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v <= 100):
            raise UsageError(f"RobustnessConfig.ac_train_episodes must be an integer in [0, 100] or None (got {v!r})")
        if self.plant not in ("axis", "mjx"):
            raise UsageError(f"RobustnessConfig.plant must be 'axis' or 'mjx' (got {self.plant!r})")
        if self.plant == "axis":  # the stiffest sponge of the study, on the cell's arm
            check_axis_step(f"--stiffness {max(self.stiffness_scales):g} on cell {cell.name}", cell.arm, cell.sponge,
                            max(self.stiffness_scales))

    @property
    def shapes(self) -> tuple[str, ...]:
        """Reference shapes in use, in `softforce.jobs.study.SHAPES` order."""
        used = {parse_reference(r)[0] for r in self.references}
        return tuple(s for s in SHAPES if s in used)


SCALES = {
    "tiny": RobustnessConfig(scale="tiny", references=("sinusoid/old", "step/old"), stiffness_scales=(0.5, 1.0, 1.5),
                             recovery_scales=(0.3, 1.0, 3.0), latency_steps=(0, 2, 4), force_noise_std_n=(0.0, 0.03, 0.3),
                             n_seeds=1, n_joint=4, n_steps=1100, ac_train_episodes=1),
    "cpu": RobustnessConfig(),
    "paper": RobustnessConfig(scale="paper", stiffness_scales=grid(0.5, 1.5, 11, "linear"), recovery_scales=grid(0.3, 3.0, 11, "log-through-1"),
                              latency_steps=tuple(range(MAX_LATENCY_STEPS)), force_noise_std_n=(0.0, 0.01, 0.03, 0.1, 0.2, 0.3, 0.5, 1.0),
                              n_seeds=32, n_joint=1024, plant="mjx", chunk_size=8192),
}
"""Presets: ``tiny`` (under a minute, mostly compilation), ``cpu`` (one to three minutes on 2 cores, the
axis plant), ``paper`` (a GPU: 32 seeds, 11-point curves, 1024 joint cells, the MJX plant)."""


# ---------------------------------------------------------------------------------------------
# Gains


def _read_json(path: Path, what: str):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise UsageError(f"cannot read {what} {path}: {e}") from None


def resolve_gains(run_dir=None) -> dict:
    """The gains, actor-critic settings and neural model the study is run with.

    Args:
      run_dir: a ``softforce reproduce`` output folder (its ``stages/tune.json``,
        ``stages/tune_ac.json``, ``stages/train.json`` and ``config.json``); None for the
        defaults (`DEFAULT_GAINS`, `DEFAULT_AC`, 2 training episodes, no model).

    Returns:
      ``{"source", "fixed": {"P/sinusoid": {"kp_mps_per_n", "ki_mps_per_ns"}, ...},
      "ac": {shape: {actor_lr, critic_lr, explore_std_mps, explore_boost, lam}},
      "ac_train_episodes", "model_dir"}`` (``model_dir`` None without a model).

    Raises:
      UsageError: a missing folder, or one that is not a reproduce output (tuning unfinished).

    Examples:
      >>> g = resolve_gains()
      >>> g["model_dir"], sorted(g["ac"]), g["ac_train_episodes"]
      (None, ['sinusoid', 'step'], 2)
    """
    if run_dir is None:
        return {"source": "defaults: the tuned values of the default CPU reproduction (softforce reproduce --scale cpu, "
                          "seed 0; softforce.jobs.robustness.DEFAULT_GAINS, DEFAULT_AC)",
                "fixed": {k: dict(v) for k, v in DEFAULT_GAINS.items()},
                "ac": {k: dict(v) for k, v in DEFAULT_AC.items()},
                "ac_train_episodes": 2, "model_dir": None}
    run = Path(run_dir)
    if not run.is_dir():
        raise UsageError(f"--from {run}: no such folder (expected a finished `softforce reproduce --out` folder)")
    stages = run / "stages"
    missing = [n for n in ("tune", "tune_ac") if not (stages / f"{n}.json").is_file()]
    if missing:
        from .._io import read_run_file

        claim = read_run_file(run) or {}
        if claim.get("what") not in (None, "a reproduce run"):
            raise UsageError(f"--from {run} holds {claim['what']}, not a softforce reproduce output (which has stages/tune.json "
                             "and stages/tune_ac.json)")
        raise UsageError(f"--from {run} is not a finished softforce reproduce output: stages/{missing[0]}.json is missing "
                         f"(needs stages/tune.json and stages/tune_ac.json; run `softforce reproduce --out {run}` to finish it)")
    tuned = _read_json(stages / "tune.json", "tuned gains")
    ac = _read_json(stages / "tune_ac.json", "actor-critic settings")
    fixed = {k: {"kp_mps_per_n": float(v["kp_mps_per_n"]), "ki_mps_per_ns": float(v["ki_mps_per_ns"])} for k, v in tuned.items()}
    ac = {s: {k: float(v[k]) for k in AC_RANGES} for s, v in ac.items()}
    cfg = _read_json(run / "config.json", "run configuration") if (run / "config.json").is_file() else {}
    model_dir = None
    if (stages / "train.json").is_file():
        rel = _read_json(stages / "train.json", "training stage").get("model_dir")
        if rel is not None and (run / rel).is_dir():
            model_dir = str((run / rel).resolve())
    return {"source": f"softforce reproduce run {run.resolve()}", "fixed": fixed, "ac": ac,
            "ac_train_episodes": int(cfg.get("ac_train_trials", 2)), "model_dir": model_dir}


# ---------------------------------------------------------------------------------------------
# Running, resuming, writing


def _slug(name: str) -> str:
    return name.replace("+", "plus")


def _ac_stage(out: Path, cfg: RobustnessConfig, gains: dict, plant, cell, n_train: int, log) -> dict:
    """Nominal training of the actor-critic on `cell`, per shape and seed (the stage ``stages/ac_train.npz``)."""
    stages = Stages(out, log=log)
    names = ("actor_w", "critic_w", "samples", "status")
    saved = stages.load_arrays("ac_train", [f"{s}|{k}" for s in cfg.shapes for k in names])
    if saved is not None:
        state = {s: {k: saved[f"{s}|{k}"] for k in names} for s in cfg.shapes}
        if all(len(v["samples"]) == cfg.n_seeds for v in state.values()):
            log("[ac_train] done earlier, skipped")
            return state
    t0 = time.time()
    keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(eval_keys(cfg.seed, np.arange(cfg.n_seeds)))
    state = {s: train_ac_nominal(plant, s, ac_hyper(s, gains["ac"]), n_train, keys, cfg.n_steps, cell) for s in cfg.shapes}
    stages.save_arrays("ac_train", {f"{s}|{k}": v for s, d in state.items() for k, v in d.items()})
    failed = {s: int((d["status"] != 0).sum()) for s, d in state.items()}
    log(f"[ac_train] {n_train} nominal episodes x {cfg.n_seeds} seeds per shape in {time.time() - t0:.1f} s "
        f"(training runs with a failed episode: {failed})")
    return state


def run_robustness(out_dir, cfg: RobustnessConfig = RobustnessConfig(), *, gains: dict | None = None,
                   progress: bool = True, plots: bool = True, log=print) -> dict:
    """Run (or resume) a robustness study into `out_dir`: CSV, summary, plots, manifest.

    The caller holds the output lock (`softforce._io.OutputLock`), as `main` does.

    Args:
      out_dir: output folder; a rerun with the same `cfg` and gains skips finished chunks.
      cfg: the `RobustnessConfig`.
      gains: `resolve_gains`'s dict (default: ``resolve_gains(cfg.run_dir)``).
      progress: tqdm bar over the chunks.
      plots: write the PNGs.
      log: where one-line messages go.

    Returns:
      The ``summary.json`` content, plus ``"csv"``, ``"out"``, ``"computed_chunks"``,
      ``"skipped_chunks"``, ``"wall_s"``.

    Raises:
      UsageError: `out_dir` holds a run with other settings or gains; a controller without gains.
    """
    t0 = time.time()
    out = Path(out_dir)
    gains = resolve_gains(cfg.run_dir) if gains is None else gains
    cfg = check_controllers(cfg, gains)
    n_train = gains["ac_train_episodes"] if cfg.ac_train_episodes is None else cfg.ac_train_episodes
    cfg = dataclasses.replace(cfg, ac_train_episodes=int(n_train))
    cell = load_cell(cfg.cell)
    tuned_on = Path(cfg.run_dir) / "cell.json" if cfg.run_dir else None
    if tuned_on is not None and tuned_on.is_file() and load_cell(tuned_on) != cell:
        log(f"robust: the gains were tuned on the cell {load_cell(tuned_on).name!r} of {cfg.run_dir}; "
            f"evaluated around the cell {cell.name!r} (--cell)")
    out.mkdir(parents=True, exist_ok=True)
    check_run_folder(out, {"config.json": to_dict(cfg), "gains.json": gains, "cell.json": cell.to_dict()},
                     what="a robustness run", resume_with="the same options and gains")
    write_manifest(out, to_dict(cfg) | {"gains": gains}, seed=cfg.seed)
    plant = shared_plant(cfg.plant)
    base = cell.plant_params(plant.default_params())
    points = robustness_points(cfg, nominal_latency=int(base.latency_steps), nominal_noise=float(base.sensor.force_noise_std_n))
    n_points = len(points["seed"])
    plan = ChunkPlan.equal(n_points, cfg.chunk_size)
    plans = {name: plan.with_prefix(_slug(name)) for name in cfg.controllers}
    by_prefix = {p.prefix: name for name, p in plans.items()}
    ff = load_feedforward(Path(gains["model_dir"])) if any(c in FF_CONTROLLERS for c in cfg.controllers) else None
    ac_state = None
    if any(c not in FIXED_GAIN for c in cfg.controllers):
        ac_state = _ac_stage(out, cfg, gains, plant, cell, cfg.ac_train_episodes, log)

    def compute(prefix, rows):
        name = by_prefix[prefix]
        kind = "fixed" if name in FIXED_GAIN else "ac"
        c = controller_arrays(name, cfg, gains, rows, ac_state)
        fn = make_evaluator(plant, kind, tuple(cfg.references), cfg.n_steps, kind == "fixed" and ff is not None, cell)
        res = fn(cfg.seed, {k: jnp.asarray(v) for k, v in rows.items()}, {k: jnp.asarray(v) for k, v in c.items()},
                 ff if kind == "fixed" else None)
        return dict(res) | {"train_status": row_train_status(name, cfg, rows, ac_state)}

    keys = (*METRICS, "transition_samples")
    counts = run_chunks(out, list(plans.values()), points, compute, keys=keys, progress=progress, desc="robust", log=log)
    computed, skipped = counts["computed_chunks"], counts["skipped_chunks"]
    table = {name: assemble(out, p, keys=keys, what=name) for name, p in plans.items()}
    csv_path = out / "results.csv"
    write_results(csv_path, cfg, points, table)
    nominal = {"stiffness": 1.0, "recovery": 1.0, "latency": int(base.latency_steps), "noise": float(base.sensor.force_noise_std_n)}
    summary = summarize(cfg, points, table) | {"nominal": nominal, "gains_source": gains["source"], "plant": cfg.plant,
                                               "cell": cell.to_dict()}
    atomic_write_json(out / "summary.json", summary)
    if plots:
        draw_plots(out, cfg, points, table, summary["nominal"])
    wall = time.time() - t0
    log(summary_text(summary))
    log(f"robust: {n_points} rollouts x {len(cfg.controllers)} controllers ({computed} chunks computed, "
        f"{skipped} skipped) in {wall:.1f} s; gains: {gains['source']}")
    pngs = "robustness_*.png, distribution.png, " if plots else ""
    log(f"outputs in {out}/: results.csv, summary.json, {pngs}cell.json, config.json, gains.json, manifest.json")
    return summary | {"csv": str(csv_path), "out": str(out), "computed_chunks": computed,
                      "skipped_chunks": skipped, "wall_s": wall}


# ---------------------------------------------------------------------------------------------
# Command line


def _ints(text: str, name: str) -> tuple[int, ...]:
    try:
        if ":" in text:
            lo, hi = (int(v) for v in text.split(":"))
            if hi < lo:
                raise ValueError
            return tuple(range(lo, hi + 1))
        return tuple(int(v) for v in text.split(","))  # an empty item ("1,,2", "") is refused, as parse_values does
    except ValueError:
        raise UsageError(f"--{name} must be whole samples: a comma-separated list or lo:hi (inclusive), "
                         f"each in [0, {MAX_LATENCY_STEPS - 1}] (got {text!r})") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``softforce robust`` options: ``--out`` and the run's switches, then one per `RobustnessConfig` field.

    The fields' options come from `add_config_arguments`; ``--scale`` picks the preset (`SCALES`)
    the others default to, and the sponge, latency and noise lists also take ``lo:hi:n``.

    Args:
      p: the parser to add them to.
    """
    p.add_argument("--out", required=True, metavar="DIR",
                   help="output folder (results.csv, summary.json, *.png, cell.json, config.json, gains.json, manifest.json); a rerun with the same options resumes")
    p.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (a tqdm bar over the chunks otherwise)")
    add_config_arguments(
        p, RobustnessConfig, presets=("scale", SCALES),
        aliases={"run_dir": ["--from"], "stiffness_scales": ["--stiffness"], "recovery_scales": ["--recovery"],
                 "latency_steps": ["--latency"], "force_noise_std_n": ["--noise"], "n_seeds": ["--seeds"],
                 "n_joint": ["--joint"], "n_steps": ["--steps"]},
        syntax={"stiffness_scales": (lambda t: parse_values(t, "stiffness", "linear", "x nominal"), "a,b,c or lo:hi:n linearly spaced"),
                "recovery_scales": (lambda t: parse_values(t, "recovery", "log-through-1", "x nominal"),
                                    "a,b,c or lo:hi:n log-spaced on either side of 1"),
                "latency_steps": (lambda t: _ints(t, "latency"), "a,b,c or lo:hi inclusive"),
                "force_noise_std_n": (lambda t: parse_values(t, "noise", "linear", "N"), "a,b,c or lo:hi:n linearly spaced")})


CONFIG_CLASS = RobustnessConfig


def config_from_args(args) -> RobustnessConfig:
    """The preset ``--scale`` with the fields given on the command line or in ``--config``; ``--from`` made absolute.

    Args:
      args: the `argparse.Namespace` of a parser set up by `add_arguments`.

    Examples:
      >>> import argparse
      >>> parser = argparse.ArgumentParser()
      >>> add_arguments(parser)
      >>> cfg = config_from_args(parser.parse_args(["--out", "r", "--scale", "tiny", "--latency", "0:2"]))
      >>> cfg.latency_steps, cfg.n_steps  # latency in samples; n_steps: the tiny preset's
      ((0, 1, 2), 1100)
    """
    cfg = from_args(RobustnessConfig, args, base=SCALES[getattr(args, "scale", RobustnessConfig.scale)])
    if cfg.run_dir is None:
        return cfg
    run = Path(cfg.run_dir)
    if not run.is_dir():
        raise UsageError(f"--from {run}: no such folder (expected a finished `softforce reproduce --out` folder)")
    return dataclasses.replace(cfg, run_dir=str(run.resolve()))


def main(args) -> int:
    """Run ``softforce robust`` into ``args.out`` under its output lock.

    Args:
      args: the `argparse.Namespace` of a parser set up by `add_arguments`.

    Returns:
      The exit status, 0.
    """
    cfg = config_from_args(args)
    with OutputLock(args.out):
        run_robustness(args.out, cfg, progress=not args.no_progress, plots=not args.no_plots)
    return 0
