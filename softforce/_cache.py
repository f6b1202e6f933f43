"""JAX's persistent compilation cache in a per-user folder, and an account of compile time.

Almost all of a CPU run's wall time, and much of a GPU run's, is XLA compilation. With the cache on,
a compiled program is written to disk and a later process that builds the same program loads it
instead of compiling it again. JAX keys each entry on the lowered program itself (its StableHLO,
the compile options, the device kind and the jax/jaxlib versions), so a changed parameter that is
baked into the program, another shape or another version gets its own entry and is never served a
stale one. A loaded executable is the one that was compiled: results are bit for bit those of a
compile (tests/test_cache.py checks this across processes).

The folder is per user: ``$SOFTFORCE_CACHE_DIR``, else ``$XDG_CACHE_HOME/softforce/jax``, else
``~/.cache/softforce/jax``. The cache trusts its folder (a writable cache lets its writer run code in
your processes), so keep it private; delete it at any time to start cold. ``SOFTFORCE_NO_CACHE=1``
(or ``softforce ... --no-cache``) keeps the command line from using it.

`compile_stats` counts every compile of this process (from ``jax.monitoring`` events, whether the
cache is on or not): programs, how many came from the cache, and the seconds spent tracing,
lowering and compiling (overlapping spans, e.g. a nested jit, are counted once).

Examples:
  >>> import jax
  >>> before = compile_stats()
  >>> _ = jax.jit(lambda x: x * 3.0 + 1.0)(2.0)
  >>> spent = compile_stats() - before
  >>> spent.programs, spent.seconds > 0.0
  (1, True)
  >>> spent.line().startswith("compilation: ")
  True
"""

from __future__ import annotations

import bisect
import dataclasses
import os
import threading
from pathlib import Path

__all__ = [
    "CACHE_DIR_ENV",
    "NO_CACHE_ENV",
    "CompileStats",
    "cache_disabled_by_env",
    "compile_stats",
    "default_cache_dir",
    "enable_compilation_cache",
    "split_no_cache",
    "start_cli_cache",
    "track_compiles",
]

CACHE_DIR_ENV = "SOFTFORCE_CACHE_DIR"
"""Environment variable naming the cache folder (overrides the XDG default)."""

NO_CACHE_ENV = "SOFTFORCE_NO_CACHE"
"""Environment variable: ``1`` (or ``true``, ``yes``) keeps the command line off the cache."""

MIN_COMPILE_TIME_S = 0.0
"""Programs that compile faster than this (s) are not written. JAX's default is 1 s (for remote file
systems); on a local disk reading an entry back takes milliseconds, and with a floor a program near it
is cached in one run and not in another (compile times vary with the machine's load), so every
program is written: a warm run then loads all of a command's programs."""

_BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"  # one per program: an XLA compile or a cache load
_SPANS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration", _BACKEND_COMPILE)
_CACHE_HIT = "/jax/compilation_cache/cache_hits"
_SAVED = "/jax/compilation_cache/compile_time_saved_sec"


def cache_disabled_by_env(environ=None) -> bool:
    """Whether ``$SOFTFORCE_NO_CACHE`` asks for no persistent cache (``1``, ``true``, ``yes``, ``on``).

    Examples:
      >>> cache_disabled_by_env({"SOFTFORCE_NO_CACHE": "1"}), cache_disabled_by_env({})
      (True, False)
    """
    env = os.environ if environ is None else environ
    return env.get(NO_CACHE_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def default_cache_dir(environ=None) -> Path:
    """The per-user cache folder: ``$SOFTFORCE_CACHE_DIR``, ``$XDG_CACHE_HOME/softforce/jax`` or ``~/.cache/softforce/jax``.

    Examples:
      >>> str(default_cache_dir({"XDG_CACHE_HOME": "/tmp/xdg"}))
      '/tmp/xdg/softforce/jax'
      >>> str(default_cache_dir({"SOFTFORCE_CACHE_DIR": "/tmp/mine", "XDG_CACHE_HOME": "/tmp/xdg"}))
      '/tmp/mine'
    """
    env = os.environ if environ is None else environ
    if env.get(CACHE_DIR_ENV):
        return Path(env[CACHE_DIR_ENV]).expanduser()
    if env.get("XDG_CACHE_HOME"):
        return Path(env["XDG_CACHE_HOME"]).expanduser() / "softforce" / "jax"
    return Path.home() / ".cache" / "softforce" / "jax"


def enable_compilation_cache(dir: str | os.PathLike | None = None, *, min_compile_time_s: float = MIN_COMPILE_TIME_S) -> Path:
    """Turn on JAX's persistent compilation cache in `dir` (default: `default_cache_dir`) for this process.

    Call it before the first compile of the process: a program compiled earlier is not written.
    Calling it again with the same folder does nothing; with another folder, the cache moves there.
    Also starts `track_compiles`.

    Args:
      dir: the cache folder (created, owner-only, if missing).
      min_compile_time_s: programs compiled faster than this (s) are not written to the cache.

    Returns:
      The cache folder, absolute.

    Raises:
      UsageError: the folder cannot be created or is not a writable folder.

    Examples:
      >>> import tempfile
      >>> folder = enable_compilation_cache(tempfile.mkdtemp())  # doctest: +SKIP
    """
    import jax
    from jax.experimental.compilation_cache import compilation_cache as cc

    from .errors import UsageError

    path = Path(default_cache_dir() if dir is None else dir).expanduser().absolute()
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"cannot create the compilation cache folder {str(path)!r} ({e.strerror}); "
                         f"set {CACHE_DIR_ENV} to a writable folder or {NO_CACHE_ENV}=1 to run without it") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise UsageError(f"the compilation cache folder {str(path)!r} is not writable; "
                         f"set {CACHE_DIR_ENV} to a writable folder or {NO_CACHE_ENV}=1 to run without it")
    track_compiles()
    current = jax.config.jax_compilation_cache_dir
    if current is not None and Path(current) != path:
        cc.reset_cache()  # the cache object is built once per process, on its first use
    jax.config.update("jax_enable_compilation_cache", True)  # again, after a `start_cli_cache(no_cache=True)`
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)  # no size floor: every program qualifies
    return path


def split_no_cache(argv: list[str]) -> tuple[list[str], bool]:
    """The command line's ``--no-cache``: (`argv` without it, whether it was there).

    It may stand anywhere before a ``--`` (``softforce --no-cache sweep ...`` or ``softforce sweep ... --no-cache``).

    Examples:
      >>> split_no_cache(["sweep", "--no-cache", "--out", "s"])
      (['sweep', '--out', 's'], True)
      >>> split_no_cache(["tune", "--out", "t"])
      (['tune', '--out', 't'], False)
    """
    end = argv.index("--") if "--" in argv else len(argv)
    head = argv[:end]
    return [a for a in head if a != "--no-cache"] + argv[end:], "--no-cache" in head


def start_cli_cache(no_cache: bool = False) -> Path | None:
    """What the command line does before a command: count compiles, and use the per-user cache
    unless `no_cache` (``--no-cache``) or ``$SOFTFORCE_NO_CACHE`` says no (then no persistent
    cache at all, not even one set through ``JAX_COMPILATION_CACHE_DIR``).

    A folder that cannot be used turns the cache off with one line on stderr; the command still runs.

    Args:
      no_cache: ``--no-cache`` was given.

    Returns:
      The cache folder, or None when the cache is off.

    Examples:
      >>> start_cli_cache(no_cache=True) is None  # counting only; the process's cache is off until enabled again
      True
      >>> enable_compilation_cache() == default_cache_dir().absolute()  # on again, in the per-user folder
      True
    """
    import sys

    from .errors import UsageError

    track_compiles()
    if no_cache or cache_disabled_by_env():
        import jax

        jax.config.update("jax_enable_compilation_cache", False)  # also a folder set through JAX's own variables
        return None
    try:
        return enable_compilation_cache()
    except UsageError as e:
        print(f"softforce: compilation cache off: {e}", file=sys.stderr)
        return None


@dataclasses.dataclass(frozen=True)
class CompileStats:
    """Compiles counted by `track_compiles` (subtract two snapshots for a span of work).

    Attributes:
      programs: XLA programs built (compiled or loaded from the persistent cache).
      cache_hits: of those, loaded from the persistent cache.
      seconds: wall time spent tracing, lowering, compiling and loading (s); overlapping spans once.
      backend_s: of it, in XLA's compiler or the cache load (s).
      saved_s: compile time the cache hits saved, as recorded when they were written (s).

    Examples:
      >>> s = CompileStats(programs=12, cache_hits=9, seconds=3.14, backend_s=2.0, saved_s=20.0)
      >>> s.line()
      'compilation: 3.1 s (12 programs, 9 from the cache)'
      >>> (s - s).programs
      0
    """

    programs: int = 0
    cache_hits: int = 0
    seconds: float = 0.0
    backend_s: float = 0.0
    saved_s: float = 0.0

    def __sub__(self, other: "CompileStats") -> "CompileStats":
        return CompileStats(*(getattr(self, f.name) - getattr(other, f.name) for f in dataclasses.fields(self)))

    def line(self) -> str:
        """One line for a command's summary: ``compilation: X s (N programs, M from the cache)``."""
        return f"compilation: {self.seconds:.1f} s ({self.programs} programs, {self.cache_hits} from the cache)"


class _Counter:
    """Listener state: counts, and the union of compile spans (merged as they arrive)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.programs = 0
        self.hits = 0
        self.backend_s = 0.0
        self.saved_s = 0.0
        self.spans = []  # disjoint [start, end] spans, sorted: the union of the compile spans so far

    def on_event(self, event, **_):
        if event == _CACHE_HIT:
            with self.lock:
                self.hits += 1

    def on_duration(self, event, duration_s, **_):
        if event == _BACKEND_COMPILE:
            with self.lock:
                self.programs += 1
                self.backend_s += duration_s
        elif event == _SAVED:
            with self.lock:
                self.saved_s += duration_s

    def on_span(self, event, start, end, **_):
        if event not in _SPANS:
            return
        with self.lock:  # spans arrive as they end, inner before outer, and from several threads at once
            i = bisect.bisect_left(self.spans, [start, start])
            if i and self.spans[i - 1][1] >= start:
                i -= 1
            j = i
            while j < len(self.spans) and self.spans[j][0] <= end:
                start, end = min(start, self.spans[j][0]), max(end, self.spans[j][1])
                j += 1
            self.spans[i:j] = [[start, end]]

    def snapshot(self) -> CompileStats:
        with self.lock:
            union_s = sum(end - start for start, end in self.spans)
            return CompileStats(self.programs, self.hits, union_s, self.backend_s, self.saved_s)


_COUNTER: _Counter | None = None
_COUNTER_LOCK = threading.Lock()


def track_compiles() -> None:
    """Start counting this process's compiles (idempotent); `compile_stats` reads the count.

    Examples:
      >>> track_compiles(); track_compiles()  # once is enough; again does nothing
    """
    global _COUNTER
    with _COUNTER_LOCK:
        if _COUNTER is not None:
            return
        from jax import monitoring

        c = _Counter()
        monitoring.register_event_listener(c.on_event)
        monitoring.register_event_duration_secs_listener(c.on_duration)
        monitoring.register_event_time_span_listener(c.on_span)
        _COUNTER = c


def compile_stats() -> CompileStats:
    """Compiles since `track_compiles` first ran (it starts now if it had not).

    The module docstring's example counts one program.
    """
    track_compiles()
    return _COUNTER.snapshot()
