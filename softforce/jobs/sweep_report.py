"""What a sweep writes from its metrics: the tidy CSV, the best gains per reference, the heatmaps.

`write_results` writes ``results.csv`` (one row per rollout, the columns listed in
`softforce.jobs.sweep`); `best_gains` is ``summary.json`` (per reference, the gain setting of
lowest mean MSE with no failed rollout); `heatmaps` draws ``heatmap_<shape>_<which>.png``;
`health_lines` names the rollouts that went non-finite or diverged.

Examples:
  >>> import numpy as np
  >>> from softforce.jobs.sweep import SweepConfig
  >>> from softforce.jobs.sweep_eval import sweep_points
  >>> cfg = SweepConfig(controller="P", kp=(1e-3, 2e-3), references=("step/old",), n_seeds=2)
  >>> table = {"mse": np.array([4.0, 2.0, 1.0, 1.0]), "status": np.zeros(4, int)}  # N^2, per rollout
  >>> best_gains(cfg, sweep_points(cfg), table)["step/old"]["kp_mps_per_n"]
  0.002
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..plants.base import STATUS_PROTECTIVE_STOP, describe_status
from ..plots import new_figure, save_figure
from .runner import status_text, write_csv
from .study import parse_reference
from .sweep_eval import METRICS, gain_settings

__all__ = ["CSV_COLUMNS", "write_results", "gain_stats", "best_gains", "heatmaps", "health_lines"]

_INT_METRICS = ("settled_steps", "contact_losses", "status", "stop_step", "first_bad_step")
CSV_COLUMNS = ("index", "controller", "kp_mps_per_n", "ki_mps_per_ns", "reference", "shape", "which",
               "stiffness_scale", "recovery_scale", "seed", *METRICS[:-3], "status", "status_text", "stop_step",
               "first_bad_step")
"""The columns of a sweep's ``results.csv``."""


def write_results(path, cfg, points, table) -> None:
    """Write ``results.csv``: one row per rollout, `CSV_COLUMNS` (empty cells for metrics a row has not).

    Args:
      path: the CSV's path (written atomically).
      cfg: the `softforce.jobs.sweep.SweepConfig`.
      points: `softforce.jobs.sweep_eval.sweep_points`.
      table: the metrics, `softforce.jobs.sweep_eval.METRICS` columns of n_points.
    """
    def rows():
        for i in range(cfg.n_points):
            ref = cfg.references[int(points["reference"][i])]
            shape, which = parse_reference(ref)
            status = int(table["status"][i])
            row = [i, cfg.controller, points["kp"][i], points["ki"][i], ref, shape, which,
                   points["stiffness_scale"][i], points["recovery_scale"][i], int(points["seed"][i])]
            for k in METRICS[:-3]:
                v = table[k][i]
                if k == "settled_steps":
                    row.append("" if v < 0 else int(v))
                else:
                    row.append(int(v) if k in _INT_METRICS else float(v))
            row += [status, status_text(status), int(table["stop_step"][i]), int(table["first_bad_step"][i])]
            yield row

    write_csv(path, CSV_COLUMNS, rows())


def gain_stats(cfg, points, table, ref_i: int):
    """Per gain setting of reference `ref_i`: ``(kp, ki, mean MSE over sponges and seeds (N^2), failed rollouts)``."""
    kp, ki = gain_settings(cfg)
    per = len(cfg.references) * len(cfg.stiffness_scales) * len(cfg.recovery_scales) * cfg.n_seeds
    g = np.arange(cfg.n_points) // per
    sel = points["reference"] == ref_i
    mse = np.zeros(len(kp))
    failed = np.zeros(len(kp), int)
    np.add.at(mse, g[sel], table["mse"][sel])
    np.add.at(failed, g[sel], (table["status"][sel] != 0).astype(int))
    return kp, ki, mse / (per // len(cfg.references)), failed


def best_gains(cfg, points, table) -> dict:
    """``summary.json``: per reference, the best gains (lowest mean MSE with no failed rollout), or None."""
    best = {}
    for r, name in enumerate(cfg.references):
        kp, ki, mse, failed = gain_stats(cfg, points, table, r)
        ok = (failed == 0) & np.isfinite(mse)
        if not ok.any():
            best[name] = None
            continue
        i = int(np.argmin(np.where(ok, mse, np.inf)))
        best[name] = {"kp_mps_per_n": float(kp[i]), "ki_mps_per_ns": float(ki[i]), "mean_mse": float(mse[i]),
                      "gain_settings": int(len(kp)), "gain_settings_with_failures": int((failed > 0).sum())}
    return best


def health_lines(table, most: int = 5) -> list[str]:
    """One line per rollout (the first `most`) whose status holds a NaN, inf or divergence, and where it began."""
    unhealthy = np.flatnonzero(table["status"] & ~STATUS_PROTECTIVE_STOP)
    lines = [f"  rollout {i}: {describe_status(int(table['status'][i]) & ~STATUS_PROTECTIVE_STOP)} first at sample "
             f"{int(table['first_bad_step'][i])}" for i in unhealthy[:most]]
    if len(unhealthy) > most:
        lines.append(f"  ... {len(unhealthy) - most} more with NaN, inf or divergence (status and first_bad_step columns)")
    return lines


def heatmaps(out: Path, cfg, points, table) -> None:
    """``heatmap_<shape>_<which>.png`` per reference: mean MSE over the gains (PI: kp x ki; P: against kp)."""
    from matplotlib.colors import LogNorm

    for r, name in enumerate(cfg.references):
        kp, ki, mse, failed = gain_stats(cfg, points, table, r)
        val = np.where(failed == 0, mse, np.nan)
        fig, ax = new_figure(figsize=(6.4, 5.0))
        finite = val[np.isfinite(val) & (val > 0)]
        norm = LogNorm(finite.min(), finite.max()) if finite.size and finite.min() < finite.max() else None
        if cfg.controller == "P":
            ax.loglog(kp, np.where(np.isfinite(val), val, np.nan), "o-")
            if (failed > 0).any():
                ax.plot(kp[failed > 0], np.full((failed > 0).sum(), np.nanmax(val) if finite.size else 1.0), "rx", label="failed")
            ax.set_xlabel("kp (m/s per N)")
            ax.set_ylabel("mean MSE (N²)")
        elif cfg.n_random:
            sc = ax.scatter(ki, kp, c=np.where(np.isfinite(val), val, np.nan), norm=norm, cmap="viridis", s=30)
            if (failed > 0).any():
                ax.scatter(ki[failed > 0], kp[failed > 0], marker="x", c="red", s=30, label="failed")
            ax.set_xscale("log")
            ax.set_yscale("log")
            fig.colorbar(sc, ax=ax, label="mean MSE (N²)")
            ax.set_xlabel("ki (m/s per N s)")
            ax.set_ylabel("kp (m/s per N)")
        else:
            grid = val.reshape(len(cfg.kp), len(cfg.ki))
            im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis", norm=norm)
            ax.set_xticks(range(len(cfg.ki)), [f"{v:.2g}" for v in cfg.ki], rotation=60, fontsize=7)
            ax.set_yticks(range(len(cfg.kp)), [f"{v:.2g}" for v in cfg.kp], fontsize=7)
            bad = np.argwhere(failed.reshape(grid.shape) > 0)
            if len(bad):
                ax.plot(bad[:, 1], bad[:, 0], "rx", ms=6, label="failed rollouts")
            if np.isfinite(grid).any():
                j = np.unravel_index(np.nanargmin(grid), grid.shape)
                ax.plot(j[1], j[0], "w*", ms=12, label="best")
            fig.colorbar(im, ax=ax, label="mean MSE (N²)")
            ax.set_xlabel("ki (m/s per N s)")
            ax.set_ylabel("kp (m/s per N)")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper left", fontsize=7)
        n_avg = len(cfg.stiffness_scales) * len(cfg.recovery_scales) * cfg.n_seeds
        ax.set_title(f"{cfg.controller}, {name} reference: MSE, mean of {n_avg} sponge x seed rollouts", fontsize=9)
        margins = {"left_in": 0.85, "top_in": 0.35, "bottom_in": 0.55, "right_in": 0.15}  # tight_layout's, without its pass
        if cfg.controller != "P":
            margins |= {"right_in": 0.7} | ({} if cfg.n_random else {"bottom_in": 0.9})  # the colour bar's label; rotated ticks
        save_figure(fig, out / f"heatmap_{name.replace('/', '_')}.png", margins_in=margins)
