"""The feedforward's online low-pass comes from the model's own metadata in every consumer.

A tiny model is trained with a filter unlike the study's (1.5 Hz, order 3 instead of 0.5 Hz,
order 2). Each job that runs the neural feedforward is then driven up to the point where the
feedforward enters its computation, and what it holds there is compared with
``butterworth_coeffs(1.5, 125, 3)``: `study.load_feedforward`, reproduce (its tuning
searches), tune (``--model``), robustness (``--from``), render (``--from``, the controller
it simulates), and a controller saved and loaded again (`softforce.online`). Sweeps take no
model (P and PI only), which is checked too. Each job is stopped there by an exception (the
command line reports it as an internal error), so nothing long runs.
"""

import dataclasses
import json

import numpy as np
import pytest

from softforce import cli, signal
from softforce.control import FeedforwardParams
from softforce.jobs import render, reproduce, robustness, study, sweep, tune
from softforce.timing import CONTROL_RATE_HZ

CUTOFF_HZ, ORDER = 1.5, 3


class _Stop(Exception):
    """Raised where the feedforward has been handed over: the rest of the job need not run."""


def _expected():
    return signal.butterworth_coeffs(CUTOFF_HZ, CONTROL_RATE_HZ, ORDER)


def _assert_model_filter(filt):
    want = _expected()
    assert np.asarray(filt.b).shape == (ORDER + 1,), "not the model's filter order"
    for name in ("b", "a", "zi"):
        np.testing.assert_allclose(np.asarray(getattr(filt, name)), np.asarray(getattr(want, name)), rtol=1e-6, err_msg=name)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A folder shaped like a finished reproduce run whose model was trained with the non-default filter."""
    from softforce.jobs.collect import CollectConfig, collect, write_collected
    from softforce.jobs.train import run_train
    from softforce.training import TrainConfig

    run = tmp_path_factory.mktemp("ff") / "run"
    ccfg = CollectConfig(n_trials=2, n_samples=400, seed=3)
    data = write_collected(run / "data", collect(ccfg), ccfg)
    cfg = TrainConfig(epochs=1, cutoff_hz=CUTOFF_HZ, filter_order=ORDER, hidden=(8, 8), seed=1)
    run_train([data], run / "train", cfg, progress=False, plots=False, keep_worse=True)
    gains = {f"{c}/{s}": {"kp_mps_per_n": 2e-3, "ki_mps_per_ns": 1e-2 if "PI" in c else 0.0, "cost": 1.0}
             for c in study.FIXED_GAIN for s in study.SHAPES}
    ac = {s: {"actor_lr": 1e-10, "critic_lr": 1e-5, "explore_std_mps": 1e-5, "explore_boost": 2.0, "lam": 0.8}
          for s in study.SHAPES}
    stages = run / "stages"
    stages.mkdir()
    (stages / "collect.json").write_text(json.dumps({"path": str(data.relative_to(run)), "samples": 800,
                                                     "contact_lost_fraction": 0.0}))
    (stages / "train.json").write_text(json.dumps({"model_dir": "train/model", "test_mae": 0.0, "test_max_abs_error": 0.0}))
    (stages / "tune.json").write_text(json.dumps(gains))
    (stages / "tune_ac.json").write_text(json.dumps(ac))
    (run / "results.json").write_text(json.dumps({"gains": gains, "model": {"model_dir": "train/model"}}))
    return run


def test_the_model_records_its_filter_and_load_feedforward_uses_it(run_dir):
    ff = study.load_feedforward(run_dir / "train" / "model")
    _assert_model_filter(ff["filter"])
    default = signal.butterworth_coeffs(0.5, CONTROL_RATE_HZ, 2)
    assert np.asarray(ff["filter"].b).shape != np.asarray(default.b).shape
    _assert_model_filter(study.load_feedforward(study.model_folder(run_dir / "train"))["filter"])  # a train output folder


def test_reproduce_tunes_with_the_models_filter(run_dir, tmp_path, monkeypatch):
    out = tmp_path / "rep"
    out.mkdir()
    for name in ("collect", "train"):  # the model's stages are done: reproduce goes on from the model
        (out / "stages").mkdir(exist_ok=True)
        (out / "stages" / f"{name}.json").write_text((run_dir / "stages" / f"{name}.json").read_text())
    (out / "train").symlink_to(run_dir / "train")
    (out / "data").symlink_to(run_dir / "data")
    seen, real = [], reproduce.fixed_cases_fn

    def search_factory(*args, **kwargs):
        real_search = real(*args, **kwargs)

        def search(kp, ki, ffw, ref, ff, keys):
            if float(ffw) == 0.0:  # P and PI: searched without the model (their feedforward weight is 0)
                return real_search(kp, ki, ffw, ref, ff, keys)
            seen.append(ff)  # P+FF's first search
            raise _Stop

        return search

    monkeypatch.setattr(reproduce, "fixed_cases_fn", search_factory)
    with pytest.raises(_Stop):
        reproduce.reproduce(out, reproduce.SCALES["tiny"], progress=False, log=lambda *a: None)
    _assert_model_filter(seen[0]["filter"])


def test_tune_model_uses_the_models_filter(run_dir, tmp_path, monkeypatch, capsys):
    seen = []

    def fake_tune(cfg, *, ff=None, **kwargs):
        seen.append(ff)
        raise _Stop

    monkeypatch.setattr(tune, "tune", fake_tune)
    assert cli.main(["tune", "--out", str(tmp_path / "t"), "--model", str(run_dir / "train")]) != 0
    assert "_Stop" in capsys.readouterr().err
    _assert_model_filter(seen[0]["filter"])


def test_robustness_from_a_run_uses_the_models_filter(run_dir, tmp_path, monkeypatch, capsys):
    seen = []

    def evaluator(plant, kind, references, n_steps, with_ff, cell):
        def spy(seed, rows, c, ff):
            seen.append((kind, with_ff, ff))
            raise _Stop

        return spy

    monkeypatch.setattr(robustness, "make_evaluator", evaluator)
    assert cli.main(["robust", "--out", str(tmp_path / "r"), "--from", str(run_dir), "--controllers", "PI+FF",
                     "--scale", "tiny", "--no-progress", "--no-plots"]) != 0
    assert "_Stop" in capsys.readouterr().err
    kind, with_ff, ff = seen[0]
    assert (kind, with_ff) == ("fixed", True)
    _assert_model_filter(ff["filter"])


def test_render_from_a_run_simulates_with_the_models_filter(run_dir, monkeypatch):
    seen = []
    real = render.make_controller

    def controller(*args, **kwargs):
        _, params = real(*args, **kwargs)
        seen.append(params)
        raise _Stop

    monkeypatch.setattr(render, "make_controller", controller)
    with pytest.raises(_Stop):
        render.simulate(render.RenderConfig(controller="P+FF", from_run=str(run_dir), plant="axis", seconds=0.5))
    assert isinstance(seen[0], FeedforwardParams)
    _assert_model_filter(seen[0].filter)


def test_a_saved_controller_keeps_the_models_filter(run_dir, tmp_path):
    from softforce.online import load_controller, save_controller

    ff = study.load_feedforward(run_dir / "train" / "model")
    save_controller(tmp_path / "c", *study.make_controller("PI+FF", 2e-3, 1e-2, ff))
    _assert_model_filter(load_controller(tmp_path / "c").params.filter)


def test_sweeps_take_no_model():
    assert not set(sweep.CONTROLLERS) & set(study.FF_CONTROLLERS)
    assert not {"model", "model_dir", "run_dir", "from_run"} & {f.name for f in dataclasses.fields(sweep.SweepConfig)}
