"""The actor-critic question: the study's Algorithm 1 taken literally, and the smallest departures from it.

``softforce ac-variants --from RUN --out DIR`` takes a finished ``softforce reproduce`` folder (its
cell, its tuned PI and PI+FF gains, its neural model) and runs, on that cell:

* ``faithful``: Algorithm 1 with Table 4.1's settings (`softforce.jobs.study.AC_FAITHFUL`;
  exploration read as a standard deviation);
* named variants (`VARIANTS`), each a documented departure, their learning rates and exploration
  searched with the same budget as the fixed gains (``n_candidates`` random candidates over
  `softforce.jobs.study.AC_RANGES`, each trained ``train_episodes`` episodes and scored on one
  more), then evaluated on ``eval_seeds`` held-out seeds on the old and new sinusoid and step,
  and a learning curve over ``curve_episodes`` episodes.

Every episode follows the study's protocol (`softforce.rollout.rollout_trials`). The verdict per
variant, ``competitive``, asks the issue's question: within 2x of PI+FF's old-sinusoid MSE, faster
old-step transitions than PI (a one-sided paired t-test over the seeds at alpha 0.05, so a difference
inside the noise does not count), and no failed episode, after ``train_episodes`` episodes.

Outputs: ``results.json`` (``"ac_variants"``, ``"competitive"``, ``"references"``, ``"cell"``),
``variants.md``, ``learning_curves.png``, ``config.json``, ``manifest.json``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import trajectories as tr
from .._io import OutputLock, atomic_write_json, atomic_write_text, write_manifest
from ..config import add_config_arguments, check_fields, from_args, to_dict
from ..control import ActorCriticController
from ..errors import UsageError, check_range
from ..plants import make_plant
from ..plots import new_figure, save_figure
from .evaluate import ac_candidate_arrays, ac_cases_fn, cost, fixed_case_arrays, fixed_cases_fn, host_scores, stack_refs
from .findings import ALPHA, COMPETITIVE_RATIO, p_less
from .runner import Stages, check_run_folder
from .study import AC_FAITHFUL, AC_RANGES, SHAPES, WHICH, ac_candidates, load_feedforward

__all__ = ["VARIANTS", "ACVariantsConfig", "run_variants", "add_arguments", "config_from_args", "main"]

VARIANTS = {
    "faithful": {"departures": [], "search": False},
    "searched": {"departures": ["learning rates and exploration searched"], "search": True},
    "actor_trace": {"departures": ["learning rates and exploration searched", "an eligibility trace on the actor"],
                    "search": True, "controller": {"actor_trace": True}},
    "delay_credit": {"departures": ["learning rates and exploration searched",
                                    "the TD error paired with the exploration latency_steps + 1 samples earlier (where the force responds, experiments/ac_credit.py)"],
                     "search": True, "controller": {"credit_delay": "latency"}},
    "td_normalised": {"departures": ["learning rates and exploration searched", "the actor's TD error divided by its running RMS"],
                      "search": True, "controller": {"normalize_td": True}},
    "filtered_force": {"departures": ["learning rates and exploration searched", "the force low-passed (tau 40 ms) before the state"],
                       "search": True, "controller": {"force_filter_tau_s": 0.04}},
    "warm_pi": {"departures": ["learning rates and exploration searched", "the actor warm-started from the tuned PI"],
                "search": True, "warm": True},
    "warm_pi_delay_normalised": {"departures": ["learning rates and exploration searched", "the actor warm-started from the tuned PI",
                                                "the TD error paired with the exploration latency_steps + 1 samples earlier (where the force responds, experiments/ac_credit.py)",
                                                "the actor's TD error divided by its running RMS"],
                                 "search": True, "warm": True, "controller": {"credit_delay": "latency", "normalize_td": True}},
}
"""The named variants: their departures from Algorithm 1 and how they are built."""


@dataclasses.dataclass(frozen=True)
class ACVariantsConfig:
    """Settings of ``softforce ac-variants``.

    Attributes:
      variants: the variants to run (names of `VARIANTS`), comma-separated on the command line.
      n_candidates: random-search candidates per variant and shape (the fixed gains' budget).
      tune_seeds: seeds each candidate is scored on.
      eval_seeds: held-out seeds of the evaluation (>= 2; 16 or more for the docs' table).
      train_episodes: episodes each candidate and each evaluated variant trains before the scored one (2 in the study).
      curve_episodes: episodes of the learning curve (old sinusoid).
      seed: master seed.
    """

    variants: tuple[str, ...] = tuple(VARIANTS)
    n_candidates: int = 64
    tune_seeds: int = 2
    eval_seeds: int = 16
    train_episodes: int = 2
    curve_episodes: int = 10
    seed: int = 0

    def __post_init__(self):
        check_fields(self)
        for v in self.variants:
            if v not in VARIANTS:
                raise UsageError(f"unknown actor-critic variant {v!r}; allowed: {', '.join(VARIANTS)}")
        if not self.variants:
            raise UsageError(f"ACVariantsConfig.variants needs at least one of {', '.join(VARIANTS)}")
        check_range("ACVariantsConfig.n_candidates", self.n_candidates, 1, 2**20)
        check_range("ACVariantsConfig.tune_seeds", self.tune_seeds, 1, 4096)
        check_range("ACVariantsConfig.eval_seeds", self.eval_seeds, 2, 4096)
        check_range("ACVariantsConfig.train_episodes", self.train_episodes, 1, 100)
        check_range("ACVariantsConfig.curve_episodes", self.curve_episodes, 2, 1000)
        check_range("ACVariantsConfig.seed", self.seed, 0, 2**32 - 2)


def _controller(spec, cell) -> ActorCriticController:
    opts = dict(spec.get("controller", {}))
    if opts.get("credit_delay") == "latency":  # the force responds latency + 1 samples later (experiments/ac_credit.py)
        opts["credit_delay"] = int(cell.latency_steps) + 1
    return ActorCriticController(**opts)


def _read_run(run_dir: Path) -> dict:
    path = run_dir / "results.json"
    try:
        r = json.loads(path.read_text(encoding="utf-8"))
        return {"gains": r["gains"], "model_dir": r["model"]["model_dir"], "cell": r["cell"], "plant": r["tune_plant"]}
    except FileNotFoundError:
        raise UsageError(f"--from {run_dir}: no results.json; give a finished `softforce reproduce` folder") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UsageError(f"--from {run_dir}: results.json is not a softforce reproduce result of this version ({e})") from None


def run_variants(run_dir, out_dir, cfg: ACVariantsConfig = ACVariantsConfig(), *, log=print) -> dict:
    """Run the actor-critic variants on the cell of a reproduce run; returns (and writes) the results.

    Args:
      run_dir: a finished ``softforce reproduce`` folder.
      out_dir: the output folder (a rerun with the same settings resumes finished variants).
      cfg: the `ACVariantsConfig`.
      log: where the one-line messages go.
    """
    run_dir, out = Path(run_dir), Path(out_dir)
    run = _read_run(run_dir)
    from ..cells import Cell

    cell = Cell.from_dict(run["cell"], where=f"{run_dir}/results.json cell")
    ff = load_feedforward(run_dir / run["model_dir"])
    documents = {"config": to_dict(cfg) | {"from": str(run_dir.resolve())}}
    out.mkdir(parents=True, exist_ok=True)
    check_run_folder(out, {"config.json": documents["config"]}, what="an ac-variants run")
    write_manifest(out, documents["config"], seed=cfg.seed)
    stages = Stages(out, log=log)
    plant = make_plant(run["plant"])
    k_tune, k_eval = jax.random.split(jax.random.key(cfg.seed))
    tune_keys, eval_keys = jax.random.split(k_tune, cfg.tune_seeds), jax.random.split(k_eval, cfg.eval_seeds)
    refs = {(s, w): tr.study_force_reference(s, w) for s in SHAPES for w in WHICH}
    t0 = time.time()

    if not stages.done("references"):  # PI+FF and PI on the same held-out seeds: what "competitive" compares with
        jobs = [(n, [run["gains"][f"{n}/{s}"]["kp_mps_per_n"]], [run["gains"][f"{n}/{s}"]["ki_mps_per_ns"]], refs[(s, "old")])
                for n in ("PI", "PI+FF") for s in SHAPES]
        scores, _ = fixed_cases_fn(plant, cell, False)(*fixed_case_arrays(jobs), ff, eval_keys)
        ref = {}
        for i, (n, s) in enumerate((n, s) for n in ("PI", "PI+FF") for s in SHAPES):
            sc = host_scores(scores, s, i, i + 1)
            ref[f"{n}/{s}"] = {"mse": float(sc["mse"].mean()), "failed": int(sc["failed"].sum())}
            if s == "step":
                ref[f"{n}/{s}"]["transition_mean"] = float(sc["transition_mean"].mean())
                ref[f"{n}/{s}"]["transition_mean_seeds"] = [float(v) for v in sc["transition_mean"][0]]
        stages.save("references", ref)
    references = stages.load("references")

    results = {}
    for name in cfg.variants:
        if stages.done(f"variant_{name}"):
            results[name] = stages.load(f"variant_{name}")
            continue
        spec = VARIANTS[name]
        ctrl = _controller(spec, cell)
        # The warm start of each shape is the PI tuned for that shape.
        warm = {s: ctrl.pi_actor_weights(run["gains"][f"PI/{s}"]["kp_mps_per_n"], run["gains"][f"PI/{s}"]["ki_mps_per_ns"])
                for s in SHAPES} if spec.get("warm") else None
        log(f"[{name}] search and evaluation ...")
        hyper = {}
        for s in SHAPES:
            if spec["search"]:
                c = ac_candidates(cfg.n_candidates, cfg.seed + (0 if s == "sinusoid" else 1))
                if warm is not None:
                    c["actor_w"] = np.broadcast_to(warm[s], (cfg.n_candidates, warm[s].size))
                sc, _, _ = ac_cases_fn(plant, cell, cfg.train_episodes, False, True, ctrl)(
                    ac_candidate_arrays(s, c), refs[(s, "old")], refs[(s, "old")], tune_keys)
                costs = cost(host_scores(sc, s, 0, cfg.n_candidates))
                i = int(np.argmin(costs))
                hyper[s] = {k: float(v[i]) for k, v in c.items() if k in AC_RANGES}
            else:
                hyper[s] = dict(AC_FAITHFUL[s])
        cases = [(s, w) for s in SHAPES for w in WHICH]

        def arrays(shape_list):
            out_c = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *[
                ac_candidate_arrays(s, {k: np.asarray([v]) for k, v in hyper[s].items()}
                                    | ({"actor_w": warm[s][None]} if warm is not None else {})) for s in shape_list])
            return out_c

        sc, _, _ = ac_cases_fn(plant, cell, cfg.train_episodes, False, False, ctrl)(
            arrays([s for s, _ in cases]), stack_refs([refs[(s, "old")] for s, _ in cases]), stack_refs([refs[c] for c in cases]), eval_keys)
        entry = {"departures": spec["departures"], "hyperparameters": hyper, "sinusoid": {}, "step": {}}
        for i, (s, w) in enumerate(cases):
            h = host_scores(sc, s, i, i + 1)
            fail = float(h["failed"].mean())
            if s == "sinusoid":
                entry["sinusoid"][w] = {"mse": float(h["mse"].mean()), "mse_std": float(h["mse"].std()), "fail_fraction": fail}
            else:
                entry["step"][w] = {"transition_mean": float(h["transition_mean"].mean()), "fail_fraction": fail,
                                    "mse": float(h["mse"].mean()), "transition_mean_seeds": [float(v) for v in h["transition_mean"][0]]}
        _, _, curve = ac_cases_fn(plant, cell, cfg.curve_episodes - 1, False, False, ctrl)(
            arrays(["sinusoid"]), stack_refs([refs[("sinusoid", "old")]]), stack_refs([refs[("sinusoid", "old")]]), eval_keys)
        entry["learning_curve_mse"] = [float(v) for v in np.asarray(curve[0]).mean(axis=0)]
        entry["competitive"] = _competitive(entry, references)
        stages.save(f"variant_{name}", entry)
        results[name] = entry
        log(f"[{name}] sinusoid old MSE {entry['sinusoid']['old']['mse']:.4g} N^2, step old transition "
            f"{entry['step']['old']['transition_mean']:.1f} samples, competitive: {entry['competitive']['verdict']}")

    doc = {"cell": cell.to_dict(), "references": references, "ac_variants": results,
           "competitive": {n: v["competitive"] for n, v in results.items()}, "seeds": cfg.eval_seeds,
           "train_episodes": cfg.train_episodes, "wall_s": time.time() - t0}
    atomic_write_json(out / "results.json", doc)
    atomic_write_text(out / "variants.md", variants_markdown(doc))
    _plot_curves(out / "learning_curves.png", doc)
    return doc


def _competitive(entry, references) -> dict:
    sin, step = entry["sinusoid"]["old"], entry["step"]["old"]
    ratio = sin["mse"] / max(references["PI+FF/sinusoid"]["mse"], 1e-12)
    # Faster than PI beyond the seeds' noise (one-sided paired t-test, the same seeds).
    p = p_less(step["transition_mean_seeds"], references["PI/step"]["transition_mean_seeds"])
    faster = p < ALPHA
    failed = max(sin["fail_fraction"], step["fail_fraction"], entry["sinusoid"]["new"]["fail_fraction"], entry["step"]["new"]["fail_fraction"])
    ok = ratio <= COMPETITIVE_RATIO and faster and failed == 0
    return {"verdict": "competitive" if ok else "not competitive", "mse_over_pi_ff": ratio,
            "faster_steps_than_pi": bool(faster), "faster_steps_p": p, "fail_fraction": failed}


def variants_markdown(doc) -> str:
    """The variants' table (markdown)."""
    ref = doc["references"]
    lines = [f"# Actor-critic variants on the {doc['cell']['name']} cell", "",
             f"{doc['seeds']} held-out seeds; {doc['train_episodes']} training episodes before the scored one. "
             f"References on the same seeds: PI+FF old-sinusoid MSE {ref['PI+FF/sinusoid']['mse']:.4g} N^2, "
             f"PI old-step transition {ref['PI/step']['transition_mean']:.1f} samples.", "",
             "| variant | departures | sin old MSE (N^2) | sin new MSE (N^2) | fail (sin old/new) | step old tr. | step new tr. | fail (step old/new) | x PI+FF | competitive |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, v in doc["ac_variants"].items():
        s, t, c = v["sinusoid"], v["step"], v["competitive"]
        lines.append(f"| {name} | {'; '.join(v['departures']) or 'none (Algorithm 1)'} | {s['old']['mse']:.4g} +- {s['old']['mse_std']:.2g} | "
                     f"{s['new']['mse']:.4g} | {s['old']['fail_fraction']:.0%}/{s['new']['fail_fraction']:.0%} | {t['old']['transition_mean']:.1f} | "
                     f"{t['new']['transition_mean']:.1f} | {t['old']['fail_fraction']:.0%}/{t['new']['fail_fraction']:.0%} | "
                     f"{c['mse_over_pi_ff']:.3g} | {c['verdict']} |")
    lines += ["", "Learning curves (old sinusoid, MSE per episode, N^2):", ""]
    for name, v in doc["ac_variants"].items():
        lines.append(f"- {name}: " + ", ".join(f"{x:.3g}" for x in v["learning_curve_mse"]))
    return "\n".join(lines) + "\n"


def _plot_curves(path, doc) -> None:
    fig, ax = new_figure(figsize=(8, 4))
    for name, v in doc["ac_variants"].items():
        ax.plot(np.arange(1, len(v["learning_curve_mse"]) + 1), v["learning_curve_mse"], marker="o", label=name)
    ax.axhline(doc["references"]["PI+FF/sinusoid"]["mse"], color="k", ls="--", label="PI+FF (tuned)")
    ax.set_yscale("log")
    ax.set_xlabel("episode")
    ax.set_ylabel("old-sinusoid MSE (N^2)")
    ax.set_title(f"Actor-critic learning curves, {doc['cell']['name']} cell")
    ax.legend(fontsize=7)
    save_figure(fig, path)


def add_arguments(p) -> None:
    """The ``softforce ac-variants`` options: ``--from``, ``--out`` and one per `ACVariantsConfig` field."""
    p.add_argument("--from", dest="from_run", required=True, metavar="RUN", help="a finished `softforce reproduce` folder (its cell, gains, model)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (results.json, variants.md, learning_curves.png)")
    add_config_arguments(p, ACVariantsConfig)


CONFIG_CLASS = ACVariantsConfig


def config_from_args(args) -> ACVariantsConfig:
    """The `ACVariantsConfig` of the parsed arguments."""
    return from_args(ACVariantsConfig, args)


def main(args) -> int:
    """Run ``softforce ac-variants`` under the output folder's lock; exit status 0."""
    cfg = config_from_args(args)
    with OutputLock(args.out):
        run_variants(args.from_run, args.out, cfg)
    return 0
