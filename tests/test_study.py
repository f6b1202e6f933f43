"""The faithful study (issue #14): episodes as on the real cell, exploration as a standard deviation,
named cells, searches that leave their walls, and findings as verdicts with statistics."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import softforce as sf
from softforce import trajectories as tr
from softforce.cells import CELL_NAMES, Cell, load_cell
from softforce.errors import UsageError
from softforce.jobs import findings as F
from softforce.jobs.study import widen

N = 600  # samples per trial: short, one compiled shape for the module
KP, KI = 3.7e-3, 3.7e-2  # m/s per N, m/s per N s: the CPU run's old-sinusoid PI gains
TRIALS = 3


def _protocol_keys():
    return jax.random.split(jax.random.key(3), 6)


@pytest.fixture(scope="module")
def protocol_run():
    """A tuned PI through `TRIALS` trials and fresh, on the study cell (its parameters baked into the program)."""
    cell = load_cell("study")
    plant = sf.AxisPlant()
    pp = cell.plant_params()
    ref = tr.study_force_reference("sinusoid", "old", n_samples=N)
    refs = jax.tree_util.tree_map(lambda a: jnp.stack([a] * TRIALS), ref)
    ctrl, cp = sf.PIController(), sf.PIParams(KP, KI)
    keys = _protocol_keys()

    @jax.jit
    def run(keys):
        def mse(t):
            return jnp.mean((t.force_n - t.force_ref_n) ** 2, axis=-1)
        multi = jax.vmap(lambda k: sf.rollout_trials(plant, pp, ctrl, cp, k, force_refs=refs, rest_s=cell.rest_between_trials_s))(keys)
        none = jax.vmap(lambda k: sf.rollout_trials(plant, pp, ctrl, cp, k, force_refs=refs, rest_s=0.0))(keys)
        fresh = jax.vmap(lambda k: sf.rollout(plant, pp, ctrl, cp, k, force_ref=ref))(keys)
        return mse(multi.trace), mse(none.trace), mse(fresh.trace), multi.trace.contact, multi.status

    return run(keys)


def test_every_trial_of_a_tuned_pi_matches_a_fresh_rollout(protocol_run):
    trial, _, fresh, contact, status = (np.asarray(a) for a in protocol_run)
    assert status.max() == 0 and contact.all()
    spread = 2.0 * fresh.std()
    assert np.all(np.abs(trial.mean(axis=0) - fresh.mean()) <= spread), (trial.mean(axis=0), fresh.mean(), spread)


def test_without_a_rest_the_next_trial_starts_on_a_transient(protocol_run):
    """The rest is what makes the trials equal: with none, trial 2 starts on the fast branch's transient."""
    _, none, fresh, _, _ = (np.asarray(a) for a in protocol_run)
    assert none[:, 1].mean() > fresh.mean() + 2.0 * fresh.std()


def test_new_trial_returns_the_tool_to_the_preload_and_keeps_the_sponge_memory():
    plant, pp = sf.AxisPlant(), load_cell("ideal").plant_params()

    @jax.jit  # one program, not one per operation
    def trials(pp):
        s0 = plant.reset(pp, jax.random.key(0))
        s = jax.lax.scan(lambda s, _: (plant.step(pp, s, 0.005)[0], None), s0, None, length=50)[0]  # press 2 mm deeper
        return s0, plant.new_trial(pp, s, jax.random.key(1)), plant.new_trial(pp, s, jax.random.key(1), rest_steps=1000)

    s0, s1, rested = trials(pp)
    assert float(s1.physics.z_m) == pytest.approx(float(pp.preload_depth_m))
    leaves = lambda st: np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(st.contact)])  # noqa: E731
    assert np.abs(leaves(s1) - leaves(s0)).max() > 1e-4  # the sponge remembers the press
    assert np.abs(leaves(rested) - leaves(s0)).max() < np.abs(leaves(s1) - leaves(s0)).max()


def test_exploration_is_a_standard_deviation():
    ctrl = sf.ActorCriticController()
    p = sf.ActorCriticParams(actor_lr=0.0, critic_lr=0.0, explore_std_mps=2e-3, explore_std_init_mps=2e-3)

    def body(state, _):
        state, u = ctrl.step(p, state, sf.ControlInput.of(force_n=0.0, force_ref_n=0.0))
        return state, u

    @jax.jit  # one program, not one per operation
    def commands(key):
        return jax.lax.scan(body, ctrl.init(p, key), None, length=4000)[1]

    assert float(np.std(np.asarray(commands(jax.random.key(0))))) == pytest.approx(2e-3, rel=0.05)


def test_named_cells_load_and_differ_where_the_study_measured():
    ideal, study = load_cell("ideal"), load_cell("study")
    assert set(CELL_NAMES) == {"ideal", "study"}
    assert study.sensor["force_noise_std_n"] > 5 * ideal.sensor["force_noise_std_n"]
    assert study.sensor["force_resolution_n"] == pytest.approx(0.1)
    assert study.preload_depth_m * study.sponge["k_eq_n_per_m"] > 8.0 + 2.0  # holds the new sinusoid's 8 N unloading
    assert Cell.from_dict(study.to_dict()) == study and hash(study) == hash(Cell.from_dict(study.to_dict()))


@pytest.mark.parametrize("change, message", [
    (lambda d: d["sensor"].update(force_noise_std_n=-0.1), "'sensor.force_noise_std_n' = -0.1 is out of range; allowed [0, 10] N"),
    (lambda d: d["arm"].pop("mass_kg"), "missing field 'arm.mass_kg'"),
    (lambda d: d.update(latency=2), "unknown field 'latency'"),
    (lambda d: d.update(latency_steps=2.5), "'latency_steps' must be an integer in [0, 7]"),
    (lambda d: d["sponge"].update(tau_branch_s=[1.0]), "same length"),
    (lambda d: d.update(sources=[1, 2]), "field 'sources' must be an object of field -> where its value comes from"),  # was an AttributeError
    (lambda d: d.update(description={"a": 1}), "field 'description' must be a string"),
    (lambda d: (d["sponge"].update(k_eq_n_per_m=1e6), d.update(preload_depth_m=0.05)),
     "the preload force sponge.k_eq_n_per_m x preload_depth_m = 5e+04 N is at or beyond the 10000 N"),
    (lambda d: d["arm"].update(mass_kg=0.1, damping_ns_per_m=0.0),  # chattered, read as protective stops (the audit)
     "the axis plant cannot integrate this arm: its 2 ms substep times sqrt((arm.stiffness_n_per_m + the sponge's "
     "stiffnesses) / arm.mass_kg) = sqrt(3.77e+04 / 0.1) is 1.23, above 1"),
])
def test_a_bad_cell_file_is_refused_naming_the_field(tmp_path, change, message):
    d = load_cell("study").to_dict()
    change(d)
    path = tmp_path / "cell.json"
    path.write_text(json.dumps(d))
    with pytest.raises(UsageError, match=None) as e:
        load_cell(str(path))
    assert message in str(e.value)


def test_reproduce_refuses_an_unknown_cell_and_writes_nothing(tmp_path):
    from softforce.cli import main

    out = tmp_path / "run"
    assert main(["reproduce", "--out", str(out), "--scale", "tiny", "--cell", "lab"]) == 2
    assert not out.exists()


def test_widen_moves_off_the_edge_only():
    assert widen(1e-5, 1e-2, 1e-2)[1] > 1e-2 and widen(1e-5, 1e-2, 1e-5)[0] < 1e-5
    assert widen(1e-5, 1e-2, 3e-4) is None


def _results(mse, trans, failed=None):
    """A minimal results dict: per-seed MSEs and transitions per controller."""
    failed = failed or {}
    r = {"sinusoid": {"old": {}, "new": {}}, "step": {"old": {}, "new": {}}}
    for c in ("P", "PI", "P+FF", "PI+FF", "AC"):
        for w in ("old", "new"):
            v = np.asarray(mse[c][w], float)
            r["sinusoid"][w][c] = {"mse": float(v.mean()), "mse_seeds": v.tolist(), "failed_trials": failed.get(c, 0)}
            t = np.asarray(trans[c], float)
            r["step"][w][c] = {"transition_mean": float(t.mean()), "transition_mean_seeds": t.tolist(), "failed_trials": failed.get(c, 0)}
    return r


SEEDS = np.array([1.0, 1.1, 0.9, 1.05, 0.95])


def test_findings_give_verdicts_with_the_noise_in_mind():
    mse = {"P": {"old": 0.015 * SEEDS, "new": 0.08 * SEEDS}, "P+FF": {"old": 0.005 * SEEDS, "new": 0.1 * SEEDS},
           "PI": {"old": 0.0026 * SEEDS, "new": 0.2 * SEEDS}, "PI+FF": {"old": 0.0026 * SEEDS[::-1], "new": 0.1 * SEEDS},
           "AC": {"old": 100 * SEEDS, "new": 120 * SEEDS}}
    trans = {"P": 11 * SEEDS, "PI": 11 * SEEDS, "P+FF": 10 * SEEDS[::-1], "PI+FF": 11 * SEEDS, "AC": 500 * SEEDS}
    f = F.findings(_results(mse, trans))
    assert f["ff_helps_p_sinusoid"]["verdict"] == "reproduced"
    assert f["ff_helps_pi_sinusoid"]["verdict"] == "inconclusive"  # same mean: inside the noise
    assert f["ac_best_sinusoid"]["verdict"] == "not reproduced"
    assert f["ac_least_degraded"]["verdict"] == "inconclusive" and "not competitive" in f["ac_least_degraded"]["detail"]
    assert f["ac_fastest_step"]["verdict"] == "not reproduced"
    assert f["fixed_degrade_new"]["verdict"] == "reproduced"
    assert set(f) == set(F.FINDINGS)


def test_a_failed_actor_critic_is_never_reproduced():
    base = {"old": SEEDS, "new": SEEDS}
    mse = {c: base for c in ("P", "PI", "P+FF", "PI+FF")} | {"AC": {"old": 0.1 * SEEDS, "new": 0.1 * SEEDS}}
    trans = {c: 11 * SEEDS for c in ("P", "PI", "P+FF", "PI+FF")} | {"AC": 2 * SEEDS}
    f = F.findings(_results(mse, trans, failed={"AC": 2}))
    assert f["ac_best_sinusoid"]["verdict"] == "not reproduced"
    assert f["ac_fastest_step"]["verdict"] == "not reproduced"
    assert f["ac_least_degraded"]["verdict"] == "inconclusive"


def test_failed_fixed_gain_trials_make_no_finding_reproduced():
    """A failed trial's MSE is that of a frozen trace: with every fixed-gain trial diverged, `fixed_degrade_new`
    said 'reproduced' (the audit's cell with a 0.1 kg undamped arm); no finding may compare them."""
    mse = {"P": {"old": 0.015 * SEEDS, "new": 0.08 * SEEDS}, "P+FF": {"old": 0.005 * SEEDS, "new": 0.1 * SEEDS},
           "PI": {"old": 0.0026 * SEEDS, "new": 0.2 * SEEDS}, "PI+FF": {"old": 0.0026 * SEEDS, "new": 0.1 * SEEDS},
           "AC": {"old": 0.001 * SEEDS, "new": 0.001 * SEEDS}}
    trans = {c: 11 * SEEDS for c in ("P", "PI", "P+FF", "PI+FF")} | {"AC": 2 * SEEDS}
    f = F.findings(_results(mse, trans, failed={c: 5 for c in ("P", "PI", "P+FF", "PI+FF")}))
    assert {k: v["verdict"] for k, v in f.items()} == {k: "inconclusive" for k in F.FINDINGS}, f
    assert "failed trials on the sinusoids" in f["fixed_degrade_new"]["detail"]
    assert "no best one to compare with" in f["ac_best_sinusoid"]["detail"]


def test_another_cell_reuses_the_evaluation_programs_and_gets_its_own_answer(protocol_run):
    """The evaluation's programs take the cell's plant parameters as an argument: a run on another cell
    compiles nothing new, and its numbers are that cell's (a rollout with them baked in agrees: `protocol_run`'s
    trials on the study cell, the same gains and keys)."""
    from softforce._cache import compile_stats
    from softforce.jobs.evaluate import protocol_check_fn

    plant = sf.AxisPlant()
    ref = tr.study_force_reference("sinusoid", "old", n_samples=N)
    kp, ki = jnp.asarray(KP), jnp.asarray(KI)
    got = {}
    for name in ("ideal", "study"):
        before = compile_stats()
        got[name] = np.asarray(protocol_check_fn(plant, load_cell(name), TRIALS)(kp, ki, ref, _protocol_keys())[0])
        spent = compile_stats() - before
    assert spent.programs == 0  # the study cell ran the ideal cell's program
    np.testing.assert_allclose(got["study"], np.asarray(protocol_run[0]), rtol=1e-3)
    assert not np.allclose(got["ideal"], got["study"], rtol=0.1)  # the cells differ, and so do the numbers


def test_the_compiled_ahead_calls_are_the_calls_reproduce_makes(tiny_study, tmp_path):
    """Off the CPU, reproduce compiles its searches and its evaluation while collect and train run, on
    placeholders of the shapes to come (`_ahead_calls`: an untrained network, stand-in gains). They must be
    the very programs the stages then call: the same functions, and arguments of the same structure,
    shapes, dtypes and weak types as a finished run's."""
    from softforce.jobs import reproduce as rp
    from softforce.jobs.runner import Stages
    from softforce.jobs.study import load_feedforward
    from softforce.training import TrainConfig

    cfg = rp.SCALES["tiny"]
    cell = load_cell(cfg.cell)
    plant = rp._plant("axis")
    tune_keys, eval_keys = jax.random.split(jax.random.key(1), cfg.tune_seeds), jax.random.split(jax.random.key(2), cfg.eval_seeds)
    tcfg = TrainConfig(epochs=cfg.epochs, seed=cfg.seed)
    ahead = rp._ahead_calls(cfg, cell, tmp_path, Stages(tmp_path), plant, plant, tcfg, tune_keys, eval_keys)
    done = Stages(tiny_study)
    ff = load_feedforward(tiny_study / done.load("train")["model_dir"])
    real = rp._tune_calls(cfg, cell, Stages(tmp_path), plant, ff, tune_keys)  # both searches, as in the tune stage
    real += list(rp._evaluate_calls(cfg, cell, plant, done.load("tune"), done.load("tune_ac"), ff, eval_keys)[3].values())
    assert len(ahead) == len(real) == 4

    def avals(args):
        leaves, treedef = jax.tree_util.tree_flatten(args)
        return treedef, [(np.shape(x), jnp.result_type(x), getattr(x, "weak_type", False)) for x in leaves]

    for (fn_a, args_a), (fn_r, args_r) in zip(ahead, real):
        assert fn_a.fn is fn_r.fn
        assert avals(args_a) == avals(args_r)
    assert rp._ahead_calls(cfg, cell, tiny_study, done, plant, plant, tcfg, tune_keys, eval_keys) == []  # all done


def test_p_and_pi_are_searched_without_the_model_to_the_trained_models_bits(tiny_study):
    """P's and PI's searches run before the model exists (beside collect and train), with `_model_free_ff`: their
    feedforward weight is 0, and the scores are the bits of the same searches with the trained model."""
    from softforce.jobs import reproduce as rp
    from softforce.jobs.evaluate import fixed_cases_fn
    from softforce.jobs.runner import Stages
    from softforce.jobs.study import KI_RANGE, KP_RANGE, gain_candidates, load_feedforward
    from softforce.training import TrainConfig

    cfg = rp.SCALES["tiny"]
    cell, plant = load_cell(cfg.cell), rp._plant("axis")
    tune_keys, _ = rp._study_keys(cfg.seed, cfg.tune_seeds, cfg.eval_seeds)
    trained = load_feedforward(tiny_study / Stages(tiny_study).load("train")["model_dir"])
    free = rp._model_free_ff(TrainConfig(epochs=cfg.epochs, seed=cfg.seed))
    assert float(np.abs(np.asarray(trained["neural"].kernels[0])).max()) > 0  # a trained network, not zeros
    search = fixed_cases_fn(plant, cell, False, True)
    for name in rp.MODEL_FREE:
        c = gain_candidates(name, cfg.n_candidates, KP_RANGE, KI_RANGE)
        got, want = (search(*rp._search_args(name, "sinusoid", c, ff, tune_keys))[0] for ff in (free, trained))
        for k in want:
            np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(want[k]), err_msg=f"{name}: {k}")


@pytest.mark.e2e
def test_a_run_that_compiles_ahead_gives_the_same_bits(tiny_study, tmp_path):
    """Off the CPU, reproduce compiles its searches and evaluation while collect and train run. Forced on here, on
    the CPU (``SOFTFORCE_COMPILE_AHEAD=1``), in a fresh process with an empty cache (so every program really compiles
    in the background), the tiny study gives the very results and traces of the suite's run without it. In the
    fast suite: `test_the_compiled_ahead_calls_are_the_calls_reproduce_makes` (the same programs),
    `test_compile_ahead_compiles_beside_the_caller_and_stops_on_an_error` and the setting's doctest."""
    import os
    import subprocess
    import sys

    cache = str(tmp_path / "cache")
    env = dict(os.environ, SOFTFORCE_COMPILE_AHEAD="1", SOFTFORCE_CACHE_DIR=cache, JAX_COMPILATION_CACHE_DIR=cache)
    p = subprocess.run([sys.executable, "-m", "softforce", "reproduce", "--out", str(tmp_path / "run"), "--scale", "tiny",
                        "--no-progress"], env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert any((tmp_path / "cache").iterdir())  # the run wrote the new, empty cache: its compiles were real ones
    res, want = (json.loads((d / "results.json").read_text()) for d in (tmp_path / "run", tiny_study))
    for r in (res, want):
        r.pop("timings_s")
    assert res == want
    assert (tmp_path / "run" / "stages" / "traces.npz").read_bytes() == (tiny_study / "stages" / "traces.npz").read_bytes()


@pytest.mark.e2e
def test_the_actor_critic_and_the_protocol_check_in_one_time_loop_keep_their_numbers():
    """`ac_and_check_fn` (reproduce's evaluation: one multi-trial loop for both kinds) against the two programs
    it replaces: the same traces, scores and failures bit for bit, the episodes' MSEs to float32 rounding;
    also with more check trials than actor-critic episodes (the actor-critic's scored episode is then not the last).
    In the e2e tier (three programs to compile, 9 s); the fast tier runs `ac_and_check_fn` in the tiny study
    (tests/test_cli.py) and `EitherController` in its doctest."""
    from softforce.jobs.evaluate import ac_and_check_fn, ac_candidate_arrays, ac_cases_fn, protocol_check_fn, stack_refs
    from softforce.jobs.study import AC_FAITHFUL, AC_RANGES

    plant, cell, keys = sf.AxisPlant(), load_cell("study"), _protocol_keys()[:2]
    refs = {sh: tr.study_force_reference(sh, "old") for sh in ("sinusoid", "step")}  # whole episodes: the step scores read the onsets
    c = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *[
        ac_candidate_arrays(sh, {k: np.asarray([v]) for k, v in AC_FAITHFUL[sh].items() if k in AC_RANGES}) for sh in refs])
    train, scored = stack_refs(list(refs.values())), stack_refs([refs["step"], refs["sinusoid"]])
    kp, ki = jnp.asarray(KP), jnp.asarray(KI)
    n_train = 1  # two episodes, three check trials
    scores, trace, curve = ac_cases_fn(plant, cell, n_train, True)(c, train, scored, keys)
    trial_mse, trial_failed = protocol_check_fn(plant, cell, TRIALS)(kp, ki, refs["sinusoid"], keys)
    m_scores, m_trace, m_curve, m_trial, m_failed = ac_and_check_fn(plant, cell, n_train, TRIALS, True)(
        c, train, scored, keys, kp, ki, refs["sinusoid"])
    for a, b in zip(jax.tree_util.tree_leaves(jax.device_get((scores, trace, trial_failed))),
                    jax.tree_util.tree_leaves(jax.device_get((m_scores, m_trace, m_failed)))):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(np.asarray(m_curve), np.asarray(curve), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m_trial), np.asarray(trial_mse), rtol=1e-6)
    assert np.asarray(m_curve).shape == (2, 2, n_train + 1) and np.asarray(m_trial).shape == (2, TRIALS)
