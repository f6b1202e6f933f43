"""Identification of the contact model's physical parameters from a log, by gradient descent.

`softforce identify --data LOG.csv --out DIR` fits a contact law of `softforce.contact` to a
log (`softforce.logs.read_log`) through `softforce.contact.simulate_indentation`:

* depth (m, positive into the undeformed sponge) = ``d0 + z``, with ``z`` the log's tool
  position (zeroed at trial start, positive into the sponge) and ``d0`` the preload depth
  at trial start, unknown: fitted (``preload="fit"``), or read from the log's sidecar
  (``preload_depth_m`` or ``rest_depth_m``; ``preload="sidecar"``), or given;
* each trial starts with the sponge relaxed at ``d0`` (``initial_depth_m=d0``), so the
  model's force at the first sample is the preload force ``F0``; the log's force is zeroed
  there, hence the model of the log is ``fz = F(d0 + z) - F0`` (force = fz + preload force).

The position is first cleaned (a median of 3 removes isolated sensor spikes; a zero-phase
5 Hz low-pass removes most of its noise, which the fast branch would otherwise turn into a
biased, softer fit; the first sample, the trial's zero, is kept). The loss is the mean
squared force residual (N^2) over the fitted samples. Parameters are optimised in log space
(every stiffness, time constant and damping; ``d0`` through a sigmoid into (0, 50 mm),
started at the best of a log grid, since its gradient vanishes where the model keeps
contact); the Hunt-Crossley law ``F = k x^n (1 + d x')`` is parametrised by its force at 5 mm,
``F_5mm = k (5 mm)^n``, and its exponent ``n = 1 + 2 sigmoid(u)`` in (1, 3), since ``k``
and ``n`` are strongly coupled. Optimisation is optax Adam (a robust start) then optax
L-BFGS with its zoom line search (fast convergence on this smooth least-squares problem);
the best finite iterate is kept. The exact contact law (no smoothing) is fitted.

The last ``holdout_fraction`` of every trial is held out: the model is simulated through it
(an open-loop prediction from the position alone) but it is not fitted; the report gives
the force RMSE there against the initial guess's.

``d0`` is identifiable only if the log shows something that depends on it: for the
hysteretic and Kelvin-Voigt laws (linear in depth while in contact) that is contact loss,
where the zeroed force floors at ``-F0``; for Hunt-Crossley also the curvature. Without
contact loss take ``d0`` from the sidecar (``--preload sidecar``) or give it.

The fit starts from the study's default law (`softforce.jobs.identify_fit.initial_params`), or
from ``--init FILE``: a ``params.json`` of an earlier fit, or a JSON object of the law's
parameters in physical units (`load_init`). The log's units and signs are checked
(`softforce.logs.check_conventions`; ``--units``, ``--force-sign``, ``--z-sign`` declare them).
The output folder holds one run (`softforce.jobs.runner.check_run_folder`): another log, other
settings or another command's folder are refused unless ``--overwrite``.

Outputs in ``DIR``: ``params.json`` (the fitted law, physical units), ``report.json``
(RMSEs, loss history, errors against the sidecar's sponge when the log declares one),
``fit.png`` (force against time), ``hysteresis.png`` (measured and fitted force against depth)
and ``manifest.json``.

The fit itself (parametrisation, prediction, optimisers, standard errors) is
`softforce.jobs.identify_fit`; this module holds the `IdentifyConfig`, `simulated_log`, the
command and its report.

Examples:
  >>> from softforce.contact import default_sponge
  >>> log = simulated_log(default_sponge(), n_trials=1, n_samples=300, seed=0)
  >>> cfg = IdentifyConfig(adam_steps=5, lbfgs_steps=5)  # identify(log, cfg) fits it
  >>> log.z.shape, cfg.law
  ((300,), 'hysteretic')
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Literal

import jax.numpy as jnp
import numpy as np

from .._io import OutputLock, atomic_write_json, write_manifest
from ..cells import FIELDS
from ..config import add_config_arguments, check_fields, from_args, to_dict
from ..errors import UsageError, check_range
from ..plots import Loop, hysteresis, new_figure, save_figure
from ..timing import CONTROL_RATE_HZ
from .identify_fit import (
    DEFAULT_PRELOAD_DEPTH_M,
    MAX_PRELOAD_DEPTH_M,
    IdentifyResult,
    identify,
    initial_params,
    predict_force,
    sidecar_preload,
    trial_arrays,
)
from .runner import check_run_folder, file_digest
from .train import add_log_arguments, log_conventions

__all__ = [
    "LAWS",
    "PRELOAD_MODES",
    "IdentifyConfig",
    "simulated_log",
    "load_init",
    "add_arguments",
    "config_from_args",
    "main",
]

LAWS = ("hysteretic", "kelvin_voigt", "hunt_crossley")
PRELOAD_MODES = ("auto", "fit", "sidecar")


@dataclasses.dataclass(frozen=True)
class IdentifyConfig:
    """Settings of `identify`.

    Attributes:
      law: ``"hysteretic"`` (`HystereticSponge`), ``"kelvin_voigt"`` or ``"hunt_crossley"``.
      n_branches: Maxwell branches of the hysteretic sponge (>= 1).
      preload: ``"fit"`` the preload depth, take it from the ``"sidecar"``, or ``"auto"``
        (the sidecar's when it declares one, else fit). Ignored when `preload_depth_m` is given.
      preload_depth_m: a known preload depth (m), or None.
      holdout_fraction: fraction of each trial, at its end, held out of the fit, in [0, 0.9].
      adam_steps: Adam steps before L-BFGS (>= 0).
      adam_lr: Adam's step in log-parameter units.
      lbfgs_steps: L-BFGS iterations at most (>= 0); the fit stops sooner once converged
        (`softforce.jobs.identify_fit.LBFGS_RTOL`).
      despike: replace each position sample by the median of it and its two neighbours
        (removes the position sensor's isolated spikes).
      z_filter_hz: cutoff (Hz) of a zero-phase 2nd-order Butterworth low-pass of the
        position, or None. Position noise enters the model's input: through the sponge's
        fast branch it would bias the fit (errors in variables) towards a softer, slower
        fast branch; 5 Hz keeps the excitation (below 1-2 Hz) and removes most of the noise.

    Examples:
      >>> cfg = IdentifyConfig(law="kelvin_voigt", preload_depth_m=0.006, z_filter_hz=0.0)
      >>> cfg.law, cfg.preload_depth_m, cfg.z_filter_hz  # z_filter_hz=0: no filter
      ('kelvin_voigt', 0.006, None)
      >>> IdentifyConfig(law="spring")
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: law must be one of hysteretic, kelvin_voigt, hunt_crossley (got 'spring')
    """

    law: Literal["hysteretic", "kelvin_voigt", "hunt_crossley"] = "hysteretic"
    n_branches: int = 3
    preload: Literal["auto", "fit", "sidecar"] = "auto"
    preload_depth_m: float | None = None
    holdout_fraction: float = 0.2
    adam_steps: int = 300
    adam_lr: float = 0.05
    lbfgs_steps: int = 300
    despike: bool = True
    z_filter_hz: float | None = 5.0

    def __post_init__(self):
        check_fields(self)
        if self.z_filter_hz == 0.0:
            object.__setattr__(self, "z_filter_hz", None)  # 0 is "no filter" (TOML has no null)
        if self.law not in LAWS:
            raise UsageError(f"law must be one of {', '.join(LAWS)} (got {self.law!r})")
        if self.preload not in PRELOAD_MODES:
            raise UsageError(f"preload must be one of {', '.join(PRELOAD_MODES)} (got {self.preload!r})")
        for name, low, high in (("n_branches", 1, 16), ("adam_steps", 0, 10**6), ("lbfgs_steps", 0, 10**6)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not low <= v <= high:
                raise UsageError(f"IdentifyConfig.{name} must be an integer >= {low} and <= {high} (got {v!r})")
        if self.adam_steps + self.lbfgs_steps < 1:
            raise UsageError("IdentifyConfig needs adam_steps + lbfgs_steps >= 1")
        if self.preload_depth_m is not None:
            check_range("IdentifyConfig.preload_depth_m", self.preload_depth_m, 0.0, 0.05, low_inclusive=False)
        check_range("IdentifyConfig.holdout_fraction", self.holdout_fraction, 0.0, 0.9)
        check_range("IdentifyConfig.adam_lr", self.adam_lr, 0.0, 1.0, low_inclusive=False)
        if self.z_filter_hz is not None:
            check_range("IdentifyConfig.z_filter_hz", self.z_filter_hz, 0.0, None, low_inclusive=False)


# ---------------------------------------------------------------------------------------------
# Simulated logs (tests, the report)


def simulated_log(
    law=None,
    *,
    n_trials: int = 3,
    n_samples: int = 3000,
    preload_depth_m: float | None = None,
    amplitude_m: float = 0.007,
    frequency_range_hz=(0.03, 1.0),
    noise_n: float | None = None,
    sample_rate_hz: float = CONTROL_RATE_HZ,
    seed: int = 0,
    cell=None,
):
    """A log of `law` under random multisine indentations, with Gaussian force noise.

    Per trial the position is a sum of three sines (frequencies log-uniform in
    `frequency_range_hz`, random phases and weights) starting at 0 and scaled to
    ``max |z| = amplitude_m``; with the default 7 mm around a 6 mm preload the tool leaves
    the sponge now and then. The force is `predict_force` plus N(0, noise_n^2).

    Args:
      law: the `softforce.contact` law that makes the force; None: the sponge of `cell`.
      n_trials: trials (>= 1).
      n_samples: samples per trial.
      preload_depth_m: depth at trial start (m), the sponge relaxed there; None: the cell's,
        else 6 mm.
      amplitude_m: largest absolute position excursion of a trial (m).
      frequency_range_hz: (low, high) of the sines' frequencies (Hz).
      noise_n: standard deviation of the force noise (N); None: the cell's force noise, else 0.03 N.
      sample_rate_hz: sample rate (Hz).
      seed: seed of the sines and the noise.
      cell: a cell (a name, a cell file or a `softforce.cells.Cell`) whose sponge, preload and
        force noise the log has where `law`, `preload_depth_m` and `noise_n` are None; None: none.

    Returns:
      A `softforce.logs.Log` whose sidecar meta holds ``preload_depth_m``, the law and, with
      `cell`, the cell (``"cell"``, `softforce.cells.Cell.to_dict`).

    Examples:
      >>> from softforce.contact import default_sponge
      >>> log = simulated_log(default_sponge(), n_trials=2, n_samples=20, seed=1)
      >>> log.z.shape, sorted(set(log.trial.tolist())), round(float(abs(log.z).max()), 6)
      ((40,), [0, 1], 0.007)
      >>> log.meta["preload_depth_m"], log.sample_rate_hz
      (0.006, 125.0)
      >>> study = simulated_log(n_trials=1, n_samples=20, cell="study")  # the study cell's sponge, preload, noise
      >>> study.meta["preload_depth_m"], study.meta["noise_n"], study.meta["cell"]["name"]  # m, N
      (0.01, 0.22, 'study')
    """
    from ..cells import load_cell
    from ..logs import Log

    if law is None and cell is None:
        raise UsageError("simulated_log needs a contact law or a cell")
    the_cell = None if cell is None else load_cell(cell)
    if law is None:
        law = the_cell.plant_params().contact
    if preload_depth_m is None:
        preload_depth_m = DEFAULT_PRELOAD_DEPTH_M if the_cell is None else the_cell.preload_depth_m
    if noise_n is None:
        noise_n = 0.03 if the_cell is None else the_cell.sensor["force_noise_std_n"]

    rng = np.random.default_rng(seed)
    dt = 1.0 / sample_rate_hz
    t = np.arange(n_samples) * dt
    lo, hi = np.log(frequency_range_hz[0]), np.log(frequency_range_hz[1])
    f = np.exp(rng.uniform(lo, hi, (n_trials, 3, 1)))
    ph = rng.uniform(0, 2 * np.pi, (n_trials, 3, 1))
    w = rng.uniform(0.5, 1.0, (n_trials, 3, 1))
    z = np.sum(w * (np.sin(2 * np.pi * f * t + ph) - np.sin(ph)), axis=1)
    z *= amplitude_m / np.abs(z).max(axis=1, keepdims=True)
    v = np.gradient(z, dt, axis=1)
    force = np.asarray(predict_force(law, jnp.asarray(z), preload_depth_m, dt), float)
    fz = force + rng.normal(0.0, noise_n, force.shape)
    meta = {"sample_rate_hz": sample_rate_hz, "generator": "softforce.jobs.identify.simulated_log", "seed": seed,
            "preload_depth_m": preload_depth_m, "noise_n": noise_n,
            "sponge": {f_.name: np.asarray(getattr(law, f_.name)).tolist() for f_ in dataclasses.fields(law)}}
    if the_cell is not None:
        meta["cell"] = the_cell.to_dict()
    return Log(t=np.tile(t, n_trials), z=z.ravel(), fz=fz.ravel(), vz_cmd=v.ravel(),
               trial=np.repeat(np.arange(n_trials, dtype=np.int64), n_samples), meta=meta,
               sample_rate_hz=float(sample_rate_hz), source=f"simulated_log(seed={seed})")


def _sidecar_errors(log, cfg: IdentifyConfig, params: dict):
    """Relative errors against the sponge a simulated log's sidecar declares (same law and shapes)."""
    truth = log.meta.get("sponge")
    scales = log.meta.get("stiffness_scale")
    if not isinstance(truth, dict) or (isinstance(scales, list) and any(s != 1 for s in scales)):
        return None
    out = {}
    for k, v in params.items():
        if k == "preload_depth_m":
            ref = sidecar_preload(log)
        else:
            ref = truth.get(k)
        if ref is None:
            continue
        a, b = np.asarray(v, float), np.asarray(ref, float)
        if a.shape != b.shape:
            return None
        if k == "tau_branch_s" and "k_branch_n_per_m" in truth:
            b = np.sort(b)
        if k == "k_branch_n_per_m" and "tau_branch_s" in truth:
            b = b[np.argsort(np.asarray(truth["tau_branch_s"], float))]
        if np.any(b == 0):
            continue
        out[k] = (a / b - 1.0).tolist()
    return out or None


# ---------------------------------------------------------------------------------------------
# Command line


def _plot(path: Path, log, cfg: IdentifyConfig, res: IdentifyResult) -> None:
    z, fz, fit, hold = trial_arrays(log, cfg)
    pred = np.asarray(predict_force(res.law, jnp.asarray(z), res.params["preload_depth_m"], 1.0 / log.sample_rate_hz))
    J = min(len(z), 4)
    fig, axes = new_figure(J, 1, figsize=(11, 2.4 * J), squeeze=False)
    for j in range(J):
        n = int((fit[j] | hold[j]).sum())
        t = np.arange(n) / log.sample_rate_hz
        ax = axes[j, 0]
        ax.plot(t, fz[j, :n], lw=0.6, color="0.5", label="log fz")
        ax.plot(t, pred[j, :n], lw=1.0, color="tab:blue", label="fitted model")
        if hold[j].any():
            t0 = t[int(fit[j].sum())] if fit[j].sum() < n else t[-1]
            ax.axvspan(t0, t[-1], color="tab:orange", alpha=0.15, label="held out")
        ax.set_ylabel(f"trial {j}\nforce (N)")
        ax.legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle(f"{cfg.law} fit: RMSE {res.rmse_fit_n:.3g} N fitted, {res.rmse_holdout_n:.3g} N held out", fontsize=10)
    save_figure(fig, path)
    d0_mm = 1e3 * float(res.params["preload_depth_m"])
    loops = []
    for j in range(J):
        n = int((fit[j] | hold[j]).sum())
        loops += [Loop(f"trial {j}: log", d0_mm + 1e3 * z[j, :n], fz[j, :n], color=f"C{j}"),
                  Loop(f"trial {j}: fitted {cfg.law}", d0_mm + 1e3 * z[j, :n], pred[j, :n], "dashed", color=f"C{j}")]
    hysteresis(path.with_name("hysteresis.png"), loops,
               title=f"{cfg.law} fit, measured vs fitted (depth = preload {d0_mm:.2f} mm, {res.preload_source}, + z)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``softforce identify`` options: the log, ``--out``, then one per `IdentifyConfig` field (`add_config_arguments`).

    Args:
      p: the parser to add them to.

    Examples:
      >>> import argparse
      >>> parser = argparse.ArgumentParser()
      >>> add_arguments(parser)
      >>> args = parser.parse_args(["--data", "log.csv", "--out", "fit", "--preload-depth", "0.004"])
      >>> args.preload_depth_m, config_from_args(args).n_branches  # preload depth in m; n_branches: the default
      (0.004, 3)
    """
    p.add_argument("--data", required=True, metavar="CSV",
                   help="log CSV, columns t (s), z (m), fz (N), vz_cmd (m/s)[, trial]; a sidecar LOG.csv.json is read")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="output folder (params.json, report.json, fit.png, hysteresis.png, config.json, manifest.json)")
    p.add_argument("--sample-rate", dest="sample_rate", type=float, default=None, metavar="HZ",
                   help="sample rate (Hz) when the sidecar declares none (default: 125 Hz)")
    p.add_argument("--init", default=None, metavar="JSON",
                   help="the starting guess, a JSON file: a params.json of an earlier identify, or an object of the law's "
                        "parameters in physical units (as params.json's \"params\"; preload_depth_m optional) "
                        "(default: the study's default law)")
    add_log_arguments(p)
    add_config_arguments(p, IdentifyConfig, aliases={"n_branches": ["--branches"], "preload_depth_m": ["--preload-depth"],
                                                     "holdout_fraction": ["--holdout"], "z_filter_hz": ["--z-filter"]})


CONFIG_CLASS = IdentifyConfig


def config_from_args(args) -> IdentifyConfig:
    """The `IdentifyConfig` of parsed arguments (`softforce.config.from_args`).

    Args:
      args: the `argparse.Namespace` of a parser set up by `add_arguments`.

    Examples:
      >>> import argparse
      >>> parser = argparse.ArgumentParser()
      >>> add_arguments(parser)
      >>> args = parser.parse_args(["--data", "log.csv", "--out", "fit", "--law", "kelvin_voigt", "--z-filter", "0"])
      >>> cfg = config_from_args(args)
      >>> cfg.law, cfg.z_filter_hz, cfg.holdout_fraction
      ('kelvin_voigt', None, 0.2)
    """
    return from_args(IdentifyConfig, args)


def main(args) -> int:
    """Run ``softforce identify``: fit the log ``args.data`` and write the outputs in ``args.out``.

    Args:
      args: the `argparse.Namespace` of a parser set up by `add_arguments`.

    Returns:
      The exit status, 0.
    """
    from ..logs import read_log

    cfg = config_from_args(args)
    init = load_init(args.init, cfg) if getattr(args, "init", None) else None
    conventions = log_conventions(args)
    log = read_log(args.data, args.sample_rate, conventions=conventions)
    if cfg.z_filter_hz is not None and not cfg.z_filter_hz < 0.5 * log.sample_rate_hz:
        raise UsageError(f"--z-filter must be below the Nyquist frequency {0.5 * log.sample_rate_hz:g} Hz of the "
                         f"{log.sample_rate_hz:g} Hz log, or 0 for none (got {cfg.z_filter_hz:g})")
    out = Path(args.out)
    with OutputLock(out, keep=[args.data]):
        inputs = {"data_sha256": file_digest(args.data), "sample_rate_hz": log.sample_rate_hz,
                  "log_conventions": to_dict(conventions), "init": _json_params(init)}
        check_run_folder(out, {"config.json": to_dict(cfg)}, what="an identify run", inputs=inputs,
                         resume_with="the same log and options")
        write_manifest(out, to_dict(cfg) | {"data": str(args.data), "init": _json_params(init)})
        res = identify(log, cfg, init=init, progress=True)
        atomic_write_json(out / "params.json", {"law": cfg.law, "params": res.params, "preload_source": res.preload_source})
        report = {
            "data": str(args.data), "samples_fitted": res.n_fit, "samples_held_out": res.n_holdout,
            "rmse_fit_n": res.rmse_fit_n, "rmse_holdout_n": res.rmse_holdout_n,
            "initial_rmse_fit_n": res.initial_rmse_fit_n, "initial_rmse_holdout_n": res.initial_rmse_holdout_n,
            "std_errors": res.std_errors, "wall_s": res.wall_s, "loss_history_n2": res.loss_history, "config": to_dict(cfg),
            "relative_error_vs_sidecar_sponge": _sidecar_errors(log, cfg, res.params),
        }
        atomic_write_json(out / "report.json", report)
        _plot(out / "fit.png", log, cfg, res)
    print(f"identify {cfg.law}: " + ", ".join(f"{k}={_fmt(v)}" for k, v in res.params.items())
          + f" (preload: {res.preload_source}); force RMSE {res.rmse_fit_n:.4g} N fitted, {res.rmse_holdout_n:.4g} N held out "
          f"(start: {res.initial_rmse_holdout_n:.4g} N); {res.wall_s:.1f} s")
    print(f"outputs in {out}/ (params.json, report.json, fit.png, hysteresis.png, config.json, manifest.json)")
    return 0


_INIT_HIGH = {"_ns_per_m": (FIELDS["arm.damping_ns_per_m"][1], "N s/m"), "_n_per_m": (FIELDS["sponge.k_eq_n_per_m"][1], "N/m"),
              "_s": (FIELDS["sponge.tau_branch_s"][1], "s")}
"""The largest plausible starting values, by unit: a cell file's ranges (`softforce.cells.FIELDS`; a damping as the
arm's, the only one a cell file has)."""


def load_init(path, cfg: IdentifyConfig) -> dict:
    """The starting guess of ``--init FILE``, checked against the law of `cfg`.

    Args:
      path: a JSON file: a ``params.json`` of an earlier fit (``{"law", "params"}``; its law
        must be ``cfg.law``), or an object of the law's parameters as `IdentifyResult.params`
        names them, in physical units (N/m, s, N s/m; per-branch values as lists of
        ``n_branches``); ``preload_depth_m`` (m) is optional.
      cfg: the fit's settings.

    Returns:
      The parameters (`softforce.jobs.identify_fit.identify`'s ``init``).

    Raises:
      UsageError: an unreadable file, another law, a missing or unknown parameter, a value that
        is not positive and finite or beyond a cell file's range (1e6 N/m, 1e6 N s/m, 1e4 s), a
        per-branch list of another length: one line naming it.

    Examples:
      >>> import json, pathlib, tempfile
      >>> p = pathlib.Path(tempfile.mkdtemp()) / "init.json"
      >>> _ = p.write_text(json.dumps({"stiffness_n_per_m": 2000.0, "damping_ns_per_m": 50.0}))
      >>> load_init(p, IdentifyConfig(law="kelvin_voigt"))
      {'stiffness_n_per_m': 2000.0, 'damping_ns_per_m': 50.0, 'preload_depth_m': 0.006}
      >>> _ = p.write_text(json.dumps({"stiffness_n_per_m": -1.0, "damping_ns_per_m": 50.0}))
      >>> load_init(p, IdentifyConfig(law="kelvin_voigt"))  # doctest: +ELLIPSIS
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: --init .../init.json: stiffness_n_per_m must be finite and > 0 (got -1.0)
    """
    import json

    where = f"--init {path}"
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as e:
        raise UsageError(f"{where}: cannot read it ({e.strerror or e})") from None
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise UsageError(f"{where} is not valid JSON ({e})") from None
    if isinstance(data, dict) and isinstance(data.get("params"), dict):
        if data.get("law", cfg.law) != cfg.law:
            raise UsageError(f"{where} holds a {data['law']!r} fit, but --law is {cfg.law!r}; pass --law {data['law']}")
        data = data["params"]
    if not isinstance(data, dict):
        raise UsageError(f"{where} must hold a JSON object of parameters (got {type(data).__name__})")
    default = initial_params(cfg)
    unknown = sorted(set(data) - set(default))
    missing = sorted(set(default) - set(data) - {"preload_depth_m"})
    if unknown or missing:
        what = "; ".join(t for t in (f"unknown {', '.join(unknown)}" if unknown else "",
                                      f"missing {', '.join(missing)}" if missing else "") if t)
        raise UsageError(f"{where}: {what}; the {cfg.law} law (n_branches {cfg.n_branches}) takes "
                         f"{', '.join(default)} (preload_depth_m optional)")
    out = {}
    for k, ref in default.items():
        v = data.get(k, ref)
        shape = np.shape(ref)
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise UsageError(f"{where}: {k} must be a number{' list' if shape else ''} (got {v!r})") from None
        if a.shape != shape:
            raise UsageError(f"{where}: {k} must be " + (f"a list of {shape[0]} numbers (n_branches)" if shape else "a number")
                             + f" (got {v!r})")
        if not np.all(np.isfinite(a)) or np.any(a <= 0):
            raise UsageError(f"{where}: {k} must be finite and > 0 (got {v!r})")
        high = next((h for suffix, h in _INIT_HIGH.items() if k.endswith(suffix)), None)
        if high is not None and np.any(a > high[0]):
            raise UsageError(f"{where}: {k} must be at most {high[0]:g} {high[1]}, as in a cell file (got {v!r})")
        out[k] = a if shape else float(a)
    if not out["preload_depth_m"] < MAX_PRELOAD_DEPTH_M:
        raise UsageError(f"{where}: preload_depth_m must be below {MAX_PRELOAD_DEPTH_M:g} m (got {out['preload_depth_m']!r})")
    if cfg.law == "hunt_crossley" and not 1.0 < out["exponent"] < 3.0:
        raise UsageError(f"{where}: exponent must be in (1, 3) (got {out['exponent']!r})")
    return out


def _json_params(p):
    return None if p is None else {k: np.asarray(v).tolist() for k, v in p.items()}


def _fmt(v) -> str:
    return "[" + ", ".join(f"{x:.4g}" for x in v) + "]" if isinstance(v, list) else f"{v:.4g}"
