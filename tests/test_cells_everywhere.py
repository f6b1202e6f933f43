"""Every simulating command takes --cell NAME_OR_FILE, simulates that cell, and writes it beside its outputs.

sweep, tune, robust and render: ``--cell ideal`` and a cell file give ``cell.json`` (render:
``FILE.cell.json``) equal to `load_cell(...).to_dict()`; the rollouts run on that cell (checked
against direct rollouts on `Cell.plant_params`); ``--cell lab`` or a cell file with a field out of
range exits 2 with one line naming the field and what is allowed, and writes nothing.
"""

import dataclasses
import functools
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from softforce import cli
from softforce import trajectories as tr
from softforce._cache import compile_stats
from softforce.cells import DEFAULT_CELL, load_cell
from softforce.config import load_config
from softforce.control import PIController, PIParams
from softforce.errors import UsageError
from softforce.jobs import render, render_gl, robustness, sweep, tune
from softforce.jobs.identify import simulated_log
from softforce.jobs.render_signals import load_trace
from softforce.jobs.robustness_eval import make_evaluator as robust_evaluator
from softforce.jobs.runner import ChunkPlan, read_results
from softforce.jobs.sweep_eval import make_evaluator as sweep_evaluator
from softforce.jobs.sweep_eval import shard_rows, sweep_points
from softforce.jobs.tune_grad import plant_params as tune_plant_params
from softforce.plants import AxisPlant
from softforce.rollout import rollout

N = 200  # samples per rollout: short, the cell's effect is the same
KP, KI = 3e-3, 3e-2  # m/s per N, m/s per N s


def _mine(folder):
    """A cell file unlike both named cells: 1 sample of latency, 0.1 N of force noise, an 8 mm preload."""
    data = load_cell("ideal").to_dict() | {"name": "mine", "latency_steps": 1, "preload_depth_m": 0.008}
    data["sensor"] = data["sensor"] | {"force_noise_std_n": 0.1}
    path = folder / "mine.json"
    path.write_text(json.dumps(data))
    return str(path)


@pytest.fixture(params=["ideal", "file"])
def cell(request, tmp_path):
    """``--cell``'s value: the ideal cell by name, or a cell file."""
    return "ideal" if request.param == "ideal" else _mine(tmp_path)


def _cell_json(path, cell):
    assert json.loads(path.read_text()) == load_cell(cell).to_dict()


@functools.cache
def _direct():
    """A jitted PI rollout on the old sinusoid, ``fn(plant_params, key, kp, ki) -> trace``: one program for the module."""
    plant = AxisPlant()
    ref = tr.study_force_reference("sinusoid", "old", n_samples=N)
    return jax.jit(lambda pp, k, kp, ki: rollout(plant, pp, PIController(), PIParams(kp, ki), k, force_ref=ref).trace)


def _direct_mse(cell, seed, kp=KP, ki=KI):
    pp = load_cell(cell).plant_params(AxisPlant().default_params())
    trace = _direct()(pp, jax.random.fold_in(jax.random.key(0), seed), kp, ki)
    return float(np.mean((np.asarray(trace.force_ref_n) - np.asarray(trace.force_n)) ** 2))


def _other(cell):
    return "study" if cell == "ideal" else "ideal"


def test_the_default_is_the_study_cell():
    for cls in (sweep.SweepConfig, tune.TuneConfig, robustness.RobustnessConfig, render.RenderConfig):
        assert cls().cell == DEFAULT_CELL == "study", cls


SWEEP = ["--kp", str(KP), "--ki", str(KI), "--references", "sinusoid/old", "--seeds", "1", "--steps", str(N),
         "--no-progress", "--no-plots"]


def test_sweep(tmp_path, cell):
    out = tmp_path / "sw"
    assert cli.main(["sweep", "--out", str(out), "--cell", cell, *SWEEP]) == 0
    _cell_json(out / "cell.json", cell)
    assert json.loads((out / "config.json").read_text())["cell"] == cell
    np.testing.assert_allclose(read_results(out / "results.csv")["mse"], [_direct_mse(cell, 0)], rtol=1e-5)  # the rollout ran on the cell

    # The sweep's program takes the cell as an argument: the same sweep on another cell compiles nothing
    # new (the program the command just ran) and gets that cell's answer.
    cfg = dataclasses.replace(load_config(sweep.SweepConfig, out / "config.json"), cell=_other(cell))
    fn, sharding = sweep_evaluator(cfg)
    rows, _ = ChunkPlan.fixed(cfg.n_points, cfg.chunk_size, multiple=len(jax.devices())).rows(sweep_points(cfg), 0)
    before = compile_stats()
    mse = np.asarray(fn(shard_rows(rows, sharding))["mse"])[0]
    assert (compile_stats() - before).programs == 0
    np.testing.assert_allclose(mse, _direct_mse(_other(cell), 0), rtol=1e-5)


def test_a_sweep_on_a_changed_cell_file_does_not_resume(tmp_path, capsys):
    path = _mine(tmp_path)
    out = tmp_path / "sw"
    assert cli.main(["sweep", "--out", str(out), "--cell", path, *SWEEP]) == 0
    data = json.loads(Path(path).read_text())
    Path(path).write_text(json.dumps(data | {"latency_steps": 2}))
    capsys.readouterr()
    assert cli.main(["sweep", "--out", str(out), "--cell", path, *SWEEP]) == 2
    err = capsys.readouterr().err
    assert "holds a sweep with other settings" in err and "cell.json" in err, err


TUNE_PROGRAMS = ["--steps", "100", "--stiffness-range", "0.8,1.25"]
"""tests/test_tune.py's CLI test's horizon and stiffness range: its programs, which take the cell as an argument."""


def test_tune(tmp_path, cell):
    out = tmp_path / "t"
    args = ["tune", "--out", str(out), "--cell", cell, "--iterations", "1", "--batch", "1", "--gradient-seeds", "2",
            *TUNE_PROGRAMS]
    assert cli.main(args) == 0
    _cell_json(out / "cell.json", cell)
    assert json.loads((out / "tuned.json").read_text())["cell"] == load_cell(cell).to_dict()
    c = load_cell(cell)
    for smooth in (True, False):  # the cost (smooth sponge) and the evaluation (exact) both run on the cell
        p = tune_plant_params(tune.TuneConfig(cell=cell), AxisPlant(), smooth=smooth)
        assert int(p.latency_steps) == c.latency_steps and float(p.preload_depth_m) == c.preload_depth_m
        assert float(p.sensor.force_noise_std_n) == c.sensor["force_noise_std_n"]
        assert float(p.contact.k_eq_n_per_m) == c.sponge["k_eq_n_per_m"]
        assert float(p.contact.smooth_width_m) == (2e-4 if smooth else 0.0)  # m


def test_robust(tmp_path, cell):
    out = tmp_path / "r"
    args = ["robust", "--out", str(out), "--cell", cell, "--scale", "tiny", "--controllers", "PI", "--references",
            "sinusoid/old", "--stiffness", "1", "--recovery", "1", "--latency", "0", "--noise", "0", "--seeds", "1",
            "--joint", "0", "--steps", str(N), "--no-progress", "--no-plots"]
    assert cli.main(args) == 0
    _cell_json(out / "cell.json", cell)
    c = load_cell(cell)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cell"] == c.to_dict()
    assert summary["nominal"] == {"stiffness": 1.0, "recovery": 1.0, "latency": c.latency_steps,
                                  "noise": c.sensor["force_noise_std_n"]}
    cols = read_results(out / "results.csv")
    nominal = np.flatnonzero(cols["factor"] == "stiffness")  # the stiffness curve at 1: the nominal cell
    assert len(nominal) == 1
    gains = robustness.DEFAULT_GAINS["PI/sinusoid"]  # the PI row: the module's one direct program (test_robustness.py: the P row)
    np.testing.assert_allclose(cols["mse"][nominal[0]], _direct_mse(cell, 0, gains["kp_mps_per_n"], gains["ki_mps_per_ns"]), rtol=1e-5)
    # One program per plant and controller family serves every cell (the cell is its last argument).
    plant = robustness.shared_plant("axis")
    mine, other = (robust_evaluator(plant, "fixed", ("sinusoid/old",), N, False, c) for c in (cell, _other(cell)))
    assert mine.fn is other.fn
    assert not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(mine.base), jax.tree.leaves(other.base)))


@pytest.fixture(scope="module")
def backend():
    """An OpenGL backend that renders here (OSMesa, EGL), else skip the clip."""
    for b in ("osmesa", "egl"):
        if render_gl.probe_backend(b) is None:
            return render_gl.gl_backend(b)
    pytest.skip(f"no OpenGL backend renders here; {render_gl.INSTALL_HINT}")


def test_render(tmp_path, cell, backend):
    out = tmp_path / "c" / "clip.gif"  # N samples, 2 frames: the rollout of the simulate test below, one program for both
    args = ["render", "--out", str(out), "--cell", cell, "--plant", "axis", "--seconds", str(N * tr.DT_S), "--fps", "1.25",
            "--width", "240", "--height", "120", "--gains", f"{KP},{KI}", "--no-progress", "--backend", backend]
    assert cli.main(args) == 0
    _cell_json(tmp_path / "c" / "clip.gif.cell.json", cell)
    manifest = json.loads((tmp_path / "c" / "clip.gif.json").read_text())
    assert manifest["config"]["cell"] == cell and manifest["clip"]["cell"] == load_cell(cell).to_dict()
    assert load_trace(tmp_path / "c" / "clip.gif.npz").preload_depth_m == load_cell(cell).preload_depth_m


def test_render_simulates_the_cell(cell):
    trace, info = render.simulate(render.RenderConfig(cell=cell, plant="axis", seconds=N * tr.DT_S, kp_mps_per_n=KP,
                                                      ki_mps_per_ns=KI))
    assert info["cell"] == load_cell(cell).to_dict()
    direct = _direct()(load_cell(cell).plant_params(AxisPlant().default_params()), jax.random.key(0), KP, KI)
    np.testing.assert_allclose(trace.force_n, np.asarray(direct.force_n), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(trace.depth_m, np.asarray(direct.depth_m), rtol=1e-6, atol=1e-12)


COMMANDS = {
    "sweep": lambda out: ["sweep", "--out", str(out), *SWEEP],
    "tune": lambda out: ["tune", "--out", str(out), "--iterations", "1"],
    "robust": lambda out: ["robust", "--out", str(out), "--scale", "tiny"],
    "render": lambda out: ["render", "--out", str(out / "clip.gif"), "--plant", "axis"],
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_an_unknown_cell_is_refused_and_nothing_is_written(tmp_path, capsys, command):
    out = tmp_path / "o"
    assert cli.main([*COMMANDS[command](out), "--cell", "lab"]) == 2
    err = capsys.readouterr().err
    config = {"sweep": "SweepConfig", "tune": "TuneConfig", "robust": "RobustnessConfig", "render": "RenderConfig"}[command]
    assert f"{config}.cell: unknown cell 'lab': give a cell file (.json) or one of ideal, study" in err, err
    assert err.count("\n") == 1, err
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_a_cell_file_out_of_range_is_refused_and_nothing_is_written(tmp_path, capsys, command):
    data = load_cell("study").to_dict() | {"latency_steps": 9}
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    out = tmp_path / "o"
    assert cli.main([*COMMANDS[command](out), "--cell", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "cell: cell file" in err and "field 'latency_steps' = 9 is out of range; allowed [0, 7]" in err, err
    assert not out.exists() and [p.name for p in tmp_path.iterdir()] == ["bad.json"]


def test_configs_refuse_a_bad_cell():
    for cls in (sweep.SweepConfig, tune.TuneConfig, robustness.RobustnessConfig, render.RenderConfig):
        with pytest.raises(UsageError, match=rf"{cls.__name__}\.cell: unknown cell 'lab'"):
            cls(cell="lab")
        assert dataclasses.replace(cls(), cell="ideal").cell == "ideal"


def test_simulated_log_of_a_cell(tmp_path):
    path = _mine(tmp_path)
    log = simulated_log(n_trials=2, n_samples=300, cell=path, seed=1)
    assert log.meta["cell"] == load_cell(path).to_dict()
    assert log.meta["preload_depth_m"] == 0.008 and log.meta["noise_n"] == 0.1  # m, N: the cell's
    same = simulated_log(load_cell(path).plant_params().contact, n_trials=2, n_samples=300, preload_depth_m=0.008,
                         noise_n=0.1, seed=1)
    np.testing.assert_array_equal(log.fz, same.fz)
    np.testing.assert_array_equal(simulated_log(n_trials=2, n_samples=300, cell="ideal").fz,
                                  simulated_log(load_cell("ideal").plant_params().contact, n_trials=2, n_samples=300).fz)
