"""Issue 16, a researcher's first week: no silent overwrites, no garbage logs accepted, diverged
training reported as a failure, nothing left behind by a failed command, damaged run folders
redone, and plain messages. Every test here failed before its fix."""

import contextlib
import dataclasses
import errno
import json
import os
import re
import sys
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

from softforce import cli
from softforce._io import RUN_FILE, clear_run_folder
from softforce.errors import UsageError
from softforce.jobs.identify import simulated_log
from softforce.jobs.runner import Stages, check_run_folder
from softforce.jobs.synthetic import synthetic_log
from softforce.logs import Log, LogConventions, check_conventions, read_log, write_log

# One epoch per jitted chunk: a training run of any length here builds the one chunk program (per log and learning rate).
TRAIN = ["--hidden", "8,8", "--batch-size", "32", "--chunk-epochs", "1", "--no-progress", "--no-plots", "--keep-worse"]
IDENTIFY = ["--law", "kelvin_voigt", "--adam-steps", "2", "--lbfgs-steps", "2", "--preload-depth", "0.006"]


def _run(capsys, *argv):
    """``softforce ARGV``: (exit code, stdout, stderr)."""
    capsys.readouterr()
    rc = cli.main(list(map(str, argv)))
    out, err = capsys.readouterr()
    return rc, out, err


def _error_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("softforce ")]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """Two small logs in the schema's units: a synthetic one, and the same with 1 % more force (other data of
    the same shape and velocity scale, so training on either builds the same program)."""
    d = tmp_path_factory.mktemp("logs")
    log = synthetic_log(n_trials=2, n_samples=400, seed=1)
    log.write(d / "a.csv")
    _write(d / "b.csv", log, fz=1.01 * log.fz)
    return d / "a.csv", d / "b.csv"


def _write(path: Path, log, **columns):
    """`log` written to `path` with some columns replaced (and its sidecar's extra keys)."""
    meta = dict(log.meta) | columns.pop("meta", {})
    cols = {"t": log.t, "z": log.z, "fz": log.fz, "vz_cmd": log.vz_cmd} | columns
    write_log(path, **cols, trial=log.trial, meta=meta)
    return path


# --------------------------------------------------------------------------- no silent overwrites


def test_train_refuses_its_finished_run_with_fewer_epochs_unless_overwrite(logs, tmp_path, capsys):
    a, _ = logs
    out = tmp_path / "sa2"
    assert _run(capsys, "train", "--data", a, "--out", out, "--epochs", "3", *TRAIN)[0] == 0
    model = (out / "model" / "model.ckpt").read_bytes()
    rc, _, err = _run(capsys, "train", "--data", a, "--out", out, "--epochs", "2", *TRAIN)
    line = _error_line(err)
    assert rc == 2 and str(out) in line and "--overwrite" in line and "holds a training run with other settings" in line
    assert (out / "model" / "model.ckpt").read_bytes() == model  # untouched
    assert _run(capsys, "train", "--data", a, "--out", out, "--epochs", "2", *TRAIN, "--overwrite")[0] == 0
    assert json.loads((out / "metrics.json").read_text())["epochs"] == 2
    assert json.loads((out / "config.json").read_text())["epochs"] == 2


def test_train_refuses_other_logs_in_its_folder(logs, tmp_path, capsys):
    a, b = logs
    out = tmp_path / "run"
    assert _run(capsys, "train", "--data", a, "--out", out, "--epochs", "1", *TRAIN)[0] == 0
    rc, _, err = _run(capsys, "train", "--data", b, "--out", out, "--epochs", "1", *TRAIN)
    line = _error_line(err)
    assert rc == 2 and "holds a training run of other inputs (data_sha256 differ" in line and "--overwrite" in line
    assert _run(capsys, "train", "--data", b, "--out", out, "--epochs", "1", *TRAIN, "--overwrite")[0] == 0


def test_train_refuses_a_sweep_folder_and_overwrite_replaces_it(logs, tmp_path, capsys):
    out = tmp_path / "sw"
    sweep = ["sweep", "--out", out, "--cell", "ideal", "--kp", "1e-3", "--ki", "1e-2", "--references", "step/old",
             "--seeds", "1", "--steps", "200", "--no-progress", "--no-plots"]
    assert _run(capsys, *sweep)[0] == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    rc, _, err = _run(capsys, "train", "--data", logs[0], "--out", out, "--epochs", "1", *TRAIN)
    line = _error_line(err)
    assert rc == 2 and "holds a sweep" in line and "not a training run" in line and "--overwrite" in line
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before  # config.json, manifest.json kept
    assert _run(capsys, "train", "--data", logs[0], "--out", out, "--epochs", "1", *TRAIN, "--overwrite")[0] == 0
    names = {p.name for p in out.iterdir()}
    assert {"model", "metrics.json", "config.json"} <= names and not {"results.csv", "chunks", "summary.json"} & names
    assert json.loads((out / RUN_FILE).read_text())["what"] == "a training run"


def test_identify_refuses_a_train_folder_and_overwrite_replaces_it(logs, tmp_path, capsys):
    a, _ = logs
    out = tmp_path / "t"
    assert _run(capsys, "train", "--data", a, "--out", out, "--epochs", "1", *TRAIN)[0] == 0
    config = (out / "config.json").read_bytes()
    rc, _, err = _run(capsys, "identify", "--data", a, "--out", out, *IDENTIFY)
    line = _error_line(err)
    assert rc == 2 and "holds a training run" in line and "not an identify run" in line and "--overwrite" in line
    assert (out / "config.json").read_bytes() == config and (out / "model").is_dir()
    assert _run(capsys, "identify", "--data", a, "--out", out, *IDENTIFY, "--overwrite")[0] == 0
    names = {p.name for p in out.iterdir()}
    assert {"params.json", "report.json", "config.json"} <= names and not {"model", "train_state.ckpt"} & names


@pytest.mark.parametrize("argv", [
    ["collect", "--trials", "1", "--samples", "100"],
    ["sweep", "--kp", "1e-3", "--ki", "1e-2", "--steps", "100"],
    ["tune", "--steps", "100"],
    ["robust", "--scale", "tiny", "--controllers", "P"],
    ["reproduce", "--scale", "tiny"],
    ["identify", "--data", "LOG", *IDENTIFY],
    ["train", "--data", "LOG", "--epochs", "1", *TRAIN],
], ids=lambda a: a[0])
def test_every_writing_command_refuses_another_runs_folder_before_any_work(argv, logs, tmp_path, capsys):
    out = tmp_path / "other"
    out.mkdir()
    check_run_folder(out, {"config.json": {"x": 1}}, what="an imaginary run")
    before = sorted(p.name for p in out.iterdir())
    argv = [str(logs[0]) if a == "LOG" else a for a in argv]
    rc, _, err = _run(capsys, argv[0], "--out", out, *argv[1:])
    line = _error_line(err)
    assert rc == 2 and f"{out} holds an imaginary run" in line and "--overwrite" in line, line
    assert sorted(p.name for p in out.iterdir()) == before


def test_overwrite_keeps_the_runs_inputs_and_files_that_were_there_first(logs, tmp_path, capsys):
    out = tmp_path / "data"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    check_run_folder(out, {"config.json": {"n_trials": 2}}, what="a collect run")
    synthetic_log(n_trials=2, n_samples=400, seed=1).write(out / "logs.csv")  # the collect run's output
    rc, _, err = _run(capsys, "train", "--data", out / "logs.csv", "--out", out, "--epochs", "1", *TRAIN, "--overwrite")
    assert rc == 2 and f"--overwrite would remove {out / 'logs.csv'}, which this command reads" in _error_line(err)
    assert (out / "logs.csv").exists() and (out / "config.json").exists()
    assert clear_run_folder(out) == ["config.json", "logs.csv", "logs.csv.json", RUN_FILE]
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_a_cell_file_whose_notes_changed_is_the_same_run_and_a_changed_parameter_is_not(tmp_path):
    """A newer softforce may describe a cell in other words (its description and sources): a run folder made with the
    older text resumes, and takes the new text; a changed parameter of the cell is another run."""
    from softforce.cells import load_cell

    cell = load_cell("study").to_dict()
    out = tmp_path / "sweep"
    out.mkdir()
    older = cell | {"sources": {**cell["sources"], "latency_steps": "an older note"}, "description": "older words"}
    check_run_folder(out, {"config.json": {"x": 1}, "cell.json": older}, what="a sweep")
    check_run_folder(out, {"config.json": {"x": 1}, "cell.json": cell}, what="a sweep")  # resumes
    assert json.loads((out / "cell.json").read_text()) == json.loads(json.dumps(cell))
    slower = cell | {"latency_steps": cell["latency_steps"] + 1}
    with pytest.raises(UsageError, match=r"holds a sweep with other settings \(.*cell.json\)"):
        check_run_folder(out, {"config.json": {"x": 1}, "cell.json": slower}, what="a sweep")


def test_render_refuses_a_clip_made_with_other_settings(tmp_path, capsys):
    from softforce.jobs import render

    clip = tmp_path / "clip.gif"
    clip.write_bytes(b"GIF89a")
    (tmp_path / "clip.gif.json").write_text(json.dumps({"config": {"seconds": 3.0}}))

    class Simulated(Exception):
        pass

    with mock.patch.object(render, "simulate", side_effect=Simulated):
        rc, _, err = _run(capsys, "render", "--out", clip, "--seconds", "1")
        line = _error_line(err)
        assert rc == 2 and f"{clip} was made by softforce render with other settings" in line and "--overwrite" in line
        assert clip.exists()
        with mock.patch("softforce.jobs.render.gl_backend", return_value="osmesa"), pytest.raises(Simulated):
            cli.main(["render", "--out", str(clip), "--seconds", "1", "--overwrite", "--debug"])
    assert not clip.exists() and not (tmp_path / "clip.gif.json").exists()  # cleared before the work


def test_a_model_trained_at_another_rate_is_refused_where_it_is_used(tmp_path, capsys):
    log = tmp_path / "fast.csv"
    synthetic_log(n_trials=2, n_samples=1600, seed=1, sample_rate_hz=500.0).write(log)
    run = tmp_path / "run"
    assert _run(capsys, "train", "--data", log, "--out", run / "train", "--epochs", "1", *TRAIN)[0] == 0
    assert json.loads((run / "train" / "manifest.json").read_text())["config"]["sample_rate_hz"] == 500.0
    wrong = "was trained on logs sampled at 500 Hz, but would run at 125 Hz here"
    rc, _, err = _run(capsys, "tune", "--out", tmp_path / "tuned", "--model", run / "train" / "model", "--steps", "100")
    assert rc == 2 and wrong in _error_line(err) and not (tmp_path / "tuned").exists()
    (run / "results.json").write_text(json.dumps({"model": {"model_dir": "train/model"}}))
    with mock.patch("softforce.jobs.render.gl_backend", return_value="osmesa"):
        rc, _, err = _run(capsys, "render", "--out", tmp_path / "clip.gif", "--controller", "PI+FF", "--from", run,
                          "--gains", "1e-3,1e-2", "--seconds", "1")
    assert rc == 2 and wrong in _error_line(err) and not (tmp_path / "clip.gif").exists()


# --------------------------------------------------------------------------- units and signs


def _si_log(tmp_path, name="si.csv"):
    """A log in the schema's units and signs whose two trials lose contact now and then."""
    return _write(tmp_path / name, synthetic_log(n_trials=2, n_samples=2000, seed=1))


def _same_log(a, b):
    for k in ("t", "z", "fz", "vz_cmd"):
        np.testing.assert_allclose(getattr(a, k), getattr(b, k), rtol=1e-12, atol=1e-15, err_msg=k)


def test_a_log_in_mm_is_refused_and_read_with_units_mm(tmp_path):
    si = read_log(_si_log(tmp_path))
    mm = _write(tmp_path / "mm.csv", si, z=si.z * 1e3, vz_cmd=si.vz_cmd * 1e3)
    with pytest.raises(UsageError, match=r"column z reaches .* look like millimetres; declare --units mm"):
        read_log(mm)
    _same_log(read_log(mm, conventions=LogConventions(units="mm")), si)
    only_z = _write(tmp_path / "z_mm.csv", si, z=si.z * 1e3)
    with pytest.raises(UsageError, match=r"z travels \S+x as far as the integral of vz_cmd: z looks like millimetres "
                                         r"while vz_cmd is in m/s"):
        read_log(only_z)
    only_v = _write(tmp_path / "v_mm.csv", si, vz_cmd=si.vz_cmd * 1e3)
    with pytest.raises(UsageError, match=r"the integral of vz_cmd travels \S+x as far as z: vz_cmd looks like mm/s"):
        read_log(only_v)
    slow = _write(tmp_path / "slow_v_mm.csv", si, vz_cmd=si.vz_cmd * 100)  # within 1 m/s, 100x off z's motion
    assert np.abs(read_log(slow, conventions=LogConventions(units="m")).vz_cmd).max() < 1.0
    with pytest.raises(UsageError, match=r"the integral of vz_cmd travels \S+x as far as z: vz_cmd looks like mm/s"):
        read_log(slow)


def test_a_reversed_command_is_refused_whatever_is_declared(tmp_path):
    """read_log let a log whose vz_cmd alone has the other sign through (only convert's checker saw it)."""
    si = read_log(_si_log(tmp_path))
    rev = _write(tmp_path / "rev_v.csv", si, vz_cmd=-si.vz_cmd)
    for conv in (LogConventions(), LogConventions(force_sign=1, z_sign=1)):
        with pytest.raises(UsageError, match=r"vz_cmd has the sign opposite to z's motion .*: negate column vz_cmd"):
            read_log(rev, conventions=conv)
    # A trial that holds a force moves by the position's noise: its command is not read against it.
    t = np.arange(2000) / 125.0
    z = 2e-5 * np.sin(2 * np.pi * 1.3 * t)
    hold = Log(t=t, z=z, fz=5.0 + 0.1 * np.sin(2 * np.pi * 0.7 * t), vz_cmd=-np.gradient(z, t), trial=np.zeros(2000, int),
               source="hold.csv")
    check_conventions(hold)


def test_a_force_in_kn_and_metres_declared_as_millimetres_are_refused(tmp_path, capsys):
    """The data allow both: a tool that travels mm without a tenth of a newton, and newtons over micrometres."""
    si = read_log(_si_log(tmp_path))
    kn = _write(tmp_path / "kn.csv", si, fz=si.fz / 1000)
    with pytest.raises(UsageError, match=r"column fz never exceeds \S+ N while z travels \S+ mm: the force looks like kN"):
        read_log(kn)
    rc, _, err = _run(capsys, "train", "--data", kn, "--out", tmp_path / "t", "--epochs", "1", *TRAIN)
    assert rc == 2 and "the force looks like kN" in _error_line(err) and not (tmp_path / "t").exists()
    with pytest.raises(UsageError, match=r"a stiffness of \S+ N/m, beyond the 1e\+06 N/m of any sponge: declared --units mm"):
        read_log(_si_log(tmp_path), conventions=LogConventions(units="mm"))


def test_an_empty_out_is_refused_not_read_as_the_working_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine.txt").write_text("mine")
    for argv in (["sweep", "--kp", "1e-3", "--ki", "1e-2", "--steps", "100"], ["convert", "--in", "x.csv"]):
        rc, _, err = _run(capsys, *argv, "--out", "")
        assert rc == 2 and "--out is empty" in _error_line(err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.txt"]


@pytest.mark.parametrize("argv, message", [
    (["sweep", "--kp", "1e-3,,1e-2"], "--kp must be a comma-separated list of numbers"),  # an empty item: not dropped
    (["sweep", "--kp", "1e-2:1e-3:3"], "0 < lo <= hi"),
    (["robust", "--stiffness", "1,,2"], "--stiffness must be a comma-separated list of numbers"),
    (["reproduce", "--eval-seeds", "1"], "ReproduceConfig.eval_seeds must be in [2, 4096] (got 1)"),
    (["identify", "--data", "LOG", "--init", "INIT"], "k_eq_n_per_m must be at most 1e+06 N/m, as in a cell file"),
    (["convert", "--in", "MISSING"], "no such file"),
    (["tune", "--model", "LOG", "--steps", "100"], "is a file, not a folder with model.ckpt in it"),
    (["render", "--trace", "LOG"], "is not a trace: give the FILE.npz"),
    (["robust", "--scale", "tiny", "--from", "TRAINED"], "holds a training run, not a softforce reproduce output"),
], ids=lambda a: "-".join(a[:2]) if isinstance(a, list) else "")
def test_implausible_or_malformed_input_is_refused_before_any_work(argv, message, logs, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", ""))  # whatever a command sets is undone after the test
    if not os.environ["MUJOCO_GL"]:
        monkeypatch.delenv("MUJOCO_GL")
    init = tmp_path / "init.json"
    init.write_text(json.dumps({"k_eq_n_per_m": 1e12, "k_branch_n_per_m": [900, 600, 600], "tau_branch_s": [0.1, 1, 10]}))
    trained = tmp_path / "trained"
    trained.mkdir()
    check_run_folder(trained, {"config.json": {"epochs": 1}}, what="a training run")
    subs = {"LOG": logs[0], "INIT": init, "MISSING": tmp_path / "nosuch.csv", "TRAINED": trained}
    out = tmp_path / {"convert": "out.csv", "render": "out.gif"}.get(argv[0], "out")
    rc, _, err = _run(capsys, *[subs.get(a, a) for a in argv], "--out", out)
    assert rc == 2 and message in _error_line(err), err
    assert not out.exists()


def test_a_log_with_t_in_ms_gets_a_hint_and_reads_with_units_ms(tmp_path):
    si = read_log(_si_log(tmp_path))
    ms = _write(tmp_path / "ms.csv", si, t=si.t * 1e3, meta={"sample_rate_hz": 125.0})
    with pytest.raises(UsageError, match=r"is t in milliseconds\? .*declare --units ms"):
        read_log(ms)
    (tmp_path / "ms.csv.json").unlink()  # no sidecar: the default rate, and the same hint
    with pytest.raises(UsageError, match=r"is t in milliseconds\?"):
        read_log(ms)
    _same_log(read_log(ms, conventions=LogConventions(units="ms")), si)
    odd = _write(tmp_path / "odd.csv", si, t=si.t * 1e3 * 125 / 500, meta={"sample_rate_hz": 125.0})  # 500 Hz in ms
    with pytest.raises(UsageError, match=r"sampled at 0.5 Hz .*is t in milliseconds\? It would be 500 Hz in ms"):
        read_log(odd)


def test_a_tension_positive_force_is_refused_and_flipped_with_force_sign(tmp_path):
    si = read_log(_si_log(tmp_path))
    tension = _write(tmp_path / "tension.csv", si, fz=-si.fz)
    with pytest.raises(UsageError, match=r"the force falls as z rises .*the force is positive in tension: declare "
                                         r"--force-sign -1 .*sits flat at its maximum"):
        read_log(tension)
    _same_log(read_log(tension, conventions=LogConventions(force_sign=-1)), si)
    quiet = synthetic_log(n_trials=2, n_samples=400, seed=1)  # no contact loss: the log cannot tell which
    with pytest.raises(UsageError, match=r"the force falls as z rises .*: either z is positive out of the sponge, .*declare "
                                         r"--z-sign -1 .*, or the force is positive in tension: declare --force-sign -1"):
        read_log(_write(tmp_path / "quiet.csv", quiet, fz=-quiet.fz))


def test_a_base_frame_z_is_refused_by_identify_and_flipped_with_z_sign(tmp_path, capsys):
    from softforce.contact import default_sponge

    si = simulated_log(default_sponge(), n_trials=2, n_samples=400, seed=0)  # the shape of logs[0]: the same programs
    base = _write(tmp_path / "base.csv", si, z=-si.z, vz_cmd=-si.vz_cmd)
    rc, _, err = _run(capsys, "identify", "--data", base, "--out", tmp_path / "fit", *IDENTIFY)
    line = _error_line(err)
    assert rc == 2 and "base-frame z pointing up (pressing makes z decrease): declare --z-sign -1" in line, line
    assert not (tmp_path / "fit").exists()
    assert _run(capsys, "identify", "--data", base, "--out", tmp_path / "fit", *IDENTIFY, "--z-sign=-1")[0] == 0
    # with contact loss in the log the force's floor tells which of the two is reversed
    synth = read_log(_si_log(tmp_path))
    with pytest.raises(UsageError, match=r"declare --z-sign -1 .*sits flat at its minimum"):
        read_log(_write(tmp_path / "base2.csv", synth, z=-synth.z, vz_cmd=-synth.vz_cmd))


def test_a_sidecar_declares_the_units_and_a_conflicting_option_is_refused(tmp_path):
    si = read_log(_si_log(tmp_path))
    mm = _write(tmp_path / "mm.csv", si, z=si.z * 1e3, vz_cmd=si.vz_cmd * 1e3, meta={"units": "mm", "z_sign": 1})
    log = read_log(mm)
    _same_log(log, si)
    assert log.meta["converted_from"] == {"units": "mm", "z_sign": 1} and "units" not in log.meta
    with pytest.raises(UsageError, match=r"declares units='mm' but 'm' was given"):
        read_log(mm, conventions=LogConventions(units="m"))


def test_train_refuses_a_log_in_mm(tmp_path, capsys):
    si = read_log(_si_log(tmp_path))
    mm = _write(tmp_path / "mm.csv", si, z=si.z * 1e3, vz_cmd=si.vz_cmd * 1e3)
    rc, _, err = _run(capsys, "train", "--data", mm, "--out", tmp_path / "o", "--epochs", "1", *TRAIN)
    assert rc == 2 and "--units mm" in _error_line(err) and not (tmp_path / "o").exists()


# --------------------------------------------------------------------------- diverged training


def test_diverged_training_fails_against_the_persistence_baseline_unless_kept(logs, tmp_path, capsys):
    a, _ = logs
    args = ["train", "--data", a, "--epochs", "2", "--learning-rate", "1e9", *TRAIN[:-1]]
    rc, _, err = _run(capsys, *args, "--out", tmp_path / "o")
    line = _error_line(err)
    assert rc == 1 and "times that of repeating the previous velocity" in line and "--keep-worse keeps it" in line
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["quality"] == "failed" and m["test_mae_mps"] > 2 * m["naive_previous_velocity_test_mae_mps"]
    assert not (tmp_path / "o" / "model").exists()
    rc, out, err = _run(capsys, *args, "--out", tmp_path / "kept", "--keep-worse")
    assert rc == 0 and (tmp_path / "kept" / "model" / "model.ckpt").exists()
    assert "persistence baseline (the previous velocity repeated)" in out
    assert "warning: the model's test MAE" in err and "kept as asked (--keep-worse)" in err


# --------------------------------------------------------------------------- nothing left behind


def test_train_failing_validation_leaves_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,z,fz\n0,0,0\n")
    assert _run(capsys, "train", "--data", bad, "--out", tmp_path / "new", "--epochs", "1")[0] == 2
    assert not (tmp_path / "new").exists()
    (tmp_path / "empty").mkdir()
    assert _run(capsys, "train", "--data", bad, "--out", tmp_path / "empty", "--epochs", "1")[0] == 2
    assert list((tmp_path / "empty").iterdir()) == []


@contextlib.contextmanager
def _full_disk_for(pattern: str):
    """`os.fsync` fails with ENOSPC on files whose path matches the regex `pattern` (a disk that fills up there)."""
    import re

    real = os.fsync

    def fsync(fd):
        if re.search(pattern, os.readlink(f"/proc/self/fd/{fd}")):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd)

    with mock.patch("os.fsync", fsync):
        yield


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/fd")
def test_collect_on_a_full_disk_leaves_no_orphan_sidecar(tmp_path, capsys):
    out = tmp_path / "c"
    with _full_disk_for(r"/\.logs\.csv\.(?!json)"):  # the log's temporary file, not its sidecar's
        rc, _, err = _run(capsys, "collect", "--out", out, "--trials", "1", "--samples", "100", "--cell", "ideal")
    assert rc == 1 and "No space left on device" in _error_line(err)
    assert not out.exists()  # neither logs.csv.json nor the folder


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/fd")
def test_write_log_replaces_the_log_and_its_sidecar_together_or_not_at_all(tmp_path):
    log = synthetic_log(n_trials=2, n_samples=400, seed=1)  # the logs fixture's: no new program
    path = tmp_path / "run.csv"
    with _full_disk_for(r"/\.run\.csv\.(?!json)"), pytest.raises(OSError):
        log.write(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    log.write(path)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with _full_disk_for(r"/\.run\.csv\.json\."), pytest.raises(OSError):
        dataclasses.replace(log, meta={"other": 1}).write(path)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_render_mp4_without_imageio_ffmpeg_refuses_before_simulating(tmp_path, capsys):
    from softforce.jobs import render

    with mock.patch.dict(sys.modules, {"imageio_ffmpeg": None}), \
            mock.patch.object(render, "simulate", side_effect=AssertionError("simulated")):
        rc, _, err = _run(capsys, "render", "--out", tmp_path / "clip.mp4", "--seconds", "1")
    assert rc == 2 and "writing MP4 needs imageio-ffmpeg" in _error_line(err)
    assert list(tmp_path.iterdir()) == []


@contextlib.contextmanager
def _read_only(folder: Path):
    """`folder` made read-only; as root (whom permissions do not stop) creating files in it fails as for a user."""
    folder.chmod(0o555)
    real_open, real_mkdir = os.open, os.mkdir
    def inside(path):
        return Path(os.fspath(path)).absolute().is_relative_to(folder)

    def os_open(path, flags, *a, **k):
        if flags & os.O_CREAT and inside(path):
            raise PermissionError(errno.EACCES, "Permission denied", os.fspath(path))
        return real_open(path, flags, *a, **k)

    def os_mkdir(path, *a, **k):
        if inside(path):
            raise PermissionError(errno.EACCES, "Permission denied", os.fspath(path))
        return real_mkdir(path, *a, **k)

    try:
        if os.geteuid() == 0:
            with mock.patch("os.open", os_open), mock.patch("os.mkdir", os_mkdir):
                yield
        else:
            yield
    finally:
        folder.chmod(0o755)


@pytest.mark.parametrize("argv", [
    ["train", "--data", "LOG", "--out", "RO/run"], ["collect", "--out", "RO/run"], ["identify", "--data", "LOG", "--out", "RO"],
    ["sweep", "--out", "RO/run"], ["tune", "--out", "RO/run"], ["robust", "--out", "RO/run"], ["reproduce", "--out", "RO"],
    ["render", "--out", "RO/clip.gif"], ["ac-variants", "--from", "RO", "--out", "RO/run"], ["calibrate", "--data", "LOG", "--out", "RO/c"],
], ids=lambda a: a[0])
def test_a_read_only_output_folder_is_refused_at_once_by_every_command(argv, logs, tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    argv = [str(logs[0]) if a == "LOG" else a.replace("RO", str(ro)) for a in argv]
    with _read_only(ro), mock.patch.object(cli, "_subcommands", _no_main(cli._subcommands)):
        rc, _, err = _run(capsys, *argv)
    line = _error_line(err)
    assert rc == 2 and "is not writable (permission denied); choose another --out" in line, line
    assert list(ro.iterdir()) == []


def _no_main(subcommands):
    """The subcommands, each of whose main fails the test if it is reached (the check comes before any work)."""
    def refuse(name):
        return lambda args: pytest.fail(f"{name} ran")

    def wrapped(*args, **kwargs):
        return [c if c.stub else dataclasses.replace(c, main=refuse(c.name)) for c in subcommands(*args, **kwargs)]
    return wrapped


# --------------------------------------------------------------------------- run folders


def test_stages_redo_a_truncated_json_and_a_truncated_arrays_file(tmp_path):
    lines = []
    stages = Stages(tmp_path, log=lines.append)
    stages.save_arrays("traces", {"f": np.arange(1000.0)}, compressed=True)
    stages.save("evaluate", {"mse": 1.0})
    stages.save("tune", {"kp": 1e-3})
    assert stages.done("evaluate", arrays="traces") and stages.done("tune")
    stages.path("tune").write_text('{"kp": 0.0')
    raw = stages.path("traces", ".npz").read_bytes()
    stages.path("traces", ".npz").write_bytes(raw[: len(raw) // 2])
    assert not stages.done("tune") and not stages.done("evaluate", arrays="traces")
    assert lines[0] == (f"[tune] {stages.path('tune')} is damaged (JSONDecodeError: Expecting ',' delimiter: line 1 column 11 "
                        f"(char 10)); doing the stage again")
    assert lines[1] == f"[evaluate] {stages.path('traces', '.npz')} is damaged (BadZipFile); doing the stage again"
    with pytest.raises(UsageError, match=r"\[traces\] .*traces.npz is missing or damaged; run the job again"):
        stages.load_arrays("traces", required=True)


@pytest.mark.slow
def test_reproduce_redoes_a_truncated_stage_and_truncated_traces(tmp_path, capsys):
    """A finished tiny reproduce (about a minute on 2 cores), its tune.json and traces.npz truncated, run again."""
    out = tmp_path / "study"
    assert _run(capsys, "reproduce", "--out", out, "--scale", "tiny")[0] == 0
    before = json.loads((out / "results.json").read_text())
    tune = out / "stages" / "tune.json"
    tune.write_text(tune.read_text()[:20])
    traces = out / "stages" / "traces.npz"
    traces.write_bytes(traces.read_bytes()[:1000])
    rc, printed, err = _run(capsys, "reproduce", "--out", out, "--scale", "tiny")
    assert rc == 0, err
    assert f"[tune] {tune} is damaged (JSONDecodeError" in printed and f"[evaluate] {traces} is damaged (BadZipFile)" in printed
    assert "internal error" not in err
    after = json.loads((out / "results.json").read_text())
    before.pop("timings_s"), after.pop("timings_s")
    assert after == before


# --------------------------------------------------------------------------- messages


def test_time_going_backwards_is_reported_in_plain_numbers(tmp_path):
    log = synthetic_log(n_trials=2, n_samples=400, seed=1)  # the logs fixture's: no new program
    t = log.t.copy()
    t[301] = 2.3  # after t[300] = 2.4 s
    with pytest.raises(UsageError) as e:
        read_log(_write(tmp_path / "back.csv", log, t=t))
    assert "time does not increase within trial 0 (t=2.3 s after 2.4 s)" in str(e.value) and "np.float64" not in str(e.value)


def test_a_semicolon_separated_log_gets_a_separator_hint(tmp_path):
    path = tmp_path / "excel.csv"
    path.write_text("t;z;fz;vz_cmd\n0,0;0,0;0,0;0,0\n")
    with pytest.raises(UsageError, match=r"header row: the header is one field, 't;z;fz;vz_cmd': the file looks "
                                         r"semicolon-separated, but a log is comma-separated"):
        read_log(path)


def test_a_negative_kp_list_gets_the_fields_message(tmp_path, capsys):
    rc, _, err = _run(capsys, "sweep", "--out", tmp_path / "s", "--kp", "-1e-3,1e-3")
    line = _error_line(err)
    assert rc == 2 and "SweepConfig.kp must be in (0.0, 1.0]" in line and "expected one argument" not in line


@pytest.mark.parametrize("command", ["sweep", "reproduce", "train", "collect"])
def test_an_out_that_is_a_file_gets_a_clear_message(command, logs, tmp_path, capsys):
    f = tmp_path / "taken"
    f.write_text("x")
    extra = ["--data", str(logs[0])] if command == "train" else []
    rc, _, err = _run(capsys, command, "--out", f, *extra)
    line = _error_line(err)
    assert rc == 2 and f"--out {f} exists and is not a folder" in line and "Errno" not in line


def test_rollout_takes_a_force_reference_as_a_plain_array(tmp_path):
    import jax

    from softforce import trajectories as tr
    from softforce.control import PIController, PIParams
    from softforce.plants import AxisPlant
    from softforce.rollout import rollout, rollout_batch

    plant, ctrl, gains, key = AxisPlant(), PIController(), PIParams(5e-4, 5e-3), jax.random.key(0)
    ref = tr.study_force_reference("step", "old", n_samples=200)
    run = jax.jit(lambda r: rollout(plant, plant.default_params(), ctrl, gains, key, force_ref=r).trace.force_n)
    np.testing.assert_array_equal(run(ref.value), run(ref))  # the rate of a force reference is not used
    # jitted: one program, not one per operation; the array stays a numpy array (a constant) for rollout_batch
    batch = jax.jit(lambda: rollout_batch(plant, plant.default_params(), ctrl, gains, jax.random.split(key, 2),
                                          force_ref=np.stack([np.asarray(ref.value)] * 2)).trace.force_n)()
    assert batch.shape == (2, 200)
    with pytest.raises(UsageError, match=r"force_ref as an array must have shape \(T,\) \(samples, at least 2\), got shape "
                                         r"\(2, 200\)"):
        rollout(plant, plant.default_params(), ctrl, gains, key, force_ref=np.zeros((2, 200)))
    with pytest.raises(UsageError, match=r"force_ref must be a softforce.trajectories.Reference or an array .*\(got dict\)"):
        rollout(plant, plant.default_params(), ctrl, gains, key, force_ref={"value": 1})


def test_identify_starts_from_a_given_guess(tmp_path, capsys):
    from softforce.contact import KelvinVoigt

    log = simulated_log(KelvinVoigt(), n_trials=2, n_samples=400, seed=0)  # the shape of logs[0]: the same programs
    data = _write(tmp_path / "kv.csv", log)
    common = ["identify", "--data", data, *IDENTIFY]
    assert _run(capsys, *common, "--out", tmp_path / "a")[0] == 0
    first = json.loads((tmp_path / "a" / "report.json").read_text())
    assert first["rmse_fit_n"] < first["initial_rmse_fit_n"]  # the fit moved: the default start would not match
    assert _run(capsys, *common, "--out", tmp_path / "b", "--init", tmp_path / "a" / "params.json")[0] == 0
    again = json.loads((tmp_path / "b" / "report.json").read_text())
    np.testing.assert_allclose(again["initial_rmse_fit_n"], first["rmse_fit_n"], rtol=1e-9)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"stiffness_n_per_m": 1000.0}))
    rc, _, err = _run(capsys, *common, "--out", tmp_path / "c", "--init", bad)
    assert rc == 2 and "missing damping_ns_per_m; the kelvin_voigt law" in _error_line(err) and not (tmp_path / "c").exists()


def test_a_collection_whose_trials_failed_exits_1_and_its_log_is_refused_downstream(tmp_path, capsys, monkeypatch):
    """A cell the plant cannot simulate (a 0.1 kg undamped arm of 1e8 N/m: diverged at sample 0) wrote a log of
    frozen samples with exit 0, and identify fitted a 25 N/m sponge to it (the audit's finding): now collect
    exits 1 naming the failure, and read_log, so train, identify and calibrate, refuses the log. (Such a cell is
    refused when it loads now, `softforce.cells.MAX_AXIS_STEP`: lifted here to reach the simulation.)"""
    from softforce.cells import load_cell

    monkeypatch.setattr("softforce.cells.MAX_AXIS_STEP", float("inf"))

    cell = load_cell("study").to_dict()
    cell["name"], cell["arm"] = "unstable", {"mass_kg": 0.1, "stiffness_n_per_m": 1e8, "damping_ns_per_m": 0.0}
    (tmp_path / "unstable.json").write_text(json.dumps(cell))
    rc, _, err = _run(capsys, "collect", "--out", tmp_path / "col", "--cell", tmp_path / "unstable.json", "--trials", "2",
                      "--samples", "400", "--no-progress")  # the 2 x 400 program of tests/test_faults.py's collection
    assert rc == 1 and "2 of 2 trials failed in the simulation (trial 0: diverged" in err, err
    log = tmp_path / "col" / "logs.csv"
    with pytest.raises(UsageError, match=r"its sidecar marks 2 of 2 trials as failed in the simulation \(trial 0: diverged"):
        read_log(log)
    for argv in (["identify", "--data", log, "--out", tmp_path / "id"], ["train", "--data", log, "--out", tmp_path / "tr"],
                 ["calibrate", "--data", log, "--out", tmp_path / "cal"]):
        rc, _, err = _run(capsys, *argv)
        assert rc == 2 and "trials as failed in the simulation" in _error_line(err), (argv, err)
        assert not (tmp_path / argv[-1].name).exists()


def test_reproduce_stops_after_a_collection_whose_trials_failed(tmp_path, capsys, monkeypatch):
    """reproduce went on to train on the frozen samples; now it stops at collect, which stays unfinished."""
    from softforce.cells import load_cell

    monkeypatch.setattr("softforce.cells.MAX_AXIS_STEP", float("inf"))  # such a cell is refused when it loads
    cell = load_cell("study").to_dict()
    cell["name"], cell["arm"] = "unstable", {"mass_kg": 0.1, "stiffness_n_per_m": 1e8, "damping_ns_per_m": 0.0}
    (tmp_path / "unstable.json").write_text(json.dumps(cell))
    rc, _, err = _run(capsys, "reproduce", "--out", tmp_path / "run", "--scale", "tiny", "--cell", tmp_path / "unstable.json",
                      "--no-progress")
    assert rc == 1 and "collect: 5 of 5 trials failed in the simulation of cell unstable (trial 0: diverged" in err, err
    assert not (tmp_path / "run" / "stages" / "collect.json").exists() and not (tmp_path / "run" / "train").exists()


def test_a_sweep_or_robust_whose_stiffest_sponge_the_axis_plant_cannot_integrate_is_refused(tmp_path):
    """A 1 kg arm is fine on the cell's sponge (2 ms x sqrt(k/m) = 0.39) but not on 100 times it (1.22): the
    rows would chatter into protective stops, read as the controller's failures."""
    from softforce.cells import load_cell
    from softforce.jobs.robustness import RobustnessConfig
    from softforce.jobs.sweep import SweepConfig, run_sweep

    cell = load_cell("study").to_dict()
    cell["name"], cell["arm"]["mass_kg"] = "light", 1.0
    path = tmp_path / "light.json"
    path.write_text(json.dumps(cell))
    message = "--stiffness 100 on cell light: the axis plant cannot integrate this arm"
    with pytest.raises(UsageError, match=re.escape(message)):
        run_sweep(tmp_path / "sweep", SweepConfig(cell=str(path), stiffness_scales=(1.0, 100.0), n_steps=100), progress=False)
    assert not (tmp_path / "sweep").exists()
    with pytest.raises(UsageError, match=re.escape(message)):
        RobustnessConfig(cell=str(path), stiffness_scales=(1.0, 100.0))
    RobustnessConfig(cell=str(path), stiffness_scales=(1.0, 100.0), plant="mjx")  # the MJX plant has its own arm
