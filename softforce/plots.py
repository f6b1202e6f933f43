"""Plots several commands share: hysteresis loops (force vs depth), position and force tracking.

Each function draws one PNG with unit-labelled axes and writes it atomically
(`softforce._io.atomic_savefig`). Figures are `matplotlib.figure.Figure` objects on the Agg
canvas, so no pyplot state is touched and no display is needed.

Examples:
  >>> import numpy as np, tempfile, pathlib
  >>> t = np.arange(500) * 0.008
  >>> z = 0.004 * np.sin(2 * np.pi * 0.5 * t)
  >>> path = pathlib.Path(tempfile.mkdtemp()) / "loops.png"
  >>> hysteresis(path, [Loop("trial 0", 6.0 + 1e3 * z, 1300 * z)], title="a sponge")
  >>> path.stat().st_size > 0
  True
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._io import atomic_savefig

__all__ = ["Loop", "backend", "fixed_layout", "force_tracking", "hysteresis", "new_figure", "plain_log_labels", "position_tracking",
           "save_figure"]

DEPTH_LABEL = "depth below the undeformed sponge top (mm)"
FORCE_LABEL = "force (N, zeroed at trial start)"


@dataclasses.dataclass(frozen=True)
class Loop:
    """One curve of a hysteresis plot.

    Attributes:
      label: legend text.
      depth_mm: tool depth (mm), shape (T,).
      force_n: force (N), shape (T,).
      style: ``"solid"`` (measured) or ``"dashed"`` (a model's prediction).
      color: a matplotlib colour, or None for the next in the cycle.
    """

    label: str
    depth_mm: np.ndarray
    force_n: np.ndarray
    style: str = "solid"
    color: str | None = None


def new_figure(nrows: int = 1, ncols: int = 1, *, figsize, layout: str | None = None, **subplots_kw):
    """A figure on a canvas of its own and its axes, as ``plt.subplots`` gives them, without pyplot.

    No pyplot state is touched and the process's matplotlib backend is left as it is (an interactive
    session keeps its own); the figure is freed with its last reference. Every softforce PNG is drawn
    on one of these and written by `save_figure`.

    Args:
      nrows: rows of axes.
      ncols: columns of axes.
      figsize: (width, height) in inches.
      layout: a matplotlib layout engine (``"constrained"``) or None (laid out by `save_figure`).
      **subplots_kw: ``Figure.subplots`` options (``sharex``, ``squeeze``, ...).

    Returns:
      ``(fig, axes)``.

    Examples:
      >>> fig, axes = new_figure(2, 3, figsize=(9, 5), squeeze=False)
      >>> axes.shape, type(fig.canvas).__name__
      ((2, 3), 'FigureCanvasAgg')
    """
    Figure, FigureCanvasAgg = backend()
    fig = Figure(figsize=figsize, layout=layout)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, **subplots_kw)


def backend():
    """matplotlib's ``(Figure, FigureCanvasAgg)``, imported on first use (about 1 s: a job may call it early, in the background)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    return Figure, FigureCanvasAgg


def save_figure(fig, path, *, dpi: int = 90, margins_in: dict | None = None, rect=None) -> None:
    """Lay `fig` out and write it to `path` atomically (`softforce._io.atomic_savefig`).

    Args:
      fig: a figure from `new_figure`.
      path: the PNG to write.
      dpi: resolution (dots per inch).
      margins_in: `fixed_layout`'s margins (in) for a grid of axes: no measuring pass. Without them, a
        figure with a layout engine keeps it, and any other gets ``fig.tight_layout(rect=rect)``.
      rect: the part of the figure (0..1 figure coordinates) ``tight_layout`` fits the axes into.

    Examples:
      >>> import pathlib, tempfile
      >>> fig, ax = new_figure(figsize=(4, 3))
      >>> _ = ax.plot([0, 1], [0, 2])
      >>> path = pathlib.Path(tempfile.mkdtemp()) / "line.png"
      >>> save_figure(fig, path)
      >>> path.read_bytes()[1:4]
      b'PNG'
    """
    plain_log_labels(fig)
    if margins_in is not None:
        fixed_layout(fig, **margins_in)
    elif fig.get_layout_engine() is None:
        fig.tight_layout(rect=rect)
    with atomic_savefig(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")


def plain_log_labels(fig) -> None:
    """Label every log-scaled axis of `fig` as plain text (``1e-02``, ``1``, ``10``), not as mathtext (TeX-like powers of ten).

    matplotlib's default log labels are TeX-like strings that its mathtext parser typesets, the
    largest part of drawing a heatmap with a log colour bar (about half of `save_figure`'s time,
    benchmarks/bench_plots.py). The same ticks are labelled, with `matplotlib.ticker.LogFormatter`
    (the major and minor choices of matplotlib's defaults kept); an axis with a formatter of its own
    is left as it is.

    Examples:
      >>> fig, ax = new_figure(figsize=(3, 2))
      >>> ax.set_yscale("log")
      >>> plain_log_labels(fig)
      >>> type(ax.yaxis.get_major_formatter()).__name__
      'LogFormatter'
    """
    from matplotlib.ticker import LogFormatter, LogFormatterSciNotation

    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            if axis.get_scale() != "log":
                continue
            for fmt, setter in ((axis.get_major_formatter(), axis.set_major_formatter),
                                (axis.get_minor_formatter(), axis.set_minor_formatter)):
                if type(fmt) is LogFormatterSciNotation:  # a subclass of LogFormatter: its state carries over
                    plain = LogFormatter()
                    plain.__dict__.update(fmt.__dict__)
                    setter(plain)


def fixed_layout(fig, *, left_in: float = 0.95, right_in: float = 0.15, top_in: float = 0.55, bottom_in: float = 0.5,
                 hspace_in: float = 0.35, wspace_in: float = 0.8) -> None:
    """Margins and gaps of a grid of axes, in inches: what ``fig.tight_layout()`` finds for the tracking grids,
    without its measuring pass (about a quarter of the time to draw a 5 x 2 grid: benchmarks/bench_plots.py).

    Args:
      fig: a figure whose axes form one grid (``fig.subplots``).
      left_in: left margin (in), room for two-line y labels and their ticks.
      right_in: right margin (in).
      top_in: top margin (in), room for a suptitle.
      bottom_in: bottom margin (in), room for the x label.
      hspace_in: gap between rows (in).
      wspace_in: gap between columns (in), room for the right column's y label.

    Examples:
      >>> fig, axes = new_figure(3, 2, figsize=(11, 7.2))
      >>> fixed_layout(fig)
      >>> round(float(fig.subplotpars.left), 4), round(float(fig.subplotpars.top), 4)
      (0.0864, 0.9236)
    """
    w, h = fig.get_size_inches()
    nrows, ncols = fig.axes[0].get_subplotspec().get_topmost_subplotspec().get_gridspec().get_geometry()
    axes_h = (h - top_in - bottom_in - (nrows - 1) * hspace_in) / nrows
    axes_w = (w - left_in - right_in - (ncols - 1) * wspace_in) / ncols
    fig.subplots_adjust(left=left_in / w, right=1 - right_in / w, top=1 - top_in / h, bottom=bottom_in / h,
                        hspace=hspace_in / axes_h, wspace=wspace_in / axes_w)


def hysteresis(path, loops, *, title: str = "", xlabel: str = DEPTH_LABEL, ylabel: str = FORCE_LABEL) -> None:
    """Force against depth, one curve per `Loop`; the start of each measured loop marked.

    Loading and unloading at the same depth give different forces in a viscoelastic sponge: the
    area between the branches is the energy the sponge dissipates per cycle.

    Args:
      path: the PNG to write.
      loops: `Loop` objects (measured loops solid, predictions dashed).
      title: figure title.
      xlabel: x-axis label, with its unit.
      ylabel: y-axis label, with its unit.
    """
    fig, ax = new_figure(figsize=(6.4, 4.8))
    for i, lp in enumerate(loops):
        color = lp.color or f"C{i % 10}"
        dashed = lp.style == "dashed"
        ax.plot(lp.depth_mm, lp.force_n, color=color, lw=1.0 if dashed else 0.8, ls="--" if dashed else "-",
                alpha=1.0 if dashed else 0.8, label=lp.label)
        if not dashed and len(lp.depth_mm):
            ax.plot(lp.depth_mm[0], lp.force_n[0], "o", color=color, ms=4)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title((title + "\n" if title else "") + "hysteresis loops (dot: trial start)", fontsize=9)
    save_figure(fig, path)


def position_tracking(path, t_s, rows, *, title: str = "") -> None:
    """Position reference vs measured position, and the force, against time: one row per trial.

    Args:
      path: the PNG to write.
      t_s: time (s), shape (T,).
      rows: ``(label, z_ref_m, z_m, force_n)`` per trial, each array shape (T,).
      title: figure title.
    """
    fig, axes = new_figure(len(rows), 2, figsize=(11, 2.2 * len(rows) + 0.6), squeeze=False)
    for i, (label, z_ref, z, f) in enumerate(rows):
        a, b = axes[i, 0], axes[i, 1]
        a.plot(t_s, np.asarray(z_ref) * 1e3, "k--", lw=1.0, label="reference")
        a.plot(t_s, np.asarray(z) * 1e3, lw=0.9, label="measured")
        a.set_ylabel(f"{label}\nposition z (mm)")
        a.legend(loc="upper right", fontsize=7)
        b.plot(t_s, f, lw=0.9, color="tab:red")
        b.set_ylabel("force (N)")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    if title:
        fig.suptitle(title, fontsize=10)
    save_figure(fig, path, margins_in={"top_in": 0.45 if title else 0.15})


def force_tracking(path, t_s, rows, *, title: str = "") -> None:
    """Reference vs measured force, and the error, against time: one row per controller setting.

    Args:
      path: the PNG to write.
      t_s: time (s), shape (T,).
      rows: ``(label, force_ref_n, force_n)`` per row, each array shape (T,) (N).
      title: figure title.
    """
    fig, axes = new_figure(len(rows), 2, figsize=(11, 2.2 * len(rows) + 0.6), squeeze=False)
    for i, (label, ref, f) in enumerate(rows):
        ref, f = np.asarray(ref), np.asarray(f)
        a, b = axes[i, 0], axes[i, 1]
        a.plot(t_s, ref, "k--", lw=1.0, label="reference")
        a.plot(t_s, f, lw=0.9, label="measured")
        a.set_ylabel("force (N)")
        a.set_title(label, fontsize=9)
        a.legend(loc="upper right", fontsize=7)
        b.plot(t_s, ref - f, lw=0.8, color="tab:red")
        b.set_ylabel("error F_r - F (N)")
        b.set_title(f"MSE {np.mean((ref - f) ** 2):.3g} N²", fontsize=9)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    if title:
        fig.suptitle(title, fontsize=10)
    save_figure(fig, path, margins_in={"top_in": 0.65 if title else 0.35, "hspace_in": 0.55})  # each row has titles
