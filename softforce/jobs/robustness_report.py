"""What a robustness study writes from its metrics: the tidy CSV, the summary, the plots.

`write_results` writes ``results.csv`` (one row per rollout and controller); `summarize` is
``summary.json`` (median and quartiles per controller, factor value and reference, and how
the learning actor-critic compares with the frozen one), `summary_text` its one-screen
table; `plots` draws ``robustness_<shape>_<which>.png`` (each metric against each factor)
and ``distribution.png`` (ECDF over the joint random sample).

Examples:
  >>> primary_metric("step"), primary_metric("sinusoid")
  ('transition_mean', 'mse')
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..plots import new_figure, save_figure
from .robustness_eval import CONTROLLERS, FACTOR_LABELS, FACTORS
from .runner import status_text, write_csv
from .study import parse_reference

__all__ = ["write_results", "primary_metric", "summarize", "summary_text", "plots"]


def write_results(path: Path, cfg, points, table) -> None:
    """Write ``results.csv``: one row per rollout and controller (controllers outermost).

    Args:
      path: the CSV's path (written atomically).
      cfg: the `softforce.jobs.robustness.RobustnessConfig` (controllers, references).
      points: `softforce.jobs.robustness_eval.robustness_points`.
      table: per controller, its metrics (`softforce.jobs.robustness_eval.METRICS` and
        ``transition_samples``), columns of the points' length.
    """
    n_on = next(iter(table.values()))["transition_samples"].shape[1]
    header = ["index", "controller", "factor", "factor_value", "reference", "shape", "which", "seed",
              "stiffness_scale", "recovery_scale", "latency_steps", "force_noise_std_n",
              "mse", "max_abs_force_error", "transition_mean", *[f"transition_samples_{k + 1}" for k in range(n_on)],
              "settled_steps", "steady_state_mse", "steady_state_samples", "contact_losses", "failed",
              "status", "status_text", "stop_step", "train_status"]
    n = len(points["seed"])
    factor_names = (*FACTORS, "joint")

    def rows():
        idx = 0
        for name in cfg.controllers:
            t = table[name]
            for i in range(n):
                ref = cfg.references[int(points["reference"][i])]
                shape, which = parse_reference(ref)
                step = shape == "step"
                status = int(t["status"][i])
                row = [idx, name, factor_names[int(points["factor"][i])], float(points["factor_value"][i]), ref, shape, which,
                       int(points["seed"][i]), float(points["stiffness_scale"][i]), float(points["recovery_scale"][i]),
                       int(points["latency_steps"][i]), float(points["force_noise_std_n"][i]),
                       float(t["mse"][i]), float(t["max_abs_force_error"][i]), float(t["transition_mean"][i])]
                row += [int(v) if step else "" for v in t["transition_samples"][i]]
                row += [int(t["settled_steps"][i]) if step else "", float(t["steady_state_mse"][i]),
                        int(t["steady_state_samples"][i]) if step else "", int(t["contact_losses"][i]), int(status != 0),
                        status, status_text(status), int(t["stop_step"][i]),
                        "" if t["train_status"][i] < 0 else int(t["train_status"][i])]
                yield row
                idx += 1

    write_csv(path, header, rows())


def _quart(x) -> dict:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if not x.size:
        return {"median": None, "q1": None, "q3": None}
    q1, med, q3 = np.quantile(x, [0.25, 0.5, 0.75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3)}


def primary_metric(shape: str) -> str:
    """The metric a shape is judged by: the mean transition (samples) on steps, the MSE (N^2) on sinusoids."""
    return "transition_mean" if shape == "step" else "mse"


def summarize(cfg, points, table) -> dict:
    """Median and quartiles of MSE (and, on steps, the mean transition) per reference, controller, factor and value.

    Returns:
      ``{"references": {ref: {controller: {factor: [{"value", "n", "mse", "transition_mean",
      "failed_fraction", "contact_loss_rollouts"}], "joint": {...}}}}, "ac_adaptation":
      {ref: {"joint": {...}, factor: [...]}}}``: the adaptation entries compare ``AC`` with
      ``AC-frozen`` row by row (same cell, seed and trained weights): the fraction of rows where
      learning on scored better (lower MSE, or shorter mean transition on steps), and the median
      ratio online / frozen.
    """
    res = {"references": {}, "ac_adaptation": {}, "controllers": list(cfg.controllers), "factors": list(FACTORS),
           "rollouts_per_controller": int(len(points["seed"]))}

    def stats(t, sel, shape):
        d = {"n": int(sel.sum()), "mse": _quart(t["mse"][sel]),
             "failed_fraction": float(np.mean(t["status"][sel] != 0)) if sel.any() else None,
             "contact_loss_rollouts": int(np.sum(t["contact_losses"][sel] > 0))}
        if shape == "step":
            d["transition_mean"] = _quart(t["transition_mean"][sel])
        return d

    for r, ref in enumerate(cfg.references):
        shape = parse_reference(ref)[0]
        on_ref = points["reference"] == r
        per = {}
        for name in cfg.controllers:
            t = table[name]
            entry = {}
            for fi, factor in enumerate(FACTORS):
                sel_f = on_ref & (points["factor"] == fi)
                vals = sorted(set(points["factor_value"][sel_f].tolist()))
                entry[factor] = [{"value": v} | stats(t, sel_f & (points["factor_value"] == v), shape) for v in vals]
            sel_j = on_ref & (points["factor"] == len(FACTORS))
            if sel_j.any():
                entry["joint"] = stats(t, sel_j, shape)
            per[name] = entry
        res["references"][ref] = per
        if "AC" in cfg.controllers and "AC-frozen" in cfg.controllers:
            m = primary_metric(shape)
            a, b = table["AC"][m], table["AC-frozen"][m]

            def adapt(sel):
                ok = sel & np.isfinite(a) & np.isfinite(b)
                if not ok.any():
                    return {"n": 0, "online_better_fraction": None, "median_ratio_online_over_frozen": None}
                ratio = a[ok] / np.maximum(b[ok], 1e-12)
                return {"n": int(ok.sum()), "metric": m, "online_better_fraction": float(np.mean(a[ok] < b[ok])),
                        "median_ratio_online_over_frozen": float(np.median(ratio))}

            ad = {"all_rows": adapt(on_ref)}
            for fi, factor in enumerate(FACTORS):
                sel_f = on_ref & (points["factor"] == fi)
                ad[factor] = [{"value": v} | adapt(sel_f & (points["factor_value"] == v))
                              for v in sorted(set(points["factor_value"][sel_f].tolist()))]
            if (on_ref & (points["factor"] == len(FACTORS))).any():
                ad["joint"] = adapt(on_ref & (points["factor"] == len(FACTORS)))
            res["ac_adaptation"][ref] = ad
    return res


def _g(x, fmt=".3g"):
    return "-" if x is None else format(x, fmt)


def summary_text(s: dict) -> str:
    """A one-screen table: per reference and controller, the nominal median, the worst curve median and the joint quartiles."""
    lines = []
    for ref, per in s["references"].items():
        m = "transition_mean" if ref.startswith("step") else "mse"
        unit = "samples" if m == "transition_mean" else "N^2"
        lines.append(f"{ref}: {m} ({unit}); nominal median | worst curve median (factor=value) | joint median [q1, q3] | joint failed")
        for name, e in per.items():
            nominal = next((p for p in e["stiffness"] if p["value"] == 1.0), None)
            worst = max(((p[m]["median"], f, p["value"]) for f in FACTORS for p in e[f] if p[m]["median"] is not None),
                        default=(None, "-", 0))
            j = e.get("joint")
            jtxt = f"{_g(j[m]['median'])} [{_g(j[m]['q1'])}, {_g(j[m]['q3'])}] | {j['failed_fraction']:.0%}" if j else "-"
            lines.append(f"  {name:9s} {_g(nominal[m]['median'] if nominal else None):>9s} | "
                         f"{_g(worst[0]):>9s} ({worst[1]}={_g(worst[2])}) | {jtxt}")
        ad = s["ac_adaptation"].get(ref)
        if ad:
            a = ad["all_rows"]
            lines.append(f"  AC online vs frozen: online better in {_g(a['online_better_fraction'], '.0%')} of {a['n']} paired rows, "
                         f"median ratio online/frozen {_g(a['median_ratio_online_over_frozen'])}")
    return "\n".join(lines)


def _quantiles(x) -> list[float]:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return np.quantile(x, [0.25, 0.5, 0.75]).tolist() if x.size else [np.nan] * 3


def plots(out: Path, cfg, points, table, nominal: dict) -> None:
    """``robustness_<shape>_<which>.png`` per reference and ``distribution.png`` (the joint sample's ECDF).

    Args:
      out: the output folder.
      cfg: the `softforce.jobs.robustness.RobustnessConfig`.
      points: `softforce.jobs.robustness_eval.robustness_points`.
      table: per controller, its metrics.
      nominal: the nominal value of each factor (a dotted line).
    """
    colors = dict(zip(CONTROLLERS, ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")))
    styles = {"AC-frozen": "--"}
    for r, ref in enumerate(cfg.references):
        shape, which = parse_reference(ref)
        m = primary_metric(shape)
        ylabel = "mean transition (samples)" if m == "transition_mean" else "force MSE (N²)"
        fig, axes = new_figure(2, len(FACTORS), figsize=(4.2 * len(FACTORS), 6.4), sharex="col",
                               gridspec_kw={"height_ratios": [3, 1]})
        for fi, factor in enumerate(FACTORS):
            ax, axf = axes[0, fi], axes[1, fi]
            sel = (points["reference"] == r) & (points["factor"] == fi)
            vals = np.asarray(sorted(set(points["factor_value"][sel].tolist())))
            for name in cfg.controllers:
                y, st = table[name][m], table[name]["status"]
                q = np.asarray([_quantiles(y[sel & (points["factor_value"] == v)]) for v in vals])
                fail = [np.mean(st[sel & (points["factor_value"] == v)] != 0) for v in vals]
                ax.plot(vals, q[:, 1], styles.get(name, "-"), marker="o", ms=3, color=colors[name], label=name)
                ax.fill_between(vals, q[:, 0], q[:, 2], color=colors[name], alpha=0.15, lw=0)
                axf.plot(vals, fail, styles.get(name, "-"), marker=".", color=colors[name])
            for a in (ax, axf):
                a.axvline(nominal[factor], color="0.6", lw=0.8, ls=":")
                if factor == "recovery":
                    a.set_xscale("log")
                    a.minorticks_off()
                    a.set_xticks(vals, [f"{v:.2g}" for v in vals])
            ax.set_yscale("log")
            ax.set_title(factor)
            axf.set_xlabel(FACTOR_LABELS[factor])
            axf.set_ylim(-0.05, 1.05)
            if fi == 0:
                ax.set_ylabel(ylabel)
                axf.set_ylabel("failed fraction")
        handles, labels = axes[0, 0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8, frameon=False)
        fig.suptitle(f"Robustness, {shape} {which} reference ({cfg.plant} plant, {cfg.n_seeds} seeds per point): "
                     f"median and quartile band; dotted: nominal cell", fontsize=10)
        save_figure(fig, out / f"robustness_{shape}_{which}.png", rect=(0, 0.04, 1, 1))
    joint = points["factor"] == len(FACTORS)
    if not joint.any():
        return
    fig, axes = new_figure(1, len(cfg.references), figsize=(4.4 * len(cfg.references), 3.8), squeeze=False)
    for r, ref in enumerate(cfg.references):
        shape = parse_reference(ref)[0]
        m = primary_metric(shape)
        ax = axes[0, r]
        sel = joint & (points["reference"] == r)
        for name in cfg.controllers:
            y = np.sort(table[name][m][sel])
            y = y[np.isfinite(y)]
            if not y.size:
                continue
            ax.step(y, np.arange(1, y.size + 1) / y.size, where="post", ls=styles.get(name, "-"), color=colors[name], label=name)
        ax.set_xscale("log")
        ax.set_xlabel("mean transition (samples)" if m == "transition_mean" else "force MSE (N²)")
        ax.set_ylabel("fraction of cells")
        ax.set_title(f"{ref}: {int(sel.sum())} random cells", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="lower right")
    fig.suptitle("ECDF over the joint random sample (stiffness, recovery, latency, noise drawn together)", fontsize=10)
    save_figure(fig, out / "distribution.png")
