"""Shared plots: hysteresis loops and tracking PNGs, and the ones `softforce collect` writes."""

import numpy as np
from PIL import Image

from softforce import plots
from softforce.collect import CollectConfig, _plots, collect, write_collected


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
    cfg = CollectConfig(n_trials=5, n_samples=200)
    logs = collect(cfg)
    path = write_collected(tmp_path, logs, cfg)
    _plots(tmp_path, logs, path)
    for name in ("tracking.png", "hysteresis.png"):
        img = _png(tmp_path / name)
        assert img.shape[0] > 300 and img.std() > 10, name  # drawn, not blank
