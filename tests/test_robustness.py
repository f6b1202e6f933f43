"""Robustness: curves against direct rollouts, the physics of a stiffer sponge, frozen actor-critic, outputs, bad input."""

import dataclasses
import functools
import json

import jax
import numpy as np
import pytest

from softforce import cli
from softforce import trajectories as tr
from softforce.contact import scaled_sponge
from softforce.control import ActorCriticController, PController, PParams
from softforce.errors import UsageError
from softforce.plants import AxisPlant
from softforce.jobs.study import ac_params
from softforce.jobs.robustness import RobustnessConfig, resolve_gains, run_robustness
from softforce.jobs.robustness_eval import ac_hyper, make_evaluator, robustness_points, shared_plant
from softforce.jobs.runner import read_results
from softforce.rollout import rollout

N = 500  # samples per episode: short, the physics is the same
KP = 2e-3  # m/s per N: well inside the P controller's stability range
CFG = RobustnessConfig(
    scale="test", controllers=("P", "AC", "AC-frozen"), references=("sinusoid/old",),
    stiffness_scales=(0.75, 1.0, 1.5), recovery_scales=(1.0,), latency_steps=(2,), force_noise_std_n=(0.03,),
    n_seeds=2, n_joint=2, n_steps=N, ac_train_episodes=1, chunk_size=64, cell="ideal",
)  # the ideal cell: the plant's defaults, which the direct rollouts below run on


@functools.lru_cache(maxsize=None)
def _direct_p():
    """A direct P rollout on any plant parameters, one compilation for every test."""
    plant = AxisPlant()
    ref = tr.study_force_reference("sinusoid", "old", n_samples=N)
    return plant, jax.jit(lambda pp, k: rollout(plant, pp, PController(), PParams(KP), k, force_ref=ref))


def _gains():
    g = resolve_gains()
    g["fixed"]["P/sinusoid"] = {"kp_mps_per_n": KP, "ki_mps_per_ns": 0.0}
    g["source"] = "test gains"
    return g


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("robust") / "a"
    summary = run_robustness(out, CFG, gains=_gains(), progress=False, log=lambda *a: None)
    return out, summary, read_results(out / "results.csv")


def _rows(cols, controller, factor, value):
    return np.flatnonzero((cols["controller"] == controller) & (cols["factor"] == factor) & (cols["factor_value"] == value))


def test_outputs_written(run):
    out, summary, cols = run
    for name in ("results.csv", "summary.json", "config.json", "gains.json", "manifest.json", "robustness_sinusoid_old.png",
                 "distribution.png"):
        assert (out / name).stat().st_size > 100, name
    n = len(robustness_points(CFG)["seed"])
    assert n == (3 + 1 + 1 + 1) * 2 + 2 and len(cols["index"]) == 3 * n
    s = json.loads((out / "summary.json").read_text())
    p = s["references"]["sinusoid/old"]["P"]
    assert [e["value"] for e in p["stiffness"]] == [0.75, 1.0, 1.5] and p["stiffness"][0]["n"] == 2
    assert set(p["joint"]["mse"]) == {"median", "q1", "q3"}
    assert "online_better_fraction" in s["ac_adaptation"]["sinusoid/old"]["all_rows"]
    assert json.loads((out / "manifest.json").read_text())["config"]["gains"]["source"] == "test gains"


def test_nominal_point_equals_a_direct_rollout(run):
    _, _, cols = run
    plant, direct = _direct_p()
    for seed in (0, 1):
        i = [j for j in _rows(cols, "P", "stiffness", 1.0) if cols["seed"][j] == seed][0]
        res = direct(plant.default_params(), jax.random.fold_in(jax.random.key(0), seed))
        e = np.asarray(res.trace.force_ref_n) - np.asarray(res.trace.force_n)
        np.testing.assert_allclose(cols["mse"][i], np.mean(e**2), rtol=1e-5)
        np.testing.assert_allclose(cols["max_abs_force_error"][i], np.abs(e).max(), rtol=1e-6)
    # every curve passes through the nominal cell: the same rows wherever it appears
    for factor in ("recovery", "latency", "noise"):
        nominal_value = {"recovery": 1.0, "latency": 2.0, "noise": 0.03}[factor]
        np.testing.assert_array_equal(cols["mse"][_rows(cols, "P", factor, nominal_value)],
                                      cols["mse"][_rows(cols, "P", "stiffness", 1.0)])


def test_stiffer_sponge_lowers_the_p_controllers_error(run):
    # V = kp e on a sponge of stiffness k tracks with loop gain kp k: stiffer is faster, the sinusoid's lag smaller.
    _, _, cols = run
    mse = [np.median(cols["mse"][_rows(cols, "P", "stiffness", v)]) for v in (0.75, 1.0, 1.5)]
    assert mse[0] > mse[1] > mse[2], mse
    # and against a direct rollout on the scaled sponge
    plant, direct = _direct_p()
    pp = plant.default_params()
    res = direct(pp.replace(contact=scaled_sponge(pp.contact, 1.5, 1.0)), jax.random.fold_in(jax.random.key(0), 0))
    i = [j for j in _rows(cols, "P", "stiffness", 1.5) if cols["seed"][j] == 0][0]
    np.testing.assert_allclose(cols["mse"][i], np.mean((np.asarray(res.trace.force_ref_n) - np.asarray(res.trace.force_n)) ** 2), rtol=1e-5)


def test_frozen_actor_critic_equals_zero_learning_rates(run):
    out, _, cols = run
    with np.load(out / "stages" / "ac_train.npz") as z:
        w = {k: z[f"sinusoid|{k}"] for k in ("actor_w", "critic_w", "samples")}
    assert np.abs(w["critic_w"]).max() > 0  # trained on the nominal sponge
    rows = robustness_points(CFG)
    sel = np.arange(len(rows["seed"]))
    hyper = ac_hyper("sinusoid", resolve_gains()["ac"])
    base = {k: np.full(len(sel), v, float) for k, v in hyper.items()}
    base |= {k: w[k][rows["seed"]] for k in ("actor_w", "critic_w", "samples")}
    frozen = base | {"learn": np.zeros(len(sel))}
    zero_lr = base | {"learn": np.ones(len(sel)), "actor_lr": np.zeros(len(sel)), "critic_lr": np.zeros(len(sel)),
                      "explore_std_mps": np.zeros(len(sel))}  # the initial std = std * boost = 0 too
    fn = make_evaluator(shared_plant("axis"), "ac", CFG.references, N, False, CFG.cell)
    a = fn(CFG.seed, rows, frozen, None)
    b = fn(CFG.seed, rows, zero_lr, None)
    np.testing.assert_array_equal(np.asarray(a["mse"]), np.asarray(b["mse"]))
    np.testing.assert_array_equal(np.asarray(a["mse"]), cols["mse"][cols["controller"] == "AC-frozen"])
    assert not np.array_equal(np.asarray(a["mse"]), cols["mse"][cols["controller"] == "AC"])  # learning on differs

    # the frozen curve's nominal point against a direct rollout from the trained weights
    plant, ctrl = AxisPlant(), ActorCriticController()
    params = ac_params(None, hyper).replace(learn=0.0)
    ref = tr.study_force_reference("sinusoid", "old", n_samples=N)

    @jax.jit
    def direct():  # the key and the initial state inside the program too: no eager programs
        key = jax.random.fold_in(jax.random.key(0), 1)
        state = ctrl.init(params.replace(actor_w=w["actor_w"][1], critic_w=w["critic_w"][1]), jax.random.fold_in(key, 2))
        state = state.replace(samples=w["samples"][1])
        return rollout(plant, plant.default_params(), ctrl, params, key, force_ref=ref, ctrl_state=state)

    res = direct()
    i = [j for j in _rows(cols, "AC-frozen", "stiffness", 1.0) if cols["seed"][j] == 1][0]
    e = np.asarray(res.trace.force_ref_n) - np.asarray(res.trace.force_n)
    np.testing.assert_allclose(cols["mse"][i], np.mean(e**2), rtol=1e-4)


def test_deterministic_and_resumes(run, tmp_path):
    out, _, _ = run
    b = tmp_path / "b"
    run_robustness(b, CFG, gains=_gains(), progress=False, plots=False, log=lambda *a: None)
    assert (b / "results.csv").read_bytes() == (out / "results.csv").read_bytes()
    msgs = []
    res = run_robustness(b, CFG, gains=_gains(), progress=False, plots=False, log=msgs.append)
    assert res["computed_chunks"] == 0 and res["skipped_chunks"] == 3
    assert (b / "results.csv").read_bytes() == (out / "results.csv").read_bytes()
    with pytest.raises(UsageError, match="other settings"):
        run_robustness(b, dataclasses.replace(CFG, seed=1), gains=_gains(), progress=False, log=lambda *a: None)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"controllers": ("PID",)}, "unknown controller 'PID'; allowed: P, PI, P\\+FF, PI\\+FF, AC, AC-frozen"),
        ({"stiffness_scales": (0.0, 1.0)}, r"stiffness_scales \(stiffness scale\) must be in \(0.0, 100.0\]"),
        ({"recovery_scales": (-1.0,)}, r"recovery_scales \(recovery-time scale\) must be in \(0.0, 100.0\]"),
        ({"latency_steps": (-1,)}, r"latency_steps \(samples\) must be in \[0, 7\]"),
        ({"force_noise_std_n": (-0.1,)}, r"force_noise_std_n \(N\) must be in \[0.0, 10.0\]"),
        ({"references": ("sinus/old",)}, "unknown reference 'sinus/old'; allowed: sinusoid/old"),
        ({"plant": "real"}, "plant must be 'axis' or 'mjx'"),
    ],
)
def test_bad_config(kwargs, match):
    with pytest.raises(UsageError, match=match):
        RobustnessConfig(**kwargs)


def test_cli_bad_input(tmp_path, capsys):
    cases = [
        (["--controllers", "P,LQR"], "unknown controller 'LQR'; allowed: P, PI"),
        (["--stiffness", "0,1"], "stiffness scale) must be in (0.0, 100.0]"),
        (["--recovery", "0:3:5"], "--recovery must be a comma-separated list of numbers (x nominal) or lo:hi:n (n log-spaced "
                                  "values with 1 among them, 0 < lo <= hi, n >= 1); got '0:3:5'"),
        (["--recovery", "0,3"], "recovery_scales (recovery-time scale) must be in (0.0, 100.0]"),
        (["--latency=-1,2"], "latency_steps (samples) must be in [0, 7]"),
        (["--noise=-1"], "force_noise_std_n (N) must be in [0.0, 10.0]"),
        (["--from", str(tmp_path / "nope")], "no such folder"),
        (["--from", str(tmp_path)], "not a finished softforce reproduce output: stages/tune.json is missing"),
        (["--controllers", "PI+FF"], "controller PI+FF needs the neural model of a reproduce run: pass --from RUN_DIR"),
    ]
    for args, msg in cases:
        assert cli.main(["robust", "--out", str(tmp_path / "o"), "--scale", "tiny", *args]) == 2, args
        err = capsys.readouterr().err
        assert msg in err, (args, err)
        assert err.count("\n") == 1, err
