"""Identification: known sponges recovered from noisy simulated logs, preload handling, CLI, bad input."""

import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest

from softforce import cli, contact
from softforce.errors import UsageError
from softforce.jobs.identify import IdentifyConfig, simulated_log
from softforce.jobs.identify_fit import LBFGS_PATIENCE, LBFGS_RTOL, identify, initial_params, predict_force, preprocess_position

TRUE = contact.HystereticSponge(k_eq_n_per_m=1500.0, k_branch_n_per_m=jnp.array([700.0, 500.0, 800.0]),
                                tau_branch_s=jnp.array([0.2, 2.0, 8.0]))


def _rel(a, b):
    return np.abs(np.asarray(a, float) / np.asarray(b, float) - 1.0)


def test_recovers_hysteretic_sponge_within_5_percent():
    log = simulated_log(TRUE, n_trials=3, n_samples=2500, noise_n=0.03, seed=1)
    cfg = IdentifyConfig(preload="fit", adam_steps=100, lbfgs_steps=250)  # L-BFGS stops once converged (~130 steps)
    start = initial_params(cfg) | {"preload_depth_m": 0.0045}  # the default sponge, a wrong preload: a perturbed start
    assert np.all(_rel(start["k_branch_n_per_m"], TRUE.k_branch_n_per_m) > 0.1)
    res = identify(log, cfg, init=start)
    p = res.params
    assert _rel(p["k_eq_n_per_m"], 1500.0) < 0.05
    assert np.all(_rel(p["k_branch_n_per_m"], [700.0, 500.0, 800.0]) < 0.05), p
    assert np.all(_rel(p["tau_branch_s"], [0.2, 2.0, 8.0]) < 0.05), p
    assert _rel(p["preload_depth_m"], 0.006) < 0.05
    # The errors are consistent with the Gauss-Newton standard errors.
    for k, v in {"k_eq_n_per_m": 1500.0, "k_branch_n_per_m": [700.0, 500.0, 800.0], "tau_branch_s": [0.2, 2.0, 8.0]}.items():
        assert np.all(_rel(p[k], v) < 4 * np.asarray(res.std_errors[k]) + 1e-3), (k, p[k], res.std_errors[k])
    # Held-out prediction at the noise level, far below the starting guess's.
    assert res.rmse_holdout_n < 0.036 and res.rmse_holdout_n < 0.05 * res.initial_rmse_holdout_n
    assert res.n_holdout == 3 * 500 and res.preload_source == "fit"


@pytest.mark.parametrize(
    "law, name, truth",
    [
        (contact.HuntCrossley(stiffness=5e4, exponent=1.5, damping_s_per_m=10.0), "hunt_crossley",
         {"stiffness": 5e4, "exponent": 1.5, "damping_s_per_m": 10.0}),
        (contact.KelvinVoigt(stiffness_n_per_m=2000.0, damping_ns_per_m=40.0), "kelvin_voigt",
         {"stiffness_n_per_m": 2000.0, "damping_ns_per_m": 40.0}),
    ],
)
def test_recovers_other_laws(law, name, truth):
    log = simulated_log(law, n_trials=2, n_samples=1200, seed=2)
    res = identify(log, IdentifyConfig(law=name, preload="fit", adam_steps=100, lbfgs_steps=100))
    for k, v in truth.items():
        assert _rel(res.params[k], v) < 0.05, (k, res.params)
    assert _rel(res.params["preload_depth_m"], 0.006) < 0.05
    # L-BFGS stopped once converged: fewer than its 100 steps (the history: Adam's 100 losses, its last, the
    # preload grid's best, L-BFGS's, the final one), the last LBFGS_PATIENCE changes within LBFGS_RTOL.
    h = np.asarray(res.loss_history)
    assert len(h) < 100 + 2 + 100 + 1, len(h)
    window = h[-2 - LBFGS_PATIENCE:-1]
    assert np.all(np.abs(np.diff(window)) <= LBFGS_RTOL * np.abs(window[1:])), window


# The fits below with a known preload share one log shape and one step count, so they build one set of programs
# (the fit's programs take the log and the preload as arguments; the law, the sample rate and the Adam steps are static).
SHAPE = {"n_trials": 2, "n_samples": 400}
STEPS = {"adam_steps": 30, "lbfgs_steps": 20}


def test_preload_from_sidecar_or_refused():
    log = simulated_log(TRUE, **SHAPE, preload_depth_m=0.004, seed=3)
    res = identify(log, IdentifyConfig(preload="auto", **STEPS))
    assert res.preload_source == "sidecar" and res.params["preload_depth_m"] == pytest.approx(0.004)
    given = identify(log, IdentifyConfig(preload_depth_m=0.005, **STEPS))
    assert given.preload_source == "given" and given.params["preload_depth_m"] == pytest.approx(0.005)
    bare = type(log)(t=log.t, z=log.z, fz=log.fz, vz_cmd=log.vz_cmd, trial=log.trial, source="bare.csv")
    with pytest.raises(UsageError, match="needs the sidecar to declare preload_depth_m"):
        identify(bare, IdentifyConfig(preload="sidecar"))


def test_position_cleaning_removes_spikes_and_keeps_the_signal():
    t = np.arange(2000) * 0.008
    z = 0.005 * np.sin(2 * np.pi * 0.3 * t + 0.4) - 0.005 * np.sin(0.4)
    noisy = z + np.random.default_rng(0).normal(0, 2e-5, z.shape)
    noisy[[100, 700, 1500]] += 5e-4  # isolated sensor spikes
    clean = preprocess_position(noisy, IdentifyConfig(), 125.0)
    assert np.abs(clean - z).max() < 3e-5 and np.sqrt(np.mean((clean - z) ** 2)) < 1e-5
    smooth = preprocess_position(z, IdentifyConfig(), 125.0)
    assert abs(smooth[0] - z[0]) < 1e-9 and np.abs(smooth - z).max() < 2e-5


def test_prediction_is_zeroed_at_trial_start():
    z = np.concatenate([np.zeros(10), np.linspace(0.0, 0.002, 50)])
    f = np.asarray(predict_force(TRUE, z, 0.006, 0.008))
    assert f[0] == 0.0 and f[-1] > 2.0


def test_cli_identify_from_csv(tmp_path, capsys):
    log = simulated_log(TRUE, **SHAPE, seed=4)
    path = tmp_path / "run.csv"
    log.write(path)
    out = tmp_path / "fit"
    rc = cli.main(["identify", "--data", str(path), "--out", str(out), "--adam-steps", str(STEPS["adam_steps"]),
                   "--lbfgs-steps", str(STEPS["lbfgs_steps"])])
    assert rc == 0
    params = json.loads((out / "params.json").read_text())
    assert params["law"] == "hysteretic" and params["preload_source"] == "sidecar"
    report = json.loads((out / "report.json").read_text())
    assert report["samples_held_out"] == 160 and report["rmse_holdout_n"] < report["initial_rmse_holdout_n"]
    assert set(report["relative_error_vs_sidecar_sponge"]) >= {"k_eq_n_per_m", "tau_branch_s"}
    assert (out / "fit.png").exists() and (out / "hysteresis.png").exists() and (out / "manifest.json").exists()
    assert "identify hysteretic" in capsys.readouterr().out
    assert cli.main(["identify", "--data", str(tmp_path / "missing.csv"), "--out", str(out)]) == 2


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"law": "maxwell"}, "law must be one of hysteretic, kelvin_voigt, hunt_crossley"),
        ({"preload": "guess"}, "preload must be one of auto, fit, sidecar"),
        ({"holdout_fraction": 0.95}, r"holdout_fraction must be in \[0.0, 0.9\]"),
        ({"adam_steps": 0, "lbfgs_steps": 0}, "adam_steps \\+ lbfgs_steps >= 1"),
        ({"preload_depth_m": -0.001}, "preload_depth_m must be in"),
    ],
)
def test_bad_config(kwargs, match):
    with pytest.raises(UsageError, match=match):
        IdentifyConfig(**kwargs)


def test_a_second_log_of_the_same_shape_compiles_nothing():
    """The fit's programs take the log as arguments (no constants baked in): the next log of the same
    shape and sample rate compiles nothing, and the fit is the same, bit for bit, once every compiled
    program is dropped and built again."""
    import jax

    from softforce._cache import compile_stats

    cfg = IdentifyConfig(**STEPS)
    first, second = (simulated_log(TRUE, **SHAPE, seed=s) for s in (11, 12))
    identify(first, cfg)
    before = compile_stats()
    reused = identify(second, cfg)
    identify(second, dataclasses.replace(cfg, adam_lr=0.5 * cfg.adam_lr, adam_steps=cfg.adam_steps + 1))  # Adam's settings are arguments too
    assert (compile_stats() - before).programs == 0
    built = []
    for steps in (cfg.lbfgs_steps, 1):  # L-BFGS's first step and the later ones run one program (optax starts it weak-typed)
        jax.clear_caches()
        before = compile_stats()
        fresh = identify(second, dataclasses.replace(cfg, lbfgs_steps=steps))
        spent = compile_stats() - before
        built.append(spent.programs + spent.cache_hits)
        if steps == cfg.lbfgs_steps:
            assert reused.params == fresh.params and reused.loss_history == fresh.loss_history
            assert reused.std_errors == fresh.std_errors
    assert built[0] == built[1], built
