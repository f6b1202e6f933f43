"""Gradient tuning: float64 finite differences through the closed loop, descent, statistics, CLI, benchmark."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softforce import cli
from softforce.errors import UsageError
from softforce.jobs.tune import TuneConfig
from softforce.jobs.tune_eval import benchmark
from softforce.jobs.tune_grad import gradient_statistics, initial_theta, make_cost, tune


@pytest.mark.parametrize(
    "cfg",
    [
        TuneConfig(controller="PI", sensors="ideal", n_steps=150, init_kp=2e-3, init_ki=2e-2),
        TuneConfig(controller="P", sensors="ideal", n_steps=150, init_kp=3e-3),
        TuneConfig(controller="PI", sensors="ideal", n_steps=150, init_kp=1e-3, init_ki=1e-2, stiffness_range=(0.5, 2.0)),
    ],
    ids=["PI", "P", "PI-robust"],
)
def test_gradient_matches_float64_finite_differences(cfg):
    with jax.enable_x64(True):
        cost = make_cost(cfg)
        theta = {k: np.asarray(v, np.float64) for k, v in initial_theta(cfg).items()}  # numpy: the differences compile nothing
        key = jax.random.key(3)
        vg = jax.jit(jax.value_and_grad(cost))  # one compilation: the gradient, and the costs of the differences
        _, g = vg(theta, key)
        assert g["log_kp"].dtype == jnp.float64
        h = 1e-5
        for name in theta:
            up = dict(theta, **{name: theta[name] + h})
            dn = dict(theta, **{name: theta[name] - h})
            fd = (float(vg(up, key)[0]) - float(vg(dn, key)[0])) / (2 * h)
            assert abs(float(g[name])) > 1e-6
            np.testing.assert_allclose(float(g[name]), fd, rtol=1e-5, err_msg=name)


def test_adam_lowers_the_cost():
    cfg = TuneConfig(sensors="ideal", n_steps=100, iterations=20, batch=1)  # tune_grad's doctest's program
    res = tune(cfg)
    c = res.history["cost"]
    assert c[-1] < 0.3 * c[0]
    assert res.gains["kp_mps_per_n"] > cfg.init_kp and res.gains["ki_mps_per_ns"] > cfg.init_ki
    assert res.rollouts == 20 * 1 * 3 and res.skipped_steps == 0


def test_optimiser_steps_follow_optax_clip_adam_and_cosine_schedule():
    """tune's one compiled step (settings as arguments) against optax's own chain with its cosine schedule, eager."""
    import optax

    from softforce.jobs.tune_grad import _hyperparams, _optimizer_programs

    cfg = TuneConfig(iterations=6, learning_rate=0.2, b1=0.7, b2=0.95, clip_norm=0.8, final_lr_fraction=0.3)
    ref = optax.chain(optax.clip_by_global_norm(cfg.clip_norm),
                      optax.adam(optax.cosine_decay_schedule(cfg.learning_rate, cfg.iterations, cfg.final_lr_fraction),
                                 b1=cfg.b1, b2=cfg.b2))
    init, step = _optimizer_programs()
    theta = {"log_kp": jnp.float32(-6.0), "log_ki": jnp.float32(-4.0)}
    got, state, ref_theta, ref_state = theta, init(theta, _hyperparams(cfg)), theta, ref.init(theta)
    rng = np.random.default_rng(3)
    for i in range(8):  # past `iterations`: the rate stays at its floor; one step has a gradient over the clip
        grads = {k: jnp.asarray(rng.normal(size=2) * (5.0 if i == 2 else 0.5), jnp.float32) for k in theta}
        got, state, cost, gnorm, _ = step(got, state, jnp.ones(2), grads, _hyperparams(cfg))
        updates, ref_state = ref.update({k: jnp.mean(g) for k, g in grads.items()}, ref_state, ref_theta)
        ref_theta = optax.apply_updates(ref_theta, updates)
        for k in theta:
            np.testing.assert_allclose(float(got[k]), float(ref_theta[k]), rtol=2e-6, err_msg=f"step {i}, {k}")
    bad = {k: jnp.asarray([np.nan, 1.0], jnp.float32) for k in theta}
    after, _, _, gnorm, _ = step(got, state, jnp.ones(2), bad, _hyperparams(cfg))
    assert not np.isfinite(float(gnorm)) and all(np.isfinite(float(v)) for v in after.values())  # skipped, not NaN


def test_another_start_seed_and_optimiser_compile_nothing_new():
    """The programs take the log-gains, the keys, the plant parameters and the optimiser's settings as arguments:
    a second tune that changes only those compiles nothing (its gradient and its optimiser steps run the first
    one's programs), and its gradient statistics (any number of seeds) run on the same gradient program."""
    from softforce._cache import compile_stats

    first = tune(TuneConfig(sensors="ideal", n_steps=100, iterations=2, batch=1))  # tune_grad's doctest's program
    before = compile_stats()
    cfg = TuneConfig(sensors="noisy", n_steps=100, iterations=3, batch=1, learning_rate=0.1, b1=0.5, b2=0.99, seed=4,
                     init_kp=2e-3, init_ki=3e-2, clip_norm=0.5, final_lr_fraction=0.5)
    again = tune(cfg)
    assert (compile_stats() - before).programs == 0
    stats = gradient_statistics(cfg, again.theta, n_seeds=3)
    spent = compile_stats() - before
    assert spent.seconds < 0.5, spent  # a handful of one-operation programs at most, no rollout
    assert again.gains != first.gains and len(again.history["cost"]) == 3 and stats["n_seeds"] == 3


def test_gradient_statistics_over_seeds():
    cfg = TuneConfig(sensors="noisy", n_steps=100, stiffness_range=(0.8, 1.25), batch=1)  # the CLI test's program (batch 1: its keys' shape)
    s = gradient_statistics(cfg, initial_theta(cfg), n_seeds=2)
    assert s["n_seeds"] == 2 and np.isfinite(s["cost_mean"])
    for k in ("log_kp", "log_ki"):
        assert np.isfinite(s[k]["mean"]) and s[k]["std"] > 0 and s[k]["snr"] > 0


def test_a_changed_cell_reuses_the_compiled_gradient_and_gets_its_own(tmp_path):
    """The cell's plant parameters are an argument of tune's programs: statistics on the study cell with a
    stiffer sponge run the study cell's program (nothing compiled), and give that cell's numbers."""
    import dataclasses

    from softforce._cache import compile_stats
    from softforce.cells import load_cell

    cfg = TuneConfig(sensors="noisy", n_steps=100, stiffness_range=(0.8, 1.25), batch=1)  # the statistics test's program
    study = gradient_statistics(cfg, initial_theta(cfg), n_seeds=2)
    cell = load_cell("study").to_dict()
    cell["name"], cell["sponge"]["k_eq_n_per_m"] = "stiffer", 2.0 * cell["sponge"]["k_eq_n_per_m"]
    (tmp_path / "stiffer.json").write_text(json.dumps(cell))
    stiffer = dataclasses.replace(cfg, cell=str(tmp_path / "stiffer.json"))
    before = compile_stats()
    got = gradient_statistics(stiffer, initial_theta(stiffer), n_seeds=2)
    spent = compile_stats() - before
    assert spent.programs == spent.cache_hits, spent  # nothing compiled: the study cell's program ran
    assert got["cost_mean"] != study["cost_mean"]
    baked = jax.jit(jax.vmap(make_cost(stiffer), in_axes=(None, 0)))  # the cell as constants; the costs alone
    v = baked({k: jnp.asarray(x) for k, x in initial_theta(cfg).items()}, jax.random.split(jax.random.key(7), 2))
    np.testing.assert_allclose(got["cost_mean"], float(np.mean(v)), rtol=1e-3)


def test_feedforward_scale_gets_a_gradient():
    from softforce import model, signal

    m = model.SpongeModel.init(jax.random.key(0), hidden=(8,))
    neural = m.params.replace(y_scale=jnp.asarray(1e-4))  # keep the untrained output inside the speed clamp
    ff = {"neural": neural, "filter": signal.butterworth_coeffs(0.5, 125.0, 2)}
    cfg = TuneConfig(sensors="ideal", n_steps=400, iterations=2, batch=1)  # past the feedforward's 300-sample warm-up
    g = jax.jit(jax.grad(make_cost(cfg, ff=ff)))(initial_theta(cfg, with_ff=True), jax.random.key(0))
    assert set(g) == {"log_kp", "log_ki", "log_ff_scale"}
    assert np.isfinite(float(g["log_ff_scale"])) and float(g["log_ff_scale"]) != 0.0


def test_cli_tune_writes_report(tmp_path, capsys):
    out = tmp_path / "t"
    rc = cli.main(["tune", "--out", str(out), "--steps", "100", "--iterations", "3", "--batch", "1",
                   "--gradient-seeds", "2", "--stiffness-range", "0.8,1.25"])
    assert rc == 0
    doc = json.loads((out / "tuned.json").read_text())
    assert set(doc["gains"]) == {"kp_mps_per_n", "ki_mps_per_ns"} and doc["rollouts"] == 9
    assert doc["gradient_statistics"]["tuned"]["n_seeds"] == 2
    assert (out / "history.png").exists() and (out / "tracking.png").exists() and (out / "manifest.json").exists()
    assert "tuned PI" in capsys.readouterr().out


def test_cli_tune_writes_tuned_json_only_after_its_plots(tmp_path, monkeypatch):
    """The PNGs are drawn in the background while the report computes; a failed one leaves no tuned.json (the run's record)."""
    from softforce.jobs import tune as tune_job

    def broken(*_):
        raise OSError("disk full")

    monkeypatch.setattr(tune_job, "_plot_tracking", broken)
    out = tmp_path / "t"
    with pytest.raises(OSError, match="disk full"):
        tune_job.main(cli.build_parser().parse_args(
            ["tune", "--out", str(out), "--steps", "100", "--iterations", "3", "--batch", "1", "--gradient-seeds", "2",
             "--stiffness-range", "0.8,1.25"]))
    assert (out / "history.png").exists() and not (out / "tuned.json").exists()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"controller": "PID"}, "controller must be one of P, PI"),
        ({"sensors": "perfect"}, "sensors must be one of noisy, ideal"),
        ({"reference": "ramp/old"}, "unknown reference 'ramp/old'"),
        ({"stiffness_range": (2.0, 1.0)}, "low <= high"),
        ({"batch": 0}, "batch must be an integer >= 1"),
    ],
)
def test_bad_config(kwargs, match):
    with pytest.raises(UsageError, match=match):
        TuneConfig(**kwargs)


def test_benchmark_small_and_budget_check():
    cfg = TuneConfig(sensors="ideal", n_steps=100, iterations=2, batch=1)  # tune_grad's doctest's gradient
    with pytest.raises(UsageError, match="more than 0.1 of the grid's 16"):
        benchmark(cfg, grid_side=4, grid_seeds=1, log=lambda *_: None)
    out = benchmark(cfg, grid_side=4, grid_seeds=1, eval_seeds=2, budget_fraction=1.0, log=lambda *_: None)
    assert out["grid"]["rollouts"] == 16 and out["tuned"]["rollouts"] == 6 and out["budget_ok"]
    assert np.isfinite(out["grid"]["heldout_cost"]) and np.isfinite(out["tuned"]["heldout_cost"])
    assert out["gradient_cost"]["ratio"] > 0


@pytest.mark.slow
def test_benchmark_paper_grid_beaten_at_a_tenth_of_the_rollouts():
    out = benchmark(TuneConfig(), log=print)
    assert out["budget_ok"] and out["rollout_fraction"] <= 0.1
    assert out["tuned_beats_grid"], out


def test_tuned_gains_stay_within_what_the_controller_allows():
    """From kp = 1 and ki = 10 the descent pushed ki beyond 10 m/s per N s, and tune wrote gains that the
    controllers, render and robust refuse (the audit: kp = 3.8, ki = 2.2e5); each step is now projected."""
    from softforce.control import MAX_GAINS, PIController, PIParams
    from softforce.jobs.tune_grad import at_bounds

    cfg = TuneConfig(sensors="ideal", n_steps=100, iterations=3, batch=1, init_kp=1.0, init_ki=10.0, learning_rate=0.1)
    res = tune(cfg)  # the program of test_adam_lowers_the_cost
    assert res.gains["ki_mps_per_ns"] == pytest.approx(MAX_GAINS["ki_mps_per_ns"]) and at_bounds(res.gains) == ["ki_mps_per_ns"]
    assert max(res.history["ki_mps_per_ns"]) <= MAX_GAINS["ki_mps_per_ns"] * (1 + 1e-6)
    PIController().check(PIParams(res.gains["kp_mps_per_n"], res.gains["ki_mps_per_ns"]))
