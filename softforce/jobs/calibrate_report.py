"""The calibrated cell, the report and the plots of `softforce calibrate`.

`build_cell` turns a fit into a cell file (each field's ``sources`` entry says whether the log
or the prior gave it, and how well the log determines it); `build_report` gathers every
parameter with its standard error, 95 % interval and source, the latency profile, the
residuals, the held-out check and what the log cannot show; `plot_all` draws ``heldout.png``
(measured and simulated force and position on the held-out trials), ``hysteresis.png``
(force against depth, measured and simulated; the measured position despiked by a median of 3) and ``latency.png`` (the residual of each
candidate latency); `summary` is the command's printout.

Examples:
  >>> band_power_above(np.sin(2 * np.pi * 5.0 * np.arange(1000) / 125.0), 2.0, 125.0) > 0.99
  True
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .. import plots
from ..cells import FIELDS, Cell
from ..config import to_dict
from .calibrate_sim import THETA_UNITS, theta_of

__all__ = ["build_cell", "build_report", "plot_all", "summary", "band_power_above", "WEAK_RELATIVE_SE"]

WEAK_RELATIVE_SE = 0.1
"""A fitted parameter with a relative standard error above this is reported as weakly determined."""
_Z95 = 1.959964


def band_power_above(v, f_hz: float, rate_hz: float) -> float:
    """Fraction of the variance of `v` (rows: trials) at frequencies above `f_hz`.

    Args:
      v: a signal, shape (..., T).
      f_hz: the frequency (Hz).
      rate_hz: its sample rate (Hz).
    """
    v = np.atleast_2d(np.asarray(v, np.float64))
    v = v - v.mean(-1, keepdims=True)
    p = np.abs(np.fft.rfft(v, axis=-1)) ** 2
    f = np.fft.rfftfreq(v.shape[-1], 1.0 / rate_hz)
    total = p[..., 1:].sum()
    return float(p[..., f > f_hz].sum() / total) if total > 0 else 0.0


def _hint(name: str, cell: Cell, v, rate_hz: float, trial_s: float) -> str:
    a = cell.arm
    if name.startswith("arm."):
        fn = math.sqrt(a["stiffness_n_per_m"] / a["mass_kg"]) / (2 * math.pi)
        share = band_power_above(v, fn / 3.0, rate_hz)
        return (f"the arm's servo acts near {fn:.1f} Hz and {share:.1%} of the commands' variance lies above {fn / 3:.1f} Hz; "
                "record faster commands (e.g. softforce collect --frequency-range-hz 0.03,4)")
    if name.startswith("sponge.tau_branch_s") or name.startswith("sponge.k_branch_n_per_m"):
        i = int(name.split("[")[1].rstrip("]"))
        tau = cell.sponge["tau_branch_s"][i]
        return (f"branch {i} (time constant {tau:.3g} s) shows only where the depth changes on that time scale; "
                f"the trials last {trial_s:.1f} s")
    if name == "preload_depth_m":
        return ("the tool never left the sponge: while in contact the zeroed force does not depend on the preload depth "
                "(a log with contact loss determines it)")
    return "the log does not excite it"


def _clip(field: str, value: float):
    lo, hi, integer = FIELDS[field]
    v = min(max(float(value), lo), hi)
    return (int(round(v)) if integer else v), v != float(value)


def build_cell(prior, fit, names, sensors, latency, latency_note, held, cfg, log, rest_s) -> Cell:
    """The calibrated cell: the fit's parameters, the sensors' estimates, the rest from `prior`.

    Args:
      prior: the prior `Cell`.
      fit: the `calibrate_fit.CellFit`.
      names: the fit's parameter names (`calibrate_sim.theta_names`).
      sensors: the sensor estimates (``calibrate._sensors``).
      latency: the latency (control periods).
      latency_note: why the latency is the prior's, or None.
      held: parameter name -> why the prior's value was kept.
      cfg: the `calibrate.CalibrateConfig`.
      log: the `softforce.logs.Log`.
      rest_s: the rest between trials given for carry mode (s), or None (the prior's).
    """
    d = prior.to_dict()
    vals = np.exp(fit.theta)
    nb = len(d["sponge"]["tau_branch_s"])
    src = {}
    fitted = {nm: float(v) for nm, v in zip(names, vals)}
    for nm, v in fitted.items():
        src[nm] = (f"prior {prior.name}: {held[nm]}" if nm in held else
                   f"fitted to {Path(log.source).name} (standard error {fit.se[names.index(nm)]:.1%})")
    d["arm"] = {k: fitted[f"arm.{k}"] for k in ("mass_kg", "stiffness_n_per_m", "damping_ns_per_m")}
    d["sponge"] = {"k_eq_n_per_m": fitted["sponge.k_eq_n_per_m"],
                   "k_branch_n_per_m": [fitted[f"sponge.k_branch_n_per_m[{i}]"] for i in range(nb)],
                   "tau_branch_s": [fitted[f"sponge.tau_branch_s[{i}]"] for i in range(nb)]}
    d["preload_depth_m"] = fitted["preload_depth_m"]
    d["latency_steps"] = int(latency)
    src["latency_steps"] = (f"prior {prior.name}: {latency_note}" if latency_note else
                            f"fitted to {Path(log.source).name}: the latency with the smallest residual")
    sp = sensors["spikes"]
    sensor = dict(d["sensor"])
    sensor["force_noise_std_n"] = sensors["force_noise_std_n"][0]
    sensor["force_resolution_n"] = sensors["force_resolution_n"][0]
    sensor["position_noise_std_m"] = sensors["position_noise_std_m"][0]
    sensor["position_spike_prob"] = sp["prob"]
    for k in ("force_noise_std_n", "force_resolution_n", "position_noise_std_m", "position_spike_prob"):
        src[f"sensor.{k}"] = f"from the residuals of {Path(log.source).name}"
    if sp["count"]:
        sensor["position_spike_m"] = sp["magnitude_m"]
        src["sensor.position_spike_m"] = f"mean size of the {sp['count']} position spikes of {Path(log.source).name}"
    else:
        src["sensor.position_spike_m"] = f"prior {prior.name}: the log has no position spike to measure"
    for k, v in list(sensor.items()):
        sensor[k], clipped = _clip(f"sensor.{k}", v)
        if clipped:
            src[f"sensor.{k}"] += f" (clipped to the allowed range from {v:g})"
    d["sensor"] = sensor
    if rest_s is not None:
        d["rest_between_trials_s"] = float(rest_s)
        src["rest_between_trials_s"] = "given (CalibrateConfig.rest_s): the fit does not estimate it"
    else:
        src["rest_between_trials_s"] = f"prior {prior.name}: a log does not show the rest between its trials"
    src["noise colour"] = sensors["colour"][1]
    d["name"] = cfg.cell_name or f"calibrated-{Path(log.source).stem}"
    d["description"] = (f"calibrated by softforce calibrate from {log.source} ({log.n_samples} samples, "
                        f"{len(log.trial_ids)} trials); what the log cannot show is from the {prior.name} cell")
    d["sources"] = src
    return Cell.from_dict(d, where="the calibrated cell")


def _entry(value, unit, source, *, se_rel=None, se_abs=None, prior=None, note=None):
    e = {"value": value, "unit": unit, "source": source}
    if se_rel is not None and np.isfinite(se_rel):
        e["std_relative"] = float(se_rel)
        e["ci95"] = [float(value * math.exp(-_Z95 * se_rel)), float(value * math.exp(_Z95 * se_rel))]
    elif se_abs is not None and np.isfinite(se_abs):
        e["std"] = float(se_abs)
        e["ci95"] = [float(max(value - _Z95 * se_abs, 0.0)), float(value + _Z95 * se_abs)]
    if prior is not None:
        e["prior_value"] = prior
    if note:
        e["note"] = note
    return e


def build_report(log, cfg, prior, cell, fit, names, sensors, latency, latency_note, held, ires, check, *, fit_rows,
                 hold_rows, timing, notes=None) -> dict:
    """The JSON-ready report (``report.json``); see the module docstring of `softforce.jobs.calibrate`."""
    v = log.vz_cmd
    trial_s = log.n_samples / max(len(log.trial_ids), 1) / float(log.sample_rate_hz)
    pv = np.exp(theta_of(prior))
    params, cannot = {}, []
    for i, nm in enumerate(names):
        unit = THETA_UNITS[nm.split("[")[0]]
        val = float(np.exp(fit.theta[i]))
        if nm in held or not fit.free[i]:
            why = held.get(nm, "not fitted")
            note = f"held at the prior: {why}; {_hint(nm, prior, v, log.sample_rate_hz, trial_s)}"
            data_se = fit.se_all[i]
            if np.isfinite(data_se):
                note += f" (with everything else fitted, the log would give it to +-{data_se:.0%})"
            params[nm] = _entry(val, unit, "prior", prior=float(pv[i]), note=note)
            cannot.append(f"{nm}: {note}")
        else:
            note = (notes or {}).get(nm)
            if fit.se[i] > WEAK_RELATIVE_SE:
                inherited = fit.se_held[i] if np.isfinite(fit.se_held[i]) else 0.0
                from_lat = fit.se_latency[i] if fit.se_latency is not None and np.isfinite(fit.se_latency[i]) else 0.0
                part = (f", of which +-{inherited:.0%} from the parameters held at the prior" if inherited > 0.5 * fit.se[i] else
                        f", of which +-{from_lat:.0%} from the other latencies of the 95 % set" if from_lat > 0.5 * fit.se[i] else "")
                note = ((note + "; ") if note else "") + (f"weakly determined (+-{fit.se[i]:.0%}{part}): "
                                                          f"{_hint(nm, prior, v, log.sample_rate_hz, trial_s)}")
            params[nm] = _entry(val, unit, "log", se_rel=float(fit.se[i]), prior=float(pv[i]), note=note)
            params[nm]["std_relative_fit"] = float(fit.se_stat[i])
            if np.isfinite(fit.se_held[i]) and fit.se_held[i] > 0:
                params[nm]["std_relative_from_held"] = float(fit.se_held[i])
            if fit.se_latency is not None and np.isfinite(fit.se_latency[i]):
                params[nm]["std_relative_from_latency"] = float(fit.se_latency[i])
    lat = {"value": int(latency), "unit": "control periods (8 ms)", "source": "prior" if latency_note else "log",
           "prior_value": prior.latency_steps}
    if fit.latency_cost:
        best = min(fit.latency_cost.values())
        delta = {str(k): float(c - best) for k, c in sorted(fit.latency_cost.items())}
        lat["delta_chi2"] = delta
        lat["ci95"] = [int(k) for k, dv in delta.items() if dv < 3.84]
        lat["note"] = ("latencies whose fit is within a chi-square of 3.84 of the best form the 95 % confidence set"
                       + (f"; {latency_note}" if latency_note else ""))
    elif latency_note:
        lat["note"] = latency_note
    if latency_note:
        cannot.append(f"latency_steps: {latency_note}")
    params["latency_steps"] = lat
    sf, sf_se = sensors["force_noise_std_n"]
    params["sensor.force_noise_std_n"] = _entry(sf, "N", "log", se_abs=sf_se, prior=prior.sensor["force_noise_std_n"],
                                                note=sensors["force_noise_misfit"] or
                                                ("maximum likelihood under the resolution's grid; model-free check from "
                                                 f"second differences: {sensors['highpass_force_noise_std_n']:.4g} N"))
    r, r_se = sensors["force_resolution_n"]
    params["sensor.force_resolution_n"] = _entry(r, "N", "log", se_abs=r_se, prior=prior.sensor["force_resolution_n"],
                                                 note="spacing of the distinct force values" if r > 0 else
                                                 "the force values lie on no grid coarser than a twentieth of the noise")
    sz, sz_se = sensors["position_noise_std_m"]
    params["sensor.position_noise_std_m"] = _entry(sz, "m", "log", se_abs=sz_se, prior=prior.sensor["position_noise_std_m"])
    sp = sensors["spikes"]
    e = _entry(sp["prob"], "1/sample", "log", prior=prior.sensor["position_spike_prob"],
               note=f"{sp['count']} spikes (> {8:g} standard deviations) in the position residual; Wilson interval")
    e["ci95"] = sp["prob_ci95"]
    params["sensor.position_spike_prob"] = e
    if sp["count"]:
        params["sensor.position_spike_m"] = _entry(sp["magnitude_m"], "m", "log", se_abs=sp["magnitude_se_m"],
                                                   prior=prior.sensor["position_spike_m"])
    else:
        params["sensor.position_spike_m"] = _entry(cell.sensor["position_spike_m"], "m", "prior",
                                                   prior=prior.sensor["position_spike_m"], note="no spike in the log")
        cannot.append("sensor.position_spike_m: the log has no position spike to measure; the prior's value is kept")
    params["rest_between_trials_s"] = _entry(cell.rest_between_trials_s, "s", "prior" if cfg.rest_s is None else "given",
                                             prior=prior.rest_between_trials_s,
                                             note="a log does not show the rest between its trials")
    cannot.append("rest_between_trials_s: a log does not show the rest between its trials; "
                  + ("the prior's value is kept" if cfg.rest_s is None else "the given rest_s is used"))
    colour, colour_text = sensors["colour"]
    if colour != "white":
        cannot.append(f"noise colour: {colour_text}")
    n_res = fit.n_residuals
    return {
        "data": str(log.source), "samples": log.n_samples, "trials": len(log.trial_ids), "fit_trials": fit_rows,
        "heldout_trials": hold_rows, "prior": prior.name, "cell": cell.name, "trial_start": cfg.trial_start,
        "parameters": params,
        "cannot_show": cannot,
        "residuals": {"force_rms_n": sensors["force_rms_n"], "position_rms_m": sensors["position_rms_m"],
                      "chi2": fit.cost, "residuals_counted": n_res, "chi2_per_residual": fit.cost / max(n_res, 1),
                      "per_trial_force_offset_n": sensors["trial_offsets_n"],
                      "per_trial_force_offset_std_n": float(np.std(sensors["trial_offsets_n"], ddof=1))
                      if len(sensors["trial_offsets_n"]) > 1 else None,
                      "force_autocorrelation_lag1_5": sensors["force_autocorrelation"],
                      "noise_colour": colour, "noise_colour_note": colour_text},
        "heldout": check if check is not None else {"note": "no held-out trial: the log has one trial (or holdout_fraction 0)"},
        "identify": {"params": ires.params, "std_errors": ires.std_errors, "force_rmse_n": ires.rmse_fit_n,
                     "note": "the sponge fitted to the measured position (softforce identify); it starts the joint fit"},
        "jacobians": fit.iterations, "timing_s": timing, "config": to_dict(cfg),
    }


def summary(report: dict) -> str:
    """A few lines on the calibration for the command's printout."""
    p = report["parameters"]
    lines = [f"calibrated cell {report['cell']!r} from {report['samples']} samples ({report['trials']} trials), "
             f"prior {report['prior']!r}, {report['timing_s']['total_s']:.1f} s"]
    for nm, e in p.items():
        ci = e.get("ci95")
        ci_txt = (f" [{ci[0]:.4g}, {ci[1]:.4g}]" if ci and not isinstance(ci[0], int) else
                  f" {{{', '.join(map(str, ci))}}}" if ci else "")
        lines.append(f"  {nm:32s} {e['value']:<12.5g}{ci_txt} ({e['source']})")
    h = report["heldout"]
    if "force_rmse_n" in h:
        lines.append(f"held-out: force RMSE {h['force_rmse_n']:.4g} N (sensor noise alone {h['noise_floor_force_rmse_n']:.4g} N, "
                     f"prior cell {h['prior_force_rmse_n']:.4g} N); position RMSE {h['position_rmse_m'] * 1e3:.4g} mm")
    for text in report["cannot_show"]:
        lines.append(f"  not from the log: {text}")
    return "\n".join(lines)


def plot_all(out: Path, cal) -> None:
    """Write ``heldout.png``, ``hysteresis.png`` and ``latency.png`` of a `calibrate.Calibration` into `out`."""
    out = Path(out)
    h, rep = cal.heldout, cal.report
    k = 0 if h is None else min(len(h["trials"]), 3)
    fig, ax = plots.new_figure(max(2 * k, 1), 1, figsize=(10, 2.2 * max(2 * k, 1)), squeeze=False)
    if h is None:
        ax[0, 0].text(0.5, 0.5, "no held-out trial (the log has one trial)", ha="center", va="center")
    for i in range(k):
        n = int(h["n"][i])
        t = h["t_s"][:n]
        a, b = ax[2 * i, 0], ax[2 * i + 1, 0]
        a.plot(t, h["fz"][i, :n], lw=0.5, color="0.55", label="measured")
        a.plot(t, h["f_sim"][i, :n], lw=0.9, color="tab:blue", label="calibrated cell")
        a.plot(t, h["f_prior"][i, :n], lw=0.7, color="tab:orange", ls="--", label=f"prior ({rep['prior']})")
        a.set_ylabel(f"trial {h['trials'][i]}\nforce (N)")
        a.legend(loc="upper right", fontsize=7)
        b.plot(t, 1e3 * h["z"][i, :n], lw=0.5, color="0.55", label="measured")
        b.plot(t, 1e3 * h["z_sim"][i, :n], lw=0.9, color="tab:blue", label="calibrated cell")
        b.set_ylabel("position (mm)")
        b.legend(loc="upper right", fontsize=7)
    ax[-1, 0].set_xlabel("time (s)")
    c = rep["heldout"]
    if "force_rmse_n" in c:
        fig.suptitle(f"held-out replay of the commands: force RMSE {c['force_rmse_n']:.3g} N (noise alone "
                     f"{c['noise_floor_force_rmse_n']:.3g} N), position RMSE {1e3 * c['position_rmse_m']:.3g} mm", fontsize=9)
    plots.save_figure(fig, out / "heldout.png")
    d0_mm = 1e3 * cal.cell.preload_depth_m
    loops = []
    for i in range(k):
        n = int(h["n"][i])
        zp = np.pad(h["z"][i, :n], 1, mode="edge")
        z_clean = np.median(np.stack([zp[:-2], zp[1:-1], zp[2:]]), axis=0)  # the position sensor's isolated spikes out
        loops += [plots.Loop(f"trial {h['trials'][i]}: measured", d0_mm + 1e3 * z_clean, h["fz"][i, :n], color=f"C{i}"),
                  plots.Loop(f"trial {h['trials'][i]}: calibrated cell", d0_mm + 1e3 * h["z_sim"][i, :n], h["f_sim"][i, :n],
                             "dashed", color=f"C{i}")]
    if not loops:
        loops = [plots.Loop("no held-out trial", np.array([d0_mm]), np.array([0.0]))]
    plots.hysteresis(out / "hysteresis.png", loops, title=f"held-out trials (depth = preload {d0_mm:.2f} mm + z)")
    fig, ax = plots.new_figure(1, 1, figsize=(5, 3.2), squeeze=False)
    delta = rep["parameters"]["latency_steps"].get("delta_chi2")
    if delta:
        xs = [int(x) for x in delta]
        ax[0, 0].bar(xs, [max(delta[str(x)], 1e-3) for x in xs], color="tab:blue")
        ax[0, 0].axhline(3.84, color="k", lw=0.8, ls="--", label="95 % (3.84)")
        ax[0, 0].set_yscale("log")
        ax[0, 0].legend(fontsize=7)
    else:
        ax[0, 0].text(0.5, 0.5, "latency not fitted", ha="center", va="center")
    ax[0, 0].set_xlabel("command latency (control periods of 8 ms)")
    ax[0, 0].set_ylabel("chi-square above the best")
    plots.save_figure(fig, out / "latency.png")
