"""Process settings: XLA's log level and the fast CPU path for MJX, which XLA reads once, and Python's
garbage collector in a process that traces JAX programs.

Both are environment variables: XLA reads the log level when its library loads, and the flags
when JAX starts its first backend. A variable the user has set is always left alone, and once
JAX has started nothing here can change it any more.

* `configure` runs first in ``softforce/__init__.py``, before softforce imports JAX, and sets
  ``TF_CPP_MIN_LOG_LEVEL=3``: XLA's C++ log keeps to fatal errors. Without it a long compilation
  prints screens of "Constant folding an instruction is taking > 1s" (45 lines for one
  identification of a 10^6-row log); XLA's errors still reach Python as exceptions.
  ``TF_CPP_MIN_LOG_LEVEL=0`` shows XLA's whole log again.
* `fast_cpu_path`, called by `softforce.plants.mjx.MJXPlant` made in the user's code, adds
  `CPU_FLAG` to ``XLA_FLAGS`` if JAX has not started yet. With XLA's newer CPU fusion emitters,
  MJX's many small loops compile into code 100-500 times slower (docs/plants.md), and a plain
  `jax.jit` of an MJX sweep on a CPU seems to hang. The flag applies to every CPU compilation of
  the process; results agree to float rounding (the axis plant's bit for bit, tests/test_cache.py).
  It is added only on the jaxlib versions where it was checked (`VERIFIED_JAXLIB`: XLA aborts the
  process on a flag it does not know); ``SOFTFORCE_XLA_DEFAULTS=1`` keeps XLA's defaults.
  softforce's own jobs compile MJX work with `softforce.plants.mjx.fast_jit`, which passes the
  same option per compilation, and leave the process's flags as they are.
* `collect_less`, called by the command line before a command runs (and by the test suite after
  it collects the tests), moves the objects alive then (modules, classes, JAX's tables: never
  garbage) out of the collector's reach (`gc.freeze`) and raises its thresholds (`GC_THRESHOLDS`).
  Tracing and lowering a program allocate hundreds of thousands of objects, and with Python's
  defaults every 700 of them start a collection, every 7000 a second-generation one and some of
  them a full pass over the whole heap: 1.0 s of a 17 s MJX compile, 11 s of each test worker's
  3.5 minutes (docs/performance.md). Nothing else changes: the same programs, the same bits.
  ``SOFTFORCE_GC_DEFAULTS=1`` keeps Python's defaults.
* `unrolled_threefry`, called when softforce is imported, lowers JAX's threefry hash on the CPU as
  JAX lowers it on every other backend: its five steps written out rather than a five-step loop.
  Every random draw inside a compiled time step (sensor noise, the actor-critic's exploration, the
  jitter of the cell's latency) was a loop nested in the step's loop; on XLA's CPU runtime each
  step then paid each nested loop's per-iteration cost. Unrolled, a fixed-gain search on the axis
  plant runs in about half the time and compiles in about two thirds, an actor-critic search runs
  about a fifth faster, and the default ``softforce reproduce`` (the axis plant throughout) took
  45-52 s cold against 55-56 s in one alternated pair; MJX programs compile about a fifth slower on the CPU and run as
  fast or faster (docs/performance.md). The hash is integer arithmetic: the same bits
  (tests/test_terminal.py), so only the programs' text and their cache entries differ. JAX's own
  change of the CPU lowering (jax-ml/jax#37872, measured there the same way) is not in the jax
  this workplace installs. It acts on the jax versions where it was checked (`VERIFIED_JAX`);
  ``SOFTFORCE_PRNG_DEFAULTS=1`` keeps JAX's lowering (the test suite sets it: at its XLA level 0
  and with its many MJX programs, JAX's rule compiles the suite about a fifth faster).
"""

from __future__ import annotations

import gc
import os
import re
import sys

__all__ = ["CPU_FLAG", "GC_THRESHOLDS", "VERIFIED_JAX", "VERIFIED_JAXLIB", "collect_less", "configure", "fast_cpu_path",
           "unrolled_threefry"]

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
"""The XLA flag of the fast CPU path for MJX (what `softforce.plants.mjx.fast_jit` passes per compilation)."""

VERIFIED_JAXLIB = ("0.10.",)
"""Prefixes of the jaxlib versions whose XLA knows `CPU_FLAG`."""

_FLAG_RE = re.compile(r"--xla_cpu_use_fusion_emitters(?:=(\S*))?")


def _set(env, name: str) -> bool:
    """Whether the switch `name` is on in `env` (anything but unset, empty, 0, false, no or off)."""
    return env.get(name, "").strip().lower() not in ("", "0", "false", "no", "off")


def _backends_started() -> bool:
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # another jax: assume it started, so that nothing changes
        return True


def _jaxlib_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("jaxlib")
    except PackageNotFoundError:
        return ""


def configure(environ=None) -> dict:
    """Keep XLA's C++ log to fatal errors, unless ``TF_CPP_MIN_LOG_LEVEL`` is set or XLA is loaded.

    Args:
      environ: the environment to change (``os.environ`` by default).

    Returns:
      The variables set, by name (empty if none).

    Examples:
      >>> configure({"TF_CPP_MIN_LOG_LEVEL": "0"})   # the user's own setting stays
      {}
    """
    env = os.environ if environ is None else environ
    if "TF_CPP_MIN_LOG_LEVEL" in env or "jaxlib" in sys.modules:
        return {}
    env["TF_CPP_MIN_LOG_LEVEL"] = "3"
    return {"TF_CPP_MIN_LOG_LEVEL": "3"}


def fast_cpu_path(environ=None, *, started: bool | None = None) -> bool:
    """Turn XLA's CPU fusion emitters off for this process if still possible; whether they are off.

    Args:
      environ: the environment to change (``os.environ`` by default).
      started: whether JAX's backends have started (found out when None).

    Returns:
      True where XLA's CPU compiler runs, or will start, with `CPU_FLAG`: added here, or set by the
      user. False where the user's ``XLA_FLAGS`` turns the emitters on, ``SOFTFORCE_XLA_DEFAULTS=1``
      keeps XLA's defaults, the jaxlib is not one of `VERIFIED_JAXLIB`, or JAX started first; then
      jit MJX work with `softforce.plants.mjx.fast_jit`.

    Examples:
      >>> env = {}
      >>> fast_cpu_path(env, started=False), env["XLA_FLAGS"]
      (True, '--xla_cpu_use_fusion_emitters=false')
      >>> fast_cpu_path({"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}, started=False)  # the user's
      False
      >>> fast_cpu_path({}, started=True)   # too late: the backend was started without it
      False
    """
    env = os.environ if environ is None else environ
    flags = env.get("XLA_FLAGS", "")
    given = _FLAG_RE.findall(flags)
    if given:
        return given[-1].strip().lower() in ("false", "0")
    if started is None:
        started = _backends_started()
    if started or _set(env, "SOFTFORCE_XLA_DEFAULTS") or not _jaxlib_version().startswith(VERIFIED_JAXLIB):
        return False
    env["XLA_FLAGS"] = f"{flags} {CPU_FLAG}".strip()
    return True


_COLLECTING_LESS = False

GC_THRESHOLDS = (20_000, 20, 50)
"""`gc.set_threshold` values of `collect_less` (Python's defaults: ``(700, 10, 10)``)."""


def collect_less(environ=None) -> bool:
    """Freeze the objects alive now and raise the collector's thresholds (`GC_THRESHOLDS`); whether it did.

    Call it once the imports are done, in a process that owns its interpreter (a command, a test
    worker), not from library code; only the first call acts (a later one would freeze what earlier
    work left alive). Garbage in cycles is still collected, less often.

    Args:
      environ: where to read ``SOFTFORCE_GC_DEFAULTS`` (``os.environ`` by default); set, nothing changes.

    Returns:
      False where ``SOFTFORCE_GC_DEFAULTS`` keeps Python's defaults or an earlier call acted.

    Examples:
      >>> collect_less({"SOFTFORCE_GC_DEFAULTS": "1"})   # Python's defaults stay
      False
    """
    global _COLLECTING_LESS
    env = os.environ if environ is None else environ
    if _COLLECTING_LESS or _set(env, "SOFTFORCE_GC_DEFAULTS"):
        return False
    _COLLECTING_LESS = True
    gc.freeze()
    gc.set_threshold(*GC_THRESHOLDS)
    return True


VERIFIED_JAX = ("0.10.",)
"""Prefixes of the jax versions whose threefry lowering `unrolled_threefry` was checked on."""


def unrolled_threefry(environ=None, *, unrolled: bool = True) -> bool:
    """Lower threefry on the CPU with JAX's unrolled rule (the one of its other backends); whether it is in use.

    Programs lowered afterwards use it; the results are the same bits, the programs compile and run
    faster on XLA's CPU runtime (module docstring). A program lowered before keeps its lowering.

    Args:
      environ: where to read ``SOFTFORCE_PRNG_DEFAULTS`` (``os.environ`` by default); set, nothing changes.
      unrolled: False registers JAX's own CPU rule (the rolled loop) again.

    Returns:
      True where programs lowered from now on use the unrolled rule: False with
      ``SOFTFORCE_PRNG_DEFAULTS``, ``unrolled=False``, or a jax that is not one of `VERIFIED_JAX`.

    Examples:
      >>> unrolled_threefry({"SOFTFORCE_PRNG_DEFAULTS": "1"})   # JAX's lowering stays as it is
      False
    """
    env = os.environ if environ is None else environ
    if unrolled and _set(env, "SOFTFORCE_PRNG_DEFAULTS"):
        return False
    try:
        import jax
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32 as fry

        if not jax.__version__.startswith(VERIFIED_JAX):
            return False
        prim, rule = fry.threefry2x32_p, (fry._threefry2x32_lowering_rule if unrolled else fry._threefry2x32_cpu_lowering_rule)
    except (ImportError, AttributeError):  # another jax: its own lowering stays
        return False
    global _UNROLLED_THREEFRY
    mlir.register_lowering(prim, rule, platform="cpu", inline=not unrolled)  # JAX's own inline choice of each rule
    _UNROLLED_THREEFRY = unrolled
    return unrolled


_UNROLLED_THREEFRY = False  # whether `unrolled_threefry` registered the unrolled rule last
