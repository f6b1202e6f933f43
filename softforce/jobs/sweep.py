"""Sweeps: gains x references x sponges x seeds in one jitted, vmapped, sharded function.

`softforce sweep --out DIR` evaluates every combination of

* controller gains (P: ``kp``; PI: ``kp`` x ``ki``), a log grid or a random log-uniform sample;
* the study's force references (``sinusoid/old``, ``sinusoid/new``, ``step/old``, ``step/new``);
* sponge parameters: a stiffness scale (multiplies ``k_eq`` and every branch stiffness) and
  a recovery-time scale (multiplies every branch time constant ``tau_i``) of the cell's sponge
  (``cell``: the rest of the cell, latency, preload and sensors, is the cell's);
* seeds (sensor noise; seed ``s`` is the same noise for every other swept value, so the
  comparison between gains is paired).

The flattened product is cut into chunks of ``chunk_size`` rollouts; each chunk is padded to
a multiple of the number of local devices, sharded along its one axis over a 1-D
`jax.sharding.Mesh` of ``jax.devices()`` (``NamedSharding(mesh, P("sweep"))``) and evaluated
by one jitted `softforce.rollout.rollout_batch` that returns only the metrics,
never the traces (`softforce.jobs.sweep_eval`). The runner of the jobs
(`softforce.jobs.runner`) drives the chunks behind a tqdm bar and saves each finished chunk
atomically (``DIR/chunks/chunk_00000.npz``); a rerun with the same arguments skips them, so
an interrupted sweep resumes. The CSV, summary and heatmaps come from
`softforce.jobs.sweep_report`. With several hosts, see
``docs/beyond.md`` (``jax.distributed.initialize``; only process 0 writes).

Outputs in ``DIR``:

* ``results.csv``: one row per rollout, tidy: ``index, controller, kp_mps_per_n,
  ki_mps_per_ns, reference, shape, which, stiffness_scale, recovery_scale, seed`` then the
  metrics ``mse`` (N^2), ``transition_mean`` (samples, steps only, else empty),
  ``steady_state_mse`` (N^2, steps only), ``settled_steps`` (steps only), ``contact_losses``
  (count of contact-loss events), ``max_abs_force_error`` (N), ``status`` (bit field,
  `softforce.plants.describe_status`, plus 4 for a protective stop), ``status_text``,
  ``stop_step`` (sample of the protective stop, -1 none), ``first_bad_step`` (sample where a
  NaN, inf or divergence first appeared in that rollout, -1 none);
* ``heatmap_<shape>_<which>.png``: mean MSE over the gains per reference (PI: kp x ki
  heatmap; P: MSE against kp), averaged over sponges and seeds;
* ``summary.json``: the best gains per reference (lowest mean MSE with no failed rollout);
* ``cell.json``: the simulated cell (`softforce.cells.Cell.to_dict`; ``--cell``, default
  ``study``), around which the sponge scales vary;
* ``config.json`` (the `SweepConfig`) and ``manifest.json`` (`softforce._io.write_manifest`).

Examples:
  >>> cfg = SweepConfig(kp=(1e-3, 3e-3), ki=(1e-2,), references=("sinusoid/old",), n_seeds=1, n_steps=200)
  >>> points = sweep_points(cfg)
  >>> len(points["kp"]), points["reference"].tolist()
  (2, [0, 0])
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Literal
import functools
import math
from pathlib import Path

import jax
import numpy as np

from .. import trajectories as tr
from .._io import OutputLock, atomic_write_json, write_manifest
from ..cells import DEFAULT_CELL, check_axis_step, check_cell, load_cell
from ..config import add_config_arguments, check_fields, from_args, grid, parse_values, to_dict
from ..control import MAX_GAINS
from ..errors import UsageError, check_range
from ..plants.axis import AxisPlant
from ..rollout import SafetyLimits
from ..plots import backend
from .runner import ChunkPlan, Writer, assemble, check_run_folder, run_chunks
from .study import KI_RANGE, KP_RANGE, REFERENCES, parse_reference
from .sweep_eval import METRICS, make_evaluator, shard_rows, sweep_points
from .sweep_report import best_gains, health_lines, heatmaps, write_results

__all__ = [
    "CONTROLLERS",
    "SweepConfig",
    "run_sweep",
    "init_distributed",
    "add_arguments",
    "config_from_args",
    "main",
]

CONTROLLERS = ("P", "PI")
"""The controllers a sweep takes (of `softforce.jobs.study.CONTROLLERS`: no model, no learning)."""


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """What a sweep evaluates; serialised to ``config.json`` next to its outputs.

    Attributes:
      controller: ``"P"`` or ``"PI"``.
      kp: proportional gains (m/s per N), each in (0, 1]. With ``n_random > 0`` only their
        range (min, max) is used.
      ki: integral gains (m/s per N s), each in [0, 10] (ignored, and 0, for P).
      references: names from `softforce.jobs.study.REFERENCES` (``shape/which``).
      stiffness_scales: sponge stiffness multipliers (> 0), applied to ``k_eq`` and the branches.
      recovery_scales: multipliers (> 0) of the sponge's branch time constants.
      n_seeds: sensor-noise seeds per combination (>= 1).
      n_random: 0 for the full gain grid; else this many gain pairs drawn log-uniformly
        in the ranges of ``kp`` and ``ki`` (seeded by ``seed``).
      n_steps: samples per rollout (3300, one trial of 26.4 s, by default).
      chunk_size: rollouts per jitted call (>= 1), padded up to a multiple of the devices.
      cell: the simulated cell the sponge scales act on, a name (``"study"``: calibrated to the
        study's measurements, ``"ideal"``: the quiet cell of earlier versions) or a cell file
        (`softforce.cells.load_cell`); written to ``cell.json``.
      seed: master seed (sensor noise, random gains).

    Examples:
      >>> cfg = SweepConfig(kp=(1e-3, 3e-3), ki=(1e-2, 3e-2), references=("step/old",), n_seeds=3)
      >>> cfg.n_gains, cfg.n_points, cfg.n_chunks
      (4, 12, 1)
      >>> SweepConfig(kp=(2.0,))  # kp in m/s per N
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: SweepConfig.kp must be in (0.0, 1.0] (got array of shape (1,), min 2, max 2)
    """

    controller: Literal["P", "PI"] = "PI"
    kp: tuple[float, ...] = grid(*KP_RANGE, 8)
    ki: tuple[float, ...] = grid(*KI_RANGE, 8)
    references: tuple[Literal["sinusoid/old", "sinusoid/new", "step/old", "step/new"], ...] = REFERENCES
    stiffness_scales: tuple[float, ...] = (1.0,)
    recovery_scales: tuple[float, ...] = (1.0,)
    n_seeds: int = 2
    n_random: int = 0
    n_steps: int = tr.EPISODE_SAMPLES
    chunk_size: int = 256
    cell: str = DEFAULT_CELL
    seed: int = 0

    def __post_init__(self):
        check_fields(self)
        check_cell("SweepConfig.cell", self.cell)
        if self.controller not in CONTROLLERS:
            raise UsageError(f"SweepConfig.controller must be one of {', '.join(CONTROLLERS)} (got {self.controller!r})")
        for name in ("kp", "ki", "references", "stiffness_scales", "recovery_scales"):
            if len(getattr(self, name)) == 0:
                raise UsageError(f"SweepConfig.{name} needs at least one value")
        check_range("SweepConfig.kp", self.kp, 0.0, MAX_GAINS["kp_mps_per_n"], low_inclusive=False)
        check_range("SweepConfig.ki", self.ki, 0.0, MAX_GAINS["ki_mps_per_ns"])
        check_range("SweepConfig.stiffness_scales", self.stiffness_scales, 0.0, 100.0, low_inclusive=False)
        check_range("SweepConfig.recovery_scales", self.recovery_scales, 0.0, 100.0, low_inclusive=False)
        for ref in self.references:
            parse_reference(ref)
        if len(set(self.references)) != len(self.references):
            raise UsageError(f"SweepConfig.references has duplicates (got {', '.join(self.references)})")
        for name, low, high in (("n_seeds", 1, 10**6), ("n_random", 0, 10**8), ("n_steps", 2, 10**6),
                                ("chunk_size", 1, 2**24), ("seed", 0, 2**32 - 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not low <= v <= high:
                raise UsageError(f"SweepConfig.{name} must be an integer >= {low} and <= {high} (got {v!r})")

    @property
    def n_gains(self) -> int:
        """Number of gain settings (pairs for PI)."""
        if self.n_random:
            return self.n_random
        return len(self.kp) * (len(self.ki) if self.controller == "PI" else 1)

    @property
    def n_points(self) -> int:
        """Number of rollouts of the sweep."""
        return self.n_gains * len(self.references) * len(self.stiffness_scales) * len(self.recovery_scales) * self.n_seeds

    @property
    def n_chunks(self) -> int:
        """Number of jitted calls of the sweep (``n_points / chunk_size``, rounded up)."""
        return math.ceil(self.n_points / self.chunk_size)


def run_sweep(
    out_dir,
    cfg: SweepConfig = SweepConfig(),
    *,
    plant=None,
    plant_params=None,
    safety: SafetyLimits = SafetyLimits(),
    progress: bool = True,
    plots: bool = True,
    log=print,
) -> dict:
    """Run (or resume) a sweep into `out_dir` and write its CSV, heatmaps, summary and manifest.

    Only process 0 writes (``jax.process_index() == 0``); every process computes its share.
    The caller holds the output lock (`softforce._io.OutputLock`), as `main` does.

    Args:
      out_dir: output folder; a rerun with the same `cfg` skips finished chunks.
      cfg: the `SweepConfig`.
      plant: see `softforce.jobs.sweep_eval.make_evaluator`.
      plant_params: base `PlantParams` instead of ``cfg.cell``'s (no ``cell.json`` is then
        written); see `softforce.jobs.sweep_eval.make_evaluator`.
      safety: see `softforce.jobs.sweep_eval.make_evaluator`.
      progress: show a tqdm bar over the chunks.
      plots: write the heatmap PNGs.
      log: where one-line messages go.

    Returns:
      ``{"n_points", "n_chunks", "computed_chunks", "skipped_chunks", "devices", "csv", "cell",
      "best"}`` (cell: the ``cell.json`` content, None with `plant_params`; best: the
      `summary.json` content).

    Raises:
      UsageError: `out_dir` holds a sweep with another configuration.

    Examples:
      A folder that holds another sweep is refused before anything runs:

      >>> import json, pathlib, tempfile
      >>> out = pathlib.Path(tempfile.mkdtemp())
      >>> _ = (out / "config.json").write_text(json.dumps({"controller": "P"}))
      >>> run_sweep(out, SweepConfig(n_steps=200), progress=False)  # doctest: +ELLIPSIS
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: ... holds a sweep with other settings ...
    """
    out = Path(out_dir)
    writer = jax.process_index() == 0
    docs = {"config.json": to_dict(cfg)}
    if plant_params is None:  # make_evaluator simulates cfg.cell; a changed cell file does not resume the old chunks
        cell = load_cell(cfg.cell)
        docs["cell.json"] = cell.to_dict()
        if plant is None or isinstance(plant, AxisPlant):  # the stiffest sponge swept, on the cell's arm
            check_axis_step(f"--stiffness {max(cfg.stiffness_scales):g} on cell {cell.name}", cell.arm, cell.sponge,
                            max(cfg.stiffness_scales))
    check_run_folder(out, docs, what="a sweep", write=writer)
    if writer:
        write_manifest(out, to_dict(cfg), seed=cfg.seed)
    points = sweep_points(cfg)
    n_dev = len(jax.devices())
    plan = ChunkPlan.fixed(cfg.n_points, cfg.chunk_size, multiple=n_dev)
    evaluator = functools.cache(lambda: make_evaluator(cfg, plant, plant_params, safety))  # built for the first chunk left

    def compute(_, rows):
        fn, sharding = evaluator()
        return fn(shard_rows(rows, sharding))

    with Writer() as background:
        if plots and writer:
            background.submit(backend)  # matplotlib's import, beside the compile and the chunks
        counts = run_chunks(out, plan, points, compute, keys=METRICS, progress=progress, desc="sweep", log=log)
    computed, skipped = counts["computed_chunks"], counts["skipped_chunks"]
    summary = {"n_points": cfg.n_points, "n_chunks": cfg.n_chunks, "computed_chunks": computed,
               "skipped_chunks": skipped, "devices": n_dev, "csv": str(out / "results.csv"),
               "cell": docs.get("cell.json")}
    if not writer:
        return summary
    table = assemble(out, plan, keys=METRICS, what="the sweep")
    write_results(out / "results.csv", cfg, points, table)
    best = best_gains(cfg, points, table)
    atomic_write_json(out / "summary.json", best)
    if plots:
        heatmaps(out, cfg, points, table)
    n_failed = int((table["status"] != 0).sum())
    log(f"sweep: {cfg.n_points} rollouts ({computed} chunks computed, {skipped} skipped) on "
        f"{n_dev} device(s); {n_failed} failed; results in {out / 'results.csv'}")
    for line in health_lines(table):
        log(line)
    return summary | {"best": best}


# ---------------------------------------------------------------------------------------------
# Command line


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``softforce sweep`` options: ``--out`` and the run's switches, then one per `SweepConfig` field.

    The fields' options come from `add_config_arguments`; the gain and sponge lists also
    take ``lo:hi:n`` (n log-spaced values).

    Args:
      p: the parser to add them to.

    Examples:
      >>> import argparse
      >>> parser = argparse.ArgumentParser()
      >>> add_arguments(parser)
      >>> args = parser.parse_args(["--out", "sweep", "--kp", "1e-4:1e-2:3", "--seeds", "4"])
      >>> args.kp, args.n_seeds  # kp in m/s per N
      ((0.0001, 0.001, 0.01), 4)
    """
    p.add_argument("--out", required=True, metavar="DIR",
                   help="output folder (results.csv, summary.json, heatmaps, cell.json, config.json, manifest.json, chunks/); a rerun with the same options resumes")
    p.add_argument("--no-plots", action="store_true", help="skip the heatmap PNGs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = p.add_argument_group("several hosts (jax.distributed; see docs/beyond.md)")
    g.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() first (cluster settings auto-detected, e.g. Slurm)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="coordinator address (process 0's host) (default: auto-detected with --distributed)")
    g.add_argument("--num-processes", type=int, default=None, metavar="N",
                   help="number of processes (hosts) (default: auto-detected with --distributed)")
    g.add_argument("--process-id", type=int, default=None, metavar="I",
                   help="this process's index, 0 .. num-processes - 1 (default: auto-detected with --distributed)")
    forms = "a,b,c or lo:hi:n (n log-spaced values)"
    add_config_arguments(p, SweepConfig, aliases={"n_random": ["--random"], "stiffness_scales": ["--stiffness"],
                                                  "recovery_scales": ["--recovery"], "n_seeds": ["--seeds"], "n_steps": ["--steps"]},
                         syntax={"kp": (lambda t: parse_values(t, "kp", unit="m/s per N"), forms),
                                 "ki": (lambda t: parse_values(t, "ki", unit="m/s per N s"), forms),
                                 "stiffness_scales": (lambda t: parse_values(t, "stiffness", unit="x nominal"), forms),
                                 "recovery_scales": (lambda t: parse_values(t, "recovery", unit="x nominal"), forms)})


CONFIG_CLASS = SweepConfig


def config_from_args(args) -> SweepConfig:
    """The `SweepConfig` of parsed arguments (`softforce.config.from_args`); ki is 0 for P.

    Args:
      args: the `argparse.Namespace` of a parser set up by `add_arguments`.

    Examples:
      >>> import argparse
      >>> parser = argparse.ArgumentParser()
      >>> add_arguments(parser)
      >>> args = parser.parse_args(["--out", "sweep", "--controller", "P", "--kp", "1e-4:1e-2:3", "--references", "step/old"])
      >>> cfg = config_from_args(args)
      >>> cfg.kp, cfg.ki, cfg.references  # kp in m/s per N; ki is 0 for P
      ((0.0001, 0.001, 0.01), (0.0,), ('step/old',))
    """
    cfg = from_args(SweepConfig, args)
    return cfg if cfg.controller == "PI" else dataclasses.replace(cfg, ki=(0.0,))


def init_distributed(coordinator=None, num_processes=None, process_id=None) -> None:
    """`jax.distributed.initialize` with CPU collectives over gloo; call before any JAX work.

    Args:
      coordinator: ``"host:port"`` of process 0, or None to auto-detect (Slurm, Open MPI, TPU pods, ...).
      num_processes: number of processes, or None to auto-detect.
      process_id: this process's index, or None to auto-detect.

    Raises:
      UsageError: only some of the three are given, or `process_id` is out of range.

    Examples:
      >>> init_distributed(coordinator="10.0.0.1:1234")
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: --coordinator, --num-processes and --process-id go together (or use --distributed alone)
    """
    given = [v is not None for v in (coordinator, num_processes, process_id)]
    if any(given) and not all(given):
        raise UsageError("--coordinator, --num-processes and --process-id go together (or use --distributed alone)")
    if num_processes is not None and not (0 <= process_id < num_processes):
        raise UsageError(f"--process-id must be in [0, {num_processes - 1}] (got {process_id})")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # only the CPU backend reads it
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)


def main(args) -> int:
    """Run ``softforce sweep`` (on several hosts with ``--distributed``) into ``args.out``.

    Args:
      args: the `argparse.Namespace` of a parser set up by `add_arguments`.

    Returns:
      The exit status, 0.
    """
    if args.distributed or args.coordinator is not None or args.num_processes is not None or args.process_id is not None:
        init_distributed(args.coordinator, args.num_processes, args.process_id)
    cfg = config_from_args(args)
    if jax.process_index() == 0:
        with OutputLock(args.out):
            run_sweep(args.out, cfg, progress=not args.no_progress, plots=not args.no_plots)
        print(f"outputs in {args.out}/ (results.csv, summary.json, {'' if args.no_plots else 'heatmap_*.png, '}"
              "cell.json, config.json, manifest.json)")
    else:
        run_sweep(args.out, cfg, progress=False, plots=False)
    return 0
