"""Benchmark: the seconds a reproduce spends drawing its tracking plots, with `softforce.plots.fixed_layout`
against matplotlib's ``tight_layout`` (its peer, measured in the same run on the same data).

Draws `softforce.jobs.report.write_plots` (four 5 x 2 tracking grids and the summary) and
`softforce.plots.position_tracking` (collect's 20-trial grid at the default scale) on synthetic traces of
3300 samples, alternating the two layouts, and prints the median of each.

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
from softforce.jobs import report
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


def _tight(fig, **_):
    fig.tight_layout()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    t, traces, r, rows = _inputs()
    fixed = plots.fixed_layout
    times = {"fixed_layout": {"report": [], "collect": []}, "tight_layout": {"report": [], "collect": []}}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        report.write_plots(out, r, traces)  # warm-up: fonts, imports
        for _ in range(args.rounds):
            for name, layout in (("tight_layout", _tight), ("fixed_layout", fixed)):
                plots.fixed_layout = layout  # what plots.save_figure lays every grid out with
                t0 = time.perf_counter()
                report.write_plots(out, r, traces)
                t1 = time.perf_counter()
                plots.position_tracking(out / "tracking.png", t, rows, title="collected trials")
                times[name]["report"].append(t1 - t0)
                times[name]["collect"].append(time.perf_counter() - t1)
        plots.fixed_layout = fixed
    med = {k: {p: statistics.median(v) for p, v in d.items()} for k, d in times.items()}
    for part in ("report", "collect"):
        a, b = med["fixed_layout"][part], med["tight_layout"][part]
        print(f"{part:8s} fixed_layout {a:6.2f} s   tight_layout {b:6.2f} s   ratio {a / b:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "date": datetime.date.today().isoformat(), "machine": f"{platform.machine()}, CPU", "rounds": args.rounds,
            "seconds": times, "median_s": med}, indent=1))


if __name__ == "__main__":
    main()
