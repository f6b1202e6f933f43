"""The command line: info, exit codes, an end-to-end `reproduce` at tiny scale with resume, and the options
generated from the config dataclasses (every field an option, help from the docstring, --config, --print-config)."""

import json
import shutil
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
def tiny_run(tmp_path_factory, tiny_study):
    """A copy of the suite's tiny study run (tests/conftest.py), which these tests may resume in place."""
    out = tmp_path_factory.mktemp("repro") / "study"
    shutil.copytree(tiny_study, out, ignore=shutil.ignore_patterns(".softforce.lock"))
    return out


def test_reproduce_tiny_writes_results(tiny_run, tiny_study):
    r = json.loads((tiny_run / "results.json").read_text())
    # Each stage's programs, not one per array operation (111 before the eager operations went; now 36;
    # fewer where the worker had compiled some already).
    assert json.loads((tiny_study.parent / "tiny_study_compiles.json").read_text())["programs"] <= 45
    for shape in ("sinusoid", "step"):
        for which in ("old", "new"):
            assert set(r[shape][which]) == {"P", "PI", "P+FF", "PI+FF", "AC"}
    assert isinstance(r["step"]["old"]["PI"]["transition_samples"], list)
    assert len(r["step"]["old"]["PI"]["transition_samples"]) == 3
    assert r["model"]["test_mae"] > 0 and r["plant"] == "axis" and r["seeds"] == 2
    assert (tiny_run / "tables.md").read_text().startswith("# softforce reproduction")
    for name in ("summary.png", "tracking_sinusoid_old.png", "tracking_step_new.png", "manifest.json", "config.json", "cell.json"):
        assert (tiny_run / name).exists(), name
    # The faithful study (issue #14): the cell, the protocol check, the findings, the variants.
    assert r["cell"]["name"] == "study" and r["cell"]["sensor"]["force_noise_std_n"] == 0.22
    pc = r["protocol_check"]["PI"]
    assert len(pc["trial_mse"]) == 3 and pc["fresh_mse"] == pytest.approx(r["sinusoid"]["old"]["PI"]["mse"])
    assert set(r["findings"]) == {"ff_helps_p_sinusoid", "ff_helps_pi_sinusoid", "ff_no_faster_step", "fixed_degrade_new",
                                  "ac_best_sinusoid", "ac_least_degraded", "ac_fastest_step"}
    assert all(f["verdict"] in ("reproduced", "not reproduced", "inconclusive") for f in r["findings"].values())
    assert set(r["ac_variants"]) == {"faithful", "searched"} and r["ac_variants"]["faithful"]["departures"] == []
    assert r["sinusoid"]["old"]["AC"]["mse"] == r["ac_variants"]["faithful"]["sinusoid"]["old"]["mse"]
    assert all("at_edge" in g and "kp_range" in g for g in r["gains"].values())


def test_reproduce_resumes_finished_stages(tiny_run, capsys, monkeypatch):
    """Every stage done: only the report runs. With the compile-ahead on (as off the CPU), the model is read once."""
    import softforce.jobs.reproduce as rp

    reads = []
    monkeypatch.setattr(rp, "_compile_ahead", lambda: True)
    monkeypatch.setattr(rp, "load_feedforward", lambda path, _load=rp.load_feedforward: reads.append(path) or _load(path))
    before = json.loads((tiny_run / "results.json").read_text())
    assert main(["reproduce", "--out", str(tiny_run), "--scale", "tiny"]) == 0
    out = capsys.readouterr().out
    assert out.count("done earlier, skipped") == 5
    assert len(reads) == 1, reads
    after = json.loads((tiny_run / "results.json").read_text())
    before.pop("timings_s"), after.pop("timings_s")
    assert before == after


def _in_order(tiny_study, run, monkeypatch, stages):
    """The tiny study resumed after train with `stages` undone: those run in order (no background thread), the plots
    (not compared) not drawn. Its results and traces must be the tiny study's, whose run did them in the background."""
    import softforce.jobs.reproduce as rp

    want = json.loads((tiny_study / "results.json").read_text())
    assert set(want["timings_s"]["background"]) == {"tune", "tune_ac", "evaluate"}  # the suite's run did work in the background
    shutil.copytree(tiny_study, run, ignore=shutil.ignore_patterns(".softforce.lock"))
    for name in (*(f"{s}.json" for s in stages), "timings.json") + (("traces.npz",) if "evaluate" in stages else ()):
        (run / "stages" / name).unlink()
    monkeypatch.setattr(rp, "write_plots", lambda *a, **k: None)
    lines = []
    res = rp.reproduce(run, rp.SCALES["tiny"], progress=False, log=lines.append)
    assert sum("done earlier, skipped" in line for line in lines) == 5 - len(stages), lines
    assert not any("in the background" in line for line in lines) and "background" not in res["timings_s"], lines
    res.pop("timings_s"), want.pop("timings_s")
    assert json.loads(json.dumps(res)) == want
    assert (run / "stages" / "traces.npz").read_bytes() == (tiny_study / "stages" / "traces.npz").read_bytes()


def test_the_actor_critics_search_in_the_background_gives_the_in_order_runs_bits(tiny_study, tmp_path, monkeypatch):
    """A fresh run (the suite's tiny study) runs P's and PI's searches, the actor-critic's search and the
    evaluation's multi-trial loop in a background thread, beside collect and train. The actor-critic's search
    done again in order gives the same result. The e2e tier does all three again in order
    (`test_the_work_in_the_background_gives_the_in_order_runs_bits`); here also
    `tests/test_study.py::test_p_and_pi_are_searched_without_the_model_to_the_trained_models_bits`."""
    _in_order(tiny_study, tmp_path / "run", monkeypatch, ("tune_ac",))


def test_a_failed_collect_stops_the_background_work(tmp_path, monkeypatch):
    """When collect fails, the background thread ends after the search under way: no further search, no
    actor-critic search, no evaluation loop; the run's error is the collect's."""
    import time

    import softforce.jobs.collect as collect_job
    import softforce.jobs.reproduce as rp

    calls = []

    def slow_search(*args):
        calls.append(args[1:3])
        time.sleep(0.3)
        return {"kp_mps_per_n": 1e-3, "ki_mps_per_ns": 0.0}

    def failed_collect(*args, **kwargs):
        time.sleep(0.1)  # the background's first search is under way
        raise RuntimeError("the arm stopped")

    monkeypatch.setattr(rp, "_tune_gains", slow_search)
    monkeypatch.setattr(rp, "_tune_ac", lambda *a, **k: calls.append("ac"))
    monkeypatch.setattr(rp, "_trials_call", lambda *a, **k: calls.append("trials"))
    monkeypatch.setattr(collect_job, "collect", failed_collect)
    with pytest.raises(RuntimeError, match="the arm stopped"):
        rp.reproduce(tmp_path / "run", rp.SCALES["tiny"], progress=False, log=lambda *_: None)
    assert calls == [("P", "sinusoid")], calls


@pytest.mark.e2e
def test_the_work_in_the_background_gives_the_in_order_runs_bits(tiny_study, tmp_path, monkeypatch):
    """P's and PI's searches, the actor-critic's and the evaluation's multi-trial loop, run in the tiny study's
    background thread, done again in order: the same results and traces, bit for bit (7-11 s: in the e2e tier;
    the fast suite's stand-in is `test_the_actor_critics_search_in_the_background_gives_the_in_order_runs_bits`)."""
    _in_order(tiny_study, tmp_path / "run", monkeypatch, ("tune", "tune_ac", "evaluate"))


def test_reproduce_refuses_other_config(tiny_run, capsys):
    assert main(["reproduce", "--out", str(tiny_run), "--scale", "tiny", "--seed", "3"]) == 2
    assert "holds a reproduce run with other settings" in capsys.readouterr().err


def test_console_script_entry_point():
    r = subprocess.run([sys.executable, "-m", "softforce.cli", "info"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


_LAZY = """
import contextlib, io, sys
from softforce.cli import main
with contextlib.redirect_stdout(io.StringIO()) as out:
    try:
        main(["--help"])
    except SystemExit:
        pass
    assert main(["sweep", "--out", "x", "--print-config"]) == 0
heavy = [m for m in ("mujoco", "matplotlib", "flax.nnx", "optax", "softforce.plants.mjx", "softforce.model")
         + tuple(f"softforce.jobs.{j}" for j in ("reproduce", "train", "tune", "identify", "render", "calibrate"))
         if m in sys.modules]
print(out.getvalue())
print("HEAVY", heavy)
"""


def test_a_command_imports_only_its_own_job():
    """`softforce sweep` imports softforce.jobs.sweep and not MJX, flax.nnx, matplotlib or the other jobs;
    ``softforce --help`` still lists every command (a fresh process: nothing imported before)."""
    r = subprocess.run([sys.executable, "-c", _LAZY], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip().endswith("HEAVY []"), r.stdout[-2000:]
    listed = " ".join(r.stdout.split())
    for _, name, help_ in cli.COMMANDS:
        assert name in listed and help_ in listed, name


@pytest.mark.e2e
def test_reproduce_killed_midway_resumes_to_the_same_results(tiny_run, tmp_path):
    """SIGKILL a tiny reproduce once its first stages are done; the rerun resumes and matches an uninterrupted run.

    In the fast suite: `test_reproduce_resumes_finished_stages` (a finished stage is skipped and the results
    are the same) and tests/test_resume.py (a sweep and a training SIGKILLed midway resume to the same bytes,
    through the same runner)."""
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


# ----------------------------------------------------------------- options, --config, --print-config

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import importlib  # noqa: E402
import re  # noqa: E402
import tomllib  # noqa: E402
import types  # noqa: E402
import typing  # noqa: E402

from softforce import cli  # noqa: E402
from softforce.config import field_docs  # noqa: E402
from softforce.errors import UsageError  # noqa: E402

PHYSICAL = re.compile(r"rate|depth|stiff|recovery|latency|delay|noise|\bkp\b|\bki\b|kp$|ki$|gain|cutoff|filter|amplitude|"
                      r"freq|force|velocity|duration|spread|holdout|\blr\b|fps", re.I)
"""Option names that carry a physical quantity (or a dimensionless one that must say so)."""
NOT_PHYSICAL = {"--learning-rate", "--lr-decay", "--filter-order"}
"""Adamax's settings of the network and a filter's order: train's options with no unit to state."""
UNITS = re.compile(r"\((?:[^()]*[ ,])?(Hz|m|s|N|ms|mm|m/s|N/m|1/s|rad|deg)[,;) ]|m/s|per N|dimensionless|relative|fraction"
                   r"|multiplier|samples|seconds|frames|log-gain|log-parameter")
"""What counts as stating the units: a unit in parentheses, or a unit word."""


def _subparsers():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices


def _commands():
    return [c for c in cli._subcommands() if c.config_class is not None]


COMMANDS = _commands()


def _module(cmd):
    return importlib.import_module(f"softforce.jobs.{next(m for m, n, _ in cli.COMMANDS if n == cmd.name)}")


def _field_actions(p, cls):
    return {a.dest: a for a in p._actions if a.dest in {f.name for f in dataclasses.fields(cls)}}


def test_every_command_has_a_config_class():
    """Every subcommand (but info) has a config dataclass, so its options are generated (population has no command)."""
    assert {c.name for c in COMMANDS} == {n for _, n, _ in cli.COMMANDS}
    assert {"train", "collect", "reproduce", "sweep", "tune", "identify", "robust", "render"} <= {c.name for c in COMMANDS}


def test_every_option_has_help_with_default_and_units():
    """Every option of every subcommand (those added later too) explains itself, its default and its units."""
    assert UNITS.search("sample rate (Hz) of the logs") and UNITS.search("noise (N, in [0, 10])")
    assert not UNITS.search("number of seeds") and not UNITS.search("a noise level (default: 3)")
    subs = _subparsers()
    problems = []
    for name, p in subs.items():
        fmt = p._get_formatter()
        for a in p._actions:
            if not a.option_strings or a.dest == "help":
                continue
            opt = a.option_strings[0]
            text = fmt._get_help_string(a) if a.help else ""
            if not (a.help or "").strip():
                problems.append(f"{name} {opt}: no help")
            elif "default" not in text and "required" not in text:
                problems.append(f"{name} {opt}: help says nothing of the default ({a.help!r})")
            if PHYSICAL.search(opt.lstrip("-")) and opt not in NOT_PHYSICAL and not UNITS.search(a.help or ""):
                problems.append(f"{name} {opt}: physical option without units ({a.help!r})")
        if name != "info" and "--config" not in p._option_string_actions:
            problems.append(f"{name}: no --config")
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: c.name)
def test_every_field_is_an_option_with_its_docstring_and_type(cmd):
    """Each init field of the config class: one --field-name option, dest the field, help from the docstring, choices from its Literal."""
    p = _subparsers()[cmd.name]
    cls = cmd.config_class
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    actions = _field_actions(p, cls)
    for f in dataclasses.fields(cls):
        a = actions.get(f.name)
        assert a is not None, f"{cls.__name__}.{f.name} has no option"
        assert a.option_strings[0] == "--" + f.name.replace("_", "-")
        assert a.default is argparse.SUPPRESS  # a field not given keeps the config's (or the preset's) value
        assert docs[f.name] and a.help.startswith(docs[f.name].rstrip(".").replace("%", "%%")), (f.name, a.help)
        if typing.get_origin(hints[f.name]) is typing.Literal:
            assert tuple(a.choices) == typing.get_args(hints[f.name])
    declared = [a for a in p._actions if a.option_strings and a.dest not in actions]
    assert not {a.dest for a in declared} & set(actions)  # no field declared twice


def test_literal_choices_are_the_modules_names():
    """The choices in the annotations are the names the jobs define (one set of facts, checked)."""
    from softforce.jobs import identify, render, reproduce, robustness, sweep, tune

    def args(cls, name):
        tp = typing.get_type_hints(cls)[name]
        while typing.get_origin(tp) is not typing.Literal:
            tp = next(a for a in typing.get_args(tp) if a is not type(None) and a is not Ellipsis)
        return typing.get_args(tp)

    assert args(sweep.SweepConfig, "controller") == sweep.CONTROLLERS == args(tune.TuneConfig, "controller")
    for cls, name in ((sweep.SweepConfig, "references"), (tune.TuneConfig, "reference"), (render.RenderConfig, "reference"),
                      (robustness.RobustnessConfig, "references")):
        assert args(cls, name) == sweep.REFERENCES, (cls, name)
    assert args(tune.TuneConfig, "sensors") == tune.SENSORS
    assert set(args(identify.IdentifyConfig, "law")) == set(identify.LAWS)
    assert set(args(identify.IdentifyConfig, "preload")) == set(identify.PRELOAD_MODES)
    assert args(robustness.RobustnessConfig, "controllers") == robustness.CONTROLLERS
    assert set(args(robustness.RobustnessConfig, "scale")) == set(robustness.SCALES)
    assert set(args(reproduce.ReproduceConfig, "scale")) == set(reproduce.SCALES)
    assert args(render.RenderConfig, "controller") == render.CONTROLLERS and args(render.RenderConfig, "plant") == render.PLANTS


def _candidates(tp, default, tmp_path):
    """Values of type `tp` other than `default`, most likely valid first."""
    origin, targs = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        inner = next(a for a in targs if a is not type(None))
        return ([None] if default is not None else []) + _candidates(inner, default, tmp_path)
    if tp is bool:
        return [not default]
    if origin is typing.Literal:
        return [c for c in targs if c != default]
    if tp is int:
        return [1, 2, 0] if default is None else [default + 1, default - 1, default * 2, 1]
    if tp is float:
        return [1e-3, 0.01, 0.5] if default is None else [default * 0.5, default * 2, 1e-3] if default else [0.1, 1e-3]
    if origin is tuple:
        elem = targs[0]
        if typing.get_origin(elem) is typing.Literal:
            return [(c,) for c in typing.get_args(elem) if default is None or (c,) != tuple(default)] + ([tuple(default[1:])] if default else [])
        if default is None:
            return []
        if elem is str:
            return [tuple(default[:1]), tuple(default[1:])]
        halved = tuple(type(x)(x // 2 if isinstance(x, int) else x * 0.5) for x in default)
        return [halved, tuple(default[:-1]), (default[0], default[-1] * 2)]
    if tp is str:
        return [str(tmp_path.resolve())]
    return []


def _flag_text(v) -> str:
    if v is None:
        return "none"
    if isinstance(v, tuple):
        return ",".join(repr(x) if isinstance(x, float) else str(x) for x in v)
    return repr(v) if isinstance(v, float) else str(v)


def _valid_value(cls, name, tmp_path):
    """(value, flag argv) of field `name`: a valid value other than the default where one is found, else the default."""
    default = getattr(cls(), name)
    for value in [*_candidates(typing.get_type_hints(cls)[name], default, tmp_path), default]:
        try:
            dataclasses.replace(cls(), **{name: value})
        except UsageError:
            continue
        flag = "--" + name.replace("_", "-")
        return value, ([flag if value else "--no-" + flag[2:]] if isinstance(value, bool) else [f"{flag}={_flag_text(value)}"])
    raise AssertionError(f"{cls.__name__}.{name}: not even the default is valid")


def _required(cmd):
    p = _subparsers()[cmd.name]
    return [x for a in p._actions if getattr(a, "softforce_required", False) for x in (a.option_strings[0], "x")]


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: c.name)
def test_each_field_option_sets_its_field(cmd, tmp_path):
    """For every field: a valid value (other than the default where one is found), given as its flag, is the configuration's."""
    p = _subparsers()[cmd.name]
    cls = cmd.config_class
    hints = typing.get_type_hints(cls)
    only_default = []
    for f in dataclasses.fields(cls):
        value, argv = _valid_value(cls, f.name, tmp_path)
        cfg = cmd.config_from_args(p.parse_args(_required(cmd) + argv))
        assert getattr(cfg, f.name) == value and type(getattr(cfg, f.name)) is type(value), (f.name, argv, getattr(cfg, f.name))
        if value == getattr(cls(), f.name):
            only_default.append(f.name)
    assert set(only_default) <= {f.name for f in dataclasses.fields(cls) if hints[f.name] is str}, only_default


ALIASES = {
    "collect": {"--trials": "n_trials", "--samples": "n_samples"},
    "reproduce": {"--candidates": "n_candidates"},
    "sweep": {"--random": "n_random", "--stiffness": "stiffness_scales", "--recovery": "recovery_scales", "--seeds": "n_seeds",
              "--steps": "n_steps"},
    "tune": {"--steps": "n_steps", "--lr": "learning_rate"},
    "identify": {"--branches": "n_branches", "--preload-depth": "preload_depth_m", "--holdout": "holdout_fraction",
                 "--z-filter": "z_filter_hz", "--no-despike": "despike"},
    "robust": {"--from": "run_dir", "--stiffness": "stiffness_scales", "--recovery": "recovery_scales", "--latency": "latency_steps",
               "--noise": "force_noise_std_n", "--seeds": "n_seeds", "--joint": "n_joint", "--steps": "n_steps"},
    "render": {"--from": "from_run"},
}
"""The flags the commands had before their options were generated: each still sets its field."""


def test_the_earlier_flags_still_work():
    subs = _subparsers()
    for name, flags in ALIASES.items():
        for flag, dest in flags.items():
            assert subs[name]._option_string_actions[flag].dest == dest, (name, flag)


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: c.name)
def test_flag_defaults_are_the_config_defaults(cmd):
    """An option left out leaves its field at the config's default (the preset's for reproduce and robust)."""
    p = _subparsers()[cmd.name]
    args = p.parse_args(_required(cmd))
    assert not set(_field_actions(p, cmd.config_class)) & set(vars(args))
    assert cmd.config_from_args(args) == cmd.config_class()


@pytest.mark.parametrize("name", [n for _, n, _ in cli.COMMANDS])
def test_help_of_every_command(name, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main([name, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    cmd = next(c for c in cli._subcommands() if c.name == name)
    for f in dataclasses.fields(cmd.config_class):
        assert "--" + f.name.replace("_", "-") in out, f.name
    assert "--config FILE" in out and "--print-config" in out
    assert "--no-cache" in out  # taken out before parsing (anywhere on the line), listed all the same


def _print_config(capsys, *argv) -> dict:
    assert cli.main(list(argv) + ["--print-config"]) == 0
    return tomllib.loads(capsys.readouterr().out)


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: c.name)
def test_print_config_reads_back_the_same(cmd, tmp_path, capsys):
    first = _print_config(capsys, cmd.name)
    path = tmp_path / "c.toml"
    path.write_text("\n".join(f"{k} = {json.dumps(v)}" for k, v in first.items()) + "\n")
    assert _print_config(capsys, cmd.name, "--config", str(path)) == first


SET = {
    "train": ["--epochs", "7", "--hidden", "8,4", "--no-scale-target", "--device", "default"],
    "collect": ["--trials", "3", "--plant", "mjx", "--amplitude-range-m", "0.002,0.003"],
    "reproduce": ["--scale", "tiny", "--epochs", "5", "--eval-plant", "mjx"],
    "sweep": ["--controller", "P", "--kp", "1e-4:1e-2:3", "--references", "step/old,step/new", "--seeds", "1"],
    "tune": ["--stiffness-range", "0.5,2", "--sensors", "ideal", "--init-kp", "1e-3"],
    "identify": ["--law", "kelvin_voigt", "--preload-depth", "0.004", "--no-despike", "--z-filter", "none"],
    "robust": ["--scale", "tiny", "--latency", "0:2", "--controllers", "P,PI", "--noise", "0,0.1"],
    "render": ["--controller", "P", "--kp-mps-per-n", "0.002", "--plant", "axis", "--fps", "10"],
}


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: c.name)
def test_flags_printed_and_read_back_give_the_same_configuration(cmd, tmp_path, capsys):
    """--print-config of a command line, read back with --config alone, is that command line's configuration."""
    argv = SET.get(cmd.name) or next(argv for f in dataclasses.fields(cmd.config_class)
                                     for value, argv in [_valid_value(cmd.config_class, f.name, tmp_path)]
                                     if value != getattr(cmd.config_class(), f.name))
    by_flags = _print_config(capsys, cmd.name, *argv)
    assert by_flags != _print_config(capsys, cmd.name)
    path = tmp_path / "c.toml"
    path.write_text("\n".join(f"{k} = {json.dumps(v)}" for k, v in by_flags.items()) + "\n")
    assert _print_config(capsys, cmd.name, "--config", str(path)) == by_flags


BAD_VALUES = [
    ("collect", ["--trials", "0"], r"CollectConfig.n_trials must be in \[1, 100000\] \(got 0"),
    ("collect", ["--trials", "x"], r"--n-trials/--trials: CollectConfig.n_trials must be an integer \(got 'x'\)"),
    ("train", ["--epochs", "0"], r"TrainConfig.epochs must be an integer in 1..1000000 \(got 0\)"),
    ("train", ["--hidden", "8,x"], r"TrainConfig.hidden must be a list of integers, comma-separated \(got '8,x'\)"),
    ("reproduce", ["--eval-seeds", "0"], r"ReproduceConfig.eval_seeds must be in \[2, 4096\]"),
    ("sweep", ["--kp", "-1e-3,1e-3"], r"SweepConfig.kp must be in \(0.0, 1.0\]"),
    ("sweep", ["--kp", "1e-3:x:4"], r"--kp must be a comma-separated list of numbers \(m/s per N\) or lo:hi:n"),
    ("tune", ["--init-kp", "-1e-3"], r"TuneConfig.init_kp must be in \(0.0, 1.0\]"),
    ("tune", ["--stiffness-range", "0.5"], r"TuneConfig.stiffness_range must be 2 comma-separated values"),
    ("identify", ["--holdout", "0.95"], r"IdentifyConfig.holdout_fraction must be in \[0.0, 0.9\]"),
    ("identify", ["--preload-depth", "deep"], r"IdentifyConfig.preload_depth_m must be a number \(got 'deep'\)"),
    ("robust", ["--noise", "-1"], r"force_noise_std_n \(N\) must be in \[0.0, 10.0\]"),
    ("robust", ["--controllers", "P,LQR"], "unknown controller 'LQR'; allowed: P, PI"),
    ("render", ["--fps", "200"], r"fps must be in \(0.0, 125"),
]


@pytest.mark.parametrize("name, argv, match", BAD_VALUES, ids=lambda x: x if isinstance(x, str) and " " not in x else None)
def test_a_wrong_value_exits_2_with_one_line_naming_the_field_and_what_is_allowed(name, argv, match, capsys):
    assert cli.main([name, *argv, "--print-config"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith(f"softforce {name}: error: ") and re.search(match, err), err


@pytest.mark.parametrize("name, argv, match", [
    ("collect", ["--plant", "ur5"], r"argument --plant: invalid choice: 'ur5' \(choose from 'axis', 'mjx'\)"),
    ("render", ["--reference", "ramp"], "invalid choice: 'ramp'"),
    ("sweep", ["--out", "-x"], r"argument --out: expected one argument \(one that starts with '-' is written --out=VALUE\)"),
    ("tune", ["--bogus"], "unrecognized arguments: --bogus"),
])
def test_argparse_errors_exit_2_with_one_line(name, argv, match, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main([name, *argv, "--print-config"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and re.search(match, err), err


def test_a_value_that_starts_with_a_dash_follows_its_option(capsys):
    cfg = _print_config(capsys, "robust", "--scale", "tiny", "--noise", "-0,0.5", "--latency", "-0")
    assert cfg["force_noise_std_n"] == [0.0, 0.5] and cfg["latency_steps"] == [0]


def test_config_file_formats_and_flags_override(tmp_path, capsys):
    (tmp_path / "c.toml").write_text('n_trials = 3\nsamples = 400\nplant = "axis"\nout = "runs/x"\namplitude_range_m = [0.001, 0.002]\n')
    (tmp_path / "c.yaml").write_text("n_trials: 3\nsamples: 400\nplant: axis\nout: runs/x\namplitude_range_m: [0.001, 0.002]\n")
    (tmp_path / "c.json").write_text('{"n_trials": 3, "samples": 400, "plant": "axis", "out": "runs/x", "amplitude_range_m": [0.001, 0.002]}')
    got = [_print_config(capsys, "collect", "--config", str(tmp_path / f"c.{s}")) for s in ("toml", "yaml", "json")]
    assert got[0] == got[1] == got[2]
    assert got[0]["n_trials"] == 3 and got[0]["n_samples"] == 400 and got[0]["out"] == "runs/x"
    assert got[0]["amplitude_range_m"] == [0.001, 0.002] and got[0]["frequency_range_hz"] == [0.03, 0.5]
    over = _print_config(capsys, "collect", "--config", str(tmp_path / "c.toml"), "--trials", "24", "--out", "y")
    assert over["n_trials"] == 24 and over["out"] == "y" and over["n_samples"] == 400  # a flag equal to the default still wins


@pytest.mark.parametrize(
    "text, argv, match",
    [
        ("n_trial = 3\n", [], "unknown key 'n_trial' in .*c.toml; did you mean 'n_trials'\\? allowed keys: n_trials, n_samples"),
        ("n_trials = 2.5\n", [], r"CollectConfig.n_trials must be an integer \(got 2.5\)"),
        ("n_trials = 0\n", [], r"CollectConfig.n_trials must be in \[1, 100000\]"),
        ("stiffness_spread = -0.1\n", [], r"stiffness_spread must be in \[0.0, 0.9\]"),
        ("frequency_range_hz = [0.1, 62.5]\n", [], r"frequency_range_hz must be in \(0.0, 62.5\)"),
        ("frequency_range_hz = \"0.1\"\n", [], r"c.toml: frequency_range_hz: CollectConfig.frequency_range_hz must be 2 comma-separated"),
        ("plant = \"mujoco\"\n", [], "plant must be one of axis, mjx"),
        ("kp_per_s = -1.0\n", [], r"kp_per_s must be in \[0.0, 1000.0\]"),
        ("out = 3\n", [], "out must be a string"),
        ("n_trials = 3\ntrials = 4\n", [], "sets n_trials twice"),
        ("n_trials = \n", [], "is not valid TOML"),
    ],
)
def test_bad_config_files_exit_2_with_one_line(tmp_path, capsys, text, argv, match):
    path = tmp_path / "c.toml"
    path.write_text(text)
    assert cli.main(["collect", "--out", str(tmp_path / "o"), "--config", str(path), *argv]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert re.search(match, err), err
    assert not (tmp_path / "o").exists()  # refused before anything ran


def test_required_options_from_the_config_file(tmp_path, capsys):
    path = tmp_path / "t.yaml"
    path.write_text(f"data: [{tmp_path / 'a.csv'}, {tmp_path / 'b.csv'}]\nout: {tmp_path / 'o'}\nepochs: 5\nhidden: [8, 8]\n")
    cfg = _print_config(capsys, "train", "--config", str(path))
    assert cfg["data"] == [str(tmp_path / "a.csv"), str(tmp_path / "b.csv")] and cfg["hidden"] == [8, 8] and cfg["epochs"] == 5
    assert cli.main(["train", "--config", str(path)]) == 2  # runs: the logs are missing
    assert "cannot read log" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cli.main(["train", "--epochs", "3"])
    assert e.value.code == 2
    assert "required (here or in --config): --data, --out" in capsys.readouterr().err


def test_train_config_file_sets_fields_and_flags_win(tmp_path, capsys):
    path = tmp_path / "t.json"
    path.write_text('{"learning_rate": 0.01, "cutoff_hz": 1.5, "scale_target": false, "batch-size": 64}')
    cfg = _print_config(capsys, "train", "--config", str(path), "--batch-size", "32", "--cutoff-hz", "2")
    assert cfg["learning_rate"] == 0.01 and cfg["cutoff_hz"] == 2.0 and cfg["scale_target"] is False and cfg["batch_size"] == 32
    path.write_text('{"learning_rate": -1}')
    assert cli.main(["train", "--config", str(path), "--print-config"]) == 2
    assert "TrainConfig.learning_rate must be a number in (0.0, inf)" in capsys.readouterr().err


def test_sweep_and_tune_list_flags_and_file_lists(tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text('kp = [0.001, 0.002]\nreferences = ["step/old"]\nstiffness = "0.5,2"\nki = "1e-3:1e-1:3"\n')
    cfg = _print_config(capsys, "sweep", "--config", str(path), "--recovery", "0.5:2:2")
    assert cfg["kp"] == [0.001, 0.002] and cfg["references"] == ["step/old"] and cfg["stiffness_scales"] == [0.5, 2.0]
    assert cfg["ki"] == [0.001, 0.01, 0.1] and cfg["recovery_scales"] == [0.5, 2.0]
    cfg = _print_config(capsys, "tune", "--stiffness-range", "0.5,2")
    assert cfg["stiffness_range"] == [0.5, 2.0]
    with pytest.raises(UsageError, match="unknown reference 'step/olde'"):
        cli.main(["sweep", "--debug", "--references", "step/olde", "--print-config"])


def test_identify_none_and_zero_filter_and_reproduce_presets(capsys):
    assert _print_config(capsys, "identify", "--z-filter", "0")["z_filter_hz"] == "none"  # 0: no filter; TOML has no null
    assert _print_config(capsys, "identify", "--z-filter-hz", "none")["z_filter_hz"] == "none"
    tiny = _print_config(capsys, "reproduce", "--scale", "tiny", "--epochs", "7")
    assert tiny["scale"] == "tiny" and tiny["collect_trials"] == 5 and tiny["epochs"] == 7


def test_a_preset_from_the_config_file(tmp_path, capsys):
    (tmp_path / "r.toml").write_text('scale = "tiny"\nn_seeds = 3\n')
    cfg = _print_config(capsys, "robust", "--config", str(tmp_path / "r.toml"), "--joint", "2")
    assert cfg["scale"] == "tiny" and cfg["n_steps"] == 1100 and cfg["n_seeds"] == 3 and cfg["n_joint"] == 2


def test_collect_writes_its_config_and_says_where(tmp_path, capsys):
    out = tmp_path / "c"
    assert cli.main(["collect", "--out", str(out), "--trials", "2", "--samples", "300", "--seed", "5"]) == 0
    printed = capsys.readouterr().out
    assert f"outputs in {out}/" in printed
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["n_trials"] == 2 and cfg["seed"] == 5
    again = _print_config(capsys, "collect", "--config", str(out / "config.json"))
    assert {k: again[k] for k in cfg} == cfg


def test_subcommand_missing_an_optional_package_says_which(monkeypatch, capsys):
    real = importlib.import_module

    def fake(name, *a, **k):
        if name == "softforce.jobs.sweep":
            raise ModuleNotFoundError("No module named 'imageio'", name="imageio")
        return real(name, *a, **k)

    monkeypatch.setattr(importlib, "import_module", fake)
    assert cli.main(["sweep", "--out", "x"]) == 2
    assert "softforce sweep needs the Python package 'imageio'" in capsys.readouterr().err
    assert cli.main(["info"]) == 0  # the other subcommands are unaffected
