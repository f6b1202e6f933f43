"""``softforce train``: fit the neural sponge model to logs, in resumable jitted chunks.

``run_train(data_paths, out_dir, config)`` reads and validates the logs, builds the
dataset (per-trial zero-phase filtering, random split, scalers on the training
split), trains `softforce.model.SpongeMLP` (`softforce.training`) in jitted chunks of
``config.chunk_epochs`` epochs driven from a short Python loop (a tqdm bar shows
progress; after each chunk the training state is saved atomically, so a killed run
started again with the same data and settings resumes from the last finished chunk
and ends bitwise-identical to an uninterrupted one), then writes into ``out_dir``:

* ``model/`` -- the checkpoint (`softforce.model.save_model`; `load_model` reads it);
* ``history.csv`` -- epoch, train_loss, val_loss, train_mae_mps, val_mae_mps;
* ``metrics.json`` -- test MAE and max abs error (m/s), per-split metrics, sample counts;
* ``inputs_filtered.png``, ``features_scaled.png``, ``loss.png``, ``predictions.png``;
* ``config.json`` -- the `TrainConfig` (``softforce train --config`` reads it back);
* ``manifest.json`` -- configuration, seed, versions, command line;
* ``train_state.ckpt`` -- the resumable training state (`softforce.checkpoint`).

Every file is written atomically and the folder is locked (`softforce._io.OutputLock`).
The same data, configuration and seed give bitwise-identical results on a CPU.

The folder holds one run (`softforce.jobs.runner.check_run_folder`): the same logs and
settings resume it, more epochs continue a finished run; other logs or settings, fewer
epochs, or another command's folder are refused unless ``--overwrite``.

The model is judged against the persistence baseline, the previous sample's velocity
repeated (``naive_previous_velocity_test_mae_mps`` in ``metrics.json``): a model whose test
MAE is not finite or exceeds `DIVERGED_FACTOR` times the baseline's has diverged or not
learnt; its metrics, history and plots are written, its model is not, and the run fails
(exit 1) unless ``keep_worse`` (``--keep-worse``). A model between the baseline and that
factor is kept with a warning.

Command line (mounted by `softforce.cli` as ``softforce train``)::

    softforce train --data run1.csv run2.csv --out runs/sponge [--epochs 300] [--batch-size 128]
                    [--seed 0] [--sample-rate 125] [--units mm] [--force-sign -1] [--z-sign -1]
                    [--config train.toml] [--fresh] [--keep-worse] [--overwrite] [--no-progress] [--no-plots]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import hashlib
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import numpy as np

from .. import _io, checkpoint
from ..config import add_config_arguments, from_args, to_dict
from ..dataset import Dataset, Scaler, make_dataset
from ..errors import SoftforceError, UsageError
from ..logs import LogConventions, read_log
from ..model import SpongeModel, predict, save_model
from ..plots import new_figure, save_figure
from ..training import HISTORY_KEYS, TrainConfig, check_history, make_trainer
from .runner import check_run_folder, file_digest

__all__ = [
    "DIVERGED_FACTOR",
    "TARGET_MAE_MPS",
    "add_arguments",
    "add_log_arguments",
    "add_train_arguments",
    "config_from_args",
    "log_conventions",
    "main",
    "quality",
    "run_train",
    "train_main",
]

TARGET_MAE_MPS = 1.0e-4
"""The accuracy the study reported (1.04e-4 m/s), the bar for held-out test MAE."""
DIVERGED_FACTOR = 2.0
"""A model whose test MAE exceeds this many times the persistence baseline's has failed. The study's
own setting on simulated logs (300 epochs) reaches about 1.5 times it (docs/neural_model.md): on
smooth data the next velocity is mostly the last one, so "worse than the baseline" alone would
refuse the study's model; a diverged one is orders of magnitude worse."""

STATE_FILE = "train_state.ckpt"
_OLD_STATE_FILE = "train_state.npz"  # the previous format's training state (not resumed)


# --------------------------------------------------------------------------- resumable state


def _fingerprint(config: TrainConfig, data_paths, ds: Dataset) -> str:
    """What must match to resume: settings that change the result (not epochs/chunking) and the data."""
    cfg = to_dict(config)
    cfg.pop("epochs")
    cfg.pop("chunk_epochs")
    h = hashlib.sha256(json.dumps(cfg, sort_keys=True).encode())
    for p in data_paths:
        h.update(hashlib.sha256(Path(p).read_bytes()).digest())
    h.update(json.dumps(ds.summary(), sort_keys=True).encode())
    h.update(jax.__version__.encode())
    return h.hexdigest()


def _save_state(path: Path, state, history: dict, fingerprint: str) -> None:
    """One `softforce.checkpoint` file of kind ``train_state``: the state, the history so far, the fingerprint."""
    tree = {"state": state, "history": {k: np.asarray(history[k], np.float32) for k in HISTORY_KEYS}}
    checkpoint.save(path, tree, {"fingerprint": fingerprint}, kind="train_state")


def _load_state(path: Path, template, fingerprint: str):
    """(state, history) from a saved chunk, or None when absent, stale or unreadable (training starts afresh)."""
    old = path.with_name(_OLD_STATE_FILE)
    if old.is_file():
        print(f"softforce train: {old} is a training state of the previous format (format_version 1), which "
              f"this softforce does not resume; training starts afresh", file=sys.stderr)
    if not path.is_file():
        return None
    try:
        ck = checkpoint.load(path, kind="train_state")
        if ck.meta.get("fingerprint") != fingerprint:
            return None
        state = ck.restore(template, at=("state",))
        epochs = np.zeros(int(state.epoch), np.float32)
        history = ck.restore({k: epochs for k in HISTORY_KEYS}, at=("history",))
    except UsageError:
        return None  # another format version, truncated, or of another structure: start afresh
    return state, {k: v.tolist() for k, v in history.items()}


# --------------------------------------------------------------------------- the job


@functools.lru_cache(maxsize=8)
def _cached_trainer(config: TrainConfig, n_train: int, target_scale_mps: float):
    trainer = make_trainer(config, n_train, target_scale_mps)
    return trainer, jax.jit(trainer.run, static_argnums=5)


def _trainer(config: TrainConfig, n_train: int, target_scale_mps: float):
    """The trainer and its jitted chunk runner, reused by runs in one process.

    Only the fields the training loop itself uses are part of the cache key (the seed
    enters through the key, the data settings through n_train and the target scale).
    """
    d = TrainConfig()
    loop_only = dataclasses.replace(
        config, epochs=1, chunk_epochs=1, seed=0, val_fraction=d.val_fraction, test_fraction=d.test_fraction,
        cutoff_hz=d.cutoff_hz, filter_order=d.filter_order, drop_contact_lost=d.drop_contact_lost,
        scale_target=d.scale_target,
    )
    return _cached_trainer(loop_only, n_train, target_scale_mps)


def _train_device(config: TrainConfig):
    """The `jax.default_device` context of ``config.device`` (the host CPU when JAX has one)."""
    if config.device == "cpu":
        try:
            return jax.default_device(jax.devices("cpu")[0])
        except RuntimeError:  # JAX_PLATFORMS without cpu: train where JAX can
            pass
    return contextlib.nullcontext()


def run_train(
    data_paths: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    config: TrainConfig = TrainConfig(),
    *,
    sample_rate_hz: float | None = None,
    conventions: LogConventions | None = None,
    progress: bool = True,
    resume: bool = True,
    plots: bool = True,
    overwrite: bool | None = None,
    keep_worse: bool = False,
    draw: Callable | None = None,
) -> dict:
    """Train the sponge model on logs and write the checkpoint, history, metrics and plots.

    Args:
      data_paths: one or more log CSVs (see `softforce.logs`).
      out_dir: output folder (created; locked while the run lasts).
      config: `TrainConfig` (epochs, batch size, seed, ...).
      sample_rate_hz: the logs' sample rate (Hz) when their sidecars declare none
        (default 125 Hz).
      conventions: the logs' units and signs (`softforce.logs.LogConventions`; default:
        checked, or as their sidecars declare).
      progress: show a tqdm progress bar on stderr.
      resume: continue from ``out_dir/train_state.ckpt`` when it was saved by a run
        with the same data and settings (epochs may differ: a longer run continues
        a shorter one); False starts afresh.
      plots: write the PNG plots.
      overwrite: clear what `out_dir` holds first (`softforce._io.OutputLock`); None: as
        the command line's ``--overwrite``.
      keep_worse: keep a model that fails against the persistence baseline (see the module
        docstring) instead of failing.
      draw: how the plots are drawn, ``draw(fn, *args)`` (`softforce.jobs.runner.Writer.submit`: in the
        background); None draws them before returning.

    Returns:
      A summary dict: out_dir, model_dir (None when the model was not kept), metrics (as in
      ``metrics.json``), resumed_from_epoch, epochs, wall_s.

    Raises:
      UsageError: bad paths, logs or settings; `out_dir` holds another run (other logs or
        settings, fewer epochs, another command's).
      SoftforceError: a non-finite training loss (names the epoch), a locked folder, a model
        that failed against the persistence baseline (unless `keep_worse`).
    """
    t_start = time.time()
    if isinstance(config, dict):
        from ..config import from_dict

        config = from_dict(TrainConfig, config)
    config.check()
    if isinstance(data_paths, (str, os.PathLike)):
        data_paths = [data_paths]
    data_paths = [Path(p) for p in data_paths]
    if not data_paths:
        raise UsageError("run_train needs at least one log (--data CSV [CSV ...])")
    out_dir = Path(out_dir)
    _io.check_output_path(out_dir)
    conventions = conventions or LogConventions()

    with _io.OutputLock(out_dir, overwrite=overwrite, keep=data_paths), _train_device(config):
        logs = [read_log(p, sample_rate_hz, conventions=conventions) for p in data_paths]
        ds = make_dataset(
            logs, seed=config.seed, test_fraction=config.test_fraction, val_fraction=config.val_fraction,
            cutoff_hz=config.cutoff_hz, filter_order=config.filter_order, drop_contact_lost=config.drop_contact_lost,
        )
        if not config.scale_target:
            ds = dataclasses.replace(ds, y_scaler=Scaler(mean=np.zeros(()), scale=np.ones(())))
        X_tr, y_tr = ds.scaled("train")
        X_va, y_va = ds.scaled("val")
        trainer, run_chunk = _trainer(config, int(y_tr.shape[0]), float(ds.y_scaler.scale))
        fingerprint = _fingerprint(config, data_paths, ds)
        state_path = out_dir / STATE_FILE
        inputs = {"data_sha256": [file_digest(p) for p in data_paths], "sample_rate_hz": ds.sample_rate_hz,
                  "log_conventions": to_dict(conventions)}
        check_run_folder(out_dir, {"config.json": to_dict(config)}, what="a training run", inputs=inputs,
                         resume_with="the same logs and options (or more --epochs)", compatible=_continues)

        key = jax.random.key(config.seed)
        state = jax.jit(trainer.init)(key)  # one program, not one per initialiser (the same bits)
        history = {k: [] for k in HISTORY_KEYS}
        resumed_from = 0
        if resume:
            loaded = _load_state(state_path, state, fingerprint)
            if loaded is not None and int(loaded[0].epoch) > config.epochs:
                raise UsageError(f"{out_dir} holds a training run at epoch {int(loaded[0].epoch)}, more than --epochs "
                                 f"{config.epochs}; use another --out, --epochs {int(loaded[0].epoch)} or more to continue "
                                 f"it, or --overwrite to replace it")
            if loaded is not None:
                state, history = loaded
                resumed_from = int(state.epoch)
                check_history(state)
        manifest = {"train": to_dict(config), "data": [str(p) for p in data_paths], "sample_rate_hz": ds.sample_rate_hz,
                    "resumed_from_epoch": resumed_from}
        _io.write_manifest(out_dir, manifest, seed=config.seed)  # now: an interrupted run's folder says how it was made

        from .progress import bar as progress_bar

        done = int(state.epoch)
        with progress_bar(total=config.epochs, initial=done, unit="epoch", desc="train", enabled=progress) as bar:
            while done < config.epochs:
                n = min(config.chunk_epochs, config.epochs - done)
                state, hist = run_chunk(state, X_tr, y_tr, X_va, y_va, n)
                hist = jax.device_get(hist)
                check_history(state)
                for k in HISTORY_KEYS:
                    history[k].extend(np.asarray(hist[k], np.float32).tolist())
                done = int(state.epoch)
                _save_state(state_path, state, history, fingerprint)
                bar.update(n)
                bar.set_postfix(val_mae_mps=f"{history['val_mae_mps'][-1]:.3g}")

        model = SpongeModel.from_train_state(
            trainer, state, ds.x_scaler, ds.y_scaler,
            meta={
                "sample_rate_hz": ds.sample_rate_hz,
                "filter": {"type": "butterworth", "cutoff_hz": config.cutoff_hz, "order": config.filter_order, "zero_phase_offline": True},
                "target_scaled": config.scale_target,
                "train_config": to_dict(config),
                "data": [str(p) for p in data_paths],
            },
        )
        metrics = _metrics(model, ds, history, config)
        verdict = quality(metrics)
        keep = verdict != "failed" or keep_worse
        model_dir = save_model(out_dir / "model", model, extra={"metrics": metrics}) if keep else None
        if not keep and (out_dir / "model").exists():
            import shutil

            shutil.rmtree(out_dir / "model")  # an earlier, shorter run's model is not this run's
        _write_history(out_dir / "history.csv", history)
        _io.atomic_write_json(out_dir / "metrics.json", metrics)
        if plots:  # on the training device in whichever thread draws them (jax.default_device is per thread)
            (draw or _call)(functools.partial(_on_device, config, _plots), out_dir, model, ds, history)
        _io.write_manifest(out_dir, manifest, seed=config.seed)
    if verdict == "failed" and not keep_worse:
        kept = "metrics.json, history.csv and the plots are" if plots else "metrics.json and history.csv are"
        raise SoftforceError(_verdict_text(metrics, config) + f"; the model was not saved ({kept} in {out_dir}); "
                                                              f"--keep-worse keeps it")
    return {
        "out_dir": str(out_dir),
        "model_dir": None if model_dir is None else str(model_dir),
        "metrics": metrics,
        "resumed_from_epoch": resumed_from,
        "epochs": config.epochs,
        "wall_s": time.time() - t_start,
    }


def _call(fn, *args):
    fn(*args)


def _on_device(config: TrainConfig, fn, *args):
    with _train_device(config):
        fn(*args)


def _continues(name: str, old, new) -> bool:
    """Whether a folder's ``config.json`` (`old`) may be continued by `new`: the same but chunking, at least as many epochs."""
    if not (isinstance(old, dict) and isinstance(new, dict)):
        return old == new
    rest = lambda d: {k: v for k, v in d.items() if k not in ("epochs", "chunk_epochs")}
    return rest(old) == rest(new) and isinstance(old.get("epochs"), int) and new["epochs"] >= old["epochs"]


def quality(metrics: dict) -> str:
    """The model against the persistence baseline: ``"beats_baseline"``, ``"near_baseline"`` or ``"failed"``.

    ``failed``: a test MAE that is not finite or exceeds `DIVERGED_FACTOR` times the baseline's
    (``naive_previous_velocity_test_mae_mps``, the previous sample's velocity repeated).

    Examples:
      >>> quality({"test_mae_mps": 1e-5, "naive_previous_velocity_test_mae_mps": 2e-5})
      'beats_baseline'
      >>> quality({"test_mae_mps": 3e-5, "naive_previous_velocity_test_mae_mps": 2e-5})
      'near_baseline'
      >>> quality({"test_mae_mps": 8.9e6, "naive_previous_velocity_test_mae_mps": 4.2e-5})
      'failed'
      >>> quality({"test_mae_mps": float("nan"), "naive_previous_velocity_test_mae_mps": 4.2e-5})
      'failed'
    """
    mae, base = metrics["test_mae_mps"], metrics["naive_previous_velocity_test_mae_mps"]
    if not np.isfinite(mae) or mae > DIVERGED_FACTOR * base:
        return "failed"
    return "beats_baseline" if mae < base else "near_baseline"


def _verdict_text(m: dict, config: TrainConfig) -> str:
    mae, base = m["test_mae_mps"], m["naive_previous_velocity_test_mae_mps"]
    ratio = f"{mae / base:.3g} times" if np.isfinite(mae) and base > 0 else "not comparable to"
    text = (f"the model's test MAE {mae:.3g} m/s is {ratio} that of repeating the previous velocity ({base:.3g} m/s)")
    if not np.isfinite(mae):
        return text + ": the model's predictions are not finite"
    if m["quality"] == "failed":
        return text + (f", beyond the {DIVERGED_FACTOR:g}x allowed: training diverged or did not learn (learning_rate "
                       f"{config.learning_rate:g}, {m['epochs']} epochs on {m['n_train']} samples)")
    return text + ": the network is no better than the baseline on these logs"


def _errors(model, ds: Dataset, split: str):
    X, y = ds.split(split)
    return predict(model, X).astype(np.float64) - y


def _metrics(model, ds: Dataset, history: dict, config: TrainConfig) -> dict:
    out = {}
    for split in ("train", "val", "test"):
        e = _errors(model, ds, split)
        out[f"{split}_mae_mps"] = float(np.mean(np.abs(e)))
        out[f"{split}_max_abs_error_mps"] = float(np.max(np.abs(e)))
        out[f"{split}_rmse_mps"] = float(np.sqrt(np.mean(e**2)))
    X, y = ds.split("test")
    naive = (X[:, 2] - X[:, 1]) * ds.sample_rate_hz  # the previous velocity as the prediction
    out.update(
        {
            "naive_previous_velocity_test_mae_mps": float(np.mean(np.abs(naive - y))),
            "test_mae_over_baseline": float(out["test_mae_mps"] / np.mean(np.abs(naive - y))),
            "target_mae_mps": TARGET_MAE_MPS,
            "meets_target": bool(out["test_mae_mps"] <= TARGET_MAE_MPS),
            "velocity_range_mps": [float(ds.y.min()), float(ds.y.max())],
            "final_train_loss": float(history["train_loss"][-1]),
            "final_val_loss": float(history["val_loss"][-1]),
            "epochs": len(history["train_loss"]),
            "seed": config.seed,
            **ds.summary(),
        }
    )
    out["quality"] = quality(out)
    return out


def _write_history(path: Path, history: dict) -> None:
    lines = ["epoch," + ",".join(HISTORY_KEYS)]
    n = len(history[HISTORY_KEYS[0]])
    for i in range(n):
        lines.append(f"{i + 1}," + ",".join(repr(float(history[k][i])) for k in HISTORY_KEYS))
    _io.atomic_write_text(path, "\n".join(lines) + "\n")


# --------------------------------------------------------------------------- plots


def _plots(out_dir: Path, model, ds: Dataset, history: dict) -> None:
    tr = ds.trials[0]
    fig, ax = new_figure(2, 1, figsize=(9, 5.5), squeeze=False)
    ax[0, 0].plot(tr.t, tr.z_raw * 1e3, lw=0.6, color="0.6", label="raw")
    ax[0, 0].plot(tr.t, tr.z_filt * 1e3, lw=1.2, label="filtered (0.5 Hz, zero phase)")
    ax[0, 0].set_ylabel("position z (mm)")
    ax[0, 0].legend(loc="upper right")
    ax[0, 0].set_title(f"inputs, trial {tr.trial_id} of {Path(tr.source).name}")
    ax[1, 0].plot(tr.t, tr.fz_raw, lw=0.6, color="0.6", label="raw")
    ax[1, 0].plot(tr.t, tr.fz_filt, lw=1.2, label="filtered")
    ax[1, 0].set_ylabel("force fz (N)")
    ax[1, 0].set_xlabel("time (s)")
    save_figure(fig, out_dir / "inputs_filtered.png", dpi=110, margins_in=dict(left_in=0.75, top_in=0.35, hspace_in=0.45))

    xs, ys = ds.scaled("train")
    fig, ax = new_figure(1, 4, figsize=(12, 3), squeeze=False)
    for j, (name, col) in enumerate(zip(("force", "z(t-1)", "z(t)", "target v"), (*xs.T, ys))):
        ax[0, j].hist(col, bins=60, color=f"C{j}")
        ax[0, j].set_title(f"{name} (scaled)")
    ax[0, 0].set_ylabel("training samples")
    save_figure(fig, out_dir / "features_scaled.png", dpi=110,
                margins_in=dict(left_in=0.8, top_in=0.35, bottom_in=0.35, wspace_in=0.55))

    ep = np.arange(1, len(history["train_loss"]) + 1)
    fig, ax = new_figure(1, 2, figsize=(11, 4), layout="constrained", squeeze=False)  # log axes' tick labels vary in width with the data
    ax[0, 0].semilogy(ep, history["train_loss"], label="train")
    ax[0, 0].semilogy(ep, history["val_loss"], label="validation")
    ax[0, 0].set_xlabel("epoch")
    ax[0, 0].set_ylabel("log-cosh loss (scaled target)")
    ax[0, 0].legend()
    ax[0, 1].semilogy(ep, history["train_mae_mps"], label="train")
    ax[0, 1].semilogy(ep, history["val_mae_mps"], label="validation")
    ax[0, 1].axhline(TARGET_MAE_MPS, color="k", ls="--", lw=0.8, label="1e-4 m/s")
    ax[0, 1].set_xlabel("epoch")
    ax[0, 1].set_ylabel("MAE (m/s)")
    ax[0, 1].legend()
    save_figure(fig, out_dir / "loss.png", dpi=110)

    fig, ax = new_figure(2, 2, figsize=(11, 8), squeeze=False)
    for j, split in enumerate(("train", "test")):
        X, y = ds.split(split)
        p = predict(model, X)
        a = ax[0, j]
        a.plot(y, p, ".", ms=1.5, alpha=0.4)
        lim = [float(min(y.min(), p.min())), float(max(y.max(), p.max()))]
        a.plot(lim, lim, "k-", lw=0.8)
        a.set_title(f"{split}: MAE {np.mean(np.abs(p - y)):.3g} m/s")
        a.set_xlabel("ground truth v (m/s)")
        a.set_ylabel("predicted v (m/s)")
    rows = np.flatnonzero(ds.group == 0)
    rows = rows[np.argsort(ds.sample[rows])]
    p = predict(model, ds.X[rows])
    t = tr.t[ds.sample[rows]]
    ax[1, 0].plot(t, ds.y[rows] * 1e3, lw=1.0, label="ground truth")
    ax[1, 0].plot(t, p * 1e3, lw=0.8, ls="--", label="predicted")
    ax[1, 0].set_xlabel("time (s)")
    ax[1, 0].set_ylabel("v (mm/s)")
    ax[1, 0].set_title(f"whole sequence, trial {tr.trial_id}")
    ax[1, 0].legend()
    ax[1, 1].plot(t, (p - ds.y[rows]) * 1e3, lw=0.6)
    ax[1, 1].set_xlabel("time (s)")
    ax[1, 1].set_ylabel("error (mm/s)")
    ax[1, 1].set_title("prediction error, whole sequence")
    save_figure(fig, out_dir / "predictions.png", dpi=110,
                margins_in=dict(left_in=0.95, top_in=0.35, hspace_in=0.85, wspace_in=0.95))


# --------------------------------------------------------------------------- command line


def add_train_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``softforce train`` options to `parser` (a subcommand's parser).

    The logs, the output folder and the run's switches, then one option per `TrainConfig`
    field (`add_config_arguments`).

    Examples:
      >>> args = add_train_arguments(argparse.ArgumentParser()).parse_args(["--data", "a.csv", "--out", "o", "--hidden", "16,16"])
      >>> config_from_args(args).hidden
      (16, 16)
    """
    parser.add_argument("--data", nargs="+", metavar="CSV", required=True,
                        help="log CSV file(s), columns t (s), z (m), fz (N), vz_cmd (m/s)[, trial, contact_lost] "
                             "(schema: softforce.logs)")
    parser.add_argument("--out", metavar="DIR", required=True,
                        help="output folder (model/, history.csv, metrics.json, plots, config.json, manifest.json)")
    parser.add_argument("--sample-rate", dest="sample_rate", type=float, default=None, metavar="HZ",
                        help="sample rate (Hz) of logs whose sidecar declares none (default: 125 Hz)")
    parser.add_argument("--fresh", action="store_true", help="ignore a saved training state in --out and start again")
    parser.add_argument("--keep-worse", action="store_true",
                        help=f"keep a model whose test MAE is not finite or exceeds {DIVERGED_FACTOR:g}x the persistence "
                             f"baseline's (repeating the previous velocity) instead of failing")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--no-plots", action="store_true", help="write no PNG plots")
    add_log_arguments(parser)
    add_config_arguments(parser, TrainConfig)
    return parser


def add_log_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of a command that reads logs: their units and signs (``--units``, ``--force-sign``, ``--z-sign``).

    One per `softforce.logs.LogConventions` field (`add_config_arguments`); `log_conventions`
    reads them back. ``softforce train`` and ``softforce identify`` take them.
    """
    add_config_arguments(parser, LogConventions, title="the logs' units and signs (default: checked; each also a key of "
                                                       "--config and of a log's sidecar)")


def log_conventions(args: argparse.Namespace) -> LogConventions:
    """The `softforce.logs.LogConventions` of parsed arguments (those `add_log_arguments` added).

    Examples:
      >>> p = argparse.ArgumentParser()
      >>> add_log_arguments(p)
      >>> log_conventions(p.parse_args(["--units", "mm", "--force-sign=-1"]))
      LogConventions(units='mm', force_sign=-1, z_sign=0)
    """
    return from_args(LogConventions, args)


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The `TrainConfig` of parsed arguments (`softforce.config.from_args`)."""
    return from_args(TrainConfig, args)


def train_main(args: argparse.Namespace) -> int:
    """Run ``softforce train`` from parsed arguments; prints a summary, returns exit code 0.

    `UsageError` and `SoftforceError` propagate for the command line to map to exit
    codes 2 and 1.
    """
    config = config_from_args(args)
    summary = run_train(
        args.data, args.out, config, sample_rate_hz=args.sample_rate, conventions=log_conventions(args),
        progress=not getattr(args, "no_progress", False), resume=not getattr(args, "fresh", False),
        plots=not getattr(args, "no_plots", False), keep_worse=getattr(args, "keep_worse", False),
    )
    m = summary["metrics"]
    print(
        f"trained {m['epochs']} epochs on {m['n_train']} samples ({m['n_samples']} in all) in {summary['wall_s']:.1f} s"
        + (f", resumed from epoch {summary['resumed_from_epoch']}" if summary["resumed_from_epoch"] else "")
    )
    print(f"test MAE {m['test_mae_mps']:.3g} m/s, max abs error {m['test_max_abs_error_mps']:.3g} m/s "
          f"(target {TARGET_MAE_MPS:g}); persistence baseline (the previous velocity repeated) "
          f"{m['naive_previous_velocity_test_mae_mps']:.3g} m/s: the model is {m['test_mae_over_baseline']:.3g}x it")
    if m["quality"] != "beats_baseline":
        print(f"softforce train: warning: {_verdict_text(m, config)}" + ("; kept as asked (--keep-worse)"
                                                                        if m["quality"] == "failed" else ""), file=sys.stderr)
    print(f"model: {summary['model_dir']}")
    print(f"outputs in {summary['out_dir']}/ (model/, metrics.json, history.csv, "
          f"{'' if getattr(args, 'no_plots', False) else '*.png, '}config.json, manifest.json)")
    return 0


add_arguments = add_train_arguments
main = train_main
CONFIG_CLASS = TrainConfig


def _main(argv=None) -> int:  # python -m softforce.jobs.train: the same as softforce train
    from ..cli import main as cli_main

    return cli_main(["train", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(_main())
