"""softforce calibrate: the replay, the fit, the sensors, the outputs, and the proof on random cells.

The fast tests calibrate one short log of a random cell (5 trials of 1200 samples) and check
the latency exactly, the parameters within 10 % (the slow branch within its own uncertainty)
and every fitted parameter against its standard error; the slow ones run the proof at the
issue's scale (about 60,000 samples), a closed-loop force-control log, a log that cannot show
the arm, and the command line.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softforce import trajectories as tr
from softforce.cells import load_cell
from softforce.control import PIController, PIParams
from softforce.errors import UsageError
from softforce.jobs import calibrate_report
from softforce.jobs.calibrate import OUTPUTS, CalibrateConfig, calibrate, check_out_dir, write_calibration
from softforce.jobs.calibrate_check import (PROOF_RMSE_RATIO, PROOF_TOLERANCE, compare_cells, heldout_check, proof_case,
                                            random_cell)
from softforce.jobs.calibrate_fit import fit_cell, levenberg_marquardt
from softforce.jobs.calibrate_sensor import force_resolution, position_spikes, quantized_noise_std
from softforce.jobs.calibrate_sim import params_of, replay, replay_plant, theta_names, theta_of
from softforce.jobs.collect import CollectConfig, collect, write_collected
from softforce.logformats import read_log_checked
from softforce.logs import Log, check_conventions
from softforce.plants import AxisPlant
from softforce.rollout import rollout_trials
from softforce.sensors import SensorParams


# ------------------------------------------------------------------------------------------ replay

# Each replay one program (as the fit runs it), not one per operation.
_replay = jax.jit(replay, static_argnames=("carry", "rest_steps"))
_replay_plant = jax.jit(replay_plant, static_argnums=0, static_argnames=("carry", "rest_steps"))


def test_replay_is_the_plant_step_to_the_last_bit():
    """The fit's replay against `Plant.reset`/`new_trial`/`step` with ideal sensors, both trial starts."""
    cell = random_cell(11)
    with jax.enable_x64(True):
        pp = cell.plant_params().replace(sensor=SensorParams.ideal())
        v = np.cumsum(np.random.default_rng(0).normal(0.0, 2e-4, (3, 300)), axis=1)  # m/s
        p_theta = jax.jit(params_of)(jnp.asarray(theta_of(cell)), pp)
        for carry in (False, True):
            f, z = (np.asarray(a) for a in _replay(p_theta, v, cell.latency_steps, carry=carry, rest_steps=40))
            f_ref, z_ref = (np.asarray(a) for a in _replay_plant(AxisPlant(), pp, v, carry=carry, rest_steps=40))
            assert np.abs(f - f_ref).max() < 1e-9 * max(1.0, np.abs(f_ref).max())
            assert np.abs(z - z_ref).max() < 1e-15
            assert np.abs(f_ref).max() > 1.0  # the commands press: the comparison has something to compare
        f_relaxed = np.asarray(_replay(p_theta, v, cell.latency_steps)[0])
        assert np.abs(f_relaxed - f).max() > 1e-3  # carrying the sponge's memory over changes trials 2 and 3


def test_replay_reproduces_a_closed_loop_multi_trial_rollout():
    """A PI controller's `rollout_trials` (trials back to back, rest between): its commands replayed give its readings."""
    cell = load_cell("study")
    pp = cell.plant_params().replace(sensor=SensorParams.ideal())
    ref = tr.study_force_reference("sinusoid", "old")
    refs = jax.tree_util.tree_map(lambda x: np.stack([np.asarray(x)[:600]] * 3), ref)
    run = jax.jit(lambda refs: rollout_trials(AxisPlant(), pp, PIController(), PIParams(5e-4, 5e-3), jax.random.key(1),
                                              force_refs=refs, rest_s=0.4).trace)
    trace = run(refs)
    f, z = _replay(pp, trace.v_cmd_mps, cell.latency_steps, carry=True, rest_steps=50)
    np.testing.assert_allclose(np.asarray(f), np.asarray(trace.force_n), atol=1e-4)
    np.testing.assert_allclose(np.asarray(z), np.asarray(trace.z_m), atol=1e-8)


# ------------------------------------------------------------------------------------------ the fit


def test_levenberg_marquardt_fits_a_nonlinear_model():
    t = np.linspace(0.0, 3.0, 200)
    y = 2.0 * np.exp(-1.3 * t)

    def lin(x):
        e = np.exp(-x[1] * t)
        r = x[0] * e - y
        J = np.stack([e, -x[0] * t * e], axis=1)
        return float(r @ r), J.T @ J, J.T @ r

    res = levenberg_marquardt(lin, lambda x: lin(x)[0], np.array([1.0, 0.5]), np.ones(2, bool))
    np.testing.assert_allclose(res.x, [2.0, 1.3], rtol=1e-6)
    assert res.converged


def test_fit_cell_holds_what_the_log_cannot_show_at_the_prior():
    """A parameter without sensitivity, and one known only to +-100 %, are held at the prior; the rest is fitted."""
    n = theta_names(1)
    P = len(n)
    scale = np.zeros(P)
    scale[:3] = 100.0   # well determined: standard error 1 %
    scale[3] = 1.0      # standard error 100 %
    target = np.linspace(0.1, 0.7, P)

    def lin(x, L, *a):
        r = scale * (np.asarray(x) - target)
        J = np.diag(scale)
        return float(r @ r), J.T @ J, J.T @ r

    def cost(x, L, *a):
        return lin(x, L)[0]

    prior = np.full(P, 0.5)
    fit = fit_cell(lin, cost, prior.copy(), prior, np.ones(P, bool), 2, (), bounds=(np.full(P, -9.0), np.full(P, 9.0)),
                   n_residuals=P, names=n)
    np.testing.assert_allclose(fit.theta[:3], target[:3], atol=1e-9)
    np.testing.assert_allclose(fit.theta[3:], 0.5)
    assert set(fit.held) == set(n[3:])
    assert "does not depend" in fit.held[n[-1]] and "100%" in fit.held[n[3]]
    np.testing.assert_allclose(fit.se[:3], 0.01, rtol=1e-6)


# ------------------------------------------------------------------------------------------ sensors


@pytest.mark.parametrize("sigma", [0.03, 0.1, 0.3])
def test_force_noise_under_quantisation(sigma):
    """ML noise under a 0.1 N grid, from a fifth to three times the resolution, on float32-rounded readings."""
    rng = np.random.default_rng(1)
    mu = np.cumsum(rng.normal(0.0, 0.05, 30000))
    q = (np.round((mu + rng.normal(0.0, sigma, mu.shape)) / 0.1) * 0.1).astype(np.float32).astype(np.float64)
    r, r_se = force_resolution(q)
    assert abs(r - 0.1) < 1e-6 and r_se < 1e-6
    s, s_se = quantized_noise_std(q, mu, r)
    assert abs(s - sigma) < 4 * s_se and s_se < 0.03 * sigma


def test_position_spikes_counted():
    rng = np.random.default_rng(2)
    r = rng.normal(0.0, 2e-5, (4, 5000))
    where = rng.random(r.shape) < 0.002
    r[where] += 5e-4 * np.sign(rng.random(where.sum()) - 0.5)
    out = position_spikes(r, np.ones(r.shape, bool), 2e-5)
    assert out["count"] == int(where.sum())
    assert out["prob_ci95"][0] < 0.002 < out["prob_ci95"][1]
    assert abs(out["magnitude_m"] - 5e-4) < 3 * out["magnitude_se_m"]


# ------------------------------------------------------------------------------------------ bad input


def _log(z, fz, v, source="run.csv"):
    t = np.arange(len(z)) / 125.0
    return Log(t=t, z=z, fz=fz, vz_cmd=v, trial=np.zeros(len(z), np.int64), source=source)


def test_wrong_units_and_signs_are_named(tmp_path):
    t = np.arange(1000) / 125.0
    z = 0.003 * np.sin(2 * np.pi * 0.3 * t)
    v = np.gradient(z, t)
    f = 3000.0 * z
    check_conventions(_log(z, f, v))  # a good log passes
    cases = [(_log(1e3 * z, f, v), "z looks like millimetres"), (_log(z, f, 1e3 * v), "vz_cmd looks like mm/s"),
             (_log(z, f, -v), "opposite to z's motion"), (_log(z, -f, v), "compressive-positive")]
    for log, text in cases:
        with pytest.raises(UsageError, match=text):
            check_conventions(log)
    for log, text in ((_log(z, f, -v), "the --velocity column"), (_log(z, -f, v), "the other --(direction|force-sign)")):
        with pytest.raises(UsageError, match=text):  # what convert's messages say to do
            check_conventions(log, remedy="convert")
    with pytest.raises(UsageError, match="remedy must be one of declare, convert"):
        check_conventions(_log(z, f, v), remedy="fix")
    path = tmp_path / "ms.csv"
    Log(t=1e3 * t, z=z, fz=f, vz_cmd=v, trial=np.zeros(1000, np.int64), sample_rate_hz=0.125).write(path)
    path.with_name("ms.csv.json").unlink()
    with pytest.raises(UsageError, match="column t looks like milliseconds"):
        read_log_checked(path)
    rec = tmp_path / "rec.csv"
    rec.write_text("timestamp,actual_TCP_pose_0,actual_TCP_force_0\n0.000000,0.1,0.0\n")
    with pytest.raises(UsageError, match="convert it first"):
        read_log_checked(rec)


def test_a_finished_run_is_not_overwritten(tmp_path):
    check_out_dir(tmp_path / "new", overwrite=False)
    (tmp_path / "report.json").write_text("{}")
    with pytest.raises(UsageError, match="holds a finished run"):
        check_out_dir(tmp_path, overwrite=False)
    check_out_dir(tmp_path, overwrite=True)


def test_a_log_without_commands_is_refused():
    z = 1e-3 * np.sin(np.arange(300) / 20.0)
    log = Log(t=np.arange(300) / 125.0, z=z, fz=1e3 * z, vz_cmd=np.gradient(z) * 125.0, trial=np.zeros(300, np.int64),
              meta={"vz_cmd_is_measured": True, "vz_cmd_source": "pose-derivative"})
    with pytest.raises(UsageError, match="measured velocity .pose-derivative., not the command"):
        calibrate(log, CalibrateConfig())


def test_log_at_another_rate_is_refused():
    z = np.zeros(200)
    log = Log(t=np.arange(200) / 500.0, z=z, fz=z, vz_cmd=z, trial=np.zeros(200, np.int64), sample_rate_hz=500.0)
    with pytest.raises(UsageError, match="125 Hz"):
        calibrate(log, CalibrateConfig())


# ------------------------------------------------------------------------------------------ one short log


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    """A short data-collection log of random cell 7 (5 trials x 1200 samples, references up to 4 Hz), calibrated."""
    d = tmp_path_factory.mktemp("short")
    true = random_cell(7)
    ccfg = CollectConfig(n_trials=5, n_samples=1200, cell=str(true.save(d / "true.json")), seed=7,
                         frequency_range_hz=(0.03, 4.0))
    csv = write_collected(d / "log", collect(ccfg), ccfg)
    log = read_log_checked(csv)
    return {"true": true, "log": log, "csv": csv, "cal": calibrate(log, CalibrateConfig()), "dir": d}


def test_short_log_recovers_the_cell(short):
    cal, true = short["cal"], short["true"]
    rep = cal.report
    assert cal.cell.latency_steps == true.latency_steps
    ok = rep["parameters"]["latency_steps"]["ci95"]
    assert ok == [true.latency_steps]
    err = compare_cells(cal.cell, true)
    slow = {"sponge.tau_branch_s[2]", "sponge.k_branch_n_per_m[2]", "preload_depth_m"}  # 10 s branch, 9.6 s trials
    assert max(abs(v) for k, v in err.items() if k not in slow) < PROOF_TOLERANCE, err
    vals = {**{f"arm.{k}": v for k, v in true.arm.items()}, "preload_depth_m": true.preload_depth_m,
            "sponge.k_eq_n_per_m": true.sponge["k_eq_n_per_m"]}
    for key in ("k_branch_n_per_m", "tau_branch_s"):
        vals.update({f"sponge.{key}[{i}]": v for i, v in enumerate(true.sponge[key])})
    for name, truth in vals.items():  # the reported standard errors are honest
        e = rep["parameters"][name]
        if e["source"] == "log":
            z = np.log(e["value"] / truth) / e["std_relative"]
            assert abs(z) < 4.0, (name, e, truth)
    for name in ("sensor.force_noise_std_n", "sensor.position_noise_std_m"):
        e = rep["parameters"][name]
        key = name.split(".")[1]
        assert abs(e["value"] - true.sensor[key]) < 4 * e["std"], (name, e)


def test_short_log_heldout_check(short):
    cal, true, log = short["cal"], short["true"], short["log"]
    h = cal.report["heldout"]
    assert h["trials"] == 1 and h["samples"] == 1199
    assert h["force_rmse_n"] < 1.3 * h["noise_floor_force_rmse_n"]
    assert h["prior_force_rmse_n"] > 1.5 * h["force_rmse_n"]  # the prior cell is worse: the check can tell
    V, F, Z = (np.stack([a[s] for _, s in log.trial_slices()]) for a in (log.vz_cmd, log.fz, log.z))
    n = np.full(5, 1200)
    valid = np.arange(1200)[None] >= 1
    valid = np.broadcast_to(valid, V.shape)
    _, truth = heldout_check(true, true, V, F, Z, n, valid, [4])
    assert h["force_rmse_n"] <= PROOF_RMSE_RATIO * truth["force_rmse_n"]


def test_outputs_are_a_valid_cell_and_report(short, tmp_path):
    out = tmp_path / "cal"
    path = write_calibration(out, short["cal"], CalibrateConfig(), data=short["csv"])
    assert sorted(p.name for p in out.iterdir()) == sorted(OUTPUTS)
    cell = load_cell(path)
    assert cell.latency_steps == short["true"].latency_steps
    rep = json.loads((out / "report.json").read_text())
    for name, e in rep["parameters"].items():
        assert e["source"] in ("log", "prior", "given") and "value" in e, name
        assert e["source"] != "log" or "ci95" in e, name
    assert any("rest_between_trials_s" in t for t in rep["cannot_show"])
    with pytest.raises(UsageError, match="finished run"):
        write_calibration(out, short["cal"], CalibrateConfig())


def test_nothing_is_written_when_a_step_fails(short, tmp_path, monkeypatch):
    def broken(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(calibrate_report, "plot_all", broken)
    out = tmp_path / "cal"
    with pytest.raises(OSError, match="disk full"):
        write_calibration(out, short["cal"], CalibrateConfig())
    assert not out.exists() or [p.name for p in out.iterdir()] == []


# ------------------------------------------------------------------------------------------ slow


@pytest.mark.slow
def test_proof_at_the_issue_scale(tmp_path):
    """One random cell, 18 trials x 3300 samples (59,400): the issue's criteria."""
    r = proof_case(3, tmp_path, n_trials=18, n_samples=3300)
    assert r["verdict"]["latency_exact"], r["latency"]
    assert r["verdict"]["parameters_within_tolerance"], r["relative_errors"]
    assert r["verdict"]["heldout_rmse_ratio_ok"], r["heldout"]
    assert r["verdict"]["spike_rate_in_ci95"], r["spike_rate"]


@pytest.mark.slow
def test_closed_loop_force_control_log(tmp_path):
    """PI force control on the study's references, trials back to back on one sponge: calibrated in carry mode."""
    true = random_cell(5)
    pp = true.plant_params()
    refs = [tr.study_force_reference("sinusoid", "old"), tr.study_force_reference("step", "old")] * 2
    refs = jax.tree_util.tree_map(lambda *x: jnp.stack([a[:2000] for a in x]), *refs)
    out = rollout_trials(AxisPlant(), pp, PIController(), PIParams(1e-3, 1e-2), jax.random.key(3), force_refs=refs,
                         rest_s=true.rest_between_trials_s)
    tr_ = out.trace
    J, T = tr_.force_n.shape
    log = Log(t=np.tile(np.arange(T) / 125.0, J), z=np.asarray(tr_.z_m, float).ravel(), fz=np.asarray(tr_.force_n, float).ravel(),
              vz_cmd=np.asarray(tr_.v_cmd_mps, float).ravel(), trial=np.repeat(np.arange(J), T), source="pi.csv")
    cal = calibrate(log, CalibrateConfig(trial_start="carry", holdout_fraction=0.25))
    rep = cal.report
    assert rep["heldout"]["force_rmse_n"] < 1.3 * rep["heldout"]["noise_floor_force_rmse_n"]
    for name, e in rep["parameters"].items():
        if e["source"] == "log" and "std_relative" in e:
            truth = np.exp(theta_of(true))[theta_names(3).index(name)]
            assert abs(np.log(e["value"] / truth)) < max(4 * e["std_relative"], 0.02), (name, e, truth)
    assert rep["parameters"]["latency_steps"]["value"] == true.latency_steps or rep["parameters"]["latency_steps"]["source"] == "prior"


@pytest.mark.slow
def test_a_log_without_fast_commands_keeps_the_arm_from_the_prior(tmp_path):
    """Slow references only (0.1 Hz and a held step), a short log: the arm's mass cannot show; said, and the prior kept."""
    true = random_cell(8)
    ccfg = CollectConfig(n_trials=2, n_samples=500, cell=str(true.save(tmp_path / "t.json")), seed=8)
    log = read_log_checked(write_collected(tmp_path / "log", collect(ccfg), ccfg))
    cal = calibrate(log, CalibrateConfig(holdout_fraction=0.5))
    p = cal.report["parameters"]
    study = load_cell("study")
    held = [k for k, e in p.items() if e["source"] == "prior"]
    assert "arm.mass_kg" in held and "preload_depth_m" in held
    assert cal.cell.arm["mass_kg"] == pytest.approx(study.arm["mass_kg"])
    assert "Hz" in p["arm.mass_kg"]["note"] and "never left the sponge" in p["preload_depth_m"]["note"]
    assert any(t.startswith("arm.mass_kg") for t in cal.report["cannot_show"])


@pytest.mark.slow
def test_command_line(short, tmp_path, capsys):
    from softforce.cli import main

    out = tmp_path / "run"
    assert main(["calibrate", "--data", str(short["csv"]), "--out", str(out), "--prior", "study", "--cell-name", "lab"]) == 0
    assert load_cell(out / "cell.json").name == "lab"
    assert main(["calibrate", "--data", str(short["csv"]), "--out", str(out)]) == 2
    assert "finished run" in capsys.readouterr().err
    assert main(["calibrate", "--data", str(short["csv"]), "--out", str(out), "--overwrite"]) == 0
