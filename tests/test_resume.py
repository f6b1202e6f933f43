"""Interruption, resume and determinism of the commands that write folders.

A `sweep` killed with SIGKILL and a `train` interrupted with SIGINT (each a real
``softforce`` subprocess, signalled from here once its first chunk is on disk) resume
when started again with the same arguments and end bitwise identical to an
uninterrupted run, which also shows that two runs with the same seed and configuration
give the same bytes on a CPU. A folder locked by another live process is refused by
every command that writes one, with one clear line. (`reproduce` has its kill-resume
test in test_cli.py.)

The subprocesses pause briefly after saving each chunk, so the signal lands after a
known amount of work and the test cannot race past the end of the run; the atomic
writes make the moment of a kill irrelevant otherwise, and the damaged or half-written
chunk files a kill during a write would leave without them are planted and must be
recomputed.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from softforce import checkpoint
from softforce.cli import main

# Runs `softforce ARGS` in a fresh interpreter, pausing SAVER_PAUSE_S after every call of
# softforce.jobs.<module>.<saver> (the function that writes one chunk atomically) and printing SAVED.
_PAUSING = textwrap.dedent(
    """
    import importlib, signal, sys, time
    # Ctrl-C as at a terminal, even where this test runs in the background (an `&` job of a shell
    # starts with SIGINT ignored, and Python then keeps it ignored in every process below).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    module, saver = sys.argv[1], sys.argv[2]
    m = importlib.import_module(f"softforce.jobs.{module}")
    real = getattr(m, saver)

    def save_then_pause(*args, **kwargs):
        real(*args, **kwargs)
        print("SAVED", flush=True)
        time.sleep(2.0)

    setattr(m, saver, save_then_pause)
    from softforce.cli import main
    sys.exit(main(sys.argv[3:]))
    """
)


def _interrupt_after_first_save(module, saver, args, sig):
    """Start ``softforce ARGS`` in a subprocess, send `sig` once its first chunk is saved; (rc, stderr)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen([sys.executable, "-u", "-c", _PAUSING, module, saver, *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:
            if line.strip() == "SAVED":
                os.kill(proc.pid, sig)
                break
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, err


def _manifest_ok(out, argv, seed):
    m = json.loads((out / "manifest.json").read_text())
    assert m["command_line"] == ["softforce", *argv]
    assert m["seed"] == seed and m["config"] and m["devices"]
    assert m["versions"]["jax"] and m["versions"]["softforce"]
    return m


SWEEP = ["--kp", "1e-3,3e-3", "--ki", "1e-2,3e-2", "--references", "sinusoid/old,step/old", "--seeds", "1",
         "--steps", "300", "--chunk-size", "2", "--seed", "4", "--no-progress", "--no-plots"]


def test_sweep_killed_midway_resumes_to_identical_bytes(tmp_path, capsys):
    killed, whole = tmp_path / "killed", tmp_path / "whole"
    argv = ["sweep", "--out", str(killed), *SWEEP]
    rc, _ = _interrupt_after_first_save("runner", "save_chunk", argv, signal.SIGKILL)
    assert rc == -signal.SIGKILL
    chunks = sorted(p.name for p in (killed / "chunks").iterdir())
    assert chunks == ["chunk_00000.npz"] and not (killed / "results.csv").exists()
    assert (killed / ".softforce.lock").exists()  # left by the killed run; its pid is gone
    # What a kill during a non-atomic write would leave: a damaged chunk and a stray temporary file.
    (killed / "chunks" / "chunk_00001.npz").write_bytes((killed / "chunks" / "chunk_00000.npz").read_bytes()[:100])
    (killed / "chunks" / ".chunk_00002.npz.x.tmp").write_bytes(b"partial")

    capsys.readouterr()
    assert main(argv) == 0
    assert "resuming: 1 of 4 chunks done earlier" in capsys.readouterr().out
    assert main(["sweep", "--out", str(whole), *SWEEP]) == 0
    for name in ("results.csv", "summary.json", "config.json"):
        assert (killed / name).read_bytes() == (whole / name).read_bytes(), name
    assert not (killed / ".softforce.lock").exists()
    _manifest_ok(killed, argv, 4)


def _train_setup(tmp_path):
    from softforce.jobs.synthetic import synthetic_log

    log = tmp_path / "log.csv"
    synthetic_log(n_trials=2, n_samples=400, seed=1).write(log)
    cfg = tmp_path / "train.json"
    cfg.write_text(json.dumps({"epochs": 6, "chunk_epochs": 2, "batch_size": 32, "hidden": [8, 8], "seed": 2}))
    return log, cfg


@pytest.mark.e2e
def test_train_interrupted_resumes_to_identical_model(tmp_path, capsys):
    """SIGINT a training run (a fresh process) after its first saved chunk; the rerun resumes to the same model. In
    the fast suite: tests/test_model.py's `test_run_train_end_to_end_deterministic_and_resumable` (a run stopped
    after two epochs resumes to the uninterrupted run's model and history) and the SIGKILLed sweep below."""
    log, cfg = _train_setup(tmp_path)
    common = ["--data", str(log), "--config", str(cfg), "--no-progress", "--no-plots", "--keep-worse"]
    killed, whole = tmp_path / "killed", tmp_path / "whole"
    argv = ["train", "--out", str(killed), *common]
    rc, err = _interrupt_after_first_save("train", "_save_state", argv, signal.SIGINT)
    assert rc == 130 and "interrupted; run it again with the same arguments to resume" in err
    assert (killed / "train_state.ckpt").exists() and not (killed / "model").exists()
    assert json.loads((killed / "manifest.json").read_text())["command_line"] == ["softforce", *argv]
    assert not (killed / ".softforce.lock").exists()  # released on the way out

    capsys.readouterr()
    assert main(argv) == 0
    assert "resumed from epoch 2" in capsys.readouterr().out
    assert main(["train", "--out", str(whole), *common]) == 0
    a, b = (checkpoint.load(d / "model" / "model.ckpt", kind="model").leaves for d in (killed, whole))
    assert list(a) == list(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    for name in ("history.csv", "metrics.json"):
        assert (killed / name).read_bytes() == (whole / name).read_bytes(), name
    m = _manifest_ok(killed, argv, 2)
    assert m["config"]["resumed_from_epoch"] == 2


def test_training_stops_on_a_non_finite_loss_with_one_line(tmp_path, capsys):
    log, cfg = _train_setup(tmp_path)
    cfg.write_text(json.dumps({"epochs": 6, "chunk_epochs": 2, "batch_size": 32, "hidden": [8, 8],
                               "learning_rate": 1e38}))
    assert main(["train", "--out", str(tmp_path / "o"), "--data", str(log), "--config", str(cfg), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "training loss became non-finite at epoch 1" in err[0]
    assert not (tmp_path / "o" / "model").exists() and not (tmp_path / "o" / "train_state.ckpt").exists()


_HOLD = ("import sys, time; from softforce._io import OutputLock\n"
         "with OutputLock(sys.argv[1]):\n    print('HELD', flush=True); time.sleep(300)")


def test_a_folder_in_use_is_refused_by_every_command(tmp_path, capsys):
    from softforce._io import OutputLock

    log, _ = _train_setup(tmp_path)
    out = tmp_path / "busy"
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "HELD"
        commands = {
            "reproduce": ["--scale", "tiny"],
            "sweep": SWEEP,
            "train": ["--data", str(log), "--epochs", "1"],
            "collect": ["--trials", "1", "--samples", "200"],
            "tune": ["--iterations", "1"],
            "identify": ["--data", str(log)],
        }
        for name, extra in commands.items():
            capsys.readouterr()
            t = time.time()
            assert main([name, "--out", str(out), *extra]) == 1, name
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and f"is in use by another softforce run (pid {holder.pid})" in err[0], (name, err)
            assert time.time() - t < 30, f"{name} did heavy work before taking the lock"
        assert not (out / "manifest.json").exists()
    finally:
        holder.kill()
        holder.wait()
    with OutputLock(out):  # the holder is gone: its stale lock is taken over
        assert (out / ".softforce.lock").read_text().strip() == str(os.getpid())
    assert not (out / ".softforce.lock").exists()


@pytest.mark.parametrize("bad", ["", "garbage\n"])
def test_an_unreadable_lock_file_is_taken_over(tmp_path, bad):
    from softforce._io import OutputLock

    (tmp_path / ".softforce.lock").write_text(bad)
    with OutputLock(tmp_path):
        pass
    assert not (tmp_path / ".softforce.lock").exists()


def test_a_second_lock_in_the_same_process_is_refused_and_the_file_goes_with_the_lock(tmp_path):
    """filelock's flock is per open file: a second lock on the folder in this process is refused too."""
    from softforce._io import OutputLock
    from softforce.errors import SoftforceError

    with OutputLock(tmp_path):
        assert (tmp_path / ".softforce.lock").read_text().strip() == str(os.getpid())
        with pytest.raises(SoftforceError, match=rf"is in use by another softforce run \(pid {os.getpid()}\)"):
            OutputLock(tmp_path).__enter__()
    assert not (tmp_path / ".softforce.lock").exists()
    with OutputLock(tmp_path):  # free again
        pass


def test_a_stage_record_waits_for_the_plots_before_it_and_a_failed_plot_stops_the_rest(tmp_path):
    """`Writer`: reproduce's plots and stage records, in order; after a failure nothing later is written."""
    import threading

    from softforce.jobs.runner import Stages, Writer

    def broken_plot():
        raise RuntimeError("the plot failed")

    gate = threading.Event()
    with pytest.raises(RuntimeError, match="the plot failed"):
        with Writer() as writer:
            stages = Stages(tmp_path, writer=writer)
            writer.submit(gate.wait, 30.0)  # a slow plot of the collect stage
            stages.save("collect", {"path": "data/logs.csv", "samples": np.int64(3)})
            assert stages.done("collect") and stages.load("collect") == {"path": "data/logs.csv", "samples": 3}
            assert not stages.path("collect").exists()  # on disk only after the plot before it
            gate.set()
            writer.submit(broken_plot)
            stages.save("train", {"test_mae": 1e-5})
    on_disk = Stages(tmp_path)
    assert on_disk.load("collect") == {"path": "data/logs.csv", "samples": 3}
    assert not on_disk.done("train")  # its plot failed: a rerun trains again
    assert writer.failed and not stages.done("train")  # nor does the run's own view claim it
    with pytest.raises(RuntimeError, match="the plot failed"):
        writer.wait()  # raised every time it is asked


@pytest.mark.e2e
def test_a_run_stopped_before_collects_record_landed_retrains_on_the_new_logs(tmp_path, copy_of_tiny_study):
    """The collect record waits behind its plots (`Writer`): a run stopped in between collects again on its rerun, and
    a train folder it left (trained on logs that, with MJX on a GPU, need not come back bit for bit) is started afresh,
    not refused. The stand-in for such logs: the train folder's record of its inputs names another file."""
    from softforce.cli import main

    out = copy_of_tiny_study(tmp_path / "study")
    for name in ("collect.json", "train.json", "tune.json", "tune_ac.json", "evaluate.json", "traces.npz"):
        (out / "stages" / name).unlink(missing_ok=True)
    (out / "results.json").unlink()
    run_file = out / "train" / ".softforce-run.json"
    doc = json.loads(run_file.read_text())
    doc["inputs"]["data_sha256"] = ["0" * 64]
    run_file.write_text(json.dumps(doc))
    assert main(["reproduce", "--out", str(out), "--scale", "tiny", "--no-progress"]) == 0
    assert json.loads(run_file.read_text())["inputs"]["data_sha256"] != ["0" * 64]
    assert json.loads((out / "results.json").read_text())["scale"] == "tiny"
