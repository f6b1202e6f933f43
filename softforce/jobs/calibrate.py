"""Calibration of the whole simulated cell to a log: `softforce calibrate --data LOG.csv --out DIR`.

The log (`softforce.logs` schema, 125 Hz; a data-collection log under the compliance
controller or a closed-loop force-control log: only its commands, force and position are
used) is split into fitted trials and held-out ones (the last `CalibrateConfig.holdout_fraction`
of the trials). Then, on the fitted trials:

1. **Sensors, model-free**: the force resolution from the spacing of the distinct force
   values, first noise levels from second differences (`calibrate_sensor`).
2. **Sponge and preload, existing identification**: `softforce.jobs.identify.identify` fits
   the sponge (and the preload, where the log shows contact loss) to the measured position;
   its result starts the joint fit when it explains the log better than the prior.
3. **Arm, sponge, preload and latency, joint**: the log's commanded velocities are replayed
   through the axis plant (`calibrate_sim.replay`) and the arm's mass, stiffness and damping,
   the sponge and the preload are fitted to the measured force and position by
   Levenberg-Marquardt with ``jax.jacfwd`` Jacobians (`calibrate_fit`); every latency from 0 to
   `CalibrateConfig.max_latency_steps` is fitted and the one with the smallest residual kept.
4. **Sensors, from the residuals**: the force noise by maximum likelihood under the
   resolution's grid, the position noise, its spikes and the noise colour.

A parameter the log cannot determine (no sensitivity, or a relative standard error above
`CalibrateConfig.max_relative_se`) keeps the prior cell's value, and the report says so and
why; so do the ones no log of this kind shows (the rest between trials, the noise colour).
The held-out check replays the held-out trials' commands through the calibrated cell
(`calibrate_check.heldout_check`) and reports the force and position RMSE
against the measurements next to what the sensors' noise alone would give.

Outputs in ``DIR``: ``cell.json`` (a cell file, `softforce.cells.load_cell` reads it),
``report.json`` (every parameter with its standard error and 95 % interval and where it came
from, the latency profile, the residuals, the held-out check, what the log cannot show),
``heldout.png``, ``hysteresis.png``, ``latency.png``, ``config.json`` and ``manifest.json``.
A folder holding another finished run is refused unless ``--overwrite``; the files are
written once everything has been computed, ``report.json`` last.

Examples:
  >>> cfg = CalibrateConfig(prior="ideal", holdout_fraction=0.25)
  >>> cfg.prior, cfg.trial_start, cfg.max_latency_steps
  ('ideal', 'relaxed', 7)
  >>> CalibrateConfig(holdout_fraction=0.95)
  Traceback (most recent call last):
  ...
  softforce.errors.UsageError: CalibrateConfig.holdout_fraction must be in [0.0, 0.9] (got 0.95)
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import sys
import tempfile
import time
import typing
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .._io import OutputLock, atomic_write_json, write_manifest
from ..cells import DEFAULT_CELL, Cell, load_cell
from ..config import add_config_arguments, check_fields, from_args, to_dict
from ..errors import UsageError, check_range
from ..logformats import read_log_checked
from ..logs import Log, check_conventions
from ..plants import MAX_LATENCY_STEPS
from ..sensors import SensorParams
from ..timing import CONTROL_DT_S, CONTROL_RATE_HZ
from . import calibrate_report as report_lib
from . import calibrate_sensor as sensor_lib
from .calibrate_fit import FitData, fit_cell, fit_latencies, levenberg_marquardt, make_objective, theta_bounds
from .calibrate_check import heldout_check
from .calibrate_sim import n_branches_of, theta_names, theta_of
from .identify import IdentifyConfig, identify

__all__ = ["CalibrateConfig", "Calibration", "calibrate", "write_calibration", "check_out_dir",
           "add_arguments", "config_from_args", "main", "CONFIG_CLASS", "OUTPUTS"]

OUTPUTS = ("cell.json", "report.json", "heldout.png", "hysteresis.png", "latency.png", "config.json", "manifest.json")
"""The files `softforce calibrate` writes into its output folder."""


@dataclasses.dataclass(frozen=True)
class CalibrateConfig:
    """Settings of `calibrate`.

    Attributes:
      prior: the cell the log cannot determine is taken from: a name (``study``, ``ideal``) or a cell file.
      cell_name: name of the calibrated cell; none: ``calibrated-`` and the log's file name.
      holdout_fraction: fraction of the trials, the last ones, held out of the fit for the check (0..0.9).
      trial_start: ``relaxed``: each trial starts with the sponge relaxed at the preload (softforce
        collect); ``carry``: the trials ran back to back on one sponge (the study's protocol, rollout_trials).
      rest_s: rest at the preload between trials in carry mode (s); none: the prior's rest_between_trials_s.
      max_latency_steps: largest command latency tried (control periods of 8 ms, 0..7).
      max_relative_se: a fitted parameter whose relative standard error exceeds this is held at the prior.
      prior_spread: the factor (dimensionless) a prior value may be off by (one standard deviation): what a held parameter's
        uncertainty passes on to the fitted ones' intervals.
      lm_iterations: most Levenberg-Marquardt iterations of the final fit.
      latency_iterations: Levenberg-Marquardt iterations per candidate latency (a count, dimensionless).
      identify_steps: Adam steps of the sponge's identification (softforce identify) that starts the fit.
      seed: seed of the noise draws of the held-out check's noise floor.
    """

    prior: str = DEFAULT_CELL
    cell_name: str | None = None
    holdout_fraction: float = 0.2
    trial_start: typing.Literal["relaxed", "carry"] = "relaxed"
    rest_s: float | None = None
    max_latency_steps: int = MAX_LATENCY_STEPS - 1
    max_relative_se: float = 0.3
    prior_spread: float = 2.0
    lm_iterations: int = 40
    latency_iterations: int = 8
    identify_steps: int = 100
    seed: int = 0

    def __post_init__(self):
        check_fields(self)
        load_cell(self.prior)
        if self.trial_start not in ("relaxed", "carry"):
            raise UsageError(f"CalibrateConfig.trial_start must be 'relaxed' or 'carry' (got {self.trial_start!r})")
        if self.cell_name is not None and not self.cell_name.strip():
            raise UsageError("CalibrateConfig.cell_name must be a non-empty name (or none for the default)")
        check_range("CalibrateConfig.holdout_fraction", self.holdout_fraction, 0.0, 0.9)
        if self.rest_s is not None:
            check_range("CalibrateConfig.rest_s", self.rest_s, 0.0, 3600.0)
        check_range("CalibrateConfig.max_latency_steps", self.max_latency_steps, 0, MAX_LATENCY_STEPS - 1)
        check_range("CalibrateConfig.max_relative_se", self.max_relative_se, 0.0, 10.0, low_inclusive=False)
        check_range("CalibrateConfig.prior_spread", self.prior_spread, 1.0, 100.0, low_inclusive=False)
        check_range("CalibrateConfig.lm_iterations", self.lm_iterations, 1, 10000)
        check_range("CalibrateConfig.latency_iterations", self.latency_iterations, 1, 10000)
        check_range("CalibrateConfig.identify_steps", self.identify_steps, 1, 100000)
        check_range("CalibrateConfig.seed", self.seed, 0, 2**32 - 1)


@dataclasses.dataclass(frozen=True, eq=False)
class Calibration:
    """What `calibrate` returns.

    Attributes:
      cell: the calibrated `softforce.cells.Cell`.
      report: the JSON-ready report (``report.json``).
      heldout: arrays of the held-out check for the plots (see `calibrate_report.plot_all`), or None.
    """

    cell: Cell
    report: dict
    heldout: dict | None


def _pad(log: Log):
    sl = log.trial_slices()
    J, T = len(sl), max(s.stop - s.start for _, s in sl)
    V, F, Z = np.zeros((J, T)), np.zeros((J, T)), np.zeros((J, T))
    n = np.zeros(J, np.int64)
    for j, (_, s) in enumerate(sl):
        k = s.stop - s.start
        V[j, :k], F[j, :k], Z[j, :k], n[j] = log.vz_cmd[s], log.fz[s], log.z[s], k
    valid = (np.arange(T)[None, :] >= 1) & (np.arange(T)[None, :] < n[:, None])
    return [tid for tid, _ in sl], V, F, Z, n, valid


def _sub_log(log: Log, rows, V, F, Z, n) -> Log:
    t = np.concatenate([np.arange(n[j]) / log.sample_rate_hz for j in rows])
    cat = lambda A: np.concatenate([A[j, :n[j]] for j in rows])  # noqa: E731
    return Log(t=t, z=cat(Z), fz=cat(F), vz_cmd=cat(V), trial=np.repeat(np.arange(len(rows)), [n[j] for j in rows]),
               sample_rate_hz=log.sample_rate_hz, source=log.source)


def _stage(progress, t0, text):
    if progress:
        print(f"calibrate: {text} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr, flush=True)


def calibrate(log: Log, cfg: CalibrateConfig = CalibrateConfig(), *, progress: bool = False) -> Calibration:
    """Fit the whole cell to a log (see the module docstring); runs in float64.

    Args:
      log: a `softforce.logs.Log` at 125 Hz (`softforce.logformats.read_log_checked`).
      cfg: the `CalibrateConfig`.
      progress: print each stage and its time on stderr.

    Returns:
      `Calibration`.

    Raises:
      UsageError: the log is not at 125 Hz, or its units or signs look wrong (named).
    """
    with jax.enable_x64(True):
        return _calibrate(log, cfg, progress)


def _calibrate(log: Log, cfg: CalibrateConfig, progress: bool) -> Calibration:
    t0 = time.perf_counter()
    prior = load_cell(cfg.prior)
    if abs(float(log.sample_rate_hz) - CONTROL_RATE_HZ) > 1e-6:
        raise UsageError(f"log {log.source} is sampled at {log.sample_rate_hz:g} Hz; calibrate needs the cell's control "
                         f"rate, {CONTROL_RATE_HZ:g} Hz (resample it: softforce convert --rate {CONTROL_RATE_HZ:g})")
    if log.meta.get("vz_cmd_is_measured") is True:
        raise UsageError(f"log {log.source}: its vz_cmd is the measured velocity ({log.meta.get('vz_cmd_source')}), not the "
                         "command; calibrate replays the commands through the cell, so the arm's response and the latency "
                         "cannot show: record the command (ur-rtde target_TCP_speed, the ROS command topic), or fit the "
                         "sponge alone from the position with softforce identify")
    check_conventions(log)  # a Log made in Python has not been through read_log
    tids, V, F, Z, n, valid = _pad(log)
    J = len(tids)
    n_hold = 0 if J < 2 or cfg.holdout_fraction == 0 else min(J - 1, max(1, int(round(cfg.holdout_fraction * J))))
    fit_rows, hold_rows = list(range(J - n_hold)), list(range(J - n_hold, J))
    carry = cfg.trial_start == "carry"
    rest_s = prior.rest_between_trials_s if cfg.rest_s is None else cfg.rest_s
    rest_steps = int(round(rest_s / CONTROL_DT_S)) if carry else 0
    rows = list(range(J)) if carry else fit_rows
    in_fit = np.isin(np.arange(J), fit_rows)[:, None]
    mask_f = (valid & in_fit)[rows]
    nb = n_branches_of(prior)
    names = theta_names(nb)
    prior_theta = theta_of(prior)
    bounds = theta_bounds(nb)
    timing = {}

    # 1. Sensors, model-free.
    resolution, resolution_se = sensor_lib.force_resolution(F[valid])
    sf = max(sensor_lib.highpass_noise_std(F[rows], mask_f), resolution / np.sqrt(12.0), 1e-4)
    sz = max(sensor_lib.highpass_noise_std(Z[rows], mask_f), 1e-8)
    zp = np.pad(Z[rows], ((0, 0), (1, 1)), mode="edge")
    med3 = np.median(np.stack([zp[:, :-2], zp[:, 1:-1], zp[:, 2:]]), axis=0)
    mask_z = mask_f & ~(np.abs(Z[rows] - med3) > 12.0 * sz)
    data = FitData(v=V[rows], fz=F[rows], z=Z[rows], mask_f=mask_f, mask_z=mask_z, n_samples=n[rows], carry=carry,
                   rest_steps=rest_steps)

    # 2. Sponge and preload by the existing identification.
    icfg = IdentifyConfig(n_branches=nb, preload="fit", holdout_fraction=0.0, adam_steps=cfg.identify_steps, lbfgs_steps=0)
    s = prior.sponge
    init = {"k_eq_n_per_m": s["k_eq_n_per_m"], "k_branch_n_per_m": np.asarray(s["k_branch_n_per_m"]),
            "tau_branch_s": np.asarray(s["tau_branch_s"]), "preload_depth_m": prior.preload_depth_m}
    ires = identify(_sub_log(log, fit_rows, V, F, Z, n), icfg, init=init)
    d0_se = (ires.std_errors or {}).get("preload_depth_m")
    id_theta = prior_theta.copy()
    ip = ires.params
    id_theta[3:4 + 2 * nb] = np.log([ip["k_eq_n_per_m"], *ip["k_branch_n_per_m"], *ip["tau_branch_s"]])
    if d0_se is not None and d0_se < cfg.max_relative_se:
        id_theta[-1] = np.log(ip["preload_depth_m"])
    id_theta = np.clip(id_theta, *bounds)
    timing["identify_s"] = time.perf_counter() - t0
    _stage(progress, t0, f"sponge identified (force RMSE {ires.rmse_fit_n:.3g} N from the measured position)")

    base = prior.plant_params().replace(sensor=SensorParams.ideal())
    residuals, lin, cost = make_objective(data, base)
    L_prior = jnp.asarray(prior.latency_steps, jnp.int32)
    args = (sf, sz, jnp.asarray(mask_z))
    start = min((prior_theta, id_theta), key=lambda th: float(cost(jnp.asarray(th), L_prior, *args)))
    free0 = np.ones(len(names), bool)
    held = {}

    # 3. Joint fit at the prior's latency, then the noise weights and spikes from its residuals.
    res = levenberg_marquardt(lambda x: lin(jnp.asarray(x), L_prior, *args), lambda x: cost(jnp.asarray(x), L_prior, *args),
                              start, free0, bounds=bounds, max_iter=cfg.lm_iterations)
    its = res.iterations
    sf, sz, spikes = _noise_weights(residuals, res.x, L_prior, sf, sz, data)
    data = data.with_mask_z(mask_f & ~spikes["spike"])
    args = (sf, sz, jnp.asarray(data.mask_z))
    _stage(progress, t0, "first joint fit at the prior's latency")

    # 4. The latency: every candidate fitted, the smallest residual kept.
    lat_note = None
    scan = fit_latencies(lin, cost, res.x, free0, range(cfg.max_latency_steps + 1), args, bounds=bounds,
                         max_iter=cfg.latency_iterations)
    its += sum(r.iterations for r in scan.values())
    latency_cost = {L_: r.cost for L_, r in scan.items()}
    L = min(latency_cost, key=latency_cost.get)
    spread = max(latency_cost.values()) - latency_cost[L]
    if spread < 3.84:
        lat_note = (f"every latency 0..{cfg.max_latency_steps} fits within a chi-square of {spread:.2f} (< 3.84): the "
                    "commands change too little for the latency to show")
        L = prior.latency_steps
    res = scan.get(L, res)
    timing["latency_s"] = time.perf_counter() - t0
    _stage(progress, t0, f"latency {L} periods")

    # 5. The final fit at that latency, the parameters the log does not determine held at the prior.
    fit = fit_cell(lin, cost, res.x, prior_theta, free0, L, args, bounds=bounds, n_residuals=int(mask_f.sum() + data.mask_z.sum()),
                   max_relative_se=cfg.max_relative_se, prior_spread=cfg.prior_spread, max_iter=cfg.lm_iterations, names=names, latency_cost=latency_cost,
                   iterations=its)
    sf, sz, spikes = _noise_weights(residuals, fit.theta, jnp.asarray(L, jnp.int32), sf, sz, data)
    data = data.with_mask_z(mask_f & ~spikes["spike"])
    args = (sf, sz, jnp.asarray(data.mask_z))
    held.update(fit.held)
    fit = fit_cell(lin, cost, fit.theta, prior_theta, fit.free, L, args, bounds=bounds, n_residuals=int(mask_f.sum() + data.mask_z.sum()),
                   max_relative_se=cfg.max_relative_se, prior_spread=cfg.prior_spread, max_iter=cfg.lm_iterations, names=names, latency_cost=latency_cost,
                   iterations=fit.iterations)
    held.update(fit.held)
    fit, notes = _preload_bound(fit, lin, cost, prior, prior_theta, names, L, args, bounds, held, cfg)
    if lat_note is None:
        fit = _latency_spread(fit, scan, L)
    timing["fit_s"] = time.perf_counter() - t0
    _stage(progress, t0, f"joint fit ({fit.iterations} Jacobians)")

    # 6. Sensors from the residuals.
    sensors = _sensors(residuals, fit.theta, L, data, sf, sz, resolution, resolution_se)
    cell = report_lib.build_cell(prior, fit, names, sensors, L, lat_note, held, cfg, log, rest_s if carry else None)

    # 7. The held-out check: the held-out trials' commands through the calibrated cell.
    heldout, check = None, None
    if hold_rows:
        heldout, check = heldout_check(cell, prior, V, F, Z, n, valid, hold_rows, carry=carry, rest_steps=rest_steps,
                                       seed=cfg.seed)
    timing["total_s"] = time.perf_counter() - t0
    _stage(progress, t0, "held-out check")
    report = report_lib.build_report(log, cfg, prior, cell, fit, names, sensors, L, lat_note, held, ires, check,
                                     fit_rows=[tids[j] for j in fit_rows], hold_rows=[tids[j] for j in hold_rows],
                                     timing=timing, notes=notes)
    return Calibration(cell=cell, report=report, heldout=heldout)


def _latency_spread(fit, scan, L):
    """Widen the fitted parameters' errors by how far their fits at the other latencies of the 95 % set lie.

    The latency is an integer picked by the smallest residual; where another one fits within a
    chi-square of 3.84, the parameters fitted at it (`fit_latencies`) are as plausible, and their
    distance from the final fit is added, in quadrature, to each standard error (`CellFit.se_latency`).
    """
    others = [r.x for L_, r in scan.items() if L_ != L and r.cost - scan[L].cost < 3.84]
    if not others:
        return fit
    spread = np.where(fit.free, np.max(np.abs(np.stack(others) - fit.theta), axis=0), np.nan)
    se = np.sqrt(fit.se**2 + np.where(fit.free, spread, 0.0) ** 2)
    return dataclasses.replace(fit, se=se, se_latency=spread)


def _preload_bound(fit, lin, cost, prior, prior_theta, names, L, args, bounds, held, cfg):
    """The preload shows only through contact loss: if a 1.5x deeper one fits as well, the log bounds it from below.

    Then the prior's preload is kept where it is deeper than that bound (and the rest refitted),
    else the bound stays, reported as a bound. Returns the fit and notes for the report.
    """
    i = len(names) - 1
    if not fit.free[i]:
        return fit, {}
    deeper = fit.theta.copy()
    deeper[i] += np.log(1.5)
    Lj = jnp.asarray(L, jnp.int32)
    if cost(jnp.asarray(deeper), Lj, *args) - fit.cost >= 3.84:
        return fit, {}
    bound = float(np.exp(fit.theta[i]))
    text = (f"the log shows only that the preload is at least {1e3 * bound:.2f} mm: a 1.5x deeper one fits as well "
            "(the tool would never leave the sponge there)")
    if prior.preload_depth_m < bound:
        return fit, {names[i]: f"a lower bound: {text}; the prior's {1e3 * prior.preload_depth_m:.2f} mm is shallower"}
    theta, free = fit.theta.copy(), fit.free.copy()
    theta[i], free[i] = prior_theta[i], False
    held[names[i]] = text
    fit = fit_cell(lin, cost, theta, prior_theta, free, L, args, bounds=bounds, n_residuals=fit.n_residuals,
                   max_relative_se=cfg.max_relative_se, prior_spread=cfg.prior_spread, max_iter=cfg.lm_iterations, names=names,
                   latency_cost=fit.latency_cost, iterations=fit.iterations)
    held.update(fit.held)
    return fit, {}


def _noise_weights(residuals, theta, L, sf, sz, data):
    """Noise standard deviations (N, m) from the residuals at `theta`, and the position spikes."""
    rf, rz, _, _ = (np.asarray(a) for a in residuals(jnp.asarray(theta), L, sf, sz, jnp.asarray(data.mask_f)))
    sf = float(sf * np.sqrt(np.mean(rf[data.mask_f] ** 2)))
    rz_m = rz * sz
    robust = float(1.4826 * np.median(np.abs(rz_m[data.mask_f])))
    spikes = sensor_lib.position_spikes(rz_m, data.mask_f, max(robust, 1e-9))
    keep = data.mask_f & ~spikes["spike"]
    sz = float(np.sqrt(np.mean(rz_m[keep] ** 2))) if keep.any() else sz
    return max(sf, 1e-6), max(sz, 1e-9), spikes


def _sensors(residuals, theta, L, data, sf, sz, resolution, resolution_se) -> dict:
    """The sensor estimates at the final fit (units of the cell file) with their standard errors."""
    m = data.mask_f
    Lj = jnp.asarray(L, jnp.int32)
    rf, rz, f_sim, _ = (np.asarray(a) for a in residuals(jnp.asarray(theta), Lj, sf, sz, jnp.asarray(m)))
    off = np.sum(np.where(m, data.fz - f_sim, 0.0), 1) / np.maximum(m.sum(1), 1)
    mu = f_sim + off[:, None]
    resolution, resolution_se = sensor_lib.force_resolution(data.fz[m], sf) if resolution > 0 else (resolution, resolution_se)
    s_f, s_f_se = sensor_lib.quantized_noise_std(data.fz[m], mu[m], resolution)
    hp = sensor_lib.highpass_noise_std(data.fz, m)
    misfit = None
    if np.isfinite(hp) and s_f > 1.3 * hp:  # the residuals hold more than noise: the model misses part of the force
        misfit = (f"the fit's force residual ({s_f:.3g} N) exceeds the model-free high-pass estimate ({hp:.3g} N) by more "
                  "than 30 %: part of it is the model's error, so the cell takes the high-pass estimate")
        s_f = float(np.sqrt(max(hp**2 - resolution**2 / 12.0, 0.0)))
        s_f_se = s_f / np.sqrt(2 * max(int(m.sum()), 1))
    rz_m = rz * sz
    spikes = sensor_lib.position_spikes(rz_m, m, sz)
    keep = m & ~spikes["spike"]
    n_z = int(keep.sum())
    s_z = float(np.sqrt(np.mean(rz_m[keep] ** 2)))
    rho = sensor_lib.autocorrelation(rf, m)
    colour, colour_text = sensor_lib.noise_colour(rho, int(m.sum()))
    return {"force_noise_std_n": (s_f, s_f_se), "force_resolution_n": (resolution, resolution_se),
            "position_noise_std_m": (s_z, s_z / np.sqrt(2 * max(n_z, 1))), "spikes": spikes,
            "highpass_force_noise_std_n": hp, "force_noise_misfit": misfit,
            "trial_offsets_n": off.tolist(), "force_autocorrelation": rho, "colour": (colour, colour_text),
            "force_rms_n": float(np.sqrt(np.mean((rf * sf)[m] ** 2))), "position_rms_m": s_z,
            "chi2_per_residual": None}


def check_out_dir(out, overwrite: bool) -> None:
    """Refuse an output folder holding another finished run (its ``report.json`` or ``manifest.json``).

    Raises:
      UsageError: naming the folder and the way out (another ``--out`` or ``--overwrite``).
    """
    out = Path(out)
    done = [f for f in ("report.json", "manifest.json") if (out / f).exists()]
    if done and not overwrite:
        raise UsageError(f"output folder {out} holds a finished run ({', '.join(done)}); choose another --out, "
                         "or pass --overwrite to replace it")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file; give a folder")


def write_calibration(out, cal: Calibration, cfg: CalibrateConfig, *, overwrite: bool = False, data=None) -> Path:
    """Write `OUTPUTS` into `out`: everything into a staging folder first, then moved in, ``report.json`` last.

    Args:
      out: the output folder (created).
      cal: what `calibrate` returned.
      cfg: its `CalibrateConfig` (``config.json`` and the manifest).
      overwrite: replace another finished run in `out`.
      data: the log's path, for the manifest.

    Returns:
      The path of ``cell.json``.
    """
    out = Path(out)
    with OutputLock(out):
        check_out_dir(out, overwrite)
        stage = Path(tempfile.mkdtemp(prefix=".calibrate-", dir=out))
        try:
            cal.cell.save(stage / "cell.json")
            load_cell(stage / "cell.json")
            report_lib.plot_all(stage, cal)
            atomic_write_json(stage / "config.json", to_dict(cfg))
            write_manifest(stage, to_dict(cfg) | {"data": None if data is None else str(data)}, seed=cfg.seed)
            atomic_write_json(stage / "report.json", cal.report)
            for name in OUTPUTS:
                os.replace(stage / name, out / name)
        finally:
            shutil.rmtree(stage, ignore_errors=True)
    return out / "cell.json"


def add_arguments(p) -> None:
    """The ``softforce calibrate`` options: ``--data``, ``--out``, ``--overwrite``, ``--sample-rate`` and one per
    `CalibrateConfig` field.

    Examples:
      >>> import argparse
      >>> parser = argparse.ArgumentParser()
      >>> add_arguments(parser)
      >>> args = parser.parse_args(["--data", "log.csv", "--out", "cal", "--prior", "ideal"])
      >>> args.data, args.prior, args.overwrite
      ('log.csv', 'ideal', False)
    """
    p.add_argument("--data", required=True, metavar="CSV",
                   help="log CSV in the softforce schema (t s, z m, fz N, vz_cmd m/s[, trial]) at 125 Hz; "
                        "softforce convert makes one from ur-rtde or ROS recordings")
    p.add_argument("--out", required=True, metavar="DIR", help=f"output folder ({', '.join(OUTPUTS)})")
    p.add_argument("--overwrite", action="store_true", help="replace another finished run in --out")
    p.add_argument("--sample-rate", dest="sample_rate", type=float, default=None, metavar="HZ",
                   help="sample rate (Hz) when the sidecar declares none (default: 125 Hz)")
    add_config_arguments(p, CalibrateConfig)


def config_from_args(args) -> CalibrateConfig:
    """The `CalibrateConfig` of parsed arguments (`softforce.config.from_args`).

    Examples:
      >>> import argparse
      >>> parser = argparse.ArgumentParser()
      >>> add_arguments(parser)
      >>> cfg = config_from_args(parser.parse_args(["--data", "x.csv", "--out", "o", "--cell-name", "lab"]))
      >>> cfg.cell_name, cfg.prior
      ('lab', 'study')
    """
    return from_args(CalibrateConfig, args)


CONFIG_CLASS = CalibrateConfig


def main(args) -> int:
    """``softforce calibrate``: fit the cell to ``args.data`` and write `OUTPUTS` into ``args.out``.

    Args:
      args: the `argparse.Namespace` of a parser set up by `add_arguments`.

    Returns:
      The exit status, 0.
    """
    cfg = config_from_args(args)
    check_out_dir(args.out, args.overwrite)
    log = read_log_checked(args.data, args.sample_rate)
    cal = calibrate(log, cfg, progress=True)
    path = write_calibration(args.out, cal, cfg, overwrite=args.overwrite, data=args.data)
    print(report_lib.summary(cal.report))
    print(f"wrote {path} and the report in {Path(args.out)}/ ({', '.join(OUTPUTS[1:])})")
    return 0
