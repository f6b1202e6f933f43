"""Shared test helpers, the suite's compile settings, and the compile report.

Compile settings, made here before anything imports jax, and inherited by the xdist workers and
every subprocess a test starts:

* XLA's CPU fusion emitters are off (``--xla_cpu_use_fusion_emitters=false``, what
  `softforce.plants.mjx.fast_jit` passes for MJX work and ``import softforce`` sets for a process
  it starts, `softforce._startup`): the suite is nearly all XLA compilation and this halves it;
  results are bit for bit the same (tests/test_cache.py checks it on a rollout and a gradient).
  LLVM's expensive passes are off too (``--xla_llvm_disable_expensive_passes=true``, what
  `softforce.jit.fast_jit` passes): an MJX rollout compiles in about 20 % less time, runs as fast,
  and gives the same bits (checked there too).
* The suite alone compiles at XLA's lowest backend optimisation level
  (``--xla_backend_optimization_level=0``, what ``jax_disable_most_optimizations`` sets): a third less
  compile time over the suite (docs/performance.md). Unlike the two flags above it changes bits: a
  result differs from the user's (XLA's default level 3) at float32 rounding
  (tests/test_cache.py `test_the_suites_optimisation_level_moves_results_only_at_float32_rounding`),
  which the study cell's 0.1 N force resolution can turn into one resolution step in a few samples.
  Every comparison inside the suite compiles both sides at the same level. The one promise of equal
  bits between two different programs (a sweep spread over one device or four, docs/determinism.md)
  is checked at the user's level (`run_on_devices(..., users_level=True)` in tests/test_sweep.py).
  ``SOFTFORCE_XLA_DEFAULTS=1`` runs the suite with XLA's defaults instead (all three off).
* JAX's own threefry lowering on the CPU (``SOFTFORCE_PRNG_DEFAULTS=1``; softforce lowers it unrolled for
  users, `softforce._startup.unrolled_threefry`): the same bits, and about a fifth less compile time here.
* One persistent compilation cache for the whole run (`softforce._cache`), in a new empty folder:
  the run starts cold, as CI does, and a program that several tests, workers or subprocesses build
  is compiled once. ``SOFTFORCE_TEST_CACHE_DIR=DIR`` keeps it in DIR instead, across runs.

The compile report (``--compile-report``, or ``SOFTFORCE_COMPILE_REPORT=1``) counts every XLA
compile of every test (setup, call and teardown: a module fixture's compiles land on the first
test that uses it) in each xdist worker, and prints after the run the slowest tests with their
compile counts and seconds, the files by time, and the totals. ``--compile-report-json PATH`` also
writes it as JSON (benchmarks/bench_suite.py reads that).
"""

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

_SUITE_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false --xla_llvm_disable_expensive_passes=true --xla_backend_optimization_level=0"
USERS_OPTIMISATION_LEVEL = 3
"""XLA's default ``xla_backend_optimization_level``: what a user's program compiles at."""
if (os.environ.get("SOFTFORCE_XLA_DEFAULTS", "").strip().lower() in ("", "0", "false", "no", "off")
        and "--xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", "")):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_SUITE_XLA_FLAGS}".strip()

# JAX's own (rolled) threefry lowering on the CPU, not softforce's unrolled one (`softforce._startup.unrolled_threefry`):
# the same bits; at the suite's XLA level 0 and with its many MJX programs, JAX's rule compiles the suite about a fifth
# faster (docs/performance.md). tests/test_terminal.py checks the unrolled rule and its bits explicitly.
os.environ.setdefault("SOFTFORCE_PRNG_DEFAULTS", "1")

_SESSION_CACHE_ENV = "SOFTFORCE_TEST_SESSION_CACHE"  # set by the first process of a run; its workers inherit it
_OWN_CACHE = None
if not os.environ.get(_SESSION_CACHE_ENV):
    if os.environ.get("SOFTFORCE_TEST_CACHE_DIR"):
        os.environ[_SESSION_CACHE_ENV] = os.path.abspath(os.environ["SOFTFORCE_TEST_CACHE_DIR"])
    else:
        _OWN_CACHE = os.environ[_SESSION_CACHE_ENV] = tempfile.mkdtemp(prefix="softforce-suite-jax-cache-")
# The CLI (in-process and in subprocesses) and plain `python -c` children use the same folder.
os.environ["SOFTFORCE_CACHE_DIR"] = os.environ[_SESSION_CACHE_ENV]
os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[_SESSION_CACHE_ENV]
os.environ.pop("SOFTFORCE_NO_CACHE", None)

import pytest  # noqa: E402

from softforce._cache import MIN_COMPILE_TIME_S, compile_stats, enable_compilation_cache, track_compiles  # noqa: E402

os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(MIN_COMPILE_TIME_S)
os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "-1"
enable_compilation_cache(os.environ[_SESSION_CACHE_ENV])


def pytest_unconfigure(config):
    if _OWN_CACHE and not hasattr(config, "workeroutput"):
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


def _run_on_devices(script: str, n_devices: int, *args: str, timeout: int = 300, users_level: bool = False) -> str:
    """Run `script` (``python -c``) in a fresh process that sees `n_devices` CPU devices; its stdout.

    `users_level`: compile at XLA's default optimisation level, the user's, not the suite's level 0.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if users_level:
        flags = re.sub(r"--xla_backend_optimization_level=\S*", "", flags)
    flags = f"{flags} --xla_force_host_platform_device_count={n_devices}".strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-c", script, *map(str, args)], env=env, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, p.stderr[-3000:]
    return p.stdout


@pytest.fixture
def run_on_devices():
    """`_run_on_devices(script, n_devices, *args)`: a script's stdout from a process with that many CPU devices."""
    return _run_on_devices


TINY_STUDY_ARGS = ("--scale", "tiny")
"""The options of the suite's one tiny study run (`tiny_study`)."""


@pytest.fixture(scope="session")
def tiny_study(tmp_path_factory):
    """A finished ``softforce reproduce --scale tiny`` run, made once for the whole run (both xdist workers).

    The first worker to ask runs it, in this process, into the run's shared temporary folder; the
    other waits on a file lock and reads it. Treat it as read-only: copy it (`copy_of_tiny_study`)
    to resume or change it. tests/test_cli.py checks what it holds; the docs' first-run pages start
    from a copy, so their ``softforce reproduce`` resumes it instead of computing it again.
    """
    from filelock import FileLock

    from softforce.cli import main

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # shared by the workers of one run (without xdist, the parent holds earlier runs)
    out = root / "tiny_study"
    with FileLock(str(root / "tiny_study.lock")):
        if not (out / "results.json").exists():
            shutil.rmtree(out, ignore_errors=True)
            before = compile_stats()
            assert main(["reproduce", "--out", str(out), *TINY_STUDY_ARGS, "--no-progress"]) == 0
            spent = compile_stats() - before  # beside the run's folder, which the docs' pages check file by file
            (root / "tiny_study_compiles.json").write_text(json.dumps({"programs": spent.programs}))
    return out


@pytest.fixture(autouse=True)
def _the_suites_cache():
    """After each test, the suite's persistent cache again, if the test turned it off or moved it (an in-process
    ``softforce ... --no-cache``, `start_cli_cache`'s doctest): the rest of the worker's tests share it."""
    yield
    import jax

    if not jax.config.jax_enable_compilation_cache or jax.config.jax_compilation_cache_dir != os.environ[_SESSION_CACHE_ENV]:
        enable_compilation_cache(os.environ[_SESSION_CACHE_ENV])


@pytest.fixture
def copy_of_tiny_study(tiny_study):
    """`copy_of_tiny_study(dest)`: copy the shared tiny study run to `dest` (a new folder); `dest`."""
    def copy(dest):
        shutil.copytree(tiny_study, dest, ignore=shutil.ignore_patterns(".softforce.lock"))
        return dest
    return copy


# --------------------------------------------------------------------------- the compile report


_REPORT_ENV = "SOFTFORCE_COMPILE_REPORT"


def pytest_addoption(parser):
    g = parser.getgroup("softforce")
    g.addoption("--compile-report", action="store_true", default=False,
                help=f"print the slowest tests with their XLA compile counts and seconds (also: {_REPORT_ENV}=1)")
    g.addoption("--compile-report-json", default=None, metavar="PATH", help="also write the compile report as JSON to PATH")
    g.addoption("--compile-report-top", type=int, default=25, metavar="N", help="tests listed by the compile report")


class _CompileReport:
    """Worker side: compile deltas per test phase onto the reports. Controller side: the summary."""

    def __init__(self, config):
        self.config = config
        self.tests = {}  # nodeid -> {"duration_s", "compiles", "compile_s", "cache_hits", "worker", "outcome"}
        self.workers = {}  # worker id -> whole-process CompileStats fields
        self.t0 = time.perf_counter()
        track_compiles()

    # ---- every process that runs tests
    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_makereport(self, item, call):
        before = getattr(item, "_softforce_before", None)
        outcome = yield
        if before is None:
            return
        d, cpu = compile_stats() - before[0], time.process_time() - before[1]
        outcome.get_result().user_properties.append(("softforce_compile", [d.programs, d.seconds, d.cache_hits, cpu]))

    def _phase(self, item):
        item._softforce_before = (compile_stats(), time.process_time())

    @pytest.hookimpl(tryfirst=True)
    def pytest_runtest_setup(self, item):
        self._phase(item)

    @pytest.hookimpl(tryfirst=True)
    def pytest_runtest_call(self, item):
        self._phase(item)

    @pytest.hookimpl(tryfirst=True)
    def pytest_runtest_teardown(self, item):
        self._phase(item)

    def pytest_sessionfinish(self, session):
        if hasattr(self.config, "workeroutput"):  # an xdist worker: its totals go back to the controller
            self.config.workeroutput["softforce_compile"] = vars(compile_stats())

    # ---- the process that prints (the controller, or the only process)
    def pytest_runtest_logreport(self, report):
        if hasattr(self.config, "workeroutput"):
            return
        t = self.tests.setdefault(report.nodeid, {"duration_s": 0.0, "cpu_s": 0.0, "compiles": 0, "compile_s": 0.0,
                                                  "cache_hits": 0, "worker": None, "outcome": "passed"})
        t["duration_s"] += report.duration
        node = getattr(report, "node", None)
        t["worker"] = getattr(getattr(node, "gateway", None), "id", None) or "main"
        if report.failed or (report.skipped and t["outcome"] == "passed"):
            t["outcome"] = report.outcome
        if report.failed:  # what failed, for bench_suite.py's JSON
            t["failure"] = str(report.longrepr)[-3000:]
        for key, value in report.user_properties:
            if key == "softforce_compile":
                t["compiles"] += value[0]
                t["compile_s"] += value[1]
                t["cache_hits"] += value[2]
                t["cpu_s"] += value[3]

    def pytest_testnodedown(self, node, error):
        out = getattr(node, "workeroutput", {}).get("softforce_compile")
        if out:
            self.workers[node.gateway.id] = out

    def summary(self) -> dict:
        if not self.workers:
            self.workers["main"] = vars(compile_stats())
        files = {}
        for nodeid, t in self.tests.items():
            f = files.setdefault(nodeid.split("::")[0], {"duration_s": 0.0, "cpu_s": 0.0, "tests": 0, "compiles": 0,
                                                         "compile_s": 0.0})
            f["tests"] += 1
            for k in ("duration_s", "cpu_s", "compiles", "compile_s"):
                f[k] += t[k]
        return {
            "wall_s": time.perf_counter() - self.t0,
            "tests": self.tests,
            "files": files,
            "workers": self.workers,
            "compiles": sum(w["programs"] for w in self.workers.values()),
            "compile_s": sum(w["seconds"] for w in self.workers.values()),
            "cache_hits": sum(w["cache_hits"] for w in self.workers.values()),
            "test_s": sum(t["duration_s"] for t in self.tests.values()),
            "test_cpu_s": sum(t["cpu_s"] for t in self.tests.values()),
        }

    def pytest_terminal_summary(self, terminalreporter):
        if hasattr(self.config, "workeroutput"):
            return
        s = self.summary()
        top = self.config.getoption("--compile-report-top")
        w = terminalreporter
        w.section("softforce compile report")
        head = f"{'time s':>7} {'cpu s':>7} {'compiles':>8} {'compile s':>9}"
        w.write_line(f"{head}  test (slowest {top}; setup+call+teardown; cpu: this process's CPU time)")
        for nodeid, t in sorted(s["tests"].items(), key=lambda kv: -kv[1]["duration_s"])[:top]:
            w.write_line(f"{t['duration_s']:7.1f} {t['cpu_s']:7.1f} {t['compiles']:8d} {t['compile_s']:9.1f}  {nodeid}")
        w.write_line(f"{head}  file (tests)")
        for path, f in sorted(s["files"].items(), key=lambda kv: -kv[1]["duration_s"])[:top]:
            w.write_line(f"{f['duration_s']:7.1f} {f['cpu_s']:7.1f} {f['compiles']:8d} {f['compile_s']:9.1f}  {path} ({f['tests']})")
        per_worker = ", ".join(f"{k}: {v['programs']} programs {v['seconds']:.1f} s" for k, v in sorted(s["workers"].items()))
        w.write_line(f"total: {len(s['tests'])} tests, {s['test_s']:.1f} s in tests ({s['test_cpu_s']:.1f} s CPU), {s['compiles']} compiles "
                     f"({s['cache_hits']} from the persistent cache), {s['compile_s']:.1f} s compiling; wall {s['wall_s']:.1f} s "
                     f"[{per_worker}]")
        path = self.config.getoption("--compile-report-json")
        if path:
            with open(path, "w", encoding="utf-8") as fh:
                json.dump(s, fh, indent=1)


def pytest_configure(config):
    wanted = (config.getoption("--compile-report") or config.getoption("--compile-report-json")
              or os.environ.get(_REPORT_ENV, "") not in ("", "0"))
    if wanted and not config.pluginmanager.has_plugin("softforce-compile-report"):
        config.pluginmanager.register(_CompileReport(config), "softforce-compile-report")


def pytest_collection_finish(session):
    """The test modules are imported: collect garbage as a softforce command does (`softforce._startup.collect_less`:
    about 11 s of each worker's run went on Python's collector with its defaults, docs/performance.md)."""
    from softforce._startup import collect_less

    collect_less()


# --------------------------------------------------------------------------- the order of the run

_DURATIONS = os.path.join(os.path.dirname(__file__), "scope_durations.json")


_E2E_DOCTESTS = {
    # 9.6 s, one unbatched float32 MJX step compiled for the module's example. In the fast suite:
    # tests/test_mjx_plant.py's batched MJX program (reset, then steps; test_zero_command_holds_the_preload_force:
    # the preload force k_eq x depth held, the example's printed value) and tests/test_render.py's MJX rollouts.
    "softforce/plants/mjx.py::softforce.plants.mjx",
}
"""Doctests run in the ``e2e`` tier (`.ci/run` runs it after the README's command), each with its stand-in named."""


def _scope(nodeid: str) -> str:
    """xdist's ``loadscope`` unit of a test: its module, or its class (benchmarks/bench_suite.py's `scope_of`)."""
    return nodeid.split("[", 1)[0].rsplit("::", 1)[0]


def pytest_collection_modifyitems(session, config, items):
    """``e2e`` tests are ``slow`` too (pyproject.toml); then the longest scopes first (tests/scope_durations.json,
    written by ``bench_suite.py --write-durations``).

    Under ``-n 2 --dist loadscope --no-loadscope-reorder`` (pyproject.toml) a free worker takes the next
    scope in this order, so the long ones start early and the short ones fill in at the end: with
    xdist's own order (by number of tests) the two one-test docs classes of about a minute ran last,
    on one worker, while the other had finished. A scope not recorded counts as a medium one; the
    tests of a scope keep their order.
    """
    for item in items:
        if item.nodeid in _E2E_DOCTESTS:
            item.add_marker(pytest.mark.e2e)
        if item.get_closest_marker("e2e") is not None:
            item.add_marker(pytest.mark.slow)
    try:
        with open(_DURATIONS, encoding="utf-8") as f:
            seconds = json.load(f)["seconds"]
    except (OSError, ValueError, KeyError):
        return
    medium = sorted(seconds.values())[len(seconds) // 2] if seconds else 0.0
    first = {}
    for i, item in enumerate(items):
        first.setdefault(_scope(item.nodeid), i)
    items.sort(key=lambda it: (-seconds.get(_scope(it.nodeid), medium), first[_scope(it.nodeid)]))
