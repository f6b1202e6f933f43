"""The study, end to end: `softforce reproduce --out DIR`.

Stages (each written atomically under DIR; a rerun with the same arguments skips
finished stages):

1. ``collect``: compliance-controller data on position references (`softforce.jobs.collect`).
2. ``train``: the neural sponge model (`softforce.jobs.train`), its test MAE.
3. ``tune``: every fixed-gain controller (P, PI, P+FF, PI+FF) per reference shape on the
   "old" references: a vmapped search over declared log ranges with the same number of
   candidates each, best by the metric on training seeds.
4. ``tune_ac``: the actor-critic's hyperparameters, the same number of candidates, random
   search over declared ranges; each candidate trains two episodes then is scored on a third.
5. ``evaluate``: held-out seeds, old and new references, gains unchanged; the actor-critic
   trains two episodes on the old reference and keeps learning while evaluated.
6. ``report``: ``results.json``, ``tables.md``, PNG plots, a one-screen summary and every tuned
   controller saved under ``controllers/`` (`softforce.online.load_controller`).

The work of stages 3 to 5 that needs neither the logs nor the model (P's and PI's searches, the actor-critic's
search, and the evaluation's multi-trial loop of the actor-critic and the protocol check) runs in a background
thread from the start of stage 1 on, beside stages 1 and 2 and the feedforward's searches: the same calls, so
the same bits. ``timings_s`` gives each stage's seconds in the run's own thread and, under ``background``, the
seconds of each stage's part in the background thread (its waits for compiles ahead included).

Off the CPU, the programs of stages 3 to 5 also compile while stages 1 and 2 run (`softforce.jit.CompileAhead`: they depend on those stages' shapes, not their values);
on a CPU, XLA runs stages 1 and 2 on every core (on 2 cores, compiling every program beside them did not pay:
docs/performance.md). ``SOFTFORCE_COMPILE_AHEAD=1`` compiles ahead on a CPU too (a host with cores to spare),
``=0`` nowhere; the results are the same bits.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from .. import trajectories as tr
from .._io import (
    OutputLock,
    atomic_write_json,
    atomic_write_npz,
    atomic_write_text,
    write_manifest,
)
from ..cells import DEFAULT_CELL, load_cell
from ..config import add_config_arguments, check_fields, from_args, to_dict
from ..errors import SoftforceError, UsageError, check_range
from ..jit import CompileAhead, compile_together
from ..plants import make_plant
from ..timing import CONTROL_RATE_HZ
from .evaluate import (
    ac_and_check_fn,
    ac_candidate_arrays,
    ac_cases_fn,
    cost,
    fixed_case_arrays,
    fixed_cases_fn,
    host_scores,
    stack_refs,
)
from .findings import findings, variant_entry
from .report import summary_text, tables_markdown, write_plots
from .runner import Stages, Writer, check_run_folder
from .study import (
    AC_FAITHFUL,
    AC_RANGES,
    CONTROLLERS,
    FF_CONTROLLERS,
    FIXED_GAIN,
    KI_RANGE,
    KP_RANGE,
    SHAPES,
    WHICH,
    ac_candidates,
    gain_candidates,
    load_feedforward,
    make_controller,
    widen,
)

__all__ = ["ReproduceConfig", "SCALES", "reproduce", "add_arguments", "config_from_args", "main"]

@dataclasses.dataclass(frozen=True)
class ReproduceConfig:
    """Settings of `reproduce`; `SCALES` holds the presets.

    Attributes:
      scale: preset name, recorded for the report.
      collect_trials: data-collection trials (3300 samples each).
      epochs: training epochs of the neural model (300 in the study).
      n_candidates: candidates per controller and shape in the tuning search.
      tune_seeds: seeds each candidate is scored on.
      eval_seeds: held-out seeds of the final evaluation (>= 2: every finding is a paired t-test over them; the
        default's 5 and the paper scale's 32 resolve the study's differences, 2 only runs the pipeline).
      ac_train_trials: actor-critic training episodes before evaluation (2 in the study).
      cell: the simulated cell, a name (``"study"``: calibrated to the study's measurements,
        ``"ideal"``: the quiet cell of earlier versions) or a cell file (`softforce.cells`).
      protocol_trials: trials of the protocol check (a tuned PI through the multi-trial protocol).
      tune_plant: plant of data collection and tuning, ``"axis"`` or ``"mjx"``.
      eval_plant: plant of the final evaluation, ``"axis"`` or ``"mjx"``.
      seed: master seed.

    Examples:
      >>> cfg = SCALES["tiny"]
      >>> cfg.collect_trials, cfg.epochs, cfg.n_candidates, cfg.eval_plant
      (5, 3, 4, 'axis')
      >>> ReproduceConfig(eval_plant="gpu")
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: eval_plant must be 'axis' or 'mjx' (got 'gpu')
    """

    scale: Literal["tiny", "cpu", "paper"] = "cpu"
    collect_trials: int = 20
    epochs: int = 300
    n_candidates: int = 64
    tune_seeds: int = 2
    eval_seeds: int = 5
    ac_train_trials: int = 2
    cell: str = DEFAULT_CELL
    protocol_trials: int = 3
    tune_plant: Literal["axis", "mjx"] = "axis"
    eval_plant: Literal["axis", "mjx"] = "axis"
    seed: int = 0

    def __post_init__(self):
        check_fields(self)
        for name, high in (("collect_trials", 100000), ("epochs", 10**6), ("n_candidates", 2**20), ("tune_seeds", 4096),
                           ("eval_seeds", 4096), ("ac_train_trials", 100), ("protocol_trials", 100)):
            check_range(f"ReproduceConfig.{name}", getattr(self, name), 2 if name == "eval_seeds" else 1, high)
        check_range("ReproduceConfig.seed", self.seed, 0, 2**32 - 2)
        load_cell(self.cell)
        for name in ("tune_plant", "eval_plant"):
            if getattr(self, name) not in ("axis", "mjx"):
                raise UsageError(f"{name} must be 'axis' or 'mjx' (got {getattr(self, name)!r})")


SCALES = {
    "tiny": ReproduceConfig(scale="tiny", collect_trials=5, epochs=3, n_candidates=4, tune_seeds=1, eval_seeds=2, ac_train_trials=1),
    "cpu": ReproduceConfig(),
    "paper": ReproduceConfig(scale="paper", collect_trials=18, epochs=300, n_candidates=1024, tune_seeds=8, eval_seeds=32, eval_plant="mjx"),
}


# ---------------------------------------------------------------------------------------------
# The pipeline


@functools.partial(jax.jit, static_argnums=(1, 2))
def _study_keys(seed, n_tune: int, n_eval: int):
    """The searches' and the evaluation's keys of a run's seed (one program, not one per split)."""
    k_tune, k_eval = jax.random.split(jax.random.key(seed))
    return jax.random.split(k_tune, n_tune), jax.random.split(k_eval, n_eval)


def reproduce(out_dir, cfg: ReproduceConfig = ReproduceConfig(), *, progress: bool = True, log=print) -> dict:
    """Run the study end to end into `out_dir`; returns the results dict (also `results.json`).

    Args:
      out_dir: output folder; a rerun with the same `cfg` skips the finished stages.
      cfg: the `ReproduceConfig` (a preset of `SCALES` or its own).
      progress: show tqdm bars.
      log: where the one-line messages go.

    Returns:
      The results: per reference shape and ``old``/``new`` reference, per controller, the
      MSE (N^2, mean, std and per seed), contact losses, failed trials and (steps) transitions
      (samples); the tuned gains (m/s per N, m/s per N s) with their search ranges; the cell;
      the protocol check; the findings with their verdicts; the model's test MAE (m/s) and
      the stages' seconds (their plots, drawn by a background `Writer` beside the next stages, not counted; under
      ``background``, the stages' parts run in the background thread).

    Raises:
      UsageError: `out_dir` holds a run with another configuration.

    Examples:
      A folder that holds another run is refused before anything runs:

      >>> import json, pathlib, tempfile
      >>> out = pathlib.Path(tempfile.mkdtemp())
      >>> _ = (out / "config.json").write_text(json.dumps({"scale": "paper"}))
      >>> reproduce(out, SCALES["tiny"], progress=False)  # doctest: +ELLIPSIS
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: ... holds a reproduce run with other settings ...
    """
    from .progress import enabled, gpu_preset_note

    progress = enabled(progress)  # also off with --no-progress, or where stderr is not a terminal
    if (note := gpu_preset_note(cfg)) is not None:
        log(note)
    out = Path(out_dir)
    cell = load_cell(cfg.cell)
    compile_ahead = _compile_ahead()  # a bad SOFTFORCE_COMPILE_AHEAD is refused before anything is written
    out.mkdir(parents=True, exist_ok=True)
    check_run_folder(out, {"config.json": to_dict(cfg)}, what="a reproduce run")
    write_manifest(out, to_dict(cfg), seed=cfg.seed)
    cell.save(out / "cell.json")
    # One background writer draws the plots and writes the stage records, in order: a stage's plots are drawn
    # while the next stage computes, and its record is on disk only once they are.
    with Writer() as writer, _Background() as background:
        from ..plots import backend

        writer.submit(backend)  # matplotlib's ~1 s import, beside collect's compile
        stages = Stages(out, log=log, writer=writer)
        t_start = time.time()
        timings = stages.load("timings") if stages.done("timings") else {}

        def stage(name, arrays=None):
            if stages.done(name, arrays=arrays):
                log(f"[{name}] done earlier, skipped")
                return False
            log(f"[{name}] ...")
            timings[name] = -time.time()
            return True

        def finish(name, obj, background_s=0.0):
            stages.save(name, obj)
            timings[name] += time.time()
            if background_s:  # the stage's part done in the background thread, beside the run's other work
                timings.setdefault("background", {})[name] = round(background_s, 3)
            stages.save("timings", timings)  # a copy, written after the stage's record
            log(f"[{name}] finished in {timings[name]:.1f} s" + (f", and {background_s:.1f} s in the background" if background_s else ""))

        tune_plant, eval_plant = _plant(cfg.tune_plant), _plant(cfg.eval_plant)
        tune_keys, eval_keys = _study_keys(cfg.seed, cfg.tune_seeds, cfg.eval_seeds)
        from ..training import TrainConfig

        tcfg = TrainConfig(epochs=cfg.epochs, seed=cfg.seed)
        free_ff = _model_free_ff(tcfg)

        # The searches' and the evaluation's programs depend on the shapes of collect's and train's results, not on
        # their values: off the CPU they compile while those stages run. On a CPU, XLA runs collect and train on
        # every core, and a compile beside them slowed them 2-3x (docs/performance.md): nothing compiles ahead.
        # The work that needs neither the logs nor the model starts in a background thread, beside them
        # (`_model_free_work`); each later stage takes its part when it needs it.
        trained = functools.cache(lambda model_dir: load_feedforward(out / model_dir))  # a resumed run reads the model once
        quiet = Stages(out, log=lambda _: None)
        ahead = [] if not compile_ahead else _ahead_calls(
            cfg, cell, out, quiet, tune_plant, eval_plant, tcfg, tune_keys, eval_keys, load_ff=trained)
        with CompileAhead(ahead) as compiling:
            if not (quiet.done("collect") and quiet.done("train")):  # work for it to go beside
                _model_free_work(background, cfg, cell, quiet, tune_plant, eval_plant, free_ff, tune_keys, eval_keys, compiling)
            # 1. collect
            if collected := stage("collect"):
                from .collect import CollectConfig, collect, failed_trials, plot_collected, write_collected

                ccfg = CollectConfig(n_trials=cfg.collect_trials, seed=cfg.seed, plant=cfg.tune_plant, cell=cfg.cell)
                logs = collect(ccfg, progress=progress)
                path = write_collected(out / "data", logs, ccfg)
                failed = failed_trials(logs, f" of cell {cell.name}")
                if failed:  # the stage is not finished: no model is trained on a failed simulation
                    raise SoftforceError(f"collect: {failed}; {path} keeps them to look at")
                writer.submit(plot_collected, out / "data", logs, path)  # data/tracking.png, data/hysteresis.png, drawn while train runs
                finish("collect", {"path": str(path.relative_to(out)), "samples": int(logs["z"].size),
                                   "contact_lost_fraction": float(logs["contact_lost"].mean())})
            data_path = out / stages.load("collect")["path"]

            # 2. train
            if stage("train"):
                from .train import run_train

                # A train folder left by a run stopped before its collect record reached the disk was trained on
                # the logs just replaced: start it afresh (otherwise it resumes).
                summary = run_train([data_path], out / "train", tcfg, progress=progress, draw=writer.submit,
                                    overwrite=True if collected else None,
                                    keep_worse=True)  # the study's model, whatever its quality: results.json reports it
                m = summary["metrics"]
                finish("train", {"test_mae": float(m["test_mae_mps"]), "test_max_abs_error": float(m["test_max_abs_error_mps"]),
                                 "model_dir": str(Path(summary["model_dir"]).resolve().relative_to(out.resolve()))})
        model_info = stages.load("train")
        ff = trained(model_info["model_dir"])

        # 3. tune the fixed-gain controllers: one batched call per controller, shape and search range. P and PI are
        # searched with `free_ff` (their feedforward weight is 0): the same bits as with the trained model.
        if stage("tune"):
            search = fixed_cases_fn(tune_plant, cell, False, True)
            if not background.has("tune"):
                compile_together(_tune_calls(cfg, cell, stages, tune_plant, ff, tune_keys))  # both searches; a no-op if compiled ahead
            best = _tune_fixed(search, FF_CONTROLLERS, cfg.n_candidates, ff, tune_keys, progress)
            free, free_s = background.get("tune") if background.has("tune") else (
                _tune_fixed(search, MODEL_FREE, cfg.n_candidates, free_ff, tune_keys, progress), 0.0)
            best |= free
            finish("tune", {f"{n}/{sh}": best[f"{n}/{sh}"] for n in FIXED_GAIN for sh in SHAPES}, free_s)
        gains = stages.load("tune")

        # 4. tune the actor-critic: one batched call per shape
        if stage("tune_ac"):
            best, best_s = background.get("tune_ac") if background.has("tune_ac") else (
                _tune_ac(cfg, cell, tune_plant, tune_keys, progress), 0.0)
            finish("tune_ac", best, best_s)
        ac_best = stages.load("tune_ac")

        # 5. evaluate on held-out seeds, old and new references, gains unchanged
        traces_path = out / "stages" / "traces.npz"
        if stage("evaluate", arrays="traces"):
            res, arrays = {}, {}
            fixed, ac, settings, programs = _evaluate_calls(cfg, cell, eval_plant, gains, ac_best, ff, eval_keys)
            if progress:
                log(f"[evaluate] {len(fixed)} fixed-gain and {len(ac)} actor-critic cases x {cfg.eval_seeds} seeds on {cfg.eval_plant}")
            if background.has("evaluate"):  # the multi-trial loop runs there, with these gains and settings
                del programs["trials"]
            compile_together(programs.values())  # on a CPU, here in parallel; elsewhere compiled ahead already (a no-op)
            run = {name: fn(*args) for name, (fn, args) in programs.items()}
            trials_s = 0.0
            if background.has("evaluate"):
                run["trials"], trials_s = background.get("evaluate")
            (f_scores, f_trace), (a_scores, a_trace, a_curve, trial, failed) = run["fixed"], run["trials"]
            cases = [(case, f_scores, f_trace, i) for i, case in enumerate(fixed)] + [(case, a_scores, a_trace, i) for i, case in enumerate(ac)]
            variants = {}
            for (name, shape, which), scores, trace, i in cases:
                entry = _entry(host_scores(scores, shape, i, i + 1), shape, cfg.eval_seeds)
                if name in settings:
                    entry["learning_curve_mse"] = [float(v) for v in np.asarray(a_curve[i]).mean(axis=0)]
                    variants.setdefault(name, {}).setdefault(shape, {})[which] = entry
                    if name != "faithful":
                        continue
                    name = "AC"
                res.setdefault(shape, {}).setdefault(which, {})[name] = entry
                tag = f"{name}|{shape}|{which}"
                for field, suffix in (("force_n", "force"), ("force_ref_n", "ref"), ("v_cmd_mps", "v"), ("stopped", "stopped"),
                                      ("contact", "contact")):
                    arrays[f"{tag}|{suffix}"] = np.asarray(getattr(trace, field))[i]
            res["ac_variants"] = {v: variant_entry(variants[v], departures) for v, departures in
                                  (("faithful", []), ("searched", ["learning rates and exploration searched over AC_RANGES"]))}
            # Fresh rollouts of the same PI on the same keys: the evaluation's PI row.
            trial_mean, fresh = np.asarray(trial).mean(axis=0), np.asarray(res["sinusoid"]["old"]["PI"]["mse_seeds"])
            spread = 2.0 * fresh.std() + 1e-3 * fresh.mean()
            res["protocol_check"] = {"PI": {
                "trial_mse": [float(v) for v in trial_mean], "fresh_mse": float(fresh.mean()), "fresh_mse_std": float(fresh.std()),
                "failed_trials": [int(v) for v in np.asarray(failed).sum(axis=0)],
                "within_spread": bool(np.all(np.abs(trial_mean - fresh.mean()) <= spread)),
                "rest_between_trials_s": cell.rest_between_trials_s}}
            atomic_write_npz(traces_path, arrays, compressed=True)
            finish("evaluate", res, trials_s)
        res = stages.load("evaluate")

        # 6. report
        from .._version import __version__

        results = {
            "sinusoid": {w: {c: res["sinusoid"][w][c] for c in CONTROLLERS} for w in WHICH},
            "step": {w: {c: res["step"][w][c] for c in CONTROLLERS} for w in WHICH},
            "protocol_check": res["protocol_check"],
            "ac_variants": res["ac_variants"],
            "cell": cell.to_dict(),
            "model": model_info,
            "plant": cfg.eval_plant,
            "tune_plant": cfg.tune_plant,
            "seeds": cfg.eval_seeds,
            "softforce_version": __version__,
            "gains": gains,
            "actor_critic": ac_best,
            "scale": cfg.scale,
            "timings_s": timings,
        }
        results["findings"] = findings(results)
        atomic_write_json(out / "results.json", results)
        atomic_write_text(out / "tables.md", tables_markdown(results))
        writer.submit(write_plots, out, results, stages.load_arrays("traces", required=True))  # drawn while the controllers are saved
        # Every tuned controller, ready for softforce.online.load_controller (docs/robot.md). The
        # actor-critic carries its tuned hyperparameters; its weights start at zero and learn online.
        from ..online import save_controller

        for shape in SHAPES:
            for name in FIXED_GAIN:
                g = gains[f"{name}/{shape}"]
                ctrl, params = make_controller(name, g["kp_mps_per_n"], g["ki_mps_per_ns"], ff)
                save_controller(out / "controllers" / f"{name.replace('+', '_')}_{shape}", ctrl, params,
                                meta={"tuned_on": f"{shape} (old)", "tune_plant": cfg.tune_plant, "cell": cell.name, "cost": g["cost"]})
            for variant, hyper in (("faithful", AC_FAITHFUL[shape]), ("searched", ac_best[shape])):
                ctrl, params = make_controller("AC", ac=hyper, shape=shape)
                save_controller(out / "controllers" / f"AC_{variant}_{shape}", ctrl, params,
                                meta={"variant": variant, "tuned_on": f"{shape} (old)", "tune_plant": cfg.tune_plant, "cell": cell.name,
                                      "train_episodes_before_evaluation": cfg.ac_train_trials})
    log(summary_text(results))
    log(f"total {time.time() - t_start:.1f} s this run; outputs in {out}/ (results.json, tables.md, *.png, controllers/)")
    return results


def _evaluate_calls(cfg, cell, plant, gains, ac_best, ff, keys):
    """The evaluation's cases and its two programs with their arguments: ``(fixed, ac, settings, programs)``.

    `gains` and `ac_best` are the tune stages' results; placeholders of the same structure give the
    same programs (`_ahead_calls`).
    """
    fixed = [(n, sh, w) for n in FIXED_GAIN for sh in SHAPES for w in WHICH]
    jobs = [(n, [gains[f"{n}/{sh}"]["kp_mps_per_n"]], [gains[f"{n}/{sh}"]["ki_mps_per_ns"]], _reference(sh, w))
            for n, sh, w in fixed]
    settings, ac = _ac_cases(ac_best)
    programs = {  # two independent programs: compiled at once, then run; the second's one time loop serves the
        # actor-critic's episodes and the protocol check's trials (`ac_and_check_fn`)
        "fixed": (fixed_cases_fn(plant, cell, True), (*fixed_case_arrays(jobs), ff, keys)),
        "trials": _trials_call(cfg, cell, plant, gains["PI/sinusoid"], ac_best, keys),
    }
    return fixed, ac, settings, programs


def _ac_cases(ac_best):
    """The evaluation's actor-critic settings by variant and its cases ``(variant, shape, which)``: the AC row is the
    literal Algorithm 1 (faithful); the searched hyperparameters `ac_best` are a variant."""
    settings = {"faithful": AC_FAITHFUL, "searched": ac_best}
    return settings, [(v, sh, w) for v in settings for sh in SHAPES for w in WHICH]


def _trials_call(cfg, cell, plant, pi, ac_best, keys) -> tuple:
    """The evaluation's multi-trial program and its arguments: the actor-critic's cases (`_ac_cases`, in their
    order) and the protocol check of the tuned PI `pi` (its ``gains["PI/sinusoid"]``)."""
    settings, ac = _ac_cases(ac_best)
    c_ac = jax.tree_util.tree_map(
        lambda *a: jnp.concatenate(a),
        *[ac_candidate_arrays(sh, {k: np.asarray([x]) for k, x in settings[v][sh].items() if k in AC_RANGES}) for v, sh, _ in ac])
    return (ac_and_check_fn(plant, cell, cfg.ac_train_trials, cfg.protocol_trials, True),
            (c_ac, stack_refs([_reference(sh, "old") for _, sh, _ in ac]), stack_refs([_reference(sh, w) for _, sh, w in ac]),
             keys, jnp.asarray(pi["kp_mps_per_n"]), jnp.asarray(pi["ki_mps_per_ns"]), _reference("sinusoid", "old")))


MODEL_FREE = tuple(n for n in FIXED_GAIN if n not in FF_CONTROLLERS)
"""The fixed-gain controllers without the feedforward (P, PI): their searches need no model."""


def _model_free_ff(tcfg):
    """The feedforward that P's and PI's searches (feedforward weight 0) run with: an untrained network of `tcfg`'s
    widths whose output is exactly 0 m/s (zero weights, unit scales) and `tcfg`'s filter.

    With weight 0 the trained model added ``0 * v_ff`` to the command, as this one does, so the searches give the
    trained model's bits; a model is not needed to run them. Its shapes are the trained model's: one program.
    """
    from .. import signal
    from ..model import NeuralParams

    neural = NeuralParams.template(tcfg.hidden)
    one = lambda a: jax.device_put(np.ones(a.shape, np.float32))  # noqa: E731
    neural = dataclasses.replace(neural, x_scale=one(neural.x_scale), y_scale=one(neural.y_scale))
    return {"neural": neural, "filter": signal.butterworth_coeffs(tcfg.cutoff_hz, CONTROL_RATE_HZ, tcfg.filter_order)}


def _searches(jobs, desc, progress, stop):
    """`jobs` with a tqdm bar if `progress`; none after `stop` (an `threading.Event`, or None) is set."""
    from tqdm import tqdm

    for job in (tqdm(jobs, desc=desc, unit="search") if progress else jobs):
        if stop is not None and stop.is_set():
            return
        yield job


def _tune_fixed(search, names, n_candidates, ff, keys, progress=False, stop=None) -> dict:
    """The best gains of controllers `names` for every shape (`_tune_gains`), keyed ``"name/shape"``."""
    jobs = [(n, sh) for n in names for sh in SHAPES]
    return {f"{n}/{sh}": _tune_gains(search, n, sh, n_candidates, ff, keys) for n, sh in _searches(jobs, "tune", progress, stop)}


def _tune_ac(cfg, cell, plant, keys, progress=False, stop=None) -> dict:
    """The actor-critic's random search, one batched call per shape: the best candidate's settings and cost."""
    best = {}
    search = ac_cases_fn(plant, cell, cfg.ac_train_trials, False, True)
    for shape in _searches(SHAPES, "tune AC", progress, stop):
        c = ac_candidates(cfg.n_candidates, cfg.seed + (0 if shape == "sinusoid" else 1))
        scores, _, _ = search(*_ac_search_args(shape, c, keys))
        costs = cost(host_scores(scores, shape, 0, cfg.n_candidates))
        i = int(np.argmin(costs))
        best[shape] = {k: float(v[i]) for k, v in c.items()} | {"cost": float(costs[i]), "candidates": int(len(costs))}
    return best


class _Background:
    """Parts of a run's work, run one after the other in one thread while the caller goes on; `get` waits for one.

    A context manager: leaving the block waits for the parts; an exception leaving it sets `stop` (which the
    parts read between their searches), drops the parts not begun and waits for the one under way (XLA cannot
    stop a program midway).

    Examples:
      >>> with _Background() as bg:
      ...     bg.submit("double", lambda: 2 * 21)
      ...     result, seconds = bg.get("double")
      >>> result, bg.has("double"), bg.has("other")
      (42, True, False)
    """

    def __init__(self):
        self.stop = threading.Event()
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="softforce-background")
        self._parts = {}

    def submit(self, name: str, fn) -> None:
        """Queue part `name`: ``fn()``, its arrays waited for, and its seconds."""
        def timed():
            t = time.time()
            return jax.block_until_ready(fn()), time.time() - t

        self._parts[name] = self._pool.submit(timed)

    def has(self, name: str) -> bool:
        """Whether part `name` was queued."""
        return name in self._parts

    def get(self, name: str):
        """``(result, seconds)`` of part `name`, once it is done (its exception, if it raised one)."""
        return self._parts[name].result()

    def __enter__(self) -> "_Background":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.stop.set()
        self._pool.shutdown(wait=True, cancel_futures=exc_type is not None)


def _model_free_work(background, cfg, cell, stages, tune_plant, eval_plant, free_ff, tune_keys, eval_keys, compiling):
    """Queue in `background` what reproduce computes without the logs or the model, for the stages not done in
    `stages`: P's and PI's searches (``"tune"``), the actor-critic's (``"tune_ac"``) and the evaluation's
    multi-trial loop (``"evaluate"``: the actor-critic's episodes and the protocol check, which read the tuned
    PI and actor-critic).

    They run while collect and train run (on the host CPU where there is a GPU), and on while the stages after
    them run: the same calls as the stages make, so the same bits. Each program is waited for in `compiling` (a
    `CompileAhead`) rather than compiled twice; none runs once `compiling` is cancelled (the run failed).
    """
    stop = background.stop

    def search(name, program, fn):
        def part():
            compiling.wait_for(program)
            return None if compiling.cancelled else fn()
        background.submit(name, part)

    if not stages.done("tune"):
        fixed = fixed_cases_fn(tune_plant, cell, False, True)
        search("tune", fixed, lambda: _tune_fixed(fixed, MODEL_FREE, cfg.n_candidates, free_ff, tune_keys, stop=stop))
    if not stages.done("tune_ac"):
        search("tune_ac", ac_cases_fn(tune_plant, cell, cfg.ac_train_trials, False, True),
               lambda: _tune_ac(cfg, cell, tune_plant, tune_keys, stop=stop))
    if not stages.done("evaluate", arrays="traces"):
        def trials():  # after the parts above in this one thread: theirs are done
            pi = (background.get("tune")[0] if background.has("tune") else stages.load("tune"))["PI/sinusoid"]
            ac_best = background.get("tune_ac")[0] if background.has("tune_ac") else stages.load("tune_ac")
            fn, args = _trials_call(cfg, cell, eval_plant, pi, ac_best, eval_keys)
            compiling.wait_for(fn)
            return None if compiling.cancelled else fn(*args)
        background.submit("evaluate", trials)


COMPILE_AHEAD_ENV = "SOFTFORCE_COMPILE_AHEAD"
"""``1``: reproduce compiles its later stages' programs while collect and train run, on any backend; ``0``: never;
unset (or ``auto``): off the CPU only."""


def _compile_ahead() -> bool:
    """Whether this process compiles the later stages' programs while collect and train run (`COMPILE_AHEAD_ENV`).

    Examples:
      >>> os.environ[COMPILE_AHEAD_ENV] = "yes please"
      >>> _compile_ahead()
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: SOFTFORCE_COMPILE_AHEAD='yes please' is not allowed; use 1 (compile ahead), 0 (never) or auto (off the CPU only, the default)
      >>> os.environ[COMPILE_AHEAD_ENV] = "1"
      >>> _compile_ahead()
      True
      >>> del os.environ[COMPILE_AHEAD_ENV]
    """
    value = os.environ.get(COMPILE_AHEAD_ENV, "").strip()
    if value.lower() in ("", "auto"):
        return jax.default_backend() != "cpu"
    if value.lower() in ("1", "true", "yes", "on"):
        return True
    if value.lower() in ("0", "false", "no", "off"):
        return False
    raise UsageError(f"{COMPILE_AHEAD_ENV}={value!r} is not allowed; use 1 (compile ahead), 0 (never) or auto "
                     "(off the CPU only, the default)")


def _tune_calls(cfg, cell, stages, plant, ff, keys) -> list:
    """The first calls of the fixed-gain and the actor-critic searches whose stages are not done yet."""
    calls = []
    if not stages.done("tune"):
        first = FIXED_GAIN[0], SHAPES[0]
        calls.append((fixed_cases_fn(plant, cell, False, True),
                      _search_args(*first, gain_candidates(first[0], cfg.n_candidates, KP_RANGE, KI_RANGE), ff, keys)))
    if not stages.done("tune_ac"):
        calls.append((ac_cases_fn(plant, cell, cfg.ac_train_trials, False, True),
                      _ac_search_args(SHAPES[0], ac_candidates(cfg.n_candidates, cfg.seed), keys)))
    return calls


def _ahead_calls(cfg, cell, out, stages, tune_plant, eval_plant, tcfg, tune_keys, eval_keys, load_ff=None) -> list:
    """The calls of the stages not yet done that can compile before collect and train finish (`CompileAhead`).

    `stages` is quiet: the stages themselves report a damaged file. `load_ff(model_dir)` reads a trained
    model (`load_feedforward` of ``out / model_dir`` by default; reproduce passes its own, which reads it
    once). Where a stage's input is not there yet, a placeholder of its structure stands in: an untrained
    network of `tcfg`'s widths with its filter, and gains and actor-critic settings of the tune stages'
    structure (tests/test_study.py checks that they give the real calls' programs).
    """
    if stages.done("train"):
        ff = (load_ff or (lambda model_dir: load_feedforward(out / model_dir)))(stages.load("train")["model_dir"])
    else:
        ff = _model_free_ff(tcfg)
    calls = _tune_calls(cfg, cell, stages, tune_plant, ff, tune_keys)
    if not stages.done("evaluate", arrays="traces"):
        gains = stages.load("tune") if stages.done("tune") else {
            f"{n}/{sh}": {"kp_mps_per_n": 1.0, "ki_mps_per_ns": 1.0} for n in FIXED_GAIN for sh in SHAPES}
        ac_best = stages.load("tune_ac") if stages.done("tune_ac") else {
            sh: {k: float(v) for k, v in AC_FAITHFUL[sh].items()} for sh in SHAPES}
        calls += list(_evaluate_calls(cfg, cell, eval_plant, gains, ac_best, ff, eval_keys)[3].values())
    return calls


MAX_WIDENINGS = 2
"""How many times a gain search whose best candidate lies on an edge of its range is widened and run again."""


def _tune_gains(search, name, shape, n_candidates, ff, keys) -> dict:
    """The best gains of one controller and shape; the range is widened while the best lies on an edge."""
    kp_range, ki_range, notes, total = KP_RANGE, KI_RANGE, [], 0
    for attempt in range(MAX_WIDENINGS + 1):
        c = gain_candidates(name, n_candidates, kp_range, ki_range)
        scores, _ = search(*_search_args(name, shape, c, ff, keys))
        costs = cost(host_scores(scores, shape, 0, len(c["kp"])))
        total += len(costs)
        i = int(np.argmin(costs))
        kp_i, ki_i = float(c["kp"][i]), float(c["ki"][i])
        new_kp = widen(*kp_range, kp_i)
        new_ki = widen(*ki_range, ki_i) if name in ("PI", "PI+FF") else None
        edge = [g for g, w in (("kp", new_kp), ("ki", new_ki)) if w is not None]
        if not edge or attempt == MAX_WIDENINGS:
            break
        notes.append(f"{'/'.join(edge)} on the edge of kp {kp_range[0]:.3g}..{kp_range[1]:.3g}, ki {ki_range[0]:.3g}..{ki_range[1]:.3g}: widened")
        kp_range, ki_range = new_kp or kp_range, new_ki or ki_range
    note = "; ".join(notes)
    if edge:
        note = (note + "; " if note else "") + f"still on the edge ({'/'.join(edge)}) after {MAX_WIDENINGS} widenings"
    return {"kp_mps_per_n": kp_i, "ki_mps_per_ns": ki_i, "cost": float(costs[i]), "candidates": int(total),
            "kp_range": list(kp_range), "ki_range": list(ki_range), "at_edge": bool(edge), "range_note": note}


def _search_args(name, shape, candidates, ff, keys) -> tuple:
    """The arguments of a fixed-gain search's call (`fixed_cases_fn` with ``shared``) for `candidates`."""
    kp, ki, ffw, _ = fixed_case_arrays([(name, candidates["kp"], candidates["ki"], None)])
    return kp, ki, ffw[0], _reference(shape, "old"), ff, keys


def _ac_search_args(shape, candidates, keys) -> tuple:
    """The arguments of an actor-critic search's call (`ac_cases_fn` with ``shared``): trained and scored on the old reference."""
    ref = _reference(shape, "old")
    return ac_candidate_arrays(shape, candidates), ref, ref, keys


def _entry(sc, shape, n_seeds) -> dict:
    """The results entry of one case from its host scores (one row: arrays (1, S, ...))."""
    sc = {k: v[0] for k, v in sc.items()}
    entry = {"mse": float(sc["mse"].mean()), "mse_std": float(sc["mse"].std()), "mse_seeds": [float(v) for v in sc["mse"]],
             "contact_losses": int(sc["contact_losses"].sum()), "failed_trials": int(sc["failed"].sum()), "seeds": int(n_seeds)}
    if shape == "step":
        ts = sc["transition_samples"]
        entry |= {"transition_samples": [int(v) for v in np.round(ts.mean(axis=0))],
                  "transition_samples_std": [float(v) for v in ts.std(axis=0)],
                  "transition_mean": float(sc["transition_mean"].mean()),
                  "transition_mean_std": float(sc["transition_mean"].std()),
                  "transition_mean_seeds": [float(v) for v in sc["transition_mean"]],
                  "steady_state_mse": float(np.nanmean(sc["steady_state_mse"])),
                  "steady_state_mse_std": float(np.nanstd(sc["steady_state_mse"]))}
    return entry


@functools.lru_cache(maxsize=None)
def _plant(name: str):
    """One plant object per name in a process: the compiled programs are cached per plant object."""
    return make_plant(name)


def _reference(shape: str, which: str):
    return tr.study_force_reference(shape, which)


# ---------------------------------------------------------------------------------------------
# Command line


def add_arguments(p) -> None:
    """The ``softforce reproduce`` options: ``--out``, and one per `ReproduceConfig` field (`add_config_arguments`).

    ``--scale`` picks the preset (`SCALES`) the other fields default to.

    Args:
      p: the parser to add them to.

    Examples:
      >>> import argparse
      >>> parser = argparse.ArgumentParser()
      >>> add_arguments(parser)
      >>> args = parser.parse_args(["--out", "study", "--scale", "tiny"])
      >>> args.scale, hasattr(args, "eval_seeds")  # not given: the preset's
      ('tiny', False)
    """
    p.add_argument("--out", required=True, metavar="DIR",
                   help="output folder (results.json, tables.md, *.png, controllers/, data/, train/, stages/, cell.json, config.json, manifest.json); "
                        "a rerun into it resumes finished stages")
    add_config_arguments(p, ReproduceConfig, aliases={"n_candidates": ["--candidates"]}, presets=("scale", SCALES))


CONFIG_CLASS = ReproduceConfig


def config_from_args(args) -> ReproduceConfig:
    """The preset ``--scale`` with the fields set on the command line or in ``--config``.

    Args:
      args: the `argparse.Namespace` of a parser set up by `add_arguments`.

    Examples:
      >>> import argparse
      >>> parser = argparse.ArgumentParser()
      >>> add_arguments(parser)
      >>> cfg = config_from_args(parser.parse_args(["--out", "study", "--scale", "tiny", "--eval-seeds", "3"]))
      >>> cfg.scale, cfg.eval_seeds, cfg.epochs  # epochs: the tiny preset's
      ('tiny', 3, 3)
    """
    return from_args(ReproduceConfig, args, base=SCALES[getattr(args, "scale", ReproduceConfig.scale)])


def main(args) -> int:
    """Run ``softforce reproduce`` into ``args.out`` under its output lock.

    Args:
      args: the `argparse.Namespace` of a parser set up by `add_arguments`.

    Returns:
      The exit status, 0.
    """
    cfg = config_from_args(args)
    with OutputLock(args.out):
        reproduce(args.out, cfg)
    return 0
