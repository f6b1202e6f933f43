"""How softforce compiles MJX-sized programs: `fast_jit` and the CPU compiler options it passes.

XLA's newer CPU fusion emitters compile MJX's many small fused loops into slow code: with them off,
an MJX rollout on a CPU runs 100-500x faster and compiles 1.5-2x faster (docs/plants.md). LLVM's
expensive passes are off too: a 200-period MJX rollout then compiles in 3.7 s instead of 4.7 s and
runs as fast, with the same bits (tests/test_cache.py checks a rollout and its gradient). `fast_jit`
passes that option per compilation, so a job gets it without changing the process's ``XLA_FLAGS``
(`softforce._startup` sets the same flag for a whole process when JAX has not started yet).
This module imports JAX only, not MJX: the jobs compile with it whichever plant they run.
"""

from __future__ import annotations

import collections
import functools
import os
import threading

import jax

__all__ = ["BoundJit", "CompileAhead", "compile_together", "cpu_compiler_options", "eager_jit", "fast_jit"]

_CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False, "xla_llvm_disable_expensive_passes": True}


def cpu_compiler_options() -> dict:
    """XLA compiler options for MJX work: the CPU ones when the default backend is the CPU, else {}.

    Use as ``jax.jit(fn, compiler_options=cpu_compiler_options())`` (or `fast_jit`).

    Examples:
      >>> opts = cpu_compiler_options()
      >>> sorted(opts) if jax.default_backend() == "cpu" else ["not the CPU"]
      ['xla_cpu_use_fusion_emitters', 'xla_llvm_disable_expensive_passes']
    """
    return dict(_CPU_OPTIONS) if jax.default_backend() == "cpu" else {}


def fast_jit(fn, **kwargs):
    """`jax.jit` with `cpu_compiler_options` (a no-op difference off the CPU).

    Args:
      fn: the function to compile.
      **kwargs: further `jax.jit` arguments (``static_argnums``, ``donate_argnums``, ...).

    Examples:
      >>> double = fast_jit(lambda x: 2.0 * x)
      >>> float(double(3.0))
      6.0
    """
    return jax.jit(fn, compiler_options=cpu_compiler_options(), **kwargs)


class _EagerJit:
    def __init__(self, fn, jit_kwargs):
        functools.update_wrapper(self, fn)
        self.jitted = jax.jit(fn, **jit_kwargs)

    def __call__(self, *args, **kwargs):
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((args, kwargs))):
            return self.__wrapped__(*args, **kwargs)
        return self.jitted(*args, **kwargs)


def eager_jit(fn=None, **jit_kwargs):
    """`jax.jit` for eager calls only: a call inside a trace (jit, vmap, grad, scan) runs `fn` as written.

    Called eagerly, a function of many array operations compiles a program per operation and shape
    (15-30 ms each on a CPU); through `jax.jit` it compiles one per argument shape. Traced calls run
    `fn` inline, so a caller's program is exactly what it was without the wrapper, bit for bit.

    Args:
      fn: the function (or use ``@eager_jit(static_argnames=...)`` as a decorator).
      **jit_kwargs: `jax.jit` arguments for the eager path (``static_argnames``, ...).

    Examples:
      >>> import jax.numpy as jnp
      >>> @eager_jit
      ... def energy(x):
      ...     return 0.5 * jnp.sum(x * x)
      >>> float(energy(jnp.arange(3.0))), float(jax.jit(energy)(jnp.arange(3.0)))
      (2.5, 2.5)
    """
    if fn is None:
        return functools.partial(eager_jit, **jit_kwargs)
    return _EagerJit(fn, jit_kwargs)


class BoundJit:
    """A jitted ``fn(*args, base)`` with its last argument bound: call it and `lower` it as a function of ``*args``.

    The jobs bind the cell's plant parameters this way, so that they are an argument of the compiled
    program rather than constants in it: the same program (in this process, or from the persistent
    compilation cache) then serves every cell, and a changed parameter compiles nothing new.

    Examples:
      >>> import jax.numpy as jnp
      >>> scaled = BoundJit(jax.jit(lambda x, base: base * x), jnp.float32(3.0))
      >>> float(scaled(2.0)), scaled.lower(2.0).compile() is not None
      (6.0, True)
    """

    def __init__(self, fn, base):
        self.fn, self.base = fn, base

    def __call__(self, *args):
        return self.fn(*args, self.base)

    def lower(self, *args):
        return self.fn.lower(*args, self.base)


def _compile(call) -> None:
    fn, args = call
    try:
        fn.lower(*args).compile()
    except Exception:  # noqa: BLE001, S110 - the real call raises it again, where it belongs
        pass


class CompileAhead:
    """Compile jitted calls in background threads while the caller goes on with other work.

    XLA compiles a program on one core. A job whose later stages run programs that do not depend on
    the earlier stages' results, only on their shapes, can compile them while the earlier stages run:
    the cores that would idle while one stage runs compile the next stages' programs. Each program
    lands in JAX's in-memory cache (and the persistent cache, where on), so the calls that follow
    compile nothing and run the same programs: the results are the same bits. Pass arguments of the
    shapes, dtypes and weak types the real calls will have (their values do not matter); a call whose
    arguments differ compiles its own program where it runs, which costs time, not correctness. A call
    that fails to compile here is left to fail where it runs, with its own message.

    Use it as a context manager: leaving the block waits for the compiles (`wait`); an exception
    leaving it stops the compiles not yet started and waits only for those under way (`cancel`).

    Args:
      calls: ``(fn, args)`` pairs: a `jax.jit` / `fast_jit` function or a `BoundJit`, and the positional
        arguments (or `jax.ShapeDtypeStruct` objects) of the call to come, compiled in the order given.
      max_workers: threads at most (default: the machine's CPU count); 0 compiles nothing ahead (the calls
        compile where they run).

    Examples:
      >>> import jax.numpy as jnp
      >>> square = jax.jit(lambda x: x * x)
      >>> with CompileAhead([(square, (jnp.ones(3),))]) as ahead:
      ...     other = float(jnp.sum(jnp.arange(4.0)))  # work of the caller's, beside the compile
      >>> ahead.compiled, float(square(jnp.full(3, 2.0))[0])  # compiled above: nothing is compiled here
      (1, 4.0)
    """

    def __init__(self, calls, *, max_workers: int | None = None):
        self._calls = list(calls)
        self._ready = [threading.Event() for _ in self._calls]
        self._queue = collections.deque(range(len(self._calls)))
        self._stop = threading.Event()
        self._done = 0
        self._lock = threading.Lock()
        workers = min(len(self._queue), (os.cpu_count() or 1) if max_workers is None else max(0, max_workers))
        self._threads = [threading.Thread(target=self._work, name=f"softforce-compile-{i}", daemon=True)
                         for i in range(workers)]
        if not self._threads:  # nothing compiles here: the calls compile where they run
            for ready in self._ready:
                ready.set()
        for t in self._threads:
            t.start()

    def _work(self) -> None:
        while not self._stop.is_set():
            try:
                i = self._queue.popleft()
            except IndexError:
                return
            try:
                _compile(self._calls[i])
            finally:
                self._ready[i].set()
            with self._lock:
                self._done += 1

    @property
    def compiled(self) -> int:
        """Calls compiled (or tried) so far."""
        with self._lock:
            return self._done

    def wait(self) -> None:
        """Block until every call is compiled."""
        for t in self._threads:
            t.join()

    @property
    def cancelled(self) -> bool:
        """Whether `cancel` was called (an exception left the block)."""
        return self._stop.is_set()

    def wait_for(self, fn) -> None:
        """Block until the calls of `fn` (the same object) are compiled, or will not be (cancelled); at once if none.

        A caller that runs `fn` while the others still compile waits here rather than compile it a second time.
        """
        for (f, _), ready in zip(self._calls, self._ready):
            if f is fn:
                ready.wait()

    def cancel(self) -> None:
        """Start no further compile; block until the ones under way end (XLA cannot stop one midway)."""
        self._stop.set()
        self.wait()
        for ready in self._ready:
            ready.set()

    def __enter__(self) -> "CompileAhead":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.wait()
        else:
            self.cancel()


def compile_together(calls, *, max_workers: int | None = None) -> None:
    """Compile several jitted calls at once, each in a thread of its own, before they run.

    XLA compiles a program on one core, and a stage that runs several independent programs compiles
    them one after the other, on first call. Lowered and compiled here in parallel threads, they land in
    JAX's in-memory cache, so the calls that follow compile nothing (and run the same programs: the
    results are the same). A call that fails to compile here is left to fail where it runs, with its
    own message. `CompileAhead` does the same in the background.

    Args:
      calls: ``(fn, args)`` pairs: a `jax.jit` / `fast_jit` function or a `BoundJit`, and the positional
        arguments it will be called with.
      max_workers: threads at most (default: the machine's CPU count).

    Examples:
      >>> import jax.numpy as jnp
      >>> double, square = jax.jit(lambda x: 2.0 * x), jax.jit(lambda x: x * x)
      >>> compile_together([(double, (jnp.ones(3),)), (square, (jnp.ones(3),))])
      >>> float(square(jnp.ones(3))[0])  # compiled above: nothing is compiled here
      1.0
    """
    calls = list(calls)
    if len(calls) >= 2:
        CompileAhead(calls, max_workers=max_workers).wait()
