"""The summary figures of docs/reproduction.md, drawn from the stored results JSON of each run.

The same bar chart as the ``summary.png`` that ``softforce reproduce`` writes; run from the repository top:
``python docs/results/plot_summary.py``.
"""

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from softforce.reproduce import CONTROLLERS

HERE = Path(__file__).parent


def plot(results_json: Path, out_png: Path, title: str) -> None:
    r = json.loads(results_json.read_text())
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    x = np.arange(len(CONTROLLERS))
    for j, which in enumerate(("old", "new")):
        axes[0].bar(x + 0.4 * j, [r["sinusoid"][which][c]["mse"] for c in CONTROLLERS], 0.4,
                    yerr=[r["sinusoid"][which][c]["mse_std"] for c in CONTROLLERS], label=f"{which} reference")
        axes[1].bar(x + 0.4 * j, [r["step"][which][c]["transition_mean"] for c in CONTROLLERS], 0.4,
                    yerr=[r["step"][which][c]["transition_mean_std"] for c in CONTROLLERS], label=f"{which} reference")
    for ax, name, ylabel in ((axes[0], "Sinusoid", "force MSE (N^2)"), (axes[1], "Step", "mean transition (samples)")):
        ax.set_xticks(x + 0.2, CONTROLLERS)
        ax.set_title(name)
        ax.set_ylabel(ylabel)
        ax.set_yscale("log")
        ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out_png, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    plot(HERE / "reproduce_paper_h200_results.json", HERE / "reproduce_paper_h200_summary.png",
         "softforce reproduce --scale paper: MJX plant, 32 held-out seeds (H200)")
    plot(HERE / "reproduce_cpu_results.json", HERE / "reproduce_cpu_summary.png",
         "softforce reproduce (cpu preset): axis plant, 5 held-out seeds")
