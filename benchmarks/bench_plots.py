"""Benchmark: the seconds softforce spends drawing its plots, with `softforce.plots.fixed_layout` and
`softforce.plots.plain_log_labels` against matplotlib's ``tight_layout`` and its mathtext log labels (the peer,
measured in the same run on the same data).

Draws `softforce.jobs.report.write_plots` (four 5 x 2 tracking grids and the summary),
`softforce.plots.position_tracking` (collect's 20-trial grid at the default scale), both on synthetic traces of
3300 samples, and `softforce.jobs.sweep_report.heatmaps` (the default sweep's four 8 x 8 heatmaps with log
colour bars, on synthetic MSEs), alternating the two, and prints the median of each.

Usage::

    python benchmarks/bench_plots.py [--rounds 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from softforce import plots
from softforce.jobs import report, sweep, sweep_report
from softforce.jobs.study import CONTROLLERS, SHAPES


def _inputs(n_samples: int = 3300, n_trials: int = 20):
    rng = np.random.default_rng(0)
    t = np.arange(n_samples) * 0.008
    traces = {}
    for c in CONTROLLERS:
        for s in SHAPES:
            for w in ("old", "new"):
                ref = 5.0 + 2.0 * np.sin(0.6 * t)
                traces[f"{c}|{s}|{w}|ref"], traces[f"{c}|{s}|{w}|force"] = ref, ref + rng.normal(0.0, 0.2, n_samples)
                traces[f"{c}|{s}|{w}|contact"] = np.ones(n_samples, bool)
    r = {"plant": "axis", "seeds": 5, "cell": {"name": "study"}}
    for s in SHAPES:
        r[s] = {w: {c: {"mse": 0.1, "mse_std": 0.01, "transition_mean": 20.0, "transition_mean_std": 2.0} for c in CONTROLLERS}
                for w in ("old", "new")}
    rows = [(f"trial {i}", 0.004 * np.sin(t + i), 0.004 * np.sin(t + i) + 1e-4 * rng.standard_normal(n_samples),
             5.0 + rng.standard_normal(n_samples)) for i in range(n_trials)]
    return t, traces, r, rows


def _sweep_inputs():
    cfg = sweep.SweepConfig()
    points = sweep.sweep_points(cfg)
    mse = 10.0 ** np.random.default_rng(1).uniform(-1.5, 2.0, cfg.n_points)
    return cfg, points, {"mse": mse, "status": (mse > 60.0).astype(np.int32)}


def _tight(fig, **_):
    fig.tight_layout()


def _mathtext_labels(fig):
    pass  # matplotlib's own log labels (mathtext) left as they are


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    t, traces, r, rows = _inputs()
    cfg, points, table = _sweep_inputs()
    fixed, plain = plots.fixed_layout, plots.plain_log_labels
    parts = ("report", "collect", "heatmaps")
    times = {"fixed_layout": {p: [] for p in parts}, "tight_layout": {p: [] for p in parts}}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        report.write_plots(out, r, traces)  # warm-up: fonts, imports
        for _ in range(args.rounds):
            for name, layout, labels in (("tight_layout", _tight, _mathtext_labels), ("fixed_layout", fixed, plain)):
                plots.fixed_layout, plots.plain_log_labels = layout, labels  # what plots.save_figure draws with
                t0 = time.perf_counter()
                report.write_plots(out, r, traces)
                t1 = time.perf_counter()
                plots.position_tracking(out / "tracking.png", t, rows, title="collected trials")
                t2 = time.perf_counter()
                sweep_report.heatmaps(out, cfg, points, table)
                times[name]["report"].append(t1 - t0)
                times[name]["collect"].append(t2 - t1)
                times[name]["heatmaps"].append(time.perf_counter() - t2)
        plots.fixed_layout, plots.plain_log_labels = fixed, plain
    med = {k: {p: statistics.median(v) for p, v in d.items()} for k, d in times.items()}
    for part in parts:
        a, b = med["fixed_layout"][part], med["tight_layout"][part]
        print(f"{part:8s} softforce's layout and labels {a:6.2f} s   tight_layout and mathtext {b:6.2f} s   ratio {a / b:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "date": datetime.date.today().isoformat(), "machine": f"{platform.machine()}, CPU", "rounds": args.rounds,
            "seconds": times, "median_s": med}, indent=1))


if __name__ == "__main__":
    main()
