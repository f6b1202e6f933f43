"""The command line: info, exit codes, and an end-to-end `reproduce` at tiny scale with resume."""

import json
import subprocess
import sys

import pytest

from softforce.cli import main


def test_info(capsys):
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    assert "jax" in out and "assets" in out


def test_usage_errors_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        main(["reproduce"])  # --out missing
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main(["reproduce", "--out", "x", "--scale", "huge"])
    assert e.value.code == 2


def test_collect_bad_config_exit_2(tmp_path, capsys):
    assert main(["collect", "--out", str(tmp_path / "c"), "--trials", "0"]) == 2
    err = capsys.readouterr().err
    assert "n_trials" in err and "Traceback" not in err


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro") / "study"
    assert main(["reproduce", "--out", str(out), "--scale", "tiny"]) == 0
    return out


def test_reproduce_tiny_writes_results(tiny_run):
    r = json.loads((tiny_run / "results.json").read_text())
    for shape in ("sinusoid", "step"):
        for which in ("old", "new"):
            assert set(r[shape][which]) == {"P", "PI", "P+FF", "PI+FF", "AC"}
    assert isinstance(r["step"]["old"]["PI"]["transition_samples"], list)
    assert len(r["step"]["old"]["PI"]["transition_samples"]) == 3
    assert r["model"]["test_mae"] > 0 and r["plant"] == "axis" and r["seeds"] == 2
    assert (tiny_run / "tables.md").read_text().startswith("# softforce reproduction")
    for name in ("summary.png", "tracking_sinusoid_old.png", "tracking_step_new.png", "manifest.json", "config.json"):
        assert (tiny_run / name).exists(), name


def test_reproduce_resumes_finished_stages(tiny_run, capsys):
    before = json.loads((tiny_run / "results.json").read_text())
    assert main(["reproduce", "--out", str(tiny_run), "--scale", "tiny"]) == 0
    out = capsys.readouterr().out
    assert out.count("done earlier, skipped") == 5
    after = json.loads((tiny_run / "results.json").read_text())
    before.pop("timings_s"), after.pop("timings_s")
    assert before == after


def test_reproduce_refuses_other_config(tiny_run, capsys):
    assert main(["reproduce", "--out", str(tiny_run), "--scale", "tiny", "--seed", "3"]) == 2
    assert "another configuration" in capsys.readouterr().err


def test_console_script_entry_point():
    r = subprocess.run([sys.executable, "-m", "softforce.cli", "info"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_reproduce_killed_midway_resumes_to_the_same_results(tiny_run, tmp_path):
    """SIGKILL a tiny reproduce once its first stages are done; the rerun resumes and matches an uninterrupted run."""
    import os
    import signal as sig

    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-u", "-m", "softforce.cli", "reproduce", "--out", str(out), "--scale", "tiny"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        for line in proc.stdout:
            if line.startswith("[tune] ..."):
                os.kill(proc.pid, sig.SIGKILL)
                break
    finally:
        proc.wait(timeout=120)
    assert not (out / "results.json").exists()
    assert main(["reproduce", "--out", str(out), "--scale", "tiny"]) == 0
    a = json.loads((out / "results.json").read_text())
    b = json.loads((tiny_run / "results.json").read_text())
    a.pop("timings_s"), b.pop("timings_s")
    assert a == b


def test_collect_is_deterministic(tmp_path):
    for name in ("a", "b"):
        assert main(["collect", "--out", str(tmp_path / name), "--trials", "2", "--samples", "300", "--seed", "5"]) == 0
    assert (tmp_path / "a" / "logs.csv").read_bytes() == (tmp_path / "b" / "logs.csv").read_bytes()
