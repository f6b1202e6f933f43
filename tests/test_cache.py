"""The persistent compilation cache (softforce/_cache.py) and the suite's compile settings.

Each run below is a fresh process on its own cache folder, so "cold" and "warm" mean what they
mean for a user: a warm run loads the programs an earlier process wrote and must give the same
bits; a program whose baked-in plant parameter changed must be compiled again and give its own
answer.
"""

import functools
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import USERS_OPTIMISATION_LEVEL

from softforce import trajectories as tr
from softforce._cache import (
    CompileStats,
    compile_stats,
    default_cache_dir,
    enable_compilation_cache,
    split_no_cache,
    start_cli_cache,
)
from softforce.control import PIController, PIParams
from softforce.plants import AxisPlant
from softforce.rollout import rollout

_LINE = re.compile(r"^compilation: ([0-9.]+) s \((\d+) programs, (\d+) from the cache\)$", re.M)


def _env(cache_dir):
    """The test's environment less the suite's cache settings (tests/conftest.py), the cache folder `cache_dir`."""
    drop = ("SOFTFORCE_NO_CACHE", "SOFTFORCE_TEST_SESSION_CACHE", "JAX_COMPILATION_CACHE_DIR",
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES")
    return {k: v for k, v in os.environ.items() if k not in drop} | {"SOFTFORCE_CACHE_DIR": str(cache_dir), "JAX_PLATFORMS": "cpu"}


def _sweep(out, cache_dir, *extra):
    """`softforce sweep` (tiny) in a fresh process; (results.csv bytes, (programs, from the cache))."""
    args = ["--kp", "1e-3,3e-3", "--ki", "1e-2", "--references", "step/old", "--seeds", "2", "--steps", "100",
            "--chunk-size", "4", "--no-progress", "--no-plots", "--out", str(out), *extra]
    p = subprocess.run([sys.executable, "-m", "softforce", "sweep", *args], env=_env(cache_dir), capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    lines = _LINE.findall(p.stdout)
    assert len(lines) == 1, p.stdout  # the summary's one line
    return (out / "results.csv").read_bytes(), (int(lines[0][1]), int(lines[0][2]))


@pytest.mark.e2e
def test_cli_warm_cache_gives_the_cold_run_bit_for_bit(tmp_path):
    """Three `softforce sweep` processes on one cache folder: cold, warm (the same bytes, programs loaded) and
    ``--no-cache`` (nothing loaded, the same bytes). In the fast suite: the cold/warm/changed-cell rollouts of
    `test_a_changed_plant_parameter_recompiles_and_a_warm_run_matches_the_cold_one` (fresh processes on one
    cache) and `test_cache_folder_and_switch` (the folder and ``--no-cache``)."""
    cache = tmp_path / "cache"
    cold, (n_cold, hits_cold) = _sweep(tmp_path / "cold", cache)
    assert hits_cold == 0 and n_cold > 0 and any(cache.iterdir())  # the CLI turns the cache on by default
    warm, (n_warm, hits_warm) = _sweep(tmp_path / "warm", cache)
    assert n_warm == n_cold and hits_warm >= 1  # the same programs, the slow ones loaded
    assert warm == cold
    off, (_, hits_off) = _sweep(tmp_path / "off", cache, "--no-cache")
    assert hits_off == 0 and off == cold


_ROLLOUT = textwrap.dedent(
    """
    import json, sys
    import jax, numpy as np
    import softforce as sf
    sf.enable_compilation_cache(sys.argv[1])  # the public names a script uses (docs/howto/fast-reruns.md)
    compile_stats = sf.compile_stats
    from softforce import trajectories as tr
    from softforce.control import PIController, PIParams
    from softforce.plants import AxisPlant
    from softforce.rollout import rollout

    plant = AxisPlant()
    base = plant.default_params()
    ref, key = tr.sinusoid(3.0, 0.25, n_samples=300), jax.random.key(0)
    for i, k_eq in enumerate(sys.argv[3].split(",")):
        params = base.replace(contact=base.contact.replace(k_eq_n_per_m=float(k_eq)))  # baked into the program
        before = compile_stats()
        force = jax.jit(lambda k: rollout(plant, params, PIController(), PIParams(1e-3, 1e-2), k, force_ref=ref).trace.force_n)(key)
        spent = compile_stats() - before
        np.save(f"{sys.argv[2]}_{i}.npy", np.asarray(force))
        print(json.dumps({"programs": spent.programs, "cache_hits": spent.cache_hits}))
    """
)


def _rollouts_in_a_process(cache_dir, stem, *k_eq):
    """[(compile counts, force trace (N))] of a rollout per stiffness (N/m), in one fresh process."""
    p = subprocess.run([sys.executable, "-c", _ROLLOUT, str(cache_dir), str(stem), ",".join(map(str, k_eq))],
                       env=_env(cache_dir), capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    stats = [json.loads(line) for line in p.stdout.strip().splitlines()[-len(k_eq):]]
    return [(s, np.load(f"{stem}_{i}.npy")) for i, s in enumerate(stats)]


def _force_here(k_eq):
    plant = AxisPlant()
    base = plant.default_params()
    params = base.replace(contact=base.contact.replace(k_eq_n_per_m=k_eq))
    ref = tr.sinusoid(3.0, 0.25, n_samples=300)
    return np.asarray(jax.jit(lambda k: rollout(plant, params, PIController(), PIParams(1e-3, 1e-2), k,
                                                force_ref=ref).trace.force_n)(jax.random.key(0)))


def test_a_changed_plant_parameter_recompiles_and_a_warm_run_matches_the_cold_one(tmp_path):
    cache = tmp_path / "cache"
    [(cold, f_cold)] = _rollouts_in_a_process(cache, tmp_path / "first", 1300.0)
    assert cold == {"programs": 1, "cache_hits": 0}
    (stiffer, f_stiffer), (warm, f_warm) = _rollouts_in_a_process(cache, tmp_path / "second", 1900.0, 1300.0)
    assert stiffer == {"programs": 1, "cache_hits": 0}  # another program: compiled, not served the 1300 N/m one
    np.testing.assert_array_equal(f_stiffer, _force_here(1900.0))  # and its own answer
    assert not np.allclose(f_stiffer, f_cold)
    assert warm == {"programs": 1, "cache_hits": 1}
    np.testing.assert_array_equal(f_warm, f_cold)


@functools.cache
def _closed_loop(level: int, fusion_emitters: bool = False, expensive_passes_off: bool = True):
    """A 300-step closed-loop PI rollout's trace (ideal sensor) and the gradient of its force MSE (N^2).

    Compiled at XLA backend optimisation level `level`, with the CPU fusion emitters and LLVM's expensive
    passes as given (the defaults: what softforce and the suite set), as one program; cached, so the tests
    below share runs.
    """
    import jax.numpy as jnp

    from softforce.contact import default_sponge
    from softforce.sensors import SensorParams

    opts = {"xla_backend_optimization_level": level, "xla_cpu_use_fusion_emitters": fusion_emitters,
            "xla_llvm_disable_expensive_passes": expensive_passes_off}
    plant = AxisPlant()
    params = plant.default_params().replace(sensor=SensorParams.ideal())  # no 0.1 N rounding to hide a difference
    smooth = params.replace(contact=default_sponge(smooth=True))
    ref = tr.sinusoid(3.0, 0.25, n_samples=300)
    key = jax.random.key(3)

    def cost(gains, k):  # as gradient tuning differentiates it
        out = rollout(plant, smooth, PIController(), PIParams(*gains), k, force_ref=ref)
        return jnp.mean(jnp.square(out.trace.force_ref_n - out.trace.force_n))

    def run(gains, k):
        return rollout(plant, params, PIController(), PIParams(1e-3, 1e-2), k, force_ref=ref).trace, jax.grad(cost)(gains, k)

    trace, grad = jax.jit(run, compiler_options=opts)((1e-3, 1e-2), key)
    assert all(np.isfinite(g) and g != 0.0 for g in grad)
    return [np.asarray(x) for x in jax.tree_util.tree_leaves((trace, grad))]


@pytest.mark.e2e
@pytest.mark.parametrize("option", ["fusion_emitters", "expensive_passes_off"])
def test_the_suites_xla_flag_changes_no_bits(option):
    """softforce (`softforce._startup`), its jobs (`softforce.jit.fast_jit`) and the suite compile with the CPU
    fusion emitters off and LLVM's expensive passes off; at the user's optimisation level XLA's defaults give
    the same bits on a closed-loop rollout and its gradient.

    ``e2e`` (7 s each: the user's level compiles this loop twice). In the fast suite:
    `test_the_suites_optimisation_level_moves_results_only_at_float32_rounding` (the same loop at the suite's
    flags and the user's level), and tests/test_mjx_plant.py's float64 MJX run against MuJoCo's C engine to 1e-10,
    which either flag's change of the arithmetic would move first."""
    if jax.default_backend() != "cpu":
        pytest.skip("a CPU compiler option")
    flipped = {"fusion_emitters": True, "expensive_passes_off": False}
    for a, b in zip(_closed_loop(USERS_OPTIMISATION_LEVEL), _closed_loop(USERS_OPTIMISATION_LEVEL, **{option: flipped[option]})):
        np.testing.assert_array_equal(a, b)


def test_the_suites_optimisation_level_moves_results_only_at_float32_rounding():
    """The suite compiles at XLA's backend optimisation level 0 (tests/conftest.py), users at level 3. A 300-step
    closed-loop rollout and its gradient agree to float32 rounding accumulated over the loop: each signal within
    5e-5 of its peak (1.3e-5 measured), the gradient within 1e-4 relative; flags and statuses equal.

    With an ideal sensor: the study cell's 0.1 N force resolution can turn a rounding difference into one
    resolution step in a few samples (9 of 400 on an MJX rollout, docs/performance.md).
    """
    if jax.default_backend() != "cpu":
        pytest.skip("a CPU compiler option")
    suite, users = _closed_loop(0), _closed_loop(USERS_OPTIMISATION_LEVEL)
    for a, b in zip(suite[:-2], users[:-2]):
        if not np.issubdtype(b.dtype, np.floating):
            np.testing.assert_array_equal(a, b)
        else:
            assert np.max(np.abs(a - b)) <= 5e-5 * np.max(np.abs(b)), (np.max(np.abs(a - b)), np.max(np.abs(b)))
    np.testing.assert_allclose(suite[-2:], users[-2:], rtol=1e-4)


def test_compile_stats_count_a_new_program_once():
    before = compile_stats()
    f = jax.jit(lambda x: x * 2.0 + 1.0)
    f(np.float32(1.0)), f(np.float32(2.0))  # the second call reuses the compiled program
    spent = compile_stats() - before
    assert spent.programs == 1 and spent.seconds > 0.0
    assert isinstance(spent, CompileStats)


def test_cache_folder_and_switch():
    assert default_cache_dir({"HOME": "/h"}).name == "jax"
    assert str(default_cache_dir({"XDG_CACHE_HOME": "/x"})) == "/x/softforce/jax"
    assert split_no_cache(["--no-cache", "sweep", "--", "--no-cache"]) == (["sweep", "--", "--no-cache"], True)
    suites = os.environ["SOFTFORCE_CACHE_DIR"]  # tests/conftest.py: the CLI's folder is the suite's
    assert start_cli_cache() == Path(suites).absolute() and jax.config.jax_enable_compilation_cache
    try:
        assert start_cli_cache(no_cache=True) is None and not jax.config.jax_enable_compilation_cache
    finally:
        enable_compilation_cache(suites)
    assert jax.config.jax_enable_compilation_cache  # on again (it once stayed off for the rest of the process)


def test_compile_together_compiles_each_program_once_and_the_calls_nothing():
    """`softforce.jit.compile_together` (the evaluation's three programs, the two searches): every program is
    compiled once, in its own thread, and the calls that follow reuse it; a call it cannot compile is left to
    raise where it runs."""
    import jax.numpy as jnp

    from softforce.jit import BoundJit, compile_together, fast_jit

    bound = BoundJit(fast_jit(lambda d, k, base: jnp.sum(d["a"] * base) + jax.random.uniform(k)), jnp.float32(2.0))
    plain = jax.jit(lambda x: jnp.cumsum(x) * 3.0)
    broken = jax.jit(lambda x: x @ x)  # (3,) @ (3,) is fine, (2, 3) @ (2, 3) is not
    calls = [(bound, ({"a": jnp.ones(3)}, jax.random.key(0))), (plain, (jnp.arange(5.0),)), (broken, (jnp.ones((2, 3)),))]
    before = compile_stats()
    compile_together(calls)
    assert (compile_stats() - before).programs == 2
    before = compile_stats()
    for fn, args in calls[:2]:
        fn(*args)
    assert (compile_stats() - before).programs == 0
    with pytest.raises(TypeError, match="dot_general requires contracting dimensions to have the same shape"):
        broken(jnp.ones((2, 3)))


def test_compile_ahead_compiles_beside_the_caller_and_stops_on_an_error():
    """`softforce.jit.CompileAhead` (reproduce's searches and evaluation, off the CPU): the programs compile in
    the background and the calls after the block compile nothing; an exception in the block starts no further
    compile; ``max_workers=0`` compiles nothing."""
    import jax.numpy as jnp

    from softforce.jit import CompileAhead

    fns = [jax.jit(lambda x, i=i: jnp.sin(x) * (i + 1.0)) for i in range(4)]
    calls = [(f, (jnp.ones(7),)) for f in fns]
    before = compile_stats()
    with CompileAhead(calls[:2]) as ahead:
        jnp.cumsum(jnp.arange(3.0)).block_until_ready()  # the caller's own work meanwhile
    assert ahead.compiled == 2 and (compile_stats() - before).programs >= 2
    before = compile_stats()
    assert [float(np.asarray(f(*a))[0]) for f, a in calls[:2]] == pytest.approx([np.sin(1.0), 2 * np.sin(1.0)])
    assert (compile_stats() - before).programs == 0
    with pytest.raises(RuntimeError, match="collect failed"):
        with CompileAhead(calls[2:], max_workers=1) as ahead:
            raise RuntimeError("collect failed")
    assert ahead.compiled <= 1  # at most the one under way when the error came
    assert CompileAhead(calls, max_workers=0).compiled == 0


def test_wait_for_waits_for_its_own_programs_compile_only(monkeypatch):
    """`CompileAhead.wait_for` (reproduce's work beside collect and train waits there for its programs rather than
    compile them twice): it returns once that call's compile is done, at once for a function not among the
    calls, and never blocks on a call that a cancel left uncompiled."""
    import threading
    import time

    import softforce.jit as sj

    done, started = [], threading.Event()

    def slow_compile(call):
        started.set()
        time.sleep(0.2)
        done.append(call[0])

    monkeypatch.setattr(sj, "_compile", slow_compile)
    first, second = object(), object()
    with sj.CompileAhead([(first, ()), (second, ())], max_workers=1) as ahead:
        ahead.wait_for(object())  # not among the calls
        assert done == []
        ahead.wait_for(first)
        assert done == [first]
        ahead.wait_for(second)
        assert done == [first, second]
    started.clear()
    with pytest.raises(RuntimeError, match="collect failed"):
        with sj.CompileAhead([(first, ()), (second, ())], max_workers=1) as ahead:
            started.wait()
            raise RuntimeError("collect failed")
    t = time.perf_counter()
    ahead.wait_for(second)  # cancelled before its compile began
    assert time.perf_counter() - t < 0.1 and done.count(second) == 1 and ahead.cancelled
    sj.CompileAhead([(first, ())], max_workers=0).wait_for(first)  # compiles nothing: nothing to wait for


def test_compile_seconds_are_the_union_of_the_spans_of_every_thread():
    """Compiles in several threads (`CompileAhead`, `compile_together`) overlap and end out of order: the
    summary's compile seconds count each instant once, so they never exceed the wall time."""
    from softforce._cache import _SPANS, _Counter

    c, ev = _Counter(), next(iter(_SPANS))
    for start, end in [(1.0, 3.0), (0.0, 2.0), (5.0, 6.0), (8.0, 9.0), (4.0, 7.0), (2.5, 4.5), (10.0, 10.5)]:
        c.on_span(ev, start, end)
    assert c.snapshot().seconds == pytest.approx(7.0 + 1.0 + 0.5)
    c.on_span("/some/other/event", 20.0, 30.0)
    assert c.snapshot().seconds == pytest.approx(8.5)
