"""What a user sees in the terminal (issue 16): no Warp lines, no XLA log walls, bars only where they belong,
a word before a GPU-sized run on a CPU, and a warning where MJX on a CPU would crawl (the README's MJX sweep
under a plain `jax.jit` is timed by tests/test_docs.py::test_readme_first_experiment_on_the_mjx_plant).

Commands run in fresh processes where what matters is set when a process starts (stdout of an import,
XLA's log level and flags): those are ``e2e`` (CI runs them after the fast suite), and the fast suite checks
the start-up rules they rest on in-process (`test_start_up_rules`). The progress rule is checked in-process
with stand-in streams.
"""

import io
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from softforce import _startup
from softforce.cli import COMMANDS, build_parser
from softforce.errors import UsageError
from softforce.jobs import progress
from softforce.jobs.reproduce import SCALES, reproduce


def _clean_env(**extra) -> dict:
    """The environment of a user's shell: none of the variables softforce or the suite set for XLA."""
    env = {k: v for k, v in os.environ.items() if k not in ("TF_CPP_MIN_LOG_LEVEL", "SOFTFORCE_XLA_DEFAULTS")}
    env["XLA_FLAGS"] = re.sub(r"--xla_cpu_use_fusion_emitters=\S*", "", env.get("XLA_FLAGS", "")).strip()
    env["JAX_PLATFORMS"] = "cpu"
    env.update(extra)
    return env


def _python(code: str, timeout: int = 300, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], env=_clean_env(**env), capture_output=True, text=True, timeout=timeout)


def test_start_up_rules(monkeypatch):
    """In-process, what the fresh-process checks below rest on: ``import softforce`` sets XLA's log level before
    JAX loads and leaves a user's own; the fast CPU path is turned on only before JAX starts; an MJX plant made
    in user code where it is off warns once, and one made by softforce's jobs not at all."""
    import warnings

    import softforce
    from softforce.jobs.collect import _collect_fn
    from softforce.plants import mjx

    lines = [line.strip() for line in Path(softforce.__file__).read_text(encoding="utf-8").splitlines()]
    imports = [i for i, line in enumerate(lines) if line.startswith(("import ", "from ")) and "_startup" not in line
               and "__future__" not in line]
    assert next(i for i, line in enumerate(lines) if line.startswith("_startup.configure()")) < imports[0]
    monkeypatch.delitem(sys.modules, "jaxlib")
    env = {}
    assert _startup.configure(env) == {"TF_CPP_MIN_LOG_LEVEL": "3"} and env == {"TF_CPP_MIN_LOG_LEVEL": "3"}
    assert _startup.configure({"TF_CPP_MIN_LOG_LEVEL": "1"}) == {}
    monkeypatch.undo()
    assert _startup.configure({}) == {}  # XLA is loaded: too late
    assert _startup.fast_cpu_path({}, started=True) is False
    monkeypatch.setenv("XLA_FLAGS", re.sub(r"--xla_cpu_use_fusion_emitters=\S*", "", os.environ.get("XLA_FLAGS", "")))
    monkeypatch.setattr(mjx, "_WARNED", [])
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        _collect_fn("mjx", tuple(jax.devices()))
        assert not w  # softforce's jobs compile with fast_jit
        mjx.MJXPlant(), mjx.MJXPlant()
    assert len(w) == 1 and "fast_jit" in str(w[0].message) and w[0].filename == __file__


def test_threefry_is_lowered_unrolled_on_the_cpu_with_the_same_bits():
    """softforce's import lowers threefry on the CPU without the nested loop; draws inside a scan keep their bits."""
    if not jax.__version__.startswith(_startup.VERIFIED_JAX):
        pytest.skip(f"jax {jax.__version__} keeps its own threefry lowering")
    was = _startup._UNROLLED_THREEFRY  # the suite runs with JAX's rule (SOFTFORCE_PRNG_DEFAULTS, tests/conftest.py)
    keys = jax.random.split(jax.random.key(3), 4)

    def program():  # a fresh function each time: its own trace and lowering
        def body(k, _):
            k, s = jax.vmap(jax.random.split, out_axes=1)(k)
            return k, (jax.vmap(jax.random.normal)(s), jax.vmap(lambda s: jax.random.uniform(s, (3,)))(s))

        return jax.jit(lambda k: jax.lax.scan(body, k, None, length=20)[1])

    loops = lambda fn: fn.lower(keys).as_text().count("stablehlo.while")  # noqa: E731
    try:
        assert _startup.unrolled_threefry({"SOFTFORCE_PRNG_DEFAULTS": "1"}) is False
        assert _startup.unrolled_threefry(unrolled=False) is False
        rolled = program()
        n_rolled, out_rolled = loops(rolled), jax.device_get(rolled(keys))
        assert _startup.unrolled_threefry({}) is True
        unrolled = program()
        n_unrolled, out_unrolled = loops(unrolled), jax.device_get(unrolled(keys))
    finally:
        _startup.unrolled_threefry({}, unrolled=was)  # the process's rule again
    assert (n_rolled, n_unrolled) == (4, 1)  # the scan's loop; without the rule one more per hash (split, normal, uniform)
    for a, b in zip(jax.tree_util.tree_leaves(out_rolled), jax.tree_util.tree_leaves(out_unrolled)):
        assert a.dtype == b.dtype and (a == b).all()


@pytest.mark.e2e
def test_collect_less_acts_once_and_keeps_the_defaults_on_request(monkeypatch):
    import gc
    import weakref

    monkeypatch.setattr(_startup, "_COLLECTING_LESS", False)
    before, frozen = gc.get_threshold(), gc.get_freeze_count()
    try:
        gc.set_threshold(700, 10, 10)
        assert _startup.collect_less({"SOFTFORCE_GC_DEFAULTS": "1"}) is False and gc.get_threshold() == (700, 10, 10)
        alive = [[] for _ in range(10)]
        assert _startup.collect_less({}) is True
        assert gc.get_threshold() == _startup.GC_THRESHOLDS and gc.get_freeze_count() >= frozen + len(alive)
        gc.set_threshold(700, 10, 10)
        assert _startup.collect_less({}) is False and gc.get_threshold() == (700, 10, 10)  # once per process

        class Node:
            pass

        node = Node()
        node.me = node
        ref = weakref.ref(node)
        del node
        gc.collect()
        assert ref() is None  # garbage in cycles is still collected
    finally:
        gc.set_threshold(*before)


def test_mjx_import_prints_nothing():
    """mujoco.mjx prints 'Failed to import warp' on stdout when Warp is missing: softforce's commands do not."""
    p = subprocess.run([sys.executable, "-m", "softforce", "info"], env=_clean_env(), capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith("softforce "), p.stdout[:200]
    assert "warp" not in p.stdout.lower() and p.stderr == ""
    p = _python("import softforce.plants.mjx")
    assert p.returncode == 0 and p.stdout == "" and p.stderr == "", (p.stdout, p.stderr)


@pytest.mark.e2e
def test_xla_constant_folding_alarm_is_not_printed():
    """A reduction over a large captured constant makes XLA log 'Constant folding ... > 1s' (an identify of a
    10^6-row log printed 45 such lines); imported first, softforce keeps XLA's C++ log to fatal errors."""
    code = ("import os, softforce, jax, jax.numpy as jnp, numpy as np\n"
            "print(os.environ['TF_CPP_MIN_LOG_LEVEL'])\n"
            "jax.config.update('jax_enable_x64', True)\n"
            "mask = jnp.asarray(np.arange(2_000_000) % 3 == 0)\n"
            "print(float(jax.jit(lambda s: s * jnp.sum(mask))(2.0)))\n")
    p = _python(code)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.split() == ["3", "1333334.0"]
    assert "Constant folding" not in p.stderr and p.stderr == "", p.stderr[-2000:]
    assert _startup.configure({"TF_CPP_MIN_LOG_LEVEL": "1"}) == {}  # the user's own level stays


@pytest.mark.e2e
def test_mjx_plant_after_jax_started_warns_once():
    """Made where JAX has started, the plant cannot turn the fast path on: the user's code gets one warning naming
    fast_jit, softforce's jobs (which compile with fast_jit) none."""
    code = ("import warnings, jax\n"
            "jax.numpy.ones(1).block_until_ready()\n"
            "import softforce as sf\n"
            "from softforce.jobs.collect import _collect_fn\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            "    _collect_fn('mjx', tuple(jax.devices()))\n"
            "    jobs = len(w)\n"
            "    sf.MJXPlant(); sf.MJXPlant()\n"
            "print(jobs, len(w), 'fast_jit' in str(w[-1].message), w[-1].filename)\n")
    p = _python(code)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.split() == ["0", "1", "True", "<string>"]
    assert _startup.fast_cpu_path({}, started=True) is False


# --------------------------------------------------------------------------- progress bars


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def _chunks(tmp_path, enabled=True):
    """A tiny job on the runner (the bar of sweep and robust) with progress asked for."""
    import numpy as np

    from softforce.jobs.runner import ChunkPlan, run_chunks

    plan = ChunkPlan.fixed(n_rows=6, chunk_rows=2)
    square = lambda prefix, rows: {"y": rows["x"] ** 2}  # noqa: E731
    run_chunks(tmp_path, plan, {"x": np.arange(6.0)}, square, keys=("y",), progress=enabled, desc="demo", log=lambda s: None)


@pytest.mark.parametrize("stream, switch, drawn", [(_Terminal, True, True), (io.StringIO, True, False), (_Terminal, False, False)],
                         ids=["terminal", "pipe-or-file", "--no-progress"])
def test_bars_only_on_a_terminal_and_without_no_progress(tmp_path, monkeypatch, stream, switch, drawn):
    err = stream()
    monkeypatch.setattr(sys, "stderr", err)
    with progress.bars(switch):
        _chunks(tmp_path)
    assert ("demo" in err.getvalue()) is drawn, err.getvalue()


def test_every_long_command_takes_no_progress():
    p = build_parser()
    sub = next(a for a in p._actions if a.dest == "command")
    long_commands = {name for _, name, _ in COMMANDS}
    assert {"reproduce", "collect", "tune", "identify", "robust", "ac-variants", "train", "sweep", "render"} <= long_commands
    for name in sorted(long_commands):
        parser = sub.choices[name]
        if "--no-progress" not in parser._option_string_actions:
            pytest.fail(f"softforce {name} has no --no-progress")


def test_cli_no_progress_reaches_the_job(tmp_path, monkeypatch):
    """`softforce collect` asks for a bar itself: on a terminal it gets one, with --no-progress none."""
    import softforce.jobs.collect as collect_mod
    from softforce.cli import main

    seen = {}

    def fake_collect(cfg, *, progress=False, **kw):
        seen["drawn"] = globals()["progress"].enabled(progress, stream=_Terminal())
        raise KeyboardInterrupt  # stop before any work

    monkeypatch.setattr(collect_mod, "collect", fake_collect)
    for flags, drawn in (([], True), (["--no-progress"], False)):
        rc = main(["collect", "--out", str(tmp_path / f"c{len(flags)}"), "--trials", "1", *flags])
        assert rc == 130 and seen.pop("drawn") is drawn


# --------------------------------------------------------------------------- --scale paper on a CPU


def test_paper_scale_on_a_cpu_says_what_it_costs(tmp_path):
    note = progress.gpu_preset_note(SCALES["paper"], "cpu")
    assert note.startswith("--scale paper is the GPU preset") and "minutes" in note and "Going on." in note
    assert "10 searches of 8192 rollouts" in note and "1472 trials on the MJX plant" in note
    assert progress.gpu_preset_note(SCALES["paper"], "gpu") is None and progress.gpu_preset_note(SCALES["cpu"], "cpu") is None
    import jax

    if jax.default_backend() != "cpu":
        pytest.skip("the note is for a CPU")
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.json").write_text(json.dumps({"scale": "tiny"}))
    lines = []
    with pytest.raises(UsageError):  # the folder holds another run: refused, after the note
        reproduce(out, SCALES["paper"], progress=False, log=lines.append)
    assert lines and lines[0] == note
