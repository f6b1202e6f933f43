"""Shared plots: hysteresis loops and tracking PNGs, and the ones `softforce collect` writes."""

import numpy as np
from PIL import Image

from softforce import plots
from softforce.jobs.collect import FAMILIES, plot_collected


def _png(path):
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def test_hysteresis_and_tracking_png(tmp_path):
    t = np.arange(400) * 0.008
    z = 0.003 * np.sin(2 * np.pi * 0.5 * t)
    f = 1300.0 * z + 2.0 * np.cos(2 * np.pi * 0.5 * t)  # force leads depth: a loop with area
    plots.hysteresis(tmp_path / "h.png", [plots.Loop("log", 6 + 1e3 * z, f), plots.Loop("model", 6 + 1e3 * z, 1300 * z, "dashed")])
    plots.position_tracking(tmp_path / "t.png", t, [("trial 0", z, 0.9 * z, f), ("trial 1", z, z, f)])
    h, tr = _png(tmp_path / "h.png"), _png(tmp_path / "t.png")
    assert h.shape == (432, 576, 3) and (h < 128).any()
    assert tr.shape[0] > tr.shape[1] / 3 and (tr < 128).any()
    assert not list(tmp_path.glob(".*"))  # written atomically, no temporary left


def test_collect_writes_tracking_and_hysteresis(tmp_path):
    """`softforce collect`'s plots, from logs shaped as `collect` returns them (no simulation: fast)."""
    import json

    n_trials, n = 6, 300
    t = np.arange(n) * 0.008
    z_ref = 0.004 * np.sin(2 * np.pi * np.arange(1, n_trials + 1)[:, None] * 0.3 * t)
    logs = {"t": np.broadcast_to(t, (n_trials, n)), "z_ref": z_ref, "z": 0.8 * z_ref, "fz": 1300.0 * 0.8 * z_ref,
            "family": np.arange(n_trials) % len(FAMILIES)}
    (tmp_path / "logs.csv.json").write_text(json.dumps({"preload_depth_m": 0.006}))
    plot_collected(tmp_path, logs, tmp_path / "logs.csv")
    for name in ("tracking.png", "hysteresis.png"):
        img = _png(tmp_path / name)
        assert img.shape[0] > 300 and img.std() > 10, name  # drawn, not blank


def test_every_png_is_drawn_without_pyplot_and_leaves_the_users_backend(tmp_path):
    """softforce draws on `plots.new_figure` and writes with `plots.save_figure`: a user's interactive session
    keeps its matplotlib backend after a softforce command runs in it, and no module of the library calls
    pyplot (which holds figures until closed) or switches the backend."""
    import pathlib
    import re

    import matplotlib

    import softforce
    from softforce import plots

    before = matplotlib.get_backend()
    fig, axes = plots.new_figure(2, 2, figsize=(6, 4), sharex=True)
    axes[1, 0].plot([0.0, 1.0], [1.0, 0.0])
    plots.save_figure(fig, tmp_path / "a.png", margins_in={"top_in": 0.2})
    fig, ax = plots.new_figure(figsize=(4, 3), layout="constrained")
    plots.save_figure(fig, tmp_path / "b.png", dpi=110)
    assert matplotlib.get_backend() == before
    assert (tmp_path / "a.png").read_bytes()[:4] == b"\x89PNG" and (tmp_path / "b.png").stat().st_size > 0
    root = pathlib.Path(softforce.__file__).parent
    offenders = [str(p.relative_to(root)) for p in root.rglob("*.py")
                 if re.search(r"^\s*(import matplotlib\.pyplot|from matplotlib import pyplot|matplotlib\.use\()",
                              p.read_text(encoding="utf-8"), re.M)]
    assert offenders == []
